"""Recipe files (TOML) shipped as package data; ``path(name)`` finds one by name."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def shipped() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir() if p.name.endswith(".toml"))


def path(name_or_path: str | Path) -> Path:
    """A shipped recipe name (``gr00t_n15_two_stage``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.is_file():
        return p
    res = resources.files(__name__) / f"{Path(str(name_or_path)).stem}.toml"
    if res.is_file():
        return Path(str(res))
    raise FileNotFoundError(f"no recipe '{name_or_path}'; shipped recipes: {', '.join(shipped()) or '(none)'}")
