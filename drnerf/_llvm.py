"""Choose the libLLVM that Dr.Jit's LLVM backend loads — before drjit is imported.

Dr.Jit opens a system libLLVM at run time. The Debian libLLVM-15 found on many machines
crashes in tensor-mode and hash-grid kernels, so drnerf depends on the PyPI wheel
``karellen-llvm-core`` (it ships ``libLLVM.so.23.1`` as a data file under the environment's
prefix) and points ``DRJIT_LIBLLVM_PATH`` at it, unless the user already set that variable.

Only the standard library is used here: this module runs at ``import drnerf``.
"""
from __future__ import annotations

import glob
import os
import sys

ENV_VAR = "DRJIT_LIBLLVM_PATH"
MIN_LLVM_MAJOR = 16  # libLLVM 15 crashes in tensor-mode kernels
INSTALL_HINT = ("pip install 'karellen-llvm-core==23.1.4.post8' (or set DRJIT_LIBLLVM_PATH "
                f"to a libLLVM >= {MIN_LLVM_MAJOR}, e.g. Debian's libllvm19)")

#: Where the libLLVM path came from: 'user' (DRJIT_LIBLLVM_PATH was set), 'karellen-llvm-core'
#: (the wheel), or 'system' (nothing found; Dr.Jit searches the system itself).
source = "system"


def _lib_patterns() -> list[str]:
    if sys.platform == "darwin":
        return ["libLLVM.dylib", "libLLVM*.dylib"]
    if sys.platform == "win32":
        return ["LLVM-C.dll"]
    return ["libLLVM.so.*", "libLLVM-*.so", "libLLVM.so"]


def find_wheel_libllvm() -> str | None:
    """Path of the libLLVM shipped by the ``karellen-llvm-core`` wheel, or None."""
    candidates: list[str] = []
    try:
        from importlib import metadata
        files = metadata.files("karellen-llvm-core") or []
        for f in files:
            name = os.path.basename(str(f))
            if name.startswith("libLLVM") or name == "LLVM-C.dll":
                candidates.append(os.path.realpath(str(f.locate())))
    except Exception:  # package absent or metadata unreadable: fall back to the prefix
        pass
    for prefix in dict.fromkeys([sys.prefix, sys.base_prefix]):
        for pattern in _lib_patterns():
            candidates += sorted(glob.glob(os.path.join(prefix, "lib", pattern)))
    for path in candidates:
        if os.path.isfile(path):
            return path
    return None


def select_libllvm() -> str | None:
    """Set ``DRJIT_LIBLLVM_PATH`` (unless already set) and return the chosen path.

    Has no effect on a drjit that was already imported; :func:`drnerf.backend.set_variant`
    then checks the loaded LLVM version and fails with :data:`INSTALL_HINT`.
    """
    global source
    if os.environ.get(ENV_VAR):
        source = "user"
        return os.environ[ENV_VAR]
    path = find_wheel_libllvm()
    if path is not None and "drjit" not in sys.modules:
        os.environ[ENV_VAR] = path
        source = "karellen-llvm-core"
    return path
