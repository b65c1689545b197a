"""Fig. 5 of the paper: the kernels of an encoder's first RGB convolution, as RGB tiles.

Example::

    >>> from torch import nn
    >>> from grmc_plugin.report import first_layer_kernels, first_rgb_conv
    >>> net = nn.Sequential(nn.Conv2d(1, 4, 3), nn.Conv2d(3, 8, 5))
    >>> first_rgb_conv(net)[0], tuple(first_layer_kernels(net).shape)
    ('1', (8, 3, 5, 5))
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from torch import nn

from grmc_plugin.report.figure import check_png_path, new_figure, save_figure

__all__ = ["first_rgb_conv", "first_layer_kernels", "plot_first_layer_kernels"]


def first_rgb_conv(model: nn.Module) -> tuple[str, nn.Conv2d]:
    """``(name, conv)`` of the first ``nn.Conv2d`` taking 3 input channels (groups=1) in ``model``.

    "First" is module registration order, which for timm models is the stem
    (``conv1`` of ResNets, ``conv_stem`` of EfficientNets, ``features.conv0`` of
    DenseNets, ``stem.0`` of ConvNeXts, ``patch_embed.proj`` of ViTs). Subclasses
    such as timm's ``Conv2dSame`` count. Raises ``ValueError`` when there is none.
    """
    if not isinstance(model, nn.Module):
        raise ValueError(f"first_rgb_conv: expected a torch.nn.Module, got {type(model).__name__}")
    for name, module in model.named_modules():
        if isinstance(module, nn.Conv2d) and module.in_channels == 3 and module.groups == 1:
            return name, module
    raise ValueError(
        f"first_rgb_conv: {type(model).__name__} has no nn.Conv2d with 3 input channels "
        "(is it an RGB image encoder? models built with in_chans != 3 have no RGB kernels to show)"
    )


def first_layer_kernels(model: nn.Module) -> torch.Tensor:
    """The first RGB convolution's weights, float32 on the CPU: ``(out_channels, 3, kh, kw)``."""
    return first_rgb_conv(model)[1].weight.detach().float().cpu().clone()


def kernel_mosaic(weight: torch.Tensor, max_kernels: int) -> tuple[np.ndarray, int]:
    """An RGB mosaic (H x W x 3 in [0, 1], white gaps) of the first ``max_kernels`` kernels."""
    n = min(int(weight.shape[0]), max_kernels)
    w = weight[:n].numpy().transpose(0, 2, 3, 1)  # n, kh, kw, 3 (input channel order is RGB)
    lo = w.min(axis=(1, 2, 3), keepdims=True)
    span = w.max(axis=(1, 2, 3), keepdims=True) - lo
    # One min-max per kernel over all three channels, so colours keep their balance;
    # a constant kernel (e.g. zero-initialised) shows as mid grey instead of dividing by zero.
    w = np.where(span > 0, (w - lo) / np.where(span > 0, span, 1.0), 0.5)
    kh, kw = w.shape[1:3]
    scale = max(1, round(28 / max(kh, kw)))  # tiles of ~28 px whatever the kernel size
    w = w.repeat(scale, axis=1).repeat(scale, axis=2)
    th, tw = kh * scale, kw * scale
    gap = max(2, th // 9)
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    mosaic = np.ones((rows * th + (rows - 1) * gap, cols * tw + (cols - 1) * gap, 3), np.float32)
    for i in range(n):
        r, c = divmod(i, cols)
        mosaic[r * (th + gap) : r * (th + gap) + th, c * (tw + gap) : c * (tw + gap) + tw] = w[i]
    return mosaic, n


def plot_first_layer_kernels(
    encoders: Mapping[str, nn.Module], path: str | os.PathLike, *, max_kernels: int = 64
) -> Path:
    """Fig. 5 of the paper: the first convolution's kernels as RGB tiles, one grid per encoder.

    ``encoders`` maps a label (e.g. ``"after pretraining"``) to any module holding
    an RGB encoder (a timm model, a ``DepthNet``, ...); the layer is found by
    :func:`first_rgb_conv`. The first ``max_kernels`` kernels (by index, so the
    same filters are compared across encoders) are shown, each min-max
    normalised on its own over its three channels: tiles show the *pattern*
    of a kernel, not its magnitude relative to other kernels.
    """
    path = check_png_path(path, "plot_first_layer_kernels")
    if not isinstance(encoders, Mapping) or not encoders:
        raise ValueError("plot_first_layer_kernels: encoders must be a non-empty dict {label: nn.Module}")
    if isinstance(max_kernels, bool) or not isinstance(max_kernels, int) or max_kernels < 1:
        raise ValueError(f"plot_first_layer_kernels: max_kernels must be a positive integer, got {max_kernels!r}")
    grids = []
    for label, model in encoders.items():
        try:
            name, conv = first_rgb_conv(model)
        except ValueError as exc:
            raise ValueError(f"plot_first_layer_kernels: encoder {label!r}: {exc}") from None
        weight = conv.weight.detach().float().cpu()
        mosaic, shown = kernel_mosaic(weight, max_kernels)
        kh, kw = weight.shape[-2:]
        info = f"{name}: {kh}×{kw}, {shown} of {weight.shape[0]} kernels"
        grids.append((str(label), info, mosaic))

    n = len(grids)
    panel = 3.2
    fig = new_figure(n * panel + 0.3, panel + 0.9)
    axes = np.atleast_1d(fig.subplots(1, n))
    for ax, (label, info, mosaic) in zip(axes, grids):
        ax.imshow(mosaic, interpolation="nearest")
        ax.set_title(f"{label}\n{info}", fontsize=9)
        ax.set_axis_off()
    fig.suptitle("first-layer kernels (each min-max normalised on its own)", fontsize=10)
    return save_figure(fig, path)
