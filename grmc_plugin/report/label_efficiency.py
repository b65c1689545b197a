"""A depth metric against the fraction of labelled training images, one line per method (mean +- std over seeds).

Example::

    >>> import tempfile, pathlib
    >>> from grmc_plugin.report import plot_label_efficiency
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "le.png"
    >>> plot_label_efficiency({"grmc": {0.1: [0.60, 0.62], 1.0: [0.80]}}, out).name
    'le.png'
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from grmc_plugin.report.figure import check_png_path, method_color, new_figure, save_figure

__all__ = ["plot_label_efficiency"]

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


def _collect_curves(
    results: Mapping[str, Mapping[float, Sequence[float]]], metric: str
) -> list[tuple[str, list[tuple[float, np.ndarray]]]]:
    """``[(method, [(fraction, values over seeds), ...] sorted by fraction), ...]``, validated."""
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
    return curves


def _draw_measured(ax: Any, method: str, points: Sequence[tuple[float, np.ndarray]], color: str) -> list[float]:
    """Mean line, +- std band (or error bar) and one dot per seed; returns the fractions drawn."""
    x = np.array([p[0] for p in points])
    mean = np.array([p[1].mean() for p in points])
    std = np.array([p[1].std(ddof=1) if p[1].size > 1 else 0.0 for p in points])
    counts = sorted({p[1].size for p in points})
    seeds = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"
    label = f"{method} ({seeds} seed{'s' if counts[-1] > 1 else ''})"
    ax.plot(x, mean, marker="o", markersize=4, linewidth=1.8, color=color, label=label, zorder=3)
    if (std > 0).any():
        if len(x) > 1:
            ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.18, linewidth=0)
        else:
            ax.errorbar(x, mean, yerr=std, color=color, capsize=4, linewidth=1.2)
    for frac, vals in points:
        if vals.size > 1:
            ax.scatter(np.full(vals.size, frac), vals, s=9, color=color, alpha=0.45, linewidths=0, zorder=2)
    return x.tolist()


def _draw_paper(
    ax: Any, paper: Mapping[str, Mapping[float, float]], colors: Mapping[str, str], start: int
) -> set[float]:
    """The paper's values, dashed, in the colour of the measured method of the same name; returns the fractions."""
    fractions: set[float] = set()
    for idx, (method, by_frac) in enumerate(paper.items(), start=start):
        pts = sorted((_fraction(k, f"paper method {method!r}"), float(v)) for k, v in by_frac.items())
        if not pts:
            continue
        color = colors.get(str(method), method_color(str(method), idx))
        fractions.update(p[0] for p in pts)
        ax.plot(*zip(*pts), linestyle="--", marker="x", markersize=5, linewidth=1.2, color=color,
                alpha=0.8, label=f"{method} (paper)")
    return fractions


def _format_axes(ax: Any, fractions: set[float], metric: str) -> None:
    # matplotlib is the optional viz extra
    from matplotlib.ticker import FuncFormatter, NullLocator

    ax.set_xscale("log")
    ticks = sorted(fractions)
    ax.set_xticks(ticks)  # one tick per fraction that has data: the log axis' own ticks would fall between them
    ax.xaxis.set_major_formatter(FuncFormatter(_percent))
    ax.xaxis.set_minor_locator(NullLocator())
    if len(ticks) == 1:
        ax.set_xlim(ticks[0] / 2.0, min(1.0, ticks[0]) * 2.0)
    ax.set_xlabel("fraction of labelled training images (log scale)")
    ax.set_ylabel(_METRIC_LABELS.get(metric, metric))
    ax.set_title(f"label efficiency: {metric}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, frameon=False)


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
    path = check_png_path(path, "plot_label_efficiency")
    curves = _collect_curves(results, metric)

    fig = new_figure(6.4, 4.2)
    ax = fig.subplots()
    fractions: set[float] = set()
    colors: dict[str, str] = {}
    for idx, (method, points) in enumerate(curves):
        colors[method] = method_color(method, idx)
        fractions.update(_draw_measured(ax, method, points, colors[method]))
    fractions |= _draw_paper(ax, paper or {}, colors, start=len(curves))
    _format_axes(ax, fractions, metric)
    return save_figure(fig, path)
