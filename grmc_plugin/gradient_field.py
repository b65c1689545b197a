"""The gradient field G = B_Canny * |E| of the GRMC paper (Eq. 1).

``gradient_field(image)`` is the reference implementation (OpenCV, one image
at a time, on the CPU). It follows ``specs/method.md`` exactly:

1. luminance ``I = cv2.cvtColor(rgb, COLOR_RGB2GRAY)`` (uint8);
2. Sobel 3x3 derivatives in float32;
3. ``E = sqrt(Iu**2 + Iv**2)`` in float32;
4. ``B = cv2.Canny(I, low, high) > 0`` (3x3 aperture, L1 gradient);
5. ``G = B * E`` divided by its maximum, or all zeros when there is no edge.

Differences from the public reference code of the paper
--------------------------------------------------------
Users comparing numbers with the authors' repository should know that we
deliberately do *not* reproduce these defects of that code:

* its Sobel derivatives were taken on uint8 output, so negative gradients
  saturated to 0 (half of all edges lost their direction and magnitude);
* its square ``Iu * Iu`` was computed in uint8 and wrapped around modulo 256;
* its Canny detector ran on the 3-channel image rather than on luminance;
* its key was scaled to [0, 255] while the query was in [0, 1];
* it replaced the *query* image by zeros whenever no edge was found.

Here the derivatives, the magnitude and the product are float32, Canny runs
on the same luminance the Sobel operator sees, the key is in [0, 1] like the
query, and an image without edges simply gets an all-zero key.

Example::

    >>> import numpy as np
    >>> from grmc_plugin.gradient_field import gradient_field
    >>> img = np.zeros((64, 64, 3), np.uint8); img[:, 32:] = 255
    >>> g = gradient_field(img)
    >>> g.shape, g.dtype, float(g.max())
    ((64, 64), dtype('float32'), 1.0)
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

__all__ = ["gradient_field", "to_luminance", "sobel_magnitude", "canny_mask", "DEFAULT_LOW", "DEFAULT_HIGH"]

DEFAULT_LOW = 50
DEFAULT_HIGH = 200


def _describe(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return f"numpy array of shape {x.shape} and dtype {x.dtype}"
    return f"object of type {type(x).__name__}"


def _to_uint8(image: np.ndarray) -> np.ndarray:
    """Bring an accepted array to uint8, keeping its channel layout."""
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        # The spec maps 16-bit to 8-bit by dropping the low byte.
        return (image >> 8).astype(np.uint8)
    if image.dtype in (np.float16, np.float32, np.float64):
        if not np.all(np.isfinite(image)):
            raise ValueError("gradient_field: float image contains NaN or inf values")
        lo, hi = float(image.min()), float(image.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(
                f"gradient_field: float images must lie in [0, 1], got values in [{lo:.4g}, {hi:.4g}]; "
                "pass uint8 for 0..255 data"
            )
        return np.rint(image.astype(np.float64) * 255.0).astype(np.uint8)
    raise ValueError(
        f"gradient_field: unsupported dtype {image.dtype}; expected uint8, uint16 or float in [0, 1]"
    )


def to_luminance(image: Any) -> np.ndarray:
    """Return the uint8 luminance ``I`` (H x W) of any accepted image.

    Accepted: RGB ``H x W x 3``, RGBA ``H x W x 4`` (alpha dropped), grayscale
    ``H x W`` or ``H x W x 1``; dtype uint8, uint16 (``>> 8``) or float in
    [0, 1] (``x 255``, rounded); PIL images are converted to RGB first.
    Anything else raises ``ValueError`` saying what was received.
    """
    try:  # PIL is optional here; accept its images without importing it eagerly.
        from PIL import Image

        if isinstance(image, Image.Image):
            image = np.asarray(image.convert("RGB"))
    except ImportError:  # pragma: no cover - pillow ships with torchvision
        pass
    if not isinstance(image, np.ndarray):
        raise ValueError(f"gradient_field: expected an image array, got {_describe(image)}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        kind = "gray"
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        kind = "rgb"
    else:
        raise ValueError(
            f"gradient_field: expected H x W (gray), H x W x 3 (RGB) or H x W x 4 (RGBA), got {_describe(image)}"
        )
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"gradient_field: empty image, got {_describe(image)}")
    img8 = _to_uint8(image)
    if kind == "gray":
        return np.ascontiguousarray(img8)
    return cv2.cvtColor(np.ascontiguousarray(img8[:, :, :3]), cv2.COLOR_RGB2GRAY)


def sobel_magnitude(lum: np.ndarray) -> np.ndarray:
    """``|E| = sqrt(Iu^2 + Iv^2)`` of a uint8 luminance, in float32."""
    iu = cv2.Sobel(lum, cv2.CV_32F, 1, 0, ksize=3)
    iv = cv2.Sobel(lum, cv2.CV_32F, 0, 1, ksize=3)
    return np.sqrt(iu * iu + iv * iv)


def canny_mask(lum: np.ndarray, low: float = DEFAULT_LOW, high: float = DEFAULT_HIGH) -> np.ndarray:
    """Binary Canny edge mask ``B`` (bool, H x W) of a uint8 luminance."""
    _check_thresholds(low, high)
    return cv2.Canny(lum, float(low), float(high), apertureSize=3, L2gradient=False) > 0


def _check_thresholds(low: float, high: float) -> None:
    for name, value in (("low", low), ("high", high)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"gradient_field: {name} threshold must be a number, got {value!r}")
        if not np.isfinite(value) or value < 0:
            raise ValueError(f"gradient_field: {name} threshold must be finite and >= 0, got {value!r}")
    if low > high:
        raise ValueError(f"gradient_field: low threshold ({low}) must not exceed high threshold ({high})")


def gradient_field(image: Any, low: float = DEFAULT_LOW, high: float = DEFAULT_HIGH) -> np.ndarray:
    """Gradient field ``G`` of one image: float32 ``H x W`` in [0, 1].

    Args:
        image: RGB / RGBA / grayscale array (uint8, uint16 or float in [0, 1]) or a PIL image.
        low: Canny's lower hysteresis threshold.
        high: Canny's upper hysteresis threshold.
    """
    _check_thresholds(low, high)
    lum = to_luminance(image)
    field = canny_mask(lum, low, high) * sobel_magnitude(lum)
    field = field.astype(np.float32, copy=False)
    peak = float(field.max())
    if peak > 0.0:
        field /= peak
    return field
