"""The depth network's encoder: :func:`grmc_plugin.encoders.build_encoder` with ``features_only=True``.

The factory itself (every encoder source: ``"random"``, ``"imagenet:<file>"``,
an export, a pretraining checkpoint), ``he_init_`` and ``IMAGENET_PREFIX``
live in :mod:`grmc_plugin.encoders`, the checked weights loading and the
feature taps in :mod:`grmc_plugin.backbones`; they are importable from here
as before. What is depth's own is :func:`normalization`, the input statistics
an encoder expects.

    >>> import torch
    >>> from grmc_plugin.depth.encoders import build_encoder
    >>> encoder, arch, info = build_encoder("random", "resnet18", features_only=True)
    >>> arch, info["init"], [f.shape[1] for f in encoder(torch.rand(1, 3, 64, 64))]
    ('resnet18', 'random', [64, 64, 128, 256, 512])
"""

from __future__ import annotations

from torch import nn

from grmc_plugin.backbones import (
    DENSEDEPTH_TAPS,
    ENCODER_TAPS,
    densedepth_taps,
    features_model,
    load_timm_weights,
    resolve_taps,
)
from grmc_plugin.encoders import IMAGENET_PREFIX, BuiltEncoder, build_encoder, he_init_
from grmc_plugin.transforms import backbone_normalization

__all__ = ["IMAGENET_PREFIX", "BuiltEncoder", "he_init_", "build_encoder", "load_timm_weights", "normalization",
           "features_model", "densedepth_taps", "resolve_taps", "DENSEDEPTH_TAPS", "ENCODER_TAPS"]


def normalization(encoder: nn.Module) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The ``(mean, std)`` an encoder expects (see :func:`grmc_plugin.transforms.backbone_normalization`).

        >>> normalization(build_encoder("random", "resnet18", features_only=True).encoder)[0]
        (0.485, 0.456, 0.406)
    """

    return backbone_normalization(encoder)
