"""One-line errors for the CLI: known failures print `error: ...` and exit 2, no traceback."""

from __future__ import annotations

import contextlib
import sys

import typer

from moss_core.extras import MissingExtraError
from moss_core.registry import RegistryError
from moss_core.specs import SpecError

#: exception types whose message is already a complete, user-facing sentence
USER_ERRORS: tuple[type[BaseException], ...] = (RegistryError, SpecError, ValueError, FileNotFoundError, KeyError,
                                                MissingExtraError)


def fail(message: str, code: int = 2) -> None:
    print(f"error: {message}", file=sys.stderr)
    raise typer.Exit(code)


@contextlib.contextmanager
def handled(*extra: type[BaseException]):
    try:
        yield
    except (USER_ERRORS + extra) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        fail(str(msg).splitlines()[0] if str(msg) else type(exc).__name__)
