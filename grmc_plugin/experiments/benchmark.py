"""``grmc benchmark``: the paper's Tables I-III as a resumable grid of cells.

``run_benchmark(BenchmarkSettings(...))`` pretrains every method the tables
need, fine-tunes every (head, method, label fraction, seed) cell, evaluates it
on the test set (and, for Table 3, zero-shot on Make3D or its synthetic
stand-in) and writes ``results.md`` (:func:`~grmc_plugin.experiments.tables.benchmark_markdown`),
``results.csv`` and ``results.json`` under ``out``. The settings come in three
presets (``nyu``: the paper's; ``synthetic``: CPU-sized; ``quick``: every cell
in minutes, a smoke run) and one profile (``cpu``: Table 2 on the embedded
scenes on the calibrated protocol, 5 seeds; docs/results.md gives its wall time),
each a YAML file in ``grmc_plugin/configs/presets/`` (see
:mod:`~grmc_plugin.experiments.presets` for the order in which settings apply).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Sequence

from grmc_plugin.checks import check_seeds, check_size, check_timm_arch
from grmc_plugin.declared import Bound, check_values, declarations
from grmc_plugin.depth import list_heads
from grmc_plugin.errors import ConfigError
from grmc_plugin.experiments.cells import Cells
from grmc_plugin.experiments.grid import (
    BenchmarkRun,
    check_pretraining,
    evaluation_sets,
    finetune_rows,
    plan_cells,
    pretrain_encoders,
    prior_rows,
)
from grmc_plugin.experiments.paper import HEADS, LABEL_FRACTIONS, TABLE1_METHODS
from grmc_plugin.experiments.parallel import fill_cells, job_count, torch_threads, usable_cores
from grmc_plugin.experiments.presets import get_path, load_preset, merge_sections, section_flag_label, with_preset
from grmc_plugin.experiments.stages import check_sections
from grmc_plugin.experiments.tables import benchmark_markdown
from grmc_plugin.io import atomic_write, atomic_write_json, write_csv
from grmc_plugin.registry import list_methods
from grmc_plugin.report import plot_label_efficiency, plot_training_curves
from grmc_plugin.report.curves import latest_metrics_csv
from grmc_plugin.runtime import numerics_environment, progress_bar

__all__ = ["BenchmarkSettings", "run_benchmark", "SECTION_FLAGS"]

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
#: the settings with no flag of their own (--set or --config sets them); the others are named as flags
WITHOUT_FLAG = ("keep_checkpoints", "pretrain", "finetune", "synthetic_unlabeled", "synthetic_train", "synthetic_test")
#: the section keys that have a flag of their own: the flag's dest -> the dotted paths it sets
SECTION_FLAGS = {"pretrain_batch_size": ("pretrain.model.batch_size",),
                 "queue_size": ("pretrain.model.queue_size",),
                 "pretrain_steps": ("pretrain.trainer.max_steps",),
                 "pretrain_epochs": ("pretrain.trainer.max_epochs",),
                 "finetune_batch_size": ("finetune.data.batch_size",),
                 "finetune_steps": ("finetune.trainer.max_steps",),
                 "finetune_epochs": ("finetune.trainer.max_epochs",),
                 "finetune_min_steps": ("finetune.trainer.min_steps",),
                 "finetune_lr": ("finetune.model.lr",),
                 "finetune_lr_schedule": ("finetune.model.lr_schedule",),
                 "decoder_width": ("finetune.model.decoder_width",),
                 "num_workers": ("pretrain.data.num_workers", "finetune.data.num_workers")}
#: the keys of each section's subsections beside ``model`` that the grid reads (stages.check_stage)
PRETRAIN_LAYOUT = {"trainer": ("max_steps", "max_epochs", "checkpoint_every_n_steps"), "data": ("num_workers",),
                   "probe": ("every_n_steps",)}
FINETUNE_LAYOUT = {"trainer": ("max_steps", "max_epochs", "min_steps", "checkpoint_every_n_steps"),
                   "data": ("batch_size", "num_workers")}
#: the constructor arguments the grid gives every pretrained method itself, and the setting that holds each
PRETRAIN_BUDGET = {"arch": "--arch", "input_size": "--input-size"}
#: the DepthModel arguments that the grid sets per cell, and the setting that holds each
FINETUNE_BUDGET = {"encoder": "--methods", "arch": "--arch", "head": "--heads", "freeze_encoder": "--frozen-readout"}
_LAYOUTS = {"pretrain": PRETRAIN_LAYOUT, "finetune": FINETUNE_LAYOUT}
_BUDGETS = {"pretrain": PRETRAIN_BUDGET, "finetune": FINETUNE_BUDGET}


_section_label = section_flag_label(SECTION_FLAGS)


def settings_label(name: str) -> str:
    """How an error names a setting: its ``grmc benchmark`` flag, or its key (a section key: its dotted path)."""
    if "." in name:
        return _section_label(name)
    return name if name in WITHOUT_FLAG else "--" + name.replace("_", "-")


@with_preset
@dataclass
class BenchmarkSettings:
    """What ``grmc benchmark`` runs: every field the caller did not pass takes the preset's value.

    The preset (``benchmark_<name>.yaml`` in ``grmc_plugin/configs/presets/``)
    is ``"nyu"`` when ``nyu`` is given (the paper's settings),
    ``"quick"`` with ``quick=True`` (tiny settings on synthetic data, every
    cell filled in minutes: a smoke run that decides nothing),
    ``"cpu"`` with ``profile="cpu"`` (the label-efficiency study on the
    embedded scenes; it also sets the tables, methods and seeds) and
    ``"synthetic"`` otherwise (CPU-sized). A value passed explicitly wins,
    even one equal to the default: ``profile="cpu", seeds=(0,)`` runs one seed.
    ``pretrain_seeds``: fine-tuning seed ``seeds[i]`` starts from the encoder
    of ``pretrain_seeds[i % n]`` (``None``: one pretraining per fine-tuning
    seed, or the first seed's with ``share_pretraining``).
    ``pretrain`` and ``finetune`` hold what every cell shares, as partial
    ``grmc pretrain`` / ``grmc finetune`` configs (:mod:`~grmc_plugin.experiments.stages`).

    Example::

        >>> s = BenchmarkSettings(quick=True).resolved()
        >>> s.arch, s.input_size, s.finetune["trainer"]["max_steps"]
        ('resnet18', (32, 32), 3)
        >>> BenchmarkSettings(profile="cpu", seeds=(0,)).resolved().seeds
        (0,)
    """

    out: str = "runs/benchmark"
    nyu: str | None = None
    nyu_test: str | None = None
    make3d: str | None = None
    imagenet_weights: Mapping[str, str] | str | None = None
    quick: bool = False
    profile: str | None = None
    tables: Sequence[int] = (1, 2, 3)
    methods: Sequence[str] = TABLE1_METHODS
    heads: Sequence[str] = HEADS
    arch: str | None = None
    seeds: Sequence[int] = (0,)
    pretrain_seeds: Sequence[int] | None = None
    table2_methods: Sequence[str] | None = None
    label_fractions: Sequence[float] = LABEL_FRACTIONS
    # the inits Table 2 fine-tunes on the whole labeled pool, fraction 1 (None: every init of table2_methods)
    whole_pool_methods: Sequence[str] | None = None
    share_pretraining: bool | None = None
    keep_checkpoints: bool | None = None
    input_size: Sequence[int] | None = None
    # A partial grmc pretrain config that every pretrained method shares (docs/configs.md):
    # - model: constructor arguments (batch_size, lr_schedule, the MoCo family's queue_size, key_momentum,
    #   bn_splits, proj_batch_norm, ...), each given to every method whose constructor takes it; None:
    #   the method's default; arch and input_size are the grid's own;
    # - trainer: max_steps, or max_epochs (epochs of the whole unlabeled pool, as the same number of steps
    #   for every method), and checkpoint_every_n_steps;
    # - data: num_workers; probe: every_n_steps of the online depth probe (absent: no probe).
    pretrain: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    # A partial grmc finetune config that every cell shares:
    # - model: DepthModel's arguments but the grid's per-cell encoder, arch, head and freeze_encoder (lr,
    #   lr_schedule "cosine": decay over each cell's steps, decoder_width, encoder_lr_scale, fused_adam:
    #   Adam's update as one kernel per step, loss, ...); None or absent: DepthModel's default;
    # - trainer: max_steps, or max_epochs of each budget's labels with min_steps the fewest steps of any
    #   budget (a tiny budget's epochs are a few steps), and checkpoint_every_n_steps;
    # - data: batch_size, num_workers (NYU; the embedded scenes load in the process).
    finetune: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    # also train the head alone on every frozen encoder at the smallest budget (the frozen-encoder protocol)
    frozen_readout: bool | None = None
    synthetic_unlabeled: int | None = None
    synthetic_train: int | None = None
    synthetic_test: int | None = None
    device: str = "auto"
    progress: bool = True
    jobs: Annotated[int | None, Bound(ge=0)] = None
    threads: Annotated[int | None, Bound(ge=1)] = None
    protocol: Literal["ours", "paper"] = "ours"

    #: the fields that every layer (preset, --config, flags, --set) updates key by key
    SECTIONS = ("pretrain", "finetune")
    #: how an error names a setting or a section key (presets.apply_length_rule)
    setting_label = staticmethod(settings_label)

    @property
    def preset(self) -> str:
        if self.nyu:
            return "nyu"
        return "quick" if self.quick else (self.profile or "synthetic")

    @property
    def protocol_switches(self) -> dict[str, Any]:
        """What ``protocol="paper"`` changes (docs/protocol.md), for every method alike."""
        return _PROTOCOLS[self.protocol]

    @property
    def clip_min(self) -> float:
        """Predictions are clipped to ``[clip_min, 10]`` m before scoring."""
        return float(self.protocol_switches["clip_min"])

    @property
    def smoke(self) -> bool:
        """A run whose numbers mean nothing (``--quick``): no verdict, no label-efficiency factor."""
        return self.preset == "quick"

    @staticmethod
    def check_layer(layer: Mapping[str, Any]) -> None:
        """Each section key of one layer of settings alone (presets.layered_values)."""
        check_sections(layer, _LAYOUTS, _BUDGETS, settings_label, tied=False)

    def preset_values(self, given: frozenset[str]) -> dict[str, Any]:
        """What the preset sets for the fields not in ``given`` (called when the settings are built)."""
        if self.profile not in (None, "cpu"):
            raise ConfigError(f"--profile must be 'cpu', got {self.profile!r}")
        if self.profile and (self.nyu or self.quick):
            raise ConfigError("--profile cpu runs on the embedded scenes; it cannot be combined with --nyu or --quick")
        if self.nyu and self.quick:
            raise ConfigError("--quick runs on synthetic data; it cannot be combined with --nyu")
        values = load_preset("benchmark", self.preset)
        if self.protocol == "paper":  # the paper's head: two FC layers with ReLU, no BatchNorm
            values["pretrain"] = merge_sections("pretrain", values.get("pretrain"), {"model": {"proj_batch_norm": False}})
        return values

    def resolved(self) -> "BenchmarkSettings":
        """A copy with the switches as booleans, validated (the preset is already in, sequences are tuples)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        values["share_pretraining"] = bool(values["share_pretraining"])
        values["frozen_readout"] = bool(values["frozen_readout"])
        values["keep_checkpoints"] = True if values["keep_checkpoints"] is None else bool(values["keep_checkpoints"])
        values["jobs"] = 1 if values["jobs"] is None else values["jobs"]
        out = BenchmarkSettings(**values)
        out.validate()
        return out

    def validate(self) -> None:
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
            if seeds is not None:
                check_seeds(name, seeds)
        bad = [m for m in (*(self.table2_methods or ()), *(self.whole_pool_methods or ())) if m not in known]
        if bad:
            raise ConfigError(f"table2_methods / whole_pool_methods: unknown method(s) {bad}; "
                              f"registered: {', '.join(known)}")
        bad = [f for f in self.label_fractions if not 0 < f <= 1]
        if bad:
            hint = " (give fractions: 0.01 for 1 %)" if any(1 < f <= 100 for f in bad) else ""
            raise ConfigError(f"--label-fractions must lie in (0, 1], got {bad}{hint}")
        if self.arch is not None:
            check_timm_arch("--arch", self.arch)
        for path, flag in ((self.nyu, "--nyu"), (self.nyu_test, "--nyu-test"), (self.make3d, "--make3d")):
            if path is not None and not Path(path).exists():
                raise ConfigError(f"{flag} {path}: no such file or directory")
        if self.nyu_test and not self.nyu:
            raise ConfigError("--nyu-test needs --nyu (the NYU training data to fine-tune on)")
        # the declared counts, rates and choices, named as flags; before the method rules, which
        # would blame --queue-size for a bad batch, and before a non-positive count reaches the cells
        check_values({f.name: getattr(self, f.name) for f in dataclasses.fields(self)},
                     declarations(BenchmarkSettings), label=settings_label)
        check_sections(self, _LAYOUTS, _BUDGETS, settings_label)
        if self.input_size is not None:
            check_size(self.input_size, "--input-size", minimum=16)
        schedule = get_path(self.pretrain, "model.lr_schedule")
        if self.protocol == "paper" and schedule not in (None, "step"):
            raise ConfigError(f"--protocol paper pretrains with the step schedule; this preset sets "
                              f"pretrain.model.lr_schedule {schedule!r} (the cpu profile's constant lr): use one "
                              "or the other")
        for arch, file in self.imagenet_files().items():
            if not Path(file).is_file():
                raise ConfigError(f"--imagenet-weights {file}: no such file (a local timm weights file for {arch})")
        check_pretraining(self)  # last: the method rules read settings checked above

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
