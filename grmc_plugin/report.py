"""Figures and the index page of ``grmc demo``'s report (the paper's Figs. 3-5 and more).

Every ``plot_*`` function draws one figure, writes it as a PNG atomically (a
killed run never leaves half a file) and returns the path:

* :func:`plot_gradient_field` -- Fig. 3: image, Sobel magnitude ``|E|``,
  Canny mask ``B`` and gradient field ``G = B * |E|``;
* :func:`plot_first_layer_kernels` -- Fig. 5: the first RGB convolution's
  kernels of one or more encoders (e.g. after pretraining / after fine-tuning);
* :func:`plot_predictions` -- Fig. 4: RGB, ground truth and one depth map per method;
* :func:`plot_label_efficiency` -- a metric against the fraction of labelled images;
* :func:`plot_training_curves` -- loss and positive/negative similarity from
  Lightning ``metrics.csv`` files;

and :func:`write_report_index` ties tables and figures together in
``index.md`` and a self-contained ``index.html``.

matplotlib is an optional extra (``pip install 'grmc-plugin[viz]'``) imported
only when a figure is drawn. Figures are drawn on an explicit Agg canvas
instead of through ``pyplot``: that forces the non-interactive backend for
our figures without switching the backend of a user's notebook or GUI
session, and no figure is left registered in pyplot's global state.

Example::

    >>> import tempfile, pathlib
    >>> from grmc_plugin.data.synthetic import render_scene
    >>> from grmc_plugin.report import plot_gradient_field
    >>> out = pathlib.Path(tempfile.mkdtemp())
    >>> plot_gradient_field(render_scene(0, size=(48, 64))["rgb"], out / "fig3.png").name
    'fig3.png'
"""

from __future__ import annotations

import csv
import html
import math
import os
import re
import urllib.parse
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch
from torch import nn

from grmc_plugin.errors import DataFormatError
from grmc_plugin.gradient_field import (
    DEFAULT_HIGH,
    DEFAULT_LOW,
    canny_mask,
    gradient_field,
    sobel_magnitude,
    to_luminance,
)
from grmc_plugin.io import atomic_write

__all__ = [
    "DPI",
    "DEPTH_CMAP",
    "method_color",
    "first_rgb_conv",
    "first_layer_kernels",
    "read_lightning_metrics",
    "plot_gradient_field",
    "plot_first_layer_kernels",
    "plot_predictions",
    "plot_label_efficiency",
    "plot_training_curves",
    "write_report_index",
]

DPI = 150
DEPTH_CMAP = "magma_r"  # perceptual; reversed so that near surfaces are bright, far ones dark
INVALID_COLOR = (0.62, 0.64, 0.66)  # neutral grey: not a colour of magma
_SIM_KEYS = ("train/pos_sim", "train/neg_sim")

# Fixed colours for the usual methods, so a method looks the same in every figure.
_KNOWN_COLORS = {
    "random": "#7f7f7f",
    "scratch": "#7f7f7f",
    "imagenet": "#2ca02c",
    "moco": "#1f77b4",
    "grmc": "#d62728",
}
_OTHER_COLORS = ("#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22")

_METRIC_LABELS = {
    "d1": "δ < 1.25  (higher is better)",
    "d2": "δ < 1.25²  (higher is better)",
    "d3": "δ < 1.25³  (higher is better)",
    "rel": "AbsRel  (lower is better)",
    "sq_rel": "SqRel  (lower is better)",
    "rms": "RMSE [m]  (lower is better)",
    "rms_log": "RMSE log  (lower is better)",
    "log10": "log10 error  (lower is better)",
}
_CURVE_TITLES = {
    "train/loss": "training loss",
    "train/lr": "learning rate",
    "train/momentum": "key-encoder momentum",
    "train/queue_filled": "queue fill ratio",
    "val/loss": "validation loss",
}


# --------------------------------------------------------------------------------------
# matplotlib plumbing
# --------------------------------------------------------------------------------------


def _mpl() -> tuple[Any, Any]:
    """``(Figure, FigureCanvasAgg)``, or an ImportError that names the extra to install."""
    try:
        import matplotlib  # noqa: F401
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError(
            "grmc_plugin.report needs matplotlib to draw figures; install the optional extra with "
            "pip install 'grmc-plugin[viz]'"
        ) from exc
    return Figure, FigureCanvasAgg


def _new_figure(width: float, height: float) -> Any:
    Figure, FigureCanvasAgg = _mpl()
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)  # attach the Agg canvas: no pyplot, no GUI backend
    return fig


def _check_png_path(path: str | os.PathLike, func: str) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"{func}: the figure is written as PNG, so path must end in .png, got {str(path)!r}")
    return path


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _writer(write: Any) -> Any:
    """Wrap ``write(tmp)`` so the file ends up world-readable like any other file (umask permitting).

    ``atomic_write``'s temporary file is created 0600 (by ``mkstemp``); a report
    is meant to be opened by others or served, so we restore the usual mode.
    """

    def run(tmp: Path) -> None:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())

    return run


def _save(fig: Any, path: Path) -> Path:
    # No "Software" tag: the bytes do not depend on the installed matplotlib version string.
    return atomic_write(path, _writer(lambda tmp: fig.savefig(tmp, format="png", dpi=DPI, metadata={"Software": None},
                                               bbox_inches="tight", pad_inches=0.06)))


def method_color(name: str, index: int = 0) -> str:
    """The colour a method gets in every figure (fixed for random/imagenet/moco/grmc)."""
    key = name.lower()
    for known, color in _KNOWN_COLORS.items():
        if key == known or key.startswith(known + "-") or key.startswith(known + "_"):
            return color
    return _OTHER_COLORS[index % len(_OTHER_COLORS)]


def _side_colorbar(fig: Any, ax: Any, mappable: Any, label: str | None = None) -> Any:
    """A slim colorbar exactly as tall as the image shown in ``ax``."""
    # An inset in axes coordinates follows the aspect-shrunk image box, where
    # ``fig.colorbar(ax=...)`` would take the height of the whole grid cell.
    cax = ax.inset_axes([1.03, 0.0, 0.045, 1.0])
    cbar = fig.colorbar(mappable, cax=cax)
    cbar.ax.tick_params(labelsize=7)
    if label:
        cbar.set_label(label, fontsize=8)
    return cbar


def _clean_axes(ax: Any) -> None:
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_linewidth(0.5)
        spine.set_color("0.6")


# --------------------------------------------------------------------------------------
# array helpers
# --------------------------------------------------------------------------------------


def _as_numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise ValueError(f"{name}: expected a NumPy array, got an object of type {type(x).__name__}")
    return x


def _display_rgb(rgb: Any, name: str) -> np.ndarray:
    """Float32 ``H x W x 3`` in [0, 1] from RGB/RGBA/gray arrays (uint8, uint16, float in [0, 1]).

    A ``3 x H x W`` tensor (the datasets' layout) is accepted too.
    """
    arr = _as_numpy(rgb, name)
    if arr.ndim == 3 and arr.shape[0] in (1, 3) and arr.shape[2] not in (1, 3, 4):
        arr = np.moveaxis(arr, 0, -1)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 2:
        arr = np.stack([arr] * 3, axis=-1)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name}: expected an H x W x 3 RGB image, got shape {arr.shape}")
    arr = arr[:, :, :3]
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    if arr.dtype == np.uint16:
        return arr.astype(np.float32) / 65535.0
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: the image contains NaN or inf values")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(
                f"{name}: float images must lie in [0, 1] (not normalised), got values in [{lo:.3g}, {hi:.3g}]"
            )
        return arr.astype(np.float32)
    raise ValueError(f"{name}: unsupported dtype {arr.dtype}; expected uint8, uint16 or float in [0, 1]")


def _as_depth(x: Any, name: str) -> np.ndarray:
    arr = _as_numpy(x, name)
    arr = np.squeeze(arr) if arr.ndim > 2 else arr
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name}: expected an H x W depth map, got shape {_as_numpy(x, name).shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected a numeric depth map, got dtype {arr.dtype}")
    return arr.astype(np.float32)


def _resize(arr: np.ndarray, size: tuple[int, int], *, interpolation: int | None = None) -> np.ndarray:
    """Resize ``arr`` (H x W or H x W x C) to ``size = (H, W)``; non-finite pixels stay non-finite."""
    h, w = size
    if arr.shape[:2] == (h, w):
        return arr
    if interpolation is None:
        shrinking = arr.shape[0] > h or arr.shape[1] > w
        interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    finite = np.isfinite(arr)
    out = cv2.resize(np.where(finite, arr, 0).astype(np.float32), (w, h), interpolation=interpolation)
    if not finite.all():
        keep = cv2.resize(finite.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
        out = np.where(keep, out, np.nan)
    return out


# --------------------------------------------------------------------------------------
# Fig. 3: the gradient field
# --------------------------------------------------------------------------------------


def plot_gradient_field(
    rgb: np.ndarray, path: str | os.PathLike, *, low: float = DEFAULT_LOW, high: float = DEFAULT_HIGH
) -> Path:
    """Fig. 3 of the paper: image, Sobel magnitude ``|E|``, Canny mask ``B`` and ``G = B * |E|``.

    All three maps come from :mod:`grmc_plugin.gradient_field` (the same code
    that makes the pretraining keys); ``G`` is normalised to [0, 1] as the key is.
    ``rgb`` is anything :func:`~grmc_plugin.gradient_field.gradient_field` accepts
    (RGB/RGBA/gray arrays of uint8, uint16 or float in [0, 1], PIL images).
    """
    path = _check_png_path(path, "plot_gradient_field")
    if hasattr(rgb, "convert") and not isinstance(rgb, np.ndarray):  # a PIL image
        rgb = np.asarray(rgb.convert("RGB"))
    lum = to_luminance(rgb)  # validates the image and names the problem
    magnitude = sobel_magnitude(lum)
    mask = canny_mask(lum, low, high)
    field = gradient_field(rgb, low, high)
    image = _display_rgb(rgb, "plot_gradient_field: rgb")

    h, w = lum.shape
    panel_w = float(np.clip(w / DPI, 2.4, 3.6))
    panel_h = panel_w * h / w
    fig = _new_figure(4 * panel_w + 1.0, panel_h + 0.75)
    axes = fig.subplots(1, 4)
    upsampled = panel_w * DPI > 1.5 * w  # pixel-exact masks for small images
    interp = "nearest" if upsampled else "antialiased"

    axes[0].imshow(image, interpolation="antialiased")
    axes[0].set_title("image")
    im_e = axes[1].imshow(magnitude, cmap="inferno", vmin=0.0, interpolation=interp)
    axes[1].set_title("Sobel magnitude |E|")
    _side_colorbar(fig, axes[1], im_e)
    axes[2].imshow(mask, cmap="gray", vmin=0, vmax=1, interpolation=interp)
    axes[2].set_title(f"Canny mask B ({100.0 * mask.mean():.1f}% edges)\nlow={low:g}, high={high:g}", fontsize=9)
    im_g = axes[3].imshow(field, cmap="inferno", vmin=0.0, vmax=1.0, interpolation=interp)
    axes[3].set_title("gradient field G = B·|E| / max")
    _side_colorbar(fig, axes[3], im_g)
    for ax in axes:
        _clean_axes(ax)
        ax.title.set_fontsize(9)
    return _save(fig, path)


# --------------------------------------------------------------------------------------
# Fig. 5: first-layer kernels
# --------------------------------------------------------------------------------------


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


def _kernel_mosaic(weight: torch.Tensor, max_kernels: int) -> tuple[np.ndarray, int]:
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
    path = _check_png_path(path, "plot_first_layer_kernels")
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
        mosaic, shown = _kernel_mosaic(weight, max_kernels)
        kh, kw = weight.shape[-2:]
        info = f"{name}: {kh}×{kw}, {shown} of {weight.shape[0]} kernels"
        grids.append((str(label), info, mosaic))

    n = len(grids)
    panel = 3.2
    fig = _new_figure(n * panel + 0.3, panel + 0.9)
    axes = np.atleast_1d(fig.subplots(1, n))
    for ax, (label, info, mosaic) in zip(axes, grids):
        ax.imshow(mosaic, interpolation="nearest")
        ax.set_title(f"{label}\n{info}", fontsize=9)
        ax.set_axis_off()
    fig.suptitle("first-layer kernels (each min-max normalised on its own)", fontsize=10)
    return _save(fig, path)


# --------------------------------------------------------------------------------------
# Fig. 4: predictions
# --------------------------------------------------------------------------------------


def _abs_rel(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float | None:
    p, g = pred[valid], gt[valid]
    ok = np.isfinite(p)
    if not ok.any():
        return None
    return float(np.mean(np.abs(p[ok] - g[ok]) / g[ok]))


def plot_predictions(
    rgbs: Sequence[np.ndarray],
    gts: Sequence[np.ndarray],
    preds: Mapping[str, Sequence[np.ndarray]],
    path: str | os.PathLike,
    *,
    max_depth: float | None = None,
    names: Sequence[str] | None = None,
) -> Path:
    """Fig. 4 of the paper: one row per image with RGB, ground truth and each method's depth.

    Colours are shared within a row, over the range of the ground truth's valid
    pixels (finite, > 0 and, with ``max_depth``, <= ``max_depth``); invalid
    ground-truth pixels are grey. Predictions and images of another resolution
    are resized to the ground truth's for display. Each prediction is labelled
    with its AbsRel on this image (all valid ground-truth pixels, no crop, so
    it may differ from the protocol's table numbers).
    """
    path = _check_png_path(path, "plot_predictions")
    rgbs, gts = list(rgbs), list(gts)
    if not gts:
        raise ValueError("plot_predictions: no images given")
    if len(rgbs) != len(gts):
        raise ValueError(f"plot_predictions: got {len(rgbs)} images but {len(gts)} ground-truth maps")
    if not isinstance(preds, Mapping):
        raise ValueError("plot_predictions: preds must be a dict {method: [depth map per image]}")
    for method, maps in preds.items():
        if len(maps) != len(gts):
            raise ValueError(f"plot_predictions: method {method!r} has {len(maps)} predictions for {len(gts)} images")
    if names is not None and len(names) != len(gts):
        raise ValueError(f"plot_predictions: got {len(names)} names for {len(gts)} images")
    if max_depth is not None and not (np.isfinite(max_depth) and max_depth > 0):
        raise ValueError(f"plot_predictions: max_depth must be a positive number, got {max_depth!r}")

    _mpl()  # the extra's ImportError before matplotlib's own
    from matplotlib import colormaps

    cmap = colormaps[DEPTH_CMAP].with_extremes(bad=INVALID_COLOR)
    rows = []
    any_invalid = False
    for i, (rgb, gt_raw) in enumerate(zip(rgbs, gts)):
        gt = _as_depth(gt_raw, f"plot_predictions: gts[{i}]")
        valid = np.isfinite(gt) & (gt > 0)
        if max_depth is not None:
            valid &= gt <= max_depth
        any_invalid |= not valid.all()
        size = gt.shape
        image = _resize(_display_rgb(rgb, f"plot_predictions: rgbs[{i}]"), size)
        maps = {
            m: _resize(_as_depth(v[i], f"plot_predictions: preds[{m!r}][{i}]"), size) for m, v in preds.items()
        }
        if valid.any():
            vmin, vmax = float(gt[valid].min()), float(gt[valid].max())
        else:  # nothing to anchor the colours on: fall back to the predictions' range
            finite = [p[np.isfinite(p)] for p in maps.values()]
            finite = np.concatenate(finite) if finite else np.zeros(0)
            vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        if vmax - vmin < 1e-6:
            vmin, vmax = vmin - 0.5, vmax + 0.5
        rows.append((image, np.where(valid, gt, np.nan), valid, maps, vmin, vmax))

    ncols = 2 + len(preds)
    panel_w = float(np.clip(10.0 / ncols, 1.5, 2.2))  # ~330 px panels keep 5 columns under 2k px
    ratios = [r[1].shape[0] / r[1].shape[1] for r in rows]
    height = panel_w * sum(ratios) + 0.12 * len(rows) + 0.55  # panels, gaps, column headers
    fig = _new_figure(ncols * panel_w + 0.9, height)
    axes = np.asarray(fig.subplots(len(rows), ncols, squeeze=False, gridspec_kw={"height_ratios": ratios}))
    headers = ["RGB", "ground truth" + ("\n(grey: invalid)" if any_invalid else ""), *map(str, preds)]
    for r, (image, gt, valid, maps, vmin, vmax) in enumerate(rows):
        ax_row = axes[r]
        ax_row[0].imshow(image)
        im = ax_row[1].imshow(gt, cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
        for c, (method, pred) in enumerate(maps.items(), start=2):
            ax_row[c].imshow(pred, cmap=cmap, vmin=vmin, vmax=vmax)
            rel = _abs_rel(pred, gt, valid)
            if rel is not None:
                ax_row[c].text(
                    0.03, 0.04, f"rel {rel:.3f}", transform=ax_row[c].transAxes, fontsize=7, color="white",
                    bbox=dict(boxstyle="round,pad=0.2", facecolor="black", alpha=0.55, linewidth=0),
                )
        for ax in ax_row:
            _clean_axes(ax)
        ax_row[0].set_ylabel(names[r] if names is not None else f"#{r + 1}", fontsize=8)
        cbar = fig.colorbar(im, ax=list(ax_row), fraction=0.025, pad=0.01)
        cbar.set_label("depth [m]", fontsize=8)
        cbar.ax.tick_params(labelsize=7)
    for ax, header in zip(axes[0], headers):
        ax.set_title(header, fontsize=9)
    return _save(fig, path)


# --------------------------------------------------------------------------------------
# label efficiency
# --------------------------------------------------------------------------------------


def _fraction(key: Any, where: str) -> float:
    try:
        frac = float(key)
    except (TypeError, ValueError):
        raise ValueError(f"plot_label_efficiency: {where}: label fraction {key!r} is not a number") from None
    if not (0.0 < frac <= 1.0):
        raise ValueError(
            f"plot_label_efficiency: {where}: label fraction {key!r} must lie in (0, 1] (use 0.1 for 10%)"
        )
    return frac


def _percent(x: float, _pos: Any = None) -> str:
    return f"{100.0 * x:.3g}%"


def plot_label_efficiency(
    results: Mapping[str, Mapping[float, Sequence[float]]],
    path: str | os.PathLike,
    *,
    metric: str = "d1",
    paper: Mapping[str, Mapping[float, float]] | None = None,
) -> Path:
    """A metric against the fraction of labelled images (log x axis), one line per method.

    ``results[method][fraction]`` lists the metric over seeds; the line is the
    mean and the shaded band (error bars for a single fraction) is +- the sample
    standard deviation where there are at least two seeds; each seed is also
    drawn as a faint dot. ``paper[method][fraction]`` values (same units) are
    drawn dashed for reference. Fractions may be given as strings (JSON keys).
    """
    path = _check_png_path(path, "plot_label_efficiency")
    if not isinstance(results, Mapping) or not results:
        raise ValueError("plot_label_efficiency: results must be a non-empty dict {method: {fraction: [values]}}")
    curves = []
    for method, by_frac in results.items():
        if not isinstance(by_frac, Mapping) or not by_frac:
            raise ValueError(f"plot_label_efficiency: method {method!r} has no results")
        points = []
        for key, values in by_frac.items():
            frac = _fraction(key, f"method {method!r}")
            vals = np.atleast_1d(np.asarray(values, dtype=np.float64))
            if vals.size == 0:
                raise ValueError(f"plot_label_efficiency: method {method!r} has no value at fraction {key!r}")
            if not np.all(np.isfinite(vals)):
                raise ValueError(
                    f"plot_label_efficiency: method {method!r} at fraction {key!r} has non-finite {metric} "
                    f"values {vals.tolist()} (a diverged run?)"
                )
            points.append((frac, vals))
        points.sort(key=lambda p: p[0])
        curves.append((str(method), points))

    fig = _new_figure(6.4, 4.2)
    ax = fig.subplots()
    fractions: set[float] = set()
    colors: dict[str, str] = {}
    for idx, (method, points) in enumerate(curves):
        color = colors[method] = method_color(method, idx)
        x = np.array([p[0] for p in points])
        mean = np.array([p[1].mean() for p in points])
        std = np.array([p[1].std(ddof=1) if p[1].size > 1 else 0.0 for p in points])
        counts = sorted({p[1].size for p in points})
        seeds = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"
        label = f"{method} ({seeds} seed{'s' if counts[-1] > 1 else ''})"
        fractions.update(x.tolist())
        ax.plot(x, mean, marker="o", markersize=4, linewidth=1.8, color=color, label=label, zorder=3)
        if (std > 0).any():
            if len(x) > 1:
                ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.18, linewidth=0)
            else:
                ax.errorbar(x, mean, yerr=std, color=color, capsize=4, linewidth=1.2)
        for frac, vals in points:
            if vals.size > 1:
                ax.scatter(np.full(vals.size, frac), vals, s=9, color=color, alpha=0.45, linewidths=0, zorder=2)
    for idx, (method, by_frac) in enumerate((paper or {}).items(), start=len(curves)):
        pts = sorted((_fraction(k, f"paper method {method!r}"), float(v)) for k, v in by_frac.items())
        if not pts:
            continue
        color = colors.get(str(method), method_color(str(method), idx))
        fractions.update(p[0] for p in pts)
        ax.plot(*zip(*pts), linestyle="--", marker="x", markersize=5, linewidth=1.2, color=color,
                alpha=0.8, label=f"{method} (paper)")

    from matplotlib.ticker import FuncFormatter, NullLocator

    ax.set_xscale("log")
    ticks = sorted(fractions)
    ax.set_xticks(ticks)
    ax.xaxis.set_major_formatter(FuncFormatter(_percent))
    ax.xaxis.set_minor_locator(NullLocator())
    if len(ticks) == 1:
        ax.set_xlim(ticks[0] / 2.0, min(1.0, ticks[0]) * 2.0)
    ax.set_xlabel("fraction of labelled training images (log scale)")
    ax.set_ylabel(_METRIC_LABELS.get(metric, metric))
    ax.set_title(f"label efficiency: {metric}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, frameon=False)
    return _save(fig, path)


# --------------------------------------------------------------------------------------
# training curves
# --------------------------------------------------------------------------------------


def read_lightning_metrics(path: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{column: (steps, values)}`` from a Lightning ``CSVLogger`` ``metrics.csv``.

    Empty and non-numeric cells are skipped (Lightning writes one row per
    logging call, leaving the other columns empty), points are sorted by step.
    Raises :class:`~grmc_plugin.errors.DataFormatError` when the file is
    missing or has no ``step`` column.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{path}: metrics file not found (expected a Lightning CSVLogger metrics.csv)")
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        columns = list(reader.fieldnames or [])
        if "step" not in columns:
            raise DataFormatError(f"{path}: no 'step' column (columns: {columns}); is it a Lightning metrics.csv?")
        points: dict[str, list[tuple[float, float]]] = {c: [] for c in columns if c not in ("step", "epoch")}
        for row in reader:
            try:
                step = float(row.get("step") or "nan")
            except ValueError:
                continue
            if not math.isfinite(step):
                continue
            for col, pts in points.items():
                cell = (row.get(col) or "").strip()
                try:
                    value = float(cell)
                except ValueError:
                    continue
                if math.isfinite(value):
                    pts.append((step, value))
    out = {}
    for col, pts in points.items():
        if pts:
            pts.sort(key=lambda p: p[0])
            arr = np.asarray(pts, dtype=np.float64)
            out[col] = (arr[:, 0], arr[:, 1])
    return out


def _smooth(values: np.ndarray) -> np.ndarray | None:
    """Bias-corrected exponential moving average over ~1/25 of the curve (None when too short)."""
    n = values.size
    if n < 12:
        return None
    alpha = 2.0 / (max(2, n // 25) + 1.0)
    out = np.empty_like(values)
    acc, norm = 0.0, 0.0
    for i, v in enumerate(values):
        acc = (1 - alpha) * acc + alpha * v
        norm = (1 - alpha) * norm + alpha
        out[i] = acc / norm
    return out


def _draw_curve(ax: Any, steps: np.ndarray, values: np.ndarray, color: str, label: str, style: str = "-") -> None:
    smooth = _smooth(values)
    if smooth is None:
        ax.plot(steps, values, style, color=color, linewidth=1.5, marker="." if values.size < 12 else None,
                label=label)
    else:
        ax.plot(steps, values, style, color=color, linewidth=0.8, alpha=0.25)
        ax.plot(steps, smooth, style, color=color, linewidth=1.6, label=label)


def plot_training_curves(
    csv_paths: Mapping[str, str | os.PathLike],
    path: str | os.PathLike,
    *,
    keys: Sequence[str] = ("train/loss",),
    similarity: bool = True,
) -> Path:
    """Training curves against step from Lightning ``metrics.csv`` files, one colour per method.

    One panel per column in ``keys`` and, with ``similarity``, one panel with the
    mean positive (solid) and negative (dashed) cosine similarity of the
    contrastive methods (``train/pos_sim``, ``train/neg_sim``). Long curves are
    drawn faintly with a moving average on top. A column missing from some
    files is simply left out for those methods, a panel no file has data for
    is dropped (with a warning); ``ValueError`` only when nothing is left.
    """
    path = _check_png_path(path, "plot_training_curves")
    if not isinstance(csv_paths, Mapping) or not csv_paths:
        raise ValueError("plot_training_curves: csv_paths must be a non-empty dict {method: metrics.csv path}")
    data = {str(m): read_lightning_metrics(p) for m, p in csv_paths.items()}
    panels: list[tuple[str, list[str]]] = [(k, [k]) for k in keys if not (similarity and k in _SIM_KEYS)]
    if similarity:
        panels.append(("similarity", list(_SIM_KEYS)))
    kept = [(t, cols) for t, cols in panels if any(c in d for d in data.values() for c in cols)]
    if not kept:
        found = sorted({c for d in data.values() for c in d})
        raise ValueError(
            f"plot_training_curves: none of the files has any of the columns {list(keys)}"
            f"{' or ' + str(list(_SIM_KEYS)) if similarity else ''}; columns found: {found}"
        )
    for title, cols in panels:
        if (title, cols) not in kept and title != "similarity":  # similarity is optional (MoCo-style runs only)
            warnings.warn(f"plot_training_curves: no file has a {title!r} column; its panel is left out", stacklevel=2)

    fig = _new_figure(4.3 * len(kept) + 0.3, 3.3)
    axes = np.atleast_1d(fig.subplots(1, len(kept)))
    for ax, (title, cols) in zip(axes, kept):
        for idx, (method, cols_data) in enumerate(data.items()):
            color = method_color(method, idx)
            if title == "similarity":
                for col, style, kind in zip(cols, ("-", "--"), ("positive", "negative")):
                    if col in cols_data:
                        _draw_curve(ax, *cols_data[col], color, f"{method} {kind}", style)
            elif cols[0] in cols_data:
                _draw_curve(ax, *cols_data[cols[0]], color, method)
        if title == "similarity":
            ax.set_title("cosine similarity: positive (solid) / negative (dashed)", fontsize=9)
            ax.set_ylabel("mean cosine similarity")
        else:
            ax.set_title(_CURVE_TITLES.get(title, title), fontsize=10)
            ax.set_ylabel(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, frameon=False)
    return _save(fig, path)


# --------------------------------------------------------------------------------------
# index.md / index.html
# --------------------------------------------------------------------------------------


def _inline(text: str) -> str:
    """Escape HTML, then render `code`, **bold** and *emphasis*."""
    out = html.escape(text, quote=False)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    out = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", out)
    return re.sub(r"(?<![\w*])\*([^*\s][^*]*)\*(?![\w*])", r"<em>\1</em>", out)


def _cells(line: str) -> list[str]:
    line = line.strip()
    if line.startswith("|"):
        line = line[1:]
    if line.endswith("|") and not line.endswith("\\|"):
        line = line[:-1]
    return [c.strip() for c in re.split(r"(?<!\\)\|", line)]


_SEPARATOR = re.compile(r"^\s*\|?\s*:?-{1,}:?\s*(\|\s*:?-{1,}:?\s*)*\|?\s*$")


def _markdown_to_html(text: str) -> str:
    """The subset of Markdown the report uses: headings, pipe tables, lists, code fences, paragraphs."""
    lines = text.splitlines()
    out: list[str] = []
    para: list[str] = []

    def flush() -> None:
        if para:
            out.append(f"<p>{_inline(' '.join(para))}</p>")
            para.clear()

    i = 0
    while i < len(lines):
        line = lines[i]
        stripped = line.strip()
        if stripped.startswith("```"):
            flush()
            j = i + 1
            while j < len(lines) and not lines[j].strip().startswith("```"):
                j += 1
            out.append("<pre>" + html.escape("\n".join(lines[i + 1 : j])) + "</pre>")
            i = j + 1
            continue
        heading = re.match(r"^(#{1,6})\s+(.*)$", stripped)
        if heading:
            flush()
            level = len(heading.group(1))
            out.append(f"<h{level}>{_inline(heading.group(2).rstrip('#').strip())}</h{level}>")
        elif "|" in stripped and i + 1 < len(lines) and _SEPARATOR.match(lines[i + 1]):
            flush()
            header = _cells(stripped)
            aligns = []
            for spec in _cells(lines[i + 1]):
                left, right = spec.startswith(":"), spec.endswith(":")
                aligns.append("center" if left and right else "right" if right else "left")
            rows = []
            i += 2
            while i < len(lines) and "|" in lines[i] and lines[i].strip():
                rows.append(_cells(lines[i]))
                i += 1

            def cell(tag: str, k: int, value: str) -> str:
                align = aligns[k] if k < len(aligns) else "left"
                return f'<{tag} style="text-align:{align}">{_inline(value)}</{tag}>'

            out.append("<table>")
            out.append("<thead><tr>" + "".join(cell("th", k, v) for k, v in enumerate(header)) + "</tr></thead>")
            out.append("<tbody>")
            for row in rows:
                out.append("<tr>" + "".join(cell("td", k, v) for k, v in enumerate(row)) + "</tr>")
            out.append("</tbody></table>")
            continue
        elif re.match(r"^[-*]\s+", stripped):
            flush()
            items = []
            while i < len(lines) and re.match(r"^[-*]\s+", lines[i].strip()):
                item = _inline(re.sub(r"^[-*]\s+", "", lines[i].strip()))
                items.append(f"<li>{item}</li>")
                i += 1
            out.append("<ul>" + "".join(items) + "</ul>")
            continue
        elif not stripped:
            flush()
        else:
            para.append(stripped)
        i += 1
    flush()
    return "\n".join(out)


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 1100px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.7em; font-variant-numeric: tabular-nums; }
thead th { background: #f2f2f2; }
tbody tr:nth-child(even) { background: #fafafa; }
figure { margin: 1.5em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
code, pre { background: #f5f5f5; border-radius: 3px; padding: 0 0.25em; }
pre { padding: 0.6em; overflow-x: auto; }
"""


def _relative_url(target: Path, base: Path) -> str:
    try:
        rel = Path(os.path.relpath(target.resolve(), base.resolve())).as_posix()
    except ValueError:  # another drive on Windows: no relative path exists
        return target.resolve().as_uri()
    return urllib.parse.quote(rel)


def write_report_index(
    report_dir: str | os.PathLike,
    *,
    title: str,
    tables_markdown: str,
    figures: Mapping[str, str | os.PathLike],
    notes: str = "",
) -> Path:
    """Write ``report_dir/index.md`` and a self-contained ``report_dir/index.html``; return the ``.md`` path.

    The page holds the title, ``notes`` (Markdown), ``tables_markdown`` and then
    the ``figures`` in the dict's order, each under its caption (the key) and
    referenced by a path relative to ``report_dir``. The HTML has inline CSS
    and no scripts or external resources; images are linked, not inlined.
    Raises ``FileNotFoundError`` for a figure that does not exist.
    """
    report_dir = Path(report_dir)
    entries = []
    for caption, fig_path in figures.items():
        fig_path = Path(fig_path)
        if not fig_path.is_absolute() and not fig_path.exists() and (report_dir / fig_path).exists():
            fig_path = report_dir / fig_path  # given relative to the report
        if not fig_path.is_file():
            raise FileNotFoundError(f"write_report_index: figure {caption!r}: {fig_path} does not exist")
        entries.append((str(caption), _relative_url(fig_path, report_dir)))

    md = [f"# {title}", ""]
    if notes.strip():
        md += [notes.strip(), ""]
    if tables_markdown.strip():
        md += [tables_markdown.strip(), ""]
    if entries:
        md += ["## Figures", ""]
        for caption, url in entries:
            alt = re.sub(r"([\[\]\\])", r"\\\1", caption)  # brackets would end the link text
            md += [f"### {caption}", "", f"![{alt}]({url})", ""]
    md_text = "\n".join(md).rstrip() + "\n"

    body = [f"<h1>{html.escape(title)}</h1>"]
    if notes.strip():
        body.append(_markdown_to_html(notes))
    if tables_markdown.strip():
        body.append(_markdown_to_html(tables_markdown))
    if entries:
        body.append("<h2>Figures</h2>")
        for caption, url in entries:
            cap = html.escape(caption)
            body.append(
                f'<h3>{cap}</h3>\n<figure><a href="{html.escape(url)}"><img src="{html.escape(url)}" '
                f'alt="{cap}" loading="lazy"></a></figure>'
            )
    html_text = (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
        f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )
    md_path = report_dir / "index.md"
    atomic_write(report_dir / "index.html", _writer(lambda p: p.write_text(html_text, encoding="utf-8")))
    atomic_write(md_path, _writer(lambda p: p.write_text(md_text, encoding="utf-8")))
    return md_path
