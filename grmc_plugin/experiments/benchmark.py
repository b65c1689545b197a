"""``grmc benchmark``: the paper's Tables I-III as a resumable grid of cells.

``run_benchmark(BenchmarkSettings(...))`` pretrains every method the tables
need, fine-tunes every (head, method, label fraction, seed) cell, evaluates it
on the test set (and, for Table 3, zero-shot on Make3D or its synthetic
stand-in) and writes ``results.md`` (:func:`~grmc_plugin.experiments.tables.benchmark_markdown`),
``results.csv`` and ``results.json`` under ``out``. The settings come in three
presets (``nyu``: the paper's; ``synthetic``: CPU-sized; ``quick``: every cell
in minutes, a smoke run) and one profile (``cpu``: Table 2 on the embedded
scenes on the calibrated protocol, 5 seeds; the README gives its wall time).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from grmc_plugin.errors import ConfigError
from grmc_plugin.experiments.cells import Cells
from grmc_plugin.experiments.grid import (
    BenchmarkRun,
    evaluation_sets,
    finetune_rows,
    plan_cells,
    pretrain_encoders,
    prior_rows,
)
from grmc_plugin.experiments.paper import HEADS, LABEL_FRACTIONS, TABLE1_METHODS
from grmc_plugin.experiments.parallel import fill_cells, job_count, torch_threads, usable_cores
from grmc_plugin.experiments.tables import benchmark_markdown
from grmc_plugin.io import atomic_write, atomic_write_json, write_csv
from grmc_plugin.registry import get_method
from grmc_plugin.runtime import numerics_environment, progress_bar

__all__ = ["BenchmarkSettings", "run_benchmark"]

_PRESETS: dict[str, dict[str, Any]] = {
    # The paper's Implementation Details (NYU Depth v2): 480x640, batch 64, K 16384;
    # fine-tuning Adam 1e-4, batch 4 at the native resolution (epochs: DenseDepth's 20).
    "nyu": dict(input_size=None, pretrain_batch_size=64, queue_size=16384, key_momentum=0.999,
                pretrain_steps=None, pretrain_epochs=200, finetune_batch_size=4, finetune_steps=None,
                finetune_epochs=20, finetune_lr=1e-4, num_workers=8, checkpoint_every=2000,
                bn_splits=8),  # one device: shuffle-BN as 8 groups of 8 (ignored under DDP)
    # CPU-sized, on the embedded synthetic scenes: hours on a laptop for the full grid.
    "synthetic": dict(input_size=(96, 128), pretrain_batch_size=32, queue_size=1024, key_momentum=0.99,
                      pretrain_steps=1000, pretrain_epochs=None, finetune_batch_size=8, finetune_steps=500,
                      finetune_epochs=None, finetune_lr=1e-4, synthetic_unlabeled=2000, synthetic_train=1000,
                      synthetic_test=200, num_workers=2, checkpoint_every=500, bn_splits=4),
    # --profile cpu: Table 2 on the embedded scenes, on the protocol calibrated with random init and the
    # prior alone on the validation scenes (benchmarks/calibrate.py): 1 / 10 / 100 % of a 1000-scene pool,
    # 48x64, each budget 20 epochs of its labels (at least 150 steps), Adam 1e-3 with cosine decay; random,
    # rotation, moco, grmc at 1 and 10 %, 5 fine-tuning seeds on 2 pretraining seeds, the frozen-encoder
    # readout beside. 100 % (2500 steps a cell) is random init's alone: the top of the curve that the
    # calibration and the label-efficiency factor read, within ~90 min on 2 cores.
    "cpu": dict(arch="resnet18", tables=(2,), table2_methods=("random", "rotation", "moco", "grmc"),
                methods=("random", "rotation", "moco", "grmc"), seeds=(0, 1, 2, 3, 4), pretrain_seeds=(0, 1),
                label_fractions=(0.01, 0.1, 1.0), input_size=(48, 64), pretrain_batch_size=32, queue_size=512,
                key_momentum=0.99, pretrain_lr_schedule="constant", bn_splits=4, proj_batch_norm=True,
                probe_every=50, pretrain_steps=300, pretrain_epochs=None, finetune_batch_size=8,
                whole_pool_methods=("random",), finetune_steps=None, finetune_epochs=20, finetune_min_steps=150,
                finetune_lr=1e-3,
                finetune_lr_schedule="cosine", frozen_readout=True, fused_adam=True, synthetic_unlabeled=2400,
                synthetic_train=1000, synthetic_test=100, num_workers=0, checkpoint_every=500, jobs=0, threads=1),
    # Every cell of every table in a few CPU minutes; the numbers mean nothing. 200
    # training scenes make 1 % two labels: at 32x32 the deepest features are 1x1, and
    # BatchNorm cannot train on a batch of one such map.
    "quick": dict(arch="resnet18", input_size=(32, 32), pretrain_batch_size=8, queue_size=16, key_momentum=0.99,
                  pretrain_steps=3, pretrain_epochs=None, finetune_batch_size=4, finetune_steps=3,
                  finetune_epochs=None, finetune_lr=1e-4, synthetic_unlabeled=16, synthetic_train=200, synthetic_test=8,
                  num_workers=0, checkpoint_every=500, share_pretraining=True, keep_checkpoints=False, threads=1,
                  bn_splits=2),
}


#: what a field left at None takes when its preset does not set it either
_UNSET: dict[str, Any] = dict(tables=(1, 2, 3), methods=TABLE1_METHODS, seeds=(0,), label_fractions=LABEL_FRACTIONS,
                              finetune_lr=1e-4)


#: ``--protocol``: ours (the defaults), or the paper's and its authors' code where they differ: the RGB
#: query in [0, 1], lr x0.1 every 30 epochs, no BatchNorm in the MoCo projection head (set in
#: ``resolved``, as only queue methods take it), DenseDepth's loss without its gradient term, clip at 0.1 m.
_PROTOCOLS: dict[str, dict[str, Any]] = {
    "ours": {"pretrain": {}, "finetune": {}, "clip_min": 1e-3},
    "paper": {"pretrain": {"input_standardize": False, "lr_schedule": "step", "lr_step_epochs": 30,
                           "lr_step_gamma": 0.1},
              "finetune": {"densedepth": {"loss": "densedepth_no_grad"}}, "clip_min": 0.1},
}


# ======================================================================================
# settings
# ======================================================================================
@dataclass
class BenchmarkSettings:
    """What ``grmc benchmark`` runs; ``None`` fields take the preset's value.

    The preset is ``"nyu"`` when ``nyu`` is given (the paper's settings),
    ``"quick"`` with ``quick=True`` (tiny settings on synthetic data, every
    cell filled in minutes: a smoke run that decides nothing),
    ``"cpu"`` with ``profile="cpu"`` (the label-efficiency study on the
    embedded scenes; its preset also sets the tables, methods and seeds a
    caller left unset) and ``"synthetic"`` otherwise (CPU-sized).
    ``pretrain_seeds``: fine-tuning seed ``seeds[i]`` starts from the encoder
    of ``pretrain_seeds[i % n]`` (``None``: one pretraining per fine-tuning
    seed, or the first seed's with ``share_pretraining``).

    Example::

        >>> s = BenchmarkSettings(quick=True).resolved()
        >>> s.arch, s.input_size, s.finetune_steps
        ('resnet18', (32, 32), 3)
    """

    out: str = "runs/benchmark"
    nyu: str | None = None
    nyu_test: str | None = None
    make3d: str | None = None
    imagenet_weights: Mapping[str, str] | str | None = None
    quick: bool = False
    profile: str | None = None
    tables: Sequence[int] | None = None  # None: the preset's, else 1 2 3 (see _UNSET)
    methods: Sequence[str] | None = None
    heads: Sequence[str] = HEADS
    arch: str | None = None
    seeds: Sequence[int] | None = None
    pretrain_seeds: Sequence[int] | None = None
    table2_methods: Sequence[str] | None = None
    label_fractions: Sequence[float] | None = None
    # the inits Table 2 fine-tunes on the whole labeled pool, fraction 1 (None: every init of table2_methods)
    whole_pool_methods: Sequence[str] | None = None
    share_pretraining: bool | None = None
    keep_checkpoints: bool | None = None
    input_size: Sequence[int] | None = None
    pretrain_batch_size: int | None = None
    queue_size: int | None = None
    key_momentum: float | None = None
    pretrain_lr_schedule: str | None = None
    bn_splits: int | None = None
    proj_batch_norm: bool | None = None
    probe_every: int | None = None
    pretrain_steps: int | None = None
    pretrain_epochs: int | None = None
    finetune_batch_size: int | None = None
    finetune_steps: int | None = None
    finetune_epochs: int | None = None
    finetune_lr: float | None = None
    finetune_lr_schedule: str | None = None  # "constant" (None) or "cosine" decay over each cell's steps
    # with finetune_epochs: the fewest steps of any budget (a tiny budget's epochs are a few steps)
    finetune_min_steps: int | None = None
    decoder_width: float | None = None  # depth head channels / deepest encoder channels (None: the head's 0.5)
    # also train the head alone on every frozen encoder at the smallest budget (the frozen-encoder protocol)
    frozen_readout: bool | None = None
    # Adam's update as one kernel per step (DepthModel.fused_adam); None: off, except in --profile cpu
    fused_adam: bool | None = None
    synthetic_unlabeled: int | None = None
    synthetic_train: int | None = None
    synthetic_test: int | None = None
    num_workers: int | None = None
    checkpoint_every: int | None = None
    device: str = "auto"
    progress: bool = True
    jobs: int | None = None
    threads: int | None = None
    protocol: str = "ours"

    @property
    def preset(self) -> str:
        if self.nyu:
            return "nyu"
        return "quick" if self.quick else (self.profile or "synthetic")

    @property
    def protocol_switches(self) -> dict[str, Any]:
        """What ``protocol="paper"`` changes (README, "The paper's protocol"), for every method alike."""
        return _PROTOCOLS[self.protocol]

    @property
    def clip_min(self) -> float:
        """Predictions are clipped to ``[clip_min, 10]`` m before scoring."""
        return float(self.protocol_switches["clip_min"])

    @property
    def smoke(self) -> bool:
        """A run whose numbers mean nothing (``--quick``): no verdict, no label-efficiency factor."""
        return self.preset == "quick"

    def resolved(self) -> "BenchmarkSettings":
        if self.profile not in (None, "cpu"):
            raise ConfigError(f"--profile must be 'cpu', got {self.profile!r}")
        if self.profile and (self.nyu or self.quick):
            raise ConfigError("--profile cpu runs on the embedded scenes; it cannot be combined with --nyu or --quick")
        values = dataclasses.asdict(self)
        values["imagenet_weights"] = self.imagenet_weights  # asdict would copy a Mapping into a dict anyway
        defaults = {f.name: f.default for f in dataclasses.fields(BenchmarkSettings)}
        given = {k for k, v in values.items() if v is not None and v != defaults[k]}
        # only what the caller left unset (None) takes the preset's value, then the common default: an
        # explicit value equal to the common default (--seeds 0) is the caller's choice, not the preset's
        for source in (_PRESETS[self.preset], _UNSET):
            for key, value in source.items():
                if values.get(key) is None:
                    values[key] = value
        if "finetune_min_steps" in given and "finetune_epochs" not in given and (
                "finetune_steps" in given or (values["finetune_steps"] and not values["finetune_epochs"])):
            raise ConfigError("--finetune-min-steps is the floor of a length in epochs: give --finetune-epochs with it")
        # a length the caller gave in epochs (steps) replaces the preset's in steps (epochs)
        for stage in ("pretrain", "finetune"):
            for ours, theirs in (("epochs", "steps"), ("steps", "epochs")):
                if f"{stage}_{ours}" in given and f"{stage}_{theirs}" not in given:
                    values[f"{stage}_{theirs}"] = None
        if self.nyu and self.quick:
            raise ConfigError("--quick runs on synthetic data; it cannot be combined with --nyu")
        for key in ("tables", "methods", "seeds", "pretrain_seeds", "table2_methods", "whole_pool_methods"):
            if values[key] is not None:
                values[key] = tuple(values[key])
        values["share_pretraining"] = bool(values["share_pretraining"])
        values["frozen_readout"] = bool(values["frozen_readout"])
        values["keep_checkpoints"] = True if values["keep_checkpoints"] is None else bool(values["keep_checkpoints"])
        values["input_size"] = tuple(values["input_size"]) if values["input_size"] is not None else None
        values["jobs"] = 1 if values["jobs"] is None else values["jobs"]
        if self.protocol == "paper" and "proj_batch_norm" not in given:
            values["proj_batch_norm"] = False  # the paper's head: two FC layers with ReLU, no BatchNorm
        out = BenchmarkSettings(**values)
        out.validate()
        return out

    def validate(self) -> None:
        from grmc_plugin.depth import list_heads
        from grmc_plugin.registry import list_methods

        known = list_methods()
        bad = [m for m in self.methods if m not in known]
        if bad:
            raise ConfigError(f"--methods: unknown method(s) {bad}; registered: {', '.join(known)}")
        bad = [h for h in self.heads if h not in list_heads()]
        if bad:
            raise ConfigError(f"--heads: unknown head(s) {bad}; available: {', '.join(list_heads())}")
        bad = [t for t in self.tables if t not in (1, 2, 3)]
        if bad:
            raise ConfigError(f"--tables: the paper has tables 1, 2 and 3, got {bad}")
        for name, seeds in (("--seeds", self.seeds), ("--pretrain-seeds", self.pretrain_seeds)):
            # the upper bound is numpy's: Lightning's seed_everything raises a ValueError beyond it
            if seeds is not None and (not seeds or len(set(seeds)) != len(seeds)
                                      or any(not 0 <= s <= 2**32 - 1 for s in seeds)):
                raise ConfigError(f"{name} must be distinct integers in [0, {2**32 - 1}], got {list(seeds)}")
        bad = [m for m in (*(self.table2_methods or ()), *(self.whole_pool_methods or ())) if m not in known]
        if bad:
            raise ConfigError(f"table2_methods / whole_pool_methods: unknown method(s) {bad}; "
                              f"registered: {', '.join(known)}")
        bad = [f for f in self.label_fractions if not 0 < f <= 1]
        if bad:
            hint = " (give fractions: 0.01 for 1 %)" if any(1 < f <= 100 for f in bad) else ""
            raise ConfigError(f"--label-fractions must lie in (0, 1], got {bad}{hint}")
        if self.arch is not None:
            import timm

            if not timm.is_model(self.arch):
                raise ConfigError(f"--arch {self.arch!r} is not a timm model name")
        for path, flag in ((self.nyu, "--nyu"), (self.nyu_test, "--nyu-test"), (self.make3d, "--make3d")):
            if path is not None and not Path(path).exists():
                raise ConfigError(f"{flag} {path}: no such file or directory")
        if self.nyu_test and not self.nyu:
            raise ConfigError("--nyu-test needs --nyu (the NYU training data to fine-tune on)")
        # counts first: the queue check below would blame --queue-size for a bad batch, and a
        # non-positive count would otherwise reach the cells (a silent 1-step run, or a crash mid-grid)
        for flag, value in (("--pretrain-batch-size", self.pretrain_batch_size),
                            ("--finetune-batch-size", self.finetune_batch_size), ("--queue-size", self.queue_size),
                            ("--pretrain-steps", self.pretrain_steps), ("--pretrain-epochs", self.pretrain_epochs),
                            ("--finetune-steps", self.finetune_steps), ("--finetune-epochs", self.finetune_epochs),
                            ("--finetune-min-steps", self.finetune_min_steps)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ConfigError(f"{flag} must be a positive integer, got {value!r}")
        if self.num_workers is not None and (isinstance(self.num_workers, bool) or not isinstance(self.num_workers, int)
                                             or self.num_workers < 0):
            raise ConfigError(f"--num-workers must be an integer >= 0, got {self.num_workers!r}")
        if self.input_size is not None and (len(self.input_size) != 2 or not all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 16 for v in self.input_size)):
            raise ConfigError(f"--input-size must be H W with H, W >= 16, got {list(self.input_size)}")
        if any(get_method(m).uses_queue for m in self.methods) and self.queue_size and self.pretrain_batch_size and (
                self.queue_size % self.pretrain_batch_size):
            raise ConfigError(f"--queue-size ({self.queue_size}) must be a multiple of the pretraining batch "
                              f"({self.pretrain_batch_size})")
        if isinstance(self.finetune_lr, bool) or not isinstance(self.finetune_lr, (int, float)) or not (
                0 < self.finetune_lr < float("inf")):
            raise ConfigError(f"--finetune-lr must be a positive number, got {self.finetune_lr!r}")
        if self.finetune_lr_schedule not in (None, "constant", "cosine"):
            raise ConfigError(f"--finetune-lr-schedule must be 'constant' or 'cosine', got {self.finetune_lr_schedule!r}")
        if self.decoder_width is not None and (isinstance(self.decoder_width, bool) or not isinstance(
                self.decoder_width, (int, float)) or not 0 < self.decoder_width <= 8):
            raise ConfigError(f"--decoder-width must be in (0, 8], got {self.decoder_width!r}")
        if self.protocol not in _PROTOCOLS:
            raise ConfigError(f"--protocol must be one of {', '.join(_PROTOCOLS)}, got {self.protocol!r}")
        if self.protocol == "paper" and self.pretrain_lr_schedule not in (None, "step"):
            raise ConfigError(f"--protocol paper pretrains with the step schedule; this preset sets lr_schedule "
                              f"{self.pretrain_lr_schedule!r} (the cpu profile's constant lr): use one or the other")
        if self.fused_adam is not None and not isinstance(self.fused_adam, bool):
            raise ConfigError(f"fused_adam must be true or false, got {self.fused_adam!r}")
        if not isinstance(self.jobs, int) or self.jobs < 0:
            raise ConfigError(f"--jobs must be an integer >= 0 (0: one per CPU core), got {self.jobs!r}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ConfigError(f"--threads must be an integer >= 1, got {self.threads!r}")
        for arch, file in self.imagenet_files().items():
            if not Path(file).is_file():
                raise ConfigError(f"--imagenet-weights {file}: no such file (a local timm weights file for {arch})")

    def imagenet_files(self) -> dict[str, str]:
        """``{arch or "*": weights file}`` from ``imagenet_weights`` (a path, or a mapping)."""
        w = self.imagenet_weights
        if not w:
            return {}
        if isinstance(w, (str, os.PathLike)):
            return {"*": os.fspath(w)}
        return {str(k): os.fspath(v) for k, v in w.items()}

    def imagenet_file(self, arch: str) -> str | None:
        files = self.imagenet_files()
        return files.get(arch) or files.get("*")

    @property
    def on_nyu(self) -> bool:
        return bool(self.nyu)


def run_benchmark(settings: BenchmarkSettings) -> dict[str, Any]:
    """Run (or resume) the grid; writes ``results.md``, ``results.csv`` and ``results.json`` under ``out``.

    Returns ``{"rows": [...], "markdown": str, "paths": {...}, "trained": n,
    "skipped": n, "evaluated": n, "failed": [...]}``.
    """
    s = settings.resolved()
    out = Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = plan_cells(s)
    evals = evaluation_sets(s)
    progress = progress_bar(plan.steps, "benchmark", s.progress)
    run = BenchmarkRun(s, out, plan, evals, Cells(out, progress))
    jobs, ran_in_workers = job_count(s), 0
    try:
        if jobs > 1:
            ran_in_workers = fill_cells(run, jobs, s.threads or max(1, usable_cores() // jobs))
            if progress is not None:
                progress.close()
            progress = run.cells.progress = None  # the assembling pass below trains nothing
        with torch_threads(s.threads):  # the serial pass: every cell here when jobs == 1, else none
            encoders = pretrain_encoders(run)
            rows = finetune_rows(run, encoders) + prior_rows(run)
    finally:
        if progress is not None:
            progress.close()

    environment = numerics_environment()
    markdown = benchmark_markdown(rows, s, evals.descriptions, evals.zero_shot, environment)
    paths = _write_benchmark_outputs(out, rows, markdown, s, environment)
    paths.update(write_benchmark_figures(out, rows, s))
    cells = run.cells
    return {"rows": rows, "markdown": markdown, "paths": paths, "trained": cells.trained,
            "skipped": cells.skipped - ran_in_workers, "evaluated": cells.evaluated, "failed": run.failed,
            "jobs": jobs}


# ======================================================================================
# results files
# ======================================================================================
_CSV_COLUMNS = ("table", "head", "arch", "method", "protocol", "label_fraction", "num_labeled", "seed", "eval_set",
                "status", "d1", "d2", "d3", "rel", "sq_rel", "rms", "rms_log", "log10", "num_images", "eval_data", "run_dir")


def _write_benchmark_outputs(out: Path, rows: list[dict], markdown: str, s: BenchmarkSettings,
                             environment: Mapping[str, Any] | None = None) -> dict[str, str]:
    md = atomic_write(out / "results.md", lambda p: p.write_text(markdown, encoding="utf-8"))
    csv_path = write_csv(out / "results.csv", rows, _CSV_COLUMNS)
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(s).items()}
    settings["imagenet_weights"] = s.imagenet_files()
    js = atomic_write_json(out / "results.json", {"settings": settings, "preset": s.preset, "rows": rows,
                                                "environment": environment})
    return {"markdown": str(md), "csv": str(csv_path), "json": str(js)}


def write_benchmark_figures(out: Path, rows: Sequence[Mapping[str, Any]], s: BenchmarkSettings) -> dict[str, str]:
    """``OUT/label_efficiency_d1.png`` (Table 2 as a picture) and ``OUT/pretraining_curves.png``.

    The first is d1 against the label fraction for every fine-tuned init and
    the prior (mean, seed spread, each seed a dot); the second the loss and the
    online probe's d1 of every pretraining run, to show whether they flattened.
    Without matplotlib (the ``viz`` extra) nothing is drawn and ``{}`` returned.
    """
    if importlib.util.find_spec("matplotlib") is None:
        return {}
    from grmc_plugin.report.curves import latest_metrics_csv
    from grmc_plugin.report import plot_label_efficiency, plot_training_curves

    paths: dict[str, str] = {}
    curves: dict[str, dict[float, list[float]]] = {}
    for r in rows:
        if r["table"] == 2 and r.get("protocol", "finetune") == "finetune" and r.get("d1") is not None:
            curves.setdefault(r["method"], {}).setdefault(float(r["label_fraction"]), []).append(float(r["d1"]))
    if curves:
        with contextlib.suppress(ValueError):  # a non-finite d1 (a diverged cell): the table says so, no figure
            paths["label_efficiency"] = str(plot_label_efficiency(curves, out / "label_efficiency_d1.png"))
    logs = {}
    for run_dir in sorted((out / "pretrain").glob("*-seed*")):
        if (csv := latest_metrics_csv(run_dir)) is not None:
            logs[run_dir.name.replace("-seed", " seed ")] = csv  # grmc-resnet18 seed 0
    if logs:
        with contextlib.suppress(ValueError):  # too few logged steps (smoke runs): no curve to draw
            paths["pretraining_curves"] = str(plot_training_curves(logs, out / "pretraining_curves.png",
                                                                   keys=("train/loss", "probe/d1")))
    return paths
