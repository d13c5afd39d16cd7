"""The Mitsuba/Dr.Jit variant: chosen here and nowhere else.

``llvm_ad_rgb`` (Dr.Jit's LLVM backend on the CPU) is the default; ``--variant`` on the CLI or
``DRNERF_VARIANT`` in the environment selects another (e.g. ``cuda_ad_rgb``). Library code uses
the variant's types through ``mi.Float``, ``mi.TensorXf``, ... so the same code runs on CUDA.
"""
from __future__ import annotations

import contextlib
import os

from drnerf import _llvm
from drnerf.errors import UserError, interrupted

DEFAULT_VARIANT = "llvm_ad_rgb"
ENV_VAR = "DRNERF_VARIANT"
#: Worker threads of Dr.Jit's LLVM backend (unset: all cores). With 1 thread training is
#: bitwise reproducible run to run; with more, floating-point sums that the threads split
#: (reverse-mode scatter-adds into the hash table, reductions) add up in a varying order.
THREADS_ENV_VAR = "DRNERF_THREADS"


def requested_variant(name: str | None = None) -> str:
    """The variant to use: ``name`` if given, else ``$DRNERF_VARIANT``, else the default."""
    return name or os.environ.get(ENV_VAR) or DEFAULT_VARIANT


def set_variant(name: str | None = None) -> str:
    """Select the Mitsuba variant (the only ``mi.set_variant`` call in drnerf) and return it.

    Raises :class:`UserError` for an unknown or unavailable variant, or when the LLVM backend
    has no usable libLLVM. Calling again with the active variant is a no-op.
    """
    import mitsuba as mi

    variant = requested_variant(name)
    if variant not in mi.variants():
        raise UserError(f"unknown variant {variant!r}: choose one of {', '.join(mi.variants())} "
                        f"(--variant or ${ENV_VAR})")
    if not variant.endswith("_ad_rgb") and not variant.endswith("_ad_spectral"):
        what = "is not an RGB or spectral autodiff variant" if "_ad_" in variant else \
            "has no autodiff"
        raise UserError(f"variant {variant!r} {what}: drnerf needs one such as llvm_ad_rgb "
                        "or cuda_ad_rgb")
    if mi.variant() == variant:
        return variant
    _check_backend(variant)
    try:
        mi.set_variant(variant)
    except Exception as exc:  # e.g. cuda_ad_rgb without a GPU
        if interrupted(exc):         # Ctrl-C while Mitsuba imported its variant
            raise KeyboardInterrupt from None
        raise UserError(f"variant {variant!r} cannot be used here: {str(exc).splitlines()[0]}") \
            from None
    _after_variant_set()
    _set_threads()
    return variant


def _set_threads() -> None:
    import drjit as dr

    value = os.environ.get(THREADS_ENV_VAR)
    if not value:
        return
    if not value.isdigit() or int(value) < 1:
        raise UserError(f"${THREADS_ENV_VAR}={value!r}: give a positive number of threads")
    dr.set_thread_count(int(value))


@contextlib.contextmanager
def loading_threads():
    """At least 2 Dr.Jit worker threads while Mitsuba loads a scene, then the previous count.

    With a single worker thread (``$DRNERF_THREADS=1``) Mitsuba 3.9 never returns from loading
    a scene with an ``envmap`` emitter (the call waits with the CPU idle); with 2 it loads."""
    import drjit as dr

    n = dr.thread_count()
    if n >= 2:
        yield
        return
    dr.set_thread_count(2)
    try:
        yield
    finally:
        dr.set_thread_count(n)


def ensure_expand_threshold(n_entries: int) -> None:
    """Raise Dr.Jit's expand threshold above ``n_entries`` (never lower it): the one place
    drnerf changes it.

    Reverse-mode gathers from a hash table become scatter-adds into it; Dr.Jit expands a
    target array into one private copy per thread (no atomics) only when it has fewer entries
    than this threshold (default 2^20). For the fast field's 2^22-entry table the expanded
    scatter-add made a training step 1.42x faster (127 vs 181 ms at 65k samples, measured with
    scripts/bench_hashgrid.py). :class:`drnerf.hashgrid.HashGridField` calls this for its
    table; the setting is global to the process.
    """
    import drjit as dr

    if dr.expand_threshold() <= n_entries:
        dr.set_expand_threshold(1 << int(n_entries).bit_length())


def _check_backend(variant: str) -> None:
    import drjit as dr

    if variant.startswith("llvm"):
        if not dr.has_backend(dr.JitBackend.LLVM):
            raise UserError(f"Dr.Jit found no usable libLLVM for {variant}: {_llvm.INSTALL_HINT}")
        major = dr.detail.llvm_version()[0]
        if major < _llvm.MIN_LLVM_MAJOR:
            raise UserError(f"Dr.Jit loaded libLLVM {major}, which crashes in drnerf's kernels: "
                            f"{_llvm.INSTALL_HINT}")
    elif variant.startswith("cuda") and not dr.has_backend(dr.JitBackend.CUDA):
        raise UserError(f"variant {variant!r} needs a CUDA GPU and driver, and none was found: "
                        "use llvm_ad_rgb")


def _after_variant_set() -> None:
    """Hooks that need an active variant (plugin registration) run here."""
    import importlib
    import importlib.util

    if importlib.util.find_spec("drnerf.integrator") is not None:
        importlib.import_module("drnerf.integrator").register()


def llvm_info() -> dict:
    """Which libLLVM Dr.Jit uses: path, where it came from, version (None if not loaded)."""
    import drjit as dr

    version = None
    if dr.has_backend(dr.JitBackend.LLVM):
        version = ".".join(str(v) for v in dr.detail.llvm_version())
    return {"path": os.environ.get(_llvm.ENV_VAR) or "(system search)",
            "source": _llvm.source, "version": version}
