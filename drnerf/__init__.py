"""drnerf: neural radiance fields in Dr.Jit, with Mitsuba 3 ground truth.

Importing drnerf does one thing: it chooses the libLLVM that Dr.Jit will load (see
:mod:`drnerf._llvm`). Call :func:`drnerf.backend.set_variant` (the CLI does) before using
any Dr.Jit code.
"""
from drnerf import _llvm

_llvm.select_libllvm()

__version__ = "0.1.0"
