"""Optional dependencies and the install extra that provides each.

``pip install moss`` gives the core (build, train on LeRobot data); the rest comes with an
extra (see ``pyproject.toml``):

    [sim]  robosuite, mujoco, trimesh, scipy, rtree, gymnasium   (moss collect / eval / experiment)
    [viz]  rerun-sdk, matplotlib                                  (recordings, plots)

Code that needs one imports it through :func:`require`, at the point of use, so a missing
package is one line naming the extra to install rather than a traceback.
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

#: top-level import name -> the extra that installs it
EXTRA_OF: dict[str, str] = {
    "robosuite": "sim", "mujoco": "sim", "trimesh": "sim", "scipy": "sim", "rtree": "sim", "gymnasium": "sim",
    "rerun": "viz", "matplotlib": "viz",
}


class MissingExtraError(ImportError):
    """An optional package is not installed; the message names the extra that provides it."""

    def __init__(self, module: str, needed_for: str = ""):
        extra = EXTRA_OF.get(module.partition(".")[0])
        what = f"{needed_for} needs" if needed_for else "needs"
        hint = f"pip install 'moss[{extra}]'" if extra else f"pip install {module}"
        super().__init__(f"{what} '{module}', which is not installed; install it with: {hint}")
        self.module, self.extra = module, extra


def missing(*modules: str) -> list[str]:
    """The names among ``modules`` that cannot be imported (without importing any of them)."""
    out = []
    for m in modules:
        try:
            found = importlib.util.find_spec(m) is not None
        except (ImportError, ValueError):  # a parent package missing, or a broken __spec__
            found = False
        if not found:
            out.append(m)
    return out


def require(module: str, needed_for: str = "") -> ModuleType:
    """Import ``module``, or raise :class:`MissingExtraError` naming the extra that provides it."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is not None and module.split(".")[0] != exc.name.split(".")[0]:
            raise  # the package is there but one of *its* imports is missing: show that one
        raise MissingExtraError(module, needed_for) from None


def require_extra(extra: str, needed_for: str = "") -> None:
    """Check every package of ``extra`` is importable (cheap: nothing is imported)."""
    for module in missing(*(m for m, e in EXTRA_OF.items() if e == extra)):
        raise MissingExtraError(module, needed_for)
