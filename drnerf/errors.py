"""The one exception type for user mistakes, and how a command reports it.

Raise :class:`UserError` (a ``ValueError``) for bad input: a wrong path, a corrupt file, a
nonsense number. The message names the input, the bad value and the fix. The CLI (and every
script under ``scripts/``, through :func:`exit_status`) prints it as one line and exits with
status 2; library users can catch it as ``ValueError``.
"""
from __future__ import annotations

import errno
import sys

#: Errors of the file system that a wrong path given by the user raises.
PATH_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)

#: ``OSError`` numbers of a place that cannot be written, however the path is right: a
#: read-only file system (a mounted share, a snapshot), a full disk or quota.
FULL_OR_READ_ONLY = {errno.EROFS, errno.ENOSPC, errno.EDQUOT}


class UserError(ValueError):
    """Bad input from the user: printed as one line by the CLI, exit status 2."""


def exit_status(fn, prog: str) -> int:
    """Run ``fn()`` and return the process exit status: its return value (None: 0), or 2 with
    one line ``<prog>: error: <message>`` on stderr for a :class:`UserError` or a missing or
    unreadable file, or a read-only or full file system, 0 for a closed pipe (``... | head``),
    130 for Ctrl-C. Other exceptions (bugs) propagate with their traceback."""
    try:
        return int(fn() or 0)
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except PATH_ERRORS as exc:
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"{prog}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0
    except OSError as exc:
        if exc.errno not in FULL_OR_READ_ONLY:
            raise
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"{prog}: error: {exc.strerror or exc}{where} (write elsewhere, or free space)",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if not interrupted(exc):
            raise
        print(f"{prog}: interrupted", file=sys.stderr)   # Ctrl-C inside an extension
        return 130


def interrupted(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt lies in ``exc``'s chain of causes: a Ctrl-C that reached
    Python inside an extension module comes back wrapped (Dr.Jit raises a RuntimeError from
    the KeyboardInterrupt that stopped a custom operation, ``mi.render`` among them; an
    import, a SystemError "returned a result with an exception set")."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False
