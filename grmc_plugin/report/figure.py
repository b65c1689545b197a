"""The shared figure plumbing of :mod:`grmc_plugin.report`: canvas, colours, axes style, atomic PNG saving.

Figures are drawn on an explicit Agg canvas instead of through ``pyplot``:
that forces the non-interactive backend for our figures without switching the
backend of a user's notebook or GUI session, and no figure is left registered
in pyplot's global state. matplotlib is imported only when a figure is drawn.

Example::

    >>> from grmc_plugin.report.figure import method_color
    >>> method_color("grmc-resnet18"), method_color("my-method", 1)
    ('#d62728', '#aec7e8')
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from grmc_plugin.io import atomic_write

__all__ = ["DPI", "DEPTH_CMAP", "INVALID_COLOR", "method_color"]

DPI = 150
DEPTH_CMAP = "magma_r"  # perceptual; reversed so that near surfaces are bright, far ones dark
INVALID_COLOR = (0.62, 0.64, 0.66)  # neutral grey: not a colour of magma

# Fixed colours for the usual methods, so a method looks the same in every figure.
_KNOWN_COLORS = {
    "random": "#7f7f7f",
    "scratch": "#7f7f7f",
    "imagenet": "#2ca02c",
    "moco": "#1f77b4",
    "grmc": "#d62728",
    "rotation": "#9467bd",
    "exemplar": "#8c564b",
    "densecl": "#17becf",
    "vicregl": "#bcbd22",
    "detcon": "#ff7f0e",
    "prior": "#222222",  # image-blind: dark, apart from every init
}
# a plug-in's methods, by position (none of the fixed ones, so nothing shares a colour with them)
_OTHER_COLORS = ("#e377c2", "#aec7e8", "#98df8a", "#ffbb78", "#c5b0d5", "#c49c94")


def matplotlib_classes() -> tuple[Any, Any]:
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


def new_figure(width: float, height: float) -> Any:
    Figure, FigureCanvasAgg = matplotlib_classes()
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)  # attach the Agg canvas: no pyplot, no GUI backend
    return fig


def check_png_path(path: str | os.PathLike, func: str) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"{func}: the figure is written as PNG, so path must end in .png, got {str(path)!r}")
    return path


def save_figure(fig: Any, path: Path) -> Path:
    # No "Software" tag: the bytes do not depend on the installed matplotlib version string.
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=DPI, metadata={"Software": None},
                                                      bbox_inches="tight", pad_inches=0.06))


def method_color(name: str, index: int = 0) -> str:
    """The colour a method gets in every figure (fixed for the built-in methods and the prior)."""
    key = name.lower()
    for known, color in _KNOWN_COLORS.items():
        if key == known or key.startswith(known + "-") or key.startswith(known + "_"):
            return color
    return _OTHER_COLORS[index % len(_OTHER_COLORS)]


def side_colorbar(fig: Any, ax: Any, mappable: Any, label: str | None = None) -> Any:
    """A slim colorbar exactly as tall as the image shown in ``ax``."""
    # An inset in axes coordinates follows the aspect-shrunk image box, where
    # ``fig.colorbar(ax=...)`` would take the height of the whole grid cell.
    cax = ax.inset_axes([1.03, 0.0, 0.045, 1.0])
    cbar = fig.colorbar(mappable, cax=cax)
    cbar.ax.tick_params(labelsize=7)
    if label:
        cbar.set_label(label, fontsize=8)
    return cbar


def clean_axes(ax: Any) -> None:
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_linewidth(0.5)
        spine.set_color("0.6")
