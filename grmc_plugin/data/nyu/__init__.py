"""NYU Depth v2 in the three on-disk forms people actually download.

* :class:`NYUDataZip` -- DenseDepth's ``nyu_data.zip`` (``data/nyu2_train.csv`` /
  ``data/nyu2_test.csv`` with ``rgb_path,depth_path`` rows), read straight from
  the archive without extracting ~4 GB. Train depth is an 8-bit PNG
  (metres = png / 255 * 10), test depth a 16-bit PNG in millimetres.
* :class:`NYULabeledMat` -- the official ``nyu_depth_v2_labeled.mat`` (MATLAB
  v7.3, i.e. HDF5) with ``splits.mat`` (1-based ``trainNdxs`` / ``testNdxs``).
* :class:`NYUTestZip` -- DenseDepth's ``nyu_test.zip`` with the 654 Eigen test
  images as ``.npy`` arrays plus the evaluation crop (exposed as ``eigen_crop``).

Every dataset returns the project's sample dict (``rgb`` uint8 HxWx3, ``depth``
float32 HxW metres, ``mask`` bool HxW, ``name`` str); ``load_depth=False`` gives
only ``rgb`` and ``name`` so pretraining never decodes depth. Problems with the
files raise :class:`~grmc_plugin.errors.DataFormatError` naming the file (and
zip member) -- at construction time for everything that is cheap to check
(layout, keys, shapes, units of the first image), at item time otherwise.

One module per on-disk format: :mod:`~grmc_plugin.data.nyu.data_zip`,
:mod:`~grmc_plugin.data.nyu.test_zip`, :mod:`~grmc_plugin.data.nyu.labeled_mat`;
what they share (units, depth checks, decoding, zip access) is in
:mod:`~grmc_plugin.data.nyu.common`.

Example::

    >>> from grmc_plugin.data.nyu import NYUDataZip
    >>> ds = NYUDataZip("nyu_data.zip", split="test")   # doctest: +SKIP
    >>> s = ds[0]; s["rgb"].shape, s["depth"].dtype      # doctest: +SKIP
    ((480, 640, 3), dtype('float32'))
"""

import os  # noqa: F401 - tests patch ``nyu.os.getpid`` to simulate a forked worker

from grmc_plugin.data.nyu.common import (
    EIGEN_CROP,
    MILLIMETRE_THRESHOLD,
    NYU_EXPECTED_SIZES,
    NYU_MAX_DEPTH,
    # private, but importable from the path they had before the split into modules
    ZipMemberTable as ZipMemberTable,
    NYUBase as NYUBase,
    local_data_offset as local_data_offset,
    open_zip as open_zip,
    read_member as read_member,
    check_metres,
    decode_image_bytes,
    eigen_crop_slices,
    sanitize_depth,
)
from grmc_plugin.data.nyu.data_zip import NYUDataZip
from grmc_plugin.data.nyu.labeled_mat import LazyH5 as LazyH5, NYULabeledMat, load_mat_any as load_mat_any, load_nyu_splits
from grmc_plugin.data.nyu.test_zip import NYUTestZip, npy_header as npy_header

__all__ = [
    "EIGEN_CROP",
    "NYU_MAX_DEPTH",
    "NYU_EXPECTED_SIZES",
    "MILLIMETRE_THRESHOLD",
    "eigen_crop_slices",
    "sanitize_depth",
    "check_metres",
    "decode_image_bytes",
    "NYUDataZip",
    "NYULabeledMat",
    "NYUTestZip",
    "load_nyu_splits",
]
