"""The single door to everything moss knows by name.

Five groups, each filled from the Python entry-point group of the same name:

    moss.modalities   -> ModalitySpec          (tactile, torque, force, wrench, ...)
    moss.embodiments  -> EmbodimentSpec        (franka, openarm_inspire, robosuite_panda, ...)
    moss.experts      -> ActionExpert subclass (gr00t_n15, pi0, ...)
    moss.backbones    -> Backbone subclass     (lowdim, image, cached, ...)
    moss.commands     -> register(app: typer.Typer) adding a family of `moss` sub-commands
                         (sim: collect/eval, experiment, ...)

The built-ins register through the same entry points in ``pyproject.toml`` as a
third-party package does, so nothing here knows any plugin by name.  Loading a
group imports each entry point in isolation: a plugin that raises on import is
recorded (name, package, error) and reported, the others still load.  Two
packages claiming one name in one group is a configuration error that names
both packages.
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata as md
from dataclasses import dataclass, field
from typing import Any

GROUPS = ("modalities", "embodiments", "experts", "backbones", "commands")
SINGULAR = {"modalities": "modality", "embodiments": "embodiment", "experts": "expert", "backbones": "backbone",
            "commands": "command plugin"}


class RegistryError(Exception):
    """Base class: every registry error reads as one clear line."""


class UnknownGroupError(RegistryError):
    def __init__(self, group: str):
        super().__init__(f"unknown registry group '{group}'; known groups: {', '.join(GROUPS)}")


class UnknownNameError(RegistryError, KeyError):
    def __init__(self, group: str, name: str, known: list[str], failed: dict[str, str] | None = None):
        self.group, self.name, self.known = group, name, known
        singular = SINGULAR[group]
        msg = f"unknown {singular} '{name}'; known {group}: {', '.join(sorted(known)) or '(none)'}"
        close = difflib.get_close_matches(name, known, n=1)
        if close:
            msg += f" (did you mean '{close[0]}'?)"
        if failed and name in failed:
            msg = f"{singular} '{name}' failed to load: {failed[name]}"
        super().__init__(msg)

    def __str__(self) -> str:  # KeyError would quote the message
        return self.args[0]


class DuplicateNameError(RegistryError):
    def __init__(self, group: str, name: str, packages: list[str]):
        self.group, self.name, self.packages = group, name, packages
        super().__init__(
            f"{SINGULAR[group]} '{name}' is registered by more than one package: {' and '.join(packages)}; "
            "uninstall one or rename its entry point"
        )


@dataclass(frozen=True)
class Entry:
    """One registered object, with where it came from."""

    group: str
    name: str
    obj: Any
    package: str  # distribution name ("moss", "my-proximity-plugin", "<runtime>")
    target: str  # "module:attr" of the entry point


@dataclass(frozen=True)
class Failure:
    group: str
    name: str
    package: str
    target: str
    error: str


@dataclass
class _Group:
    entries: dict[str, Entry] = field(default_factory=dict)
    failures: dict[str, Failure] = field(default_factory=dict)


def _kind_problem(group: str, name: str, obj: Any) -> str:
    """Why ``obj`` cannot be the ``group`` entry ``name`` ("" if it can): wrong kind, or a spec of another name."""
    if group in ("modalities", "embodiments"):
        from moss_core.specs import EmbodimentSpec, ModalitySpec

        kind = ModalitySpec if group == "modalities" else EmbodimentSpec
        if not isinstance(obj, kind):
            return f"entry point resolves to a {type(obj).__name__}, not a {kind.__name__}"
        if obj.name != name:
            return f"entry point name '{name}' differs from the spec's name '{obj.name}'; make them agree"
    elif group in ("experts", "backbones") and not isinstance(obj, type):
        return f"entry point resolves to a {type(obj).__name__}, not a {SINGULAR[group]} class"
    return ""


class Registry:
    """Entry points loaded on first use, per group; runtime registrations on top."""

    def __init__(self) -> None:
        self._groups: dict[str, _Group] = {}
        self._runtime: dict[str, dict[str, Entry]] = {g: {} for g in GROUPS}

    # -- loading ---------------------------------------------------------------------------
    def _check(self, group: str) -> None:
        if group not in GROUPS:
            raise UnknownGroupError(group)

    def _load(self, group: str) -> _Group:
        self._check(group)
        if group in self._groups:
            return self._groups[group]
        loaded = _Group()
        claimed: dict[str, list[tuple[str, str]]] = {}
        for ep in md.entry_points(group=f"moss.{group}"):
            package = ep.dist.name if ep.dist is not None else "<unknown>"
            claims = claimed.setdefault(ep.name, [])
            if (package, ep.value) not in claims:  # the same dist seen twice on sys.path is one claim
                claims.append((package, ep.value))
        for name, claims in claimed.items():
            if len({p for p, _ in claims}) > 1 or len(claims) > 1:
                raise DuplicateNameError(group, name, sorted({f"{p} ({v})" for p, v in claims}))
            package, target = claims[0]
            try:
                module, _, attr = target.partition(":")
                obj = importlib.import_module(module)
                for part in attr.split(".") if attr else []:
                    obj = getattr(obj, part)
                problem = _kind_problem(group, name, obj)
            except Exception as exc:  # a broken plugin must not break the others
                loaded.failures[name] = Failure(group, name, package, target, f"{type(exc).__name__}: {exc}")
                continue
            if problem:
                loaded.failures[name] = Failure(group, name, package, target, problem)
                continue
            loaded.entries[name] = Entry(group, name, obj, package, target)
        self._groups[group] = loaded
        return loaded

    def reload(self) -> None:
        """Forget what was loaded (after installing a plugin into the running interpreter)."""
        self._groups.clear()

    # -- queries ---------------------------------------------------------------------------
    def entries(self, group: str) -> list[Entry]:
        g = self._load(group)
        merged = dict(g.entries)
        for name, entry in self._runtime[group].items():
            if name in merged and merged[name].package != entry.package:
                raise DuplicateNameError(group, name, sorted([merged[name].package, entry.package]))
            merged[name] = entry
        return [merged[n] for n in sorted(merged)]

    def failures(self, group: str) -> list[Failure]:
        return list(self._load(group).failures.values())

    def record_failure(self, group: str, name: str, error: BaseException) -> Failure:
        """A registered object that loaded but failed when used (a command plugin whose
        ``register(app)`` raised): from now on it is reported like an import failure."""
        g = self._load(group)
        entry = g.entries.pop(name, None) or self._runtime[group].pop(name, None)
        package, target = (entry.package, entry.target) if entry is not None else ("<unknown>", "<unknown>")
        failure = Failure(group, name, package, target, f"{type(error).__name__}: {error}")
        g.failures[name] = failure
        return failure

    def names(self, group: str) -> list[str]:
        return [e.name for e in self.entries(group)]

    def entry(self, group: str, name: str) -> Entry:
        for e in self.entries(group):
            if e.name == name:
                return e
        failed = {f.name: f"{f.error} (from package {f.package}, {f.target})" for f in self.failures(group)}
        raise UnknownNameError(group, name, self.names(group), failed)

    def get(self, group: str, name: str) -> Any:
        return self.entry(group, name).obj

    # -- runtime registration (tests, notebooks) -------------------------------------------
    def register(self, group: str, name: str, obj: Any, package: str = "<runtime>") -> Any:
        self._check(group)
        existing = self._runtime[group].get(name)
        if existing is not None and existing.package != package:
            raise DuplicateNameError(group, name, sorted([existing.package, package]))
        self._runtime[group][name] = Entry(group, name, obj, package, "<runtime>")
        return obj

    def unregister(self, group: str, name: str) -> None:
        self._runtime[group].pop(name, None)


REGISTRY = Registry()


def get_modality(name: str):
    return REGISTRY.get("modalities", name)


def get_embodiment(name: str):
    return REGISTRY.get("embodiments", name)


def get_expert(name: str):
    return REGISTRY.get("experts", name)


def get_backbone(name: str):
    return REGISTRY.get("backbones", name)


def get_command_plugin(name: str):
    return REGISTRY.get("commands", name)
