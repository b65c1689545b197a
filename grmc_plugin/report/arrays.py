"""Arrays in, display-ready arrays out: RGB images and depth maps as :mod:`grmc_plugin.report` draws them.

Example::

    >>> import numpy as np
    >>> from grmc_plugin.report.arrays import display_rgb, resize_array
    >>> rgb = display_rgb(np.full((2, 2, 3), 255, np.uint8), "rgb")
    >>> rgb.dtype.name, float(rgb.max()), resize_array(rgb, (4, 4)).shape
    ('float32', 1.0, (4, 4, 3))
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch


def _as_numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise ValueError(f"{name}: expected a NumPy array, got an object of type {type(x).__name__}")
    return x


def display_rgb(rgb: Any, name: str) -> np.ndarray:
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


def as_depth(x: Any, name: str) -> np.ndarray:
    arr = _as_numpy(x, name)
    arr = np.squeeze(arr) if arr.ndim > 2 else arr
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name}: expected an H x W depth map, got shape {_as_numpy(x, name).shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected a numeric depth map, got dtype {arr.dtype}")
    return arr.astype(np.float32)


def resize_array(arr: np.ndarray, size: tuple[int, int], *, interpolation: int | None = None) -> np.ndarray:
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
