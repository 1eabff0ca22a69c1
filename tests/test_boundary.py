"""The plugin boundary: moss_core imports neither moss_plugins nor a simulator, and optional
packages are imported only where used, with one line naming the extra when one is missing."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from moss_core.extras import EXTRA_OF, MissingExtraError, require, require_extra

ROOT = Path(__file__).resolve().parents[1]
SIMULATORS = {"robosuite", "mujoco", "trimesh", "gymnasium", "rtree"}


def imports(path: Path) -> list[tuple[int, str, bool]]:
    """(line, module, at module level) for every absolute import in ``path``, function-local ones too."""
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.append((node.lineno, node.module, id(node) in top))
    return out


def test_core_never_imports_plugins_or_a_simulator():
    bad = [f"{f.relative_to(ROOT)}:{line} imports {mod}"
           for f in sorted((ROOT / "moss_core").rglob("*.py"))
           for line, mod, _ in imports(f)
           if mod.startswith("moss_plugins") or mod.split(".")[0] in SIMULATORS]
    assert not bad, bad


def test_core_imports_optional_packages_only_through_require():
    """A top-level ``import rerun`` / ``import matplotlib`` in core would break a core-only install."""
    bad = [f"{f.relative_to(ROOT)}:{line} imports {mod} at module level"
           for f in sorted((ROOT / "moss_core").rglob("*.py"))
           for line, mod, top in imports(f)
           if top and mod.split(".")[0] in EXTRA_OF]
    assert not bad, bad


@pytest.mark.slow  # a python process
def test_the_moss_command_loads_no_simulator():
    """Registering collect/eval/experiment must not import robosuite (slow, noisy, absent in core installs);
    gymnasium's id registry is the one cheap import the sim package makes."""
    code = ("import sys; import moss_core.cli.app as a; "
            "assert {'collect', 'eval', 'experiment'} <= a.command_names(a.app), a.command_names(a.app); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in %r))" % (SIMULATORS - {"gymnasium"},))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_sim_task_names_match_the_tasks():
    """moss_plugins.sim registers gym ids from TASK_NAMES without importing the tasks; they must agree."""
    import moss_plugins.sim as sim
    from moss_plugins.sim.tasks import TASKS

    assert tuple(TASKS) == sim.TASK_NAMES


def test_missing_optional_package_names_its_extra(monkeypatch):
    with pytest.raises(MissingExtraError, match=r"needs 'robosuite'.*pip install 'moss\[sim\]'"):
        monkeypatch.setitem(sys.modules, "robosuite", None)  # import robosuite -> ModuleNotFoundError
        require("robosuite", "the simulation suite")
    import moss_core.extras as extras

    monkeypatch.setattr(extras, "missing", lambda *mods: [m for m in mods if m == "mujoco"])
    with pytest.raises(MissingExtraError, match=r"moss collect needs 'mujoco'.*moss\[sim\]"):
        require_extra("sim", "moss collect")
    require_extra("viz")  # nothing missing there


def test_collect_without_the_sim_extra_is_one_line(monkeypatch):
    from typer.testing import CliRunner

    import moss_core.extras as extras
    from moss_core.cli.app import app

    monkeypatch.setattr(extras, "missing", lambda *mods: [m for m in mods if m == "robosuite"])
    res = CliRunner().invoke(app, ["collect", "--task", "SortByWeight", "--episodes", "1", "--out", "x"])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "pip install 'moss[sim]'" in lines[0] and lines[0].startswith("error:"), res.output
