"""The official ``nyu_depth_v2_labeled.mat`` (MATLAB v7.3 / HDF5, 1449 images) and its ``splits.mat``."""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from grmc_plugin.data.nyu.common import NYU_MAX_DEPTH, NYUBase, check_metres, log
from grmc_plugin.errors import DataFormatError

__all__ = ["NYULabeledMat", "load_nyu_splits"]


def load_mat_any(path: Path) -> dict[str, np.ndarray]:
    """Read a small MATLAB file of either flavour (v5 via scipy, v7.3 via h5py) into arrays."""
    # scipy.io / h5py only for the .mat formats (import cost)
    import scipy.io

    try:
        return {k: v for k, v in scipy.io.loadmat(str(path)).items() if not k.startswith("__")}
    except NotImplementedError:  # scipy's way of saying "this is v7.3 / HDF5"
        pass
    except (scipy.io.matlab.MatReadError, ValueError, TypeError, OSError, EOFError, struct.error) as exc:
        # scipy.io / h5py only for the .mat formats (import cost)
        import h5py

        if not h5py.is_hdf5(str(path)):
            raise DataFormatError(f"{path}: not a readable MATLAB .mat file ({exc})") from None
    # scipy.io / h5py only for the .mat formats (import cost)
    import h5py

    try:
        with h5py.File(path, "r") as f:
            # MATLAB v7.3 writes column-major, so h5py sees the transpose.
            return {k: np.asarray(f[k]).T for k in f.keys() if isinstance(f[k], h5py.Dataset)}
    except OSError as exc:
        raise DataFormatError(f"{path}: not a readable MATLAB .mat file ({exc})") from None


def load_nyu_splits(path: str | os.PathLike, n_images: int | None = None) -> dict[str, np.ndarray]:
    """Read ``splits.mat`` and return 0-based ``{"train": idx, "test": idx}`` (int64).

    The official file stores 1-based MATLAB indices ``trainNdxs`` (795) and
    ``testNdxs`` (654); both MATLAB v5 and v7.3 files are accepted.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(f"{path}: splits file not found (expected NYU's splits.mat with trainNdxs/testNdxs)")
    arrays = load_mat_any(path)
    out: dict[str, np.ndarray] = {}
    for split, key in (("train", "trainNdxs"), ("test", "testNdxs")):
        if key not in arrays:
            raise DataFormatError(
                f"{path}: missing variable {key!r} (expected NYU's splits.mat with trainNdxs and testNdxs); "
                f"found {sorted(arrays) or 'no variables'}"
            )
        raw = np.asarray(arrays[key]).reshape(-1)
        if raw.size == 0 or not np.issubdtype(raw.dtype, np.number) or not np.all(np.isfinite(raw)) or np.any(raw != np.round(raw)):
            raise DataFormatError(f"{path}: {key} must be a non-empty vector of whole numbers (1-based indices)")
        idx = raw.astype(np.int64) - 1
        hi = n_images if n_images is not None else np.iinfo(np.int64).max
        if idx.min() < 0 or idx.max() >= hi:
            raise DataFormatError(
                f"{path}: {key} holds indices {int(raw.min())}..{int(raw.max())}, outside 1..{n_images} "
                "(MATLAB indices are 1-based)"
            )
        out[split] = idx
    overlap = np.intersect1d(out["train"], out["test"])
    if overlap.size:
        raise DataFormatError(f"{path}: {overlap.size} indices are in both trainNdxs and testNdxs (e.g. {int(overlap[0]) + 1})")
    return out


class LazyH5:
    """An h5py file opened on first use and re-opened after a fork (HDF5 handles are per process)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._f: Any = None
        self._pid: int | None = None

    def get(self) -> Any:
        # scipy.io / h5py only for the .mat formats (import cost)
        import h5py

        pid = os.getpid()
        if self._f is None or self._pid != pid:
            try:
                self._f = h5py.File(self.path, "r")
            except OSError as exc:
                raise DataFormatError(f"{self.path}: cannot open as HDF5 (MATLAB v7.3): {exc}") from None
            self._pid = pid
        return self._f

    def close(self) -> None:
        if self._f is not None and self._pid == os.getpid():
            self._f.close()
        self._f, self._pid = None, None

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "_f": None, "_pid": None}


class NYULabeledMat(NYUBase):
    """The official ``nyu_depth_v2_labeled.mat`` (1449 images) with its ``splits.mat``.

    Args:
        path: the labeled .mat (MATLAB v7.3 / HDF5).
        split: ``"train"`` (795), ``"test"`` (654) or ``"all"`` (every image; needs no splits file).
        splits: path of ``splits.mat``; by default ``splits.mat`` next to ``path``.
        load_depth: ``False`` for RGB only (``depths`` need not even exist).
        max_depth: depth at or beyond this (metres) is masked out.

    On disk (as h5py sees it) ``images`` is (N, 3, W, H) uint8 and ``depths``
    (N, W, H) float32 metres; samples come out as H x W (480 x 640).

    Example::

        >>> ds = NYULabeledMat("nyu_depth_v2_labeled.mat", split="test")  # doctest: +SKIP
        >>> len(ds), ds[0]["depth"].shape                                  # doctest: +SKIP
        (654, (480, 640))
    """

    format_name = "nyu_labeled_mat"

    def __init__(
        self,
        path: str | os.PathLike,
        split: str = "train",
        splits: str | os.PathLike | None = None,
        load_depth: bool = True,
        max_depth: float = NYU_MAX_DEPTH,
    ) -> None:
        # scipy.io / h5py only for the .mat formats (import cost)
        import h5py

        if split not in ("train", "test", "all"):
            raise DataFormatError(f"{path}: split must be 'train', 'test' or 'all', got {split!r}")
        super().__init__(path, split, load_depth, max_depth)
        p = self.path
        if not p.is_file():
            raise DataFormatError(f"{p}: no such file")
        if not h5py.is_hdf5(str(p)):
            raise DataFormatError(
                f"{p}: not a MATLAB v7.3 (HDF5) file; nyu_depth_v2_labeled.mat is v7.3 and holds 'images' and 'depths'"
                + self._v5_hint(p)
            )
        try:
            f = h5py.File(p, "r")
        except OSError as exc:
            raise DataFormatError(f"{p}: cannot open as HDF5 / MATLAB v7.3 (truncated or corrupt download?): {exc}") from None
        with f:
            keys = sorted(f.keys())
            if "images" not in f:
                raise DataFormatError(f"{p}: no 'images' dataset (expected the NYU labeled .mat); found {keys}")
            images = f["images"]
            if images.ndim != 4 or images.shape[1] != 3:
                raise DataFormatError(
                    f"{p}: 'images' has shape {images.shape}; expected (N, 3, W, H) as h5py reads "
                    "the official file, e.g. (1449, 3, 640, 480)"
                )
            if images.dtype != np.uint8:
                raise DataFormatError(f"{p}: 'images' has dtype {images.dtype}; expected uint8")
            n, _, w, h = images.shape
            if load_depth:
                if "depths" not in f:
                    raise DataFormatError(f"{p}: no 'depths' dataset (expected the NYU labeled .mat); found {keys}")
                depths = f["depths"]
                if depths.shape != (n, w, h):
                    raise DataFormatError(
                        f"{p}: 'depths' has shape {depths.shape}; expected {(n, w, h)} to match 'images' {images.shape}"
                    )
                if not np.issubdtype(depths.dtype, np.floating):
                    raise DataFormatError(f"{p}: 'depths' has dtype {depths.dtype}; expected float metres")
                if n:
                    check_metres(np.asarray(depths[0]), f"{p} 'depths'[0]")
        self.num_images = n
        self.image_size = (h, w)
        if split == "all":
            self.indices = np.arange(n, dtype=np.int64)
            self.splits_path: Path | None = None
        else:
            sp = Path(splits) if splits is not None else p.with_name("splits.mat")
            if not sp.is_file():
                raise DataFormatError(
                    f"{p}: split {split!r} needs NYU's splits.mat (trainNdxs/testNdxs); not found at {sp}. "
                    "Pass splits=PATH, or split='all' for every image."
                )
            self.indices = load_nyu_splits(sp, n_images=n)[split]
            self.splits_path = sp
        self.names = [f"{p.name}#{int(i) + 1:04d}" for i in self.indices]  # 1-based, like splits.mat
        self._h5 = LazyH5(p)
        log.info("%s", self.describe())

    @staticmethod
    def _v5_hint(p: Path) -> str:
        try:
            # scipy.io / h5py only for the .mat formats (import cost)
            import scipy.io

            names = [n for n, *_ in scipy.io.whosmat(str(p))]
        except Exception:  # noqa: BLE001 - only used to improve the message
            return ""
        if "trainNdxs" in names or "testNdxs" in names:
            return " (this file holds trainNdxs/testNdxs: it is splits.mat, pass it as splits=)"
        return f" (it is a MATLAB v5 file with variables {names})"

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = self._check_index(index)
        f = self._h5.get()
        i = int(self.indices[index])
        name = self.names[index]
        try:
            rgb = np.ascontiguousarray(np.asarray(f["images"][i]).transpose(2, 1, 0))
            depth = np.asarray(f["depths"][i]).T if self.load_depth else None
        except (OSError, KeyError, ValueError) as exc:
            raise DataFormatError(f"{self.path}: cannot read image {i + 1} ({exc})") from None
        if depth is None:
            return self._sample(rgb, None, name, "")
        where = f"{self.path} 'depths' image {i + 1}"
        check_metres(depth, where)
        return self._sample(rgb, np.ascontiguousarray(depth), name, where)
