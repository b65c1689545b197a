"""Spatial feature maps from any timm encoder, for the dense pretexts (``densecl``, ``vicregl``, ``detcon``).

timm's ``forward_features`` returns one of three layouts:

* ``(B, C, h, w)``: CNNs (ResNet, ConvNeXt, EfficientNet, DenseNet, ...);
* ``(B, h, w, C)``: models whose ``output_fmt`` says ``"NHWC"`` (Swin, ...);
* ``(B, N, C)`` tokens: ViTs, with ``num_prefix_tokens`` class / register
  tokens first and the patch tokens in row-major order after them.

:func:`spatial_features` turns each into ``(B, C, h, w)``. The pooled vector
every other method trains is ``forward_head`` of the *same* features, so
:func:`features_and_pooled` gives a dense method both from one pass of the
backbone, and the pooled one is exactly what ``backbone(x)`` returns.

    >>> import timm, torch
    >>> vit = timm.create_model("vit_tiny_patch16_224", num_classes=0, img_size=(48, 64), depth=1)
    >>> tuple(spatial_features(vit, torch.rand(2, 3, 48, 64)).shape)  # the 3 x 4 patch grid, class token dropped
    (2, 192, 3, 4)
    >>> feature_grid(timm.create_model("resnet18", num_classes=0), (48, 64))  # (C, h, w) of a 48x64 input
    (512, 2, 2)
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from grmc_plugin.errors import ConfigError

__all__ = ["spatial_features", "to_spatial", "features_and_pooled", "feature_grid"]


def _channels_last(backbone: nn.Module, features: torch.Tensor) -> bool:
    fmt = getattr(backbone, "output_fmt", None)
    if fmt is not None:
        return str(getattr(fmt, "value", fmt)).upper() == "NHWC"
    # a model that does not declare its layout: the channel axis is the one of num_features width
    channels = int(getattr(backbone, "num_features", -1))
    return features.shape[-1] == channels and features.shape[1] != channels


def _token_grid(backbone: nn.Module, tokens: int, input_hw: Sequence[int]) -> tuple[int, int]:
    """(h, w) of ``tokens`` patch tokens of an ``input_hw`` image; non-square grids included (48x64 -> 3x4)."""
    feat_size = getattr(getattr(backbone, "patch_embed", None), "dynamic_feat_size", None)
    if callable(feat_size):
        h, w = (int(v) for v in feat_size(tuple(int(s) for s in input_hw)))
        if h * w == tokens:
            return h, w
    # no patch embedding to ask (LeViT, MViT, ...): the grid of the input's aspect ratio. One token
    # is a pooled vector (PiT returns its class token alone), not a 1 x 1 map.
    stride = math.sqrt(input_hw[0] * input_hw[1] / max(tokens, 1))
    h, w = max(1, round(input_hw[0] / stride)), max(1, round(input_hw[1] / stride))
    if h * w != tokens or tokens == 1:
        raise ConfigError(f"{type(backbone).__name__}: {tokens} tokens of a {input_hw[0]}x{input_hw[1]} input form no "
                          "patch grid, so it has no dense feature map for this method")
    return h, w


def to_spatial(backbone: nn.Module, features: torch.Tensor, input_hw: Sequence[int]) -> torch.Tensor:
    """``backbone.forward_features`` output of an ``input_hw`` batch as ``(B, C, h, w)``.

        >>> import timm, torch
        >>> swin = timm.create_model("swin_tiny_patch4_window7_224", num_classes=0, img_size=(32, 64), window_size=4,
        ...                          embed_dim=24, depths=(1, 1, 1, 1), num_heads=(1, 1, 1, 1))
        >>> x = torch.rand(2, 3, 32, 64)
        >>> tuple(swin.forward_features(x).shape), tuple(to_spatial(swin, swin.forward_features(x), (32, 64)).shape)
        ((2, 1, 2, 192), (2, 192, 1, 2))
    """
    name = type(backbone).__name__
    if not isinstance(features, torch.Tensor):
        raise ConfigError(f"{name}.forward_features returns {type(features).__name__}, not one feature map, so it has "
                          "no dense feature map for this method")
    if features.ndim == 4:
        return features.permute(0, 3, 1, 2) if _channels_last(backbone, features) else features
    if features.ndim == 3:
        prefix = int(getattr(backbone, "num_prefix_tokens", 0) or 0)
        patches = features[:, prefix:]
        h, w = _token_grid(backbone, patches.shape[1], input_hw)
        return patches.transpose(1, 2).reshape(features.shape[0], features.shape[2], h, w)
    raise ConfigError(f"{name}.forward_features returns shape {tuple(features.shape)}, no spatial map, so it has no "
                      "dense feature map for this method")


def features_and_pooled(backbone: nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(dense (B, C, h, w), pooled (B, D))`` from one pass; ``pooled`` is what ``backbone(x)`` returns."""
    forward_head = getattr(backbone, "forward_head", None)
    if not callable(forward_head) or not callable(getattr(backbone, "forward_features", None)):
        raise ConfigError(f"{type(backbone).__name__} has no forward_features / forward_head (not a timm model), so "
                          "it has no dense feature map for this method")
    features = backbone.forward_features(x)
    return to_spatial(backbone, features, x.shape[-2:]), forward_head(features)


def spatial_features(backbone: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The last feature map of a timm encoder as ``(B, C, h, w)``, for CNN, NHWC and token (ViT) encoders."""
    forward_features = getattr(backbone, "forward_features", None)
    if not callable(forward_features):
        raise ConfigError(f"{type(backbone).__name__} has no forward_features (not a timm model), so it has no dense "
                          "feature map for this method")
    return to_spatial(backbone, forward_features(x), x.shape[-2:])


@torch.no_grad()
def feature_grid(backbone: nn.Module, input_size: Sequence[int]) -> tuple[int, int, int]:
    """``(C, h, w)`` of the dense map of an ``input_size`` image, from one eval-mode pass of a blank image.

    Dense methods size their heads, grids and masks by it at construction, so
    an encoder that cannot give a map at that size is a one-line
    :class:`ConfigError` then, not a traceback at the first step.
    """
    h, w = (int(s) for s in input_size)
    was_training = backbone.training
    backbone.eval()  # no BatchNorm statistics move for a blank image
    try:
        param = next(backbone.parameters(), None)
        x = torch.zeros(1, 3, h, w, device=param.device if param is not None else None)
        dense = spatial_features(backbone, x)
    except ConfigError:
        raise
    except Exception as exc:  # timm asserts on sizes a model was not built for (a ViT's img_size)
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ConfigError(f"{type(backbone).__name__} cannot encode a {h}x{w} input_size: {first}") from None
    finally:
        backbone.train(was_training)
    return int(dense.shape[1]), int(dense.shape[2]), int(dense.shape[3])
