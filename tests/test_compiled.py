"""The compiled fast path: the eager boxes and gradients, sound, compiled once, reused from the disk cache.

Compiling costs tens of seconds per graph, so these tests use a few small loops and one temporary kernel cache
for the whole module (kernels compiled by one test are loaded by the next).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch
from problem_helpers import perturbed_problem

import reachopt as ro
from reachopt.bounds.compiled import cache_dir, kernel_key
from reachopt.bounds.fast import FastCrown
from reachopt.verifiers.core import CROWN
from reachopt.workflows.reach_problems import REACH_PROBLEMS

# these tests compare the fast path's arithmetic with the reference's; outward rounding is tested apart
pytestmark = pytest.mark.usefixtures("round_to_nearest")

N_SAMPLES = 10_000


@pytest.fixture(scope="module", autouse=True)
def kernel_cache(tmp_path_factory):
    """One fresh kernel cache directory for this module."""
    folder = tmp_path_factory.mktemp("kernels")
    patch = pytest.MonkeyPatch()
    patch.setenv("REACHOPT_CACHE_DIR", str(folder))
    yield folder
    patch.undo()


def _loop(name: str, dtype: torch.dtype, seed: int = 0) -> tuple[ro.ClosedLoop, ro.Box]:
    return perturbed_problem(name, seed, dtype)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach(), b.detach()
    return float((a - b).abs().max() / (1.0 + b.abs().max()))


def _loss(tube) -> torch.Tensor:
    return sum(b.width.sum() + b.width[:2].prod() + (b.center - 0.3).norm() for b in tube[1:])


@pytest.mark.parametrize(("dtype", "tol"), [(torch.float64, 1e-12), (torch.float32, 1e-6)], ids=["f64", "f32"])
def test_compiled_boxes_and_gradients_equal_eager_and_reference(dtype, tol):
    loop, x0 = _loop("double-integrator", dtype)
    params = list(loop.controller.parameters())
    results = {}
    for label, method in (("reference", CROWN(fast=False)), ("eager", CROWN(fast=True)),
                          ("compiled", CROWN(compile=True))):
        tube = ro.reach(loop, x0, 5, method=method)
        results[label] = (tube, torch.autograd.grad(_loss(tube), params))
    grad_tol = 1e-10 if dtype == torch.float64 else 1e-4
    for label in ("eager", "reference"):
        for a, b in zip(results["compiled"][0], results[label][0], strict=True):
            assert _rel(a.lower, b.lower) <= tol and _rel(a.upper, b.upper) <= tol
        for g_c, g_ref in zip(results["compiled"][1], results[label][1], strict=True):
            assert _rel(g_c, g_ref) <= grad_tol


def test_compiled_kernels_are_reused_across_updates_and_loops(kernel_cache):
    loop, x0 = _loop("double-integrator", torch.float64)
    ro.reach(loop, x0, 3, method=CROWN(compile=True))
    (engine,) = loop.graph.cache["fast_crown"].values()
    kernels = engine.kernels(1)
    with torch.no_grad():
        loop.controller[0].weight.mul_(0.5)  # parameters are inputs: same kernels, new values
    again = ro.reach(loop, x0, 3, method=CROWN(compile=True))
    fresh = ro.reach(loop, x0, 3, method=CROWN(fast=False))
    assert _rel(again[-1].upper, fresh[-1].upper) <= 1e-12
    assert engine.kernels(1) is kernels and len(engine._kernels) == 1
    assert cache_dir() == kernel_cache and all(p.parent == kernel_cache and p.exists() for p in kernels.paths)
    other, _ = _loop("double-integrator", torch.float64, seed=5)  # another loop of the same structure
    reused = FastCrown(other.graph, torch.float64, "cpu", compile=True).kernels(1)
    assert reused.loaded and reused.paths == kernels.paths


def test_kernel_outputs_survive_later_calls_and_inputs_are_untouched():
    """Outputs are the caller's (a stack-allocating kernel's own output buffers are reused by its next call): the
    residuals of step t stay valid for its backward."""
    loop, x0 = _loop("double-integrator", torch.float64)
    engine = FastCrown(loop.graph, torch.float64, "cpu", compile=True)
    kernels = engine.kernels(1)
    theta = engine.parameters()[0].detach()
    lo, up = x0.lower[None].clone(), x0.upper[None].clone()
    first = kernels.forward(theta, lo, up)
    kept = [t.clone() for t in (first[0], first[1], *first[2])]
    kernels.forward(theta, 0.5 * lo, 0.5 * up)
    assert all(torch.equal(a, b) for a, b in zip(kept, (first[0], first[1], *first[2]), strict=True))
    g, acc = torch.ones_like(first[0]), torch.zeros_like(theta)
    out = kernels.vjp(first[2], theta, lo, up, g, g, acc)
    again = kernels.vjp(first[2], theta, lo, up, g, g, acc)
    assert all(torch.equal(a, b) for a, b in zip(out, again, strict=True))
    assert bool((acc == 0).all()) and torch.equal(lo, x0.lower[None]) and torch.equal(up, x0.upper[None])


def test_heap_buffers_beyond_the_stack_limit_give_the_same_boxes(monkeypatch):
    """A kernel whose buffers exceed ``STACK_BYTES`` keeps them on the heap (one memory pool); same boxes, and
    Inductor's own CPU wrapper is what other compiles get after either kind of compilation."""
    from torch._inductor.codegen import common

    import reachopt.bounds.compiled as compiled
    from reachopt.bounds import inductor_patches

    loop, x0 = _loop("double-integrator", torch.float64, seed=3)
    stacked = FastCrown(loop.graph, torch.float64, "cpu", compile=True).kernels(2)
    wrapper = common.get_wrapper_codegen_for_device("cpu", cpp_wrapper=True)
    monkeypatch.setattr(compiled, "STACK_BYTES", 0)
    heap = FastCrown(loop.graph, torch.float64, "cpu", compile=True).kernels(2)
    assert heap.paths != stacked.paths  # the limit is part of the kernel key
    assert common.get_wrapper_codegen_for_device("cpu", cpp_wrapper=True) is wrapper  # installed once
    assert inductor_patches._ACTIVE.get() is None  # nothing left in effect: other compiles get Inductor's wrapper
    engine = FastCrown(loop.graph, torch.float64, "cpu")
    theta = FastCrown(loop.graph, torch.float64, "cpu", compile=True).parameters()[0].detach()
    lo = torch.stack([x0.lower, 0.5 * (x0.lower + x0.upper)])
    up = torch.stack([0.5 * (x0.lower + x0.upper), x0.upper])
    ref = engine.forward(engine.parameters(), lo, up)
    for kernels in (stacked, heap):
        out = kernels.forward(theta, lo, up)
        assert _rel(out[0], ref[0]) <= 1e-12 and _rel(out[1], ref[1]) <= 1e-12


def test_a_failing_compile_worker_leaves_the_forward_to_this_process(monkeypatch):
    """The forward kernel is compiled by a second process when there are two cores; if that process fails, this
    one compiles it, says so, and gives the same boxes (``REACHOPT_PARALLEL_COMPILE=0`` turns it off)."""
    from reachopt.bounds import compile_worker

    monkeypatch.setenv("REACHOPT_PARALLEL_COMPILE", "0")
    assert not compile_worker.parallel_enabled()
    monkeypatch.delenv("REACHOPT_PARALLEL_COMPILE")
    monkeypatch.setattr(compile_worker, "parallel_enabled", lambda: True)
    monkeypatch.setattr(compile_worker.sys, "executable", "/bin/false")  # the child starts and exits with 1
    loop, x0 = _loop("double-integrator", torch.float64, seed=4)
    with pytest.warns(RuntimeWarning, match="second process .* failed: it exited with status 1"):
        kernels = FastCrown(loop.graph, torch.float64, "cpu", compile=True).kernels(3)
    assert all(p.exists() for p in kernels.paths) and not kernels.loaded
    engine = FastCrown(loop.graph, torch.float64, "cpu")
    theta = FastCrown(loop.graph, torch.float64, "cpu", compile=True).parameters()[0].detach()
    lo = x0.lower.expand(3, -1).clone()
    up = lo + x0.width * torch.tensor([[1.0], [0.5], [0.25]], dtype=torch.float64)
    ref, out = engine.forward(engine.parameters(), lo, up), kernels.forward(theta, lo, up)
    assert _rel(out[0], ref[0]) <= 1e-12 and _rel(out[1], ref[1]) <= 1e-12


def test_kernel_key_changes_with_what_the_kernels_depend_on():
    loop, _ = _loop("double-integrator", torch.float64)
    engine = FastCrown(loop.graph, torch.float64, "cpu", compile=True)
    key = kernel_key(engine.plan, engine.layout, torch.float64, torch.device("cpu"), 1)
    assert key == kernel_key(engine.plan, engine.layout, torch.float64, torch.device("cpu"), 1)
    assert key != kernel_key(engine.plan, engine.layout, torch.float32, torch.device("cpu"), 1)
    assert key != kernel_key(engine.plan, engine.layout, torch.float64, torch.device("cpu"), 4)
    bigger, _ = REACH_PROBLEMS["double-integrator"].build(seed=0, dtype=torch.float64)
    bigger = ro.ClosedLoop(bigger.system, ro.policies.MLP(2, [10, 6], 1, init="glorot").double())
    wide = FastCrown(bigger.graph, torch.float64, "cpu", compile=True)
    assert key != kernel_key(wide.plan, wide.layout, torch.float64, torch.device("cpu"), 1)


def test_a_second_process_loads_the_kernels_from_disk(kernel_cache, tmp_path):
    """... without building anything, also when Inductor's own (default, temporary) cache is gone."""
    loop, x0 = _loop("double-integrator", torch.float64)
    ro.reach(loop, x0, 2, method=CROWN(compile=True))  # compiled (or loaded) here
    assert (kernel_cache / "inductor").is_dir()  # Inductor's libraries are kept next to the kernels
    code = textwrap.dedent("""
        import torch
        import torch._inductor.cpp_builder as builder
        import reachopt as ro
        from reachopt.bounds.fast import FastCrown
        from reachopt.verifiers.core import CROWN
        from reachopt.workflows.reach_problems import REACH_PROBLEMS
        builds = []
        build = builder.CppBuilder.build
        def counted(self, *args, **kwargs):  # libraries built (not the header's preprocessing)
            builds.extend([1] if self.get_target_file_path().endswith(".so") else [])
            return build(self, *args, **kwargs)
        builder.CppBuilder.build = counted
        loop, x0 = REACH_PROBLEMS["double-integrator"].build(seed=9, dtype=torch.float64)
        print(FastCrown(loop.graph, torch.float64, "cpu", compile=True).kernels(1).loaded)
        tube = ro.reach(loop, x0, 2, method=CROWN(compile=True))
        print(len(builds), bool(torch.isfinite(tube[-1].upper).all()))
    """)
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "empty-inductor-cache")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    loaded, built = out.stdout.strip().splitlines()[-2:]
    assert loaded == "True"
    assert built == "0 True"  # no C++ compiled: neither the kernels' libraries nor instruction-set probes


@pytest.mark.parametrize("name", ["double-integrator", "pendulum"])
@pytest.mark.parametrize("partition", [None, (3, 3)], ids=["one-box", "9-cells"])
def test_compiled_path_is_sound(name, partition):
    """No sampled trajectory (10^4 plus every corner) leaves a compiled box (float64); with 9 cells the kernels
    take the path of partitions (``MANY_BOXES``: larger products by BLAS), and the box is the cells' hull."""
    loop, x0 = _loop(name, torch.float64, seed=8)
    horizon = 3
    traj = ro.simulate(loop, x0, horizon, N_SAMPLES, generator=torch.Generator().manual_seed(8),
                       include_corners=True)
    tube = ro.reach(loop, x0, horizon, method=CROWN(compile=True), partition=partition)
    for t, box in enumerate(tube):
        tol = 1e-9 * (1.0 + float(torch.maximum(box.lower.abs(), box.upper.abs()).max().detach()))
        assert bool(box.detach().contains(traj[t], tol=tol).all()), f"{name}: a trajectory escapes R_{t}"


def test_compile_needs_the_fast_path():
    with pytest.raises(ro.errors.ConfigError, match="fast"):
        CROWN(compile=True, fast=False)


def test_factored_coefficients_compile_to_the_eager_boxes_and_gradients(monkeypatch):
    """Kernels of a partition with the factored coefficients of large batches (forced for a small loop)."""
    from reachopt.bounds import plan as plan_module

    monkeypatch.setattr(plan_module, "FACTORED_MIN", 0)
    monkeypatch.setenv("REACHOPT_PARALLEL_COMPILE", "0")  # a second process would not see the patched threshold
    loop, x0 = _loop("double-integrator", torch.float64, seed=5)
    params = list(loop.controller.parameters())
    results = []
    for method in (CROWN(fast=False), CROWN(fast=True), CROWN(compile=True)):
        tube = ro.reach(loop, x0, 3, method=method, partition=(3, 3))
        loss = _loss(tube) + sum(c.width.sum() for c in tube.cells[1:])
        results.append((tube, torch.autograd.grad(loss, params)))
    compiled, g_compiled = results[-1]
    for tube, grads in results[:-1]:  # the reference, and the eager fast path (factored too)
        for a, b in zip(compiled.cells, tube.cells, strict=True):
            assert _rel(a.lower, b.lower) <= 1e-12 and _rel(a.upper, b.upper) <= 1e-12
        for a, b in zip(g_compiled, grads, strict=True):
            assert _rel(a, b) <= 1e-10
