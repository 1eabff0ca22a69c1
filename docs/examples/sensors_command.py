"""A command plugin: `moss sensors EMBODIMENT` prints what a robot can feel.

A ``moss.commands`` entry point names a ``register(app)`` callable; moss calls it with its
typer app after adding the core commands.
"""

import typer

from moss_core.registry import get_embodiment


def register(app: typer.Typer) -> None:
    """sensors: the physical sensors an embodiment carries"""

    @app.command("sensors")
    def sensors(embodiment: str = typer.Argument(..., help="a registered embodiment name")) -> None:
        """Print each sensor of EMBODIMENT: the modality it feeds, its width and its rate."""
        spec = get_embodiment(embodiment)
        for key, sensor in spec.sensors.items():
            typer.echo(f"{key}  {sensor.dim}-d  {sensor.rate_hz or spec.fps:g} Hz")
