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
import re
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


#: A value that argparse would take for an option because it starts with '-': an axis
#: (``--up -y``) or a number or list of numbers (``--center -1,0,0``).
_DASHED_VALUE = re.compile(r"-(?:[xyz]|\.?\d.*)")


def glue_dashed_values(parser, argv: list) -> list:
    """``argv`` with ``--opt VALUE`` written ``--opt=VALUE`` where ``--opt`` of the command
    takes one value and VALUE starts with '-' as a negative number or axis does (argparse
    would read it as an option and say the value is missing). Example: ['dataset', 's.xml',
    '--up', '-y'] -> ['dataset', 's.xml', '--up=-y']."""
    commands = next((a.choices for a in parser._actions
                     if isinstance(a, argparse._SubParsersAction)), {})
    name = next((tok for tok in argv if tok in commands), None)
    if name is None:
        return argv
    takes_value = {s for a in commands[name]._actions if a.nargs is None
                   and isinstance(a, (argparse._StoreAction, argparse._AppendAction))
                   for s in a.option_strings}
    out, i = [], 0
    while i < len(argv):
        tok = argv[i]
        if tok in takes_value and i + 1 < len(argv) and _DASHED_VALUE.fullmatch(argv[i + 1]):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 a threshold failed, 2 bad input)."""

    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    argv = glue_dashed_values(parser, argv)

    def run() -> int:
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return 2
        from drnerf.backend import set_variant
        set_variant(getattr(args, "variant", None))
        return int(args._run(args) or 0)

    return exit_status(run, "drnerf")
