"""Encoders for depth networks: timm ``features_only`` backbones, He init, checked timm weights.

``build_encoder`` turns an encoder *initialization* (``"random"``, an
exported encoder, ``"imagenet:<file>"``) into a timm ``features_only``
model. ``load_timm_weights`` (from :mod:`grmc_plugin.backbones`) is the one place where a local timm weights
file is read into a model; a file that does not fill the backbone is an
:class:`~grmc_plugin.errors.EncoderLoadError`, never a half-random encoder.

    >>> import torch
    >>> from grmc_plugin.depth.encoders import build_encoder
    >>> encoder, arch, info = build_encoder("random", "resnet18")
    >>> arch, info["init"], [f.shape[1] for f in encoder(torch.rand(1, 3, 64, 64))]
    ('resnet18', 'random', [64, 64, 128, 256, 512])
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import timm
from torch import nn

from grmc_plugin.backbones import (  # noqa: F401 - importable from here as before
    DENSEDEPTH_TAPS,
    ENCODER_TAPS,
    densedepth_taps,
    features_model,
    load_timm_weights,
    resolve_taps,
)
from grmc_plugin.errors import ConfigError, EncoderLoadError

__all__ = ["IMAGENET_PREFIX", "he_init_", "build_encoder", "load_timm_weights", "normalization", "features_model",
           "densedepth_taps", "resolve_taps", "DENSEDEPTH_TAPS", "ENCODER_TAPS"]

IMAGENET_PREFIX = "imagenet:"


def he_init_(module: nn.Module) -> nn.Module:
    """He (Kaiming) normal init for every conv/linear, zero biases, unit norms.

    ``fan_out``/ReLU gain as in He et al. 2015 (and timm's own ResNet init);
    applied explicitly so "random" never depends on a library's default init.

        >>> layer = he_init_(nn.Sequential(nn.Conv2d(3, 8, 3), nn.BatchNorm2d(8)))
        >>> float(layer[0].bias.detach().abs().max()), float(layer[1].weight.detach().min())
        (0.0, 1.0)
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


# --------------------------------------------------------------------------------------
# encoder initializations
# --------------------------------------------------------------------------------------
def _require_arch(arch: str | None, init: str) -> str:
    if not arch:
        raise ConfigError(f"encoder init {init!r} needs an architecture (arch=...)")
    if not timm.is_model(arch):
        raise ConfigError(f"unknown timm architecture {arch!r}")
    return arch


def _imagenet_encoder(file: str, arch: str, taps: str = "auto") -> nn.Module:
    if not file:
        raise EncoderLoadError("encoder 'imagenet:' needs a weights file: imagenet:/path/to/weights.safetensors")
    path = Path(file).expanduser()
    if not path.is_file():
        raise EncoderLoadError(f"{path}: ImageNet weights file not found (encoder 'imagenet:{file}'); nothing is downloaded")
    return load_timm_weights(arch, path, features_only=True, taps=taps)


def _export_encoder(init: str, arch: str | None, taps: str = "auto") -> tuple[nn.Module, str, dict[str, Any]]:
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
        encoder = create_encoder(path, arch=arch or None, features_only=True, taps=taps)
    except EncoderLoadError:
        raise
    except Exception as exc:
        raise EncoderLoadError(f"{path}: cannot build a features_only encoder from this export ({type(exc).__name__}: {exc})") from None
    resolved = exported or arch
    return encoder, str(resolved), {"init": "export", "source": str(path), "arch": resolved, "metadata": meta}


def build_encoder(init: str | os.PathLike, arch: str | None = None,
                  taps: str = "auto") -> tuple[nn.Module, str, dict[str, Any]]:
    """Create a timm ``features_only`` encoder; returns ``(encoder, arch, info)``.

    ``init`` is one of

    * ``"random"``: ``timm.create_model(arch, pretrained=False, features_only=True)``
      followed by an explicit He (Kaiming normal, fan_out) init of every conv
      and unit/zero norms (``he_init_``) -- the paper's "random" baseline;
    * a path to an exported encoder (``.safetensors`` file or export
      directory, see ``grmc_plugin.export``): the export names its own
      architecture; an ``arch`` that disagrees is an ``EncoderLoadError``;
    * ``"imagenet:<file>"``: timm's weights for ``arch`` from a local file
      (``.safetensors`` or a ``torch.load(weights_only=True)``-safe ``.pth``),
      read by :func:`load_timm_weights`.

    ``taps``: which feature maps the decoder gets: ``"timm"`` (the encoder's
    ``feature_info``), ``"densedepth"`` (DenseDepth's, DenseNets only), or
    ``"auto"`` (DenseDepth's for DenseNets, timm's otherwise).

    Nothing is ever downloaded. ``info`` records ``init`` (``random``,
    ``export`` or ``imagenet``), ``source`` (the path or None) and, for
    exports, their ``metadata``.
    """
    if not isinstance(init, (str, os.PathLike)):
        raise ConfigError(f"encoder init must be 'random', 'imagenet:<file>' or a path, got {init!r}")
    init = os.fspath(init)
    if init == "random":
        arch = _require_arch(arch, init)
        encoder = features_model(arch, taps=taps)
        he_init_(encoder)
        return encoder, arch, {"init": "random", "source": None, "arch": arch, "taps": resolve_taps(arch, taps)}
    if init.startswith(IMAGENET_PREFIX):
        arch = _require_arch(arch, init)
        file = init[len(IMAGENET_PREFIX) :]
        encoder = _imagenet_encoder(file, arch, taps)
        from grmc_plugin.io import file_sha256

        cfg = getattr(encoder, "pretrained_cfg", None) or {}
        # which weights exactly: the file's hash, and timm's tag when the arch names one (resnet50.tv_in1k)
        return encoder, arch, {"init": "imagenet", "source": file, "arch": arch, "weights_sha256": file_sha256(file),
                               "timm_pretrained_tag": cfg.get("tag") if isinstance(cfg, dict) else None}
    if init == "imagenet":
        raise EncoderLoadError("encoder 'imagenet' needs a local weights file: 'imagenet:/path/to/weights.safetensors'")
    return _export_encoder(init, arch, taps)


def normalization(encoder: nn.Module) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The ``(mean, std)`` an encoder expects (see :func:`grmc_plugin.transforms.backbone_normalization`)."""
    from grmc_plugin.transforms import backbone_normalization

    return backbone_normalization(encoder)
