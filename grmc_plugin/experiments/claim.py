"""Whether a run reproduces the paper's headline claim, said in one sentence.

The paper's Table 2 has grmc at d1 0.598 and random initialization at 0.469
with 1 % of NYU Depth v2's labels: +0.129. This library calls the claim
*reproduced* at a run's smallest label budget only when all of these hold:

* grmc - random d1 is at least :data:`CLAIM_MIN_GAIN` (+0.10) on the mean over
  paired fine-tuning seeds,
* its 95 % interval lies above 0 (so the seeds agree), and
* grmc - moco d1 is not below 0 on the mean (where the run has moco), and
* where the run has a budget ladder, grmc's label-efficiency factor over
  random (:func:`~grmc_plugin.experiments.efficiency.efficiency_interval`) is
  at least :data:`CLAIM_MIN_FACTOR` (2x) with its bootstrap interval above 1x.

Anything else is "not reproduced", and the sentence gives each number, so a
reader sees by how much. A win smaller than +0.10 is a real effect and the
verdicts above it say so; it is just not the paper's.

Example::

    >>> from grmc_plugin.experiments.claim import claim_check
    >>> from grmc_plugin.experiments.stats import paired_difference
    >>> gain = paired_difference({0: 0.60, 1: 0.62, 2: 0.61}, {0: 0.48, 1: 0.50, 2: 0.49})
    >>> claim_check(gain, None, "10 labels")["reproduced"]
    True
    >>> small = paired_difference({0: 0.50, 1: 0.52, 2: 0.51}, {0: 0.48, 1: 0.50, 2: 0.49})
    >>> claim_check(small, None, "10 labels")["text"].startswith("The paper's claim is not reproduced")
    True
"""

from __future__ import annotations

from typing import Any, Callable

from grmc_plugin.experiments.efficiency import EfficiencyInterval
from grmc_plugin.experiments.paper import PAPER_TABLE2
from grmc_plugin.experiments.stats import PairedDifference

__all__ = ["CLAIM_MIN_FACTOR", "CLAIM_MIN_GAIN", "PAPER_GAIN", "claim_check"]

#: the smallest grmc - random d1 that counts as the paper's effect (the paper's is +0.129)
CLAIM_MIN_GAIN = 0.10
#: the smallest label-efficiency factor that counts as the paper's ("grmc with 1 % beats random with 3 %")
CLAIM_MIN_FACTOR = 2.0
#: the paper's grmc - random d1 at 1 % of NYU's labels (Table 2)
PAPER_GAIN = PAPER_TABLE2["grmc"][0.01]["d1"] - PAPER_TABLE2["random"][0.01]["d1"]


def claim_check(grmc_random: PairedDifference | None, grmc_moco: PairedDifference | None,
                budget: str, efficiency: EfficiencyInterval | None = None,
                unit: Callable[[float], str] | None = None) -> dict[str, Any]:
    """``{"reproduced": bool | None, "text": str}`` for the smallest budget (``budget`` names it, e.g. "10 labels").

    ``reproduced`` is None when the run cannot decide (no grmc / random pair,
    or a single seed, which has no interval). ``efficiency``: grmc's
    label-efficiency factor over random at that budget (runs with a budget
    ladder); it must then be at least :data:`CLAIM_MIN_FACTOR` with its
    interval above 1x (``unit`` formats its label amounts).
    """
    rule = (f"Reproduced means grmc - random >= {CLAIM_MIN_GAIN:+.2f} d1 with its 95 % interval above 0, and "
            f"grmc >= moco" + (f", and a label-efficiency factor >= {CLAIM_MIN_FACTOR:g}x with its interval above 1x"
                               if efficiency is not None else "")
            + f"; the paper reports grmc - random = {PAPER_GAIN:+.3f} d1 at 1 % of NYU's labels.")
    if grmc_random is None or grmc_random.low is None:
        return {"reproduced": None, "text": f"The paper's claim cannot be decided at {budget}: it needs grmc and "
                f"random on two or more paired seeds. {rule}"}
    parts = [f"grmc - random = {grmc_random.interval_text()}"]
    # on the printed digits, so "+0.100" never reads as short of +0.10 by a float's rounding
    reproduced = round(grmc_random.mean, 3) >= CLAIM_MIN_GAIN and grmc_random.low > 0
    if grmc_moco is not None:
        parts.append(f"grmc - moco = {grmc_moco.interval_text()}")
        reproduced = reproduced and grmc_moco.mean >= 0
    if efficiency is not None:
        parts.append(f"label efficiency {efficiency.text(unit)}")
        e = efficiency.estimate
        big = (e.factor >= CLAIM_MIN_FACTOR) if e.factor is not None else e.max_factor >= CLAIM_MIN_FACTOR
        reproduced = reproduced and big and efficiency.above_one
    word = "reproduced" if reproduced else "not reproduced"
    return {"reproduced": reproduced,
            "text": f"The paper's claim is {word} at {budget}: " + "; ".join(parts) + f". {rule}"}
