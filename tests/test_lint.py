"""ruff, configured in pyproject.toml ([tool.ruff]), passes on the whole repository."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_passes_on_the_repo():
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", str(ROOT)], capture_output=True,
                       text=True, timeout=300, cwd=ROOT, check=False)
    assert r.returncode == 0, r.stdout + r.stderr


def test_ruff_configuration_is_the_projects():
    """The check above runs the rule set pyproject.toml declares (pyflakes + pycodestyle errors at least)."""
    import tomllib

    lint = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["ruff"]["lint"]
    assert {"F", "E9"} <= set(lint["select"])
