"""Depth prediction for image files (``grmc predict``) and depth maps as colour images.

    >>> import numpy as np
    >>> from grmc_plugin.inference import colorize_depth
    >>> colorize_depth(np.linspace(1.0, 4.0, 12).reshape(3, 4)).shape
    (3, 4, 3)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from grmc_plugin.data.folder import load_rgb
from grmc_plugin.data.rgbd_folder import write_depth_png
from grmc_plugin.depth import predict_depth
from grmc_plugin.errors import ConfigError, DataFormatError
from grmc_plugin.finetuning import load_depth_model
from grmc_plugin.io import atomic_write_bytes
from grmc_plugin.runtime import resolve_device

__all__ = ["colorize_depth", "predict_images"]


def colorize_depth(depth: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """A depth map as an RGB uint8 image (near = bright), using OpenCV's magma colormap."""

    finite = np.isfinite(depth) & (depth > 0)
    lo = float(np.percentile(depth[finite], 1)) if vmin is None and finite.any() else (vmin or 0.0)
    hi = float(np.percentile(depth[finite], 99)) if vmax is None and finite.any() else (vmax or 1.0)
    scaled = np.clip((hi - depth) / max(hi - lo, 1e-6), 0, 1)
    color = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    color[~finite] = 0
    return cv2.cvtColor(color, cv2.COLOR_BGR2RGB)


def predict_images(model_path: str | os.PathLike, images: Sequence[str], out_dir: str | os.PathLike, *,
                   flip_tta: bool = True, device: str = "auto", depth_scale: float = 1000.0) -> list[dict[str, str]]:
    """Write ``<stem>_depth.png`` (16-bit, metres x ``depth_scale``) and ``<stem>_depth_color.png`` per image.

    ``depth_scale`` 1000 (default) writes millimetres; use your data's scale
    (e.g. 256 KITTI, 5000 TUM) so the PNG reads back through the ``rgb/`` +
    ``depth/`` folder reader with the same ``depth_scale``.

    Depth is clipped to the model's ``[min_depth, max_depth]``, the range it
    was trained and is evaluated in (an unclipped DenseDepth output reaches
    100 m on images unlike its training data); each row says which fraction
    of the pixels was clipped.
    """

    if isinstance(depth_scale, bool) or not isinstance(depth_scale, (int, float)) or not depth_scale > 0:
        raise ConfigError(f"depth_scale must be > 0 (stored value / scale = metres; 1000 for mm), got {depth_scale!r}")
    model = load_depth_model(model_path).to(resolve_device(device))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for image in images:
        path = Path(image)
        if not path.is_file():
            raise DataFormatError(f"{path}: no such image file")
        rgb = np.asarray(load_rgb(path))
        raw = predict_depth(model, rgb, flip_tta=flip_tta)
        lo, hi = float(model.hparams.min_depth), float(model.hparams.max_depth)
        depth = np.clip(raw, lo, hi)
        clipped = float(np.mean((raw < lo) | (raw > hi)))
        raw_path, color_path = out / f"{path.stem}_depth.png", out / f"{path.stem}_depth_color.png"
        write_depth_png(raw_path, depth, depth_scale)
        _write_png(color_path, cv2.cvtColor(colorize_depth(depth), cv2.COLOR_RGB2BGR))
        written.append({"image": str(path), "depth_png_mm": str(raw_path), "color_png": str(color_path),
                        "min_m": float(depth.min()), "max_m": float(depth.max()), "clipped_fraction": clipped,
                        "range_m": (lo, hi), "depth_scale": float(depth_scale)})
    return written


def _write_png(path: Path, array: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", array)
    if not ok:  # pragma: no cover - OpenCV encodes uint8/uint16 PNGs
        raise RuntimeError(f"could not encode {path}")
    atomic_write_bytes(path, buf.tobytes())
