"""Our Inductor patches: installed once, in effect only inside ``ours``, and each still needed by this torch.

Every ``test_*_still_needed`` test checks that the installed torch still has the behaviour its patch works around:
when one fails after a torch upgrade, that patch (and the test) can be removed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
from unittest import mock

import pytest
import sympy
import torch

from reachopt.bounds import inductor_patches as patches
from reachopt.bounds.inductor_patches import Settings, installed, ours


def test_every_patch_installs_once_under_concurrent_first_use(monkeypatch):
    calls = []
    monkeypatch.setattr(patches, "_INSTALLED", {})
    monkeypatch.setattr(patches, "PATCHES", {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")})
    threads = [threading.Thread(target=installed) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(calls) == ["a", "b"] and installed() == {"a": True, "b": True}


def test_a_patch_that_does_not_fit_warns_and_the_others_apply(monkeypatch):
    def broken():
        raise AttributeError("module has no attribute 'moved'")

    monkeypatch.setattr(patches, "_INSTALLED", {})
    monkeypatch.setattr(patches, "PATCHES", {"broken": broken, "fine": lambda: None})
    with pytest.warns(RuntimeWarning, match="'broken' does not fit torch .*moved"):
        state = installed()
    assert state == {"broken": False, "fine": True}


def test_every_patch_fits_the_installed_torch():
    assert installed() == dict.fromkeys(patches.PATCHES, True)


def test_settings_are_per_context_and_inductor_is_unchanged_outside():
    from torch._inductor import cpu_vec_isa

    with ours(Settings(on_stack=True)):
        inner = patches._ACTIVE.get()
        result = []
        thread = threading.Thread(target=lambda: result.append(patches._ACTIVE.get()))
        thread.start()
        thread.join()
    assert inner == Settings(on_stack=True) and result == [None] and patches._ACTIVE.get() is None
    assert cpu_vec_isa.valid_vec_isa_list() == cpu_vec_isa.valid_vec_isa_list.__wrapped__()


def test_vector_isa_inside_ours_is_the_reported_one_unprobed():
    from torch._inductor import cpu_vec_isa

    capability = torch.backends.cpu.get_cpu_capability()
    with ours():
        isas = cpu_vec_isa.valid_vec_isa_list()
        picked = cpu_vec_isa.pick_vec_isa()
    if capability in ("AVX512", "AVX2"):
        assert len(isas) == 1 and bool(isas[0]) and str(picked) == capability.lower()
        assert picked.nelements(torch.float32) == {"AVX512": 16, "AVX2": 8}[capability]
    else:  # any other CPU keeps Inductor's own choice
        assert isas == cpu_vec_isa.valid_vec_isa_list.__wrapped__()


def test_vector_isa_still_needed(tmp_path):
    """Inductor still builds test programs to choose the instruction set (in a fresh cache)."""
    code = textwrap.dedent("""
        import torch._inductor.cpp_builder as builder
        from torch._inductor import cpu_vec_isa
        builds = []
        build = builder.CppBuilder.build
        def counted(self, *args, **kwargs):
            builds.append(1)
            return build(self, *args, **kwargs)
        builder.CppBuilder.build = counted
        cpu_vec_isa.valid_vec_isa_list()
        print(len(builds))
    """)
    if torch.backends.cpu.get_cpu_capability() not in ("AVX512", "AVX2"):
        pytest.skip("the patch applies to AVX512 and AVX2 CPUs only")
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert int(out.stdout.split()[-1]) > 0


def test_stack_wrapper_inside_ours_only(monkeypatch):
    from torch._inductor.codegen import common
    from torch._inductor.codegen.cpp_wrapper_cpu_array_ref import CppWrapperCpuArrayRef

    installed()
    wrapper = common.get_wrapper_codegen_for_device("cpu", cpp_wrapper=True)
    monkeypatch.setattr(CppWrapperCpuArrayRef, "create", staticmethod(lambda *args: "stack"))
    monkeypatch.setattr(wrapper.default, "create", staticmethod(lambda *args: "default"))
    with ours(Settings(on_stack=True)):
        assert wrapper.create(False, None, None) == "stack"
    with ours(Settings(on_stack=False)):
        assert wrapper.create(False, None, None) == "default"
    assert wrapper.create(False, None, None) == "default"
    assert wrapper.supports_caching == wrapper.default.supports_caching


def test_stack_wrapper_still_needed():
    """Inductor's JIT C++ wrapper for the CPU still never allocates buffers on the stack."""
    from torch._inductor.codegen import common
    from torch._inductor.codegen.cpp_wrapper_cpu_array_ref import CppWrapperCpuArrayRef

    installed()
    default = common.get_wrapper_codegen_for_device("cpu", cpp_wrapper=True).default
    assert not issubclass(default, CppWrapperCpuArrayRef)


def _symbols():
    return tuple(sympy.Symbol(name, integer=True, nonnegative=True) for name in ("x1", "x0"))


def test_vector_strides_inside_ours_are_inductors():
    """The strides Inductor's vectoriser reads are those of its own analysis, on indices of the kinds our kernels
    have (affine, products of sums, divisions and remainders of the loop variable)."""
    from torch._inductor import sizevars
    from torch.utils._sympy.functions import FloorDiv, ModularIndexing

    x, y = _symbols()
    indices = [16 * y + x, 2 * (x + 3 * y), ModularIndexing(x, 1, 32) + 32 * FloorDiv(x, 32), FloorDiv(x, 16),
               3 * ModularIndexing(x, 4, 8) + y, ModularIndexing(x, 1, 6) + 6 * y, 24 * FloorDiv(x, 8) + 5]
    installed()
    expected = [sizevars.stride_at(sizevars.simplify_index_in_vec_range(i, x, 16), x) for i in indices]
    with ours():
        found = [sizevars.stride_at(sizevars.simplify_index_in_vec_range(i, x, 16), x) for i in indices]
    assert found == expected and expected[:3] == [1, 2, 1]


def test_vector_strides_still_needed():
    """Inductor's vector-range rewrite still calls sympy's general ``simplify`` (our variant does not)."""
    from torch._inductor import sizevars
    from torch.utils._sympy.functions import FloorDiv

    x, y = _symbols()
    installed()
    with mock.patch("sympy.simplify", wraps=sympy.simplify) as simplify:
        sizevars.simplify_index_in_vec_range.__wrapped__.__wrapped__(2 * FloorDiv(x, 32) + y, x, 16)
        called = simplify.call_count
        with ours():
            sizevars.simplify_index_in_vec_range(3 * FloorDiv(x, 64) + y, x, 16)
    assert called > 0 and simplify.call_count == called


def _product_nodes(*shapes):
    graph = torch.fx.Graph()
    nodes = [graph.placeholder(f"m{i}") for i in range(len(shapes))]
    for node, shape in zip(nodes, shapes, strict=True):
        node.meta["val"] = torch.empty(shape)
    return nodes


def test_small_products_inside_ours_use_our_limits():
    from torch._inductor.fx_passes import decompose_mem_bound_mm as small_mm

    installed()
    mm, bmm = _product_nodes((16, 64), (64, 32)), _product_nodes((4, 16, 64), (4, 64, 32))
    with ours(Settings(inline_rows=16, inline_columns=64)):
        assert small_mm.should_decompose_mm(*mm) and small_mm.should_decompose_bmm(*bmm)
        assert not small_mm.should_decompose_mm(*_product_nodes((17, 64), (64, 32)))
        assert not small_mm.should_decompose_mm(*_product_nodes((16, 65), (65, 32)))
    from torch._inductor import config

    with config.patch(post_grad_fusion_options={"decompose_mm_pass": {}}):  # outside: Inductor's own limits
        assert not small_mm.should_decompose_mm(*mm) and not small_mm.should_decompose_mm.__wrapped__(*mm)


def test_small_products_still_needed():
    """Inductor still reads its CPU product limits once, at import: a compile's options do not change them."""
    from torch._inductor import config
    from torch._inductor.fx_passes import decompose_mem_bound_mm as small_mm

    installed()
    mm = _product_nodes((16, 64), (64, 32))
    limits = {"cpu_max_first_dimension_decomposition": 8192, "cpu_max_other_dimension_decomposition": 256}
    with config.patch(post_grad_fusion_options={"decompose_mm_pass": limits}):
        assert not small_mm.should_decompose_mm.__wrapped__(*mm)
