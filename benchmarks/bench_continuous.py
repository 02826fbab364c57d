"""Validated integration of sampled-data loops: time per period and tightness, against a naive Euler discretisation.

    python benchmarks/bench_continuous.py [--plants tora,van-der-pol,...] [--horizon 8] [--samples 2000] [--json F]

Per plant (each with a fixed-seed random tanh MLP controller, float64, CROWN): for a few settings (substeps S, Taylor
order K, graph degree D) the time per period and the box width relative to the sampled hull of true trajectories
(scipy DOP853, rtol 1e-10, from ``--samples`` states plus the corners of X_0), after one period (``1st``, mean over
coordinates: the integration's own tightness) and at the horizon (per coordinate: iterating boxes adds the
wrapping effect), and how many of those trajectories leave a box at a sample time or an enclosure in between
(must be 0). Then the same loop with the plant
replaced by its explicit Euler step ``x + h f(x, u)`` bounded by CROWN, as a discrete-time system: cheap, but not a
bound of the true flow -- the escapes column shows it.

Plants: TORA (``x1' = x2, x2' = -x1 + 0.1 sin x3, x3' = x4, x4' = u``, period 0.5 s), Van der Pol (period 0.2 s), a
pendulum with a state-dependent division (period 0.1 s), the continuous-time unicycle preset, and every other
continuous-time preset in ``reachopt.systems.PRESETS``.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

import reachopt as ro
from reachopt.integration.reference import reference_trajectories
from reachopt.systems import PRESETS, ODESystem, TaylorIntegration

DT = torch.float64
SETTINGS = [(1, 2, 1), (1, 4, 1), (1, 4, 2), (2, 4, 2), (4, 4, 2), (2, 6, 3)]
"""(substeps, order, graph degree)."""


def tora(x, u):
    return torch.stack([x[:, 1], -x[:, 0] + 0.1 * torch.sin(x[:, 2]), x[:, 3], u[:, 0]], dim=1)


def van_der_pol(x, u):
    return torch.stack([x[:, 1], (1 - x[:, 0] ** 2) * x[:, 1] - x[:, 0] + u[:, 0]], dim=1)


def pendulum(x, u):
    th, om = x[:, 0], x[:, 1]
    return torch.stack([om, (u[:, 0] - 2 * torch.sin(th) - 0.1 * om) / (1 + 0.5 * torch.cos(th) ** 2)], dim=1)


OWN = {
    "tora": (tora, 4, 1, 0.5, ([0.6, -0.7, -0.4, 0.5], [0.7, -0.6, -0.3, 0.6])),
    "van-der-pol": (van_der_pol, 2, 1, 0.2, ([0.9, 0.9], [1.1, 1.1])),
    "pendulum-division": (pendulum, 2, 1, 0.1, ([0.4, -0.2], [0.6, 0.0])),
}


def plant_and_box(name: str) -> tuple[ODESystem, ro.Box]:
    if name in OWN:
        rhs, n, m, period, (lo, up) = OWN[name]
        return ro.System.from_ode(rhs, state_dim=n, control_dim=m, period=period, name=name), ro.Box(lo, up, dtype=DT)
    plant = PRESETS[name]()
    box = getattr(plant, "initial_set", None)
    if box is None:
        box = ro.Box([-0.05] * plant.state_dim, [0.05] * plant.state_dim)
    return plant, box.to(DT)


def controller(n: int, m: int, name: str) -> torch.nn.Module:
    net = ro.policies.MLP(n, [16, 16], m, activation="tanh", init="glorot",
                          generator=torch.Generator().manual_seed(0)).double()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(0.5)
        if name == "unicycle-ct":  # drive and turn (v ~ 1, omega ~ 1), so that the period's motion is an arc
            net[-1].bias.add_(1.0)
    return net


def escapes(tube, ref, enclosures: bool) -> int:
    """Reference trajectories outside some sample-time box (or enclosure), counted once each."""
    out = torch.zeros(ref.samples.shape[1], dtype=torch.bool)
    for k, box in enumerate(tube):
        out |= ~box.contains(ref.samples[k], tol=1e-9)
    if enclosures:
        for k, box in enumerate(tube.enclosures):
            out |= ~box.contains(ref.dense[k], tol=1e-9).all(0)
    return int(out.sum())


def run_setting(plant, ctrl, x0, horizon, ref, setting) -> dict:
    substeps, order, degree = setting
    plant.integration = TaylorIntegration(order=order, substeps=substeps, graph_degree=degree)
    loop = ro.ClosedLoop(plant, ctrl)
    ro.reach(loop, x0, 1)  # capture
    start = time.perf_counter()
    with torch.no_grad():
        tube = ro.reach(loop, x0, horizon, method="crown")
    seconds = time.perf_counter() - start
    return {"setting": f"S={substeps} K={order} D={degree}", "ms_per_period": 1000 * seconds / horizon,
            **ratios(tube, ref), "escapes": escapes(tube, ref, True), "nodes": len(loop.enclosure_graph.nodes)}


def ratios(tube, ref) -> dict:
    """Box width over the sampled hull's: after one period (mean over coordinates) and at the end (per coordinate)."""
    def over(k):
        hull = ref.samples[k].amax(0) - ref.samples[k].amin(0)
        return tube[k].width / hull.clamp(min=1e-12)

    return {"first_over_hull": float(over(1).mean()), "width_over_hull": over(len(tube) - 1).tolist()}


def run_euler(plant, ctrl, x0, horizon, ref) -> dict:
    h = plant.period
    euler = ro.System.from_function(lambda x, u: x + h * plant.rhs(x, u), state_dim=plant.state_dim,
                                    control_dim=plant.control_dim)
    loop = ro.ClosedLoop(euler, ctrl)
    ro.reach(loop, x0, 1)
    start = time.perf_counter()
    with torch.no_grad():
        tube = ro.reach(loop, x0, horizon, method="crown")
    seconds = time.perf_counter() - start
    return {"setting": "Euler (not sound)", "ms_per_period": 1000 * seconds / horizon, **ratios(tube, ref),
            "escapes": escapes(tube, ref, False), "nodes": len(loop.graph.nodes)}


def bench_plant(name: str, horizon: int, samples: int) -> list[dict]:
    plant, x0 = plant_and_box(name)
    ctrl = controller(plant.state_dim, plant.control_dim, name)
    starts = x0.sample(samples, generator=torch.Generator().manual_seed(1))
    if x0.dim <= 12:
        starts = torch.cat([starts, x0.corners()])
    ref = reference_trajectories(ro.ClosedLoop(plant, ctrl), starts, horizon)
    rows = []
    for setting in SETTINGS:
        if setting[2] > setting[1] - 1:
            continue
        try:
            rows.append(run_setting(plant, ctrl, x0, horizon, ref, setting))
        except ro.ReachoptError as exc:  # an honest refusal (no enclosure): reported, not hidden
            rows.append({"setting": f"S={setting[0]} K={setting[1]} D={setting[2]}", "error": str(exc)[:90]})
    rows.append(run_euler(plant, ctrl, x0, horizon, ref))
    for r in rows:
        r["plant"], r["trajectories"] = name, int(starts.shape[0])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    presets = sorted(n for n, c in PRESETS.items() if issubclass(c, ODESystem))
    parser.add_argument("--plants", default=",".join([*OWN, *presets]))
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--json", default=None)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    print(f"{'plant':<18} {'setting':<18} {'ms/period':>9} {'1st':>6}  {'final width / sampled hull':<34} "
          f"{'escapes':>11} {'nodes':>5}")
    for name in args.plants.split(","):
        for r in bench_plant(name, args.horizon, args.samples):
            rows.append(r)
            if "error" in r:
                print(f"{r['plant']:<18} {r['setting']:<18} error: {r['error']}")
                continue
            ratio = " ".join(f"{v:.3f}" for v in r["width_over_hull"])
            print(f"{r['plant']:<18} {r['setting']:<18} {r['ms_per_period']:>9.1f} {r['first_over_hull']:>6.3f}  "
                  f"{ratio:<34} {r['escapes']:>5}/{r['trajectories']:<5} {r['nodes']:>5}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"horizon": args.horizon, "rows": rows, "torch": torch.__version__}, f, indent=1)


if __name__ == "__main__":
    main()
