"""The shared base of every pretraining method.

A method is one LightningModule (solo-learn style) whose constructor
arguments are exactly the keys of the ``model:`` section of a YAML config.
The base owns what all methods share: the timm backbone whose weights are
exported, the SGD optimizer and learning-rate schedule of the paper, export
metadata and the checkpoint bookkeeping. Subclasses add their pretext
(heads, losses, extra state) and say how a batch is built (``collate_fn``).
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Annotated, Any, Callable, Literal, Mapping, Sequence

import pytorch_lightning as pl
import torch
from lightly.utils.scheduler import cosine_schedule
from torch import nn

from grmc_plugin._version import __version__
from grmc_plugin.checks import check_size, check_timm_arch
from grmc_plugin.declared import Bound, check_values, declarations
from grmc_plugin.encoders import IMAGENET_PREFIX, build_encoder
from grmc_plugin.errors import CheckpointError, ConfigError
from grmc_plugin.export import export_encoder
from grmc_plugin.transforms import backbone_normalization

__all__ = ["PretrainMethod", "method_arguments"]


def _input_size(value: int | Sequence[int]) -> tuple[int, int]:
    return check_size(value, "input_size", minimum=16, allow_int=True)


def method_arguments(cls: type) -> dict[str, Any]:
    """Constructor arguments (name -> default) of a method class and its bases."""
    out: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not issubclass(klass, PretrainMethod):
            continue
        for name, p in inspect.signature(klass.__init__).parameters.items():
            if name in ("self",) or p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
                continue
            out[name] = p.default
    return out


class PretrainMethod(pl.LightningModule):
    """Base class: a timm backbone (``num_classes=0``) trained by a pretext.

    Args:
        arch: any timm model name; the backbone is ``timm.create_model(arch, num_classes=0)``
            (built by :meth:`build_backbone`).
        input_size: training crop (H, W).
        batch_size: images per device and step.
        lr, momentum, weight_decay: SGD (paper: 0.015, 0.9, 1e-4).
        lr_schedule: ``"cosine"`` (per step, to 0) or ``"step"`` (x ``lr_step_gamma``
            every ``lr_step_epochs`` epochs, as the reference code did) or ``"constant"``.
        channels_last: run the backbone in channels-last memory format (faster on GPUs).
        backbone_weights: optional local timm weights file to start from (never downloaded).
        input_standardize: normalize the RGB input with the backbone's mean / std (default);
            ``False`` feeds RGB in [0, 1] as the paper does (both query and key in [0, 1]).
            Exports record it, and ``DepthModel`` follows it when fine-tuning the export.
    """

    method_name: str = "base"

    def __init__(
        self,
        arch: str = "resnet50",
        input_size: int | Sequence[int] = (480, 640),
        batch_size: Annotated[int, Bound(ge=1)] = 64,
        lr: Annotated[float, Bound(ge=0)] = 0.015,
        momentum: Annotated[float, Bound(ge=0, lt=1)] = 0.9,
        weight_decay: Annotated[float, Bound(ge=0)] = 1e-4,
        lr_schedule: Literal["cosine", "step", "constant"] = "cosine",
        lr_step_epochs: Annotated[int, Bound(ge=1)] = 30,
        lr_step_gamma: Annotated[float, Bound(gt=0, le=1)] = 0.1,
        channels_last: bool = False,
        backbone_weights: str | None = None,
        input_standardize: bool = True,
    ) -> None:
        super().__init__()
        # Called here, in the base, so Lightning collects the arguments of
        # every __init__ in the subclass chain, defaults included.
        self.save_hyperparameters()
        self.check_arguments(dict(self.hparams))
        self.arch = arch
        self.input_size = _input_size(input_size)
        self.batch_size = batch_size
        self.backbone = self.build_backbone(arch, backbone_weights)
        if channels_last:
            self.backbone = self.backbone.to(memory_format=torch.channels_last)
        # Some timm models (MobileNetV3, ...) pool into a wider pre-logits
        # layer than num_features; head_hidden_size is what forward() returns.
        self.feature_dim = int(getattr(self.backbone, "head_hidden_size", None) or self.backbone.num_features)
        # every pretraining transform normalizes the RGB input with the backbone's own
        # statistics, the ones the depth network uses when it fine-tunes this encoder
        self.input_mean, self.input_std = backbone_normalization(self.backbone)
        if not input_standardize:  # the paper's protocol: RGB in [0, 1], like the gradient field
            self.input_mean, self.input_std = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)

    @classmethod
    def check_arguments(cls, args: Mapping[str, Any]) -> None:
        """A one-line :class:`ConfigError` for the first bad constructor argument, before anything is built.

        ``args`` holds every argument of the constructor chain, defaults
        included (:func:`method_arguments`). The constructor calls it, and so
        do ``grmc benchmark`` and ``grmc demo`` for the settings they will
        pretrain each method with. Types, bounds, choices and multiples are
        declared in the constructors' annotations (:mod:`grmc_plugin.declared`)
        and checked here for the whole chain; a subclass overrides this only
        for rules that tie arguments together (``super().check_arguments(args)`` first).

            >>> PretrainMethod.check_arguments({**method_arguments(PretrainMethod), "lr_step_gamma": 2})
            Traceback (most recent call last):
            ...
            grmc_plugin.errors.ConfigError: lr_step_gamma must be a number in (0, 1], got 2
        """
        check_values(args, declarations(cls))
        check_timm_arch("arch", args["arch"])

    # ----------------------------------------------------------------- building
    @staticmethod
    def build_backbone(arch: str, weights: str | None = None) -> nn.Module:
        """The headless backbone: timm's init (``"random"``), or a local timm file (``"imagenet:<weights>"``).

        Built by :func:`grmc_plugin.encoders.build_encoder`; a file that does
        not fill it is an ``EncoderLoadError``, never a silent partial start.

            >>> PretrainMethod.build_backbone("resnet18").num_classes
            0
        """

        if not weights:
            return build_encoder("random", arch).encoder
        path = Path(weights)
        if not path.is_file():
            raise ConfigError(f"backbone_weights: {path} does not exist")
        return build_encoder(f"{IMAGENET_PREFIX}{path}", arch).encoder

    @property
    def query_encoder(self) -> nn.Module:
        """The encoder that is exported and initializes the depth network."""
        return self.backbone

    #: False for initializations that need no training (``random``, ``imagenet``):
    #: ``grmc pretrain`` then exports the encoder without running the Trainer.
    requires_training: bool = True

    def collate_fn(self) -> Callable[[list[Any]], Any]:
        """The DataLoader collate function that builds this method's batches from raw images."""
        raise NotImplementedError

    def prepare_dataset(self, dataset: Any, seed: int = 0) -> Any:
        """Adapt the unlabeled dataset before the DataLoader is built (identity by default).

        A method that needs more than the image (e.g. Exemplar's surrogate
        class index) wraps or subsamples the dataset here.
        """
        return dataset

    # ---------------------------------------------------------------- optimizer
    def configure_optimizers(self):
        hp = self.hparams
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer = torch.optim.SGD(params, lr=hp.lr, momentum=hp.momentum, weight_decay=hp.weight_decay)
        if hp.lr_schedule == "constant":
            return optimizer
        if hp.lr_schedule == "step":
            scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=hp.lr_step_epochs, gamma=hp.lr_step_gamma)
            return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}
        total = max(1, int(self.trainer.estimated_stepping_batches))
        # lightly's schedule reaches its end value at step max_steps - 1; one
        # extra step keeps the last real update (and a 1-step run) at lr > 0.
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: cosine_schedule(min(step, total), total + 1, 1.0, 0.0)
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def total_steps(self) -> int:
        trainer = getattr(self, "_trainer", None)
        if trainer is None:
            return 1
        return max(1, int(trainer.estimated_stepping_batches))

    def log_lr(self) -> None:
        if self._trainer is not None and self.trainer.optimizers:
            self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"], prog_bar=False)

    # ---------------------------------------------------------------- metadata
    def export_metadata(self) -> dict[str, Any]:
        hp = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dict(self.hparams).items()}
        meta: dict[str, Any] = {
            "plugin_version": __version__,
            "method": self.method_name,
            "architecture": self.arch,
            "input_size": list(self.input_size),
            "input_standardize": bool(self.hparams.get("input_standardize", True)),
            "hparams": hp,
        }
        trainer = getattr(self, "_trainer", None)
        if trainer is not None:
            meta["global_step"] = int(trainer.global_step)
            meta["epochs"] = int(trainer.current_epoch)
        return meta

    def export(self, path: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
        """Export the query encoder (see :mod:`grmc_plugin.export`)."""

        meta = self.export_metadata()
        meta.update(dict(metadata or {}))
        return export_encoder(self.query_encoder, path, arch=self.arch, metadata=meta)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["grmc"] = {"method": self.method_name, "plugin_version": __version__, "arch": self.arch}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Lightning calls this before loading the weights: a checkpoint of
        # another method or backbone gets one clear sentence, not a key dump.
        info = checkpoint.get("grmc") or {}
        if info.get("method") and info["method"] != self.method_name:
            raise CheckpointError(f"checkpoint is for method {info['method']!r}, this run is {self.method_name!r}")
        if info.get("arch") and info["arch"] != self.arch:
            raise CheckpointError(f"checkpoint is for architecture {info['arch']!r}, this run uses {self.arch!r}")
