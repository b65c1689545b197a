"""Resumable cells: the units of work of ``grmc benchmark`` and ``grmc demo``, and what they share.

A cell is a run directory holding a ``cell.json`` written atomically once the
cell is complete (its settings, its result and its evaluations). Rerunning
skips complete cells, resumes interrupted ones from their last checkpoint and
refuses (:class:`CellSettingsError`) a finished cell that was run with other
settings. Also here: the synthetic data the cells train and evaluate on, the
evaluation sets, and the progress bar and results-file helpers.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import cv2
import numpy as np
import torch

from grmc_plugin.config import FinetuneConfig, PretrainConfig
from grmc_plugin.data import open_dataset
from grmc_plugin.data.crops import NYU_CROPS
from grmc_plugin.data.synthetic import SyntheticRGBD
from grmc_plugin.errors import CheckpointError, ConfigError
from grmc_plugin.finetuning import evaluate_checkpoint, finetune, load_depth_model, write_metrics
from grmc_plugin.io import atomic_directory, atomic_write_json
from grmc_plugin.metrics import METRIC_NAMES, crop_description, evaluate
from grmc_plugin.runtime import resolve_device
from grmc_plugin.training import pretrain

__all__ = ["CellSettingsError", "materialize_unlabeled"]


# ======================================================================================
# small helpers
# ======================================================================================
def jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


#: How the demo and the benchmark score NYU-protocol test sets (the crop is scaled to the image size).
SCORING_CROP = "densedepth"


def scoring_text(clip_min: float = 1e-3) -> str:
    """The scoring line printed next to every demo / benchmark table (``clip_min``: the paper protocol's 0.1).

        >>> scoring_text()
        'densedepth crop [20:460, 24:616] (at 480 x 640, scaled to the image), predictions clipped to [0.001, 10] m, flip TTA, per-image mean'
    """

    crop = crop_description({"crop": SCORING_CROP, "crop_box": NYU_CROPS[SCORING_CROP], "protocol": "nyu"})
    return f"{crop} (at 480 x 640, scaled to the image), predictions clipped to [{clip_min:g}, 10] m, flip TTA, per-image mean"


def steps_multiple(steps: int, every: int) -> tuple[int, int]:
    """``(max_steps, checkpoint_every)``: exactly ``steps``, checkpointing every ``every`` (at most ``steps``).

    The run is never lengthened to a multiple of the interval (that made the
    NYU 1 % cell train 4,000 steps for its 20 epochs of 2,540): ``last.ckpt``
    holds the final step either way (``training.fit_resuming``).
    """
    steps = max(1, int(steps))
    return steps, max(1, min(int(every), steps))


def epoch_steps(epochs: int, num_labeled: int, batch_size: int, min_steps: int = 1) -> int:
    """Optimizer steps of ``epochs`` epochs of ``num_labeled`` labels at ``batch_size``, and never fewer than
    ``min_steps`` (a larger budget is not scored after fewer updates per label than a smaller one).

        >>> epoch_steps(20, 100, 8, min_steps=150), epoch_steps(20, 10, 8, min_steps=150)
        (260, 150)
    """
    per_epoch = math.ceil(int(num_labeled) / min(int(batch_size), int(num_labeled)))
    return max(int(min_steps), int(epochs) * per_epoch)


def paired_pretrain_seed(seeds: Sequence[int], pretrain_seeds: Sequence[int], seed: int) -> int:
    """The pretraining seed fine-tuning seed ``seed`` starts from: ``pretrain_seeds[i % n]`` for ``seeds[i]``.

    Pairing seeds in turn lets five fine-tuning seeds spread over two
    pretraining runs, so the spread over seeds includes pretraining's.
    """
    return pretrain_seeds[list(seeds).index(seed) % len(pretrain_seeds)]


def all_metrics() -> tuple[str, ...]:
    return tuple(METRIC_NAMES)


@contextlib.contextmanager
def quiet_lightning() -> Iterator[None]:
    """Silence Lightning's per-run banners and the warnings that tiny CPU runs always trigger."""
    names = ("pytorch_lightning", "lightning.pytorch", "lightning_fabric", "lightning")
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    with warnings.catch_warnings():
        for pattern in (
            ".*does not have many workers.*",
            ".*smaller than the logging interval.*",
            ".*isinstance\\(treespec, LeafSpec\\).*",
            ".*GPU available but not used.*",
            ".*exists and is not empty.*",
            ".*Checkpoint directory.*",
            ".*no `val_dataloader`.*",
        ):
            warnings.filterwarnings("ignore", message=pattern)
        try:
            yield
        finally:
            for lg, level in zip(loggers, levels):
                lg.setLevel(level)


# ======================================================================================
# synthetic data
# ======================================================================================
def cached_synthetic(n: int, size: Sequence[int], **kwargs: Any):
    """A cached ``SyntheticRGBD`` that also lists its sample names.

    Choosing a labeled subset needs every sample's name; without a ``names``
    attribute ``grmc_plugin.data.labels.dataset_names`` would render the whole
    pool just to read them.
    """

    ds = open_dataset(None, kwargs.pop("split", "train"), num_images=int(n), size=tuple(int(s) for s in size),
                      cache=True, **kwargs)
    if getattr(ds, "names", None) is None:
        ds.names = [ds.name_of(i) for i in range(len(ds))]
    return ds


class TrainSets:
    """Synthetic labeled training sets shared by the fine-tuning cells of one run, each image rendered once.

    ``finetune()`` alone builds an uncached ``SyntheticRGBD`` when no data path
    is given; with few labels and hundreds of steps that would render the same
    scenes hundreds of times. :meth:`get` returns one cached dataset per
    ``(count, size)`` instead (same scenes, same names: only the rendering is
    memoised), handed to ``finetune(..., dataset=...)``. Fine-tuning then runs
    with ``num_workers=0`` so the cache lives in this process.
    """

    def __init__(self) -> None:
        self.datasets: dict[tuple, Any] = {}

    def get(self, data: Any) -> Any | None:
        """The training set for a fine-tuning config's ``data`` section; ``None`` (open it) when it names a path."""
        if data.path is not None:
            return None
        key = ("train", int(data.synthetic_images), tuple(int(s) for s in data.synthetic_size))
        if key not in self.datasets:
            self.datasets[key] = cached_synthetic(key[1], key[2], split="train")
        return self.datasets[key]


def materialize_unlabeled(root: str | os.PathLike, num_images: int, size: Sequence[int], *, seed: int = 0,
                          num_workers: int = 0) -> Path:
    """Render the synthetic ``unlabeled`` split once into a PNG folder (skipped when already complete).

    Pretraining reads the folder like any image folder; rendering each scene
    once instead of once per epoch is what makes CPU pretraining affordable.
    The images are exactly ``SyntheticRGBD(num_images, size, split="unlabeled", seed=seed)``.
    """

    root = Path(root)
    spec = {"num_images": int(num_images), "size": [int(s) for s in size], "split": "unlabeled", "seed": int(seed)}
    marker = root / "synthetic.json"
    if marker.is_file():
        try:
            if json.loads(marker.read_text()) == spec:
                return root
        except json.JSONDecodeError:
            pass

    ds = SyntheticRGBD(num_images=int(num_images), size=tuple(size), split="unlabeled", seed=seed, load_depth=False)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=num_workers,
                                         collate_fn=lambda s: s)
    with atomic_directory(root) as tmp:
        for i, sample in enumerate(loader):
            ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(sample["rgb"]), cv2.COLOR_RGB2BGR))
            if not ok:  # pragma: no cover - OpenCV always encodes uint8 PNGs
                raise RuntimeError(f"could not encode synthetic image {i}")
            (tmp / f"{i:06d}.png").write_bytes(buf.tobytes())
        (tmp / "synthetic.json").write_text(json.dumps(spec))
    return root


# ======================================================================================
# cells: resumable units of work
# ======================================================================================
class CellSettingsError(ConfigError):
    """A finished cell of the output directory was run with other settings (never mixed silently)."""


class Cells:
    """Bookkeeping of finished / skipped cells, shared by the benchmark and the demo."""

    def __init__(self, root: str | os.PathLike, progress: Any = None) -> None:
        self.roots = sorted({os.fspath(root), os.path.abspath(root)}, key=len, reverse=True)
        self.trained = 0
        self.skipped = 0
        self.evaluated = 0
        self.progress = progress
        self.log: list[str] = []

    def note(self, text: str) -> None:
        self.log.append(text)
        if self.progress is not None:
            self.progress.set_postfix_str(text[:60], refresh=True)

    def portable(self, obj: Any) -> Any:
        """``obj`` (JSON-like) with paths below the output directory written as ``<out>/...``.

        Cells compare their settings in this form, so an output directory can
        be moved or copied and still resumes.
        """
        if isinstance(obj, dict):
            return {k: self.portable(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [self.portable(v) for v in obj]
        if isinstance(obj, str):
            for root in self.roots:
                if obj == root or obj.startswith(root.rstrip(os.sep) + os.sep):
                    return "<out>" + obj[len(root.rstrip(os.sep)):]
        return obj

    def read(self, path: Path, config: Mapping[str, Any]) -> dict | None:
        marker = path / "cell.json"
        if not marker.is_file():
            return None
        try:
            state = json.loads(marker.read_text())
        except json.JSONDecodeError:
            return None  # a torn file cannot happen (atomic writes), but never trust a foreign one
        saved, wanted = state.get("config"), self.portable(jsonable(config))
        if saved != wanted:
            diff = sorted(_diff_keys(saved or {}, wanted))
            raise CellSettingsError(
                f"{path}: this cell was run with other settings (differences: {', '.join(diff[:8]) or '?'}); "
                "use another --out directory, or delete the cell's directory to redo it"
            )
        return self.local(state)

    def local(self, obj: Any) -> Any:
        """The inverse of :meth:`portable` for this output directory."""
        if isinstance(obj, dict):
            return {k: self.local(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [self.local(v) for v in obj]
        if isinstance(obj, str) and (obj == "<out>" or obj.startswith("<out>" + os.sep)):
            return self.roots[-1] + obj[len("<out>"):]
        return obj

    def write(self, path: Path, state: Mapping[str, Any]) -> None:
        atomic_write_json(path / "cell.json", self.portable(jsonable(state)))


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(key), b.get(key), f"{prefix}{key}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def pretrain_cell(cells: Cells, run_dir: Path, cfg_dict: dict, *, keep_checkpoint: bool = True) -> dict:
    """Pretrain once (resuming an interrupted run); returns pretrain()'s result.

    Without ``keep_checkpoint`` the Lightning checkpoint is deleted once the
    encoder is exported and the cell recorded (it is only needed to resume).
    """

    state = cells.read(run_dir, cfg_dict)
    if state is not None:
        cells.skipped += 1
        return state["result"]
    cfg = PretrainConfig.from_dict(cfg_dict, source=str(run_dir))
    last = run_dir / "checkpoints" / "last.ckpt"
    start = time.time()
    with quiet_lightning():
        result = pretrain(cfg, resume="auto" if last.is_file() else None)
    cells.trained += 1
    cells.write(run_dir, {"config": cfg_dict, "result": result, "elapsed_s": round(time.time() - start, 2),
                          "torch_threads": _threads()})
    if not keep_checkpoint and last.is_file():
        last.unlink()
    return result


def finetune_cell(
    cells: Cells,
    run_dir: Path,
    cfg_dict: dict,
    evaluations: Mapping[str, Callable[[str], dict]],
    *,
    keep_checkpoint: bool = True,
    train_sets: TrainSets | None = None,
) -> dict:
    """Fine-tune (or resume) and run every evaluation not yet recorded; returns the cell state.

    ``train_sets`` provides the (cached) synthetic training set when the config names no data path.
    """

    state = cells.read(run_dir, cfg_dict)
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    missing = [name for name in evaluations
               if state is None or not _same_scoring(state.get("evals", {}).get(name), evaluations[name])]
    if state is not None and not missing:
        cells.skipped += 1
        return state
    if state is None or not ckpt.is_file():
        if state is not None:
            cells.note(f"{run_dir.name}: checkpoint was pruned, fine-tuning again for {missing}")
        cfg = FinetuneConfig.from_dict(cfg_dict, source=str(run_dir))
        dataset = train_sets.get(cfg.data) if train_sets is not None else None
        start = time.time()
        with quiet_lightning():
            result = finetune(cfg, resume="auto" if ckpt.is_file() else None, dataset=dataset)
        _check_final_checkpoint(Path(result["checkpoint"]), int(result["global_step"]))
        cells.trained += 1
        evals = dict(state.get("evals", {})) if state is not None else {}
        state = {"config": cfg_dict, "finetune": result, "evals": evals, "elapsed_s": round(time.time() - start, 2),
                 "torch_threads": _threads()}
        cells.write(run_dir, state)
    for name in missing:
        metrics = evaluations[name](str(ckpt))
        write_metrics(metrics, run_dir / f"eval_{name}")
        state["evals"][name] = {k: v for k, v in metrics.items() if k != "per_image"}
        cells.evaluated += 1
        cells.write(run_dir, state)
    if not keep_checkpoint and ckpt.is_file():
        ckpt.unlink()
    return state


def _same_scoring(saved: Mapping[str, Any] | None, evaluator: Callable[[str], dict]) -> bool:
    """Whether a stored evaluation was scored as ``evaluator`` scores (its prediction clip); ``None``: not stored."""
    if saved is None:
        return False
    clip = getattr(evaluator, "clip_min", None)
    stored = saved.get("clip")
    return clip is None or not stored or abs(float(stored[0]) - float(clip)) < 1e-12


def _threads() -> int:
    """The torch threads a cell ran with: its numbers depend on them (the order of float sums)."""

    return torch.get_num_threads()


def _check_final_checkpoint(path: Path, global_step: int) -> None:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if int(ckpt.get("global_step", -1)) != global_step:
        raise CheckpointError(
            f"{path}: holds step {ckpt.get('global_step')} but training ended at step {global_step}; "
            "refusing to evaluate a stale checkpoint"
        )


# ======================================================================================
# evaluation sets
# ======================================================================================
def synthetic_evaluator(dataset: Any, device: str, batch_size: int = 16,
                        clip_min: float | None = None) -> Callable[[str], dict]:
    def run(ckpt: str) -> dict:
        result = _synthetic_score(load_depth_model(ckpt), dataset, device, batch_size, clip_min)
        result["model"] = ckpt
        result["data"] = repr(dataset)
        return result

    run.clip_min = clip_min  # type: ignore[attr-defined] - finetune_cell compares it with a stored evaluation
    run.dataset = dataset  # type: ignore[attr-defined] - what models other than checkpoints are scored on
    return run


def _synthetic_score(model: Any, dataset: Any, device: str, batch_size: int = 16,
                     clip_min: float | None = None) -> dict:
    """``model`` (anything with ``predict``) scored as every synthetic cell is: NYU protocol, flip TTA, SCORING_CROP."""

    return evaluate(model, dataset, protocol="nyu", flip_tta=True, crop=SCORING_CROP, batch_size=batch_size,
                    device=resolve_device(device), clip_min=clip_min)


def synthetic_prior_scores(train: Any, counts: Sequence[int], seeds: Sequence[int], dataset: Any, device: str,
                           clip_min: float | None = None) -> Iterator[tuple[int, int, dict]]:
    """``(labels, seed, metrics)`` of the label-mean prior of every budget and seed, scored as the cells are.

    One place for the demo's and Table 2's prior rows, so the baseline cannot be scored unlike the networks.
    """
    # imported here: prior imports cells (a cycle at the top)
    from grmc_plugin.experiments.prior import label_mean_priors

    return label_mean_priors(train, counts, seeds,
                             lambda prior: _synthetic_score(prior, dataset, device, clip_min=clip_min))


def file_evaluator(path: str, device: str, clip_min: float | None = None) -> Callable[[str], dict]:
    def run(ckpt: str) -> dict:
        return evaluate_checkpoint(ckpt, path, device=device, progress=False, clip_min=clip_min)

    run.clip_min = clip_min  # type: ignore[attr-defined]
    return run


# ======================================================================================
# progress and results files
# ======================================================================================
def advance_progress(progress: Any, n: int = 1) -> None:
    if progress is not None:
        progress.update(n)
