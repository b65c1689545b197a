"""``random`` and ``imagenet``: initializations exported as built, without training.

``random`` is He et al. 2015's Kaiming-normal (fan_out, ReLU) init; ``imagenet``
is timm's supervised ImageNet weights from a local file (never downloaded).
Both still have a collate (:class:`RGBCollate`) so ``grmc pretrain`` can build
its loader, and both name the depth fine-tuner's ``encoder`` spec that builds
them directly (:meth:`~grmc_plugin.methods.base.PretrainMethod.depth_encoder`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn
from torchvision.transforms import v2 as T

from grmc_plugin.encoders import IMAGENET_PREFIX, build_encoder, he_init_
from grmc_plugin.errors import ConfigError
from grmc_plugin.io import file_sha256
from grmc_plugin.methods.base import PretrainMethod
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import IMAGENET_MEAN, IMAGENET_STD, first_image, size2, to_normalized_tensor, to_pil_rgb

__all__ = ["RandomInit", "ImageNetInit", "RGBCollate"]


class RGBCollate:
    """Items -> one ``(B, 3, H, W)`` batch: resized to ``input_size``, ImageNet-normalized.

    The batch format of the methods that do not train (``random``,
    ``imagenet``): ``grmc pretrain`` still builds a loader for them, and it is
    handy for feature extraction. ``None`` items are dropped.
    """

    def __init__(
        self,
        input_size: int | Sequence[int],
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
    ) -> None:
        self.input_size = size2(input_size)
        self.mean, self.std = tuple(mean), tuple(std)
        self._resize = T.Resize(self.input_size, antialias=True)

    def __call__(self, batch: Sequence[Any]) -> torch.Tensor:
        images = [
            to_normalized_tensor(self._resize(to_pil_rgb(first_image(item))), self.mean, self.std)
            for item in batch
            if item is not None
        ]
        if not images:
            raise ValueError("RGBCollate: every item of this batch was unreadable (None)")
        return torch.stack(images)


class NoTraining:
    """Mixin for initializations that are exported as built (``requires_training = False``)."""

    requires_training = False

    def collate_fn(self) -> RGBCollate:
        return RGBCollate(self.input_size, mean=self.input_mean, std=self.input_std)  # type: ignore[attr-defined]

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        raise ConfigError(
            f"method {self.method_name!r} needs no training (requires_training=False); "  # type: ignore[attr-defined]
            "export it directly with model.export(path) or `grmc pretrain`"
        )


@register_method("random")
class RandomInit(NoTraining, PretrainMethod):
    """He et al. 2015 initialization, exported without training (``requires_training = False``).

    ``grmc_plugin.encoders.he_init_`` is applied explicitly to the backbone:
    Kaiming-normal ``fan_out``/ReLU for every conv and linear weight, zero
    biases, unit/zero norm affines. timm's families otherwise initialize
    differently (e.g. ResNet zero-inits the last BN of each block,
    EfficientNet divides a depthwise conv's fan-out by its groups), so "random"
    means the same for every architecture, and the same as the depth
    fine-tuner's ``encoder: random``. The draw follows torch's seed
    (``trainer.seed`` in ``grmc pretrain``).

    Example::

        >>> model = RandomInit(arch="resnet18")
        >>> model.requires_training, float(model.backbone.layer1[0].bn2.weight.detach().min())
        (False, 1.0)
    """

    @classmethod
    def depth_encoder(cls, weights: str | None = None) -> str:
        """``"random"``: the depth fine-tuner applies the same He init itself (``weights`` is ignored)."""
        return "random"

    def __init__(self, **base: Any) -> None:
        if base.get("backbone_weights"):
            raise ConfigError("method 'random' starts from He initialization: remove model.backbone_weights")
        super().__init__(**base)

        he_init_(self.backbone)

    def export_metadata(self) -> dict[str, Any]:
        meta = super().export_metadata()
        meta["init"] = "kaiming_normal(fan_out, relu)"
        return meta


def _imagenet_weights(arch: str, weights: str | Path | None) -> Path:
    """The local timm weights file of method ``imagenet``; a missing one is a ``ConfigError`` saying what to give."""
    if not weights:
        raise ConfigError(
            "method 'imagenet' needs model.backbone_weights: the path of a local timm weights file for "
            f"{arch!r} (e.g. model.safetensors from the timm/{arch} Hugging Face repo); nothing is downloaded"
        )
    path = Path(weights).expanduser()
    if not path.is_file():
        raise ConfigError(f"model.backbone_weights: {path} does not exist (a local timm weights file for {arch!r})")
    return path


@register_method("imagenet")
class ImageNetInit(NoTraining, PretrainMethod):
    """timm's supervised ImageNet weights from a local file, exported without training.

    ``backbone_weights`` (the base's argument) is required: a timm state dict
    for ``arch`` on disk, read by :func:`grmc_plugin.encoders.build_encoder`
    (``"imagenet:<file>"``: a ``.safetensors`` file, or a ``.pth``/``.bin``
    that ``torch.load(weights_only=True)`` reads); a missing file is a
    :class:`ConfigError`, a file for another architecture an
    :class:`EncoderLoadError`. The export's metadata records the file and its
    SHA-256.

    Example::

        >>> ImageNetInit(arch="resnet18")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        grmc_plugin.errors.ConfigError: method 'imagenet' needs model.backbone_weights ...
    """

    @classmethod
    def depth_encoder(cls, weights: str | None = None) -> str | None:
        """``"imagenet:<weights>"``, or ``None`` without a weights file.

            >>> ImageNetInit.depth_encoder("w.safetensors"), ImageNetInit.depth_encoder(None)
            ('imagenet:w.safetensors', None)
        """

        return f"{IMAGENET_PREFIX}{weights}" if weights else None

    def __init__(self, **base: Any) -> None:
        if not base.get("backbone_weights"):
            _imagenet_weights(base.get("arch", "resnet50"), None)  # raises the ConfigError
        super().__init__(**base)

    @staticmethod
    def build_backbone(arch: str, weights: str | None = None) -> nn.Module:
        return build_encoder(f"{IMAGENET_PREFIX}{_imagenet_weights(arch, weights)}", arch).encoder

    def export_metadata(self) -> dict[str, Any]:
        meta = super().export_metadata()
        path = Path(self.hparams.backbone_weights).expanduser()
        meta["init"] = "imagenet"
        meta["weights_file"] = str(path)
        meta["weights_sha256"] = file_sha256(path)
        meta["timm_pretrained_tag"] = _pretrained_tag(self.backbone)
        return meta


def _pretrained_tag(model: nn.Module) -> str | None:
    """timm's pretrained tag of ``model`` (``tv_in1k`` for ``resnet50.tv_in1k``), ``None`` without one."""
    cfg = getattr(model, "pretrained_cfg", None) or {}
    return cfg.get("tag") if isinstance(cfg, dict) else getattr(cfg, "tag", None)
