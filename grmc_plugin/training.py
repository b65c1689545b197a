"""Running a pretraining method with Lightning: data, Trainer, run directory, export.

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
import platform
import sys
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
import yaml
from lightning_fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning_fabric.utilities.exceptions import MisconfigurationException
from torch.utils.data import DataLoader, Dataset

from grmc_plugin.config import PretrainConfig, ProbeConfig, TrainerConfig
from grmc_plugin.errors import CheckpointError, ConfigError, DataFormatError, GrmcError
from grmc_plugin.io import atomic_write, atomic_write_bytes, atomic_write_json
from grmc_plugin.runtime import accelerator_for, cpu_record

__all__ = ["AtomicCheckpointIO", "open_unlabeled", "build_trainer", "build_strategy", "check_launcher", "check_resume_world",
           "build_probe", "pretrain", "load_checkpoint", "accelerator_for"]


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


def open_unlabeled(
    path: str | None,
    *,
    on_bad_image: str = "skip",
    synthetic_images: int = 2000,
    size=(96, 128),
    bad_file_log: str | os.PathLike | None = None,
) -> Dataset:
    """The unlabeled source: an image folder, an NYU Depth v2 file (RGB only), or synthetic scenes.

    :func:`grmc_plugin.data.open_dataset` with ``labeled=False``.
    """
    from grmc_plugin.data import open_dataset

    if path is None:
        return open_dataset(None, labeled=False, num_images=synthetic_images, size=tuple(size))
    return open_dataset(path, labeled=False, on_bad_image=on_bad_image, bad_file_log=bad_file_log)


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
        import random

        import numpy as np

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
        import random

        import numpy as np

        torch.set_rng_state(self._rng["torch_rng"])
        name, keys, *rest = self._rng["numpy_rng"]
        np.random.set_state((name, keys.numpy().astype("uint32"), *rest))
        state = self._rng["python_rng"]
        random.setstate((state[0], tuple(state[1]), state[2]))
        if "cuda_rng" in self._rng and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(self._rng["cuda_rng"])
        self._rng = None


def resumable_loader(dataset: Dataset, *, batch_size: int, seed: int, num_workers: int, collate_fn: Any = None,
                     drop_last: bool) -> tuple[DataLoader, Any]:
    """A DataLoader whose order and augmentations depend only on (seed, epoch, position)."""
    from torch.utils.data import default_collate

    from grmc_plugin.data.sampling import ResumableSampler, SeededCollate, SeededDataset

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
    from pytorch_lightning.callbacks import ModelCheckpoint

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
        from functools import partial

        from pytorch_lightning.strategies import FSDPStrategy
        from torch.distributed.fsdp.wrap import size_based_auto_wrap_policy

        # Without a wrap policy the whole model is one unit, gathered in full for every
        # forward pass: nothing would be saved. Units of >= 1 M parameters (a few per
        # encoder stage and decoder level) are gathered one at a time.
        return FSDPStrategy(auto_wrap_policy=partial(size_based_auto_wrap_policy, min_num_params=1_000_000))
    if t.strategy == "ddp" or t.world_size > 1:
        from pytorch_lightning.strategies import DDPStrategy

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
    from lightning_fabric.plugins.environments import SLURMEnvironment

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
            f"--num-nodes {t.num_nodes}: start the run on every node with torchrun or srun (README, Scale), or set "
            "NODE_RANK, MASTER_ADDR and MASTER_PORT on each node; without them every machine would wait for the others"
        )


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


def build_loggers(names: str | list[str], run_dir: Path) -> list[Any] | bool:
    """Lightning loggers for ``trainer.logger``, all writing under ``run_dir``.

    Each logger keeps a new version per (re)start where it has versions, so a
    resumed run never overwrites earlier logs. A logger whose package is not
    installed is a one-line error saying what to install.
    """
    import importlib.util

    from pytorch_lightning import loggers

    from grmc_plugin.config import LOGGERS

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
    atomic_write_json(run_dir / "environment.json", environment(seed))


def environment(seed: int) -> dict[str, Any]:
    """Versions, platform, seed and command line, for a run directory's environment.json."""
    import cv2
    import lightly
    import numpy
    import timm

    from grmc_plugin._version import __version__

    return {
        "grmc_plugin": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "timm": timm.__version__,
        "lightly": lightly.__version__,
        "pytorch_lightning": pl.__version__,
        "opencv": cv2.__version__,
        "numpy": numpy.__version__,
        "platform": platform.platform(),
        **cpu_record(),  # the kernels torch picked (AVX2, AVX512, ...) move a CPU run's last digits
        "cuda": torch.version.cuda if torch.cuda.is_available() else None,
        "seed": seed,
        "argv": sys.argv,
    }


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


def build_probe(p: ProbeConfig, method: Any) -> pl.Callback:
    """The ``DepthProbe`` a ``probe:`` config section asks for, normalizing as ``method`` does."""
    from grmc_plugin.data.depth_datasets import open_validation_set
    from grmc_plugin.probe import DepthProbe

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
    :func:`open_unlabeled` returns (sample dicts with ``rgb``), PIL images, or
    lightly's ``(image, target, filename)`` triples.
    """
    from grmc_plugin.registry import get_method

    run_dir = Path(cfg.trainer.run_dir)
    ckpt_path = resolve_resume(resume, run_dir)
    check_launcher(cfg.trainer)
    check_resume_world(ckpt_path, cfg.trainer)
    pl.seed_everything(cfg.trainer.seed, workers=True, verbose=False)
    method = build_checked(get_method(cfg.method), cfg.model)
    run_dir.mkdir(parents=True, exist_ok=True)
    bad_log = run_dir / "skipped_images.tsv"
    if dataset is None:
        dataset = open_unlabeled(
            cfg.data.path,
            on_bad_image=cfg.data.on_bad_image,
            synthetic_images=cfg.data.synthetic_images,
            size=method.input_size,
            bad_file_log=bad_log,
        )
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
    from grmc_plugin.registry import get_method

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
