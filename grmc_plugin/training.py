"""Running a pretraining method with Lightning: data, model, probe, export (``grmc pretrain``).

The Trainer comes from :mod:`grmc_plugin.trainer`, checkpoints and run records
from :mod:`grmc_plugin.checkpoints`.

``pretrain(config)`` is what ``grmc pretrain`` calls. The run directory holds::

    config.yaml            the resolved config (every default written out)
    environment.json       versions, CPU and the kernels torch picked, seed, command line
    checkpoints/last.ckpt  Lightning checkpoint (atomic writes; --resume reads it)
    encoder.safetensors    exported query encoder (+ encoder.json metadata)
    encoder/               the same in timm's local-dir layout
    logs/version_N/        Lightning CSV logs, one folder per (re)start
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytorch_lightning as pl

from grmc_plugin.checkpoints import (
    RunStateCallback,
    check_resume_world,
    fit_resuming,
    load_checkpoint,
    resolve_resume,
    write_run_record,
)
from grmc_plugin.config import PretrainConfig, ProbeConfig
from grmc_plugin.data import open_dataset
from grmc_plugin.data.depth_datasets import open_validation_set
from grmc_plugin.errors import CheckpointError, ConfigError, DataFormatError, GrmcError
from grmc_plugin.io import atomic_write_json
from grmc_plugin.probe import DepthProbe
from grmc_plugin.registry import get_method
from grmc_plugin.trainer import build_trainer, check_launcher, resumable_loader

__all__ = ["build_checked", "build_probe", "pretrain", "method_from_checkpoint"]


def build_checked(cls: Any, kwargs: dict[str, Any]) -> Any:
    """``cls(**kwargs)`` for a config's ``model`` section: a bad value is one line, never a traceback.

    Our constructors raise :class:`ConfigError` naming the key; a ``ValueError``
    or ``TypeError`` from a library they call (timm, lightly, torchvision) is
    turned into one line naming the section.
    """
    try:
        return cls(**kwargs)
    except GrmcError:
        raise
    except (ValueError, TypeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ConfigError(f"model ({cls.__name__}): {first}") from None


def build_probe(p: ProbeConfig, method: Any) -> pl.Callback:
    """The ``DepthProbe`` a ``probe:`` config section asks for, normalizing as ``method`` does."""

    size = tuple(p.input_size or method.input_size)
    dataset = open_validation_set(p.data, split=p.split, num_images=p.num_train + p.num_val, size=size,
                                  depth_options=p.depth_options())
    return DepthProbe(dataset, every_n_steps=p.every_n_steps, num_train=p.num_train, num_val=p.num_val,
                      input_size=size, mean=method.input_mean, std=method.input_std)


def pretrain(cfg: PretrainConfig, resume: str | None = None, *, dataset: Any = None) -> dict[str, Any]:
    """Pretrain ``cfg.method`` and export its query encoder. Returns paths and final metrics.

    ``dataset``: unlabeled images to use as they are instead of opening
    ``cfg.data.path`` (or rendering the synthetic scenes): any map-style
    dataset whose items the method's collate takes, i.e. what
    :func:`~grmc_plugin.data.open_dataset` returns (sample dicts with ``rgb``), PIL images, or
    lightly's ``(image, target, filename)`` triples.
    """

    run_dir = Path(cfg.trainer.run_dir)
    ckpt_path = resolve_resume(resume, run_dir)
    check_launcher(cfg.trainer)
    check_resume_world(ckpt_path, cfg.trainer)
    pl.seed_everything(cfg.trainer.seed, workers=True, verbose=False)
    method = build_checked(get_method(cfg.method), cfg.model)
    run_dir.mkdir(parents=True, exist_ok=True)
    bad_log = run_dir / "skipped_images.tsv"
    if dataset is None:
        d = cfg.data
        options = ({"num_images": d.synthetic_images, "size": method.input_size} if d.path is None else
                   {"on_bad_image": d.on_bad_image, "bad_file_log": bad_log})
        dataset = open_dataset(d.path, labeled=False, **options)
    dataset = method.prepare_dataset(dataset, seed=cfg.trainer.seed)
    world = cfg.trainer.world_size
    if len(dataset) < method.batch_size * world:
        raise DataFormatError(
            f"{getattr(dataset, 'describe', lambda: repr(dataset))()}: {len(dataset)} images, but one step needs "
            f"batch_size x devices x num_nodes = {method.batch_size * world}"
        )
    loader, sampler = resumable_loader(
        dataset,
        batch_size=method.batch_size,
        seed=cfg.trainer.seed,
        num_workers=cfg.data.num_workers,
        collate_fn=method.collate_fn(),
        drop_last=True,  # every step enqueues a full batch, so the queue stays aligned
    )
    callbacks: list[pl.Callback] = [RunStateCallback(sampler)]
    if cfg.probe.data is not None and method.requires_training:
        callbacks.append(build_probe(cfg.probe, method))
    trainer = build_trainer(cfg.trainer, run_dir, callbacks)
    if trainer.is_global_zero:
        write_run_record(run_dir, cfg.to_dict(), cfg.trainer.seed)
    if method.requires_training:
        fit_resuming(trainer, method, loader, ckpt_path, run_dir)
    result: dict[str, Any] = {"run_dir": str(run_dir), "global_step": int(trainer.global_step)}
    if trainer.is_global_zero:
        describe = getattr(dataset, "describe", None)
        meta = {
            "dataset": describe() if callable(describe) else repr(dataset),
            "seed": cfg.trainer.seed,
            "global_step": int(trainer.global_step),
            "epochs_completed": int(trainer.current_epoch),
        }
        result["encoder"] = str(method.export(run_dir / "encoder.safetensors", meta))
        result["encoder_dir"] = str(method.export(run_dir / "encoder", meta))
        if method.requires_training:
            result["last_checkpoint"] = str(run_dir / "checkpoints" / "last.ckpt")
        result["metrics"] = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
        skipped = sorted({line.split("\t", 1)[0] for line in bad_log.read_text().splitlines()}) if bad_log.is_file() else []
        result["skipped_images"] = skipped
        atomic_write_json(run_dir / "result.json", result)
    return result


def method_from_checkpoint(path: str | os.PathLike):
    """Rebuild a pretraining method (weights, queue) from a Lightning checkpoint, safely."""

    ckpt = load_checkpoint(path)
    info = ckpt.get("grmc")
    if not info or "method" not in info:
        raise CheckpointError(f"{path}: not a grmc_plugin pretraining checkpoint (no 'grmc' section)")
    cls = get_method(info["method"])
    hparams = dict(ckpt.get("hyper_parameters") or {})
    model = cls(**hparams)
    missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not fit {info['method']} / {hparams.get('arch')}: "
                              f"{len(missing)} missing, {len(unexpected)} unexpected keys")
    model.on_load_checkpoint(ckpt)
    return model
