"""The one place CLI errors are turned into `error: ...` (exit 2, no traceback).

Every command wraps its work in ``handled()``.  Known failures are one line:
    - moss errors (RegistryError, SpecError; DatasetError, RecipeError, CheckpointError,
      ObservationError are ValueErrors) and KeyError/ValueError, by their message;
    - OSError (PermissionError, a full disk, a missing file) as ``FILE: reason``.
"""

from __future__ import annotations

import contextlib
import errno
import sys

import typer

from moss_core.extras import MissingExtraError
from moss_core.registry import RegistryError
from moss_core.specs import SpecError

#: exception types whose message is already a complete, user-facing sentence
USER_ERRORS: tuple[type[BaseException], ...] = (RegistryError, SpecError, ValueError, KeyError, OSError,
                                                MissingExtraError)


def fail(message: str, code: int = 2) -> None:
    print(f"error: {message}", file=sys.stderr)
    raise typer.Exit(code)


def os_error_message(exc: OSError) -> str:
    """``FILE: reason`` for an OSError from the system, its own message otherwise."""
    if exc.errno is None or not exc.strerror:
        return str(exc)
    where = f"{exc.filename}: " if exc.filename else ""
    hint = {errno.ENOSPC: " (the disk is full: free space or write elsewhere)",
            errno.EACCES: " (no permission: choose a folder you can write to)",
            errno.EROFS: " (read-only file system)"}.get(exc.errno, "")
    return f"{where}{exc.strerror}{hint}"


def message_of(exc: BaseException) -> str:
    if isinstance(exc, OSError):
        msg = os_error_message(exc)
    elif isinstance(exc, KeyError) and exc.args:
        msg = str(exc.args[0])
    else:
        msg = str(exc)
    msg = msg.strip()
    if len(msg) >= 2 and msg[0] == msg[-1] and msg[0] in "'\"":  # a message wrapped whole in quotes
        msg = msg[1:-1]
    return msg.splitlines()[0] if msg else type(exc).__name__


@contextlib.contextmanager
def handled(*extra: type[BaseException]):
    try:
        yield
    except (USER_ERRORS + extra) as exc:
        fail(message_of(exc))
