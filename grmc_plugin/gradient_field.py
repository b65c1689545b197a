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
import torch
from PIL import Image

__all__ = [
    "gradient_field",
    "to_luminance",
    "sobel_magnitude",
    "canny_mask",
    "DEFAULT_LOW",
    "DEFAULT_HIGH",
    "gradient_field_torch",
    "to_luminance_torch",
    "sobel_magnitude_torch",
    "canny_mask_torch",
]

DEFAULT_LOW = 50
DEFAULT_HIGH = 200


def _describe(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return f"numpy array of shape {x.shape} and dtype {x.dtype}"
    return f"object of type {type(x).__name__}"


def to_uint8(image: np.ndarray) -> np.ndarray:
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
    img8 = to_uint8(image)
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


# ---------------------------------------------------------------------------
# Batched torch implementation (any device)
# ---------------------------------------------------------------------------
#
# ``gradient_field_torch`` re-derives every step of the OpenCV reference with
# tensor ops so that a whole batch can be processed where it already lives
# (typically the GPU, right before the key encoder).  Each step mirrors what
# OpenCV 4.x/5.x does for 8-bit single-channel input, bit for bit:
#
# * RGB -> gray: OpenCV's 8-bit path is fixed point with 15 fractional bits,
#   ``Y = (9798 R + 19235 G + 3735 B + 2**14) >> 15``; verified against
#   ``cv2.cvtColor`` on all 2**24 colours.
# * Sobel for ``E``: ``cv2.Sobel`` defaults to BORDER_REFLECT_101 (``gfedcb|abcdefgh|gfedcba``).
#   All values are small integers, so they are exact, and the float64 square
#   root rounded to float32 equals the correctly rounded float32 root numpy takes.
# * Canny: its own int16 Sobel with BORDER_REPLICATE, L1 magnitude
#   ``m = |dx| + |dy|`` with a zero ring around the image, sector choice with
#   tan(22.5 deg) in Q15 fixed point (13573 / 2**15) and tan(67.5 deg) as
#   ``tan22 + 2``, the asymmetric ``>`` / ``>=`` neighbour tests, candidates
#   ``m > floor(low)`` and seeds ``m > floor(high)`` (both strict), then
#   8-connected hysteresis.
#
# Hysteresis is a connected-components labelling of the candidate pixels
# (min-label propagation with hooking and pointer jumping) on the compact list
# of candidates and their 8-neighbour links, run to convergence, so it is exact.
# Iterated dilation restricted to weak pixels would need one dense pass per
# pixel of the longest weak chain (hundreds on photographs); the labelling
# needs a few rounds instead (7 on 640x480 photographs, growing roughly with
# the log of the chain length), each costing a handful of gathers/scatters
# over the candidates only.  Device->host traffic is limited to scalar
# synchronisations: the number of candidates, the number of links, one
# convergence test per round, and the [0, 1] check of float inputs.
# No image data leaves the device.

_TG22_Q15 = 13573  # round(tan(22.5 deg) * 2**15), OpenCV's CANNY_SHIFT = 15 trick
_GRAY_R, _GRAY_G, _GRAY_B, _GRAY_SHIFT = 9798, 19235, 3735, 15
_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def _describe_tensor(x: Any) -> str:
    if isinstance(x, torch.Tensor):
        return f"tensor of shape {tuple(x.shape)}, dtype {x.dtype} on {x.device}"
    return _describe(x)


def _check_batch(images: Any) -> torch.Tensor:
    if not isinstance(images, torch.Tensor):
        raise ValueError(f"gradient_field_torch: expected a torch.Tensor batch, got {_describe_tensor(images)}")
    if images.ndim != 4 or images.shape[1] not in (1, 3, 4):
        hint = " (add a batch dimension with .unsqueeze(0))" if images.ndim == 3 else ""
        raise ValueError(
            "gradient_field_torch: expected a batch B x C x H x W with C = 1 (gray), 3 (RGB) or 4 (RGBA), "
            f"got {_describe_tensor(images)}{hint}"
        )
    if images.shape[2] < 1 or images.shape[3] < 1:
        raise ValueError(f"gradient_field_torch: empty images, got {_describe_tensor(images)}")
    return images


def _batch_to_uint8(images: torch.Tensor, check_values: bool) -> torch.Tensor:
    """uint8 copy of an accepted batch, keeping its channels (mirrors ``to_uint8``)."""
    dtype = images.dtype
    if dtype == torch.uint8:
        return images
    if dtype == torch.uint16:
        return (images.to(torch.int32) >> 8).to(torch.uint8)
    if dtype in _FLOAT_DTYPES:
        if check_values:
            bad = ~torch.isfinite(images) | (images < 0) | (images > 1)
            if bool(bad.any()):  # one scalar sync; details only on the error path
                finite = images[torch.isfinite(images)]
                if finite.numel() < images.numel():
                    raise ValueError("gradient_field_torch: float images contain NaN or inf values")
                raise ValueError(
                    "gradient_field_torch: float images must lie in [0, 1], got values in "
                    f"[{float(finite.min()):.4g}, {float(finite.max()):.4g}]; pass uint8 for 0..255 data"
                )
        else:
            images = torch.nan_to_num(images, nan=0.0).clamp(0.0, 1.0)
        # x * 255 is exact in float64 for every float32/16 input, so rounding
        # half-to-even here matches the reference's np.rint bit for bit.
        work = torch.float32 if images.device.type == "mps" else torch.float64
        return torch.round(images.to(work) * 255.0).to(torch.uint8)
    raise ValueError(
        f"gradient_field_torch: unsupported dtype {dtype}; expected uint8, uint16 or float in [0, 1]"
    )


def to_luminance_torch(images: torch.Tensor, *, check_values: bool = True) -> torch.Tensor:
    """uint8 luminance ``I`` (B x 1 x H x W) of a batch, bit-identical to ``cv2.cvtColor(..., COLOR_RGB2GRAY)``.

    Accepts B x {1, 3, 4} x H x W tensors (gray, RGB, RGBA with alpha dropped), dtype uint8,
    uint16 (``>> 8``) or float in [0, 1] (``x 255``, rounded half to even); see
    :func:`gradient_field_torch` for ``check_values``.
    """
    img8 = _batch_to_uint8(_check_batch(images), check_values)
    if img8.shape[1] == 1:
        return img8
    rgb = img8[:, :3].to(torch.int32)
    y = _GRAY_R * rgb[:, 0:1] + _GRAY_G * rgb[:, 1:2] + _GRAY_B * rgb[:, 2:3]
    return ((y + (1 << (_GRAY_SHIFT - 1))) >> _GRAY_SHIFT).to(torch.uint8)


def _pad1(x: torch.Tensor, mode: str) -> torch.Tensor:
    """Add a 1-pixel OpenCV border (``"reflect101"`` or ``"replicate"``) to B x 1 x H x W ``x``.

    Plain copies rather than ``F.pad``: torch's reflect/replicate padding is not
    implemented for integer tensors on every device.
    """
    b, c, h, w = x.shape
    p = x.new_empty(b, c, h + 2, w + 2)
    p[..., 1:-1, 1:-1] = x
    # reflect-101 mirrors around the edge pixel (index -1 -> 1); with a single
    # pixel OpenCV falls back to repeating it, which is what replicate does
    reflect_rows = mode == "reflect101" and h > 1
    reflect_cols = mode == "reflect101" and w > 1
    p[..., 0, 1:-1] = x[..., 1 if reflect_rows else 0, :]
    p[..., -1, 1:-1] = x[..., h - 2 if reflect_rows else h - 1, :]
    # columns last, from the padded rows, so that the corners come out right too
    p[..., :, 0] = p[..., :, 2 if reflect_cols else 1]
    p[..., :, -1] = p[..., :, w - 1 if reflect_cols else w]
    return p


def _sobel3(x: torch.Tensor, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """3x3 Sobel derivatives (d/dx, d/dy) of B x 1 x H x W ``x`` with an OpenCV border mode."""
    p = _pad1(x, mode)
    # separable: [1 2 1] smoothing across, [-1 0 1] difference along
    rows = p[..., :-2, :] + 2 * p[..., 1:-1, :] + p[..., 2:, :]
    cols = p[..., :, :-2] + 2 * p[..., :, 1:-1] + p[..., :, 2:]
    return rows[..., 2:] - rows[..., :-2], cols[..., 2:, :] - cols[..., :-2, :]


def sobel_magnitude_torch(lum: torch.Tensor) -> torch.Tensor:
    """``|E| = sqrt(Iu^2 + Iv^2)`` (float32, B x 1 x H x W) as ``cv2.Sobel(CV_32F, ksize=3)`` gives it."""
    iu, iv = _sobel3(lum.to(torch.int32), "reflect101")
    sq = iu * iu + iv * iv  # exact integers (< 2**22)
    # torch's vectorised float32 sqrt on CPU is not correctly rounded, numpy's
    # and OpenCV's are; the float64 root rounded to float32 is (53 >= 2 * 24 + 2).
    work = torch.float32 if sq.device.type == "mps" else torch.float64
    return torch.sqrt(sq.to(work)).to(torch.float32)


def _hysteresis(cand: torch.Tensor, strong: torch.Tensor) -> torch.Tensor:
    """Keep the 8-connected components of ``cand`` that contain a ``strong`` pixel."""
    b, _, h, w = cand.shape
    # (index_select rather than fancy indexing: several times faster on CPU)
    # a False ring keeps neighbours inside their own image, and turns the 8
    # neighbour offsets into constants in flat index space
    ring = torch.nn.functional.pad(cand.reshape(b, h, w), (1, 1, 1, 1)).reshape(-1)
    pos = ring.nonzero().squeeze(1)  # the candidates, compacted (syncs their count)
    m = pos.numel()
    if m == 0:
        return torch.zeros_like(cand)
    device = cand.device
    cid = torch.full_like(ring, -1, dtype=torch.int64)
    cid[pos] = torch.arange(m, device=device)
    # undirected graph of adjacent candidates: each pair once (E, SW, S, SE)
    stride = w + 2
    offsets = torch.tensor([1, stride - 1, stride, stride + 1], device=device)
    other = cid.index_select(0, (pos[None, :] + offsets[:, None]).reshape(-1))  # (4 * m,)
    link = (other >= 0).nonzero().squeeze(1)  # one sync for all four directions
    ea, eb = link % m, other.index_select(0, link)
    # min-label propagation: labels always name a candidate of the same component
    labels = torch.arange(m, device=device)
    while True:
        old = labels
        la, lb = labels.index_select(0, ea), labels.index_select(0, eb)
        low_label = torch.minimum(la, lb)
        # hooking: the current roots of both ends adopt the smaller label, which
        # merges whole trees per round instead of moving labels one pixel on
        labels = labels.scatter_reduce(0, la, low_label, reduce="amin")
        labels.scatter_reduce_(0, lb, low_label, reduce="amin")
        labels = labels.index_select(0, labels)  # pointer jumping (twice) flattens the trees
        labels = labels.index_select(0, labels)
        if torch.equal(labels, old):  # then both ends of every edge share one label
            break
    seeded = torch.zeros(m, dtype=torch.int32, device=device)
    strong_ring = torch.nn.functional.pad(strong.reshape(b, h, w), (1, 1, 1, 1)).reshape(-1)
    seeded.scatter_reduce_(0, labels, strong_ring.index_select(0, pos).to(torch.int32), reduce="amax")
    inner = torch.zeros_like(ring)
    inner[pos] = seeded.index_select(0, labels) > 0
    return inner.view(b, h + 2, w + 2)[:, 1:-1, 1:-1].reshape(cand.shape)


def canny_mask_torch(lum: torch.Tensor, low: float = DEFAULT_LOW, high: float = DEFAULT_HIGH) -> torch.Tensor:
    """Binary Canny mask (bool, B x 1 x H x W) of a uint8 luminance batch, as
    ``cv2.Canny(I, low, high, apertureSize=3, L2gradient=False) > 0`` computes it."""
    _check_thresholds(low, high)
    if not isinstance(lum, torch.Tensor) or lum.ndim != 4 or lum.shape[1] != 1 or lum.dtype != torch.uint8:
        raise ValueError(f"canny_mask_torch: expected a uint8 B x 1 x H x W luminance, got {_describe_tensor(lum)}")
    # cv2.Canny floors both thresholds; clamp far above the largest L1 magnitude (2040)
    lo, hi = (min(int(np.floor(t)), 1 << 20) for t in (low, high))
    dx, dy = _sobel3(lum.to(torch.int32), "replicate")
    ax, ay = dx.abs(), dy.abs()
    mag = ax + ay
    mp = torch.nn.functional.pad(mag, (1, 1, 1, 1), value=0)  # OpenCV's zero ring

    def at(di: int, dj: int) -> torch.Tensor:
        h, w = mag.shape[-2:]
        return mp[..., 1 + di : h + 1 + di, 1 + dj : w + 1 + dj]

    # sector test in Q15 fixed point: |dy| < tan22 |dx| -> horizontal gradient,
    # |dy| > tan67 |dx| = (tan22 + 2) |dx| -> vertical, otherwise diagonal
    ay15 = ay << 15
    tg22x = ax * _TG22_Q15
    horizontal = ay15 < tg22x
    vertical = ~horizontal & (ay15 > tg22x + (ax << 16))
    same_sign = (dx ^ dy) >= 0  # diagonal along the main (top-left/bottom-right) axis
    keep_h = (mag > at(0, -1)) & (mag >= at(0, 1))
    keep_v = (mag > at(-1, 0)) & (mag >= at(1, 0))
    keep_d = torch.where(
        same_sign, (mag > at(-1, -1)) & (mag > at(1, 1)), (mag > at(-1, 1)) & (mag > at(1, -1))
    )
    is_max = torch.where(horizontal, keep_h, torch.where(vertical, keep_v, keep_d))
    cand = is_max & (mag > lo)
    strong = cand & (mag > hi)
    return _hysteresis(cand, strong)


def gradient_field_torch(
    images: torch.Tensor,
    low: float = DEFAULT_LOW,
    high: float = DEFAULT_HIGH,
    *,
    check_values: bool = True,
) -> torch.Tensor:
    """Batched gradient field ``G`` on any device: float32 B x 1 x H x W in [0, 1].

    Reproduces :func:`gradient_field` image by image (same luminance, same
    Sobel magnitude, same Canny mask as OpenCV), each image normalised by its
    own maximum; an image without edges gives zeros, never NaN.

    Args:
        images: B x C x H x W tensor, C = 3 (RGB), 4 (RGBA, alpha dropped) or 1
            (gray); uint8 (0..255), uint16 (``>> 8``) or float in [0, 1]
            (``x 255``, rounded half to even like the reference).
        low: Canny's lower hysteresis threshold.
        high: Canny's upper hysteresis threshold.
        check_values: raise ``ValueError`` for float values outside [0, 1] or
            non-finite (one scalar synchronisation); ``False`` clamps instead.

    Example::

        >>> import torch
        >>> from grmc_plugin.gradient_field import gradient_field_torch
        >>> x = torch.zeros(2, 3, 32, 32, dtype=torch.uint8); x[0, :, :, 16:] = 255
        >>> g = gradient_field_torch(x)
        >>> tuple(g.shape), g.dtype, float(g[0].max()), float(g[1].max())
        ((2, 1, 32, 32), torch.float32, 1.0, 0.0)
    """
    _check_thresholds(low, high)
    with torch.no_grad():
        lum = to_luminance_torch(images, check_values=check_values)
        field = torch.where(canny_mask_torch(lum, low, high), sobel_magnitude_torch(lum), 0.0)
        peak = field.amax(dim=(2, 3), keepdim=True)
        has_edge = peak > 0
        return torch.where(has_edge, field / torch.where(has_edge, peak, 1.0), 0.0)
