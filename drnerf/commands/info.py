"""``drnerf info``: versions, the active variant, the libLLVM in use, thread count."""
from __future__ import annotations

import json
import platform

HELP = "Show versions of drnerf, Mitsuba, Dr.Jit and numpy, the variant, libLLVM and threads"


def add_arguments(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print as JSON")


def collect() -> dict:
    """Everything ``drnerf info`` reports, as a dict."""
    import drjit as dr
    import mitsuba as mi
    import numpy as np

    from drnerf import __version__
    from drnerf.backend import llvm_info

    return {
        "drnerf": __version__,
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "variant": mi.variant(),
        "libllvm": llvm_info(),
        "threads": dr.thread_count(),
    }


def run(args) -> int:
    info = collect()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    llvm = info.pop("libllvm")
    for key, value in info.items():
        print(f"{key:>8}: {value}")
    print(f"{'libLLVM':>8}: {llvm['version']} ({llvm['path']}; from {llvm['source']})")
    return 0
