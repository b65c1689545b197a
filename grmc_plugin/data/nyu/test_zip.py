"""DenseDepth's ``nyu_test.zip``: the 654 Eigen test images as ``.npy`` arrays plus their evaluation crop."""

from __future__ import annotations

import io
import os
import warnings
import zipfile
import zlib
from typing import Any

import numpy as np

from grmc_plugin.data.nyu.common import (
    EIGEN_CROP,
    NYU_MAX_DEPTH,
    NYUBase,
    check_metres,
    local_data_offset,
    log,
    open_zip,
    read_member,
)
from grmc_plugin.errors import DataFormatError

__all__ = ["NYUTestZip"]


def npy_header(fh: Any, where: str) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    fmt = np.lib.format
    try:
        version = fmt.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(fh)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise DataFormatError(f"{where}: not a readable .npy array ({exc})") from None
    if dtype.hasobject:
        raise DataFormatError(f"{where}: holds Python objects (pickled); expected a plain numeric array")
    return tuple(shape), bool(fortran), dtype, fh.tell()


class NYUTestZip(NYUBase):
    """DenseDepth's ``nyu_test.zip``: the 654 Eigen-split test images as ``.npy`` arrays.

    Members: ``eigen_test_rgb.npy`` (N, 480, 640, 3) uint8, ``eigen_test_depth.npy``
    (N, 480, 640) metres and ``eigen_test_crop.npy`` (``[20, 459, 24, 615]``,
    inclusive), exposed as :attr:`eigen_crop` for the evaluation. Uncompressed
    members are memory-mapped straight from the zip; compressed ones are
    decompressed once per process on first access.

    Example::

        >>> ds = NYUTestZip("nyu_test.zip")        # doctest: +SKIP
        >>> ds.eigen_crop                           # doctest: +SKIP
        (20, 459, 24, 615)
    """

    format_name = "nyu_test_zip"
    RGB, DEPTH, CROP = "eigen_test_rgb.npy", "eigen_test_depth.npy", "eigen_test_crop.npy"

    def __init__(
        self,
        path: str | os.PathLike,
        split: str = "test",
        load_depth: bool = True,
        max_depth: float = NYU_MAX_DEPTH,
    ) -> None:
        if split != "test":
            raise DataFormatError(
                f"{path}: nyu_test.zip holds only the 654 Eigen test images; split must be 'test', got {split!r} "
                "(train on nyu_data.zip or the labeled .mat; to probe or validate on these test images anyway, "
                "ask for split 'test', and expect their test scores then to be optimistic)"
            )
        super().__init__(path, split, load_depth, max_depth)
        p = self.path
        zf = open_zip(p)
        try:
            by_base = {}
            for info in zf.infolist():
                by_base.setdefault(info.filename.rsplit("/", 1)[-1], info)
            needed = [self.RGB] + ([self.DEPTH] if load_depth else [])
            missing = [m for m in needed if m not in by_base]
            if missing:
                shown = ", ".join(repr(n) for n in list(by_base)[:5]) or "nothing"
                hint = " This looks like nyu_data.zip: open it with NYUDataZip." if "nyu2_test.csv" in by_base else ""
                raise DataFormatError(
                    f"{p}: missing member(s) {missing} (DenseDepth nyu_test.zip layout: {self.RGB}, {self.DEPTH}, "
                    f"{self.CROP}); found {shown}.{hint}"
                )
            self._infos = {k: by_base[k] for k in (self.RGB, self.DEPTH, self.CROP) if k in by_base}
            self._headers = {k: self._header(zf, info) for k, info in self._infos.items() if k != self.CROP}
            shape, _, dtype, _ = self._headers[self.RGB]
            if len(shape) != 4 or shape[3] != 3 or dtype != np.uint8:
                raise DataFormatError(
                    f"{p} member {self.RGB!r}: shape {shape} dtype {dtype}; expected (N, H, W, 3) uint8, e.g. (654, 480, 640, 3)"
                )
            n, h, w = shape[:3]
            if load_depth:
                dshape, _, ddtype, _ = self._headers[self.DEPTH]
                if dshape != (n, h, w) or ddtype.kind not in "fiu":
                    raise DataFormatError(
                        f"{p} member {self.DEPTH!r}: shape {dshape} dtype {ddtype}; expected {(n, h, w)} float metres "
                        f"to match {self.RGB!r} {shape}"
                    )
                if n:
                    check_metres(self._first_image(zf, self.DEPTH), f"{p} member {self.DEPTH!r} image 0")
            if self.CROP in self._infos:
                self.eigen_crop = self._read_crop(zf, (h, w))
            else:
                warnings.warn(f"{p}: no {self.CROP}; using the standard Eigen crop {EIGEN_CROP}")
        finally:
            zf.close()
        self.image_size = (h, w)
        self.names = [f"{p.name}/{self.RGB}[{i}]" for i in range(n)]
        self._arrays: dict[str, np.ndarray] = {}
        self._arrays_pid: int | None = None
        log.info("%s", self.describe())

    def _header(self, zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> tuple[tuple[int, ...], bool, np.dtype, int]:
        where = f"{self.path} member {info.filename!r}"
        try:
            with zf.open(info) as fh:
                shape, fortran, dtype, hdr_len = npy_header(fh, where)
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as exc:
            raise DataFormatError(f"{where}: corrupt member ({exc})") from None
        expected = hdr_len + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if info.file_size != expected:
            raise DataFormatError(
                f"{where}: {info.file_size} bytes but its header promises {expected} for shape {shape} {dtype} (truncated?)"
            )
        return shape, fortran, dtype, hdr_len

    def _first_image(self, zf: zipfile.ZipFile, key: str) -> np.ndarray:
        shape, fortran, dtype, hdr_len = self._headers[key]
        if fortran:
            return np.asarray(self._load(zf, key)[0])
        per = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
        with zf.open(self._infos[key]) as fh:
            fh.read(hdr_len)
            buf = fh.read(per)
        return np.frombuffer(buf, dtype=dtype).reshape(shape[1:])

    def _read_crop(self, zf: zipfile.ZipFile, hw: tuple[int, int]) -> tuple[int, int, int, int]:
        where = f"{self.path} member {self.CROP!r}"
        try:
            crop = np.load(io.BytesIO(read_member(zf, self._infos[self.CROP].filename, self.path)), allow_pickle=False)
        except ValueError as exc:
            raise DataFormatError(f"{where}: not a readable .npy array ({exc})") from None
        crop = np.asarray(crop).reshape(-1)
        if crop.size != 4 or not np.all(np.isfinite(crop)):
            raise DataFormatError(f"{where}: expected 4 numbers [top, bottom, left, right], got {crop.tolist()}")
        t, b, l, r = (int(v) for v in crop)
        h, w = hw
        if not (0 <= t <= b < h and 0 <= l <= r < w):
            raise DataFormatError(f"{where}: crop {[t, b, l, r]} (inclusive) does not fit {h}x{w} images")
        return (t, b, l, r)

    def _load(self, zf: zipfile.ZipFile, key: str) -> np.ndarray:
        shape, fortran, dtype, hdr_len = self._headers[key]
        info = self._infos[key]
        where = f"{self.path} member {info.filename!r}"
        if info.compress_type == zipfile.ZIP_STORED:
            # Memory-map: nothing is read until an image is indexed, and workers share the page cache.
            offset = local_data_offset(self.path, info) + hdr_len
            return np.memmap(self.path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")
        try:
            with zf.open(info) as fh:
                return np.lib.format.read_array(fh, allow_pickle=False)
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError) as exc:
            raise DataFormatError(f"{where}: corrupt member ({exc})") from None

    def _array(self, key: str) -> np.ndarray:
        pid = os.getpid()
        if self._arrays_pid != pid:
            self._arrays, self._arrays_pid = {}, pid
        if key not in self._arrays:
            zf = open_zip(self.path)
            try:
                self._arrays[key] = self._load(zf, key)
            finally:
                zf.close()
        return self._arrays[key]

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = self._check_index(index)
        rgb = np.array(self._array(self.RGB)[index], dtype=np.uint8)
        if not self.load_depth:
            return self._sample(rgb, None, self.names[index], "")
        where = f"{self.path} member {self.DEPTH!r} image {index}"
        depth = np.array(self._array(self.DEPTH)[index], dtype=np.float32)
        check_metres(depth, where)
        return self._sample(rgb, depth, self.names[index], where)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_arrays"], state["_arrays_pid"] = {}, None  # never pickle 1.4 GB of arrays into workers
        return state
