"""FCRN up-projection decoder (Laina et al. 2016), registered as ``fcrn``; metric depth.

    >>> import torch
    >>> from grmc_plugin.depth.heads.fcrn import unpool2x
    >>> unpool2x(torch.tensor([[[[1.0, 2.0]]]]))
    tensor([[[[1., 0., 2., 0.],
              [0., 0., 0., 0.]]]])
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from grmc_plugin.depth.encoders import he_init_
from grmc_plugin.depth.heads import DepthHead, feature_levels, register_head

__all__ = ["FCRNHead", "UpProjection", "unpool2x"]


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
    default_loss = "berhu"
    default_arch = "resnet50"  # the paper's pairing

    def __init__(self, feature_info: Any, decoder_width: float = 0.5, num_blocks: int = 4) -> None:
        super().__init__()
        channels, _ = feature_levels(feature_info)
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
