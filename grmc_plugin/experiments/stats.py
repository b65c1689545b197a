"""Paired comparisons over seeds with a 95 % interval, and the verdicts printed from them.

Two initializations fine-tuned with the same seed share the labeled subset,
the data order and the head's initialization, so the honest comparison is
the per-seed *difference*. :func:`paired_difference` gives its mean and a
Student-t 95 % confidence interval over seeds; :meth:`PairedDifference.verdict`
says "no significant difference" whenever that interval contains 0, and never
calls a win on a mean alone.

Example::

    >>> from grmc_plugin.experiments.stats import paired_difference
    >>> d = paired_difference({0: 0.52, 1: 0.55, 2: 0.50}, {0: 0.41, 1: 0.47, 2: 0.44}, metric="d1")
    >>> d.significant, round(d.mean, 3)
    (True, 0.083)
    >>> paired_difference({0: 0.50, 1: 0.40}, {0: 0.45, 1: 0.44}, metric="d1").verdict("grmc", "random")[:40]
    'no significant difference between grmc a'
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

__all__ = ["PairedDifference", "paired_difference", "HIGHER_IS_BETTER"]

HIGHER_IS_BETTER = frozenset({"d1", "d2", "d3"})


def _t_quantile(df: int, level: float = 0.975) -> float:
    # scipy.stats costs about a second to import; only the intervals need it
    from scipy.stats import t

    return float(t.ppf(level, df))


@dataclass(frozen=True)
class PairedDifference:
    """``method - baseline`` of one metric over paired seeds (mean, 95 % t interval, wins)."""

    metric: str
    seeds: tuple[int, ...]
    diffs: tuple[float, ...]
    mean: float
    low: float | None
    high: float | None
    wins: int

    @property
    def n(self) -> int:
        return len(self.diffs)

    @property
    def higher_is_better(self) -> bool:
        return self.metric in HIGHER_IS_BETTER

    @property
    def significant(self) -> bool:
        """True when the 95 % interval excludes 0 (needs >= 2 seeds)."""
        return self.low is not None and (self.low > 0 or self.high < 0)

    @property
    def favours_method(self) -> bool:
        return self.significant and (self.mean > 0) == self.higher_is_better

    def interval_text(self, digits: int = 3) -> str:
        if self.low is None:
            return f"{self.mean:+.{digits}f} (one seed: no interval)"
        return f"{self.mean:+.{digits}f} [95 % CI {self.low:+.{digits}f}, {self.high:+.{digits}f}]"

    def verdict(self, method: str, baseline: str) -> str:
        """One sentence that never claims more than the interval supports."""
        better = "higher" if self.higher_is_better else "lower"
        wins = f"{self.wins} of {self.n} seeds {better} for {method}"
        diff = f"{method} - {baseline} {self.metric} = {self.interval_text()}, {wins}"
        if self.n < 2:
            return f"not enough seeds to decide ({diff})"
        if not self.significant:
            return f"no significant difference between {method} and {baseline} in {self.metric} ({diff})"
        word = "better" if self.favours_method else "worse"
        return f"{method} is significantly {word} than {baseline} in {self.metric} ({diff})"


def paired_difference(method: Mapping[int, float], baseline: Mapping[int, float], metric: str = "d1",
                      level: float = 0.95) -> PairedDifference:
    """Pair ``{seed: value}`` maps on their common seeds and summarize ``method - baseline``."""
    seeds = tuple(sorted(set(method) & set(baseline)))
    if not seeds:
        raise ValueError(f"paired_difference: no common seeds ({sorted(method)} vs {sorted(baseline)})")
    diffs = tuple(float(method[s]) - float(baseline[s]) for s in seeds)
    n = len(diffs)
    mean = sum(diffs) / n
    low = high = None
    if n >= 2:
        sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1))
        half = _t_quantile(n - 1, 0.5 + level / 2) * sd / math.sqrt(n)
        low, high = mean - half, mean + half
    sign = 1.0 if metric in HIGHER_IS_BETTER else -1.0
    wins = sum(sign * d > 0 for d in diffs)
    return PairedDifference(metric, seeds, diffs, mean, low, high, wins)
