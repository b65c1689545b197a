"""``grmc benchmark``: the paper's Tables I-III as a resumable grid of cells.

``run_benchmark(BenchmarkSettings(...))`` pretrains every method the tables
need, fine-tunes every (head, method, label fraction, seed) cell, evaluates it
on the test set (and, for Table 3, zero-shot on Make3D or its synthetic
stand-in) and writes ``results.md`` (:func:`~grmc_plugin.experiments.tables.benchmark_markdown`),
``results.csv`` and ``results.json`` under ``out``. The settings come in three
presets (``nyu``: the paper's; ``synthetic``: CPU-sized; ``quick``: every cell
in minutes, a smoke run) and one profile (``cpu``: Table 2 on the embedded
scenes, 5 seeds, about 100 minutes of 2-core time as measured).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

from grmc_plugin.errors import ConfigError, GrmcError
from grmc_plugin.experiments.cells import (
    CellSettingsError,
    _advance,
    _all_metrics,
    _Cells,
    _file_evaluator,
    _finetune_cell,
    _import_baselines,
    _pretrain_cell,
    _progress_bar,
    _steps_multiple,
    _synthetic,
    _synthetic_evaluator,
    _TrainSets,
    _write_csv,
    materialize_unlabeled,
    paired_pretrain_seed,
)
from grmc_plugin.experiments.efficiency import _fraction_key
from grmc_plugin.experiments.parallel import fill_cells, job_count, torch_threads, usable_cores
from grmc_plugin.experiments.paper import (
    HEADS,
    LABEL_FRACTIONS,
    SHIFT_DESCRIPTION,
    SHIFT_SPLIT,
    TABLE1_METHODS,
    TABLE2_METHODS,
    TABLE3_METHODS,
    _arch_for,
)
from grmc_plugin.experiments.tables import benchmark_markdown
from grmc_plugin.io import atomic_write, atomic_write_json
from grmc_plugin.registry import get_method

__all__ = ["BenchmarkSettings", "run_benchmark"]

_PRESETS: dict[str, dict[str, Any]] = {
    # The paper's Implementation Details (NYU Depth v2): 480x640, batch 64, K 16384;
    # fine-tuning Adam 1e-4, batch 4 at the native resolution (epochs: DenseDepth's 20).
    "nyu": dict(input_size=None, pretrain_batch_size=64, queue_size=16384, key_momentum=0.999,
                pretrain_steps=None, pretrain_epochs=200, finetune_batch_size=4, finetune_steps=None,
                finetune_epochs=20, finetune_lr=1e-4, num_workers=8, checkpoint_every=2000),
    # CPU-sized, on the embedded synthetic scenes: hours on a laptop for the full grid.
    "synthetic": dict(input_size=(96, 128), pretrain_batch_size=32, queue_size=1024, key_momentum=0.99,
                      pretrain_steps=1000, pretrain_epochs=None, finetune_batch_size=8, finetune_steps=500,
                      finetune_epochs=None, finetune_lr=1e-4, synthetic_unlabeled=2000, synthetic_train=1000,
                      synthetic_test=200, num_workers=2, checkpoint_every=500),
    # --profile cpu: Table 2 (1 / 3 / 5 / 10 % labels; random, rotation, moco, grmc) on the
    # embedded scenes, 5 fine-tuning seeds on 2 pretraining seeds: about 100 min of 2-core time
    # (measured: ~7 min per pretraining run, 35-65 s per fine-tuning cell).
    # The demo's settings, chosen on the validation scenes (see DemoSettings), with twice
    # the pretraining steps.
    "cpu": dict(arch="resnet18", tables=(2,), table2_methods=("random", "rotation", "moco", "grmc"),
                methods=("random", "rotation", "moco", "grmc"), seeds=(0, 1, 2, 3, 4), pretrain_seeds=(0, 1),
                input_size=(72, 96), pretrain_batch_size=32, queue_size=512, key_momentum=0.99,
                pretrain_lr_schedule="constant", bn_splits=4, proj_batch_norm=True, probe_every=50, pretrain_steps=300,
                pretrain_epochs=None, finetune_batch_size=8, finetune_steps=200, finetune_epochs=None,
                finetune_lr=1e-3, synthetic_unlabeled=2400, synthetic_train=1000, synthetic_test=100,
                num_workers=0, checkpoint_every=500, jobs=0, threads=1),
    # Every cell of every table in a few CPU minutes; the numbers mean nothing. 200
    # training scenes make 1 % two labels: at 32x32 the deepest features are 1x1, and
    # BatchNorm cannot train on a batch of one such map.
    "quick": dict(arch="resnet18", input_size=(32, 32), pretrain_batch_size=8, queue_size=16, key_momentum=0.99,
                  pretrain_steps=3, pretrain_epochs=None, finetune_batch_size=4, finetune_steps=3,
                  finetune_epochs=None, finetune_lr=1e-4, synthetic_unlabeled=16, synthetic_train=200, synthetic_test=8,
                  num_workers=0, checkpoint_every=500, share_pretraining=True, keep_checkpoints=False, threads=1),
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
    caller left at their defaults) and ``"synthetic"`` otherwise (CPU-sized).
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
    tables: Sequence[int] = (1, 2, 3)
    methods: Sequence[str] = TABLE1_METHODS
    heads: Sequence[str] = HEADS
    arch: str | None = None
    seeds: Sequence[int] = (0,)
    pretrain_seeds: Sequence[int] | None = None
    table2_methods: Sequence[str] | None = None
    label_fractions: Sequence[float] = LABEL_FRACTIONS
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
    finetune_lr: float = 1e-4
    synthetic_unlabeled: int | None = None
    synthetic_train: int | None = None
    synthetic_test: int | None = None
    num_workers: int | None = None
    checkpoint_every: int | None = None
    device: str = "auto"
    progress: bool = True
    jobs: int | None = None
    threads: int | None = None

    @property
    def preset(self) -> str:
        if self.nyu:
            return "nyu"
        return "quick" if self.quick else (self.profile or "synthetic")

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
        for key, value in _PRESETS[self.preset].items():
            if values.get(key) is None or (self.profile and values[key] == defaults[key]):
                values[key] = value
        if self.nyu and self.quick:
            raise ConfigError("--quick runs on synthetic data; it cannot be combined with --nyu")
        for key in ("tables", "methods", "seeds", "pretrain_seeds", "table2_methods"):
            if values[key] is not None:
                values[key] = tuple(values[key])
        values["share_pretraining"] = bool(values["share_pretraining"])
        values["keep_checkpoints"] = True if values["keep_checkpoints"] is None else bool(values["keep_checkpoints"])
        values["input_size"] = tuple(values["input_size"]) if values["input_size"] is not None else None
        values["jobs"] = 1 if values["jobs"] is None else values["jobs"]
        out = BenchmarkSettings(**values)
        out.validate()
        return out

    def validate(self) -> None:
        from grmc_plugin.depth import list_heads
        from grmc_plugin.registry import list_methods

        _import_baselines()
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
            if seeds is not None and (not seeds or len(set(seeds)) != len(seeds) or any(s < 0 for s in seeds)):
                raise ConfigError(f"{name} must be distinct integers >= 0, got {list(seeds)}")
        bad = [m for m in (self.table2_methods or ()) if m not in known]
        if bad:
            raise ConfigError(f"table2_methods: unknown method(s) {bad}; registered: {', '.join(known)}")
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
        if any(get_method(m).uses_queue for m in self.methods) and self.queue_size and self.pretrain_batch_size and (
                self.queue_size % self.pretrain_batch_size):
            raise ConfigError(f"--queue-size ({self.queue_size}) must be a multiple of the pretraining batch "
                              f"({self.pretrain_batch_size})")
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


# ======================================================================================
# run configs
# ======================================================================================
def _pretrain_config(s: BenchmarkSettings, method: str, arch: str, seed: int, run_dir: Path,
                     data_path: str | None, num_unlabeled: int | None) -> dict:
    cls = get_method(method)
    model: dict[str, Any] = {"arch": arch, "batch_size": s.pretrain_batch_size}
    model["input_size"] = list(s.input_size) if s.input_size is not None else [480, 640]
    if cls.uses_queue:
        model.update(queue_size=s.queue_size, key_momentum=s.key_momentum)
        if s.bn_splits:
            model["bn_splits"] = int(s.bn_splits)
        if s.proj_batch_norm is not None:
            model["proj_batch_norm"] = bool(s.proj_batch_norm)
    if s.pretrain_lr_schedule:
        model["lr_schedule"] = s.pretrain_lr_schedule
    if num_unlabeled is not None:
        model.update(cls.dataset_arguments(int(num_unlabeled)))
    trainer: dict[str, Any] = {"run_dir": str(run_dir), "seed": int(seed), "device": s.device, "progress_bar": False}
    if s.pretrain_steps:
        steps, every = _steps_multiple(s.pretrain_steps, s.checkpoint_every)
        trainer.update(max_steps=steps, max_epochs=10**6, checkpoint_every_n_steps=every,
                       log_every_n_steps=max(1, min(10, steps // 5)))
    elif num_unlabeled is not None:
        # Epochs over the whole unlabeled pool, as optimizer steps: every method gets the same
        # step budget, also one that trains on a subset of the pool (Exemplar's seed images
        # would otherwise get 200 epochs of 8,000 images, ~6x fewer steps).
        steps = int(s.pretrain_epochs) * max(1, int(num_unlabeled) // int(s.pretrain_batch_size))
        trainer.update(max_steps=steps, max_epochs=10**6, checkpoint_every_n_steps=min(int(s.checkpoint_every), steps))
    else:
        trainer.update(max_epochs=int(s.pretrain_epochs), checkpoint_every_n_steps=s.checkpoint_every)
    cfg = {"method": method, "model": model,
           "data": {"path": data_path, "num_workers": int(s.num_workers)}, "trainer": trainer}
    if s.probe_every:
        # the probe reads the synthetic validation scenes, or the NYU test file when there is one
        probe = {"data": "synthetic"} if not s.nyu else {"data": s.nyu_test or s.nyu, "split": "test"}
        cfg["probe"] = {**probe, "every_n_steps": int(s.probe_every)}
    return cfg


def _finetune_config(s: BenchmarkSettings, encoder: str, arch: str, head: str, seed: int, run_dir: Path,
                     fraction: float | None, num_labeled: int) -> dict:
    data: dict[str, Any] = {"path": s.nyu, "batch_size": int(s.finetune_batch_size), "subset_seed": int(seed),
                            "label_fraction": fraction}
    if s.nyu:
        data["num_workers"] = int(s.num_workers)
    else:
        data.update(num_workers=0, synthetic_images=int(s.synthetic_train), synthetic_size=list(s.input_size))
    trainer: dict[str, Any] = {"run_dir": str(run_dir), "seed": int(seed), "device": s.device, "progress_bar": False}
    if s.finetune_steps:
        total = s.finetune_steps
    else:  # epochs -> steps, so that the last step lands on a checkpoint (see _steps_multiple)
        total = int(s.finetune_epochs) * math.ceil(num_labeled / min(int(s.finetune_batch_size), num_labeled))
    steps, every = _steps_multiple(total, s.checkpoint_every)
    trainer.update(max_steps=steps, max_epochs=10**6, checkpoint_every_n_steps=every,
                   log_every_n_steps=max(1, min(10, steps // 5)))
    return {"model": {"encoder": encoder, "arch": arch, "head": head, "lr": float(s.finetune_lr)},
            "data": data, "trainer": trainer}


def _num_train(s: BenchmarkSettings) -> int:
    if not s.nyu:
        return int(s.synthetic_train)
    from grmc_plugin.data.depth_datasets import open_depth_dataset

    return len(open_depth_dataset(s.nyu, split="train", load_depth=False))


# ======================================================================================
# the grid
# ======================================================================================
@dataclass
class _Plan:
    """The cells of one benchmark: fine-tuning cells (with the tables each serves) and the pretraining they need."""

    finetunes: list[dict[str, Any]]
    archs: dict[str, str]  # head -> encoder
    pre_methods: list[str]
    pre_seeds: list[int]

    @property
    def steps(self) -> int:
        return len(self.finetunes) + len(self.pre_methods) * len(set(self.archs.values())) * len(self.pre_seeds)


def _plan(s: BenchmarkSettings) -> _Plan:
    # A Table-1 DenseDepth cell also serves Table 3 (the same model, another evaluation set).
    ft_cells: list[dict[str, Any]] = []
    for head in s.heads:
        for method in s.methods:
            for seed in s.seeds:
                tables = [1] if 1 in s.tables else []
                if 3 in s.tables and head == "densedepth" and method in TABLE3_METHODS:
                    tables.append(3)
                if tables:
                    ft_cells.append(dict(head=head, method=method, fraction=None, seed=seed, tables=tables))
    if 2 in s.tables and "densedepth" in s.heads:
        for method in (m for m in s.table2_methods or TABLE2_METHODS if m in s.methods):
            for fraction in sorted(s.label_fractions):
                for seed in s.seeds:
                    if fraction >= 1.0:
                        continue  # the 100 % point is Table 1's cell
                    ft_cells.append(dict(head="densedepth", method=method, fraction=fraction, seed=seed, tables=[2]))
    archs = {head: _arch_for(head, s.arch) for head in s.heads}
    pre_methods = sorted({c["method"] for c in ft_cells if get_method(c["method"]).requires_training})
    if s.pretrain_seeds:
        pre_seeds = list(s.pretrain_seeds)
    else:
        pre_seeds = [s.seeds[0]] if s.share_pretraining else list(s.seeds)
    return _Plan(ft_cells, archs, pre_methods, pre_seeds)


class _EvalSets(NamedTuple):
    evaluators: dict[str, Callable[[str], dict]]
    descriptions: dict[str, str]
    zero_shot: str  # "make3d", or "shift" (the synthetic stand-in for Make3D)


def _evaluation_sets(s: BenchmarkSettings) -> _EvalSets:
    evaluators: dict[str, Callable[[str], dict]] = {}
    eval_desc: dict[str, str] = {}
    if s.nyu:
        test_path = s.nyu_test or s.nyu
        evaluators["test"] = _file_evaluator(test_path, s.device)
        eval_desc["test"] = f"NYU Depth v2 test split of {test_path} (Eigen crop, flip TTA, per-image mean)"
    else:
        evaluators["test"] = _synthetic_evaluator(_synthetic(s.synthetic_test, s.input_size, split="test"), s.device)
        eval_desc["test"] = (f"synthetic test split (SyntheticRGBD, {s.synthetic_test} images of "
                             f"{s.input_size[0]}x{s.input_size[1]}; Eigen crop scaled, flip TTA, per-image mean)")
    if s.make3d:
        zero_shot = "make3d"
        evaluators[zero_shot] = _file_evaluator(s.make3d, s.device)
        eval_desc[zero_shot] = f"Make3D ({s.make3d}), C1 protocol (gt < 70 m), central crop, zero-shot"
    else:
        zero_shot = "shift"
        size = s.input_size or (480, 640)
        n = s.synthetic_test or 200
        evaluators[zero_shot] = _synthetic_evaluator(_synthetic(n, size, **SHIFT_SPLIT), s.device)
        eval_desc[zero_shot] = f"{SHIFT_DESCRIPTION}; {n} images of {size[0]}x{size[1]}"
    return _EvalSets(evaluators, eval_desc, zero_shot)


@dataclass
class _Run:
    """One invocation of :func:`run_benchmark`: its settings, plan, evaluation sets and bookkeeping."""

    s: BenchmarkSettings
    out: Path
    plan: _Plan
    evals: _EvalSets
    cells: _Cells
    failed: list[str] = field(default_factory=list)
    train_sets: _TrainSets = field(default_factory=_TrainSets)
    failures: dict[str, str] = field(default_factory=dict)  # run dir -> error, of the cells that failed here
    given_up: dict[str, str] = field(default_factory=dict)  # the same, from worker processes (--jobs)


def run_benchmark(settings: BenchmarkSettings) -> dict[str, Any]:
    """Run (or resume) the grid; writes ``results.md``, ``results.csv`` and ``results.json`` under ``out``.

    Returns ``{"rows": [...], "markdown": str, "paths": {...}, "trained": n,
    "skipped": n, "evaluated": n, "failed": [...]}``.
    """
    s = settings.resolved()
    out = Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    _import_baselines()
    plan = _plan(s)
    evals = _evaluation_sets(s)
    progress = _progress_bar(plan.steps, "benchmark", s.progress)
    run = _Run(s, out, plan, evals, _Cells(out, progress))
    jobs, ran_in_workers = job_count(s), 0
    try:
        if jobs > 1:
            ran_in_workers = fill_cells(run, jobs, s.threads or max(1, usable_cores() // jobs))
            if progress is not None:
                progress.close()
            progress = run.cells.progress = None  # the assembling pass below trains nothing
        with torch_threads(s.threads):  # the serial pass: every cell here when jobs == 1, else none
            encoders = _pretrain_encoders(run)
            rows = _finetune_rows(run, encoders)
    finally:
        if progress is not None:
            progress.close()

    markdown = benchmark_markdown(rows, s, evals.descriptions, evals.zero_shot)
    paths = _write_benchmark_outputs(out, rows, markdown, s)
    cells = run.cells
    return {"rows": rows, "markdown": markdown, "paths": paths, "trained": cells.trained,
            "skipped": cells.skipped - ran_in_workers, "evaluated": cells.evaluated, "failed": run.failed,
            "jobs": jobs}


def _unlabeled_source(run: _Run) -> tuple[str | None, int | None]:
    """``(data path, number of images)`` the pretraining cells read; renders the synthetic pool once."""
    s, plan = run.s, run.plan
    if not plan.pre_methods:
        return s.nyu, None
    if not s.nyu:
        run.cells.note("rendering the unlabeled synthetic images")
        path = materialize_unlabeled(run.out / "data" / "unlabeled", s.synthetic_unlabeled, s.input_size,
                                     num_workers=min(2, int(s.num_workers)))
        return str(path), int(s.synthetic_unlabeled)
    from grmc_plugin.training import open_unlabeled

    return s.nyu, len(open_unlabeled(s.nyu))


def _pretraining_keys(plan: _Plan) -> list[tuple[str, str, int]]:
    return [(method, arch, seed) for arch in sorted(set(plan.archs.values()))
            for method in plan.pre_methods for seed in plan.pre_seeds]


def _pretrain_one(run: _Run, source: tuple[str | None, int | None], method: str, arch: str,
                  seed: int) -> str | None:
    """Pretrain (or skip) one ``(method, arch, seed)`` cell; its encoder, or ``None`` when it failed."""
    run_dir = run.out / "pretrain" / f"{method}-{arch}-seed{seed}"
    label = f"pretrain {method}/{arch}/seed {seed}"
    if str(run_dir) in run.given_up:  # failed in a worker process already: not tried twice
        run.failed.append(f"{label}: {run.given_up[str(run_dir)]}")
        return None
    run.cells.note(f"pretrain {method} / {arch} / seed {seed}")
    cfg = _pretrain_config(run.s, method, arch, seed, run_dir, *source)
    try:
        return _pretrain_cell(run.cells, run_dir, cfg, keep_checkpoint=bool(run.s.keep_checkpoints))["encoder"]
    except CellSettingsError:
        raise
    except GrmcError as exc:
        run.failed.append(f"{label}: {exc}")
        run.failures[str(run_dir)] = str(exc)
        return None


def _pretrain_encoders(run: _Run) -> dict[tuple[str, str, int], str]:
    """Pretrain every ``(method, arch, seed)`` the fine-tuning cells start from; returns their encoders."""
    source = _unlabeled_source(run)
    encoders: dict[tuple[str, str, int], str] = {}
    for key in _pretraining_keys(run.plan):
        encoder = _pretrain_one(run, source, *key)
        if encoder is not None:
            encoders[key] = encoder
        _advance(run.cells.progress)
    return encoders


def _finetune_rows(run: _Run, encoders: Mapping[tuple[str, str, int], str]) -> list[dict[str, Any]]:
    """Fine-tune and evaluate every cell; one result row per cell and table it serves."""
    num_train = _num_train(run.s)
    rows: list[dict[str, Any]] = []
    for cell in run.plan.finetunes:
        rows += _finetune_cell_rows(run, cell, encoders, num_train)
    return rows


def _pretrain_seed_for(s: BenchmarkSettings, plan: _Plan, seed: int) -> int:
    if s.pretrain_seeds:
        return paired_pretrain_seed(s.seeds, plan.pre_seeds, seed)
    return plan.pre_seeds[0] if s.share_pretraining else seed


def _cell_encoder(run: _Run, encoders: Mapping[tuple[str, str, int], str], method: str, arch: str,
                  seed: int) -> tuple[str | None, str]:
    """``(encoder, status)`` of a fine-tuning cell; ``encoder`` is ``None`` when the cell cannot run."""
    s = run.s
    cls = get_method(method)
    if not cls.requires_training:  # built by the depth fine-tuner itself (random, imagenet:<file>)
        spec = cls.depth_encoder(s.imagenet_file(arch))
        return (spec, "ok") if spec else (None, "not run (no --imagenet-weights)")
    encoder = encoders.get((method, arch, _pretrain_seed_for(s, run.plan, seed)))
    return (encoder, "ok") if encoder is not None else (None, "not run (pretraining failed)")


def _finetune_cell_rows(run: _Run, cell: Mapping[str, Any], encoders: Mapping[tuple[str, str, int], str],
                        num_train: int) -> list[dict[str, Any]]:
    from grmc_plugin.data.labels import num_labeled as count_labels

    s = run.s
    head, method, fraction, seed = cell["head"], cell["method"], cell["fraction"], cell["seed"]
    arch = run.plan.archs[head]
    n_lab = count_labels(num_train, fraction=fraction) if fraction is not None else num_train
    base = dict(head=head, arch=arch, method=method, label_fraction=fraction, num_labeled=n_lab, seed=seed)
    sets = (["test"] if (1 in cell["tables"] or 2 in cell["tables"]) else []) + (
        [run.evals.zero_shot] if 3 in cell["tables"] else [])
    run_dir = run.out / "finetune" / f"{head}-{arch}" / method / _fraction_key(fraction) / f"seed{seed}"
    state = None
    label = f"fine-tune {head}/{method}/{_fraction_key(fraction)}/seed {seed}"
    encoder, status = _cell_encoder(run, encoders, method, arch, seed)
    if encoder is not None and str(run_dir) in run.given_up:  # failed in a worker process: not tried twice
        encoder, status = None, f"failed: {run.given_up[str(run_dir)]}"
        run.failed.append(f"{label}: {run.given_up[str(run_dir)]}")
    if encoder is not None:
        run.cells.note(f"fine-tune {head} / {method} / {_fraction_key(fraction)} / seed {seed}")
        cfg = _finetune_config(s, encoder, arch, head, seed, run_dir, fraction, n_lab)
        try:
            state = _finetune_cell(run.cells, run_dir, cfg, {k: run.evals.evaluators[k] for k in sets},
                                   keep_checkpoint=bool(s.keep_checkpoints), train_sets=run.train_sets)
        except CellSettingsError:
            raise
        except GrmcError as exc:
            status = f"failed: {exc}"
            run.failures[str(run_dir)] = str(exc)
            run.failed.append(f"{label}: {exc}")
    _advance(run.cells.progress)
    rows = []
    for table in cell["tables"]:
        eval_set = run.evals.zero_shot if table == 3 else "test"
        row = dict(table=table, **base, eval_set=eval_set, eval_data=run.evals.descriptions[eval_set],
                   status=status, run_dir=str(run_dir))
        if state is not None:
            row["num_labeled"] = int(state["finetune"].get("num_labeled", n_lab))
            metrics = state["evals"].get(eval_set, {})
            row.update({k: metrics.get(k) for k in _all_metrics()})
            row["num_images"] = metrics.get("num_images")
        rows.append(row)
    return rows


# ======================================================================================
# results files
# ======================================================================================
_CSV_COLUMNS = ("table", "head", "arch", "method", "label_fraction", "num_labeled", "seed", "eval_set", "status",
                "d1", "d2", "d3", "rel", "sq_rel", "rms", "rms_log", "log10", "num_images", "eval_data", "run_dir")


def _write_benchmark_outputs(out: Path, rows: list[dict], markdown: str, s: BenchmarkSettings) -> dict[str, str]:
    md = atomic_write(out / "results.md", lambda p: p.write_text(markdown, encoding="utf-8"))
    csv_path = _write_csv(out / "results.csv", rows, _CSV_COLUMNS)
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(s).items()}
    settings["imagenet_weights"] = s.imagenet_files()
    js = atomic_write_json(out / "results.json", {"settings": settings, "preset": s.preset, "rows": rows})
    return {"markdown": str(md), "csv": str(csv_path), "json": str(js)}
