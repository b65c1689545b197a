"""Fig. 3 of the paper: image, Sobel magnitude ``|E|``, Canny mask ``B`` and gradient field ``G = B * |E|``.

Example::

    >>> import tempfile, pathlib
    >>> from grmc_plugin.data.synthetic import render_scene
    >>> from grmc_plugin.report import plot_gradient_field
    >>> out = pathlib.Path(tempfile.mkdtemp())
    >>> plot_gradient_field(render_scene(0, size=(48, 64))["rgb"], out / "fig3.png").name
    'fig3.png'
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from grmc_plugin.gradient_field import (
    DEFAULT_HIGH,
    DEFAULT_LOW,
    canny_mask,
    gradient_field,
    sobel_magnitude,
    to_luminance,
)
from grmc_plugin.report.arrays import display_rgb
from grmc_plugin.report.figure import DPI, check_png_path, clean_axes, new_figure, save_figure, side_colorbar

__all__ = ["plot_gradient_field"]


def plot_gradient_field(
    rgb: np.ndarray, path: str | os.PathLike, *, low: float = DEFAULT_LOW, high: float = DEFAULT_HIGH
) -> Path:
    """Fig. 3 of the paper: image, Sobel magnitude ``|E|``, Canny mask ``B`` and ``G = B * |E|``.

    All three maps come from :mod:`grmc_plugin.gradient_field` (the same code
    that makes the pretraining keys); ``G`` is normalised to [0, 1] as the key is.
    ``rgb`` is anything :func:`~grmc_plugin.gradient_field.gradient_field` accepts
    (RGB/RGBA/gray arrays of uint8, uint16 or float in [0, 1], PIL images).
    """
    path = check_png_path(path, "plot_gradient_field")
    if hasattr(rgb, "convert") and not isinstance(rgb, np.ndarray):  # a PIL image
        rgb = np.asarray(rgb.convert("RGB"))
    lum = to_luminance(rgb)  # validates the image and names the problem
    magnitude = sobel_magnitude(lum)
    mask = canny_mask(lum, low, high)
    field = gradient_field(rgb, low, high)
    image = display_rgb(rgb, "plot_gradient_field: rgb")

    h, w = lum.shape
    panel_w = float(np.clip(w / DPI, 2.4, 3.6))
    panel_h = panel_w * h / w
    fig = new_figure(4 * panel_w + 1.0, panel_h + 0.75)
    axes = fig.subplots(1, 4)
    upsampled = panel_w * DPI > 1.5 * w  # pixel-exact masks for small images
    interp = "nearest" if upsampled else "antialiased"

    axes[0].imshow(image, interpolation="antialiased")
    axes[0].set_title("image")
    im_e = axes[1].imshow(magnitude, cmap="inferno", vmin=0.0, interpolation=interp)
    axes[1].set_title("Sobel magnitude |E|")
    side_colorbar(fig, axes[1], im_e)
    axes[2].imshow(mask, cmap="gray", vmin=0, vmax=1, interpolation=interp)
    axes[2].set_title(f"Canny mask B ({100.0 * mask.mean():.1f}% edges)\nlow={low:g}, high={high:g}", fontsize=9)
    im_g = axes[3].imshow(field, cmap="inferno", vmin=0.0, vmax=1.0, interpolation=interp)
    axes[3].set_title("gradient field G = B·|E| / max")
    side_colorbar(fig, axes[3], im_g)
    for ax in axes:
        clean_axes(ax)
        ax.title.set_fontsize(9)
    return save_figure(fig, path)
