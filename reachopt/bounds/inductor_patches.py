"""Inductor settings changed while one of our kernels is compiled ([reachopt.bounds.compiled][]), each restored after.

Each context manager below replaces one piece of Inductor's CPU code generation for the duration of a compile and
keeps Inductor's own behaviour on a torch whose internals differ (the piece is missing or shaped otherwise). The
source of this module is part of the kernels' cache key ([`kernel_key`][reachopt.bounds.compiled.kernel_key]), so
editing it never loads a kernel compiled under other settings.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["reported_vector_isa", "stack_wrapper", "unsimplified_vector_strides"]


@contextmanager
def stack_wrapper(enabled: bool, limit_bytes: int) -> Iterator[None]:
    """Inductor's stack-allocating C++ wrapper for the CPU while compiling (its default wrapper is restored after).

    Inductor picks its CPU wrapper class once per process; the entry is swapped here for one compilation only, and
    the size limit of its stack arrays raised to ``limit_bytes`` (the caller's own check has already bounded the
    total: ``STACK_BYTES`` in [reachopt.bounds.compiled][]).
    """
    if not enabled:
        yield
        return
    from torch._inductor.codegen import common
    from torch._inductor.codegen import cpp_wrapper_cpu_array_ref as arrayref

    common.init_backend_registration()
    entry, limit = common.device_codegens["cpu"], arrayref.MAX_STACK_ALLOCATION_SIZE
    common.device_codegens["cpu"] = dataclasses.replace(entry, cpp_wrapper_codegen=arrayref.CppWrapperCpuArrayRef)
    arrayref.MAX_STACK_ALLOCATION_SIZE = max(limit, limit_bytes)
    try:
        yield
    finally:
        common.device_codegens["cpu"], arrayref.MAX_STACK_ALLOCATION_SIZE = entry, limit


@contextmanager
def reported_vector_isa() -> Iterator[None]:
    """Inductor's CPU vector instruction set taken from the one ATen reports (``AVX512``, ``AVX2``), unprobed.

    Choosing its instruction set, Inductor builds and loads a test library in a child process for each extension
    the CPU has (bf16, VNNI, AMX, AMX-fp16): on a CPU with all of them that is six compiler runs (about 2.5 s) in
    a fresh cache and six child processes in every new process. None of them changes a float32 or float64
    kernel, so while one of ours is compiled or loaded its list of instruction sets is the single base set ATen
    uses (the one in the kernel key, [`kernel_key`][reachopt.bounds.compiled.kernel_key]). Any other CPU, or a
    torch without these classes, keeps Inductor's own choice.
    """
    try:
        from torch._inductor import cpu_vec_isa
    except ImportError:  # pragma: no cover - torch without Inductor's CPU backend
        yield
        return
    base = {"AVX512": getattr(cpu_vec_isa, "VecAVX512", None), "AVX2": getattr(cpu_vec_isa, "VecAVX2", None)}
    chosen = base.get(torch.backends.cpu.get_cpu_capability())
    original = getattr(cpu_vec_isa, "valid_vec_isa_list", None)
    if chosen is None or original is None:
        yield
        return
    try:
        isa = _unprobed(chosen)
    except Exception:  # pragma: no cover - another torch's class layout: let Inductor probe
        yield
        return
    cpu_vec_isa.valid_vec_isa_list = lambda: [isa]
    try:
        yield
    finally:
        cpu_vec_isa.valid_vec_isa_list = original


@functools.cache
def _unprobed(cls: type):
    """An instance of Inductor's instruction-set class ``cls`` that reports itself usable without a test build
    (the base set's own check is already off: ``cpp.vec_isa_ok`` in ``INDUCTOR_OPTIONS``)."""

    class Unprobed(cls):
        def __bool__(self) -> bool:
            return True

    return Unprobed()


class _SympyWithoutSimplify:
    """The ``sympy`` module as Inductor's ``sizevars`` sees it under
    [`unsimplified_vector_strides`][reachopt.bounds.inductor_patches.unsimplified_vector_strides]: everything but
    ``simplify``, which returns its argument."""

    def __getattr__(self, name: str):
        import sympy

        return getattr(sympy, name)

    @staticmethod
    def simplify(expr, *args, **kwargs):
        return expr


@contextmanager
def unsimplified_vector_strides() -> Iterator[None]:
    """Inductor's vector-range index analysis without sympy's general ``simplify``.

    Choosing how to vectorise each loop, Inductor's C++ code generation rewrites the index of every load and store
    for the vector range (``sizevars.simplify_index_in_vec_range``: divisions of the loop variable by a multiple
    of the vector length become free symbols), calls ``sympy.simplify`` on the result, and then takes its stride,
    which ``stride_at`` simplifies once more on its own. The rewritten index serves this analysis only, never the
    generated code, and sympy's ``simplify`` costs milliseconds per call: about a thousand distinct indices per
    backward kernel took 2-4.5 s of its compile (profiled). Here the rewrite runs without that first
    ``simplify``, with its own cache for this compile only; the stride's own simplification is unchanged. Measured:
    the generated C++ of the unicycle's and the quadrotor's kernels is byte for byte the same with and without
    it.
    """
    try:
        from torch._inductor import sizevars
    except ImportError:  # pragma: no cover - torch without Inductor
        yield
        return
    original = getattr(sizevars, "simplify_index_in_vec_range", None)
    uncached = getattr(original, "__wrapped__", None)
    strides = getattr(sizevars, "stride_at_vec_range", None)
    if uncached is None or not hasattr(sizevars, "sympy") or not hasattr(strides, "cache_clear"):
        yield  # another torch's layout: keep Inductor's analysis
        return
    plain = _SympyWithoutSimplify()

    @functools.cache
    def rewrite(index, var, vec_length):
        saved, sizevars.sympy = sizevars.sympy, plain
        try:
            return uncached(index, var, vec_length)  # its recursion comes back here
        finally:
            sizevars.sympy = saved

    sizevars.simplify_index_in_vec_range = rewrite
    try:
        yield
    finally:
        sizevars.simplify_index_in_vec_range = original
        strides.cache_clear()  # strides found here stay out of later compiles of other code
