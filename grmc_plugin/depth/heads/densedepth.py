"""DenseDepth-style U-Net decoder (Alhashim & Wonka 2018), registered as ``densedepth``.

It predicts DenseDepth's inverse target ``y = 1000 / depth_cm``; ``DepthNet``
turns that into metres.

    >>> import torch
    >>> from grmc_plugin.depth import build_encoder
    >>> from grmc_plugin.depth.heads.densedepth import DenseDepthHead
    >>> encoder = build_encoder("random", "resnet18", features_only=True)[0]
    >>> head = DenseDepthHead(encoder.feature_info)
    >>> head(encoder(torch.rand(1, 3, 64, 64)), (32, 32)).shape
    torch.Size([1, 1, 32, 32])
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from grmc_plugin.depth.encoders import he_init_
from grmc_plugin.depth.heads import DepthHead, feature_levels, register_head

__all__ = ["DenseDepthHead"]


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
    default_loss = "densedepth"
    default_arch = "densenet161"  # the paper's pairing

    def __init__(self, feature_info: Any, decoder_width: float = 0.5) -> None:
        super().__init__()
        channels, _ = feature_levels(feature_info)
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
