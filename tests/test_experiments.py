"""``grmc benchmark`` (the paper's grid) and ``grmc demo`` (CPU demo + report), with the tiniest settings."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from grmc_plugin import experiments as ex
from grmc_plugin.experiments import cells, paper
from grmc_plugin.errors import ConfigError
from grmc_plugin.experiments import (
    BenchmarkSettings,
    DemoSettings,
    label_efficiency,
    run_benchmark,
    run_demo,
)
from grmc_plugin.metrics import METRIC_NAMES
from grmc_plugin.runtime import environment_text, numerics_environment

PAPER_RANDOM_D1 = {0.01: 0.469, 0.03: 0.530, 0.05: 0.623, 0.10: 0.685}


# --------------------------------------------------------------------------------------
# label efficiency on hand-made curves
# --------------------------------------------------------------------------------------
def test_label_efficiency_interpolates_the_crossing_in_log_fraction():
    eff = label_efficiency(PAPER_RANDOM_D1, target=0.598, at=0.01)
    # crosses between 3 % (0.530) and 5 % (0.623): t = 0.068 / 0.093 along log(3 %)..log(5 %)
    t = (0.598 - 0.530) / (0.623 - 0.530)
    expected = math.exp(math.log(0.03) + t * (math.log(0.05) - math.log(0.03))) / 0.01
    assert eff.reached and eff.factor == pytest.approx(expected, rel=1e-9)
    assert eff.factor == pytest.approx(4.36, abs=0.01)
    assert eff.text == "4.4x"
    assert "4.4x the labels" in eff.describe()
    # a target met exactly at a measured point gives exactly that ratio
    assert label_efficiency(PAPER_RANDOM_D1, target=0.530, at=0.01).factor == pytest.approx(3.0)
    # the paper's 5 % point: random reaches grmc's 0.701 only beyond 10 %
    assert label_efficiency(PAPER_RANDOM_D1, target=0.701, at=0.05).text == "> 2x"


def test_label_efficiency_not_reached_and_already_matched():
    eff = label_efficiency(PAPER_RANDOM_D1, target=0.70, at=0.01)
    assert not eff.reached and eff.factor is None and eff.fraction is None
    assert eff.max_factor == pytest.approx(10.0)
    assert eff.text == "> 10x"
    assert "does not reach" in eff.describe()
    same = label_efficiency(PAPER_RANDOM_D1, target=0.40, at=0.01)
    assert same.factor == 1.0 and same.text == "<= 1x"
    # a single-point curve cannot show any gain
    assert label_efficiency({0.01: 0.3}, target=0.5, at=0.01).text == "not reached"
    # non-monotone curve: the first crossing counts
    assert label_efficiency({1: 0.1, 2: 0.6, 4: 0.2, 8: 0.9}, target=0.5, at=1).factor < 2.0


def test_label_efficiency_lower_is_better_and_errors():
    rel = {0.01: 0.30, 0.1: 0.20}
    eff = label_efficiency(rel, target=0.25, at=0.01, higher_is_better=False)
    assert eff.factor == pytest.approx(math.sqrt(10.0))  # halfway in log space between 1 % and 10 %
    with pytest.raises(ValueError, match="no point at"):
        label_efficiency(rel, target=0.25, at=0.03)
    with pytest.raises(ValueError, match="empty"):
        label_efficiency({}, target=0.5, at=0.01)
    with pytest.raises(ValueError, match="non-finite"):
        label_efficiency({0.01: float("nan")}, target=0.5, at=0.01)


def test_steps_multiple_keeps_the_run_length_and_caps_the_interval():
    # The run is never lengthened to a multiple of the interval: fit_resuming saves the final step.
    assert cells.steps_multiple(750, 500) == (750, 500)
    assert cells.steps_multiple(3, 500) == (3, 3)
    assert cells.steps_multiple(1000, 500) == (1000, 500)


def test_cached_synthetic_lists_the_names_its_items_carry():
    ds = cells.cached_synthetic(4, (32, 32), split="train")
    assert ds.names == [ds[i]["name"] for i in range(4)]


def test_materialized_unlabeled_folder_holds_the_synthetic_renders(tmp_path):
    from grmc_plugin.data.folder import ImageFolder
    from grmc_plugin.data.synthetic import SyntheticRGBD

    root = ex.materialize_unlabeled(tmp_path / "u", 3, (32, 40))
    ref = SyntheticRGBD(num_images=3, size=(32, 40), split="unlabeled", load_depth=False)
    folder = ImageFolder(root)
    assert len(folder) == 3
    for i in range(3):
        assert np.array_equal(np.asarray(folder[i]), ref[i]["rgb"])  # PNG is lossless
    mtime = (root / "000000.png").stat().st_mtime_ns
    ex.materialize_unlabeled(root, 3, (32, 40))  # complete: not rendered again
    assert (root / "000000.png").stat().st_mtime_ns == mtime
    ex.materialize_unlabeled(root, 2, (32, 40))  # another spec replaces the folder
    assert len(ImageFolder(root)) == 2


# --------------------------------------------------------------------------------------
# the benchmark grid
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def imagenet_weights(tmp_path_factory) -> Path:
    """A local timm resnet18 weights file (random weights: nothing is downloaded)."""
    import timm
    from safetensors.torch import save_file

    path = tmp_path_factory.mktemp("weights") / "resnet18.safetensors"
    torch.manual_seed(0)
    save_file({k: v.contiguous() for k, v in timm.create_model("resnet18").state_dict().items()}, str(path))
    return path


QUICK = dict(quick=True, input_size=(32, 32), synthetic_unlabeled=8, synthetic_test=4,
             pretrain={"trainer": {"max_steps": 2}}, finetune={"trainer": {"max_steps": 2}}, progress=False)


@pytest.fixture(scope="module")
def quick_run(module_tmp_path, imagenet_weights):
    out = module_tmp_path / "bench"
    settings = BenchmarkSettings(out=str(out), imagenet_weights=str(imagenet_weights), **QUICK)
    return out, settings, run_benchmark(settings)


@pytest.mark.slow
def test_quick_benchmark_fills_every_cell_of_all_three_tables(quick_run):
    out, _, result = quick_run
    rows = result["rows"]
    assert result["failed"] == []
    assert all(r["status"] == "ok" for r in rows), [r["status"] for r in rows if r["status"] != "ok"]
    t1 = [r for r in rows if r["table"] == 1]
    t2 = [r for r in rows if r["table"] == 2]
    t3 = [r for r in rows if r["table"] == 3]
    assert {(r["head"], r["method"]) for r in t1} == {(h, m) for h in paper.HEADS for m in ex.TABLE1_METHODS}
    assert {(r["method"], r["label_fraction"]) for r in t2} == {
        (m, f) for m in (*ex.TABLE2_METHODS, "prior") for f in paper.LABEL_FRACTIONS}
    # the image-blind prior: no run, the labels of the seed's fine-tuning cells, scored on the same test split
    prior = {r["label_fraction"]: r for r in t2 if r["method"] == "prior"}
    random = {r["label_fraction"]: r for r in t2 if r["method"] == "random"}
    for f, row in prior.items():
        assert row["run_dir"] == "" and row["num_labeled"] == random[f]["num_labeled"]
        assert row["num_images"] == 4 and row["eval_data"] == random[f]["eval_data"]
    from grmc_plugin.data.labels import read_subset_file, select_labeled_subset
    from grmc_plugin.experiments.cells import cached_synthetic

    names = cached_synthetic(200, (32, 32), split="train").names
    used = read_subset_file(Path(random[0.05]["run_dir"]) / "labeled_subset.txt")
    assert sorted(used) == sorted(names[i] for i in select_labeled_subset(names, num_labels=10, seed=0))
    assert {r["num_labeled"] for r in t2} == {2, 6, 10, 20}  # 1/3/5/10 % of the 200 quick training scenes
    assert {r["method"] for r in t3} == set(ex.TABLE3_METHODS) and {r["eval_set"] for r in t3} == {"shift"}
    for r in rows:
        for metric in METRIC_NAMES:
            assert math.isfinite(r[metric]), (r["method"], metric)
        assert 0.0 <= r["d1"] <= r["d2"] <= r["d3"] <= 1.0 and r["rel"] > 0
    # 6 pretrainable methods minus random/imagenet = 4 pretraining runs (shared by the seed), 20 fine-tunes
    assert result["trained"] == 4 + 12 + 8
    # Table 3 evaluates the Table-1 DenseDepth models again, on another split: other numbers, same cells
    for method in ex.TABLE3_METHODS:
        one = next(r for r in t1 if r["head"] == "densedepth" and r["method"] == method)
        three = next(r for r in t3 if r["method"] == method)
        assert one["run_dir"] == three["run_dir"] and one["rel"] != three["rel"]


@pytest.mark.slow
def test_quick_benchmark_writes_results_md_and_csv(quick_run):
    out, _, result = quick_run
    md = (out / "results.md").read_text()
    for text in ("## Table 1", "## Table 2", "## Table 3", "not comparable", "NOT Make3D", "Smoke run"):
        assert text in md
    # a smoke run decides nothing: no comparison, verdict or efficiency factor, nothing bold but the banner
    assert "Label efficiency" not in md and "Verdict" not in md and "x**" not in md
    assert "*paper*" not in md  # the paper's NYU numbers are never shown next to synthetic results
    assert md.count("| imagenet |") == 2  # one row per head
    with open(out / "results.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 12 + 8 + 4 + 4  # Table 1, Table 2 (+ its 4 prior rows), Table 3
    assert "| prior | d1 |" in md and "`prior`: the per-pixel geometric mean" in md
    # the set-up the last digits depend on, in both files
    saved = json.loads((out / "results.json").read_text())["environment"]
    assert saved["packages"]["torch"] == torch.__version__.split("+")[0]
    assert f"Software and CPU of this invocation: Python {saved['python']}" in md and saved["cpu_kernels"] in md
    assert set(METRIC_NAMES) <= set(table[0])
    grmc_t1 = next(r for r in table if r["table"] == "1" and r["method"] == "grmc" and r["head"] == "fcrn")
    row = next(r for r in result["rows"] if r["table"] == 1 and r["method"] == "grmc" and r["head"] == "fcrn")
    assert float(grmc_t1["d1"]) == pytest.approx(row["d1"])
    # each cell keeps its evaluation files and a complete marker
    cell = Path(row["run_dir"])
    assert json.loads((cell / "cell.json").read_text())["evals"]["test"]["d1"] == pytest.approx(row["d1"])
    assert (cell / "eval_test" / "per_image.csv").is_file()
    assert not (cell / "checkpoints" / "last.ckpt").exists()  # --quick prunes checkpoints once evaluated


def test_cpu_profile_plans_table2_with_five_seeds_on_two_pretraining_seeds():
    from grmc_plugin.experiments.grid import plan_cells, pretrain_seed_for

    s = BenchmarkSettings(profile="cpu").resolved()
    assert s.preset == "cpu" and not s.smoke and s.tables == (2,) and s.finetune["model"]["lr"] == 1e-3
    plan = plan_cells(s)
    # random/rotation/moco/grmc x 1/10 % x 5 seeds, the frozen readout at 1 %, and random alone at 100 %
    assert len(plan.finetunes) == 4 * 2 * 5 + 4 * 5 + 5
    assert {c["method"] for c in plan.finetunes} == {"random", "rotation", "moco", "grmc"}
    assert {c["method"] for c in plan.finetunes if c["fraction"] == 1.0} == {"random"}
    frozen = [c for c in plan.finetunes if c.get("protocol") == "frozen"]
    assert len(frozen) == 20 and {c["fraction"] for c in frozen} == {0.01}
    assert plan.pre_methods == ["grmc", "moco", "rotation"] and plan.pre_seeds == [0, 1]
    assert [pretrain_seed_for(s, plan, k) for k in s.seeds] == [0, 1, 0, 1, 0]
    from grmc_plugin.experiments.grid import benchmark_pretrain_config

    cfg = benchmark_pretrain_config(s, "grmc", "resnet18", 0, Path("r"), "data", 2400)
    assert cfg["model"]["bn_splits"] == 4 and cfg["model"]["lr_schedule"] == "constant"
    assert cfg["model"]["proj_batch_norm"] is True
    assert cfg["probe"]["data"] == "synthetic"
    # on NYU the probe reads the training file's train split, never the test file the tables score
    nyu = dataclasses.replace(s, profile=None, nyu="nyu_data.zip", nyu_test="nyu_test.zip")
    assert benchmark_pretrain_config(nyu, "grmc", "resnet18", 0, Path("r"), "data", 2400)["probe"] == {
        "data": "nyu_data.zip", "split": "train", "every_n_steps": s.pretrain["probe"]["every_n_steps"]}
    from grmc_plugin.experiments.grid import benchmark_finetune_config

    # the profile fine-tunes with fused Adam; the other presets' cells keep their recorded settings
    ft = benchmark_finetune_config(s, "random", "resnet18", "densedepth", 0, Path("r"), 0.01, 10)
    assert ft["model"]["fused_adam"] is True and ft["model"]["lr_schedule"] == "cosine"
    # 20 epochs of each budget's labels at batch 8, never fewer than 150 steps
    assert ft["trainer"]["max_steps"] == 150 and "freeze_encoder" not in ft["model"]
    assert benchmark_finetune_config(s, "random", "resnet18", "densedepth", 0, Path("r"), 0.1, 100)["trainer"][
        "max_steps"] == 20 * 13
    assert benchmark_finetune_config(s, "random", "resnet18", "densedepth", 0, Path("r"), 1.0, 1000)["trainer"][
        "max_steps"] == 20 * 125
    assert benchmark_finetune_config(s, "grmc", "resnet18", "densedepth", 0, Path("r"), 0.01, 10, frozen=True)["model"][
        "freeze_encoder"] is True
    other = benchmark_finetune_config(BenchmarkSettings(quick=True).resolved(), "random", "resnet18", "densedepth", 0,
                                      Path("r"), 0.01, 2)
    assert "fused_adam" not in other["model"] and "lr_schedule" not in other["model"]
    with pytest.raises(ConfigError, match=r"finetune\.model\.fused_adam must be true or false"):
        BenchmarkSettings(profile="cpu", finetune={"model": {"fused_adam": "yes"}}).resolved()
    # explicit choices still win over the profile's
    assert BenchmarkSettings(profile="cpu", seeds=(3, 4)).resolved().seeds == (3, 4)
    # also where the choice equals the common default: --seeds 0 ran 5 seeds, --tables 1 2 3 ran table 2
    chosen = BenchmarkSettings(profile="cpu", seeds=(0,), tables=(1, 2, 3), finetune={"model": {"lr": 1e-4}}).resolved()
    assert (chosen.seeds, chosen.tables, chosen.finetune["model"]["lr"]) == ((0,), (1, 2, 3), 1e-4)
    assert BenchmarkSettings().resolved().seeds == (0,) and BenchmarkSettings().resolved().tables == (1, 2, 3)
    with pytest.raises(ConfigError, match="--finetune-lr"):
        BenchmarkSettings(profile="cpu", finetune={"model": {"lr": -1.0}}).resolved()
    # a key given replaces the profile's one key; DepthModel's default is left out of the cells' configs
    plain = BenchmarkSettings(profile="cpu", finetune={"model": {"fused_adam": False}}).resolved()
    assert plain.finetune["model"] == {"lr": 1e-3, "lr_schedule": "cosine", "fused_adam": False}
    model = benchmark_finetune_config(plain, "random", "resnet18", "densedepth", 0, Path("r"), 0.01, 10)["model"]
    assert "fused_adam" not in model and model["lr_schedule"] == "cosine"
    with pytest.raises(ConfigError, match="profile"):
        BenchmarkSettings(profile="cpu", quick=True).resolved()


@pytest.mark.slow
def test_table2_markdown_gives_paired_intervals_and_the_factor_only_for_a_significant_win():
    from grmc_plugin.experiments.tables import benchmark_markdown

    s = BenchmarkSettings(profile="cpu").resolved()

    def rows(method, base, step=0.0):
        return [dict(table=2, method=method, label_fraction=f, seed=k, num_labeled=int(f * 1000), status="ok",
                     d1=base + 0.5 * f + 0.01 * k + (step if k % 2 else 0), d2=0.8, d3=0.9)
                for f in s.label_fractions for k in s.seeds]

    desc = {"test": "synthetic test"}
    clear = rows("random", 0.40) + rows("rotation", 0.39) + rows("moco", 0.41) + rows("grmc", 0.45)
    md = benchmark_markdown(clear, s, desc, "shift")
    assert "| grmc - random | +0.050 [95 % CI +0.050, +0.050] ✓" in md
    assert "grmc is significantly better than random" in md and "**" not in md.split("## Table 2")[1]
    # random's mean curve 0.425 / 0.47 / 0.92: grmc's 0.475 at 1 % is matched at ~10.3 % of the labels
    assert "Label efficiency (the labels random init needs to match grmc's d1" in md
    assert "- grmc at 1 %: 10.3x [" in md and "- grmc at 10 %: " in md
    assert ("Fine-tuning: fused Adam lr 0.001 (cosine decay), batch 8, 20 epochs of each budget's labels (at least "
            "150 steps); on the whole pool only random; the frozen readout trains the head alone") in md
    assert "Calibration of this run" not in md  # it needs the prior's rows
    # with the image-blind prior's rows: a row of its own, and every init against it
    prior = [dict(r, method="prior", d1=0.44 + 0.01 * r["seed"]) for r in rows("random", 0.0)]
    md = benchmark_markdown(clear + prior, s, desc, "shift")
    assert "| prior | d1 |" in md and "| grmc - prior |" in md and "| random - prior |" in md
    assert "| prior - random |" not in md and "| grmc - random | +0.050 [95 % CI +0.050, +0.050] ✓" in md
    # random rises 0.425 -> 0.92 and starts near the prior's 0.46: the run's own calibration holds
    assert "Calibration of this run" in md and "| (a) |" in md and "the instrument can see" in md
    assert "= +0.460 (1000 labels) | pass |" in md  # the 100 % budget is the whole pool: criterion (b)
    # the frozen readout's rows: a table and paired differences of their own
    frozen = [dict(r, protocol="frozen", d1=r["d1"] - 0.1) for r in clear if r["label_fraction"] == 0.01]
    md = benchmark_markdown(clear + prior + frozen, s, desc, "shift")
    assert "### Frozen encoder, 1 % (10 labels)" in md
    assert "grmc is significantly better than random" in md.split("### Frozen encoder")[1]
    assert "| random | d1 | 0.425 ± 0.016 |" in md  # the fine-tuned table never mixes in the frozen rows
    noisy = rows("random", 0.40) + rows("rotation", 0.39) + rows("moco", 0.41) + rows("grmc", 0.38, step=0.06)
    md = benchmark_markdown(noisy, s, desc, "shift")
    assert "no significant difference between grmc and random" in md
    assert "The paper's claim is not reproduced at 1 % of the labels" in md
    # +0.05 on every seed is significant, but not the paper's size; +0.12 on every seed (above moco) is
    assert "The paper's claim is not reproduced at 1 %" in benchmark_markdown(clear, s, desc, "shift")
    big = rows("random", 0.40) + rows("rotation", 0.39) + rows("moco", 0.41) + rows("grmc", 0.52)
    assert "The paper's claim is reproduced at 1 % of the labels" in benchmark_markdown(big, s, desc, "shift")
    # a ladder whose random curve lacks a budget has no factor: the gap alone must not pass the claim
    holed = [r for r in big if not (r["method"] == "random" and r["label_fraction"] == 1.0)]
    md = benchmark_markdown(holed, s, desc, "shift")
    assert "The paper's claim cannot be decided at 1 % of the labels" in md and "is reproduced" not in md


@pytest.mark.slow
def test_rerun_skips_finished_cells_and_redoes_only_unfinished_ones(quick_run, monkeypatch):
    out, settings, first = quick_run
    import grmc_plugin.experiments.cells

    def no_training(*args, **kwargs):
        raise AssertionError("a finished cell was trained again")

    with monkeypatch.context() as m:
        m.setattr(grmc_plugin.experiments.cells, "pretrain", no_training)  # what the cells call
        m.setattr(grmc_plugin.experiments.cells, "finetune", no_training)
        again = run_benchmark(settings)
    assert again["trained"] == 0 and again["evaluated"] == 0 and again["skipped"] == 4 + 20
    assert [r["d1"] for r in again["rows"]] == [r["d1"] for r in first["rows"]]

    # a cell killed before it was complete (no cell.json) is redone, and only that one
    victim = next(r for r in first["rows"] if r["table"] == 2 and r["method"] == "grmc")
    (Path(victim["run_dir"]) / "cell.json").unlink()
    redo = run_benchmark(settings)
    assert redo["trained"] == 1 and redo["skipped"] == 4 + 19
    assert (Path(victim["run_dir"]) / "cell.json").is_file()

    # other settings for the same directory are refused instead of silently mixed
    with pytest.raises(ConfigError, match="other settings"):
        run_benchmark(dataclass_replace(settings, finetune={**settings.finetune, "trainer": {"max_steps": 3}}))


_FAILING_METHOD = """
from grmc_plugin.errors import GrmcError
from grmc_plugin.methods.rotation import RotNet
from grmc_plugin.registry import register_method


@register_method("failing_pretext")
class FailingPretext(RotNet):
    def training_step(self, batch, batch_idx):
        raise GrmcError("this pretext fails on purpose")
"""


@pytest.mark.slow
def test_jobs_run_cells_in_one_thread_workers_with_the_same_numbers(quick_run, tmp_path, monkeypatch):
    import grmc_plugin.registry as registry

    _, settings, serial = quick_run
    (tmp_path / "failing_plugin.py").write_text(_FAILING_METHOD)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry.METHODS, "_entries", dict(registry.METHODS._entries))
    monkeypatch.setattr(registry, "_PLUGINS", [])
    registry.import_plugins(["failing_plugin"])  # the workers import it again, or they could not run it

    parallel = dataclass_replace(settings, out=str(tmp_path / "bench"), tables=(2,), label_fractions=(0.05, 0.1),
                                 methods=("random", "grmc", "failing_pretext"),
                                 table2_methods=("random", "grmc", "failing_pretext"), jobs=2)
    result = run_benchmark(parallel)
    assert result["jobs"] == 2
    # the failing pretraining is reported once (not retried by the assembling pass), its cells are not run
    assert result["failed"] == ["pretrain failing_pretext/resnet18/seed 0: this pretext fails on purpose"]
    broken = [r for r in result["rows"] if r["method"] == "failing_pretext"]
    assert len(broken) == 2 and {r["status"] for r in broken} == {"not run (pretraining failed)"}
    assert result["trained"] == 1 + 4 and result["skipped"] == 0  # grmc's pretraining and 4 fine-tunes
    # every cell ran in a worker with one thread, and its numbers equal the serial run's to the last bit
    key = ("method", "label_fraction", "seed")
    ours = {tuple(r[k] for k in key): r for r in result["rows"] if r["method"] != "failing_pretext"}
    theirs = {tuple(r[k] for k in key): r for r in serial["rows"] if r["table"] == 2 and tuple(r[k] for k in key) in ours}
    assert len(ours) == len(theirs) == 4 + 2  # and the prior's rows at both budgets
    for k, row in ours.items():
        assert [row[m] for m in METRIC_NAMES] == [theirs[k][m] for m in METRIC_NAMES], k
        if row["method"] != "prior":
            assert json.loads((Path(row["run_dir"]) / "cell.json").read_text())["torch_threads"] == 1
    with pytest.raises(ConfigError, match="--jobs"):
        BenchmarkSettings(quick=True, jobs=-1).resolved()


def dataclass_replace(settings, **changes):
    import dataclasses

    return dataclasses.replace(settings, **changes)


def test_benchmark_cli_without_imagenet_weights_says_why(tmp_path, monkeypatch, capsys):
    import grmc_plugin.cli as cli

    original = cli.build_parser

    def build_parser():
        # cli.build_parser adds the two subcommands; register them here only where it does not (yet)
        parser = original()
        sub = next(a for a in parser._actions if a.dest == "command")
        for name, add in (("benchmark", cli.add_benchmark_parser), ("demo", cli.add_demo_parser)):
            if name not in sub.choices:
                add(sub)
        return parser

    monkeypatch.setattr(cli, "build_parser", build_parser)
    code = cli.main(["benchmark", "--quick", "--out", str(tmp_path), "--methods", "imagenet", "--tables", "1",
                     "--heads", "fcrn", "--no-progress"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "not run (no --imagenet-weights)" in printed
    rows = list(csv.DictReader(open(tmp_path / "results.csv", newline="")))
    assert [r["status"] for r in rows] == ["not run (no --imagenet-weights)"] and rows[0]["d1"] == ""
    # user errors name the flag
    assert cli.main(["benchmark", "--quick", "--label-fractions", "5", "--out", str(tmp_path)]) == 2
    assert "0.01 for 1 %" in capsys.readouterr().err
    assert cli.main(["benchmark", "--quick", "--nyu", str(tmp_path / "missing.zip")]) == 2
    assert "--nyu" in capsys.readouterr().err


def test_benchmark_markdown_shows_the_paper_only_on_nyu():
    rows = [dict(table=1, head="densedepth", arch="densenet161", method="grmc", label_fraction=None, num_labeled=9,
                 seed=seed, eval_set="test", status="ok", d1=0.8 + 0.01 * seed, d2=0.9, d3=0.99, rel=0.1, rms=0.5,
                 log10=0.05) for seed in (0, 1)]
    # laying out the table reads no file, so the NYU path need not exist
    nyu = BenchmarkSettings(nyu="nyu_data.zip", methods=("grmc",), heads=("densedepth",), tables=(1,), seeds=(0, 1),
                            finetune={"model": {"lr": 1e-4}})  # unresolved (the file need not exist)
    md = ex.benchmark_markdown(rows, nyu, {"test": "NYU test"}, "make3d")
    assert "| DenseDepth / densenet161 | grmc | 2 seeds | 0.805 ± 0.007 |" in md
    assert "| | | *paper* | *0.801* | *0.952* | *0.986* | *0.147* | *0.532* | *0.062* |" in md
    synthetic = BenchmarkSettings(methods=("grmc",), heads=("densedepth",), tables=(1,), seeds=(0, 1)).resolved()
    assert "*paper*" not in ex.benchmark_markdown(rows, synthetic, {"test": "synthetic"}, "shift")


# --------------------------------------------------------------------------------------
# the demo
# --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_demo_runs_end_to_end_and_writes_every_figure(tmp_path, monkeypatch):
    import grmc_plugin.registry as registry

    monkeypatch.setattr(registry, "_PLUGINS", [])  # plug-ins earlier tests imported from their own tmp dirs
    # two worker processes (the default on a 2-core machine), one torch thread per cell
    result = run_demo(DemoSettings(out=str(tmp_path / "demo"), tiny=True, progress=False, frozen_readout=True,
                                   jobs=2, finetune={"model": {"lr_schedule": "cosine"}}))
    report = Path(result["report_dir"])
    assert report == tmp_path / "demo" / "report"
    names = {p.name for p in map(Path, result["figures"].values())}
    assert {"fig3_gradient_field.png", "fig5_kernels.png", "fig4_predictions.png", "label_efficiency_d1.png",
            "pretraining_curves.png", "finetune_curves.png", "frozen_curves.png"} <= names
    for path in result["figures"].values():
        assert Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (report / "index.md").read_text()
    assert "Adam lr 0.001 (cosine)" in md  # the settings say which schedule fine-tuned
    html = (report / "index.html").read_text()
    for name in names:
        assert name in md and name in html
    # one row per (protocol, init, budget): every init at both budgets; the frozen readout at the smallest only
    rows = [[c.strip() for c in line.split("|")[1:3]] for line in result["table"].splitlines()[2:]]
    assert rows == [["finetune", "random"], ["finetune", "grmc"], ["finetune", "moco"]] * 2 + [
        ["frozen", "random"], ["frozen", "grmc"], ["frozen", "moco"]] + [["no training", "prior (image-blind)"]] * 2
    assert len(result["results"]) == 11 * 2  # x 2 seeds
    # the image-blind prior of a seed sees exactly the labels that seed's fine-tuning runs trained on
    from grmc_plugin.data.labels import read_subset_file, select_labeled_subset
    from grmc_plugin.experiments.cells import cached_synthetic

    train = cached_synthetic(20, (32, 32), split="train")
    for seed in (0, 1):
        used = read_subset_file(tmp_path / "demo" / "finetune" / "random" / "labels4" / f"seed{seed}" /
                                "labeled_subset.txt")
        assert sorted(used) == sorted(train.names[i] for i in select_labeled_subset(train.names, num_labels=4,
                                                                                    seed=seed))
    assert "`prior`: the per-pixel geometric mean" in md
    assert (report / "results.csv").read_text().count("prior,prior,") == 4
    assert all(math.isfinite(r["d1"]) for r in result["results"])
    # the probe ran in pretraining, the validation loop in fine-tuning
    pre = (tmp_path / "demo" / "pretrain" / "grmc" / "seed0" / "logs").glob("*/metrics.csv")
    assert "probe/d1" in next(pre).read_text()
    ft = (tmp_path / "demo" / "frozen" / "grmc" / "labels2" / "seed0" / "logs").glob("*/metrics.csv")
    assert "val/d1" in next(ft).read_text()
    # a smoke run says so and decides nothing
    verdict = result["verdict"]
    assert verdict["smoke"] and verdict["label_efficiency"] == [] and verdict["calibration"] is None
    assert verdict["text"].startswith("Smoke run") and verdict["text"] in md and "significant" not in verdict["text"]
    assert result["timing"]["wall_s"] > 0 and "load average" in md
    # a rerun reuses every finished run
    assert result["trained"] == 2 + 18 and result["skipped"] == 0
    assert (result["timing"]["jobs"], result["timing"]["torch_threads"]) == (2, 1)
    assert "2 worker process(es), 1 torch thread(s) per cell" in md and "fused Adam" in md
    for marker in (tmp_path / "demo").glob("*/*/**/cell.json"):
        cell = json.loads(marker.read_text())
        assert cell["torch_threads"] == 1, marker
        if "finetune" in cell:  # every fine-tuning cell, both protocols
            assert cell["config"]["model"]["fused_adam"] is True, marker
            assert cell["config"]["model"]["lr_schedule"] == "cosine", marker
    import grmc_plugin.experiments.demo as demo_module

    # every cell is recorded: the rerun reads them in this process instead of starting workers
    monkeypatch.setattr(demo_module, "run_in_workers", lambda *a, **k: pytest.fail("a finished demo started workers"))
    again = run_demo(DemoSettings(out=str(tmp_path / "demo"), tiny=True, progress=False, frozen_readout=True,
                                  jobs=2, finetune={"model": {"lr_schedule": "cosine"}}))
    assert again["trained"] == 0 and again["skipped"] == 2 + 18
    assert [r["d1"] for r in again["results"]] == [r["d1"] for r in result["results"]]
    # the report names its set-up (the full run's is kept with its timing), a rerun's only where they differ
    env = json.loads((report / "results.json").read_text())["timing"]["environment"]
    assert env == result["timing"]["full_run"]["environment"] == numerics_environment()
    again_md = Path(again["index"]).with_suffix(".md").read_text()
    assert f"- software and CPU: {environment_text(env)}" in again_md and "another set-up" not in again_md
    # the cells in one process, one after the other (grmc's: a pretrained init and the prior's rows): the
    # workers' numbers to the last bit
    serial = run_demo(DemoSettings(out=str(tmp_path / "serial"), tiny=True, progress=False, jobs=1,
                                   curve_methods=("grmc",), pretrain_methods=("grmc",),
                                   finetune={"model": {"lr_schedule": "cosine"}}))
    assert serial["timing"]["jobs"] == 1 and serial["trained"] == 1 + 4
    ours = {(r["method"], r["labels"], r["seed"]): r for r in result["results"] if r["protocol"] != "frozen"}
    for row in serial["results"]:
        assert [row[m] for m in METRIC_NAMES] == [ours[row["method"], row["labels"], row["seed"]][m]
                                                  for m in METRIC_NAMES], row


def test_demo_timing_names_the_set_up_that_trained_the_cells_when_a_rerun_differs():
    from grmc_plugin.experiments.tables import _timing_lines

    here = numerics_environment()
    there = {**here, "cpu_kernels": "AVX2", "packages": {**here["packages"], "torch": "2.2.0"}}
    timing = {"wall_s": 3.0, "cpu_count": 2, "torch_threads": 1, "skipped_runs": 19,
              "compute_s_of_all_runs": 1195.0, "environment": here,
              "full_run": {"wall_s": 666.0, "load_avg_start": None, "load_avg_end": None, "environment": there}}
    lines = _timing_lines(timing)
    assert f"- software and CPU: {environment_text(here)}" in lines
    assert lines[-1] == f"- the cells were trained on another set-up: {environment_text(there)}"
    assert "AVX2" in lines[-1] and "torch 2.2.0" in lines[-1]
    assert "another set-up" not in "\n".join(_timing_lines({**timing, "full_run": {**timing["full_run"],
                                                                                   "environment": here}}))


def test_numerics_environment_reports_this_interpreter_torch_and_its_cpu_kernels():
    env = numerics_environment()
    assert env["packages"]["torch"] == torch.__version__.split("+")[0]
    assert env["cpu_kernels"] == torch.backends.cpu.get_cpu_capability() and env["cpu"]
    assert env["cuda_device"] is None or torch.cuda.is_available()
    text = environment_text(env)
    assert text.startswith(f"Python {env['python']}, ") and f"torch {env['packages']['torch']}" in text
    assert f"(torch CPU kernels {env['cpu_kernels']})" in text
    json.dumps(env)  # results.json holds it


def test_demo_keeps_a_full_run_timing_written_before_a_setting_existed(tmp_path):
    import dataclasses

    from grmc_plugin.experiments.demo import _previous_full_run, jsonable

    s = DemoSettings().resolved()
    settings = jsonable(dataclasses.asdict(s))
    full = {"wall_s": 873.1}
    old = {k: v for k, v in settings.items() if k != "whole_pool_seeds"}  # a results.json from before the key
    (tmp_path / "results.json").write_text(json.dumps({"settings": old, "timing": {"full_run": full}}))
    assert _previous_full_run(tmp_path / "results.json", s) == full  # it ran at the default
    other_model = {**s.finetune, "model": {**s.finetune["model"], "encoder_lr_scale": 0.3}}
    assert _previous_full_run(tmp_path / "results.json", dataclasses.replace(s, finetune=other_model)) is None
    for other in ({**settings, "finetune": {**settings["finetune"], "model": {"lr": 3e-4}}},
                  {**settings, "finetune_lr": 1e-3}):  # the second: a setting renamed since (not known to match)
        (tmp_path / "results.json").write_text(json.dumps({"settings": other, "timing": {"full_run": full}}))
        assert _previous_full_run(tmp_path / "results.json", s) is None


def test_demo_pairs_fine_tuning_seeds_with_pretraining_seeds_in_turn():
    s = DemoSettings(seeds=(0, 1, 2, 3, 4), pretrain_seeds=(0, 1)).resolved()
    assert [s.pretrain_seed_for(k) for k in s.seeds] == [0, 1, 0, 1, 0]


def test_demo_verdict_uses_intervals_and_says_no_significant_difference():
    s = DemoSettings(labels=(10, 30), seeds=(0, 1, 2)).resolved()

    def rows(method, vals, labels=10):
        return [dict(method=method, labels=labels, seed=k, d1=v, protocol="finetune") for k, v in enumerate(vals)]

    # grmc is ahead on the mean, but one seed contradicts: no significant difference, no bold, no factor
    mixed = rows("grmc", (0.60, 0.62, 0.58)) + rows("random", (0.55, 0.63, 0.50)) + rows("random", (0.7,) * 3, 30)
    v = ex.demo_verdict(mixed, s)
    (c,) = v["comparisons"]
    assert c["method"] == "grmc" and c["baseline"] == "random" and c["wins"] == 2 and not c["significant"]
    assert c["mean"] == pytest.approx((0.05 - 0.01 + 0.08) / 3)
    assert "no significant difference between grmc and random" in v["text"] and "**" not in v["text"]
    (eff,) = v["label_efficiency"]  # printed at every budget below the largest, win or not
    assert eff["labels"] == 10 and eff["measurable"]
    assert v["claim"]["reproduced"] is False and "The paper's claim is not reproduced at 10 labels" in v["text"]
    # consistently ahead on every seed: significant, and random's curve gives the efficiency sentence
    clear = rows("grmc", (0.60, 0.62, 0.58)) + rows("random", (0.50, 0.51, 0.49)) + rows("random", (0.65,) * 3, 30)
    w = ex.demo_verdict(clear, s)
    assert w["comparisons"][0]["favours_method"] and "grmc is significantly better than random" in w["text"]
    # random crosses grmc's 0.60 two thirds of the way from 10 to 30 labels in log-labels: 3^(2/3) = 2.08x
    assert w["label_efficiency"][0]["factor"] == pytest.approx(3 ** (2 / 3), rel=1e-6)
    assert w["label_efficiency"][0]["low"] > 1
    assert w["claim"]["reproduced"] is True and "The paper's claim is reproduced at 10 labels" in w["text"]
    # a smoke run decides nothing: no verdict and no claim check
    tiny_s = DemoSettings(seeds=(0, 1, 2), tiny=True).resolved()
    n = tiny_s.labels[0]
    tiny = ex.demo_verdict(rows("grmc", (0.60, 0.62, 0.58), n) + rows("random", (0.50, 0.51, 0.49), n), tiny_s)
    assert tiny["comparisons"][0]["favours_method"]
    assert tiny["claim"] is None and "claim" not in tiny["text"].replace("no verdict, claim check", "")


def test_demo_verdict_compares_every_protocol_with_the_image_blind_prior():
    s = DemoSettings(labels=(10,), seeds=(0, 1, 2), frozen_readout=True).resolved()

    def rows(method, vals, protocol):
        return [dict(method=method, labels=10, seed=k, d1=v, protocol=protocol) for k, v in enumerate(vals)]

    results = (rows("random", (0.50, 0.52, 0.49), "finetune") + rows("random", (0.40, 0.41, 0.39), "frozen")
               + rows("prior", (0.45, 0.46, 0.44), "prior"))
    found = {(c["protocol"], c["method"], c["baseline"]): c for c in ex.demo_verdict(results, s)["comparisons"]}
    assert set(found) == {("finetune", "random", "prior"), ("frozen", "random", "prior")}
    assert found["finetune", "random", "prior"]["mean"] == pytest.approx(0.0533333, abs=1e-6)
    assert found["frozen", "random", "prior"]["mean"] == pytest.approx(-0.05)
    text = ex.demo_verdict(results, s)["text"]
    assert "finetune, 10 labels: random is significantly better than prior" in text
    assert "frozen, 10 labels: random is significantly worse than prior" in text


def test_demo_verdict_pairs_every_other_init_with_random_grmc_and_the_prior():
    s = DemoSettings(labels=(10,), seeds=(0, 1, 2), curve_methods=("random", "grmc", "densecl"),
                     pretrain_methods=("grmc", "densecl")).resolved()

    def rows(method, vals):
        return [dict(method=method, labels=10, seed=k, d1=v, protocol="finetune") for k, v in enumerate(vals)]

    results = rows("random", (0.50, 0.52, 0.49)) + rows("grmc", (0.51, 0.50, 0.52)) + rows(
        "densecl", (0.60, 0.61, 0.62)) + [dict(method="prior", labels=10, seed=k, d1=0.45, protocol="prior")
                                          for k in range(3)]
    found = {(c["method"], c["baseline"]): c for c in ex.demo_verdict(results, s)["comparisons"]}
    assert {("densecl", "random"), ("densecl", "grmc"), ("densecl", "prior")} <= set(found)
    assert found["densecl", "grmc"]["mean"] == pytest.approx(0.1, abs=1e-9)  # seed by seed: 0.09, 0.11, 0.10
    assert "densecl is significantly better than grmc" in ex.demo_verdict(results, s)["text"]


def test_label_mean_prior_is_the_geometric_mean_of_the_labeled_depths():
    from grmc_plugin.errors import DataFormatError
    from grmc_plugin.experiments.prior import LabelMeanPrior

    depth_a = np.array([[1.0, 4.0], [2.0, 0.0]], np.float32)  # 0: no ground truth at that pixel
    depth_b = np.array([[4.0, 1.0], [8.0, 0.0]], np.float32)
    data = [{"rgb": np.zeros((2, 2, 3), np.uint8), "depth": d, "name": f"s{i}"} for i, d in enumerate((depth_a,
                                                                                                      depth_b))]
    prior = LabelMeanPrior.fit(data, [0, 1])
    # sqrt(1*4), sqrt(4*1), sqrt(2*8); the pixel no label covers: the median of the valid depths (1,4,2,4,1,8)
    np.testing.assert_allclose(prior.depth.numpy(), [[2.0, 2.0], [4.0, 3.0]], rtol=1e-6)
    out = prior.predict(torch.zeros(3, 3, 4, 4), flip_tta=True)
    assert tuple(out.shape) == (3, 1, 4, 4) and torch.equal(out[0], out[2])
    assert LabelMeanPrior.fit(data, [1]).depth[0, 0] == 4.0  # only the labels it is given
    with pytest.raises(DataFormatError, match="at least one"):
        LabelMeanPrior.fit(data, [])
    blank = [{"rgb": np.zeros((2, 2, 3), np.uint8), "depth": np.zeros((2, 2), np.float32), "name": "z"}]
    with pytest.raises(DataFormatError, match="no valid depth"):
        LabelMeanPrior.fit(blank, [0])


def test_demo_settings_are_validated():
    with pytest.raises(ConfigError, match="labels"):
        DemoSettings(labels=(0,)).resolved()
    with pytest.raises(ConfigError, match="queue_size"):
        DemoSettings(pretrain={"model": {"queue_size": 100, "batch_size": 32}}).resolved()
    with pytest.raises(ConfigError, match="eval_split"):
        DemoSettings(eval_split="train").resolved()
    with pytest.raises(ConfigError, match=r"--finetune-lr-schedule must be one of"):
        DemoSettings(finetune={"model": {"lr_schedule": "step"}}).resolved()
    with pytest.raises(ConfigError, match="precision must be one of"):
        DemoSettings(precision="bf16-true").resolved()  # would train bfloat16 weights


def test_demo_precision_reaches_every_run_config_only_when_set():
    from grmc_plugin.cli import build_parser, demo_settings_from_args
    from grmc_plugin.experiments.demo import demo_finetune_config, demo_pretrain_config

    args = build_parser().parse_args(["demo", "--precision", "32-true"])
    fp32 = demo_settings_from_args(args).resolved()  # cells of float32 runs keep their recorded configs
    assert "precision" not in demo_finetune_config(fp32, "finetune", "random", 10, 0, Path("r"))["trainer"]
    assert "precision" not in demo_pretrain_config(fp32, "grmc", 0, Path("r"), Path("f"))["trainer"]
    bf16 = DemoSettings(precision="bf16-mixed").resolved()
    for protocol in ("finetune", "frozen"):
        assert demo_finetune_config(bf16, protocol, "random", 10, 0, Path("r"))["trainer"]["precision"] == "bf16-mixed"
    assert demo_pretrain_config(bf16, "grmc", 0, Path("r"), Path("f"))["trainer"]["precision"] == "bf16-mixed"


@pytest.mark.parametrize("native, expected", [(True, "bf16-mixed"), (False, "32-true")])
def test_demo_precision_auto_picks_bfloat16_only_where_the_cpu_has_it(monkeypatch, native, expected):
    import torch

    from grmc_plugin.runtime import fast_precision

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert fast_precision("cpu") == expected
    s = DemoSettings().resolved()  # the default, "auto", resolved to what the run records
    assert s.precision == expected and DemoSettings(precision="32-true").resolved().precision == "32-true"


def test_demo_runs_only_the_whole_pool_inits_and_seeds_at_a_whole_pool_budget():
    from grmc_plugin.cli import build_parser, demo_settings_from_args
    from grmc_plugin.experiments.demo import _demo_runs

    s = DemoSettings(frozen_readout=True).resolved()  # labels 10 and 1000 of a 1000-scene pool
    runs = _demo_runs(s)
    assert [r for r in runs if r[2] == 1000] == [("finetune", "random", 1000, 0), ("finetune", "random", 1000, 1)]
    for protocol in ("finetune", "frozen"):
        assert {(m, seed) for p, m, n, seed in runs if p == protocol and n == 10} == {
            (m, seed) for m in ("random", "grmc", "moco") for seed in (0, 1, 2)}
    assert (s.largest_budget_of("random"), s.largest_budget_of("grmc")) == (1000, 10)
    # a pool larger than the largest budget: every init and seed runs everywhere
    assert len(_demo_runs(DemoSettings(train_images=2000).resolved())) == 18
    args = build_parser().parse_args(["demo", "--whole-pool-methods", "all", "--whole-pool-seeds", "3"])
    assert len(_demo_runs(demo_settings_from_args(args).resolved())) == 18
    args = build_parser().parse_args(["demo", "--whole-pool-methods", "grmc", "random"])
    assert {m for _, m, n, _ in _demo_runs(demo_settings_from_args(args).resolved()) if n == 1000} == {"random", "grmc"}
    with pytest.raises(ConfigError, match="whole_pool_methods"):
        DemoSettings(whole_pool_methods=("nope",)).resolved()
    with pytest.raises(ConfigError, match="whole_pool_seeds"):
        DemoSettings(whole_pool_seeds=0).resolved()


def test_demo_fine_tuning_lr_schedule_reaches_the_cell_config_only_when_set():
    # cells of runs without the key keep their recorded settings (a rerun skips them)
    from grmc_plugin.cli import build_parser, demo_settings_from_args
    from grmc_plugin.experiments.demo import demo_finetune_config

    args = build_parser().parse_args(["demo", "--finetune-lr-schedule", "constant"])
    constant = demo_finetune_config(demo_settings_from_args(args).resolved(), "finetune", "random", 10, 0, Path("r"))
    assert "lr_schedule" not in constant["model"]
    cosine = DemoSettings().resolved()  # the default
    assert demo_finetune_config(cosine, "finetune", "random", 10, 0, Path("r"))["model"]["lr_schedule"] == "cosine"


def test_every_nyu_table2_cell_trains_exactly_the_epochs_it_reports(tmp_path):
    # Computed, not trained: the NYU preset's fine-tuning steps per label budget are epochs x
    # ceil(labels / batch), not rounded up to a checkpoint interval (the 1 % cell used to run
    # 4,000 steps, about 31.5 epochs, for its documented 20 epochs = 2,540 steps).
    import math

    from grmc_plugin.data.labels import num_labeled
    from grmc_plugin.experiments.grid import benchmark_finetune_config

    nyu = tmp_path / "nyu_data.zip"
    nyu.write_bytes(b"")  # only its existence is checked while resolving the settings
    s = ex.BenchmarkSettings(nyu=str(nyu)).resolved()
    assert s.finetune["trainer"]["max_epochs"] == 20 and s.finetune["data"]["batch_size"] == 4
    assert s.finetune["trainer"]["checkpoint_every_n_steps"] == 2000
    steps = {}
    for fraction in s.label_fractions:
        n = num_labeled(50688, fraction=fraction)
        cfg = benchmark_finetune_config(s, "random", "densenet161", "densedepth", 0, tmp_path / "run", fraction, n)
        steps[fraction] = cfg["trainer"]["max_steps"]
        assert steps[fraction] == 20 * math.ceil(n / 4)
        assert cfg["trainer"]["checkpoint_every_n_steps"] <= steps[fraction]
    assert steps[0.01] == 2540


def test_every_pretraining_method_gets_the_same_step_budget(tmp_path):
    # NYU preset: 200 epochs of the 50,688-image pool are 158,400 steps at batch 64, for Exemplar
    # (which trains on 8,000 seed images) as for grmc; before, Exemplar ran ~6x fewer steps.
    from grmc_plugin.experiments.grid import benchmark_pretrain_config

    nyu = tmp_path / "nyu_data.zip"
    nyu.write_bytes(b"")
    s = ex.BenchmarkSettings(nyu=str(nyu)).resolved()
    configs = {m: benchmark_pretrain_config(s, m, "resnet50", 0, tmp_path / m, str(nyu), 50688)
               for m in ("grmc", "moco", "rotation", "exemplar")}
    assert {c["trainer"]["max_steps"] for c in configs.values()} == {200 * (50688 // 64)}
    assert configs["exemplar"]["model"]["num_exemplars"] == 8000


@pytest.mark.slow
def test_benchmark_draws_table2_and_the_pretraining_curves(tmp_path):
    pytest.importorskip("matplotlib")
    from grmc_plugin.experiments.benchmark import write_benchmark_figures

    s = BenchmarkSettings(profile="cpu").resolved()
    rows = [dict(table=2, method=m, protocol=p, label_fraction=f, seed=k, d1=0.4 + f / 4 + 0.01 * k)
            for m in ("random", "grmc") for p in ("finetune", "frozen") for f in (0.01, 0.1, 1.0) for k in range(3)]
    run = tmp_path / "pretrain" / "grmc-resnet18-seed0" / "logs" / "version_0"
    run.mkdir(parents=True)
    (run / "metrics.csv").write_text("step,train/loss,probe/d1\n" + "".join(
        f"{i},{6 - i / 50},{0.42 + i / 1000 if i % 10 == 0 else ''}\n" for i in range(0, 60)))
    paths = write_benchmark_figures(tmp_path, rows, s)
    assert set(paths) == {"label_efficiency", "pretraining_curves"}
    for path in paths.values():
        assert Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert write_benchmark_figures(tmp_path / "empty", [], s) == {}  # nothing to draw: no file, no error
