"""The benchmark's grid: which cells a :class:`~grmc_plugin.experiments.benchmark.BenchmarkSettings` asks for, their configs, and running one.

:func:`plan_cells` lists the fine-tuning cells (with the tables each serves) and the
pretraining they start from; :func:`pretrain_one` and
:func:`finetune_cell_rows` run (or skip) one cell of the resumable store. The
serial pass (:func:`~grmc_plugin.experiments.benchmark.run_benchmark`) and the
worker processes of ``--jobs`` (:mod:`~grmc_plugin.experiments.parallel`) both
run cells through these.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, NamedTuple

from grmc_plugin.data import open_dataset
from grmc_plugin.data.labels import num_labeled as count_labels
from grmc_plugin.errors import ConfigError, GrmcError
from grmc_plugin.experiments.cells import (
    Cells,
    CellSettingsError,
    TrainSets,
    advance_progress,
    all_metrics,
    cached_synthetic,
    epoch_steps,
    file_evaluator,
    finetune_cell,
    materialize_unlabeled,
    paired_pretrain_seed,
    pretrain_cell,
    steps_multiple,
    synthetic_evaluator,
    synthetic_prior_scores,
)
from grmc_plugin.experiments.efficiency import fraction_key
from grmc_plugin.experiments.finetune_view import cell_arguments
from grmc_plugin.experiments.method_view import MethodView, method_view
from grmc_plugin.experiments.paper import SHIFT_DESCRIPTION, SHIFT_SPLIT, TABLE2_METHODS, TABLE3_METHODS, arch_for
from grmc_plugin.experiments.presets import get_path
from grmc_plugin.experiments.stages import stage_value
from grmc_plugin.methods.base import method_arguments
from grmc_plugin.registry import get_method

if TYPE_CHECKING:  # pragma: no cover
    from grmc_plugin.experiments.benchmark import BenchmarkSettings

# ======================================================================================
# run configs
# ======================================================================================
def benchmark_pretrain_config(s: BenchmarkSettings, method: str, arch: str, seed: int, run_dir: Path,
                              data_path: str | None, num_unlabeled: int | None) -> dict:
    view, pre = method_view(method), s.pretrain
    model: dict[str, Any] = {"arch": arch}
    model["input_size"] = list(s.input_size) if s.input_size is not None else [480, 640]
    # the section's model keys go to every method whose constructor takes them (grmc, moco, a plug-in's)
    model.update(view.section_arguments(get_path(pre, "model") or {}))
    model.update(_protocol_pretrain(s, view, model, num_unlabeled))  # the same for every method
    if num_unlabeled is not None:
        model.update(view.dataset_arguments(int(num_unlabeled)))
    trainer: dict[str, Any] = {"run_dir": str(run_dir), "seed": int(seed), "device": s.device, "progress_bar": False}
    checkpoint_every = int(stage_value(pre, "pretrain", "trainer.checkpoint_every_n_steps"))
    epochs = int(stage_value(pre, "pretrain", "trainer.max_epochs"))
    if get_path(pre, "trainer.max_steps"):
        steps, every = steps_multiple(int(get_path(pre, "trainer.max_steps")), checkpoint_every)
        trainer.update(max_steps=steps, max_epochs=10**6, checkpoint_every_n_steps=every,
                       log_every_n_steps=max(1, min(10, steps // 5)))
    elif num_unlabeled is not None:
        # Epochs over the whole unlabeled pool, as optimizer steps: every method gets the same
        # step budget, also one that trains on a subset of the pool (Exemplar's seed images
        # would otherwise get 200 epochs of 8,000 images, ~6x fewer steps).
        batch = {**method_arguments(view.cls), **model}["batch_size"]
        steps = epochs * max(1, int(num_unlabeled) // int(batch))
        trainer.update(max_steps=steps, max_epochs=10**6, checkpoint_every_n_steps=min(checkpoint_every, steps))
    else:
        trainer.update(max_epochs=epochs, checkpoint_every_n_steps=checkpoint_every)
    cfg = {"method": method, "model": model,
           "data": {"path": data_path, "num_workers": int(stage_value(pre, "pretrain", "data.num_workers"))},
           "trainer": trainer}
    if get_path(pre, "probe.every_n_steps"):
        # the synthetic validation scenes, or NYU's train split: a probe on the test file would
        # let a setting be chosen on the images Tables 1 and 2 report
        probe = {"data": "synthetic"} if not s.nyu else {"data": s.nyu, "split": "train"}
        cfg["probe"] = {**probe, "every_n_steps": int(get_path(pre, "probe.every_n_steps"))}
    return cfg


def check_pretraining(s: BenchmarkSettings) -> None:
    """Every method the grid pretrains checks the arguments the grid gives it, before any cell runs.

    The rules live with the method (:meth:`~grmc_plugin.methods.base.PretrainMethod.check_arguments`),
    so the benchmark does not restate them; a bad combination (a queue that
    is not a multiple of the batch) is one line naming the method.
    """
    methods = {*s.methods, *(s.table2_methods or ()), *(TABLE3_METHODS if 3 in s.tables else ())}
    for method in sorted(m for m in methods if method_view(m).requires_training):
        cls = get_method(method)
        for arch in sorted({arch_for(head, s.arch) for head in s.heads}):
            cfg = benchmark_pretrain_config(s, method, arch, 0, Path("."), None, s.synthetic_unlabeled)
            try:
                cls.check_arguments({**method_arguments(cls), **cfg["model"]})
            except ConfigError as err:
                raise ConfigError(f"pretraining {method}: {err}") from None


def _protocol_pretrain(s: BenchmarkSettings, view: MethodView, model: Mapping[str, Any],
                       num_unlabeled: int | None) -> dict[str, Any]:
    """The protocol's pretraining switches; its lr step every N epochs of the *whole* pool, for every method.

    A method that trains on a subset (Exemplar: 8000 seed images) counts its
    epochs over that subset, so N is converted: the lr then drops after the
    same number of optimizer steps as for every other method.
    """
    switches = dict(s.protocol_switches["pretrain"])
    if "lr_step_epochs" in switches and num_unlabeled:
        per_epoch = max(1, view.images_per_epoch(int(num_unlabeled), model))
        switches["lr_step_epochs"] = max(1, round(switches["lr_step_epochs"] * int(num_unlabeled) / per_epoch))
    return switches


def benchmark_finetune_config(s: BenchmarkSettings, encoder: str, arch: str, head: str, seed: int, run_dir: Path,
                              fraction: float | None, num_labeled: int, frozen: bool = False) -> dict:
    ft = s.finetune
    batch = int(stage_value(ft, "finetune", "data.batch_size"))
    data: dict[str, Any] = {"path": s.nyu, "batch_size": batch, "subset_seed": int(seed), "label_fraction": fraction}
    if s.nyu:
        data["num_workers"] = int(stage_value(ft, "finetune", "data.num_workers"))
    else:
        data.update(num_workers=0, synthetic_images=int(s.synthetic_train), synthetic_size=list(s.input_size))
    trainer: dict[str, Any] = {"run_dir": str(run_dir), "seed": int(seed), "device": s.device, "progress_bar": False}
    total = get_path(ft, "trainer.max_steps")
    if not total:  # epochs -> steps, so that the last step lands on a checkpoint (see steps_multiple)
        total = epoch_steps(stage_value(ft, "finetune", "trainer.max_epochs"), num_labeled, batch,
                            get_path(ft, "trainer.min_steps") or 1)
    steps, every = steps_multiple(total, stage_value(ft, "finetune", "trainer.checkpoint_every_n_steps"))
    trainer.update(max_steps=steps, max_epochs=10**6, checkpoint_every_n_steps=every,
                   log_every_n_steps=max(1, min(10, steps // 5)))
    model = {"encoder": encoder, "arch": arch, "head": head, **({"freeze_encoder": True} if frozen else {}),
             **cell_arguments(get_path(ft, "model") or {}, frozen)}
    model.update(s.protocol_switches["finetune"].get(head, {}))
    return {"model": model, "data": data, "trainer": trainer}


def train_pool_size(s: BenchmarkSettings) -> int:
    if not s.nyu:
        return int(s.synthetic_train)
    return len(open_dataset(s.nyu, split="train", load_depth=False))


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


def plan_cells(s: BenchmarkSettings) -> _Plan:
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
                    if fraction >= 1.0 and 1 in s.tables:
                        continue  # the 100 % point is Table 1's cell
                    if fraction >= 1.0 and s.whole_pool_methods is not None and method not in s.whole_pool_methods:
                        continue
                    ft_cells.append(dict(head="densedepth", method=method, fraction=fraction, seed=seed, tables=[2]))
                    if s.frozen_readout and fraction == min(s.label_fractions):
                        ft_cells.append(dict(head="densedepth", method=method, fraction=fraction, seed=seed,
                                             tables=[2], protocol="frozen"))
    archs = {head: arch_for(head, s.arch) for head in s.heads}
    pre_methods = sorted({c["method"] for c in ft_cells if method_view(c["method"]).requires_training})
    if s.pretrain_seeds:
        pre_seeds = list(s.pretrain_seeds)
    else:
        pre_seeds = [s.seeds[0]] if s.share_pretraining else list(s.seeds)
    return _Plan(ft_cells, archs, pre_methods, pre_seeds)


class _EvalSets(NamedTuple):
    evaluators: dict[str, Callable[[str], dict]]
    descriptions: dict[str, str]
    zero_shot: str  # "make3d", or "shift" (the synthetic stand-in for Make3D)


def evaluation_sets(s: BenchmarkSettings) -> _EvalSets:
    evaluators: dict[str, Callable[[str], dict]] = {}
    eval_desc: dict[str, str] = {}
    if s.nyu:
        test_path = s.nyu_test or s.nyu
        evaluators["test"] = file_evaluator(test_path, s.device, s.clip_min)
        eval_desc["test"] = f"NYU Depth v2 test split of {test_path}"  # how it is scored: under every table
    else:
        evaluators["test"] = synthetic_evaluator(cached_synthetic(s.synthetic_test, s.input_size, split="test"), s.device,
                                                 clip_min=s.clip_min)
        eval_desc["test"] = (f"synthetic test split (SyntheticRGBD, {s.synthetic_test} images of "
                             f"{s.input_size[0]}x{s.input_size[1]})")
    if s.make3d:
        zero_shot = "make3d"
        evaluators[zero_shot] = file_evaluator(s.make3d, s.device, s.clip_min)
        eval_desc[zero_shot] = f"Make3D ({s.make3d}), C1 protocol (gt < 70 m), central crop, zero-shot"
    else:
        zero_shot = "shift"
        size = s.input_size or (480, 640)
        n = s.synthetic_test or 200
        evaluators[zero_shot] = synthetic_evaluator(cached_synthetic(n, size, **SHIFT_SPLIT), s.device, clip_min=s.clip_min)
        eval_desc[zero_shot] = f"{SHIFT_DESCRIPTION}; {n} images of {size[0]}x{size[1]}"
    return _EvalSets(evaluators, eval_desc, zero_shot)


@dataclass
class BenchmarkRun:
    """One invocation of :func:`run_benchmark`: its settings, plan, evaluation sets and bookkeeping."""

    s: BenchmarkSettings
    out: Path
    plan: _Plan
    evals: _EvalSets
    cells: Cells
    failed: list[str] = field(default_factory=list)
    train_sets: TrainSets = field(default_factory=TrainSets)
    failures: dict[str, str] = field(default_factory=dict)  # run dir -> error, of the cells that failed here
    given_up: dict[str, str] = field(default_factory=dict)  # the same, from worker processes (--jobs)


def unlabeled_source(run: BenchmarkRun) -> tuple[str | None, int | None]:
    """``(data path, number of images)`` the pretraining cells read; renders the synthetic pool once."""
    s, plan = run.s, run.plan
    if not plan.pre_methods:
        return s.nyu, None
    if not s.nyu:
        run.cells.note("rendering the unlabeled synthetic images")
        workers = int(stage_value(s.pretrain, "pretrain", "data.num_workers"))
        path = materialize_unlabeled(run.out / "data" / "unlabeled", s.synthetic_unlabeled, s.input_size,
                                     num_workers=min(2, workers))
        return str(path), int(s.synthetic_unlabeled)
    return s.nyu, len(open_dataset(s.nyu, labeled=False))


def pretraining_keys(plan: _Plan) -> list[tuple[str, str, int]]:
    return [(method, arch, seed) for arch in sorted(set(plan.archs.values()))
            for method in plan.pre_methods for seed in plan.pre_seeds]


def pretrain_one(run: BenchmarkRun, source: tuple[str | None, int | None], method: str, arch: str,
                 seed: int) -> str | None:
    """Pretrain (or skip) one ``(method, arch, seed)`` cell; its encoder, or ``None`` when it failed."""
    run_dir = run.out / "pretrain" / f"{method}-{arch}-seed{seed}"
    label = f"pretrain {method}/{arch}/seed {seed}"
    if str(run_dir) in run.given_up:  # failed in a worker process already: not tried twice
        run.failed.append(f"{label}: {run.given_up[str(run_dir)]}")
        return None
    run.cells.note(f"pretrain {method} / {arch} / seed {seed}")
    cfg = benchmark_pretrain_config(run.s, method, arch, seed, run_dir, *source)
    try:
        return pretrain_cell(run.cells, run_dir, cfg, keep_checkpoint=bool(run.s.keep_checkpoints))["encoder"]
    except CellSettingsError:
        raise
    except GrmcError as exc:
        run.failed.append(f"{label}: {exc}")
        run.failures[str(run_dir)] = str(exc)
        return None


def pretrain_encoders(run: BenchmarkRun) -> dict[tuple[str, str, int], str]:
    """Pretrain every ``(method, arch, seed)`` the fine-tuning cells start from; returns their encoders."""
    source = unlabeled_source(run)
    encoders: dict[tuple[str, str, int], str] = {}
    for key in pretraining_keys(run.plan):
        encoder = pretrain_one(run, source, *key)
        if encoder is not None:
            encoders[key] = encoder
        advance_progress(run.cells.progress)
    return encoders


def finetune_rows(run: BenchmarkRun, encoders: Mapping[tuple[str, str, int], str]) -> list[dict[str, Any]]:
    """Fine-tune and evaluate every cell; one result row per cell and table it serves."""
    num_train = train_pool_size(run.s)
    rows: list[dict[str, Any]] = []
    for cell in run.plan.finetunes:
        rows += finetune_cell_rows(run, cell, encoders, num_train)
    return rows


def prior_rows(run: BenchmarkRun) -> list[dict[str, Any]]:
    """Table 2's image-blind row on the embedded scenes: the label-mean prior of every budget and seed (no training).

    Not on NYU: its test file is scored by path (``file_evaluator``), and the prior would read every labeled
    depth map of the training file.
    """

    s = run.s
    if s.nyu or 2 not in s.tables:
        return []
    train = cached_synthetic(s.synthetic_train, s.input_size, split="train")  # names only; just the labels render
    dataset = run.evals.evaluators["test"].dataset
    base = dict(table=2, head="densedepth", arch=arch_for("densedepth", s.arch), method="prior", eval_set="test",
                eval_data=run.evals.descriptions["test"], status="ok", run_dir="")
    rows = []
    for fraction in sorted(table2_fractions(s)):
        n = count_labels(len(train), fraction=fraction)
        for _, seed, m in synthetic_prior_scores(train, [n], s.seeds, dataset, s.device, clip_min=s.clip_min):
            rows.append(dict(base, label_fraction=fraction, num_labeled=n, seed=seed, num_images=m.get("num_images"),
                             **{k: m.get(k) for k in all_metrics()}))
    return rows


def table2_fractions(s: BenchmarkSettings) -> list[float]:
    """Table 2's label fractions: all of ``label_fractions``, less 100 % when Table 1 (every label) is run too."""
    return sorted(f for f in s.label_fractions if f < 1.0 or 1 not in s.tables)


def pretrain_seed_for(s: BenchmarkSettings, plan: _Plan, seed: int) -> int:
    if s.pretrain_seeds:
        return paired_pretrain_seed(s.seeds, plan.pre_seeds, seed)
    return plan.pre_seeds[0] if s.share_pretraining else seed


def pretraining_key(run: BenchmarkRun, method: str, arch: str, seed: int) -> tuple[str, str, int] | None:
    """The pretraining ``(method, arch, seed)`` that fine-tuning seed ``seed`` starts from (``None``: none)."""
    if not method_view(method).requires_training:  # built by the depth fine-tuner itself (random, imagenet:<file>)
        return None
    return method, arch, pretrain_seed_for(run.s, run.plan, seed)


def _cell_encoder(run: BenchmarkRun, encoders: Mapping[tuple[str, str, int], str], method: str, arch: str,
                  seed: int) -> tuple[str | None, str]:
    """``(encoder, status)`` of a fine-tuning cell; ``encoder`` is ``None`` when the cell cannot run."""
    key = pretraining_key(run, method, arch, seed)
    if key is None:
        spec = method_view(method).depth_encoder(run.s.imagenet_file(arch))
        return (spec, "ok") if spec else (None, "not run (no --imagenet-weights)")
    encoder = encoders.get(key)
    return (encoder, "ok") if encoder is not None else (None, "not run (pretraining failed)")


def finetune_cell_rows(run: BenchmarkRun, cell: Mapping[str, Any], encoders: Mapping[tuple[str, str, int], str],
                       num_train: int) -> list[dict[str, Any]]:

    s = run.s
    head, method, fraction, seed = cell["head"], cell["method"], cell["fraction"], cell["seed"]
    arch = run.plan.archs[head]
    n_lab = count_labels(num_train, fraction=fraction) if fraction is not None else num_train
    base = dict(head=head, arch=arch, method=method, label_fraction=fraction, num_labeled=n_lab, seed=seed)
    sets = (["test"] if (1 in cell["tables"] or 2 in cell["tables"]) else []) + (
        [run.evals.zero_shot] if 3 in cell["tables"] else [])
    protocol = cell.get("protocol", "finetune")
    frozen = protocol == "frozen"
    base["protocol"] = protocol
    run_dir = (run.out / "finetune" / (f"{head}-{arch}-frozen" if frozen else f"{head}-{arch}") / method
               / fraction_key(fraction) / f"seed{seed}")
    state = None
    label = f"{'frozen readout' if frozen else 'fine-tune'} {head}/{method}/{fraction_key(fraction)}/seed {seed}"
    encoder, status = _cell_encoder(run, encoders, method, arch, seed)
    if encoder is not None and str(run_dir) in run.given_up:  # failed in a worker process: not tried twice
        encoder, status = None, f"failed: {run.given_up[str(run_dir)]}"
        run.failed.append(f"{label}: {run.given_up[str(run_dir)]}")
    if encoder is not None:
        run.cells.note(label)
        cfg = benchmark_finetune_config(s, encoder, arch, head, seed, run_dir, fraction, n_lab, frozen=frozen)
        try:
            state = finetune_cell(run.cells, run_dir, cfg, {k: run.evals.evaluators[k] for k in sets},
                                  keep_checkpoint=bool(s.keep_checkpoints), train_sets=run.train_sets)
        except CellSettingsError:
            raise
        except GrmcError as exc:
            status = f"failed: {exc}"
            run.failures[str(run_dir)] = str(exc)
            run.failed.append(f"{label}: {exc}")
    advance_progress(run.cells.progress)
    rows = []
    for table in cell["tables"]:
        eval_set = run.evals.zero_shot if table == 3 else "test"
        row = dict(table=table, **base, eval_set=eval_set, eval_data=run.evals.descriptions[eval_set],
                   status=status, run_dir=str(run_dir))
        if state is not None:
            row["num_labeled"] = int(state["finetune"].get("num_labeled", n_lab))
            metrics = state["evals"].get(eval_set, {})
            row.update({k: metrics.get(k) for k in all_metrics()})
            row["num_images"] = metrics.get("num_images")
        rows.append(row)
    return rows
