"""The Lightning Trainer that pretraining and fine-tuning share: strategy, loggers, callbacks, data order.

:func:`build_trainer` gives checkpoints every N steps through
:class:`~grmc_plugin.checkpoints.AtomicCheckpointIO`, stops before a
non-finite loss reaches the weights (:class:`FiniteLossGuard`), and picks DDP
or FSDP (:func:`build_strategy`); :func:`check_launcher` compares what
torchrun / srun started with the config; :func:`resumable_loader` gives a data
order that depends only on (seed, epoch, position).
"""

from __future__ import annotations

import importlib.util
import os
from functools import partial
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
from lightning_fabric.plugins.environments import SLURMEnvironment
from lightning_fabric.utilities.exceptions import MisconfigurationException
from pytorch_lightning import loggers
from pytorch_lightning.callbacks import ModelCheckpoint
from pytorch_lightning.strategies import DDPStrategy
from torch.utils.data import DataLoader, Dataset, default_collate

from grmc_plugin.checkpoints import AtomicCheckpointIO
from grmc_plugin.config import LOGGERS, TrainerConfig
from grmc_plugin.data.sampling import ResumableSampler, SeededCollate, SeededDataset
from grmc_plugin.errors import ConfigError, GrmcError
from grmc_plugin.runtime import accelerator_for

__all__ = ["NonFiniteLossError", "FiniteLossGuard", "resumable_loader", "build_trainer", "build_strategy",
           "check_launcher", "build_loggers"]


class NonFiniteLossError(GrmcError):
    """Training produced a NaN or infinite loss."""


class FiniteLossGuard(pl.Callback):
    """Stop before a non-finite loss can reach the weights, keeping the last good checkpoint."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir

    def on_before_backward(self, trainer: pl.Trainer, pl_module: pl.LightningModule, loss: torch.Tensor) -> None:
        bad = not bool(torch.isfinite(loss.detach()).all())
        # Under DDP every rank must stop together, or the others hang in all-reduce.
        bad = trainer.strategy.reduce_boolean_decision(bad, all=False)
        if bad:
            last = self.run_dir / "checkpoints" / "last.ckpt"
            kept = f"the last good checkpoint is {last}" if last.is_file() else "no checkpoint was written yet"
            raise NonFiniteLossError(
                f"non-finite loss ({float(loss.detach().float().mean())}) at step {trainer.global_step}; training "
                f"stopped before the update, {kept}. Try a lower learning rate or --precision 32-true, then --resume"
            )


def resumable_loader(dataset: Dataset, *, batch_size: int, seed: int, num_workers: int, collate_fn: Any = None,
                     drop_last: bool) -> tuple[DataLoader, Any]:
    """A DataLoader whose order and augmentations depend only on (seed, epoch, position)."""

    sampler = ResumableSampler(len(dataset), seed=seed, batch_size=batch_size)
    loader = DataLoader(
        SeededDataset(dataset),
        batch_size=batch_size,
        sampler=sampler,
        drop_last=drop_last,
        num_workers=num_workers,
        collate_fn=SeededCollate(collate_fn or default_collate),
        persistent_workers=num_workers > 0,
        pin_memory=torch.cuda.is_available(),
    )
    return loader, sampler


def build_trainer(t: TrainerConfig, run_dir: Path, extra_callbacks: list[pl.Callback] | None = None) -> pl.Trainer:
    """The Lightning Trainer shared by pretraining and fine-tuning runs."""

    checkpoint = ModelCheckpoint(
        dirpath=run_dir / "checkpoints",
        save_last=True,
        save_top_k=0,
        every_n_train_steps=t.checkpoint_every_n_steps,
        save_on_train_epoch_end=True,
    )
    kwargs: dict[str, Any] = dict(
        default_root_dir=run_dir,
        accelerator=accelerator_for(t.device),
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy=build_strategy(t),
        precision=t.precision,
        max_epochs=t.max_epochs,
        max_steps=t.max_steps,
        min_steps=t.min_steps,
        log_every_n_steps=t.log_every_n_steps,
        enable_progress_bar=t.progress_bar,
        enable_model_summary=False,
        deterministic=t.deterministic,
        # validation (fine-tuning curves) every N optimizer steps across epochs;
        # a few labels make an epoch one or two steps long
        val_check_interval=t.val_every_n_steps,
        check_val_every_n_epoch=None if t.val_every_n_steps else 1,
        num_sanity_val_steps=0,
        callbacks=[checkpoint, FiniteLossGuard(run_dir), *(extra_callbacks or [])],
        # Our ResumableSampler shards across ranks itself (and must stay resumable).
        use_distributed_sampler=False,
        logger=build_loggers(t.logger, run_dir),
        plugins=[AtomicCheckpointIO()],
    )
    try:
        return pl.Trainer(**kwargs)
    except (ValueError, MisconfigurationException) as exc:
        # Lightning checks devices x num_nodes against what torchrun / SLURM started;
        # its message is clear, the traceback around it is not.
        raise ConfigError(f"trainer: {str(exc).strip().splitlines()[0]}") from None


def build_strategy(t: TrainerConfig) -> Any:
    """The Lightning strategy for ``trainer.strategy``: DDP over all processes of all nodes, or FSDP.

    ``auto`` is a single process when ``devices x num_nodes`` is 1 and DDP
    otherwise. Our sampler shards the data itself (and stays resumable), so
    Lightning's distributed sampler is off either way.
    """
    if t.strategy == "fsdp":
        # FSDP only for strategy fsdp: torch.distributed.fsdp is slow to import
        from pytorch_lightning.strategies import FSDPStrategy
        from torch.distributed.fsdp.wrap import size_based_auto_wrap_policy

        # Without a wrap policy the whole model is one unit, gathered in full for every
        # forward pass: nothing would be saved. Units of >= 1 M parameters (a few per
        # encoder stage and decoder level) are gathered one at a time.
        return FSDPStrategy(auto_wrap_policy=partial(size_based_auto_wrap_policy, min_num_params=1_000_000))
    if t.strategy == "ddp" or t.world_size > 1:
        return DDPStrategy(find_unused_parameters=False)
    return "auto"


def check_launcher(t: TrainerConfig) -> None:
    """A launcher (torchrun, srun) that started other process counts than the config asks for is one line.

    Lightning finds some mismatches itself, but only once training starts
    (a traceback after the data is indexed), and some not at all: ``srun``
    with 4 tasks per node and ``--devices 1`` gives 4 independent runs writing
    one run directory. ``--num-nodes`` > 1 without any launcher would wait in
    the rendezvous forever.
    """

    world = t.world_size
    wanted = f"--num-nodes {t.num_nodes} x --devices {t.devices}"
    env = os.environ
    if "TORCHELASTIC_RUN_ID" in env or "GROUP_RANK" in env:
        per_node, total = env.get("LOCAL_WORLD_SIZE"), env.get("WORLD_SIZE")
        if (total is not None and int(total) != world) or (per_node is not None and int(per_node) != t.devices):
            raise ConfigError(
                f"torchrun started {total} processes in all ({per_node} per node), but {wanted} = {world}: give "
                "--nnodes / --nproc-per-node and --num-nodes / --devices the same numbers"
            )
    elif SLURMEnvironment.detect():
        per_node, nodes = env.get("SLURM_NTASKS_PER_NODE"), env.get("SLURM_NNODES")
        total = env.get("SLURM_NTASKS")
        if (per_node is not None and per_node.isdigit() and int(per_node) != t.devices) or \
                (nodes is not None and int(nodes) != t.num_nodes) or (total is not None and int(total) != world):
            raise ConfigError(
                f"srun started {total} tasks on {nodes} node(s) ({per_node} per node), but {wanted} = {world}: give "
                "--nodes / --ntasks-per-node and --num-nodes / --devices the same numbers"
            )
    elif t.num_nodes > 1 and "NODE_RANK" not in env:
        raise ConfigError(
            f"--num-nodes {t.num_nodes}: start the run on every node with torchrun or srun (docs/scale.md), or set "
            "NODE_RANK, MASTER_ADDR and MASTER_PORT on each node; without them every machine would wait for the others"
        )


def build_loggers(names: str | list[str], run_dir: Path) -> list[Any] | bool:
    """Lightning loggers for ``trainer.logger``, all writing under ``run_dir``.

    Each logger keeps a new version per (re)start where it has versions, so a
    resumed run never overwrites earlier logs. A logger whose package is not
    installed is a one-line error saying what to install.
    """

    names = [names] if isinstance(names, str) else list(names)
    if names == ["none"]:
        return False
    out = []
    for name in names:
        cls_name, package = LOGGERS[name]
        if package is not None and importlib.util.find_spec(package) is None and \
                not (name == "tensorboard" and importlib.util.find_spec("tensorboardX") is not None):
            raise ConfigError(f"trainer.logger {name!r} needs the {package} package: pip install {package}")
        cls = getattr(loggers, cls_name)
        if name == "mlflow":
            out.append(cls(experiment_name=run_dir.name, tracking_uri=(run_dir / "mlruns").resolve().as_uri()))
        elif name == "wandb":
            out.append(cls(save_dir=str(run_dir), name=run_dir.name))
        else:
            out.append(cls(save_dir=run_dir, name="logs"))
    return out
