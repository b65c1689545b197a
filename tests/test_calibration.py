"""The calibration of the label-efficiency study, grmc's label-efficiency factor with its interval, and the claim."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from grmc_plugin.errors import ConfigError
from grmc_plugin.experiments.calibration import calibration_check
from grmc_plugin.experiments.claim import claim_check
from grmc_plugin.experiments.demo import demo_finetune_config, demo_verdict
from grmc_plugin.experiments.demo_settings import DemoSettings
from grmc_plugin.experiments.efficiency import efficiency_interval
from grmc_plugin.experiments.stats import paired_difference
from helpers import load_script

ROOT = Path(__file__).resolve().parents[1]


def _rows(method, curve, spread=0.005, seeds=3, protocol="finetune"):
    """Rows of ``method`` with mean ``curve[labels]`` and seeds ``mean - spread, mean, mean + spread``."""
    offsets = [spread * (k - (seeds - 1) / 2) for k in range(seeds)]
    return [dict(method=method, labels=n, seed=k, d1=v + offsets[k], protocol=protocol)
            for n, v in curve.items() for k in range(seeds)]


PRIOR = {30: 0.46, 100: 0.465, 300: 0.47}


def test_a_calibrated_ladder_passes_every_criterion():
    rows = _rows("random", {30: 0.44, 100: 0.50, 300: 0.58}) + _rows("prior", PRIOR, 0.0, protocol="prior")
    pool = _rows("random", {1000: 0.66}, seeds=1) + _rows("prior", {1000: 0.47}, 0.0, seeds=1, protocol="prior")
    check = calibration_check(rows, pool)
    assert {k: c.passed for k, c in check.criteria.items()} == {"a": True, "b": True, "c": True, "d": True}
    assert check.calibrated and check.rise == pytest.approx(0.14) and check.gain_at_largest == pytest.approx(0.11)
    assert "the instrument can see" in check.summary() and "| 1000 (whole pool) | 0.660 |" in check.markdown()
    assert check.to_dict()["criteria"]["b"]["passed"] is True
    # a ladder that ends on the whole pool is its own criterion b, and its table has no extra row
    top = calibration_check(rows + pool, pool)
    assert top.budgets[-1] == 1000 and top.criteria["b"].passed and "(whole pool) |" not in top.markdown()


@pytest.mark.parametrize("curve, spread, pool_gain, fails", [
    ({30: 0.44, 100: 0.43, 300: 0.58}, 0.005, 0.2, "a"),  # dips between two budgets
    ({30: 0.44, 100: 0.48, 300: 0.52}, 0.005, 0.2, "a"),  # rises, but by less than +0.10
    ({30: 0.44, 100: 0.50, 300: 0.58}, 0.005, 0.1, "b"),  # the whole pool is not 0.15 above the prior
    ({30: 0.38, 100: 0.47, 300: 0.58}, 0.005, 0.2, "c"),  # the smallest budget is far below the prior
    ({30: 0.44, 100: 0.50, 300: 0.58}, 0.05, 0.2, "d"),  # seed std 0.05 above the smallest budget
])
def test_each_criterion_fails_on_its_own(curve, spread, pool_gain, fails):
    rows = _rows("random", curve, spread) + _rows("prior", PRIOR, 0.0, protocol="prior")
    pool = _rows("random", {1000: 0.47 + pool_gain}, seeds=1) + _rows("prior", {1000: 0.47}, 0.0, 1, "prior")
    check = calibration_check(rows, pool)
    assert [k for k, c in check.criteria.items() if c.passed is False] == [fails]
    assert not check.calibrated and f"criterion {fails} fails" in check.summary()


def test_calibration_reads_random_and_the_prior_only():
    base = _rows("random", {30: 0.44, 100: 0.50}) + _rows("prior", {30: 0.46, 100: 0.46}, 0.0, protocol="prior")
    with_grmc = base + _rows("grmc", {30: 0.9, 100: 0.1}) + _rows("random", {30: 0.1, 100: 0.9}, protocol="frozen")
    assert calibration_check(with_grmc).to_dict() == calibration_check(base).to_dict()
    assert calibration_check(base).criteria["b"].passed is None  # no pool run: not measured, not passed
    with pytest.raises(ValueError, match="two or more budgets"):
        calibration_check(_rows("random", {30: 0.4}) + _rows("prior", {30: 0.4}, protocol="prior"))


def test_efficiency_interval_interpolates_in_log_labels_and_resamples_seeds():
    base = {10: {0: 0.40, 1: 0.45, 2: 0.41}, 100: {0: 0.60, 1: 0.62, 2: 0.61}}
    e = efficiency_interval(base, {0: 0.52, 1: 0.49, 2: 0.50}, 10)
    # random's means 0.42 -> 0.61: grmc's 0.5033 is 43.9 % of the way, 10^0.439 = 2.74x
    assert e.estimate.factor == pytest.approx(10 ** ((0.503333 - 0.42) / 0.19), rel=1e-4)
    assert e.low <= e.estimate.factor <= e.high and e.low > 1 and e.above_one
    assert e.text().startswith("2.7x [")
    # above random's whole range: no factor can be interpolated
    top = efficiency_interval(base, {0: 0.70, 1: 0.71, 2: 0.72}, 10)
    assert not top.measurable and top.text(lambda n: f"{n:g} labels").startswith("not measurable")
    # below random at the same budget: no gain, and the interval starts at 1x
    low = efficiency_interval(base, {0: 0.30, 1: 0.31, 2: 0.32}, 10)
    assert low.estimate.text == "<= 1x" and low.low == 1.0 and not low.above_one
    with pytest.raises(ValueError, match="share no seed"):
        efficiency_interval(base, {7: 0.5}, 10)


def test_the_claim_needs_the_label_efficiency_factor_where_there_is_one():
    gain = paired_difference({0: 0.60, 1: 0.62, 2: 0.61}, {0: 0.48, 1: 0.50, 2: 0.49})
    assert claim_check(gain, None, "30 labels")["reproduced"] is True
    flat = {30: {0: 0.48, 1: 0.50, 2: 0.49}, 300: {0: 0.62, 1: 0.64, 2: 0.63}}
    steep = {30: {0: 0.48, 1: 0.50, 2: 0.49}, 300: {0: 0.90, 1: 0.92, 2: 0.91}}
    ours = {0: 0.60, 1: 0.62, 2: 0.61}
    # on the flat curve random needs ~6x the labels; on the steep one 10^(0.12 / 0.42) = 1.9x, short of 2x
    assert claim_check(gain, None, "30 labels", efficiency_interval(flat, ours, 30))["reproduced"] is True
    short = claim_check(gain, None, "30 labels", efficiency_interval(steep, ours, 30))
    assert short["reproduced"] is False and "label efficiency 1.9x" in short["text"]


def test_demo_verdict_prints_the_calibration_and_a_factor_per_budget():
    s = DemoSettings(labels=(30, 100, 300), seeds=(0, 1, 2), curve_methods=("random", "grmc", "moco"),
                     smallest_only_methods=()).resolved()
    rows = (_rows("random", {30: 0.44, 100: 0.50, 300: 0.58}) + _rows("grmc", {30: 0.47, 100: 0.52, 300: 0.59})
            + _rows("moco", {30: 0.45, 100: 0.51, 300: 0.58}) + _rows("prior", PRIOR, 0.0, protocol="prior"))
    v = demo_verdict(rows, s)
    assert v["calibration"]["calibrated"] and "Instrument: random init's d1 goes 0.440 -> 0.580" in v["text"]
    assert [e["labels"] for e in v["label_efficiency"]] == [30, 100]
    assert "grmc at 30 labels: 1.8x [" in v["text"]
    assert v["claim"]["reproduced"] is False and "label efficiency 1.8x" in v["claim"]["text"]
    # a random-only run (the calibration) has no claim to check
    alone = DemoSettings(labels=(30, 300), seeds=(0, 1, 2), curve_methods=("random",), smallest_only_methods=(),
                         pretrain_methods=()).resolved()
    only = demo_verdict([r for r in rows if r["method"] in ("random", "prior")], alone)
    assert only["claim"] is None and only["calibration"] is not None and only["label_efficiency"] == []


def test_finetune_epochs_sets_each_budgets_steps_and_never_fewer_than_min_steps():
    s = DemoSettings(finetune={"trainer": {"max_epochs": 20, "min_steps": 150}, "data": {"batch_size": 8}},
                     labels=(10, 100, 300)).resolved()
    assert [s.finetune_steps_for(n) for n in (10, 100, 300, 305)] == [150, 260, 760, 780]
    cfg = demo_finetune_config(s, "finetune", "random", 300, 0, Path("r"))
    assert cfg["trainer"]["max_steps"] == 760 and cfg["trainer"]["val_every_n_steps"] == 126
    # a length in steps replaces the default's epochs and their floor: every budget trains that many
    fixed = DemoSettings(finetune={"trainer": {"max_steps": 150}}).resolved()
    assert fixed.finetune["trainer"] == {"max_steps": 150, "max_epochs": None, "min_steps": None, "val_every_n_steps": 25}
    assert fixed.finetune_steps_for(300) == fixed.finetune_steps_for(10) == 150
    assert demo_finetune_config(fixed, "finetune", "random", 300, 0, Path("r"))["trainer"]["val_every_n_steps"] == 25
    # the demo's defaults: 16 epochs, so its whole-pool budget trains longer than its 1 %
    assert [DemoSettings().resolved().finetune_steps_for(n) for n in DemoSettings().labels] == [150, 2000]
    with pytest.raises(ConfigError, match="--finetune-epochs must be a positive integer"):
        DemoSettings(finetune={"trainer": {"max_epochs": 0}}).resolved()


def test_demo_methods_flag_fine_tunes_those_inits_at_every_budget_and_pretrains_those_that_train():
    from grmc_plugin.cli import build_parser, demo_settings_from_args

    def settings(*argv):
        return demo_settings_from_args(build_parser().parse_args(["demo", *argv])).resolved()

    s = settings("--methods", "random", "grmc", "--labels", "30", "300", "--train-images", "3000")
    assert s.methods == ("random", "grmc") and s.pretrain_methods == ("grmc",) and s.smallest_only_methods == ()
    assert s.train_images == 3000
    assert settings("--methods", "random").pretrain_methods == ()
    with pytest.raises(ConfigError, match="registered methods.*nope"):
        settings("--methods", "random", "nope")
    # every method that trains is pretrained, with the shared settings its constructor takes
    s = settings("--methods", "random", "grmc", "rotation", "exemplar")
    assert s.pretrain_methods == ("grmc", "rotation", "exemplar")
    assert "queue_size" in s.pretrain_arguments("grmc") and "queue_size" not in s.pretrain_arguments("rotation")
    assert s.pretrain_arguments("exemplar")["num_exemplars"] == s.unlabeled_images  # Exemplar's seeds: the whole set
    assert {k: v for k, v in s.pretrain_arguments("grmc").items() if k != "queue_size"} == {
        k: v for k, v in s.pretrain_arguments("moco").items() if k != "queue_size"}


@pytest.mark.slow
def test_calibrate_script_runs_random_and_the_prior_and_writes_its_table(tmp_path, capsys):
    out = tmp_path / "cal"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "calibrate.py"), "--out", str(out), "--labels", "2", "4",
           "--seeds", "0", "1", "--epochs", "2", "--min-steps", "2", "--input-size", "32", "32",
           "--train-images", "8", "--val-scenes", "4", "--no-progress", "--jobs", "1"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    saved = json.loads((out / "calibration.json").read_text())
    assert saved["budgets"] == [2, 4] and saved["pool"]["labels"] == 8
    assert set(saved["criteria"]) == {"a", "b", "c", "d"} and "Instrument:" in done.stdout
    assert (out / "calibration.md").read_text().startswith("# Calibration")
    assert not (out / "ladder" / "data").exists()  # nothing is pretrained, so no unlabeled scenes are rendered
    # a bad value: one line, exit 2 (in this process: the script's main, without another interpreter start)
    calibrate = load_script(ROOT / "benchmarks" / "calibrate.py")
    assert calibrate.main(["--out", str(out), "--labels", "20", "--train-images", "8", "--no-pool"]) == 2
    assert "labels must be counts in [1, train_images=8]" in capsys.readouterr().err


@pytest.mark.slow
def test_ablation_script_reruns_the_studys_pretraining_cell_with_one_setting_changed(tmp_path, capsys):
    from grmc_plugin.experiments.benchmark import BenchmarkSettings, run_benchmark

    study = tmp_path / "study"
    run_benchmark(BenchmarkSettings(quick=True, out=str(study), tables=(2,), methods=("random", "grmc"),
                                    table2_methods=("random", "grmc"), label_fractions=(0.05,),
                                    pretrain={"probe": {"every_n_steps": 1}},
                                    progress=False))
    # the script's main in this process (each variant's pretraining is its own grmc pretrain process)
    ablate = load_script(ROOT / "benchmarks" / "ablate_pretraining.py")
    assert ablate.main(["--study", str(study), "--out", str(tmp_path / "abl"), "--seeds", "0", "--variants",
                        "query01", "--jobs", "1"]) == 0
    done = capsys.readouterr()
    cfg = json.loads((study / "pretrain" / "grmc-resnet18-seed0" / "cell.json").read_text())["config"]
    variant = yaml.safe_load((tmp_path / "abl" / "grmc-query01-seed0" / "ablation.yaml").read_text())
    assert variant["model"].pop("input_standardize") is False and cfg["model"].pop("input_standardize", True)
    assert variant["model"] == cfg["model"] and variant["trainer"]["seed"] == cfg["trainer"]["seed"] == 0
    assert (tmp_path / "abl" / "grmc-query01-seed0" / "encoder.json").is_file()
    assert "| study (seed 0) |" in done.out and "| query01 (seed 0) |" in done.out
    with pytest.raises(SystemExit, match="is not a finished pretraining cell"):
        ablate.main(["--study", str(tmp_path / "nothing")])
