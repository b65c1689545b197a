"""The evaluation crops, defined once: Eigen et al.'s NYU crop and Make3D's C1 central rows.

Every consumer (the NYU readers' ``eigen_crop`` attribute, the evaluation
mask in :mod:`grmc_plugin.metrics`, tests) derives its numbers from
:data:`EIGEN_CROP` here, so the crop cannot drift between the reader and the
metric.

    >>> eigen_crop_bounds(480, 640)
    (20, 460, 24, 616)
    >>> eigen_crop_slices()
    (slice(20, 460, None), slice(24, 616, None))
    >>> int(eigen_crop_mask(48, 64).sum())
    2640
    >>> make3d_crop_rows(55, kind="gt")
    (17, 38)
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = [
    "EIGEN_CROP",
    "EIGEN_CROP_SIZE",
    "NYU_CROPS",
    "CENTER_CROP",
    "eigen_crop_slices",
    "eigen_crop_bounds",
    "eigen_crop_mask",
    "make3d_crop_rows",
]

#: Eigen et al.'s evaluation crop as DenseDepth stores it in ``eigen_test_crop.npy``:
#: inclusive ``[top, bottom, left, right]``, i.e. rows ``[20:460]``, cols ``[24:616]``.
EIGEN_CROP: tuple[int, int, int, int] = (20, 459, 24, 615)
#: The (H, W) image size :data:`EIGEN_CROP` is defined at (NYU Depth v2's 480 x 640).
EIGEN_CROP_SIZE: tuple[int, int] = (480, 640)
#: The NYU evaluation crops in use, inclusive ``[top, bottom, left, right]`` at 480 x 640:
#: ``densedepth`` is DenseDepth's (and the GRMC authors') ``[20:460, 24:616]``; ``eigen`` is
#: the tighter ``[45:471, 41:601]`` of Eigen et al.'s valid Kinect area, as BTS / AdaBins use it.
NYU_CROPS: dict[str, tuple[int, int, int, int]] = {"densedepth": EIGEN_CROP, "eigen": (45, 470, 41, 600)}
#: ``evaluate(crop="center")``, for data without a protocol crop (your own camera's): the central 90 %
#: of rows and of columns, i.e. 5 % off each border; ``[24:456, 32:608]`` at 480 x 640, and at any
#: other size each bound scales with it (:func:`eigen_crop_bounds`), e.g. rows ``[2:30]`` of 32.
CENTER_CROP: tuple[int, int, int, int] = (24, 455, 32, 607)

# Make3D C1 (Godard et al.): (reference height, start row, end row) of the image
# (2272 rows, the central 852) and of the 55-row laser ground-truth grid.
_MAKE3D_IMAGE = (2272, (2272 - 852) // 2, (2272 + 852) // 2)
_MAKE3D_GT = (55, 17, 38)


def eigen_crop_slices(crop: Sequence[int] = EIGEN_CROP) -> tuple[slice, slice]:
    """Row/column slices for an inclusive ``[top, bottom, left, right]`` crop (e.g. a file's own)."""
    top, bottom, left, right = (int(v) for v in crop)
    return slice(top, bottom + 1), slice(left, right + 1)


def _scaled(bound: int, ref: int, size: int) -> int:
    return int(round(bound * size / ref))


def eigen_crop_bounds(h: int, w: int, crop: Sequence[int] = EIGEN_CROP) -> tuple[int, int, int, int]:
    """``(top, bottom, left, right)`` (exclusive ends) of an NYU crop at ``h x w``.

    Exactly ``[20:460, 24:616]`` at 480 x 640 for the default crop; other sizes
    scale each bound by ``h/480`` (rows) and ``w/640`` (columns), rounded to
    the nearest pixel. ``crop`` is inclusive ``[top, bottom, left, right]`` at
    480 x 640 (a value of :data:`NYU_CROPS`, or a file's own).
    """
    rows, cols = eigen_crop_slices(crop)
    ref_h, ref_w = EIGEN_CROP_SIZE
    return (_scaled(rows.start, ref_h, h), _scaled(rows.stop, ref_h, h),
            _scaled(cols.start, ref_w, w), _scaled(cols.stop, ref_w, w))


def eigen_crop_mask(h: int, w: int, crop: Sequence[int] = EIGEN_CROP) -> np.ndarray:
    """Boolean ``h x w`` mask, True inside the crop (see :func:`eigen_crop_bounds`)."""
    top, bottom, left, right = eigen_crop_bounds(h, w, crop)
    mask = np.zeros((h, w), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


def make3d_crop_rows(h: int, *, kind: str) -> tuple[int, int]:
    """Rows ``[start, end)`` of Make3D's central crop for an image or ground truth of height ``h``.

    ``kind="image"``: ``[(2272-852)//2, (2272+852)//2)`` at 2272 rows;
    ``kind="gt"``: ``[17, 38)`` at 55 rows. Other heights scale both bounds
    by ``h / 2272`` (resp. ``h / 55``), rounded to the nearest row.
    """
    if kind == "image":
        ref, start, end = _MAKE3D_IMAGE
    elif kind == "gt":
        ref, start, end = _MAKE3D_GT
    else:
        raise ValueError(f"kind must be 'image' or 'gt', got {kind!r}")
    start, end = _scaled(start, ref, h), _scaled(end, ref, h)
    return start, max(end, start + 1)
