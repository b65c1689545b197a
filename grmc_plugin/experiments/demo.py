"""``grmc demo``: the main job on the embedded synthetic scenes, CPU-sized, with a report.

``run_demo(DemoSettings())`` pretrains grmc and moco, fine-tunes DenseDepth
from grmc, moco and random initialisations with few labels over several
seeds, evaluates them next to the image-blind label-mean prior
(:mod:`~grmc_plugin.experiments.prior`), and writes a report under ``OUT/report``: Figs. 3-5 of the
paper, a label-efficiency curve, training curves, ``index.md`` /
``index.html``, ``results.csv`` and ``results.json``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import torch

from grmc_plugin.experiments.calibration import run_calibration
from grmc_plugin.experiments.cells import (
    Cells,
    TrainSets,
    advance_progress,
    all_metrics,
    cached_synthetic,
    finetune_cell,
    jsonable,
    materialize_unlabeled,
    pretrain_cell,
    quiet_lightning,
    steps_multiple,
    synthetic_evaluator,
    synthetic_prior_scores,
)
from grmc_plugin.experiments.claim import claim_check
from grmc_plugin.experiments.demo_report import demo_figures, write_demo_index
from grmc_plugin.experiments.demo_settings import DemoSettings
from grmc_plugin.experiments.efficiency import EfficiencyInterval, efficiency_per_budget
from grmc_plugin.experiments.finetune_view import cell_arguments
from grmc_plugin.experiments.method_view import method_view
from grmc_plugin.experiments.paper import VALIDATION_SPLIT
from grmc_plugin.experiments.parallel import job_count, run_in_workers, torch_threads, worker_state
from grmc_plugin.experiments.presets import get_path
from grmc_plugin.experiments.stages import stage_value
from grmc_plugin.experiments.stats import PairedDifference, paired_difference
from grmc_plugin.experiments.tables import demo_markdown, demo_notes, demo_table
from grmc_plugin.io import atomic_write_json, write_csv
from grmc_plugin.runtime import numerics_environment, progress_bar, resolve_device

__all__ = ["DemoSettings", "run_demo", "demo_markdown", "demo_table", "demo_verdict"]


def _demo_runs(s: DemoSettings) -> list[tuple[str, str, int, int]]:
    """``(protocol, method, labels, seed)`` of every fine-tuning run of the demo."""
    runs = []
    for protocol in s.protocols:
        for labels in s.labels if protocol == "finetune" else s.labels[:1]:  # the frozen readout: the smallest
            methods, seeds = s.runs_at(labels)
            runs.extend((protocol, method, labels, seed) for method in methods for seed in seeds)
    return runs


# ======================================================================================
# the runs
# ======================================================================================
def run_demo(settings: DemoSettings | None = None) -> dict[str, Any]:
    """Pretrain, fine-tune, evaluate and write the report; returns the table, verdict, timing and paths."""

    s = (settings or DemoSettings()).resolved()
    started, load_start = time.time(), _load_avg()
    out = Path(s.out)
    report = out / "report"
    report.mkdir(parents=True, exist_ok=True)
    runs = _demo_runs(s)
    progress = progress_bar(1 + len(s.pretrain_methods) * len(s.pretrain_seeds) + len(runs) + 1, "demo",
                            s.progress)
    cells = Cells(out, progress)
    jobs, threads = _jobs_and_threads(s)
    try:
        folder = None  # no pretraining (e.g. --methods random): nothing to render
        if s.pretrain_methods:
            cells.note("rendering synthetic scenes")
            folder = materialize_unlabeled(out / "data" / "unlabeled", s.unlabeled_images, s.input_size,
                                           num_workers=min(2, stage_value(s.pretrain, "pretrain", "data.num_workers")))
        eval_set, eval_name = _demo_eval_set(s)
        advance_progress(progress)
        in_workers = jobs > 1 and not _all_recorded(s, runs)
        ran_in_workers = _fill_in_workers(s, cells, folder, runs, jobs, threads) if in_workers else 0
        cells.progress = None if in_workers else progress  # the workers advanced the bar for every cell
        with torch_threads(threads):  # every cell when jobs == 1; else none is left to train
            encoders, pretrain_dirs = _demo_pretrain(s, cells, folder)
            results = _demo_finetune(s, cells, out, runs, encoders, eval_set)
        cells.note("label-mean prior")
        priors = _demo_priors(s, eval_set)
        cells.skipped -= ran_in_workers
        cells.progress = progress
        cells.note("figures")
        with torch.no_grad(), quiet_lightning():
            figures = demo_figures(s, report, encoders, pretrain_dirs, [*results, *priors], eval_set, out)
        advance_progress(progress)
    finally:
        if progress is not None:
            progress.close()

    timing = _demo_timing(s, cells, out, report, started, load_start)
    timing.update(jobs=jobs, torch_threads=threads or torch.get_num_threads())  # per cell: its numbers depend on it
    scored = [*results, *priors]
    verdict = demo_verdict(scored, s)
    table, markdown = demo_table(scored, s), demo_markdown(scored, s)
    notes = demo_notes(s, timing, verdict, eval_name)
    index = write_demo_index(report, markdown, figures, notes)
    write_csv(report / "results.csv", scored,
              ("protocol", "method", "labels", "fraction", "seed", "pretrain_seed", *all_metrics(), "run_dir"))
    atomic_write_json(report / "results.json", {"settings": jsonable(dataclasses.asdict(s)),
                                                "results": scored, "verdict": verdict, "timing": timing})
    return {"table": table, "markdown": markdown, "verdict": verdict, "timing": timing, "results": scored,
            "figures": figures, "index": str(index), "report_dir": str(report), "trained": cells.trained,
            "skipped": cells.skipped}


def _jobs_and_threads(s: DemoSettings) -> tuple[int, int | None]:
    """Worker processes and torch threads per cell (``None``: torch's default, on a GPU)."""

    jobs = job_count(s)
    threads = s.threads if s.threads is not None else (None if resolve_device(s.device) == "cuda" else 1)
    return jobs, threads


def _demo_priors(s: DemoSettings, eval_set: Any) -> list[dict[str, Any]]:
    """The image-blind label-mean prior of every (budget, seed): what a network scores without reading the image."""
    train = cached_synthetic(s.train_images, s.input_size, split="train")  # names only; just the labeled scenes render
    return [dict(protocol="prior", method="prior", labels=n, fraction=n / s.train_images, seed=seed, pretrain_seed=None,
                 run_dir="", **{k: m.get(k) for k in all_metrics()})
            for n, seed, m in synthetic_prior_scores(train, s.labels, s.seeds, eval_set, s.device)]


def _demo_eval_set(s: DemoSettings) -> tuple[Any, str]:
    """The evaluation dataset and its description: the synthetic test split, or the validation split."""
    if s.eval_split == "validation":
        eval_set = cached_synthetic(s.test_images, s.input_size, **VALIDATION_SPLIT)
        eval_name = f"validation split (SyntheticRGBD train scenes, base seed {VALIDATION_SPLIT['seed']})"
    else:
        eval_set = cached_synthetic(s.test_images, s.input_size, split="test")
        eval_name = "synthetic test split (SyntheticRGBD split='test', base seed 0)"
    return eval_set, eval_name


def demo_pretrain_config(s: DemoSettings, method: str, seed: int, run_dir: Path, folder: Path) -> dict[str, Any]:
    steps = int(get_path(s.pretrain, "trainer.max_steps"))
    steps, every = steps_multiple(steps, steps)
    return {
        "method": method,
        "model": s.pretrain_arguments(method),
        "data": {"path": str(folder), "num_workers": stage_value(s.pretrain, "pretrain", "data.num_workers")},
        "trainer": {"run_dir": str(run_dir), "max_steps": steps, "max_epochs": 10**6, "seed": seed,
                    "device": s.device, "progress_bar": False, "checkpoint_every_n_steps": every,
                    "log_every_n_steps": max(1, min(5, steps // 10)), **_precision(s)},
        "probe": {"data": "synthetic", "every_n_steps": stage_value(s.pretrain, "pretrain", "probe.every_n_steps"),
                  **({"num_train": 4, "num_val": 2} if s.tiny else {})},
    }


def _precision(s: DemoSettings) -> dict[str, str]:
    """The trainer's precision, only when not the default: the cells of earlier runs keep their configs."""
    return {"precision": s.precision} if s.precision != "32-true" else {}


def _pretrain_dir(s: DemoSettings, method: str, seed: int) -> Path:
    return Path(s.out) / "pretrain" / method / f"seed{seed}"


def _finetune_dir(s: DemoSettings, run: tuple[str, str, int, int]) -> Path:
    protocol, method, labels, seed = run
    return Path(s.out) / protocol / method / f"labels{labels}" / f"seed{seed}"


def _all_recorded(s: DemoSettings, runs: Sequence[tuple[str, str, int, int]]) -> bool:
    """Whether every cell has its ``cell.json``: then worker processes would only read them (the serial
    pass reads them faster, and raises the same error for a cell recorded with other settings)."""
    dirs = [_pretrain_dir(s, m, seed) for seed in s.pretrain_seeds for m in s.pretrain_methods]
    return all((d / "cell.json").is_file() for d in (*dirs, *(_finetune_dir(s, run) for run in runs)))


def _pretrain_run(s: DemoSettings, cells: Cells, folder: Path, method: str, seed: int) -> str:
    """Pretrain ``method`` with ``seed`` (or find it finished); returns its encoder."""
    cells.note(f"pretrain {method}, seed {seed}")
    run_dir = _pretrain_dir(s, method, seed)
    cfg = demo_pretrain_config(s, method, seed, run_dir, folder)
    return pretrain_cell(cells, run_dir, cfg, keep_checkpoint=s.keep_checkpoints == "all")["encoder"]


def _demo_pretrain(s: DemoSettings, cells: Cells,
                   folder: Path) -> tuple[dict[tuple[str, int], str], dict[tuple[str, int], Path]]:
    """Pretrain every method with every pretraining seed; returns encoders and run directories by (method, seed)."""
    encoders: dict[tuple[str, int], str] = {}
    pretrain_dirs: dict[tuple[str, int], Path] = {}
    for seed in s.pretrain_seeds:
        for method in s.pretrain_methods:
            encoders[method, seed] = _pretrain_run(s, cells, folder, method, seed)
            pretrain_dirs[method, seed] = _pretrain_dir(s, method, seed)
            advance_progress(cells.progress)
    return encoders, pretrain_dirs


def demo_finetune_config(s: DemoSettings, protocol: str, encoder: str, labels: int, seed: int,
                         run_dir: Path) -> dict[str, Any]:
    steps, every = steps_multiple(s.finetune_steps_for(labels), s.finetune_steps_for(labels))
    log_every, val_every = max(1, min(10, steps // 5)), s.val_every_for(labels)
    frozen = protocol == "frozen"
    return {
        "model": {"encoder": encoder, "arch": s.arch, "head": s.head, "freeze_encoder": frozen,
                  **cell_arguments(get_path(s.finetune, "model") or {}, frozen)},
        "data": {"num_labels": labels, "subset_seed": seed, "batch_size": s.finetune_value("data.batch_size"),
                 "num_workers": 0, "synthetic_images": s.train_images, "synthetic_size": list(s.input_size),
                 "val_data": "synthetic", "val_images": s.finetune_value("data.val_images")},
        "trainer": {"run_dir": str(run_dir), "max_steps": steps, "max_epochs": 10**6, "seed": seed,
                    "device": s.device, "progress_bar": False, "checkpoint_every_n_steps": every,
                    "log_every_n_steps": log_every, "val_every_n_steps": val_every, **_precision(s)},
    }


def _encoder_key(s: DemoSettings, method: str, seed: int) -> tuple[str, int] | None:
    """The pretraining ``(method, seed)`` a fine-tuning run starts from (``None``: e.g. random, none)."""
    return None if method_view(method).depth_encoder() is not None else (method, s.pretrain_seed_for(seed))


def _finetune_run(s: DemoSettings, cells: Cells, run: tuple[str, str, int, int],
                  encoders: Mapping[tuple[str, int], str], evaluate_fn: Any, train_sets: TrainSets) -> dict[str, Any]:
    """Fine-tune and evaluate one ``(protocol, method, labels, seed)`` run (or find it finished); its result row."""
    protocol, method, labels, seed = run
    cells.note(f"{protocol} {method}, {labels} labels, seed {seed}")
    run_dir = _finetune_dir(s, run)
    key = _encoder_key(s, method, seed)
    encoder = method_view(method).depth_encoder() if key is None else encoders[key]
    cfg = demo_finetune_config(s, protocol, encoder, labels, seed, run_dir)
    # the report's figures use the first seed at the figure budget
    keep = s.keep_checkpoints == "all" or (seed == s.seeds[0] and protocol == "finetune"
                                           and labels == s.largest_budget_of(method))
    state = finetune_cell(cells, run_dir, cfg, {"eval": evaluate_fn}, keep_checkpoint=keep, train_sets=train_sets)
    metrics = state["evals"]["eval"]
    return dict(protocol=protocol, method=method, labels=labels, fraction=labels / s.train_images, seed=seed,
                pretrain_seed=None if key is None else key[1], run_dir=str(run_dir),
                **{k: metrics.get(k) for k in all_metrics()})


def _demo_finetune(s: DemoSettings, cells: Cells, out: Path, runs: Sequence[tuple[str, str, int, int]],
                   encoders: Mapping[tuple[str, int], str], eval_set: Any) -> list[dict[str, Any]]:
    """Fine-tune and evaluate every ``(protocol, method, labels, seed)`` run; one result row each."""
    evaluate_fn = synthetic_evaluator(eval_set, s.device)
    train_sets = TrainSets()
    results: list[dict[str, Any]] = []
    for run in runs:
        results.append(_finetune_run(s, cells, run, encoders, evaluate_fn, train_sets))
        advance_progress(cells.progress)
    return results


# ======================================================================================
# --jobs: the same cells in worker processes
# ======================================================================================
class _Worker(NamedTuple):
    """A worker process's own bookkeeping, evaluation set and training-set cache."""

    s: DemoSettings
    cells: Cells
    evaluate: Any
    train_sets: TrainSets


def _worker(s: DemoSettings) -> _Worker:
    return _Worker(s, Cells(Path(s.out)), synthetic_evaluator(_demo_eval_set(s)[0], s.device), TrainSets())


def _pretrain_task(folder: Path, method: str, seed: int) -> tuple[str, int]:
    w = worker_state()
    before = w.cells.trained
    return _pretrain_run(w.s, w.cells, folder, method, seed), w.cells.trained - before


def _finetune_task(run: tuple[str, str, int, int], encoders: dict[tuple[str, int], str]) -> tuple[None, int]:
    w = worker_state()
    before = w.cells.trained
    _finetune_run(w.s, w.cells, run, encoders, w.evaluate, w.train_sets)
    return None, w.cells.trained - before


def _fill_in_workers(s: DemoSettings, cells: Cells, folder: Path, runs: Sequence[tuple[str, str, int, int]],
                     jobs: int, threads: int | None) -> int:
    """Train every unfinished cell in ``jobs`` processes (pretraining first); returns the cells they trained."""

    trained = 0

    def on_result(done: tuple[str | None, int]) -> str | None:
        nonlocal trained
        trained += done[1]
        advance_progress(cells.progress)
        return done[0]

    def finetune(run: tuple[str, str, int, int]) -> Callable[[dict], Any]:
        return lambda encoders: (_finetune_task, (run, encoders))

    roots = {(m, seed): (_pretrain_task, (folder, m, seed)) for seed in s.pretrain_seeds for m in s.pretrain_methods}
    dependents = [(_encoder_key(s, run[1], run[3]), finetune(run)) for run in runs]
    run_in_workers(jobs, threads or torch.get_num_threads(), _worker, (s,), roots, dependents, on_result,
                   what=f"{s.out}: a demo")
    cells.trained += trained
    return trained


# ======================================================================================
# timing
# ======================================================================================
def _load_avg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):  # pragma: no cover - Windows
        return None


def _demo_timing(s: DemoSettings, cells: Cells, out: Path, report: Path, started: float,
                 load_start: list[float] | None) -> dict[str, Any]:

    wall = time.time() - started
    timing = {"wall_s": round(wall, 1), "load_avg_start": load_start, "load_avg_end": _load_avg(),
              "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
              "trained_runs": cells.trained, "skipped_runs": cells.skipped,
              "compute_s_of_all_runs": round(_demo_compute_seconds(out), 1),
              "environment": numerics_environment()}
    previous = _previous_full_run(report / "results.json", s)
    if cells.trained and not cells.skipped:
        timing["full_run"] = {k: timing[k] for k in ("wall_s", "load_avg_start", "load_avg_end", "environment")}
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
    mine = jsonable(dataclasses.asdict(s))
    # a setting added after that run was written ran at its default there
    defaults = jsonable(dataclasses.asdict(DemoSettings()))
    keys = set(mine) - {"progress", "out"}
    if any(same.get(k, defaults[k]) != mine[k] for k in keys):
        return None
    if set(same) - set(mine):  # written with settings that no longer exist (renamed): not known to be the same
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
#: the comparisons the demo decides, method first
#: (the label-mean prior, method "prior", has no protocol: every protocol's inits are compared with it)
COMPARISONS = (("grmc", "random"), ("grmc", "moco"), ("moco", "random"),
               ("grmc", "prior"), ("moco", "prior"), ("random", "prior"))


def comparisons_for(methods: Sequence[str]) -> list[tuple[str, str]]:
    """:data:`COMPARISONS`, then every other fine-tuned init against random, grmc and the prior.

        >>> comparisons_for(["random", "grmc", "densecl"])[-3:]
        [('densecl', 'random'), ('densecl', 'grmc'), ('densecl', 'prior')]
    """
    others = [m for m in methods if m not in ("random", "grmc", "moco", "prior")]
    return [*COMPARISONS, *((m, baseline) for m in others for baseline in ("random", "grmc", "prior"))]


def demo_verdict(results: Sequence[Mapping[str, Any]], s: DemoSettings) -> dict[str, Any]:
    """Paired comparisons (by fine-tuning seed) in d1 at the smallest budget, each with its 95 % interval.

    A smoke run (``tiny``) gets no verdict and no label-efficiency factor.
    """
    labels = s.labels[0]
    comparisons: list[dict[str, Any]] = []
    lines: list[str] = []
    finetuned: dict[tuple[str, str], PairedDifference] = {}
    for protocol in s.protocols:
        def d1(method: str) -> dict[int, float]:
            return {r["seed"]: r["d1"] for r in results if r["method"] == method and r["labels"] == labels
                    and r.get("protocol", "finetune") in (protocol, "prior")}

        for method, baseline in comparisons_for(s.methods):
            ours, base = d1(method), d1(baseline)
            if not (set(ours) & set(base)):
                continue
            diff = paired_difference(ours, base, metric="d1")
            if protocol == "finetune":
                finetuned[method, baseline] = diff
            comparisons.append({"protocol": protocol, "method": method, "baseline": baseline,
                                **dataclasses.asdict(diff), "significant": diff.significant,
                                "favours_method": diff.favours_method, "text": diff.verdict(method, baseline)})
            lines.append(f"- {protocol}, {labels} labels: {diff.verdict(method, baseline)}")
    efficiency: list[dict[str, Any]] = []
    claim = calibration = None
    if s.tiny:
        text = ("Smoke run (--tiny): a few steps on a handful of tiny images; the numbers mean nothing, "
                "so no verdict, claim check or label-efficiency factor is given.")
    else:
        text = (f"Paired over {len(s.seeds)} fine-tuning seeds (pretraining seeds {', '.join(map(str, s.pretrain_seeds))})"
                f", d1 at the smallest budget, mean difference with its 95 % t interval:\n\n" + "\n".join(lines))
        calibration = _demo_calibration(results, s)
        if calibration is not None:
            text += f"\n\n{calibration['text']}"
        intervals = _demo_efficiency(results, s)
        efficiency = [{"labels": n, "factor": e.estimate.factor, "low": e.low, "high": e.high,
                       "measurable": e.measurable, "text": e.text(_labels_unit)} for n, e in intervals.items()]
        if efficiency:
            text += "\n\nLabel efficiency (labels random needs to match grmc's d1, interpolated on random's " \
                    "curve):\n\n" + "\n".join(f"- grmc at {e['labels']} labels: {e['text']}" for e in efficiency)
        scenes = "validation" if s.eval_split == "validation" else "test"
        if "grmc" in s.methods:
            claim = claim_check(finetuned.get(("grmc", "random")), finetuned.get(("grmc", "moco")),
                                f"{labels} labels, fine-tuned, on the synthetic {scenes} scenes",
                                intervals.get(labels), _labels_unit)
            text += f"\n\n{claim['text']}"
    return {"labels": labels, "seeds": list(s.seeds), "comparisons": comparisons, "label_efficiency": efficiency,
            "calibration": calibration, "claim": claim, "smoke": s.tiny, "text": text}


def _labels_unit(n: float) -> str:
    return f"{n:.0f} labels"


def _demo_calibration(results: Sequence[Mapping[str, Any]], s: DemoSettings) -> dict[str, Any] | None:
    """Whether the run's instrument could see (random and the prior only), where it has two or more budgets.

    A largest budget of the whole pool is also criterion (b)'s run.
    """
    check = run_calibration(results, [r for r in results if r["labels"] == s.train_images])
    return None if check is None else check.to_dict()


def _demo_efficiency(results: Sequence[Mapping[str, Any]], s: DemoSettings) -> dict[int, EfficiencyInterval]:
    """grmc's label-efficiency factor over random at every budget below the largest (fine-tuned, by seed)."""
    def by_seed(method: str, labels: int) -> dict[int, float]:
        return {r["seed"]: r["d1"] for r in results if r["method"] == method and r["labels"] == labels
                and r.get("protocol", "finetune") == "finetune" and r["d1"] is not None}

    return efficiency_per_budget(by_seed, s.labels)
