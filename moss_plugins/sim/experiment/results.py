"""The results file: one ``EvalResult`` row per evaluated (variant, expert, task, training seed, condition).

    {"format": "moss.results/1", "meta": {...},
     "rows": [{"variant": "moss", "expert": "gr00t_n15", "task": "sort_weight", "seed": 0,
               "successes": 41, "episodes": 50, "failures": {"wrong_bin": 7, "drop": 2},
               "condition": ""}, ...]}
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from moss_core.io import atomic_write_text

FORMAT = "moss.results/1"


@dataclass(frozen=True)
class EvalResult:
    """Evaluation of one trained model (variant, expert, training seed) on one task.

    failures:  failure reason -> episode count (need not cover every failed episode).
    condition: evaluation condition, "" for the normal one, e.g. "dead: torque masked".
    """

    variant: str
    expert: str
    task: str
    seed: int
    successes: int
    episodes: int
    failures: Mapping[str, int] = field(default_factory=dict)
    condition: str = ""

    def __post_init__(self) -> None:
        where = f"result ({self.variant}, {self.expert}, {self.task}, seed {self.seed})"
        if self.episodes <= 0 or not 0 <= self.successes <= self.episodes:
            raise ValueError(f"{where}: need 0 <= successes <= episodes, episodes > 0; got {self.successes}/{self.episodes}")
        if any(v < 0 for v in self.failures.values()):
            raise ValueError(f"{where}: negative failure count in {dict(self.failures)}")
        if sum(self.failures.values()) > self.episodes - self.successes:
            raise ValueError(f"{where}: {sum(self.failures.values())} failures by reason but only "
                             f"{self.episodes - self.successes} failed episodes")

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.variant, self.expert, self.condition)


_FIELDS = {f for f in EvalResult.__dataclass_fields__}
_REQUIRED = {"variant", "expert", "task", "seed", "successes", "episodes"}


def result_from_dict(d: Mapping[str, Any], where: str = "row") -> EvalResult:
    missing, unknown = _REQUIRED - set(d), set(d) - _FIELDS
    if missing or unknown:
        raise ValueError(f"{where}: missing keys {sorted(missing)}, unknown keys {sorted(unknown)}; "
                         f"allowed: {sorted(_FIELDS)}")
    return EvalResult(variant=str(d["variant"]), expert=str(d["expert"]), task=str(d["task"]),
                      seed=int(d["seed"]), successes=int(d["successes"]), episodes=int(d["episodes"]),
                      failures={str(k): int(v) for k, v in dict(d.get("failures", {})).items()},
                      condition=str(d.get("condition", "")))


def save_results(path: str | Path, rows: Iterable[EvalResult], meta: Mapping[str, Any] | None = None) -> Path:
    doc = {"format": FORMAT, "meta": dict(meta or {}),
           "rows": [{**asdict(r), "failures": dict(r.failures)} for r in rows]}
    return atomic_write_text(path, json.dumps(doc, indent=1, ensure_ascii=False))


def load_results(path: str | Path) -> tuple[list[EvalResult], dict[str, Any]]:
    """-> (rows, meta)."""
    doc = json.loads(Path(path).read_text())
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: format {doc.get('format')!r}, expected {FORMAT!r}")
    rows = [result_from_dict(r, f"{path} row {i}") for i, r in enumerate(doc["rows"])]
    return rows, dict(doc.get("meta", {}))
