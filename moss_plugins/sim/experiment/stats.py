"""Statistics for success rates: Wilson intervals, Fisher exact tests, seed pooling, Holm correction.

Everything here works on counts (successes k out of n episodes); rates are fractions in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
from scipy import stats as sps


def _check_counts(k: int, n: int, what: str = "counts") -> None:
    if not (isinstance(k, (int, np.integer)) and isinstance(n, (int, np.integer))):
        raise TypeError(f"{what}: successes and episodes must be ints, got {k!r}, {n!r}")
    if n <= 0 or k < 0 or k > n:
        raise ValueError(f"{what}: need 0 <= successes <= episodes and episodes > 0, got {k}/{n}")


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial rate k/n.

        centre = (p + z^2 / 2n) / (1 + z^2 / n),  half = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / 4n^2)

    Unlike the normal (Wald) interval it stays inside [0, 1] and is not empty at k = 0 or k = n.
    """
    _check_counts(k, n, "wilson_interval")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    z = sps.norm.ppf(0.5 + confidence / 2)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_exact(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact test p-value for H0: rate1 == rate2, on the 2x2 table
    [[k1, n1 - k1], [k2, n2 - k2]]."""
    _check_counts(k1, n1, "fisher_exact (first)")
    _check_counts(k2, n2, "fisher_exact (second)")
    return float(sps.fisher_exact([[k1, n1 - k1], [k2, n2 - k2]], alternative="two-sided")[1])


@dataclass(frozen=True)
class Comparison:
    """rate1 - rate2 with Newcombe's hybrid-score interval and the Fisher p-value."""

    rate1: float
    rate2: float
    difference: float
    interval: tuple[float, float]
    p_value: float

    @property
    def direction(self) -> int:
        """+1 first better, -1 first worse, 0 equal rates."""
        return int(np.sign(self.difference))


def compare_proportions(k1: int, n1: int, k2: int, n2: int, confidence: float = 0.95) -> Comparison:
    """Compare two success rates.  The difference interval is Newcombe's method 10 (built from the
    two Wilson intervals): [d - sqrt((p1-l1)^2 + (u2-p2)^2), d + sqrt((u1-p1)^2 + (p2-l2)^2)]."""
    l1, u1 = wilson_interval(k1, n1, confidence)
    l2, u2 = wilson_interval(k2, n2, confidence)
    p1, p2 = k1 / n1, k2 / n2
    d = p1 - p2
    lo = d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)
    hi = d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)
    return Comparison(p1, p2, d, (lo, hi), fisher_exact(k1, n1, k2, n2))


@dataclass(frozen=True)
class Pooled:
    """Several training seeds of one (variant, task): counts summed, and the spread of per-seed rates."""

    successes: int
    episodes: int
    n_seeds: int
    seed_mean: float  # mean of per-seed rates
    seed_std: float  # sample std (ddof=1) of per-seed rates; 0 for one seed

    @property
    def rate(self) -> float:
        return self.successes / self.episodes

    def interval(self, confidence: float = 0.95) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes, confidence)


def pool_seeds(counts: Iterable[tuple[int, int]]) -> Pooled:
    """counts: (successes, episodes) per training seed -> Pooled.  The pooled rate weighs seeds by
    their episodes; seed_mean / seed_std describe between-seed variation (training noise), which
    the Wilson interval of the pooled counts does not include."""
    counts = [(int(k), int(n)) for k, n in counts]
    if not counts:
        raise ValueError("pool_seeds: no seeds given")
    for i, (k, n) in enumerate(counts):
        _check_counts(k, n, f"pool_seeds (seed {i})")
    rates = np.array([k / n for k, n in counts])
    return Pooled(
        successes=sum(k for k, _ in counts),
        episodes=sum(n for _, n in counts),
        n_seeds=len(counts),
        seed_mean=float(rates.mean()),
        seed_std=float(rates.std(ddof=1)) if len(counts) > 1 else 0.0,
    )


def holm(p_values: Sequence[float], alpha: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Holm-Bonferroni step-down correction over a family of m tests.

    Sorted p_(1) <= ... <= p_(m): adjusted p_(i) = max_{j <= i} min(1, (m - j + 1) p_(j)).
    returns (adjusted p-values [m] in the input order, reject [m] bool = adjusted < alpha).
    Controls the family-wise error rate at alpha with no independence assumption.
    """
    p = np.asarray(p_values, dtype=np.float64)
    if p.ndim != 1:
        raise ValueError(f"holm expects a 1-D sequence of p-values, got shape {p.shape}")
    if np.any((p < 0) | (p > 1) | ~np.isfinite(p)):
        raise ValueError(f"p-values must lie in [0, 1], got {p[(p < 0) | (p > 1) | ~np.isfinite(p)].tolist()}")
    m = p.size
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted, adjusted < alpha
