"""Every change this package makes to Inductor, installed once per process and in effect only for our kernels.

Each patch below replaces one piece of Inductor's CPU code generation with a dispatcher that runs our variant
while one of our kernels compiles or loads ([`ours`][reachopt.bounds.inductor_patches.ours], a context variable
of the calling thread) and Inductor's own code otherwise, so that any other ``torch.compile`` in the process
(e.g. ``IBP(compile=True)``) is untouched. They are installed together, once, under a lock, by the first
[`ours`][reachopt.bounds.inductor_patches.ours]; nothing process-wide is switched per compile. A patch that does
not fit the installed torch (its internals moved) is skipped with a ``RuntimeWarning`` and Inductor's own behaviour
is kept: the kernels stay correct, only their compile or their calls are slower. Each patch has a test
(``tests/test_inductor_patches.py``) that fails once torch no longer needs it. The source of this module is part of
the kernels' cache key ([`kernel_key`][reachopt.bounds.compiled.kernel_key]).

* ``vector_isa``: the CPU's base vector instruction set, unprobed (``_install_vector_isa``);
* ``stack_wrapper``: Inductor's stack-allocating C++ wrapper in its JIT mode (``_install_stack_wrapper``);
* ``vector_strides``: the vector-range index analysis without sympy's ``simplify`` (``_install_vector_strides``);
* ``small_products``: our own size limits for the matrix products Inductor inlines (``_install_small_products``).
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

import torch

__all__ = ["MAX_STACK_BYTES", "Settings", "installed", "ours"]

#: the largest stack arrays a stack-allocating kernel may use (Inductor's own limit, 100 KiB, is raised to it)
MAX_STACK_BYTES = 1 << 20


@dataclass(frozen=True)
class Settings:
    """What our dispatchers do while one of our kernels compiles or loads.

    Attributes:
        on_stack: generate the stack-allocating C++ wrapper (buffers in arrays on the stack, at most
            ``MAX_STACK_BYTES``; the caller has bounded their total).
        inline_rows: matrix products with at most this many rows (and batch entries) ...
        inline_columns: ... and this many columns and inner size become Inductor's fused loops (``None``:
            Inductor's own limits).
    """

    on_stack: bool = False
    inline_rows: int | None = None
    inline_columns: int | None = None


_ACTIVE: ContextVar[Settings | None] = ContextVar("reachopt_inductor_settings", default=None)
_LOCK = threading.Lock()
_INSTALLED: dict[str, bool] = {}


@contextmanager
def ours(settings: Settings | None = None) -> Iterator[dict[str, bool]]:
    """Our patches in effect in this thread (and its context) for the duration: compile or load a kernel inside.

    Installs them on first use; yields which are installed ([`installed`][reachopt.bounds.inductor_patches.installed]).
    """
    state = installed()
    token = _ACTIVE.set(settings or Settings())
    try:
        yield state
    finally:
        _ACTIVE.reset(token)


def installed() -> dict[str, bool]:
    """``{patch name: installed}``, installing every patch the first time (thread-safe, once per process)."""
    with _LOCK:
        if not _INSTALLED:
            _INSTALLED.update(_apply(PATCHES))
        return dict(_INSTALLED)


def _apply(patches: dict[str, Callable[[], None]]) -> dict[str, bool]:
    """Run each installer; one that fails leaves Inductor's behaviour in place and warns."""
    done = {}
    for name, install in patches.items():
        try:
            install()
            done[name] = True
        except Exception as exc:  # another torch's internals: keep Inductor's own behaviour, and say so
            warnings.warn(f"reachopt: the Inductor patch {name!r} does not fit torch {torch.__version__} "
                          f"({type(exc).__name__}: {exc}); our kernels compile with Inductor's own behaviour there "
                          "(correct, but a slower compile or slower calls)", RuntimeWarning, stacklevel=4)
            done[name] = False
    return done


def _install_vector_isa() -> None:
    """Inductor's CPU vector instruction set taken from the one ATen reports (``AVX512``, ``AVX2``), unprobed.

    Choosing its instruction set, Inductor builds and loads a test library in a child process for each extension
    the CPU has (bf16, VNNI, AMX, AMX-fp16): on a CPU with all of them that is six compiler runs (about 2.5 s) in
    a fresh cache and six child processes in every new process. None of them changes a float32 or float64
    kernel, so for ours the list of instruction sets is the single base set ATen uses (the one in the kernel key,
    [`kernel_key`][reachopt.bounds.compiled.kernel_key]). Any other CPU keeps Inductor's own choice.
    """
    from torch._inductor import cpu_vec_isa

    original = cpu_vec_isa.valid_vec_isa_list
    base = {"AVX512": cpu_vec_isa.VecAVX512, "AVX2": cpu_vec_isa.VecAVX2}
    if not callable(original) or not all(isinstance(cls, type) for cls in base.values()):
        raise TypeError("cpu_vec_isa.valid_vec_isa_list or its instruction-set classes changed")

    def valid_vec_isa_list() -> list:
        chosen = base.get(torch.backends.cpu.get_cpu_capability())
        if _ACTIVE.get() is None or chosen is None:
            return original()
        return [_unprobed(chosen)]

    valid_vec_isa_list.__wrapped__ = original
    cpu_vec_isa.valid_vec_isa_list = valid_vec_isa_list


@functools.cache
def _unprobed(cls: type):
    """An instance of Inductor's instruction-set class ``cls`` that reports itself usable without a test build
    (the base set's own check is already off: ``cpp.vec_isa_ok`` in ``INDUCTOR_OPTIONS``)."""

    class Unprobed(cls):
        def __bool__(self) -> bool:
            return True

    return Unprobed()


def _install_stack_wrapper() -> None:
    """Inductor's stack-allocating C++ wrapper (``CppWrapperCpuArrayRef``) for our kernels with ``on_stack``.

    Inductor offers it to ahead-of-time compiles only; its JIT C++ wrapper (ours) always allocates one tensor per
    buffer. The CPU entry of Inductor's wrapper registry becomes a subclass of its default wrapper whose
    ``create`` builds the stack wrapper for our ``on_stack`` compiles and the default one otherwise; the stack
    wrapper's size limit is raised from 100 KiB to ``MAX_STACK_BYTES`` (it is read by that wrapper only).
    """
    from torch._inductor.codegen import common
    from torch._inductor.codegen import cpp_wrapper_cpu_array_ref as arrayref

    common.init_backend_registration()
    entry = common.device_codegens["cpu"]
    default, stack = entry.cpp_wrapper_codegen, arrayref.CppWrapperCpuArrayRef
    if not (callable(getattr(default, "create", None)) and isinstance(arrayref.MAX_STACK_ALLOCATION_SIZE, int)):
        raise TypeError("Inductor's CPU wrapper registry changed")

    class CpuWrapper(default):  # Inductor reads the class's attributes (``supports_caching``) and calls ``create``
        @staticmethod
        def create(*args, **kwargs):
            settings = _ACTIVE.get()
            return (stack if settings is not None and settings.on_stack else default).create(*args, **kwargs)

    CpuWrapper.default = default
    common.device_codegens["cpu"] = dataclasses.replace(entry, cpp_wrapper_codegen=CpuWrapper)
    arrayref.MAX_STACK_ALLOCATION_SIZE = max(arrayref.MAX_STACK_ALLOCATION_SIZE, MAX_STACK_BYTES)


def _install_vector_strides() -> None:
    """Inductor's vector-range index analysis without sympy's general ``simplify``, for our kernels.

    Choosing how to vectorise each loop, Inductor's C++ code generation rewrites the index of every load and store
    for the vector range (``sizevars.simplify_index_in_vec_range``: divisions of the loop variable by a multiple
    of the vector length become free symbols), calls ``sympy.simplify`` on the result, and then takes its stride,
    which ``stride_at`` simplifies once more on its own. The rewritten index serves this analysis only, never the
    generated code, and sympy's ``simplify`` costs milliseconds per call: about a thousand distinct indices per
    backward kernel took 2-4.5 s of its compile (profiled). Ours rewrite it without that first ``simplify``
    (the same rewrite otherwise); the stride's own simplification is unchanged, so the strides are Inductor's.
    Measured: the generated C++ of the unicycle's and the quadrotor's kernels is byte for byte the same.
    """
    import sympy
    from torch._inductor import sizevars
    from torch.utils._sympy.functions import FloorDiv, ModularIndexing

    original = sizevars.simplify_index_in_vec_range
    if not callable(getattr(original, "__wrapped__", None)) or not callable(sizevars.stride_at_vec_range):
        raise TypeError("sizevars.simplify_index_in_vec_range changed")

    @functools.lru_cache(maxsize=1 << 14)
    def unsimplified(index, var, vec_length: int):
        found = {"div": 0, "mod": 0}

        def free(kind: str):
            found[kind] += 1
            return sympy.Symbol(f"{var}_{kind}_c{found[kind] - 1}")

        def div(divisor):
            return free("div") if sympy.gcd(divisor, vec_length) == vec_length else FloorDiv(var, divisor)

        def mod(divisor, modulus):
            if sympy.gcd(divisor, vec_length) == vec_length:
                return free("mod")
            if divisor == 1 and sympy.gcd(modulus, vec_length) == vec_length:
                return var + free("mod")
            return ModularIndexing(var, divisor, modulus)

        new, d, m = index, sympy.Wild("divisor", integer=True), sympy.Wild("modulus", integer=True)
        if new.has(FloorDiv):
            new = new.replace(FloorDiv(var, d), div)
        if new.has(ModularIndexing):
            new = new.replace(ModularIndexing(var, d, m), mod)
        return unsimplified(new, var, vec_length) if new != index else new

    def simplify_index_in_vec_range(index, var, vec_length: int):
        return (original if _ACTIVE.get() is None else unsimplified)(index, var, vec_length)

    simplify_index_in_vec_range.__wrapped__ = original
    sizevars.simplify_index_in_vec_range = simplify_index_in_vec_range


def _install_small_products() -> None:
    """Our size limits for the CPU matrix products Inductor computes as fused loops instead of BLAS calls.

    Inductor's ``decompose_mm_pass`` reads its limits from ``post_grad_fusion_options`` once, when its module is
    imported, so a compile cannot set them. Its two checks become dispatchers: for our compiles with
    ``inline_rows`` set, a CPU product is inlined when it has at most ``inline_rows`` rows (and batch entries)
    and ``inline_columns`` columns and inner size (Inductor's CPU rule, with our limits); otherwise Inductor's check.
    """
    from torch._inductor.fx_passes import decompose_mem_bound_mm as small_mm

    checks = {name: getattr(small_mm, name) for name in ("should_decompose_bmm", "should_decompose_mm")}
    if not all(callable(check) for check in checks.values()) or not callable(small_mm.is_node_meta_valid):
        raise TypeError("decompose_mem_bound_mm's checks changed")

    def ours_or(name: str, dims: int) -> Callable:
        def check(mat1, mat2) -> bool:
            settings = _ACTIVE.get()
            if settings is None or settings.inline_rows is None:
                return checks[name](mat1, mat2)
            if not (small_mm.is_node_meta_valid(mat1) and small_mm.is_node_meta_valid(mat2)):
                return False
            a, b = mat1.meta["val"], mat2.meta["val"]
            if a.dim() != dims or b.dim() != dims or a.device.type != "cpu" or b.device.type != "cpu":
                return checks[name](mat1, mat2)
            rows, columns = settings.inline_rows, settings.inline_columns
            if dims == 3:  # Inductor's CPU rule for bmm reads the batch sizes only
                return bool(a.shape[0] <= rows and b.shape[0] <= rows)
            return bool(a.shape[0] <= rows and b.shape[0] <= columns and b.shape[1] <= columns)

        check.__wrapped__ = checks[name]
        return check

    small_mm.should_decompose_bmm = ours_or("should_decompose_bmm", 3)
    small_mm.should_decompose_mm = ours_or("should_decompose_mm", 2)


#: the installers, in order
PATCHES: dict[str, Callable[[], None]] = {"vector_isa": _install_vector_isa, "stack_wrapper": _install_stack_wrapper,
                                          "vector_strides": _install_vector_strides,
                                          "small_products": _install_small_products}
