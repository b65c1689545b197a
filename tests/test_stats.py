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
