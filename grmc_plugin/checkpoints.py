"""Checkpoints and run records: what lets a run be killed, resumed and audited.

- :class:`AtomicCheckpointIO` / :func:`load_checkpoint`: checkpoints written
  atomically and read with ``weights_only=True``, errors naming the file;
- :class:`RunStateCallback`, :func:`resolve_resume`, :func:`check_resume_world`,
  :func:`fit_resuming`: a resumed run continues with the batches, crops and
  shuffles of an uninterrupted one, and ``last.ckpt`` is the final state;
- :func:`write_run_record`: ``config.yaml`` and ``environment.json``
  (:func:`grmc_plugin.runtime.run_environment`), keeping a resumed run's old ones.
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch
import yaml
from lightning_fabric.plugins.io.torch_io import TorchCheckpointIO
from torch.utils.data import DataLoader

from grmc_plugin.config import TrainerConfig
from grmc_plugin.errors import CheckpointError
from grmc_plugin.io import atomic_write, atomic_write_bytes, atomic_write_json
from grmc_plugin.runtime import run_environment

__all__ = ["AtomicCheckpointIO", "load_checkpoint", "RunStateCallback", "check_resume_world", "resolve_resume",
           "fit_resuming", "write_run_record"]


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoint IO that never leaves a half-written file and never unpickles objects.

    Saving goes through a temporary file, fsync and rename, so a kill during
    a save keeps the previous checkpoint. Loading uses ``weights_only=True``.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        atomic_write(Path(path), lambda p: torch.save(checkpoint, p))

    def load_checkpoint(self, path: Any, map_location: Any | None = None, weights_only: bool | None = None) -> dict[str, Any]:
        return load_checkpoint(path, map_location=map_location or "cpu")


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu", *, mmap: bool = False) -> dict[str, Any]:
    """Read a Lightning checkpoint safely (``weights_only=True``) with errors that name the file.

    ``mmap=True`` maps the tensors instead of reading them: for a look at the metadata.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError ...
        raise CheckpointError(
            f"{path}: not a loadable grmc_plugin checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0][:200]}); "
            "only tensors and plain values are accepted (weights_only=True)"
        ) from None


class RunStateCallback(pl.Callback):
    """Checkpoint what Lightning does not: RNG states and the position in the epoch's data order.

    With it, a killed and resumed run continues with the same batches, crops
    and shuffles as an uninterrupted one, so both end with identical weights.
    """

    def __init__(self, sampler: Any) -> None:
        self.sampler = sampler
        self._trainer: pl.Trainer | None = None
        self._rng: dict[str, Any] | None = None

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self._trainer = trainer

    def state_dict(self) -> dict[str, Any]:
        trainer = self._trainer
        np_state = np.random.get_state()
        state: dict[str, Any] = {
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": (np_state[0], torch.from_numpy(np_state[1].astype("int64")), *[int(x) if not isinstance(x, float) else x for x in np_state[2:]]),
            "python_rng": random.getstate(),
        }
        if torch.cuda.is_available():
            state["cuda_rng"] = torch.cuda.get_rng_state_all()
        if trainer is not None:
            state["epoch"] = int(trainer.current_epoch)
            state["batches_in_epoch"] = int(trainer.fit_loop.epoch_loop.batch_progress.current.processed)
            state["world_size"] = int(trainer.world_size)
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if "epoch" in state_dict and self.sampler is not None:
            self.sampler.resume(state_dict["epoch"], state_dict["batches_in_epoch"])
        self._rng = state_dict

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self._rng is None:
            return

        torch.set_rng_state(self._rng["torch_rng"])
        name, keys, *rest = self._rng["numpy_rng"]
        np.random.set_state((name, keys.numpy().astype("uint32"), *rest))
        state = self._rng["python_rng"]
        random.setstate((state[0], tuple(state[1]), state[2]))
        if "cuda_rng" in self._rng and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(self._rng["cuda_rng"])
        self._rng = None


def check_resume_world(ckpt_path: str | None, t: TrainerConfig) -> None:
    """Refuse, before anything is written, to resume a checkpoint with another number of processes.

    Each rank's place in the epoch and the queue's layout depend on the
    number of processes, so the run could not continue where it stopped.
    Checkpoints written before the world size was recorded are not checked.
    """
    if not ckpt_path:
        return
    state = load_checkpoint(ckpt_path, mmap=True).get("callbacks", {}).get(RunStateCallback.__qualname__, {})
    saved, world = state.get("world_size"), t.world_size
    if saved is not None and saved != world:
        raise CheckpointError(
            f"{ckpt_path}: written by a run on {saved} processes (num_nodes x devices), this run has {world}: resume "
            "it with the same --num-nodes and --devices, or start a new run from its exported encoder"
        )


def resolve_resume(resume: str | None, run_dir: Path) -> str | None:
    if not resume:
        return None
    if resume in ("auto", "last"):
        last = run_dir / "checkpoints" / "last.ckpt"
        if not last.is_file():
            raise CheckpointError(f"--resume: no checkpoint to resume in {run_dir} (looked for {last})")
        return str(last)
    if not Path(resume).is_file():
        raise CheckpointError(f"--resume: {resume} does not exist")
    return resume


def fit_resuming(trainer: pl.Trainer, model: pl.LightningModule, loader: DataLoader, ckpt_path: str | None,
                 run_dir: Path, val_loader: DataLoader | None = None) -> None:
    """``trainer.fit``, then make ``last.ckpt`` the final state.

    A checkpoint the model refuses is reported with its path. ModelCheckpoint
    does not save again at the end when ``max_steps`` is not a multiple of
    ``checkpoint_every_n_steps``, which would leave ``last.ckpt`` (what
    ``grmc evaluate`` and ``--resume`` read) behind the finished model.
    """
    try:
        trainer.fit(model, train_dataloaders=loader, val_dataloaders=val_loader, ckpt_path=ckpt_path)
    except CheckpointError as exc:
        if ckpt_path and ckpt_path not in str(exc):
            raise CheckpointError(f"{ckpt_path}: {exc}") from None
        raise
    last = run_dir / "checkpoints" / "last.ckpt"
    # Rank 0 decides and tells the others: save_checkpoint is collective, and on a
    # shared filesystem another node may still see an older last.ckpt.
    behind = trainer.is_global_zero and not trainer.interrupted and \
        (not last.is_file() or load_checkpoint(last, mmap=True).get("global_step") != trainer.global_step)
    if trainer.strategy.broadcast(behind, src=0):
        trainer.save_checkpoint(last)


def write_run_record(run_dir: Path, config: dict[str, Any], seed: int) -> None:
    """Write ``config.yaml`` and ``environment.json``, keeping the ones a resumed run had.

    A resume may change flags, versions or the machine: the earlier files
    become ``config.resume-N.yaml`` / ``environment.resume-N.json`` (N = 1 for
    the first resume), so nothing a run wrote is lost.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    n = 1
    while (run_dir / f"config.resume-{n}.yaml").exists() or (run_dir / f"environment.resume-{n}.json").exists():
        n += 1
    for name, suffix in (("config", ".yaml"), ("environment", ".json")):
        if (run_dir / f"{name}{suffix}").exists():
            os.replace(run_dir / f"{name}{suffix}", run_dir / f"{name}.resume-{n}{suffix}")
    atomic_write_bytes(run_dir / "config.yaml", yaml.safe_dump(config, sort_keys=False).encode())
    atomic_write_json(run_dir / "environment.json", run_environment(seed))
