"""The paper's protocol where it differs from our defaults: each switch alone, and the bundled configs."""

import pytest
import torch
import yaml

from grmc_plugin import GradMoCo
from grmc_plugin.cli import main
from grmc_plugin.depth import DepthModel
from grmc_plugin.losses import densedepth_loss, get_loss


def test_densedepth_loss_without_the_gradient_term():
    fn, domain = get_loss("densedepth_no_grad")
    assert domain == "inverse"
    torch.manual_seed(0)
    pred, depth = torch.rand(2, 1, 16, 16) * 50 + 10, torch.rand(2, 1, 16, 16) * 5 + 0.5
    mask = torch.ones_like(depth, dtype=torch.bool)
    assert torch.allclose(fn(pred, depth, mask), densedepth_loss(pred, depth, mask, w_grad=0.0))
    assert fn(pred, depth, mask) < densedepth_loss(pred, depth, mask)  # the gradient term is > 0 here


@pytest.mark.slow
def test_query_in_0_1_from_pretraining_to_fine_tuning(tmp_path):
    import numpy as np

    model = GradMoCo(arch="resnet18", input_size=(32, 32), batch_size=2, queue_size=4, input_standardize=False)
    assert (model.input_mean, model.input_std) == ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    grey = np.full((32, 32, 3), 128, np.uint8)
    query, _ = model.collate_fn()([grey, grey])
    assert torch.allclose(query, torch.full_like(query, 128 / 255), atol=1e-3)  # no mean / std applied
    export = model.export(tmp_path / "enc.safetensors")
    # Fine-tuning the export follows it (input_standardize=None) and a checkpoint keeps it.
    depth = DepthModel(encoder=str(export), head="fcrn")
    assert depth.input_standardize is False
    assert torch.equal(depth.net.mean, torch.zeros(1, 3, 1, 1)) and torch.equal(depth.net.std, torch.ones(1, 3, 1, 1))
    assert DepthModel(encoder=str(export), head="fcrn", input_standardize=True).input_standardize is True
    assert DepthModel(encoder="random", arch="resnet18", head="fcrn").input_standardize is True
    import pytorch_lightning as pl

    trainer = pl.Trainer(max_steps=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, accelerator="cpu")
    trainer.strategy.connect(depth)
    trainer.save_checkpoint(tmp_path / "d.ckpt")
    assert DepthModel.load_from_checkpoint(tmp_path / "d.ckpt", weights_only=True).input_standardize is False


def test_paper_protocol_configs_resolve(capsys):
    assert main(["pretrain", "--config", "grmc_resnet50_nyu_paper", "--print-config"]) == 0
    model = yaml.safe_load(capsys.readouterr().out)["model"]
    assert (model["input_standardize"], model["lr_schedule"], model["lr_step_epochs"], model["lr_step_gamma"],
            model["proj_batch_norm"]) == (False, "step", 30, 0.1, False)
    assert main(["pretrain", "--config", "grmc_resnet50_nyu", "--print-config"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["model"]["proj_batch_norm"] is True  # ours
    assert main(["finetune", "--config", "densedepth_nyu_paper", "--encoder", "random", "--print-config"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert (cfg["model"]["loss"], cfg["model"]["lr"], cfg["data"]["batch_size"], cfg["trainer"]["max_epochs"]) == (
        "densedepth_no_grad", 1e-4, 4, 20)


@pytest.mark.parametrize("value", ["maybe", 3])
def test_input_standardize_must_be_a_boolean(value):
    from grmc_plugin.errors import ConfigError

    with pytest.raises(ConfigError, match="input_standardize"):
        GradMoCo(arch="resnet18", input_size=(32, 32), batch_size=2, queue_size=4, input_standardize=value)


# --------------------------------------------------------------------------------------
# lr x0.1 every 30 epochs (lr_schedule: step), as the reference code did
# --------------------------------------------------------------------------------------
def test_step_schedule_multiplies_the_lr_by_gamma_every_30_epochs():
    model = GradMoCo(arch="resnet18", input_size=(32, 32), batch_size=2, queue_size=4, lr=0.015, lr_schedule="step")
    config = model.configure_optimizers()  # the step schedule needs no trainer: it counts epochs, not steps
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    # Lightning steps an "epoch" scheduler once at the end of every epoch
    assert config["lr_scheduler"]["interval"] == "epoch"
    lrs = {}
    for epoch in range(91):  # lr of epoch e, then the end-of-epoch step
        lrs[epoch] = optimizer.param_groups[0]["lr"]
        optimizer.step()  # no gradients: nothing moves, but torch wants optimizer.step() before scheduler.step()
        scheduler.step()
    assert lrs[0] == lrs[29] == pytest.approx(0.015)
    assert lrs[30] == lrs[59] == pytest.approx(0.0015)
    assert lrs[60] == lrs[89] == pytest.approx(0.00015)
    assert lrs[90] == pytest.approx(0.000015)
    assert len({round(v, 12) for v in lrs.values()}) == 4  # constant within each 30-epoch block


def test_paper_config_gives_the_step_schedule_its_own_numbers(capsys):
    # the bundled paper config's lr_step_epochs / lr_step_gamma reach the scheduler unchanged
    assert main(["pretrain", "--config", "grmc_resnet50_nyu_paper", "--print-config"]) == 0
    model = yaml.safe_load(capsys.readouterr().out)["model"]
    method = GradMoCo(arch="resnet18", input_size=(32, 32), batch_size=2, queue_size=4, lr=model["lr"],
                      lr_schedule=model["lr_schedule"], lr_step_epochs=model["lr_step_epochs"],
                      lr_step_gamma=model["lr_step_gamma"])
    scheduler = method.configure_optimizers()["lr_scheduler"]["scheduler"]
    assert isinstance(scheduler, torch.optim.lr_scheduler.StepLR)
    assert (scheduler.step_size, scheduler.gamma, scheduler.base_lrs[0]) == (30, 0.1, model["lr"])


# --------------------------------------------------------------------------------------
# the scoring line (crop + clip) next to every table of the benchmark and the demo
# --------------------------------------------------------------------------------------
def _lines_after_tables(md: str) -> list[str]:
    """For each Markdown table in ``md`` (a run of lines starting with ``|``), the first non-blank line after it."""
    lines = md.splitlines()
    after = []
    for i, line in enumerate(lines):
        if line.startswith("|") and not (i + 1 < len(lines) and lines[i + 1].startswith("|")):
            rest = [x for x in lines[i + 1:] if x.strip()]
            after.append(rest[0] if rest else "")
    return after


def _benchmark_rows(s):
    metrics = dict(d1=0.8, d2=0.9, d3=0.95, rel=0.15, rms=0.5, log10=0.06)
    rows = [dict(table=1, head=h, arch="resnet18", method=m, label_fraction=None, num_labeled=100, seed=k,
                 eval_set="test", status="ok", **metrics) for h in s.heads for m in s.methods for k in s.seeds]
    rows += [dict(table=2, head="densedepth", arch="resnet18", method=m, label_fraction=f, num_labeled=int(f * 100),
                  seed=k, eval_set="test", status="ok", **{**metrics, "d1": 0.5 + f + 0.01 * k})
             for m in s.methods for f in s.label_fractions for k in s.seeds]
    rows += [dict(table=3, head="densedepth", arch="resnet18", method=m, label_fraction=None, num_labeled=100, seed=k,
                  eval_set="shift", status="ok", **metrics) for m in s.methods for k in s.seeds]
    return rows


@pytest.mark.parametrize("quick", [False, True], ids=["full", "smoke"])
@pytest.mark.parametrize("zero_shot", ["shift", "make3d"])
def test_every_benchmark_table_is_followed_by_its_scoring_line(quick, zero_shot):
    from grmc_plugin.experiments import BenchmarkSettings
    from grmc_plugin.experiments.cells import scoring_text
    from grmc_plugin.experiments.tables import benchmark_markdown

    s = BenchmarkSettings(quick=quick, methods=("random", "rotation", "moco", "grmc"), seeds=(0, 1, 2)).resolved()
    md = benchmark_markdown(_benchmark_rows(s), s, {"test": "synthetic test", zero_shot: "zero-shot set"}, zero_shot)
    after = _lines_after_tables(md)
    # Table 1, Table 2 (+ its paired differences unless --quick), Table 3
    assert len(after) == (3 if quick else 4) and md.count("## Table ") == 3
    nyu_line = f"Scored: {scoring_text()}."
    make3d_line = ("Scored: Make3D C1 central rows (gt < 70 m), predictions clipped to [0.001, 70] m, flip TTA, "
                   "per-image mean.")
    expected = [nyu_line] * (len(after) - 1) + [make3d_line if zero_shot == "make3d" else nyu_line]
    assert after == expected
    # once per table and nowhere else (the header no longer has a copy that could disagree)
    assert md.count(scoring_text()) == expected.count(nyu_line)
    assert "crop [20:460, 24:616]" in scoring_text() and "clipped to [0.001, 10] m" in scoring_text()


def test_the_demo_report_prints_the_scoring_line_under_its_table(tmp_path):
    from grmc_plugin.experiments.cells import scoring_text
    from grmc_plugin.experiments.demo import DemoSettings, _demo_runs, demo_verdict, write_demo_index
    from grmc_plugin.experiments.tables import demo_markdown, demo_notes

    s = DemoSettings(tiny=True, frozen_readout=True).resolved()
    results = [dict(protocol=p, method=m, labels=n, fraction=n / s.train_images, seed=k, d1=0.5 + 0.01 * k, d2=0.8,
                    d3=0.9, rel=0.2, rms=0.6, log10=0.08) for p, m, n, k in _demo_runs(s)]
    markdown = demo_markdown(results, s)
    timing = dict(wall_s=1.0, load_avg_start=None, load_avg_end=None, cpu_count=2, torch_threads=1, trained_runs=0,
                  skipped_runs=0, compute_s_of_all_runs=0.0)
    notes = demo_notes(s, timing, demo_verdict(results, s), "synthetic test split")
    index = write_demo_index(tmp_path, markdown, {}, notes).read_text()
    for md in (markdown, index):
        after = _lines_after_tables(md)
        assert after == [f"Scored: {scoring_text()}."]  # the demo has one table
        assert md.count(scoring_text()) == len(after)


def test_benchmark_protocol_paper_switches_every_method_and_the_scoring(tmp_path):
    """``grmc benchmark --protocol paper``: the same switches for every method, and the tables say so."""
    from pathlib import Path

    from grmc_plugin.config import FinetuneConfig, PretrainConfig
    from grmc_plugin.errors import ConfigError
    from grmc_plugin.experiments import BenchmarkSettings
    from grmc_plugin.experiments.grid import benchmark_finetune_config, benchmark_pretrain_config, evaluation_sets
    from grmc_plugin.experiments.tables import benchmark_markdown

    ours = BenchmarkSettings(quick=True, out=str(tmp_path)).resolved()
    paper = BenchmarkSettings(quick=True, out=str(tmp_path), protocol="paper").resolved()
    for method in ("grmc", "moco", "rotation", "exemplar"):
        base = benchmark_pretrain_config(ours, method, "resnet18", 0, Path("r"), "data", 16)
        cfg = benchmark_pretrain_config(paper, method, "resnet18", 0, Path("r"), "data", 16)
        changed = {k: v for k, v in cfg["model"].items() if base["model"].get(k) != v}
        head = {"proj_batch_norm": False} if method in ("grmc", "moco") else {}  # the paper's head: no BN
        assert changed == {"input_standardize": False, "lr_schedule": "step", "lr_step_epochs": 30,
                           "lr_step_gamma": 0.1, **head}, method
        PretrainConfig.from_dict(cfg)  # every method takes them (checked, not built)
    # Exemplar's epochs are over its 8000 seed images: 30 epochs of NYU's 50,688 images are 190 of them
    exemplar = benchmark_pretrain_config(paper, "exemplar", "resnet18", 0, Path("r"), "data", 50688)["model"]
    assert exemplar["num_exemplars"] == 8000 and exemplar["lr_step_epochs"] == 190
    assert benchmark_pretrain_config(paper, "grmc", "resnet18", 0, Path("r"), "data", 50688)["model"]["lr_step_epochs"] == 30
    dd = benchmark_finetune_config(paper, "random", "resnet18", "densedepth", 0, Path("f"), 0.1, 20)
    fcrn = benchmark_finetune_config(paper, "random", "resnet18", "fcrn", 0, Path("f"), 0.1, 20)
    assert dd["model"]["loss"] == "densedepth_no_grad" and "loss" not in fcrn["model"]
    FinetuneConfig.from_dict(dd)
    assert "loss" not in benchmark_finetune_config(ours, "random", "resnet18", "densedepth", 0, Path("f"), 0.1, 20)["model"]
    # the evaluators clip at 0.1 m (the Make3D one too), and every table says so
    evals = evaluation_sets(paper)
    assert [fn.clip_min for fn in evals.evaluators.values()] == [0.1, 0.1]
    make3d = tmp_path / "make3d"
    (make3d / "Test134").mkdir(parents=True)
    (make3d / "Gridlaserdata").mkdir()
    from dataclasses import replace

    assert evaluation_sets(replace(paper, make3d=str(make3d))).evaluators["make3d"].clip_min == 0.1
    # a stored evaluation scored at another clip is scored again, not reused under the new label
    from grmc_plugin.experiments.cells import _same_scoring

    test = evals.evaluators["test"]
    assert _same_scoring({"clip": [0.1, 10.0]}, test) and not _same_scoring({"clip": [0.001, 10.0]}, test)
    assert not _same_scoring(None, test) and _same_scoring({"d1": 0.5}, test)  # stored before clips were
    md = benchmark_markdown([], paper, evals.descriptions, evals.zero_shot)
    assert md.count("predictions clipped to [0.1, 10] m") == 3 and "[0.001" not in md
    assert "Protocol: the paper's" in md and ", no BatchNorm in the projection head" in md
    assert ", BatchNorm in the projection head" in benchmark_markdown([], ours, evals.descriptions, "shift")
    assert "predictions clipped to [0.001, 10] m" in benchmark_markdown([], ours, evals.descriptions, "shift")
    with pytest.raises(ConfigError, match="--protocol paper pretrains with the step schedule"):
        BenchmarkSettings(profile="cpu", protocol="paper").resolved()
    with pytest.raises(ConfigError, match="--protocol must be one of 'ours', 'paper'"):
        BenchmarkSettings(quick=True, protocol="theirs").resolved()
