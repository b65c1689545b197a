"""Whether a label-efficiency study can see: random init and the image-blind prior only.

A study that compares pretrainings by fine-tuning them with few labels can only
show a difference where the networks learn depth *from the labels*. If random
init does not improve with labels, or never leaves the image-blind label-mean
prior, every init lands on that prior and the study measures noise. This module
checks a study's rows for that, before any pretrained init is looked at:

- (a) random init's mean d1 rises at every step of the budget ladder, by at
  least ``min_rise`` from the smallest budget to the largest;
- (b) on the whole labeled pool (a separate one-off run), random init is at
  least ``min_pool_gain`` above the prior;
- (c) at the smallest budget random init is within ``max_smallest_gap`` of the
  prior (data-starved, like the paper's 1 %);
- (d) the seed std of random init is at most ``max_std`` at every budget above
  the smallest.

Example::

    >>> rows = [dict(method="random", labels=n, seed=s, d1=v + 0.001 * s)
    ...         for n, v in ((10, 0.45), (100, 0.60)) for s in range(3)]
    >>> rows += [dict(method="prior", labels=n, seed=s, d1=0.46) for n in (10, 100) for s in range(3)]
    >>> check = calibration_check(rows)
    >>> check.criteria["a"].passed, round(check.rise, 3)
    (True, 0.15)
    >>> check.criteria["b"].passed is None  # no pool run given
    True
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["Criterion", "Calibration", "calibration_check", "run_calibration"]


@dataclass(frozen=True)
class Criterion:
    """One calibration criterion: what it asks, what was measured, and whether it holds (``None``: not measured)."""

    name: str
    asks: str
    measured: str
    passed: bool | None

    @property
    def mark(self) -> str:
        return {True: "pass", False: "FAIL", None: "not measured"}[self.passed]


@dataclass(frozen=True)
class Calibration:
    """Random init's and the prior's d1 per budget, and the four criteria."""

    budgets: tuple[int, ...]
    random: Mapping[int, tuple[float, float | None, int]]  # labels -> (mean, sample std, seeds)
    prior: Mapping[int, float]  # labels -> mean
    pool: tuple[int, float, float, int] | None  # (labels, random d1, prior d1, seeds) of the whole-pool run
    criteria: Mapping[str, Criterion] = field(default_factory=dict)

    @property
    def rise(self) -> float:
        """Random's mean d1 at the largest budget minus at the smallest."""
        return self.random[self.budgets[-1]][0] - self.random[self.budgets[0]][0]

    @property
    def gain_at_largest(self) -> float:
        """Random - prior (mean d1) at the largest budget."""
        top = self.budgets[-1]
        return self.random[top][0] - self.prior[top]

    @property
    def calibrated(self) -> bool:
        """Every measured criterion holds and (a), (c) and (d) were measured."""
        return all(c.passed is not False for c in self.criteria.values()) and all(
            self.criteria[k].passed for k in ("a", "c", "d"))

    def summary(self) -> str:
        """One sentence: the rise, the gap to the prior at the largest budget, and the verdict."""
        lo, hi = self.budgets[0], self.budgets[-1]
        failed = [k for k, c in self.criteria.items() if c.passed is False]
        verdict = ("the instrument can see (criteria a-d hold where measured)" if not failed
                   else f"the instrument is not calibrated (criteri{'on' if len(failed) == 1 else 'a'} "
                        f"{', '.join(failed)} fail{'s' if len(failed) == 1 else ''})")
        return (f"Instrument: random init's d1 goes {self.random[lo][0]:.3f} -> {self.random[hi][0]:.3f} from {lo} "
                f"to {hi} labels ({self.rise:+.3f}); random - prior at {hi} labels {self.gain_at_largest:+.3f}: "
                f"{verdict}.")

    def markdown(self) -> str:
        """The per-budget table and the criteria as markdown."""
        lines = ["| labels | random d1 (mean ± std) | seeds | prior d1 | random - prior |", "|---|---|---|---|---|"]
        for n in self.budgets:
            mean, std, k = self.random[n]
            spread = "" if std is None else f" ± {std:.3f}"
            lines.append(f"| {n} | {mean:.3f}{spread} | {k} | {self.prior[n]:.3f} | {mean - self.prior[n]:+.3f} |")
        if self.pool is not None and self.pool[0] not in self.budgets:
            n, r, p, k = self.pool
            lines.append(f"| {n} (whole pool) | {r:.3f} | {k} | {p:.3f} | {r - p:+.3f} |")
        lines += ["", "| criterion | asks | measured | holds |", "|---|---|---|---|"]
        lines += [f"| ({c.name}) | {c.asks} | {c.measured} | {c.mark} |" for c in self.criteria.values()]
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {"budgets": list(self.budgets),
                "random": {str(n): dict(zip(("mean", "std", "seeds"), v)) for n, v in self.random.items()},
                "prior": {str(n): v for n, v in self.prior.items()},
                "pool": None if self.pool is None else dict(zip(("labels", "random", "prior", "seeds"), self.pool)),
                "criteria": {k: {"asks": c.asks, "measured": c.measured, "passed": c.passed}
                             for k, c in self.criteria.items()},
                "rise": self.rise, "gain_at_largest": self.gain_at_largest, "calibrated": self.calibrated,
                "text": self.summary()}


def _per_budget(rows: Sequence[Mapping[str, Any]], method: str, protocol: str | None) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {}
    for r in rows:
        if r.get("method") != method or r.get("d1") is None:
            continue
        if protocol is not None and method != "prior" and r.get("protocol", "finetune") != protocol:
            continue
        out.setdefault(int(r["labels"]), []).append(float(r["d1"]))
    return out


def calibration_check(rows: Sequence[Mapping[str, Any]], pool_rows: Sequence[Mapping[str, Any]] = (), *,
                      protocol: str | None = "finetune", min_rise: float = 0.10, min_pool_gain: float = 0.15,
                      max_smallest_gap: float = 0.05, max_std: float = 0.02) -> Calibration:
    """The calibration of a study from its result rows (``method``, ``labels``, ``seed``, ``d1``; demo rows).

    ``rows`` need random init and the prior at two or more budgets; ``pool_rows``
    (optional) are the whole-pool run's random and prior rows. Only those two
    methods are read, so no pretrained init can influence the calibration.
    """
    random, prior = _per_budget(rows, "random", protocol), _per_budget(rows, "prior", protocol)
    budgets = tuple(sorted(set(random) & set(prior)))
    if len(budgets) < 2:
        raise ValueError(f"calibration needs random init and the prior at two or more budgets, got {budgets}")
    stats = {n: (float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else None, len(v))
             for n, v in random.items() if n in budgets}
    prior_mean = {n: float(np.mean(prior[n])) for n in budgets}
    pool = None
    pool_random, pool_prior = _per_budget(pool_rows, "random", protocol), _per_budget(pool_rows, "prior", protocol)
    if pool_random and pool_prior:
        n = max(set(pool_random) & set(pool_prior))
        pool = (n, float(np.mean(pool_random[n])), float(np.mean(pool_prior[n])), len(pool_random[n]))
    means = [stats[n][0] for n in budgets]
    steps = np.diff(means)
    rise = means[-1] - means[0]
    criteria = {
        "a": Criterion("a", f"random rises at every budget step, by >= {min_rise:+.2f} in all",
                       f"steps {', '.join(f'{d:+.3f}' for d in steps)}; in all {rise:+.3f}",
                       bool(np.all(steps > 0) and rise >= min_rise)),
        "b": Criterion("b", f"random on the whole pool >= prior {min_pool_gain:+.2f}",
                       "not run" if pool is None else f"{pool[1]:.3f} - {pool[2]:.3f} = {pool[1] - pool[2]:+.3f} "
                                                      f"({pool[0]} labels)",
                       None if pool is None else pool[1] - pool[2] >= min_pool_gain),
        "c": Criterion("c", f"random within {max_smallest_gap:.2f} of the prior at the smallest budget",
                       f"{means[0] - prior_mean[budgets[0]]:+.3f} at {budgets[0]} labels",
                       abs(means[0] - prior_mean[budgets[0]]) <= max_smallest_gap),
        "d": _std_criterion(stats, budgets[1:], max_std),
    }
    return Calibration(budgets, stats, prior_mean, pool, criteria)


def run_calibration(rows: Sequence[Mapping[str, Any]], pool_rows: Sequence[Mapping[str, Any]] = ()) -> Calibration | None:
    """:func:`calibration_check` of a finished run, or None where it has nothing to calibrate on.

    A run with one budget, or without random init, cannot say whether its
    instrument sees; its report then shows no calibration instead of failing.
    """
    try:
        return calibration_check(rows, pool_rows)
    except ValueError:
        return None


def _std_criterion(stats: Mapping[int, tuple[float, float | None, int]], budgets: Sequence[int],
                   max_std: float) -> Criterion:
    stds = {n: stats[n][1] for n in budgets}
    measured = "; ".join(f"{s:.3f} at {n}" if s is not None else f"one seed at {n}" for n, s in stds.items())
    passed = None if any(s is None for s in stds.values()) else all(s <= max_std for s in stds.values())
    return Criterion("d", f"seed std <= {max_std:.2f} at every budget above the smallest", measured, passed)
