"""Label efficiency (how many times more labels a baseline needs) and the small number formatting of the tables.

    >>> from grmc_plugin.experiments.efficiency import label_efficiency
    >>> label_efficiency({0.01: 0.5, 0.1: 0.6}, target=0.55, at=0.01).text
    '3.2x'
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

__all__ = ["LabelEfficiency", "label_efficiency"]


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
        unit = unit or _pct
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


def _pct(fraction: float | None) -> str:
    return "-" if fraction is None else f"{100.0 * fraction:.3g} %"


def _fraction_key(fraction: float | None) -> str:
    """A label fraction as a directory / table name: ``all``, ``1pct``, ``10pct``."""
    return "all" if fraction is None else f"{100 * fraction:g}pct"


def _mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if arr.size == 0:
        return float("nan"), None
    return float(arr.mean()), (float(arr.std(ddof=1)) if arr.size > 1 else None)


def _fmt(values: Sequence[float], digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    mean, std = _mean_std(values)
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"
