"""Markdown tables like the paper's: success per task with intervals and significance marks,
failure reasons, and the decision-accuracy table of a task's hidden variable."""

from __future__ import annotations

from typing import Any

from moss_plugins.sim.experiment.stats import fisher_exact, holm, wilson_interval
from moss_plugins.sim.experiment.summary import AVERAGE, DOWN, UP, Summary
from moss_plugins.sim.tasks import TASKS, failure_kind


def _md(s: str) -> str:
    return str(s).replace("|", "\\|")


def _table(header: list[str], rows: list[list[str]], right_from: int) -> str:
    align = ["---" if i < right_from else "---:" for i in range(len(header))]
    lines = ["| " + " | ".join(_md(h) for h in header) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(_md(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _id_columns(summary: Summary) -> tuple[bool, bool]:
    return len({k[1] for k in summary.rows}) > 1, any(k[2] for k in summary.rows)


def success_table(summary: Summary) -> str:
    show_expert, show_condition = _id_columns(summary)
    header = ["Variant"] + (["Expert"] if show_expert else []) + (["Condition"] if show_condition else [])
    n_id = len(header)
    header += summary.columns
    body = []
    for key in summary.rows:
        is_ref = summary.reference is not None and key[0] == summary.reference and key not in summary.references
        row = [key[0] + (" (ref)" if is_ref else "")]
        row += [key[1]] if show_expert else []
        row += [key[2] or "—"] if show_condition else []
        row += [summary.cells[key][c].text() if c in summary.cells[key] else "—" for c in summary.columns]
        body.append(row)
    return _table(header, body, n_id)


def failure_table(summary: Summary) -> str:
    """Failure reasons as percent of all episodes of the row (tasks and seeds pooled)."""
    reasons = sorted({r for f in summary.failures.values() for r in f}, key=lambda r: (r == "unlabelled", r))
    if not reasons:
        return ""
    show_expert, show_condition = _id_columns(summary)
    header = ["Variant"] + (["Expert"] if show_expert else []) + (["Condition"] if show_condition else [])
    n_id = len(header)
    body = []
    for key in summary.rows:
        row = [key[0]] + ([key[1]] if show_expert else []) + ([key[2] or "—"] if show_condition else [])
        n = summary.episodes[key]
        row += [f"{100 * summary.failures[key].get(r, 0) / n:.1f}" for r in reasons]
        body.append(row)
    return _table(header + reasons, body, n_id)


def legend(summary: Summary) -> str:
    ns = {c.pooled.episodes for k in summary.rows for t, c in summary.cells[k].items() if t != AVERAGE}
    seeds = {c.pooled.n_seeds for k in summary.rows for c in summary.cells[k].values()}
    n_txt = f"{ns.pop()} episodes" if len(ns) == 1 else "a varying number of episodes (see summary.json)"
    s_txt = f"{seeds.pop()} training seed(s)" if len(seeds) == 1 else "a varying number of training seeds"
    conf = f"{100 * summary.confidence:g}%"
    text = (f"Success rate in percent over {n_txt} per cell, pooled over {s_txt}, with the Wilson {conf} "
            f"interval in brackets. {AVERAGE}: successes and episodes pooled over the tasks.")
    if summary.reference is not None:
        text += (f" {UP} / {DOWN}: higher / lower than the reference row `{summary.reference}` (same expert, same "
                 f"condition if it was evaluated there, else the normal condition) by a two-sided Fisher exact "
                 f"test, Holm-Bonferroni corrected over the {summary.n_comparisons} comparisons in this table, "
                 f"adjusted p < {summary.alpha:g}.")
    return text


def markdown(summary: Summary, title: str = "Results") -> str:
    parts = [f"## {title}", "", success_table(summary), "", legend(summary)]
    ft = failure_table(summary)
    if ft:
        parts += ["", "### Failure reasons (% of episodes)", "", ft]
    return "\n".join(parts) + "\n"


def decision_table(rows, decision: dict[str, Any]) -> str:
    """The decision the hidden variable governs, isolated from execution failures: among the
    episodes that reached the decision (success or the named wrong-decision failure), the
    share decided right, with Wilson 95 % intervals and a Fisher test against a reference row
    (Holm-corrected over the rows)."""
    task, wrong = decision["task"], decision["wrong"]
    references = decision.get("reference", ["base"])
    references = [references] if isinstance(references, str) else list(references)
    counts: dict[tuple[str, str], list[int]] = {}
    expert_of: dict[str, str] = {}
    for r in rows:
        if r.task != task:
            continue
        expert_of[r.variant] = r.expert
        c = counts.setdefault((r.variant, r.condition), [0, 0])
        c[0] += r.successes
        c[1] += int(r.failures.get(wrong, 0))
    ref_of = {expert_of[v]: v for v in references if v in expert_of}  # one reference row per expert
    keys = list(counts)
    tests = []
    for k in keys:
        ref = ref_of.get(expert_of[k[0]])
        ref_counts = counts.get((ref, ""), [0, 0])
        if ref is None or k == (ref, "") or not sum(counts[k]) or not sum(ref_counts):
            continue  # nothing to test where either row reached no decision
        right, n = counts[k][0], sum(counts[k])
        tests.append((k, fisher_exact(right, n, ref_counts[0], sum(ref_counts))))
    adjusted = dict(zip([k for k, _ in tests], holm([p for _, p in tests])[0])) if tests else {}
    ref = " / ".join(f"`{v}`" for v in ref_of.values())
    lines = [f"## Decision accuracy on {task} (the hidden variable's decision)\n",
             f"Among episodes that reached the decision (success or `{wrong}`): the share decided right. "
             f"Chance is 50 %. p: Fisher exact vs the reference row of the same expert ({ref}), "
             f"Holm-corrected over {len(tests)} rows; * p < 0.05.\n",
             "| Variant | Condition | right / decided | % [95 % CI] | p (Holm) |", "| --- | --- | ---: | ---: | ---: |"]
    for k in keys:
        right, wrong_n = counts[k]
        n = right + wrong_n
        lo, hi = wilson_interval(right, n) if n else (0.0, 1.0)
        p = adjusted.get(k)
        mark = "" if p is None else f"{p:.3g}" + (" *" if p < 0.05 else "")
        lines.append(f"| {k[0]} | {k[1] or '—'} | {right} / {n} | {100 * right / max(n, 1):.1f} "
                     f"[{100 * lo:.1f}, {100 * hi:.1f}] | {mark} |")
    return "\n".join(lines) + "\n"


def failure_kind_table(rows, limit: float = 0.15, base_rows: tuple[str, ...] = ()) -> str:
    """Per row and task, the share of episodes lost to execution and to the hidden decision
    (``tasks.failure_kind``: each task's ``decision_failures``; every other failure, ``timeout``
    included, is execution, and so is a failed episode without a reason).  Rows named in
    ``base_rows`` (the experiment's variant = "base" rows) are checked against ``limit``: a base
    may lose at most that share to execution."""
    cells: dict[tuple[str, str], dict[str, list[int]]] = {}  # (variant, condition) -> task -> [exec, decision, n]
    for r in rows:
        c = cells.setdefault((r.variant, r.condition), {}).setdefault(r.task, [0, 0, 0])
        decided = sum(n for f, n in r.failures.items() if failure_kind(TASKS[r.task], f) == "decision")
        c[0] += r.episodes - r.successes - decided
        c[1] += decided
        c[2] += r.episodes
    if not cells:
        return ""
    tasks = sorted({t for per in cells.values() for t in per})
    header = ["Variant", "Condition"] + tasks + [AVERAGE]
    body = []
    for (variant, cond), per in cells.items():
        row = [variant, cond or "—"]
        pooled = [sum(v[i] for v in per.values()) for i in range(3)]  # tasks pooled
        for e, d, n in [per.get(t, (0, 0, 0)) for t in tasks] + [pooled]:
            over = variant in base_rows and not cond and n and e / n > limit
            row.append(f"{100 * e / n:.0f} / {100 * d / n:.0f}" + (" (!)" if over else "") if n else "—")
        body.append(row)
    return ("## Execution and decision failures\n\n"
            "Per cell: % of episodes lost to execution / to the hidden decision (decision failures: "
            + "; ".join(f"{t} {', '.join(sorted(TASKS[t].decision_failures)) or '-'}" for t in tasks)
            + f"; every other failure, timeout included, is execution). (!): a base row losing more than "
            f"{100 * limit:.0f} % of its episodes to execution.\n\n" + _table(header, body, 2) + "\n")
