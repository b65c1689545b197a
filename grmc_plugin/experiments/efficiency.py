"""Label efficiency (how many times more labels a baseline needs) and the small number formatting of the tables.

    >>> from grmc_plugin.experiments.efficiency import label_efficiency
    >>> label_efficiency({0.01: 0.5, 0.1: 0.6}, target=0.55, at=0.01).text
    '3.2x'
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

__all__ = ["EfficiencyInterval", "LabelEfficiency", "efficiency_interval", "label_efficiency"]


@dataclass(frozen=True)
class LabelEfficiency:
    """How many times more labels a baseline needs to reach ``target``.

    ``factor`` is ``fraction / at`` where ``fraction`` is where the baseline's
    curve (piecewise linear in log-fraction) first reaches ``target``; it is
    ``None`` when the curve never gets there within the measured range
    (``max_factor`` is then the largest factor the curve could have shown).
    """

    target: float
    at: float
    factor: float | None
    fraction: float | None
    max_factor: float
    higher_is_better: bool = True

    @property
    def reached(self) -> bool:
        return self.factor is not None

    @property
    def text(self) -> str:
        if self.factor is None:
            return f"> {self.max_factor:g}x" if self.max_factor > 1 else "not reached"
        if self.factor <= 1.0:
            return "<= 1x"
        return f"{self.factor:.1f}x"

    def describe(self, baseline: str = "random", method: str = "grmc", metric: str = "d1",
                 unit: Callable[[float], str] | None = None) -> str:
        """One sentence; ``unit`` formats a label amount (default: a fraction as a percentage)."""
        unit = unit or format_percent
        at = unit(self.at)
        if self.factor is None:
            top = unit(self.at * self.max_factor)
            return (f"{baseline} does not reach {method}'s {metric} at {at} ({self.target:.3f}) anywhere in the "
                    f"measured range ({at}-{top})")
        if self.factor <= 1.0:
            return (f"{baseline} already reaches {method}'s {metric} at {at} ({self.target:.3f}) with the same "
                    "labels: no label-efficiency gain (<= 1x)")
        return (f"{baseline} needs {self.text} the labels ({unit(self.fraction)}, interpolated) to reach "
                f"{method}'s {metric} at {at} ({self.target:.3f})")


def label_efficiency(
    baseline: Mapping[float, float], target: float, at: float, *, higher_is_better: bool = True
) -> LabelEfficiency:
    """Label-efficiency factor of a method over a baseline curve.

    ``baseline`` maps label fractions (or counts) to the baseline's metric,
    ``target`` is the method's metric at fraction ``at`` (which must be a
    point of the baseline's curve). Going up from ``at``, the first segment
    where the baseline crosses ``target`` is interpolated linearly in
    ``log(fraction)`` (the axis of the paper's label-efficiency plots).

        >>> label_efficiency({0.01: 0.5, 0.1: 0.6}, target=0.7, at=0.01).text
        '> 10x'
    """
    points = sorted((float(f), float(v)) for f, v in baseline.items())
    if not points:
        raise ValueError("label_efficiency: the baseline curve is empty")
    if any(f <= 0 or not math.isfinite(f) for f, _ in points):
        raise ValueError(f"label_efficiency: fractions must be positive numbers, got {[f for f, _ in points]}")
    if any(not math.isfinite(v) for _, v in points):
        raise ValueError(f"label_efficiency: non-finite baseline values {[v for _, v in points]}")
    if not math.isfinite(target):
        raise ValueError(f"label_efficiency: target must be finite, got {target}")
    at = float(at)
    if not any(math.isclose(f, at, rel_tol=1e-9) for f, _ in points):
        raise ValueError(f"label_efficiency: the baseline has no point at the method's fraction {at:g} "
                         f"(has {[f for f, _ in points]})")
    sign = 1.0 if higher_is_better else -1.0
    curve = [(f, sign * v) for f, v in points if f >= at * (1 - 1e-9)]
    goal = sign * float(target)
    max_factor = curve[-1][0] / at
    if curve[0][1] >= goal:
        return LabelEfficiency(float(target), at, 1.0, at, max_factor, higher_is_better)
    for (f0, v0), (f1, v1) in zip(curve, curve[1:]):
        if v0 < goal <= v1:
            t = (goal - v0) / (v1 - v0)
            frac = math.exp(math.log(f0) + t * (math.log(f1) - math.log(f0)))
            return LabelEfficiency(float(target), at, frac / at, frac, max_factor, higher_is_better)
    return LabelEfficiency(float(target), at, None, None, max_factor, higher_is_better)


@dataclass(frozen=True)
class EfficiencyInterval:
    """A label-efficiency factor with its bootstrap interval over seeds.

    ``estimate`` is the factor of the seed means; ``low`` / ``high`` are the
    percentile interval over resampled seeds, where a resample whose baseline
    never reaches the method counts as ``inf`` (the curve ends first) and one
    where the baseline already matches it at the same budget counts as 1.
    """

    estimate: LabelEfficiency
    low: float
    high: float
    level: float
    resamples: int
    seeds: tuple[int, ...] = ()  # the seeds resampled: those the method shares with every baseline budget

    @property
    def measurable(self) -> bool:
        """Whether the method's mean lies within the baseline's measured range (a factor can be interpolated)."""
        return self.estimate.factor is not None

    @property
    def above_one(self) -> bool:
        """Whether the whole interval lies above 1x (the method needs fewer labels on every resample but the tail)."""
        return self.low > 1.0

    def text(self, unit: Callable[[float], str] | None = None) -> str:
        """``2.3x [1.4x, > 10x]``, or ``not measurable (...)`` when the method is above the baseline's range."""
        unit = unit or format_percent
        e = self.estimate
        if not self.measurable:
            return (f"not measurable: the method's d1 {e.target:.3f} at {unit(e.at)} is above the baseline's at every "
                    f"budget up to {unit(e.at * e.max_factor)}")

        def bound(v: float) -> str:
            return f"> {e.max_factor:g}x" if math.isinf(v) else f"{v:.1f}x"

        over = f"seeds {', '.join(map(str, self.seeds))}" if self.seeds else "seeds"
        return f"{e.text} [{bound(self.low)}, {bound(self.high)}] ({100 * self.level:g} % bootstrap over {over})"


def efficiency_interval(baseline: Mapping[float, Mapping[int, float]], method: Mapping[int, float], at: float, *,
                        resamples: int = 2000, level: float = 0.95, seed: int = 0) -> EfficiencyInterval:
    """:func:`label_efficiency` of a method's mean over seeds, with a bootstrap interval over those seeds.

    ``baseline`` maps each budget to ``{seed: value}``; ``method`` is
    ``{seed: value}`` at budget ``at``. Seeds are resampled jointly (the same
    seed index for the method and every budget of the baseline, since a seed
    fixes the labeled subset), so the interval carries both curves' spread.

        >>> base = {10: {0: 0.40, 1: 0.42, 2: 0.41}, 30: {0: 0.50, 1: 0.52, 2: 0.51}}
        >>> efficiency_interval(base, {0: 0.45, 1: 0.47, 2: 0.46}, 10).estimate.text  # halfway: 3 ** 0.5
        '1.7x'
    """
    seeds = sorted(set(method).intersection(*(set(v) for v in baseline.values())))
    if not seeds:
        raise ValueError("efficiency_interval: the method and the baseline share no seed")
    budgets = sorted(baseline)
    table = np.array([[baseline[b][s] for b in budgets] for s in seeds], dtype=np.float64)
    ours = np.array([method[s] for s in seeds], dtype=np.float64)

    def factor(rows: np.ndarray) -> LabelEfficiency:
        return label_efficiency(dict(zip(budgets, table[rows].mean(0))), float(ours[rows].mean()), at)

    estimate = factor(np.arange(len(seeds)))
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(int(resamples)):
        e = factor(rng.integers(0, len(seeds), len(seeds)))
        draws.append(math.inf if e.factor is None else max(1.0, e.factor))
    tail = 100 * (1 - level) / 2
    low, high = (float(np.percentile(draws, q, method="lower" if q < 50 else "higher")) for q in (tail, 100 - tail))
    return EfficiencyInterval(estimate, low, high, float(level), int(resamples), tuple(seeds))


def efficiency_per_budget(d1: Callable[[str, Any], Mapping[int, float]], budgets: Sequence[Any], *,
                          method: str = "grmc", baseline: str = "random") -> dict[Any, EfficiencyInterval]:
    """:func:`efficiency_interval` of ``method`` over ``baseline``'s curve at every budget below the largest.

    ``d1(init, budget)`` returns ``{seed: d1}`` of that init's rows at that
    budget (label counts or fractions). Empty when the curve has fewer than two
    budgets or a budget without rows; a budget where ``method`` shares no seed
    with every budget of the curve is left out.

        >>> rows = {("random", 10): {0: 0.40, 1: 0.42}, ("random", 30): {0: 0.50, 1: 0.52},
        ...         ("grmc", 10): {0: 0.45, 1: 0.47}}
        >>> efficiency_per_budget(lambda m, n: rows.get((m, n), {}), [10, 30])[10].estimate.text
        '1.7x'
    """
    curve = {b: dict(d1(baseline, b)) for b in budgets}
    if len(budgets) < 2 or not all(curve.values()):
        return {}
    common = set.intersection(*(set(v) for v in curve.values()))
    out = {}
    for b in list(budgets)[:-1]:
        ours = dict(d1(method, b))
        if set(ours) & common:
            out[b] = efficiency_interval(curve, ours, b)
    return out


def format_percent(fraction: float | None) -> str:
    return "-" if fraction is None else f"{100.0 * fraction:.3g} %"


def fraction_key(fraction: float | None) -> str:
    """A label fraction as a directory / table name: ``all``, ``1pct``, ``10pct``."""
    return "all" if fraction is None else f"{100 * fraction:g}pct"


def _mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if arr.size == 0:
        return float("nan"), None
    return float(arr.mean()), (float(arr.std(ddof=1)) if arr.size > 1 else None)


def format_mean_std(values: Sequence[float], digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    mean, std = _mean_std(values)
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"
