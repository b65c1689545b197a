"""Training curves (loss, learning rate, positive/negative similarity, ...) from Lightning ``metrics.csv`` files.

Example::

    >>> import tempfile, pathlib
    >>> from grmc_plugin.report import read_lightning_metrics
    >>> csv_path = pathlib.Path(tempfile.mkdtemp()) / "metrics.csv"
    >>> _ = csv_path.write_text("epoch,step,train/loss,val/loss\\n0,1,2.5,\\n0,0,3.0,\\n0,1,,2.0\\n")
    >>> steps, loss = read_lightning_metrics(csv_path)["train/loss"]
    >>> steps.tolist(), loss.tolist()
    ([0.0, 1.0], [3.0, 2.5])
"""

from __future__ import annotations

import csv
import math
import os
import warnings
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from grmc_plugin.errors import DataFormatError
from grmc_plugin.report.figure import check_png_path, method_color, new_figure, save_figure

__all__ = ["latest_metrics_csv", "read_lightning_metrics", "plot_training_curves"]

_SIM_KEYS = ("train/pos_sim", "train/neg_sim")
_CURVE_TITLES = {
    "train/loss": "training loss",
    "train/lr": "learning rate",
    "train/momentum": "key-encoder momentum",
    "train/queue_filled": "queue fill ratio",
    "val/loss": "validation loss",
}


def latest_metrics_csv(run_dir: str | os.PathLike) -> Path | None:
    """The newest ``logs/version_N/metrics.csv`` of a run (a resumed run logs to a new version), or None."""
    versions = sorted((Path(run_dir) / "logs").glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name[8:]))
    return versions[-1] if versions else None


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
    path = check_png_path(path, "plot_training_curves")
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

    fig = new_figure(4.3 * len(kept) + 0.3, 3.3)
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
    return save_figure(fig, path)
