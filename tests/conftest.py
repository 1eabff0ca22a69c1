"""Shared test fixtures.  Tests run on 2 CPU cores: keep torch to one thread per process.

Expensive setups live here so each is paid once per session: ``moss_cli`` runs a `moss`
command in this process (no new interpreter importing torch again), ``plugin_site`` builds
and pip-installs a throwaway plugin package once.  A subprocess stays where the process is
what a test is about: exit codes of the real entry point with plugins installed, import
isolation, concurrency, crash safety.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import traceback
import warnings
from pathlib import Path
from typing import NamedTuple

import pytest
import torch

torch.set_num_threads(1)
os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "examples"
if str(EXAMPLES) not in sys.path:
    sys.path.insert(0, str(EXAMPLES))


@pytest.fixture
def tiny_expert():
    """The documented user-defined expert (docs/examples/tiny_expert.py), registered at runtime."""
    from tiny_expert import TinyExpert

    from moss_core.registry import REGISTRY

    REGISTRY.register("experts", "tiny", TinyExpert, package="docs-example")
    yield TinyExpert
    REGISTRY.unregister("experts", "tiny")


# -- `moss ...` in this process ------------------------------------------------------------------
class CliResult(NamedTuple):
    """What ``subprocess.run(["moss", ...], capture_output=True, text=True)`` would give."""

    returncode: int
    stdout: str
    stderr: str


#: the warning filters of a plain `python` process (pytest turns DeprecationWarnings on)
PYTHON_IGNORES = (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning)


def run_moss_in_process(*args: str) -> CliResult:
    """`moss ARGS` through the console script's own function (moss_core.cli.app:main), in this process.

    stdout/stderr are captured as a process's would be: warnings the command raises are written
    to stderr (as Python prints them), an uncaught exception prints its traceback and exits 1.
    """
    from typer.testing import CliRunner

    from moss_core.cli.app import main

    with CliRunner().isolation() as (out, err, _), warnings.catch_warnings(record=True) as caught:
        warnings.resetwarnings()
        warnings.simplefilter("default")
        for category in PYTHON_IGNORES:
            warnings.filterwarnings("ignore", category=category)
        code = 0
        try:
            main(list(args))
        except SystemExit as exc:
            if exc.code is None or isinstance(exc.code, int):
                code = exc.code or 0
            else:
                print(exc.code, file=sys.stderr)
                code = 1
        except Exception:
            traceback.print_exc()
            code = 1
        for w in caught:
            sys.stderr.write(warnings.formatwarning(w.message, w.category, w.filename, w.lineno, w.line))
        sys.stdout.flush()
        sys.stderr.flush()
        return CliResult(code, out.getvalue().decode(), err.getvalue().decode())


@pytest.fixture
def moss_cli():
    """``moss_cli("build", "--modalities", "torque")`` -> CliResult (returncode, stdout, stderr), in-process."""
    return run_moss_in_process


# -- throwaway plugin packages, installed for real ---------------------------------------------
def make_plugin(root: Path, dist: str, module: str, entry_points: dict[str, dict[str, str]], source: str) -> Path:
    """A one-module project at root/dist with the given entry points -> its folder."""
    pkg = root / dist
    (pkg / module).mkdir(parents=True)
    (pkg / module / "__init__.py").write_text(textwrap.dedent(source))
    eps = "\n".join(
        f'[project.entry-points."{group}"]\n' + "\n".join(f'{k} = "{v}"' for k, v in items.items())
        for group, items in entry_points.items()
    )
    (pkg / "pyproject.toml").write_text(textwrap.dedent(f"""\
        [build-system]
        requires = ["setuptools"]
        build-backend = "setuptools.build_meta"
        [project]
        name = "{dist}"
        version = "0.0.1"
        [tool.setuptools]
        packages = ["{module}"]
        """) + eps + "\n")
    return pkg


def pip_install(pkg: Path, target: Path) -> Path:
    """pip-install one project folder into ``target`` (no network, no build isolation) -> target."""
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
         "--disable-pip-version-check", "--target", str(target), str(pkg)],
        check=True, capture_output=True, timeout=300,
    )
    return target


@pytest.fixture(scope="session")
def plugin_site(tmp_path_factory):
    """``plugin_site(dist, module, entry_points, source)`` -> the folder it is pip-installed into, once per session.

    Each package has a folder of its own; a site of several packages is their folders joined
    with os.pathsep on PYTHONPATH (entry points are found in every sys.path entry).
    """
    root = tmp_path_factory.mktemp("plugins")
    installed: dict[tuple, Path] = {}

    def install(dist: str, module: str, entry_points: dict[str, dict[str, str]], source: str) -> Path:
        key = (dist, module, repr(sorted((g, sorted(e.items())) for g, e in entry_points.items())), source)
        if key not in installed:
            n = len(installed)
            pkg = make_plugin(root / f"src{n}", dist, module, entry_points, source)
            installed[key] = pip_install(pkg, root / f"site{n}")
        return installed[key]

    return install
