"""The ``drnerf`` command line: a thin argparse front over the library.

Each subcommand lives in ``drnerf/commands/<name>.py`` and provides ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. The CLI sets the variant, calls ``run``
and turns a :class:`~drnerf.errors.UserError` (or a missing/unreadable file) into one line on
stderr and exit status 2. Every subcommand is testable through ``main([...])``.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from drnerf import __version__
from drnerf.errors import UserError, exit_status

#: Subcommands in the order ``drnerf --help`` lists them; each is drnerf.commands.<name>.
COMMANDS = ["info", "demo", "dataset", "train", "render", "eval", "localize", "compare", "fit2d",
            "export", "view"]


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so main() reports every error the same way."""

    def error(self, message):
        raise UserError(f"{message} (see '{self.prog} --help')")


def _available_commands() -> dict:
    modules = {}
    for name in COMMANDS:
        if importlib.util.find_spec(f"drnerf.commands.{name}") is not None:
            modules[name] = importlib.import_module(f"drnerf.commands.{name}")
    return modules


def build_parser() -> argparse.ArgumentParser:
    common = _Parser(add_help=False)
    common.add_argument("--variant", default=argparse.SUPPRESS,
                        help="Mitsuba/Dr.Jit variant (default: $DRNERF_VARIANT or llvm_ad_rgb; "
                             "e.g. cuda_ad_rgb)")
    parser = _Parser(prog="drnerf", parents=[common],
                     description="Neural radiance fields in Dr.Jit with Mitsuba 3 ground truth.")
    parser.add_argument("--version", action="version", version=f"drnerf {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, module in _available_commands().items():
        p = sub.add_parser(name, parents=[common], help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 a threshold failed, 2 bad input)."""

    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()

    def run() -> int:
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return 2
        from drnerf.backend import set_variant
        set_variant(getattr(args, "variant", None))
        return int(args._run(args) or 0)

    return exit_status(run, "drnerf")
