"""The dead-zone policy layer, rest inputs, and invariance proven by the rest rule (and why boxes need it)."""

import pytest
import torch
from torch import nn

import reachopt as ro
from reachopt.certify.invariant import check_invariant_boxes
from reachopt.certify.loop import certify
from reachopt.certify.rest import rest_margins, rest_split
from reachopt.policies.layers import Clamp, Deadzone
from reachopt.specs import Invariance
from reachopt.systems import PRESETS

GEN = torch.Generator().manual_seed(0)


def test_deadzone_values_and_errors():
    dz = Deadzone([0.5, 0.1])
    z = torch.tensor([[0.3, 0.2], [-0.7, -0.05], [0.5, -0.1]])
    out = dz(z)
    assert torch.allclose(out, torch.tensor([[0.0, 0.1], [-0.2, 0.0], [0.0, 0.0]]))
    assert bool((out[[0, 1, 2, 2], [0, 1, 0, 1]] == 0).all())  # exactly zero inside the dead zone
    with pytest.raises(ValueError, match="widths"):
        Deadzone(-1.0)
    with pytest.raises(ValueError, match="widths"):
        Deadzone(float("nan"))


def test_declared_rest_inputs_leave_states_unchanged():
    declared = []
    for name, cls in sorted(PRESETS.items()):
        system = cls().double()
        rest = system.rest_input()
        if rest is None:
            continue
        declared.append(name)
        x = torch.randn(500, system.state_dim, generator=GEN, dtype=torch.float64) * 10
        u = torch.tensor(rest, dtype=torch.float64).expand(500, -1)
        assert torch.equal(system.step(x, u), x), name  # bitwise
    assert "unicycle" in declared


def test_unicycle_rest_input_respects_limits():
    assert ro.systems.Unicycle.notebook().rest_input() == (0.0, 0.0)
    assert ro.systems.Unicycle(v_limits=(1.0, 2.0)).rest_input() is None


@pytest.mark.parametrize("method", ["ibp", "crown", "alpha-crown"])
@pytest.mark.parametrize("system", ["unicycle", "double_integrator"])
def test_bounds_with_a_deadzone_policy_are_sound(method, system):
    sys_ = PRESETS[system]()
    policy = ro.policies.MLP(sys_.state_dim, [12, 12], sys_.control_dim, init="glorot", output_deadzone=0.3,
                             generator=torch.Generator().manual_seed(3))
    loop = ro.ClosedLoop(sys_, policy).double()
    x0 = ro.Box.from_center(torch.ones(sys_.state_dim, dtype=torch.float64), 0.2)
    tube = ro.reach(loop, x0, 4, method=method)
    states = ro.simulate(loop, x0, 4, 5000, generator=torch.Generator().manual_seed(1))
    for t in range(5):
        assert bool(tube[t].contains(states[t], tol=1e-9).all()), t


def _resting_unicycle(scale: float = 1e-3) -> ro.ClosedLoop:
    """A unicycle whose dead-zone inputs are tiny near (12, 0): the policy provably outputs 0 there."""
    body = nn.Sequential(nn.Linear(3, 8), nn.ReLU(), nn.Linear(8, 2))
    with torch.no_grad():
        body[0].weight.copy_(torch.randn(8, 3, generator=GEN))
        body[2].weight.copy_(scale * torch.randn(2, 8, generator=GEN))
        body[2].bias.zero_()
    policy = nn.Sequential(*body, Deadzone([0.5, 0.05]), Clamp([-7.0, -3.0], [7.0, 3.0]))
    return ro.ClosedLoop(ro.systems.Unicycle.notebook(), policy).double()


def test_rest_rule_proves_a_box_invariant_and_sampling_agrees():
    loop = _resting_unicycle()
    s_lo = torch.tensor([[11.0, -1.0, -0.8]], dtype=torch.float64)
    s_up = torch.tensor([[13.0, 1.0, -0.7]], dtype=torch.float64)
    margin = rest_margins(loop, s_lo, s_up)
    assert float(margin[0]) > 1e-6
    res = check_invariant_boxes(loop, s_lo, s_up)
    assert bool(res["ok"][0]) and int(res["rest_cells"][0]) == 1 and res["rest_rule"] is None
    s = ro.Box(s_lo[0], s_up[0])
    pts = torch.cat([s.sample(20_000, generator=torch.Generator().manual_seed(4)), s.corners()])
    assert torch.equal(loop(pts), pts)  # every state of S is a fixed point


def test_plain_containment_cannot_prove_a_resting_box():
    """A unicycle box's true image touches its boundary (the corner argument), so bound(S) ⊆ S fails."""
    loop = _resting_unicycle()
    plain = ro.ClosedLoop(loop.system, nn.Sequential(*list(loop.controller)[:3])).double()  # no dead zone
    s_lo = torch.tensor([[11.0, -1.0, -0.8]], dtype=torch.float64)
    s_up = torch.tensor([[13.0, 1.0, -0.7]], dtype=torch.float64)
    res = check_invariant_boxes(plain, s_lo, s_up)
    assert not bool(res["ok"][0]) and "no Deadzone" in res["rest_rule"]
    # the corner (x_max, y_max) with a heading in (-pi/2, 0): both driving directions leave S
    corner = torch.tensor([[13.0, 1.0, -0.75]], dtype=torch.float64)
    for v in (-1e-3, 1e-3):
        nxt = loop.system.step(corner, torch.tensor([[v, 0.0]], dtype=torch.float64))
        assert bool((nxt[0, :2] > corner[0, :2]).any())


def test_rest_rule_rejects_a_box_where_the_policy_acts():
    loop = _resting_unicycle(scale=5.0)
    s_lo = torch.tensor([[11.0, -1.0, -0.8]], dtype=torch.float64)
    s_up = torch.tensor([[13.0, 1.0, -0.7]], dtype=torch.float64)
    assert float(rest_margins(loop, s_lo, s_up)[0]) < 0
    res = check_invariant_boxes(loop, s_lo, s_up)
    assert int(res["rest_cells"][0]) == 0 and not bool(res["ok"][0])


def _bump_loop() -> ro.ClosedLoop:
    """``x+ = x + 0.1 u`` with ``u = deadzone(2 relu(0.4 - |x|), 0.5)``: it moves only near 0."""
    system = ro.System.from_function(lambda x, u: x + 0.1 * u, state_dim=1, control_dim=1, rest_input=(0.0,))
    l1, l2, l3 = nn.Linear(1, 2), nn.Linear(2, 1), nn.Linear(1, 1)
    with torch.no_grad():
        l1.weight.copy_(torch.tensor([[1.0], [-1.0]]))
        l1.bias.zero_()
        l2.weight.copy_(torch.tensor([[-1.0, -1.0]]))
        l2.bias.fill_(0.4)
        l3.weight.fill_(2.0)
        l3.bias.zero_()
    policy = nn.Sequential(l1, nn.ReLU(), l2, nn.ReLU(), l3, Deadzone(0.5))
    return ro.ClosedLoop(system, policy).double()


def test_cells_at_rest_and_contained_cells_combine():
    loop = _bump_loop()
    lo, up = torch.tensor([[-1.0]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64)
    whole = check_invariant_boxes(loop, lo, up)
    assert not bool(whole["ok"][0])  # the boundary is at rest, so the image touches it
    mixed = check_invariant_boxes(loop, lo, up, partition=3)
    assert bool(mixed["ok"][0]) and int(mixed["rest_cells"][0]) == 2 and mixed["cells"] == 3
    assert mixed["containment_margin"][0] > 0
    pts = torch.linspace(-1, 1, 20_001, dtype=torch.float64)[:, None]
    assert bool(((loop(pts) >= -1) & (loop(pts) <= 1)).all())


def test_certify_reports_the_rest_rule():
    loop = _resting_unicycle()
    x0 = ro.Box([11.5, -0.5, -0.78], [12.5, 0.5, -0.72], dtype=torch.float64)
    cert = certify(loop, x0, Invariance(2, 6), samples=500)
    inv = cert["invariant_set"]
    assert cert["verified"] and inv["rule"] == "at rest" and inv["rest_cells"] == inv["cells"] == 1
    assert inv["rest_margin"] > cert["tolerance"] and inv["containment_margin"] is None


def test_rest_split_reasons():
    di = ro.ClosedLoop(PRESETS["double_integrator"](), ro.policies.MLP(2, [4], 1, output_deadzone=0.1))
    assert "no rest input" in rest_split(di)
    uni = ro.systems.Unicycle.notebook()
    assert "no Deadzone" in rest_split(ro.ClosedLoop(uni, ro.policies.MLP(3, [4], 2)))
    bad_tail = nn.Sequential(nn.Linear(3, 2), Deadzone(0.1), Clamp(0.5, 1.0))
    assert "does not map 0 to 0" in rest_split(ro.ClosedLoop(uni, bad_tail))
    body, widths = rest_split(ro.ClosedLoop(uni, ro.policies.MLP(3, [4], 2, output_deadzone=[0.2, 0.1],
                                                                 output_limits=(-1.0, 1.0))))
    assert isinstance(body, nn.Sequential) and widths.tolist() == pytest.approx([0.2, 0.1])


def test_training_spec_check_uses_the_certification_rule():
    import dataclasses

    from reachopt.training.experiments import get_experiment
    from reachopt.training.train import _spec_check

    loop = _resting_unicycle().float()
    base = get_experiment("unicycle-invariance")
    exp = dataclasses.replace(base, initial_set=([11.5, -0.5, -0.78], [12.5, 0.5, -0.72]),
                              spec={**base.spec, "t_inv": 2, "horizon": 6})
    spec = exp.build_spec()
    ok, margin = _spec_check(exp, spec, loop, None, None)
    assert ok and margin > 1e-6
    moving = _resting_unicycle(scale=5.0).float()
    ok, margin = _spec_check(exp, spec, moving, None, None)
    assert not ok and margin == float("-inf")
    assert loop.controller[0].weight.dtype == torch.float32  # the check works on a copy


def test_declared_rest_channels_freeze_their_coordinates():
    for name, cls in sorted(PRESETS.items()):
        system = cls().double()
        rest = system.rest_input()
        for j, coords in system.rest_channels().items():
            x = torch.randn(500, system.state_dim, generator=GEN, dtype=torch.float64) * 10
            u = torch.randn(500, system.control_dim, generator=GEN, dtype=torch.float64) * 5
            u[:, j] = rest[j]
            nxt = system.step(x, u)
            assert torch.equal(nxt[:, list(coords)], x[:, list(coords)]), (name, j)
    assert PRESETS["unicycle"]().rest_channels() == {0: (0, 1), 1: (2,)}


def test_resting_on_one_channel_freezes_its_coordinates():
    """v provably 0 freezes the position; omega steers theta toward -0.75 and is checked by containment."""
    body = nn.Linear(3, 2)
    with torch.no_grad():
        body.weight.copy_(torch.tensor([[1e-3, 1e-3, 0.0], [0.0, 0.0, -2.0]]))
        body.bias.copy_(torch.tensor([-12e-3, -1.5]))
    policy = nn.Sequential(body, Deadzone([0.5, 0.0]))
    loop = ro.ClosedLoop(ro.systems.Unicycle.notebook(), policy).double()
    s_lo = torch.tensor([[11.0, -1.0, -0.8]], dtype=torch.float64)
    s_up = torch.tensor([[13.0, 1.0, -0.7]], dtype=torch.float64)
    res = check_invariant_boxes(loop, s_lo, s_up)
    assert bool(res["ok"][0]) and int(res["rest_cells"][0]) == 0 and int(res["frozen_cells"][0]) == 1
    assert float(res["containment_margin"][0]) > 0 and float(res["rest_margin"][0]) > 0.4
    s = ro.Box(s_lo[0], s_up[0])
    pts = torch.cat([s.sample(20_000, generator=torch.Generator().manual_seed(5)), s.corners()])
    nxt = loop(pts)
    assert torch.equal(nxt[:, :2], pts[:, :2]) and bool(s.contains(nxt).all())
    # without the channel declaration the position would need a margin it cannot have
    uni = ro.systems.Unicycle.notebook()
    uni.rest_channels = lambda: {}
    bare = ro.ClosedLoop(uni, policy).double()
    assert not bool(check_invariant_boxes(bare, s_lo, s_up)["ok"][0])


def test_bisecting_failing_cells_certifies_what_one_cell_cannot():
    loop = _bump_loop()
    lo, up = torch.tensor([[-1.0]], dtype=torch.float64), torch.tensor([[1.0]], dtype=torch.float64)
    assert not bool(check_invariant_boxes(loop, lo, up)["ok"][0])
    assert not bool(check_invariant_boxes(loop, lo, up, depth=1)["ok"][0])
    res = check_invariant_boxes(loop, lo, up, depth=2)
    # [-1, 1] -> halves [-1, 0], [0, 1] fail (their images reach the faces) -> quarters: the outer ones rest
    assert bool(res["ok"][0]) and int(res["cells"][0]) == 4 and int(res["rest_cells"][0]) == 2


def test_refine_moves_faces_outward_until_invariant():
    from reachopt.certify.invariant import _refine

    system = ro.System.from_function(lambda x, u: 0.5 * x + 0.5 + 0 * u, state_dim=1, control_dim=1)
    loop = ro.ClosedLoop(system, nn.Sequential(nn.Linear(1, 1))).double()  # fixed point 1
    lo, up = torch.tensor([0.9], dtype=torch.float64), torch.tensor([0.95], dtype=torch.float64)
    assert not bool(check_invariant_boxes(loop, lo[None], up[None])["ok"][0])
    out = _refine(loop, lo, up, "crown", 1e-9, None, 0)
    assert out is not None
    new_lo, new_up, res = out
    assert float(new_lo[0]) <= 0.9 and float(new_up[0]) > 1.0 and bool(res["ok"][0])
    pts = torch.linspace(float(new_lo[0]), float(new_up[0]), 1001, dtype=torch.float64)[:, None]
    assert bool(((loop(pts) >= new_lo) & (loop(pts) <= new_up)).all())


def _band_unicycle(k: float = 3.0, w: float = 1.0, heading: float = -0.95) -> ro.ClosedLoop:
    """``v = deadzone(-k (s - s*))`` with ``s`` the distance along the heading: a rest band across the path."""
    import math

    c, s = math.cos(heading), math.sin(heading)
    body = nn.Linear(3, 2)
    with torch.no_grad():
        body.weight.copy_(torch.tensor([[-k * c, -k * s, 0.0], [0.0, 0.0, 0.0]]))
        body.bias.copy_(torch.tensor([k * c * 12.0, 0.0]))
    return ro.ClosedLoop(ro.systems.Unicycle.notebook(), nn.Sequential(body, Deadzone([w, 0.05]))).double()


def test_step_signs_of_the_unicycle_hold_on_samples():
    uni = ro.systems.Unicycle.notebook().double()
    lo = torch.tensor([[0.0, 0.0, -1.2], [0.0, 0.0, 2.0], [0.0, 0.0, -0.2]], dtype=torch.float64)
    up = torch.tensor([[1.0, 1.0, -0.9], [1.0, 1.0, 2.5], [1.0, 1.0, 0.3]], dtype=torch.float64)
    signs = torch.tensor([[1, -1], [1, 1], [-1, 0]])
    moves = uni.step_signs(lo, up, signs)
    assert moves.tolist() == [[1, -1, -1], [-1, 1, 1], [-1, 0, 0]]
    for i in range(3):
        x = ro.Box(lo[i], up[i]).sample(5000, generator=torch.Generator().manual_seed(i))
        u = torch.rand(5000, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(9)) * 8
        u = u * signs[i].to(u)  # controls of the stated signs (0: any sign)
        u[:, signs[i] == 0] -= 4
        d = uni.step(x, u) - x
        for j in range(3):
            if moves[i, j] > 0:
                assert bool((d[:, j] >= 0).all())
            elif moves[i, j] < 0:
                assert bool((d[:, j] <= 0).all())


def test_a_unicycle_box_is_certified_when_the_rest_band_crosses_the_path():
    """Stuck corners at rest, inflow faces shown by the signs of the motion: the certificate holds on samples."""
    loop = _band_unicycle()
    x0 = ro.Box([9.0, 2.5, -0.96], [10.0, 3.5, -0.94], dtype=torch.float64)
    cert = certify(loop, x0, Invariance(10, 40), samples=2000, partition=(8, 8, 1), invariant_partition=(8, 8, 1))
    inv = cert["invariant_set"]
    assert cert["verified"] and inv["rest_cells"] > 0 and inv["frozen_cells"] == inv["cells"] == 64
    s = ro.Box(inv["lower"], inv["upper"], dtype=torch.float64)
    assert bool(s.contains(ro.Box(*[torch.tensor(b, dtype=torch.float64) for b in cert["boxes"][inv["t"]]])))
    gen = torch.Generator().manual_seed(11)
    pts = [s.sample(50_000, generator=gen), s.corners()]
    for d in range(2):  # dense samples on every face
        for side in (s.lower, s.upper):
            face = s.sample(5000, generator=gen)
            face[:, d] = side[d]
            pts.append(face)
    pts = torch.cat(pts)
    for _ in range(3):  # a few steps: every sample stays in S
        pts = loop(pts)
        assert bool(s.contains(pts).all())
    assert cert["sampled"]["satisfied"] and cert["sampled"]["outside_boxes"] == 0


def test_invariance_check_is_sound_on_random_band_policies():
    """Every box the check passes keeps 20,000 sampled states (and its corners) inside, over random loops."""
    gen = torch.Generator().manual_seed(21)
    passed = 0
    for trial in range(8):
        heading = float(torch.empty(1).uniform_(-1.4, -0.2, generator=gen))
        loop = _band_unicycle(k=float(torch.empty(1).uniform_(1.5, 5.0, generator=gen)),
                              w=float(torch.empty(1).uniform_(0.3, 1.5, generator=gen)), heading=heading)
        # boxes around the band centre (12, 0), random sizes and offsets
        centre = torch.tensor([12.0, 0.0, heading], dtype=torch.float64)
        half = torch.rand(24, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.5, 1.5, 0.02]) + 1e-3
        shift = (torch.rand(24, 3, generator=gen, dtype=torch.float64) - 0.5) * torch.tensor([1.0, 1.0, 0.0])
        lo, up = centre + shift - half, centre + shift + half
        res = check_invariant_boxes(loop, lo, up, partition=(6, 6, 1), depth=2)
        for i in res["ok"].nonzero().flatten().tolist():
            passed += 1
            s = ro.Box(lo[i], up[i])
            pts = torch.cat([s.sample(20_000, generator=gen), s.corners()])
            with torch.no_grad():
                nxt = loop(pts)
            assert bool(s.contains(nxt).all()), (trial, i)
    assert passed > 0


def test_shipped_unicycle_certificate_rechecks_and_plots(tmp_path):
    """The notebooks' fine-tuned unicycle: its certificate checks out and `reachopt plot` draws the box."""
    import shutil
    from pathlib import Path

    from reachopt.plotting.runs import plot_run
    from reachopt.workflows.certify_run import check_certificate

    src = Path(__file__).resolve().parents[1] / "notebooks" / "checkpoints" / "unicycle-invariance-rest"
    run_dir = tmp_path / "inv-rest"
    shutil.copytree(src, run_dir)
    cert = ro.load_run(run_dir).certificate()
    assert cert["verified"] and cert["invariant_set"]["t"] == 35
    assert check_certificate(run_dir / "certificate.json") == []
    paths = plot_run(run_dir)
    assert all(Path(p).stat().st_size > 0 for p in paths)


def test_rest_rules_and_bisection_only_tighten_the_check():
    """Ordering: plain containment ⊆ with frozen/signed coordinates ⊆ with bisection, on the same candidates."""
    gen = torch.Generator().manual_seed(31)
    loop = _band_unicycle(k=3.0, w=1.0, heading=-0.8)
    bare_system = ro.systems.Unicycle.notebook()
    bare_system.rest_channels = lambda: {}
    bare_system.step_signs = lambda lo, up, signs: None
    bare_system.rest_input = lambda: None  # no rest rule at all: plain containment
    bare = ro.ClosedLoop(bare_system, loop.controller).double()
    centre = torch.tensor([12.0, 0.0, -0.8], dtype=torch.float64)
    half = torch.rand(40, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.5, 1.5, 0.02]) + 1e-3
    lo, up = centre - half, centre + half
    plain = check_invariant_boxes(bare, lo, up, partition=(4, 4, 1))
    rules = check_invariant_boxes(loop, lo, up, partition=(4, 4, 1))
    split = check_invariant_boxes(loop, lo, up, partition=(4, 4, 1), depth=3)
    assert bool((~plain["ok"] | rules["ok"]).all()) and bool((~rules["ok"] | split["ok"]).all())
    assert bool((rules["containment_margin"] >= plain["containment_margin"]).all())
    assert bool((rules["image_lower"] >= plain["image_lower"]).all())
    assert bool((rules["image_upper"] <= plain["image_upper"]).all())
    assert int(split["ok"].sum()) > int(plain["ok"].sum())
