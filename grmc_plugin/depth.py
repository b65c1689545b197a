"""Depth networks: any timm ``features_only`` encoder + a decoder head chosen by name.

Heads are registered like timm models (``register_head``) and built from the
encoder's ``feature_info`` alone, so they fit every backbone (ResNet, DenseNet,
ConvNeXt, EfficientNet, ...). Built-ins:

* ``densedepth`` -- DenseDepth-style U-Net decoder (Alhashim & Wonka 2018); it
  predicts DenseDepth's inverse target ``y = 1000 / depth_cm``;
* ``fcrn`` -- FCRN up-projection decoder (Laina et al. 2016); metric depth.

Every head outputs one channel at half the input resolution; ``DepthNet`` turns
that into metres. ``DepthModel`` is the Lightning module used for fine-tuning.

Example::

    >>> import torch
    >>> from grmc_plugin.depth import DepthNet, build_encoder
    >>> encoder, arch, info = build_encoder("random", "resnet18")
    >>> net = DepthNet(encoder, head="fcrn").eval()
    >>> net(torch.rand(1, 3, 64, 96)).shape
    torch.Size([1, 1, 32, 48])
"""

from __future__ import annotations

import inspect
import logging
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import pytorch_lightning as pl
import timm
import torch
import torch.nn.functional as F
from torch import nn

from grmc_plugin.errors import ConfigError, EncoderLoadError
from grmc_plugin.losses import depth_to_inverse, get_loss, inverse_to_depth

__all__ = [
    "register_head",
    "get_head",
    "list_heads",
    "create_head",
    "DepthHead",
    "DenseDepthHead",
    "FCRNHead",
    "he_init_",
    "build_encoder",
    "DepthNet",
    "DepthModel",
    "predict_depth",
    "resize_like",
    "DEFAULT_ARCH",
    "DEFAULT_LOSS",
]

# The paper's pairings: DenseDepth with DenseNet-161, FCRN with ResNet-50.
DEFAULT_ARCH = {"densedepth": "densenet161", "fcrn": "resnet50"}
DEFAULT_LOSS = {"densedepth": "densedepth", "fcrn": "berhu"}
IMAGENET_PREFIX = "imagenet:"

# --------------------------------------------------------------------------------------
# head registry
# --------------------------------------------------------------------------------------
_HEADS: dict[str, Callable[..., nn.Module]] = {}


def register_head(name: str) -> Callable[[Callable[..., nn.Module]], Callable[..., nn.Module]]:
    """Decorator registering a head class (or factory) under ``name``.

    The callable is invoked as ``cls(feature_info, **kwargs)`` where
    ``feature_info`` is the encoder's timm ``FeatureInfo`` (use its
    ``channels()`` / ``reduction()``). Its module's ``forward(features,
    output_size)`` gets the list of encoder features (shallowest first) and the
    target ``(h, w)`` and returns ``(B, 1, h, w)``. A class attribute
    ``output_kind`` says what the channel means: ``"metric"`` (metres, the
    default) or ``"inverse"`` (DenseDepth's ``1000 / depth_cm``).

        >>> from grmc_plugin.depth import register_head, DepthHead
        >>> @register_head("my_head_doc")
        ... class MyHead(DepthHead):
        ...     def __init__(self, feature_info, **kwargs):
        ...         super().__init__()
        ...         self.proj = torch.nn.Conv2d(feature_info.channels()[-1], 1, 1)
        ...     def forward(self, features, output_size):
        ...         return F.interpolate(self.proj(features[-1]), size=output_size, mode="bilinear")
    """
    if not isinstance(name, str) or not name:
        raise ValueError("head name must be a non-empty string")

    def decorator(fn: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        existing = _HEADS.get(name)
        if existing is not None and existing is not fn and getattr(existing, "__qualname__", None) != getattr(fn, "__qualname__", None):
            raise ValueError(f"depth head {name!r} is already registered ({existing!r})")
        _HEADS[name] = fn
        return fn

    return decorator


def get_head(name: str) -> Callable[..., nn.Module]:
    """The head class/factory registered as ``name``."""
    try:
        return _HEADS[name]
    except KeyError:
        raise ConfigError(f"unknown depth head {name!r}; available: {', '.join(list_heads())}") from None


def list_heads() -> list[str]:
    """Names of all registered heads, sorted."""
    return sorted(_HEADS)


def create_head(name: str, feature_info: Any, **kwargs: Any) -> nn.Module:
    """Instantiate head ``name``; keyword arguments it does not accept are dropped.

    Dropping lets ``DepthModel`` pass common options (``decoder_width``) to
    third-party heads that have no use for them.
    """
    fn = get_head(name)
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        params = {}
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        kwargs = {k: v for k, v in kwargs.items() if k in params}
    return fn(feature_info, **kwargs)


def he_init_(module: nn.Module) -> nn.Module:
    """He (Kaiming) normal init for every conv/linear, zero biases, unit norms.

    ``fan_out``/ReLU gain as in He et al. 2015 (and timm's own ResNet init);
    applied explicitly so "random" never depends on a library's default init.
    """
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm, nn.LayerNorm)):
            if getattr(m, "weight", None) is not None:
                nn.init.ones_(m.weight)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)
    return module


def _levels(feature_info: Any) -> tuple[list[int], list[int]]:
    try:
        channels = [int(c) for c in feature_info.channels()]
        reductions = [int(r) for r in feature_info.reduction()]
    except AttributeError:
        raise ConfigError(
            "a depth head needs the encoder's timm feature_info (create the encoder with features_only=True)"
        ) from None
    if not channels:
        raise ConfigError("encoder reports no feature levels")
    return channels, reductions


class DepthHead(nn.Module):
    """Base class for heads: ``forward(features, output_size) -> (B, 1, h, w)``."""

    output_kind: str = "metric"


# --------------------------------------------------------------------------------------
# DenseDepth U-Net decoder
# --------------------------------------------------------------------------------------
class _UpBlock(nn.Module):
    def __init__(self, in_ch: int, skip_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv_a = nn.Conv2d(in_ch + skip_ch, out_ch, 3, padding=1)
        self.conv_b = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=True)
        x = self.act(self.conv_a(torch.cat([x, skip], dim=1)))
        return self.act(self.conv_b(x))


@register_head("densedepth")
class DenseDepthHead(DepthHead):
    """DenseDepth-style decoder; outputs DenseDepth's inverse target ``y = 1000 / depth_cm``.

    1x1 conv from the deepest feature to ``decoder_width * C_deepest``, then one
    up block per shallower level (deepest first) halving the width, a final
    3x3 conv to one channel, and a bilinear resize when the shallowest level is
    not at ``output_size`` (e.g. ConvNeXt, whose first level is at stride 4).
    """

    output_kind = "inverse"

    def __init__(self, feature_info: Any, decoder_width: float = 0.5) -> None:
        super().__init__()
        channels, _ = _levels(feature_info)
        width = max(int(channels[-1] * decoder_width), 1)
        self.conv_in = nn.Conv2d(channels[-1], width, 1)
        blocks = []
        for skip_ch in reversed(channels[:-1]):
            out = max(width // 2, 1)
            blocks.append(_UpBlock(width, skip_ch, out))
            width = out
        self.up = nn.ModuleList(blocks)
        self.conv_out = nn.Conv2d(width, 1, 3, padding=1)
        he_init_(self)

    def forward(self, features: Sequence[torch.Tensor], output_size: tuple[int, int]) -> torch.Tensor:
        x = self.conv_in(features[-1])
        for block, skip in zip(self.up, reversed(features[:-1])):
            x = block(x, skip)
        x = self.conv_out(x)
        if tuple(x.shape[-2:]) != tuple(output_size):
            x = F.interpolate(x, size=output_size, mode="bilinear", align_corners=False)
        return x


# --------------------------------------------------------------------------------------
# FCRN up-projection decoder
# --------------------------------------------------------------------------------------
def unpool2x(x: torch.Tensor) -> torch.Tensor:
    """2x unpooling by zero insertion: each value at the top-left of a 2x2 block."""
    b, c, h, w = x.shape
    out = x.new_zeros(b, c, h, 2, w, 2)
    out[:, :, :, 0, :, 0] = x
    return out.view(b, c, 2 * h, 2 * w)


class UpProjection(nn.Module):
    """Laina et al.'s up-projection: unpool, then a residual pair of branches."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.upper = nn.Sequential(
            nn.Conv2d(in_ch, out_ch, 5, padding=2, bias=False),
            nn.BatchNorm2d(out_ch),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_ch),
        )
        self.lower = nn.Sequential(nn.Conv2d(in_ch, out_ch, 5, padding=2, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = unpool2x(x)
        return F.relu(self.upper(x) + self.lower(x))


@register_head("fcrn")
class FCRNHead(DepthHead):
    """FCRN decoder; predicts metric depth.

    Deepest feature -> 1x1 conv + BN to ``decoder_width * C`` (C/2 by default)
    -> 4 up-projections halving the channels -> 3x3 conv to 1 channel ->
    bilinear resize to ``output_size``.
    """

    output_kind = "metric"

    def __init__(self, feature_info: Any, decoder_width: float = 0.5, num_blocks: int = 4) -> None:
        super().__init__()
        channels, _ = _levels(feature_info)
        width = max(int(channels[-1] * decoder_width), 1)
        self.conv_in = nn.Sequential(nn.Conv2d(channels[-1], width, 1, bias=False), nn.BatchNorm2d(width))
        blocks = []
        for _ in range(num_blocks):
            out = max(width // 2, 1)
            blocks.append(UpProjection(width, out))
            width = out
        self.up = nn.Sequential(*blocks)
        self.conv_out = nn.Conv2d(width, 1, 3, padding=1)
        he_init_(self)

    def forward(self, features: Sequence[torch.Tensor], output_size: tuple[int, int]) -> torch.Tensor:
        x = self.conv_out(self.up(self.conv_in(features[-1])))
        if tuple(x.shape[-2:]) != tuple(output_size):
            x = F.interpolate(x, size=output_size, mode="bilinear", align_corners=False)
        return x


# --------------------------------------------------------------------------------------
# encoders
# --------------------------------------------------------------------------------------
def _require_arch(arch: str | None, init: str) -> str:
    if not arch:
        raise ConfigError(f"encoder init {init!r} needs an architecture (arch=...)")
    if not timm.is_model(arch):
        raise ConfigError(f"unknown timm architecture {arch!r}")
    return arch


class _RecordLoad(logging.Handler):
    def __init__(self) -> None:
        super().__init__(level=logging.INFO)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@contextmanager
def _timm_load_log() -> Iterator[_RecordLoad]:
    # timm loads a features_only model's weights with strict=False and only
    # *logs* missing keys; we listen so a wrong file is an error, not a silent
    # half-random encoder.
    logger = logging.getLogger("timm.models._builder")
    handler = _RecordLoad()
    old_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield handler
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def _imagenet_encoder(file: str, arch: str) -> nn.Module:
    path = Path(file).expanduser()
    if not file:
        raise EncoderLoadError("encoder 'imagenet:' needs a weights file: imagenet:/path/to/weights.safetensors")
    if not path.is_file():
        raise EncoderLoadError(f"{path}: ImageNet weights file not found (encoder 'imagenet:{file}'); nothing is downloaded")
    cfg = timm.models.get_pretrained_cfg(arch)
    classifier = (cfg.classifier if cfg is not None else None) or ()
    classifier = (classifier,) if isinstance(classifier, str) else tuple(classifier)
    # source=None keeps timm from preferring a hub source over the local file;
    # timm reads .safetensors with safetensors and anything else with
    # torch.load(weights_only=True), so nothing is unpickled.
    overlay = {"file": str(path), "source": None}
    try:
        with _timm_load_log() as log:
            encoder = timm.create_model(arch, pretrained=True, features_only=True, pretrained_cfg_overlay=overlay)
    except Exception as exc:  # timm/torch raise RuntimeError, KeyError, safetensors errors...
        raise EncoderLoadError(f"{path}: cannot load {arch!r} weights from this file ({type(exc).__name__}: {exc})") from None
    for msg in log.messages:
        if msg.startswith("Missing keys"):
            missing = msg[msg.find("(") + 1 : msg.find(")")].split(", ")
            missing = [k for k in missing if not any(k.startswith(c + ".") for c in classifier)]
            if missing:
                raise EncoderLoadError(
                    f"{path}: not a {arch!r} state dict: {len(missing)} encoder tensors missing (e.g. {missing[:3]})"
                )
    return encoder


def build_encoder(init: str, arch: str | None = None) -> tuple[nn.Module, str, dict[str, Any]]:
    """Create a timm ``features_only`` encoder; returns ``(encoder, arch, info)``.

    ``init`` is one of

    * ``"random"``: ``timm.create_model(arch, pretrained=False, features_only=True)``
      followed by an explicit He (Kaiming normal, fan_out) init of every conv
      and unit/zero norms (``he_init_``) -- the paper's "random" baseline;
    * a path to an exported encoder (``.safetensors`` file or export
      directory, see ``grmc_plugin.export``): the export names its own
      architecture; an ``arch`` that disagrees is an ``EncoderLoadError``;
    * ``"imagenet:<file>"``: timm's weights for ``arch`` from a local file
      (``.safetensors`` or a ``torch.load(weights_only=True)``-safe ``.pth``).

    Nothing is ever downloaded. ``info`` records ``init`` (``random``,
    ``export`` or ``imagenet``), ``source`` (the path or None) and, for
    exports, their ``metadata``.
    """
    if not isinstance(init, (str, os.PathLike)):
        raise ConfigError(f"encoder init must be 'random', 'imagenet:<file>' or a path, got {init!r}")
    init = os.fspath(init)
    if init == "random":
        arch = _require_arch(arch, init)
        encoder = timm.create_model(arch, pretrained=False, features_only=True)
        he_init_(encoder)
        return encoder, arch, {"init": "random", "source": None, "arch": arch}
    if init.startswith(IMAGENET_PREFIX):
        arch = _require_arch(arch, init)
        file = init[len(IMAGENET_PREFIX) :]
        encoder = _imagenet_encoder(file, arch)
        return encoder, arch, {"init": "imagenet", "source": file, "arch": arch}
    if init == "imagenet":
        raise EncoderLoadError("encoder 'imagenet' needs a local weights file: 'imagenet:/path/to/weights.safetensors'")

    from grmc_plugin.export import create_encoder, read_export_metadata

    path = Path(init[len("local-dir:") :] if init.startswith("local-dir:") else init).expanduser()
    if not path.exists():
        raise EncoderLoadError(
            f"{path}: no such encoder export (encoder must be 'random', 'imagenet:<file>', "
            "or a path to an exported .safetensors file / export directory)"
        )
    meta = read_export_metadata(path)
    exported = meta.get("architecture")
    if arch and exported and arch != exported:
        raise EncoderLoadError(f"{path}: encoder was exported for architecture {exported!r}, but arch={arch!r} was requested")
    try:
        encoder = create_encoder(path, arch=arch or None, features_only=True)
    except EncoderLoadError:
        raise
    except Exception as exc:
        raise EncoderLoadError(f"{path}: cannot build a features_only encoder from this export ({type(exc).__name__}: {exc})") from None
    resolved = exported or arch
    return encoder, str(resolved), {"init": "export", "source": str(path), "arch": resolved, "metadata": meta}


def _normalization(encoder: nn.Module) -> tuple[tuple[float, ...], tuple[float, ...]]:
    cfg = getattr(encoder, "pretrained_cfg", None) or getattr(encoder, "default_cfg", None) or {}
    get = cfg.get if isinstance(cfg, dict) else (lambda k, d=None: getattr(cfg, k, d))
    mean = get("mean", None) or timm.data.IMAGENET_DEFAULT_MEAN
    std = get("std", None) or timm.data.IMAGENET_DEFAULT_STD
    return tuple(float(m) for m in mean), tuple(float(s) for s in std)


def resize_like(pred: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Bilinear resize of ``(B, 1, h, w)`` depth to ``size = (H, W)`` (identity if equal)."""
    size = (int(size[0]), int(size[1]))
    if tuple(pred.shape[-2:]) == size:
        return pred
    return F.interpolate(pred, size=size, mode="bilinear", align_corners=False)


# --------------------------------------------------------------------------------------
# the network
# --------------------------------------------------------------------------------------
class DepthNet(nn.Module):
    """Encoder + head; ``forward(image01)`` -> depth in metres at half resolution.

    ``image01`` is RGB in [0, 1], ``(B, 3, H, W)``; it is normalised here with the
    encoder's ``pretrained_cfg`` mean/std. The output is ``(B, 1, H//2, W//2)``
    metres. ``forward_raw`` returns what the head predicts (DenseDepth's inverse
    target for ``densedepth``), ``to_metres`` converts it.

        >>> from grmc_plugin.depth import DepthNet, build_encoder
        >>> net = DepthNet(build_encoder("random", "resnet18")[0], head="densedepth").eval()
        >>> net.predict(torch.rand(2, 3, 64, 64), flip_tta=True).shape
        torch.Size([2, 1, 32, 32])
    """

    def __init__(self, encoder: nn.Module, head: str | nn.Module = "densedepth", **head_kwargs: Any) -> None:
        super().__init__()
        feature_info = getattr(encoder, "feature_info", None)
        if feature_info is None:
            raise ConfigError("DepthNet needs a timm encoder created with features_only=True")
        self.encoder = encoder
        self.head = create_head(head, feature_info, **head_kwargs) if isinstance(head, str) else head
        self.head_name = head if isinstance(head, str) else type(head).__name__
        kind = getattr(self.head, "output_kind", "metric")
        if kind not in ("metric", "inverse"):
            raise ConfigError(f"head {self.head_name!r} has output_kind {kind!r}; expected 'metric' or 'inverse'")
        self.output_kind = kind
        mean, std = _normalization(encoder)
        # Not persistent: they follow from the architecture, and keeping them out of
        # the state dict keeps checkpoints equal to encoder + head weights.
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    @staticmethod
    def output_size(height: int, width: int) -> tuple[int, int]:
        return max(height // 2, 1), max(width // 2, 1)

    def forward_raw(self, image01: torch.Tensor) -> torch.Tensor:
        if image01.ndim != 4 or image01.shape[1] != 3:
            raise ValueError(f"DepthNet expects RGB images (B, 3, H, W) in [0, 1], got shape {tuple(image01.shape)}")
        x = (image01 - self.mean.to(image01.dtype)) / self.std.to(image01.dtype)
        features = self.encoder(x)
        size = self.output_size(*image01.shape[-2:])
        out = self.head(list(features), size)
        if out.ndim != 4 or out.shape[1] != 1 or tuple(out.shape[-2:]) != size:
            raise RuntimeError(f"head {self.head_name!r} returned shape {tuple(out.shape)}, expected (B, 1, {size[0]}, {size[1]})")
        return out

    def to_metres(self, raw: torch.Tensor) -> torch.Tensor:
        """Head output -> metres (the one place this conversion happens)."""
        return inverse_to_depth(raw) if self.output_kind == "inverse" else raw

    def raw_for_domain(self, raw: torch.Tensor, domain: str) -> torch.Tensor:
        """The head output expressed in a loss's domain (``metric`` or ``inverse``)."""
        if domain == self.output_kind:
            return raw
        metres = self.to_metres(raw)
        return depth_to_inverse(metres) if domain == "inverse" else metres

    def forward(self, image01: torch.Tensor) -> torch.Tensor:
        return self.to_metres(self.forward_raw(image01))

    @torch.no_grad()
    def predict(
        self, image01: torch.Tensor, flip_tta: bool = True, output_size: Sequence[int] | None = None
    ) -> torch.Tensor:
        """Depth in metres, ``(B, 1, H//2, W//2)`` or bilinearly resized to ``output_size``.

        With ``flip_tta`` the result is the mean (in metres) of the prediction
        and the un-flipped prediction of the horizontally flipped image.
        Runs in the module's current mode; call ``.eval()`` first.
        """
        depth = self(image01)
        if flip_tta:
            flipped = self(torch.flip(image01, dims=[-1]))
            depth = 0.5 * (depth + torch.flip(flipped, dims=[-1]))
        if output_size is not None:
            depth = resize_like(depth, output_size)
        return depth


def _as_net(model: nn.Module) -> DepthNet:
    if isinstance(model, DepthNet):
        return model
    net = getattr(model, "net", None)
    if isinstance(net, DepthNet):
        return net
    raise TypeError(f"expected a DepthNet or DepthModel, got {type(model).__name__}")


@torch.no_grad()
def predict_depth(
    model: nn.Module, rgb: np.ndarray | torch.Tensor, *, flip_tta: bool = True, device: str | torch.device | None = None
) -> np.ndarray:
    """Depth map (metres, float32 ``H x W``) for one RGB image at its native resolution.

    ``rgb`` is ``H x W x 3`` uint8 (RGB order, as the datasets return it) or a
    float ``(3, H, W)`` tensor in [0, 1]. The network sees the image as it is
    and its half-resolution output is upsampled bilinearly to ``H x W``.
    """
    net = _as_net(model)
    if device is None:
        device = next(net.parameters()).device
    if isinstance(rgb, np.ndarray):
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"expected an H x W x 3 RGB image, got shape {rgb.shape}")
        scale = 255.0 if rgb.dtype == np.uint8 else 1.0
        image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / scale
    else:
        image = rgb.float()
    if image.ndim == 3:
        image = image[None]
    was_training = net.training
    net.eval()
    try:
        depth = net.predict(image.to(device), flip_tta=flip_tta, output_size=image.shape[-2:])
    finally:
        net.train(was_training)
    return depth[0, 0].float().cpu().numpy()


# --------------------------------------------------------------------------------------
# Lightning module
# --------------------------------------------------------------------------------------
def _resize_target(depth: torch.Tensor, mask: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    # Nearest neighbour for both: never invents a depth between foreground and
    # background at an edge, and keeps each depth value paired with its own
    # validity bit (a mix of valid/invalid pixels cannot leak into the target).
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth, mask
    depth = F.interpolate(depth.float(), size=size, mode="nearest")
    mask = F.interpolate(mask.float(), size=size, mode="nearest") > 0.5
    return depth, mask


class DepthModel(pl.LightningModule):
    """Fine-tuning module: ``DepthNet`` + loss + Adam.

    Arguments (all plain values, so a YAML config maps onto them):

    * ``encoder``: ``"random"``, ``"imagenet:<file>"`` or a path to an exported
      encoder (see ``build_encoder``);
    * ``arch``: timm architecture; ``None`` means the export's own architecture,
      else the paper's pairing (densedepth: densenet161, fcrn: resnet50);
    * ``head``: registered head name; ``loss``: ``"densedepth"``, ``"berhu"`` or
      ``None`` for the head's default (densedepth -> DenseDepth loss, fcrn -> berHu);
    * ``lr`` (Adam), ``min_depth``/``max_depth`` (metres; predictions are clipped
      to this range for validation metrics, and ground truth outside it is not
      scored), ``decoder_width``;
    * ``freeze_encoder``: train only the head (the frozen-encoder protocol, which
      isolates representation quality). The encoder's weights stay fixed; its
      BatchNorm statistics are still estimated from the labeled images, the same
      way for every initialization (a random encoder has no statistics of its own);
    * ``encoder_source``: provenance only (filled in when a checkpoint is saved).

    Batches are dicts ``{"image": (B,3,H,W) in [0,1], "depth": (B,1,H,W) m,
    "mask": (B,1,H,W) bool}``. Ground truth is resized to the output resolution
    with nearest neighbour for the loss; validation metrics are computed at the
    ground-truth resolution after a bilinear upsampling of the prediction.

    A saved checkpoint records ``encoder="random"`` and the resolved ``arch``
    (the weights are in the checkpoint), so
    ``DepthModel.load_from_checkpoint(path, weights_only=True)`` works without
    the original encoder file; the original value is kept as ``encoder_source``.

        >>> model = DepthModel(encoder="random", arch="resnet18", head="fcrn")
        >>> model.net(torch.rand(1, 3, 64, 64)).shape
        torch.Size([1, 1, 32, 32])
    """

    def __init__(
        self,
        encoder: str = "random",
        arch: str | None = None,
        head: str = "densedepth",
        lr: float = 1e-4,
        max_depth: float = 10.0,
        min_depth: float = 1e-3,
        loss: str | None = None,
        decoder_width: float = 0.5,
        freeze_encoder: bool = False,
        encoder_source: str | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(freeze_encoder, bool):
            raise ConfigError(f"freeze_encoder must be true or false, got {freeze_encoder!r}")
        get_head(head)  # fail on an unknown head before building a large encoder
        if not (0 < min_depth < max_depth):
            raise ConfigError(f"need 0 < min_depth < max_depth, got min_depth={min_depth}, max_depth={max_depth}")
        if lr <= 0:
            raise ConfigError(f"lr must be positive, got {lr}")
        encoder = os.fspath(encoder)
        if arch is None and (encoder == "random" or encoder.startswith(IMAGENET_PREFIX)):
            arch = DEFAULT_ARCH.get(head)
            if arch is None:
                raise ConfigError(f"head {head!r} has no default architecture; pass arch=...")
        loss_name = loss if loss is not None else DEFAULT_LOSS.get(head)
        if loss_name is None:
            raise ConfigError(f"head {head!r} has no default loss; pass loss=... (one of 'densedepth', 'berhu')")
        self.loss_fn, self.loss_domain = get_loss(loss_name)
        self.save_hyperparameters()

        enc, resolved_arch, info = build_encoder(encoder, arch)
        self.arch = resolved_arch
        self.encoder_info = info
        self.net = DepthNet(enc, head=head, decoder_width=decoder_width)
        if freeze_encoder:
            self.net.encoder.requires_grad_(False)

    # -- checkpoint: rebuild from the checkpoint's weights, not the encoder file --
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        hp = checkpoint.get(self.CHECKPOINT_HYPER_PARAMS_KEY)
        if isinstance(hp, dict):
            if hp.get("encoder") != "random" and not hp.get("encoder_source"):
                hp["encoder_source"] = hp.get("encoder")
            hp["encoder"] = "random"
            hp["arch"] = self.arch

    def forward(self, image01: torch.Tensor) -> torch.Tensor:
        return self.net(image01)

    def predict(
        self, image01: torch.Tensor, flip_tta: bool = True, output_size: Sequence[int] | None = None
    ) -> torch.Tensor:
        """See ``DepthNet.predict`` (metres, half resolution unless ``output_size``)."""
        return self.net.predict(image01, flip_tta=flip_tta, output_size=output_size)

    def _loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        image = batch["image"]
        raw = self.net.forward_raw(image)
        depth, mask = batch["depth"], batch.get("mask")
        if mask is None:
            mask = depth > 0
        if depth.ndim == 3:
            depth, mask = depth[:, None], mask[:, None]
        depth_s, mask_s = _resize_target(depth, mask.bool(), tuple(raw.shape[-2:]))
        loss = self.loss_fn(self.net.raw_for_domain(raw, self.loss_domain), depth_s.to(raw.dtype), mask_s)
        return loss, raw

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        loss, _ = self._loss(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=batch["image"].shape[0])
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        from grmc_plugin.metrics import compute_depth_metrics

        loss, raw = self._loss(batch)
        bs = batch["image"].shape[0]
        self.log("val/loss", loss, prog_bar=True, batch_size=bs, sync_dist=True)
        depth = batch["depth"]
        mask = batch.get("mask")
        if depth.ndim == 3:
            depth = depth[:, None]
            mask = mask[:, None] if mask is not None else None
        pred = resize_like(self.net.to_metres(raw).detach().float(), depth.shape[-2:])
        try:
            metrics = compute_depth_metrics(
                pred, depth, mask, min_depth=self.hparams.min_depth, max_depth=self.hparams.max_depth
            )
        except ValueError:
            return  # no valid ground truth in this batch: nothing to score
        for key in ("d1", "d2", "d3", "rel", "rms", "log10"):
            self.log(f"val/{key}", metrics[key], prog_bar=key in ("d1", "rel"), batch_size=bs, sync_dist=True)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.Adam([p for p in self.parameters() if p.requires_grad], lr=self.hparams.lr)
