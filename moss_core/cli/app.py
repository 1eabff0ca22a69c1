"""The `moss` command: the core commands, then every registered command plugin.

The core owns ``build``, ``list``, ``train``, ``export`` and ``features`` (they need no simulator).  Every other
command family comes from the ``moss.commands`` entry-point group of the registry: each
entry is a ``register(app: typer.Typer)`` callable (moss's own ``collect``/``eval`` and
``experiment`` register this way from ``moss_plugins.sim``).  A command plugin that fails to
import, or whose ``register`` raises, is recorded as a registry failure: the other commands
still work, ``moss list`` reports it, and a command it would have added is refused with one
line naming the plugin and its error.
"""

from __future__ import annotations

import sys

import typer

from moss_core.cli import build as _build
from moss_core.cli import export as _export
from moss_core.cli import features as _features
from moss_core.cli import train as _train
from moss_core.cli.errors import fail
from moss_core.registry import REGISTRY, RegistryError

app = typer.Typer(
    name="moss",
    help="MoSS: give a pretrained VLA action expert physical senses.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

CORE_COMMANDS = (_build.register, _train.register, _export.register, _features.register)


def register_commands(app: typer.Typer) -> None:
    """Add the core commands, then each registered command plugin (a broken one is skipped and recorded)."""
    for register in CORE_COMMANDS:
        register(app)
    try:
        plugins = REGISTRY.entries("commands")
    except RegistryError:  # e.g. two packages claiming one name: `moss list` reports it
        return
    for entry in plugins:
        try:
            if not callable(entry.obj):
                raise TypeError(f"{entry.target} is not a register(app) callable")
            entry.obj(app)
        except Exception as exc:  # one broken command plugin must not take `moss` down
            REGISTRY.record_failure("commands", entry.name, exc)


def command_names(app: typer.Typer) -> set[str]:
    return {info.name or typer.main.get_command_name(info.callback.__name__) for info in app.registered_commands}


register_commands(app)


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        refuse_commands_of_broken_plugins(args)
    except typer.Exit as exc:  # raised outside typer's own handling
        raise SystemExit(exc.exit_code) from None
    app(args=args)


def refuse_commands_of_broken_plugins(args: list[str]) -> None:
    """An unknown command while a command plugin failed: one line naming the plugin and its error."""
    first = next((a for a in args if not a.startswith("-")), None)
    if first is not None and first not in command_names(app):
        try:
            broken = REGISTRY.failures("commands")
        except RegistryError as exc:
            fail(str(exc))
        if broken:
            why = "; ".join(f"command plugin '{f.name}' from package {f.package} failed to load: {f.error}"
                            for f in broken)
            fail(f"unknown command '{first}' (known: {', '.join(sorted(command_names(app)))}); {why}")
