"""The `moss` command.  Each sub-command lives in its own module and registers itself here."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="moss",
    help="MoSS: give a pretrained VLA action expert physical senses.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

# one module per command family; each exposes register(app)
from moss_core.cli import build as _build  # noqa: E402

_build.register(app)
for _name in ("train", "features", "sim", "experiment"):
    try:
        _mod = __import__(f"moss_core.cli.{_name}", fromlist=["register"])
    except ModuleNotFoundError as _exc:  # a command family not written yet
        if _exc.name != f"moss_core.cli.{_name}":
            raise
        continue
    _mod.register(app)


def main() -> None:
    app()
