"""Paired differences over seeds: the interval, and verdicts that never overclaim."""

import math

import pytest

from grmc_plugin.experiments.stats import paired_difference


def test_interval_matches_the_t_formula():
    ours, base = {0: 0.52, 1: 0.55, 2: 0.50, 3: 0.58}, {0: 0.41, 1: 0.47, 2: 0.44, 3: 0.45}
    d = paired_difference(ours, base, metric="d1")
    diffs = [0.11, 0.08, 0.06, 0.13]
    mean = sum(diffs) / 4
    sd = math.sqrt(sum((x - mean) ** 2 for x in diffs) / 3)
    half = 3.182446305284263 * sd / 2  # t(0.975, 3)
    assert d.mean == pytest.approx(mean) and d.low == pytest.approx(mean - half) and d.high == pytest.approx(mean + half)
    assert d.wins == 4 and d.significant and d.favours_method
    assert d.verdict("grmc", "random").startswith("grmc is significantly better than random in d1")


def test_interval_containing_zero_is_no_significant_difference_even_with_a_positive_mean():
    d = paired_difference({0: 0.40, 1: 0.36, 2: 0.41}, {0: 0.37, 1: 0.38, 2: 0.36}, metric="d1")
    assert d.mean > 0 and d.low < 0 < d.high and not d.significant
    text = d.verdict("grmc", "random")
    assert text.startswith("no significant difference") and "2 of 3 seeds" in text and "**" not in text


def test_lower_is_better_metrics_and_worse_verdicts():
    d = paired_difference({0: 0.30, 1: 0.31, 2: 0.29}, {0: 0.20, 1: 0.22, 2: 0.21}, metric="rel")
    assert d.significant and not d.favours_method and d.wins == 0
    assert "significantly worse" in d.verdict("grmc", "random")


def test_one_seed_gives_no_interval_and_no_verdict():
    d = paired_difference({0: 0.5}, {0: 0.4, 1: 0.3})
    assert d.n == 1 and d.low is None and not d.significant
    assert d.verdict("grmc", "random").startswith("not enough seeds")
    with pytest.raises(ValueError, match="no common seeds"):
        paired_difference({0: 0.5}, {1: 0.4})


def _diff(gains, base=0.45):
    return paired_difference({k: base + g for k, g in enumerate(gains)}, {k: base for k in range(len(gains))})


@pytest.mark.parametrize("grmc_random, grmc_moco, reproduced", [
    ((0.11, 0.12, 0.13), (0.01, 0.02, 0.00), True),      # the paper's size, seeds agree, level with moco
    ((0.10, 0.10, 0.10), None, True),                    # exactly the threshold, no moco in the run
    ((0.06, 0.07, 0.08), (0.01, 0.02, 0.00), False),     # significant, but a seventh of the paper's effect
    ((0.30, -0.05, 0.05), (0.01, 0.02, 0.00), False),    # mean +0.10 but the interval contains 0
    ((0.11, 0.12, 0.13), (-0.02, -0.01, -0.03), False),  # beats random by enough, but below moco
])
def test_claim_check_needs_the_paper_size_gain_with_agreeing_seeds_and_grmc_at_least_moco(
        grmc_random, grmc_moco, reproduced):
    from grmc_plugin.experiments.claim import claim_check

    claim = claim_check(_diff(grmc_random), _diff(grmc_moco) if grmc_moco else None, "10 labels")
    assert claim["reproduced"] is reproduced
    word = "is reproduced" if reproduced else "is not reproduced"
    assert claim["text"].startswith(f"The paper's claim {word} at 10 labels") and "+0.129" in claim["text"]
    assert _diff(grmc_random).interval_text() in claim["text"] and "**" not in claim["text"]
    assert ("grmc - moco = " in claim["text"]) is (grmc_moco is not None)


def test_claim_check_without_an_interval_decides_nothing():
    from grmc_plugin.experiments.claim import claim_check

    for one in (None, _diff((0.2,))):
        claim = claim_check(one, None, "1 % of the labels")
        assert claim["reproduced"] is None and claim["text"].startswith("The paper's claim cannot be decided")
