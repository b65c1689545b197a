"""``grmc demo``: the main job on the embedded synthetic scenes, CPU-sized, with a report.

``run_demo(DemoSettings())`` pretrains grmc and moco, fine-tunes DenseDepth
from grmc, moco and random initialisations with few labels over several
seeds, evaluates, and writes a report under ``OUT/report``: Figs. 3-5 of the
paper, a label-efficiency curve, training curves, ``index.md`` /
``index.html``, ``results.csv`` and ``results.json``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from grmc_plugin.errors import ConfigError
from grmc_plugin.experiments.cells import (
    _advance,
    _all_metrics,
    _Cells,
    _finetune_cell,
    _import_baselines,
    _jsonable,
    _pretrain_cell,
    _progress_bar,
    _quiet_lightning,
    _shared,
    _steps_multiple,
    _synthetic,
    _synthetic_evaluator,
    _TrainSets,
    _write_csv,
    materialize_unlabeled,
)
from grmc_plugin.experiments.efficiency import _fmt, _mean_std, _pct, label_efficiency
from grmc_plugin.experiments.paper import ROW_METRICS, VALIDATION_SPLIT
from grmc_plugin.io import atomic_write_json

__all__ = ["DemoSettings", "run_demo", "demo_table", "demo_verdict"]


@dataclass
class DemoSettings:
    """``grmc demo``: GRMC vs MoCo vs random initialisation on the embedded synthetic scenes.

    Defaults are sized for <= 15 minutes on 2 CPU cores (see the README's Demo
    section for what they measured). The same budgets apply to every method:
    grmc and moco pretrain with identical MoCo settings and steps, and every
    initialisation is fine-tuned with the same labels (per seed), steps, batch
    and learning rate. Pretraining is run once (``pretrain_seed``) and shared
    by the fine-tuning seeds.

    ``eval_split="validation"`` scores on held-out *training-distribution*
    scenes instead of the test split; the defaults were checked there, never
    on the test split.

    Example::

        >>> DemoSettings(tiny=True).resolved().input_size
        (32, 32)
    """

    out: str = "runs/demo"
    arch: str = "resnet18"
    head: str = "densedepth"
    # NYU's 3:4 aspect at 3/20 of its size: 3x3 deepest features, ~0.6 s per
    # pretraining step of 32 on 2 cores.
    input_size: Sequence[int] = (72, 96)
    unlabeled_images: int = 800  # rendered once (~15 s); 150 steps of 32 are 6 epochs
    pretrain_steps: int = 150
    pretrain_batch_size: int = 32
    queue_size: int = 1024  # 32 batches of negatives: refreshed ~5 times in 150 steps
    # The paper's 0.999 suits 10^5 steps; after 150 steps it would leave the key
    # encoder 86 % at its random init. 0.99 keeps ~20 %.
    key_momentum: float = 0.99
    pretrain_lr: float = 0.015  # the paper's SGD lr (cosine to 0 here)
    pretrain_seed: int = 0
    pretrain_methods: Sequence[str] = ("grmc", "moco")
    train_images: int = 1000
    labels: Sequence[int] = (10, 100)  # 1 % and 10 % of the training scenes, the ends of the paper's Table 2
    curve_methods: Sequence[str] = ("random", "grmc")
    smallest_only_methods: Sequence[str] = ("moco",)
    finetune_steps: int = 150  # ~25 s per run; 15 runs
    finetune_batch_size: int = 8
    finetune_lr: float = 1e-4  # the paper's Adam lr
    seeds: Sequence[int] = (0, 1, 2)
    test_images: int = 100
    eval_split: str = "test"
    num_workers: int = 0
    device: str = "cpu"
    keep_checkpoints: str = "figures"
    progress: bool = True
    tiny: bool = False

    def resolved(self) -> "DemoSettings":
        values = dataclasses.asdict(self)
        if self.tiny:
            values.update(input_size=(32, 32), unlabeled_images=8, pretrain_steps=2, pretrain_batch_size=4,
                          queue_size=8, train_images=20, labels=(2, 4), finetune_steps=2, finetune_batch_size=2,
                          seeds=tuple(self.seeds[:2]) if len(self.seeds) >= 2 else tuple(self.seeds),
                          test_images=4)
        values["input_size"] = tuple(int(v) for v in values["input_size"])
        values["labels"] = tuple(sorted(int(v) for v in values["labels"]))
        values["seeds"] = tuple(int(v) for v in values["seeds"])
        out = DemoSettings(**values)
        out.validate()
        return out

    def validate(self) -> None:
        if self.eval_split not in ("test", "validation"):
            raise ConfigError(f"eval_split must be 'test' or 'validation', got {self.eval_split!r}")
        if not self.labels or self.labels[0] < 1 or self.labels[-1] > self.train_images:
            raise ConfigError(f"labels must be counts in [1, train_images={self.train_images}], "
                              f"got {list(self.labels)}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds must be distinct, got {list(self.seeds)}")
        if self.keep_checkpoints not in ("all", "figures"):
            raise ConfigError(f"keep_checkpoints must be 'all' or 'figures', got {self.keep_checkpoints!r}")
        if self.queue_size % self.pretrain_batch_size:
            raise ConfigError(f"queue_size ({self.queue_size}) must be a multiple of the pretraining batch "
                              f"({self.pretrain_batch_size})")
        if self.unlabeled_images < self.pretrain_batch_size:
            raise ConfigError(f"unlabeled_images ({self.unlabeled_images}) must be >= the pretraining batch "
                              f"({self.pretrain_batch_size})")


def _demo_runs(s: DemoSettings) -> list[tuple[str, int, int]]:
    """``(method, labels, seed)`` of every fine-tuning run of the demo."""
    runs = []
    for labels in s.labels:
        for method in (*s.curve_methods, *s.smallest_only_methods):
            if method in s.smallest_only_methods and method not in s.curve_methods and labels != s.labels[0]:
                continue
            for seed in s.seeds:
                runs.append((method, labels, seed))
    return runs


# ======================================================================================
# the runs
# ======================================================================================
def run_demo(settings: DemoSettings | None = None) -> dict[str, Any]:
    """Pretrain, fine-tune, evaluate and write the report; returns the table, verdict, timing and paths."""
    import torch

    s = (settings or DemoSettings()).resolved()
    _import_baselines()
    started, load_start = time.time(), _load_avg()
    out = Path(s.out)
    report = out / "report"
    report.mkdir(parents=True, exist_ok=True)
    runs = _demo_runs(s)
    progress = _progress_bar(1 + len(s.pretrain_methods) + len(runs) + 1, "demo", s.progress)
    cells = _Cells(out, progress)
    try:
        cells.note("rendering synthetic scenes")
        folder = materialize_unlabeled(out / "data" / "unlabeled", s.unlabeled_images, s.input_size,
                                       num_workers=min(2, s.num_workers))
        eval_set, eval_name = _demo_eval_set(s)
        _advance(progress)
        encoders, pretrain_dirs = _demo_pretrain(s, cells, out, folder)
        results = _demo_finetune(s, cells, out, runs, encoders, eval_set)
        cells.note("figures")
        with torch.no_grad(), _quiet_lightning():
            figures = _demo_figures(s, report, encoders, pretrain_dirs, results, eval_set, out)
        _advance(progress)
    finally:
        if progress is not None:
            progress.close()

    timing = _demo_timing(s, cells, out, report, started, load_start)
    verdict = demo_verdict(results, s)
    table = demo_table(results, s)
    notes = _demo_notes(s, timing, verdict, eval_name)
    index = _write_demo_index(report, s, table, figures, notes)
    _write_csv(report / "results.csv", results,
               ("method", "labels", "fraction", "seed", *_all_metrics(), "run_dir"))
    _shared(atomic_write_json(report / "results.json", {"settings": _jsonable(dataclasses.asdict(s)),
                                                        "results": results, "verdict": verdict, "timing": timing}))
    return {"table": table, "verdict": verdict, "timing": timing, "results": results, "figures": figures,
            "index": str(index), "report_dir": str(report), "trained": cells.trained, "skipped": cells.skipped}


def _demo_eval_set(s: DemoSettings) -> tuple[Any, str]:
    """The evaluation dataset and its description: the synthetic test split, or the validation split."""
    if s.eval_split == "validation":
        eval_set = _synthetic(s.test_images, s.input_size, **VALIDATION_SPLIT)
        eval_name = f"validation split (SyntheticRGBD train scenes, base seed {VALIDATION_SPLIT['seed']})"
    else:
        eval_set = _synthetic(s.test_images, s.input_size, split="test")
        eval_name = "synthetic test split (SyntheticRGBD split='test', base seed 0)"
    return eval_set, eval_name


def _demo_pretrain(s: DemoSettings, cells: _Cells, out: Path, folder: Path) -> tuple[dict[str, str], dict[str, Path]]:
    """Pretrain every method once (shared by every fine-tuning seed); returns its encoders and run directories."""
    encoders: dict[str, str] = {}
    pretrain_dirs: dict[str, Path] = {}
    for method in s.pretrain_methods:
        cells.note(f"pretrain {method}")
        run_dir = out / "pretrain" / method
        steps, every = _steps_multiple(s.pretrain_steps, s.pretrain_steps)
        cfg = {
            "method": method,
            "model": {"arch": s.arch, "input_size": list(s.input_size), "batch_size": s.pretrain_batch_size,
                      "queue_size": s.queue_size, "key_momentum": s.key_momentum, "lr": s.pretrain_lr},
            "data": {"path": str(folder), "num_workers": s.num_workers},
            "trainer": {"run_dir": str(run_dir), "max_steps": steps, "max_epochs": 10**6, "seed": s.pretrain_seed,
                        "device": s.device, "progress_bar": False, "checkpoint_every_n_steps": every,
                        "log_every_n_steps": max(1, min(5, steps // 10))},
        }
        encoders[method] = _pretrain_cell(cells, run_dir, cfg, keep_checkpoint=s.keep_checkpoints == "all")[
            "encoder"]
        pretrain_dirs[method] = run_dir
        _advance(cells.progress)
    return encoders, pretrain_dirs


def _demo_finetune(s: DemoSettings, cells: _Cells, out: Path, runs: Sequence[tuple[str, int, int]],
                   encoders: Mapping[str, str], eval_set: Any) -> list[dict[str, Any]]:
    """Fine-tune and evaluate every ``(method, labels, seed)`` run; one result row each."""
    evaluate_fn = _synthetic_evaluator(eval_set, s.device)
    train_sets = _TrainSets()
    results: list[dict[str, Any]] = []
    for method, labels, seed in runs:
        cells.note(f"fine-tune {method}, {labels} labels, seed {seed}")
        run_dir = out / "finetune" / method / f"labels{labels}" / f"seed{seed}"
        steps, every = _steps_multiple(s.finetune_steps, s.finetune_steps)
        encoder = "random" if method == "random" else encoders[method]
        cfg = {
            "model": {"encoder": encoder, "arch": s.arch, "head": s.head, "lr": s.finetune_lr},
            "data": {"num_labels": labels, "subset_seed": seed, "batch_size": s.finetune_batch_size,
                     "num_workers": 0, "synthetic_images": s.train_images,
                     "synthetic_size": list(s.input_size)},
            "trainer": {"run_dir": str(run_dir), "max_steps": steps, "max_epochs": 10**6, "seed": seed,
                        "device": s.device, "progress_bar": False, "checkpoint_every_n_steps": every,
                        "log_every_n_steps": max(1, min(10, steps // 5))},
        }
        # the report's figures use the first seed at the smallest budget
        keep = s.keep_checkpoints == "all" or (seed == s.seeds[0] and labels == s.labels[0])
        state = _finetune_cell(cells, run_dir, cfg, {"eval": evaluate_fn}, keep_checkpoint=keep,
                               train_sets=train_sets)
        metrics = state["evals"]["eval"]
        results.append(dict(method=method, labels=labels, fraction=labels / s.train_images, seed=seed,
                            run_dir=str(run_dir), **{k: metrics.get(k) for k in _all_metrics()}))
        _advance(cells.progress)
    return results


# ======================================================================================
# timing
# ======================================================================================
def _load_avg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):  # pragma: no cover - Windows
        return None


def _demo_timing(s: DemoSettings, cells: _Cells, out: Path, report: Path, started: float,
                 load_start: list[float] | None) -> dict[str, Any]:
    import torch

    wall = time.time() - started
    timing = {"wall_s": round(wall, 1), "load_avg_start": load_start, "load_avg_end": _load_avg(),
              "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
              "trained_runs": cells.trained, "skipped_runs": cells.skipped,
              "compute_s_of_all_runs": round(_demo_compute_seconds(out), 1)}
    previous = _previous_full_run(report / "results.json", s)
    if cells.trained and not cells.skipped:
        timing["full_run"] = {k: timing[k] for k in ("wall_s", "load_avg_start", "load_avg_end")}
    elif previous:
        timing["full_run"] = previous
    return timing


def _previous_full_run(path: Path, s: DemoSettings) -> dict | None:
    """The timing of an earlier invocation that ran every cell itself (same settings), if any."""
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    same = old.get("settings", {})
    mine = _jsonable(dataclasses.asdict(s))
    keys = set(mine) - {"progress", "out"}
    if any(same.get(k) != mine[k] for k in keys):
        return None
    return (old.get("timing") or {}).get("full_run")


def _demo_compute_seconds(out: Path) -> float:
    total = 0.0
    for marker in out.glob("**/cell.json"):
        with contextlib.suppress(Exception):
            total += float(json.loads(marker.read_text()).get("elapsed_s") or 0.0)
    return total


# ======================================================================================
# the report
# ======================================================================================
def demo_table(results: Sequence[Mapping[str, Any]], s: DemoSettings) -> str:
    """The demo's Markdown table: one row per (init, label budget), mean ± std over seeds."""
    lines = ["| init | labels | seeds | d1 ↑ | d2 ↑ | d3 ↑ | rel ↓ | rms ↓ | log10 ↓ |",
             "|---|---|---|---|---|---|---|---|---|"]
    for labels in s.labels:
        for method in (*s.curve_methods, *(m for m in s.smallest_only_methods if m not in s.curve_methods)):
            group = [r for r in results if r["method"] == method and r["labels"] == labels]
            if not group:
                continue
            lines.append(f"| {method} | {labels} ({_pct(labels / s.train_images)}) | {len(group)} | " +
                         " | ".join(_fmt([r[m] for r in group]) for m in ROW_METRICS) + " |")
    return "\n".join(lines)


def demo_verdict(results: Sequence[Mapping[str, Any]], s: DemoSettings, method: str = "grmc",
                 baseline: str = "random") -> dict[str, Any]:
    """Did ``method`` beat ``baseline`` in d1 at the smallest label budget? Paired by seed."""
    labels = s.labels[0]
    ours = {r["seed"]: r["d1"] for r in results if r["method"] == method and r["labels"] == labels}
    base = {r["seed"]: r["d1"] for r in results if r["method"] == baseline and r["labels"] == labels}
    seeds = sorted(set(ours) & set(base))
    diffs = [ours[k] - base[k] for k in seeds]
    m_mean, m_std = _mean_std([ours[k] for k in seeds])
    b_mean, b_std = _mean_std([base[k] for k in seeds])
    d_mean, d_std = _mean_std(diffs)
    wins = sum(d > 0 for d in diffs)
    beats = bool(seeds) and d_mean > 0
    text = (
        f"At the smallest budget ({labels} labels), {method} d1 = {_fmt([ours[k] for k in seeds])} and "
        f"{baseline} d1 = {_fmt([base[k] for k in seeds])} over {len(seeds)} fine-tuning seeds; paired difference "
        f"{method} - {baseline} = {_fmt(diffs)} ({wins} of {len(seeds)} seeds in favour of {method}). "
    )
    if not seeds:
        text = f"No paired {method}/{baseline} results at {labels} labels."
    elif beats:
        text += f"**{method} beats {baseline} in d1 at the smallest budget** (by the mean over seeds)."
        if d_std is not None and d_mean <= d_std:
            text += " The difference is within one standard deviation of the per-seed differences."
    else:
        text += f"**{method} does NOT beat {baseline} in d1 at the smallest budget** on this run."
    efficiency = None
    curve = {}
    for r in results:
        if r["method"] == baseline:
            curve.setdefault(r["labels"], []).append(r["d1"])
    if seeds and labels in curve:
        eff = label_efficiency({k: float(np.mean(v)) for k, v in curve.items()}, m_mean, labels)
        efficiency = eff.text
        text += (" Label efficiency (d1, means over seeds): "
                 f"{eff.describe(baseline, method, unit=lambda n: f'{n:.0f} labels')}.")
    return {"labels": labels, "seeds": seeds, "method_d1": [ours[k] for k in seeds],
            "baseline_d1": [base[k] for k in seeds], "method_mean": m_mean, "method_std": m_std,
            "baseline_mean": b_mean, "baseline_std": b_std, "diff_mean": d_mean, "diff_std": d_std,
            "wins": wins, "beats": beats, "label_efficiency": efficiency, "text": text}


def _demo_notes(s: DemoSettings, timing: Mapping[str, Any], verdict: Mapping[str, Any], eval_name: str) -> str:
    load = timing.get("load_avg_start"), timing.get("load_avg_end")
    resumed = timing["skipped_runs"] > 0
    lines = [
        "Synthetic indoor scenes (`grmc_plugin.data.synthetic`), not NYU Depth v2: the numbers are not comparable "
        "with the paper's.",
        "",
        "## Claim",
        "",
        verdict["text"],
        "",
        "## Settings",
        "",
        f"- encoder `{s.arch}`, head `{s.head}`, input {s.input_size[0]}x{s.input_size[1]}",
        f"- pretraining ({', '.join(s.pretrain_methods)}; identical MoCo settings): {s.unlabeled_images} unlabeled "
        f"images, {s.pretrain_steps} steps, batch {s.pretrain_batch_size}, queue {s.queue_size}, key momentum "
        f"{s.key_momentum}, SGD lr {s.pretrain_lr} (cosine); run once with seed {s.pretrain_seed} and shared by "
        "the fine-tuning seeds",
        f"- fine-tuning (every init alike): labels {', '.join(map(str, s.labels))} of {s.train_images} training "
        f"scenes (the same labeled subset for every init of a seed), {s.finetune_steps} steps, batch "
        f"{s.finetune_batch_size}, Adam lr {s.finetune_lr:g}; seeds {', '.join(map(str, s.seeds))}",
        f"- evaluation: {eval_name}, {s.test_images} images, Eigen crop (scaled), flip TTA, per-image mean",
        "",
        "## Timing",
        "",
        f"- wall time of this invocation: {timing['wall_s']:.0f} s ({timing['wall_s'] / 60:.1f} min)"
        + (" -- resumed: finished runs were skipped" if resumed else ""),
        f"- load average (1, 5, 15 min) at start {load[0]}, at end {load[1]}; {timing['cpu_count']} CPUs, "
        f"{timing['torch_threads']} torch threads",
        f"- pretraining and fine-tuning runs, summed: {timing['compute_s_of_all_runs']:.0f} s (evaluation, "
        "rendering and figures excluded)",
    ]
    full = timing.get("full_run")
    if resumed and full:
        lines.append(f"- the invocation that ran every cell took {full['wall_s']:.0f} s "
                     f"({full['wall_s'] / 60:.1f} min), load average {full['load_avg_start']} -> "
                     f"{full['load_avg_end']}")
    lines += ["", "The defaults were checked on a validation split of training-distribution scenes "
              "(`grmc demo --validation`), never on the test split."]
    return "\n".join(lines)


def _write_demo_index(report: Path, s: DemoSettings, table: str, figures: Mapping[str, Path], notes: str) -> Path:
    from grmc_plugin.report import write_report_index

    tables = "## Results (mean ± sample std over fine-tuning seeds)\n\n" + table
    return write_report_index(report, title="grmc demo: gradient-field MoCo vs MoCo vs random initialisation",
                              tables_markdown=tables, figures=figures, notes=notes)


def _demo_figures(s: DemoSettings, report: Path, encoders: Mapping[str, str], pretrain_dirs: Mapping[str, Path],
                  results: Sequence[Mapping[str, Any]], eval_set: Any, out: Path) -> dict[str, Path]:
    from grmc_plugin.depth import predict_depth
    from grmc_plugin.export import create_encoder
    from grmc_plugin.finetuning import load_depth_model
    from grmc_plugin.report import (plot_first_layer_kernels, plot_gradient_field, plot_label_efficiency,
                                    plot_predictions, plot_training_curves)

    figures: dict[str, Path] = {}
    # Fig. 3 on a larger render of the first pretraining scene, so the edges are visible.
    scene = _synthetic(1, (240, 320), split="unlabeled", load_depth=False)[0]["rgb"]
    figures["Fig. 3: image, Sobel magnitude, Canny mask and gradient field (the GRMC key)"] = plot_gradient_field(
        scene, report / "fig3_gradient_field.png")

    seed0, smallest = s.seeds[0], s.labels[0]
    ckpts = {m: out / "finetune" / m / f"labels{smallest}" / f"seed{seed0}" / "checkpoints" / "last.ckpt"
             for m in dict.fromkeys((*s.curve_methods, *s.smallest_only_methods))}
    models = {m: load_depth_model(p) for m, p in ckpts.items() if p.is_file()}

    kernels: dict[str, Any] = {}
    for method in s.pretrain_methods:
        kernels[f"{method}: after pretraining"] = create_encoder(encoders[method])
        if method in models:
            kernels[f"{method}: after fine-tuning ({smallest} labels)"] = models[method].net
    if "random" in models:
        kernels[f"random: after fine-tuning ({smallest} labels)"] = models["random"].net
    figures["Fig. 5: first-layer kernels after pretraining and after fine-tuning"] = plot_first_layer_kernels(
        kernels, report / "fig5_kernels.png")

    picks = list(range(min(4, len(eval_set))))
    samples = [eval_set[i] for i in picks]
    preds = {m: [predict_depth(model, smp["rgb"]) for smp in samples] for m, model in models.items()}
    figures[f"Fig. 4: RGB, ground truth and predictions ({smallest} labels, seed {seed0})"] = plot_predictions(
        [smp["rgb"] for smp in samples], [np.where(smp["mask"], smp["depth"], 0.0) for smp in samples], preds,
        report / "fig4_predictions.png", names=[smp["name"].rsplit("/", 1)[-1] for smp in samples])

    curves: dict[str, dict[float, list[float]]] = {}
    for r in results:
        curves.setdefault(r["method"], {}).setdefault(r["fraction"], []).append(r["d1"])
    figures["Label efficiency: d1 against the fraction of labelled training scenes"] = plot_label_efficiency(
        curves, report / "label_efficiency_d1.png", metric="d1")

    logs = {}
    for method, run_dir in pretrain_dirs.items():
        versions = sorted((run_dir / "logs").glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name[8:]))
        if versions:
            logs[method] = versions[-1]
    if logs:
        with contextlib.suppress(ValueError):  # too few logged steps (tiny runs): no curve to draw
            figures["Pretraining curves: contrastive loss and positive / negative similarity"] = plot_training_curves(
                logs, report / "pretraining_curves.png", keys=("train/loss",))
    return figures
