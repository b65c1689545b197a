"""Fine-tuning and evaluation runs (``grmc finetune / evaluate``); prediction is in :mod:`grmc_plugin.inference`.

A fine-tuning run directory holds::

    config.yaml, environment.json     resolved config, versions, CPU and seed
    labeled_subset.txt                the labeled samples used (with --label-fraction / --num-labels)
    checkpoints/last.ckpt             the DepthModel (``grmc evaluate --model`` takes it)
    logs/version_N/metrics.csv        Lightning CSV logs
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import pytorch_lightning as pl
from torch.utils.data import DataLoader, Dataset

from grmc_plugin.checkpoints import (
    RunStateCallback,
    check_resume_world,
    fit_resuming,
    load_checkpoint,
    resolve_resume,
    write_run_record,
)
from grmc_plugin.config import FinetuneConfig
from grmc_plugin.data import open_dataset
from grmc_plugin.data.depth_datasets import open_validation_set
from grmc_plugin.data.labels import LabeledSubset, labeled_subset, read_subset_file, subset_from_names
from grmc_plugin.data.make3d import MAKE3D_MAX_DEPTH, Make3DDataset
from grmc_plugin.data.transforms_depth import DepthEvalTransform, DepthTrainTransform
from grmc_plugin.depth import DepthModel
from grmc_plugin.depth.model import optimizer_settings_changed
from grmc_plugin.errors import CheckpointError, ConfigError
from grmc_plugin.io import atomic_write_json, write_csv
from grmc_plugin.metrics import METRIC_NAMES, evaluate
from grmc_plugin.runtime import resolve_device
from grmc_plugin.trainer import build_trainer, check_launcher, resumable_loader
from grmc_plugin.training import build_checked

__all__ = [
    "TransformedDataset",
    "finetune",
    "load_depth_model",
    "evaluate_checkpoint",
    "write_metrics",
]


class TransformedDataset(Dataset):
    """Apply a sample transform lazily (keeps ``names`` for bookkeeping)."""

    def __init__(self, dataset: Any, transform: Any) -> None:
        self.dataset, self.transform = dataset, transform
        self.names = getattr(dataset, "names", None)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Any:
        return self.transform(self.dataset[index])


def _synthetic_options(path: str | None, num_images: int, size: Sequence[int]) -> dict[str, Any]:
    """How many synthetic scenes of what size, when the data is the synthetic scenes (``path`` None)."""
    return {"num_images": num_images, "size": size} if path is None else {}


def _describe(dataset: Any) -> str:
    describe = getattr(dataset, "describe", None)
    return describe() if callable(describe) else repr(dataset)


def finetune(cfg: FinetuneConfig, resume: str | None = None, *, dataset: Any = None,
             val_dataset: Any = None) -> dict[str, Any]:
    """Fine-tune a depth network; returns paths and the number of labeled samples used.

    ``dataset``: a labeled training set to use as it is instead of opening
    ``cfg.data.path`` (or rendering ``cfg.data.synthetic_images`` synthetic
    scenes), e.g. one the caller keeps cached across runs. Its samples are
    dicts like those of :func:`~grmc_plugin.data.open_dataset`'s datasets (``rgb``, ``depth``,
    ``mask``, ``name``); a ``names`` attribute lets a labeled subset be chosen
    without reading every sample. ``label_fraction`` / ``num_labels`` and a
    resumed run's ``labeled_subset.txt`` select from it as from an opened one.
    ``val_dataset``: likewise, the validation set instead of ``cfg.data.val_data``.
    """

    d = cfg.data
    run_dir = Path(cfg.trainer.run_dir)
    ckpt_path = resolve_resume(resume, run_dir)
    check_launcher(cfg.trainer)
    check_resume_world(ckpt_path, cfg.trainer)
    _check_resume_optimizer(ckpt_path, cfg.model)
    pl.seed_everything(cfg.trainer.seed, workers=True, verbose=False)
    if dataset is None:
        base = open_dataset(d.path, "train", **_synthetic_options(d.path, d.synthetic_images, d.synthetic_size),
                            **d.depth_options())
    else:
        base = dataset
    subset_file = run_dir / "labeled_subset.txt"
    if ckpt_path and subset_file.is_file():
        # A resumed run must train on exactly the samples it started with.
        labeled = subset_from_names(base, read_subset_file(subset_file), source=str(subset_file))
    elif d.label_fraction is not None or d.num_labels is not None:
        labeled = labeled_subset(base, fraction=d.label_fraction, num_labels=d.num_labels, seed=d.subset_seed)
    else:
        labeled = base
    transform = DepthTrainTransform(size=d.input_size, hflip_p=d.hflip_p, channel_swap_p=d.channel_swap_p)
    loader, sampler = resumable_loader(
        TransformedDataset(labeled, transform),
        batch_size=min(d.batch_size, len(labeled)),
        seed=cfg.trainer.seed,
        num_workers=d.num_workers,
        drop_last=False,
    )
    val_loader = _validation_loader(cfg, val_dataset, labeled if labeled is not base else None)
    model = build_checked(DepthModel, cfg.model)
    trainer = build_trainer(cfg.trainer, run_dir, [RunStateCallback(sampler)])
    if trainer.is_global_zero:
        write_run_record(run_dir, cfg.to_dict(), cfg.trainer.seed)
        if labeled is not base:
            labeled.write(subset_file)
    fit_resuming(trainer, model, loader, ckpt_path, run_dir, val_loader=val_loader)
    result = {
        "run_dir": str(run_dir),
        "checkpoint": str(run_dir / "checkpoints" / "last.ckpt"),
        "num_labeled": len(labeled),
        "num_train_available": len(base),
        "dataset": _describe(base),
        "global_step": int(trainer.global_step),
        "arch": model.arch,
        "encoder": cfg.model.get("encoder", "random"),
        "encoder_info": {k: v for k, v in model.encoder_info.items() if k != "metadata"},
    }
    if trainer.is_global_zero:
        atomic_write_json(run_dir / "result.json", result)
    return result


def _check_resume_optimizer(ckpt_path: str | None, model: dict[str, Any]) -> None:
    """Refuse, before the run record is rewritten, a resume whose optimizer would not be the checkpoint's."""

    if ckpt_path:
        problem = optimizer_settings_changed(load_checkpoint(ckpt_path, mmap=True).get("hyper_parameters") or {}, model)
        if problem:
            raise CheckpointError(f"{ckpt_path}: {problem}")


def _validation_loader(cfg: FinetuneConfig, dataset: Any = None, labeled: Any = None) -> DataLoader | None:
    """The validation DataLoader of a run with ``trainer.val_every_n_steps`` (``None`` without).

    ``labeled``: the run's labeled subset (``None``: every training sample is
    labeled). When ``data.val_data`` is the training file's own train split,
    the validation samples are drawn from the rest of it, so the curve never
    scores an image the network trains on.
    """

    d, every = cfg.data, cfg.trainer.val_every_n_steps
    if dataset is None and d.val_data is None:
        if every is not None:
            raise ConfigError("trainer.val_every_n_steps needs data.val_data (e.g. 'synthetic' or a depth file)")
        return None
    if every is None:
        raise ConfigError("data.val_data is set but trainer.val_every_n_steps is not: say how often to validate")
    if dataset is None:
        size = tuple(d.input_size or d.synthetic_size)
        dataset = open_validation_set(d.val_data, split=d.val_split, num_images=d.val_images, size=size,
                                      depth_options=d.depth_options(), exclude=_trained_indices(d, labeled))
    # the eval transform resizes to the training input size, so validation sees what training sees
    return DataLoader(TransformedDataset(dataset, DepthEvalTransform(size=d.input_size)),
                      batch_size=min(16, len(dataset)), shuffle=False, num_workers=0)


def _trained_indices(d: Any, labeled: Any) -> list[int]:
    """The train-split indices the run trains on, when it validates on that same split of the same file."""
    if d.val_data in (None, "synthetic") or d.path is None or d.val_split != "train" \
            or Path(d.val_data).resolve() != Path(d.path).resolve():
        return []
    if labeled is None:
        raise ConfigError(f"data.val_data is the training file's train split ({d.val_data}) and every sample of it "
                          "is labeled, so validation would score the training images: set data.label_fraction / "
                          "data.num_labels, or validate on another set")
    return list(labeled.indices)


def load_depth_model(path: str | os.PathLike, map_location: str = "cpu"):
    """A fine-tuned ``DepthModel`` from its checkpoint (``weights_only=True``: nothing is unpickled)."""

    ckpt = load_checkpoint(path, map_location=map_location)  # safe read + clear error for foreign files
    hp = ckpt.get("hyper_parameters")
    if not isinstance(hp, dict) or "head" not in hp or "state_dict" not in ckpt:
        raise CheckpointError(f"{path}: not a grmc_plugin depth checkpoint (written by `grmc finetune`)")
    model = DepthModel(**hp)
    missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not fit DepthModel({hp.get('head')}, {hp.get('arch')}): "
                              f"{len(missing)} missing, {len(unexpected)} unexpected keys")
    model.eval()
    return model


def check_flag_paths(model: str, out: str | None, data: str | None = None) -> None:
    """``grmc evaluate`` / ``grmc predict``: the files their flags name, checked before anything loads.

    One line naming the flag, where a missing file was reported by its path alone and an ``--out``
    that is a file was a ``FileExistsError`` traceback (from ``mkdir``).
    """
    if not Path(model).exists():
        raise ConfigError(f"--model {model}: no such checkpoint file")
    if data is not None and not Path(data).exists():
        raise ConfigError(f"--data {data}: no such file or directory")
    if out and Path(out).exists() and not Path(out).is_dir():
        raise ConfigError(f"--out {out}: exists and is not a directory")


def evaluate_checkpoint(
    model_path: str | os.PathLike,
    data: str | None,
    *,
    protocol: str = "auto",
    flip_tta: bool = True,
    eigen_crop: bool = True,
    crop: str = "densedepth",
    clip_min: float | None = None,
    mode: str = "per_image",
    device: str = "auto",
    progress: bool = True,
    synthetic_images: int = 200,
    synthetic_size: Sequence[int] = (96, 128),
    limit: int | None = None,
    max_depth: float | None = None,
    depth_scale: float | None = None,
    invalid_value: float | None = None,
) -> dict[str, Any]:
    """Evaluate a fine-tuned checkpoint on a test set (NYU test file, Make3D folder, ``rgb/`` + ``depth/`` folder or synthetic).

    ``max_depth``: score ``gt < max_depth`` m and clip predictions to it (``None``:
    the protocol's, 10 m NYU / 70 m Make3D). ``depth_scale`` / ``invalid_value``:
    how an ``rgb/`` + ``depth/`` folder stores depth (``None``: 1000 = mm, 0).
    """

    if max_depth is not None and (isinstance(max_depth, bool) or not isinstance(max_depth, (int, float))
                                  or not 1e-3 < max_depth < float("inf")):
        raise ConfigError(f"max_depth must be a number of metres above the minimum depth 1e-3, got {max_depth!r}")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ConfigError(f"limit must be a positive number of images, got {limit!r}")
    model = load_depth_model(model_path)
    options = {k: v for k, v in (("depth_scale", depth_scale), ("invalid_value", invalid_value)) if v is not None}
    dataset = open_dataset(data, "test", **_synthetic_options(data, synthetic_images, synthetic_size), **options)
    if protocol == "auto":
        protocol = "make3d" if isinstance(dataset, Make3DDataset) else "nyu"
    if clip_min is not None:  # checked here, not in metrics' scoring loop, where it is a ValueError traceback

        top = max_depth if max_depth is not None else (MAKE3D_MAX_DEPTH if protocol == "make3d" else 10.0)
        if isinstance(clip_min, bool) or not isinstance(clip_min, (int, float)) or not 0 < clip_min < top:
            raise ConfigError(f"clip_min must be a depth in (0, {top:g}) m (below the max depth), got {clip_min!r}")
    if limit is not None:
        dataset = LabeledSubset(dataset, list(range(min(limit, len(dataset)))))
    result = evaluate(model, dataset, protocol=protocol, flip_tta=flip_tta, eigen_crop=eigen_crop, crop=crop,
                      clip_min=clip_min, mode=mode, device=resolve_device(device), progress=progress,
                      max_depth=max_depth)
    result["model"] = str(model_path)
    result["data"] = _describe(dataset)
    result["protocol"] = protocol
    return result


def write_metrics(result: dict[str, Any], out_dir: str | os.PathLike) -> dict[str, Path]:
    """``metrics.json`` (everything), ``metrics.csv`` (one row) and ``per_image.csv``."""

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": atomic_write_json(out / "metrics.json", result)}

    summary = {k: result.get(k) for k in ("model", "data", "protocol", "num_images", "num_scored", *METRIC_NAMES)}
    paths["csv"] = write_csv(out / "metrics.csv", [summary], list(summary))
    per_image = result.get("per_image") or []
    paths["per_image"] = write_csv(out / "per_image.csv", per_image, ["name", "num_pixels", *METRIC_NAMES])
    return paths
