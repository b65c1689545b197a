"""Fig. 4 of the paper: one row per image with RGB, ground truth and each method's predicted depth.

Example::

    >>> import tempfile, pathlib
    >>> import numpy as np
    >>> from grmc_plugin.report import plot_predictions
    >>> rgb, gt = np.zeros((16, 16, 3), np.uint8), np.linspace(1, 5, 256).reshape(16, 16)
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "fig4.png"
    >>> plot_predictions([rgb], [gt], {"grmc": [gt[::2, ::2] * 1.1]}, out).name
    'fig4.png'
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from grmc_plugin.report.arrays import as_depth, display_rgb, resize_array
from grmc_plugin.report.figure import DEPTH_CMAP, INVALID_COLOR, check_png_path, clean_axes, matplotlib_classes, new_figure, save_figure

__all__ = ["plot_predictions"]


class _Row(NamedTuple):
    """One image's panels, all at the ground truth's resolution, and the colour range they share."""

    image: np.ndarray
    gt: np.ndarray  # NaN where invalid, so the colormap's "bad" colour marks it
    valid: np.ndarray
    maps: dict[str, np.ndarray]
    vmin: float
    vmax: float


def _abs_rel(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float | None:
    p, g = pred[valid], gt[valid]
    ok = np.isfinite(p)
    if not ok.any():
        return None
    return float(np.mean(np.abs(p[ok] - g[ok]) / g[ok]))


def _check_inputs(
    rgbs: list, gts: list, preds: Any, names: Sequence[str] | None, max_depth: float | None
) -> None:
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


def _color_range(gt: np.ndarray, valid: np.ndarray, maps: Mapping[str, np.ndarray]) -> tuple[float, float]:
    if valid.any():
        vmin, vmax = float(gt[valid].min()), float(gt[valid].max())
    else:  # nothing to anchor the colours on: fall back to the predictions' range
        finite = [p[np.isfinite(p)] for p in maps.values()]
        finite = np.concatenate(finite) if finite else np.zeros(0)
        vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if vmax - vmin < 1e-6:
        vmin, vmax = vmin - 0.5, vmax + 0.5
    return vmin, vmax


def _prepare_row(
    i: int, rgb: Any, gt_raw: Any, preds: Mapping[str, Sequence[Any]], max_depth: float | None
) -> _Row:
    gt = as_depth(gt_raw, f"plot_predictions: gts[{i}]")
    valid = np.isfinite(gt) & (gt > 0)
    if max_depth is not None:
        valid &= gt <= max_depth
    size = gt.shape
    image = resize_array(display_rgb(rgb, f"plot_predictions: rgbs[{i}]"), size)
    maps = {m: resize_array(as_depth(v[i], f"plot_predictions: preds[{m!r}][{i}]"), size) for m, v in preds.items()}
    vmin, vmax = _color_range(gt, valid, maps)
    return _Row(image, np.where(valid, gt, np.nan), valid, maps, vmin, vmax)


def _draw_row(fig: Any, ax_row: Sequence[Any], row: _Row, cmap: Any, label: str) -> None:
    ax_row[0].imshow(row.image)
    im = ax_row[1].imshow(row.gt, cmap=cmap, vmin=row.vmin, vmax=row.vmax, interpolation="nearest")
    for c, pred in enumerate(row.maps.values(), start=2):
        ax_row[c].imshow(pred, cmap=cmap, vmin=row.vmin, vmax=row.vmax)
        rel = _abs_rel(pred, row.gt, row.valid)
        if rel is not None:
            ax_row[c].text(
                0.03, 0.04, f"rel {rel:.3f}", transform=ax_row[c].transAxes, fontsize=7, color="white",
                bbox=dict(boxstyle="round,pad=0.2", facecolor="black", alpha=0.55, linewidth=0),
            )
    for ax in ax_row:
        clean_axes(ax)
    ax_row[0].set_ylabel(label, fontsize=8)
    cbar = fig.colorbar(im, ax=list(ax_row), fraction=0.025, pad=0.01)
    cbar.set_label("depth [m]", fontsize=8)
    cbar.ax.tick_params(labelsize=7)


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
    path = check_png_path(path, "plot_predictions")
    rgbs, gts = list(rgbs), list(gts)
    _check_inputs(rgbs, gts, preds, names, max_depth)

    matplotlib_classes()  # the extra's ImportError before matplotlib's own
    # matplotlib is the optional viz extra
    from matplotlib import colormaps

    cmap = colormaps[DEPTH_CMAP].with_extremes(bad=INVALID_COLOR)
    rows = [_prepare_row(i, rgb, gt, preds, max_depth) for i, (rgb, gt) in enumerate(zip(rgbs, gts))]
    any_invalid = any(not r.valid.all() for r in rows)

    ncols = 2 + len(preds)
    panel_w = float(np.clip(10.0 / ncols, 1.5, 2.2))  # ~330 px panels keep 5 columns under 2k px
    ratios = [r.gt.shape[0] / r.gt.shape[1] for r in rows]
    height = panel_w * sum(ratios) + 0.12 * len(rows) + 0.55  # panels, gaps, column headers
    fig = new_figure(ncols * panel_w + 0.9, height)
    axes = np.asarray(fig.subplots(len(rows), ncols, squeeze=False, gridspec_kw={"height_ratios": ratios}))
    headers = ["RGB", "ground truth" + ("\n(grey: invalid)" if any_invalid else ""), *map(str, preds)]
    for r, row in enumerate(rows):
        _draw_row(fig, axes[r], row, cmap, names[r] if names is not None else f"#{r + 1}")
    for ax, header in zip(axes[0], headers):
        ax.set_title(header, fontsize=9)
    return save_figure(fig, path)
