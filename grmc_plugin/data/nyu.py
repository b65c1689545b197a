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

Example::

    >>> from grmc_plugin.data.nyu import NYUDataZip
    >>> ds = NYUDataZip("nyu_data.zip", split="test")   # doctest: +SKIP
    >>> s = ds[0]; s["rgb"].shape, s["depth"].dtype      # doctest: +SKIP
    ((480, 640, 3), dtype('float32'))
"""

from __future__ import annotations

import io
import logging
import os
import struct
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from torch.utils.data import Dataset

from grmc_plugin.errors import DataFormatError

__all__ = [
    "EIGEN_CROP",
    "NYU_MAX_DEPTH",
    "NYU_EXPECTED_SIZES",
    "MILLIMETRE_THRESHOLD",
    "eigen_crop_slices",
    "sanitize_depth",
    "check_metres",
    "NYUDataZip",
    "NYULabeledMat",
    "NYUTestZip",
    "load_nyu_splits",
]

log = logging.getLogger(__name__)

#: Eigen et al.'s evaluation crop as stored in ``eigen_test_crop.npy``: inclusive
#: ``[top, bottom, left, right]``, i.e. ``[20:460, 24:616]`` of a 480x640 image.
EIGEN_CROP: tuple[int, int, int, int] = (20, 459, 24, 615)

#: Kinect depth of NYU never exceeds 10 m; pixels at/above it (the 8-bit PNGs
#: saturate at exactly 10 m) are not measurements.
NYU_MAX_DEPTH = 10.0

#: Any "metre" depth map whose largest finite value exceeds this is almost
#: certainly in millimetres (NYU's far plane is 10 m, Make3D's laser 81.92 m).
MILLIMETRE_THRESHOLD = 100.0

#: Sizes of the real files (documented, not enforced: subsets are legitimate).
NYU_EXPECTED_SIZES: dict[str, dict[str, int]] = {
    "nyu_data_zip": {"train": 50688, "test": 654},
    "nyu_labeled_mat": {"train": 795, "test": 654, "all": 1449},
    "nyu_test_zip": {"test": 654},
}


# --------------------------------------------------------------------------- helpers


def eigen_crop_slices(crop: Sequence[int] = EIGEN_CROP) -> tuple[slice, slice]:
    """Row/column slices for an inclusive ``[top, bottom, left, right]`` crop.

    >>> eigen_crop_slices()
    (slice(20, 460, None), slice(24, 616, None))
    """
    top, bottom, left, right = (int(v) for v in crop)
    return slice(top, bottom + 1), slice(left, right + 1)


def check_metres(depth: np.ndarray, where: str, *, limit: float = MILLIMETRE_THRESHOLD) -> None:
    """Raise if a depth map that should be in metres looks like millimetres."""
    finite = depth[np.isfinite(depth)]
    if finite.size and float(finite.max()) > limit:
        raise DataFormatError(
            f"{where}: depth values reach {float(finite.max()):.6g}, which looks like millimetres, "
            f"but this format stores metres (values above {limit:g} m are impossible here); "
            "convert the file to metres (divide by 1000)"
        )


def sanitize_depth(depth: np.ndarray, *, max_depth: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Return ``(depth float32 with non-finite set to 0, valid mask, number of non-finite pixels)``.

    Non-finite pixels are zeroed (not just masked) so that an evaluation that
    forgets the mask still cannot produce NaN metrics.
    """
    depth = np.array(depth, dtype=np.float32, copy=True)
    finite = np.isfinite(depth)
    n_bad = int(depth.size - np.count_nonzero(finite))
    if n_bad:
        depth[~finite] = 0.0
    mask = finite & (depth > 0) & (depth < max_depth)
    return depth, mask, n_bad


def decode_image_bytes(data: bytes, where: str, *, depth: bool = False) -> np.ndarray:
    """Decode PNG/JPEG bytes: RGB uint8 HxWx3, or (``depth=True``) the raw single-channel array."""
    import cv2  # local: cv2 import is slow and not needed for .npy/.mat sources

    buf = np.frombuffer(data, dtype=np.uint8)
    img = None
    if buf.size:
        try:
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED if depth else cv2.IMREAD_COLOR)
        except cv2.error:  # pragma: no cover - imdecode normally returns None instead
            img = None
    if img is None:
        kind = "depth PNG" if depth else "image"
        raise DataFormatError(f"{where}: cannot decode the {kind} ({len(data)} bytes; not a valid PNG/JPEG?)")
    if depth:
        if img.ndim != 2:
            raise DataFormatError(f"{where}: depth PNG has shape {img.shape}; expected a single-channel image")
        return img
    return img[:, :, ::-1].copy()  # OpenCV decodes BGR


class _NYUBase(Dataset):
    """Shared bookkeeping: names, split sizes, non-finite pixel counting."""

    format_name = "nyu"

    def __init__(self, path: str | os.PathLike, split: str, load_depth: bool, max_depth: float) -> None:
        self.path = Path(path)
        self.split = split
        self.load_depth = bool(load_depth)
        self.max_depth = float(max_depth)
        #: Evaluation crop for this data (inclusive [top, bottom, left, right]).
        self.eigen_crop: tuple[int, int, int, int] = EIGEN_CROP
        #: Non-finite depth pixels met so far in *this* process (they are masked out).
        self.nonfinite_pixels = 0
        self._warned_nonfinite = False
        self.names: list[str] = []

    @property
    def expected_len(self) -> int | None:
        """Size of this split in the real, complete file (``None`` if unknown)."""
        return NYU_EXPECTED_SIZES.get(self.format_name, {}).get(self.split)

    def describe(self) -> str:
        exp = self.expected_len
        note = "" if exp is None or exp == len(self) else f"; the complete file has {exp:,}"
        return f"{self.format_name} {self.path} [{self.split}]: {len(self):,} samples{note}"

    def __len__(self) -> int:
        return len(self.names)

    def _check_index(self, index: int) -> int:
        n = len(self)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"index {index} out of range for {self.describe()}")
        return index

    def _sample(self, rgb: np.ndarray, depth: np.ndarray | None, name: str, where: str) -> dict[str, Any]:
        if depth is None:
            return {"rgb": rgb, "name": name}
        if depth.shape != rgb.shape[:2]:
            raise DataFormatError(f"{where}: depth is {depth.shape} but the image is {rgb.shape[:2]} (H x W)")
        depth, mask, n_bad = sanitize_depth(depth, max_depth=self.max_depth)
        if n_bad:
            self.nonfinite_pixels += n_bad
            if not self._warned_nonfinite:
                self._warned_nonfinite = True
                warnings.warn(f"{where}: {n_bad} non-finite depth pixels masked out (counted in nonfinite_pixels)")
        return {"rgb": rgb, "depth": depth, "mask": mask, "name": name}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, split={self.split!r}, n={len(self)}, load_depth={self.load_depth})"


def _open_zip(path: Path) -> zipfile.ZipFile:
    if not path.exists():
        raise DataFormatError(f"{path}: no such file")
    if path.is_dir():
        raise DataFormatError(f"{path}: is a directory, expected a .zip file")
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise DataFormatError(f"{path}: not a readable zip archive (truncated or corrupt download?): {exc}") from None


def _read_member(zf: zipfile.ZipFile, member: str, path: Path) -> bytes:
    try:
        return zf.read(member)
    except KeyError:
        raise DataFormatError(f"{path}: member {member!r} is missing from the zip") from None
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError) as exc:
        raise DataFormatError(f"{path}: member {member!r} is corrupt or truncated ({exc})") from None


class _LazyZip:
    """A ZipFile handle opened on first use and re-opened in each process.

    DataLoader workers fork: a ZipFile shared across processes shares one file
    offset, so concurrent reads would interleave and return garbage.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._zf: zipfile.ZipFile | None = None
        self._pid: int | None = None

    def get(self) -> zipfile.ZipFile:
        pid = os.getpid()
        if self._zf is None or self._pid != pid:
            self._zf = _open_zip(self.path)  # the parent's handle (if any) is left to the parent
            self._pid = pid
        return self._zf

    def close(self) -> None:
        if self._zf is not None and self._pid == os.getpid():
            self._zf.close()
        self._zf, self._pid = None, None

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "_zf": None, "_pid": None}


# --------------------------------------------------------------------------- nyu_data.zip

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class NYUDataZip(_NYUBase):
    """DenseDepth's ``nyu_data.zip``, read in place.

    Args:
        path: the zip file.
        split: ``"train"`` (``data/nyu2_train.csv``, ~50,688 rows) or ``"test"``
            (``data/nyu2_test.csv``, 654 rows).
        load_depth: ``False`` for RGB-only use (pretraining): depth members are
            neither checked for decodability nor read.
        max_depth: depth at or beyond this (metres) is masked out.

    Depth decoding follows the PNG's bit depth: 8-bit -> ``png / 255 * 10`` m
    (the train split), 16-bit -> ``png / 1000`` m (the test split, millimetres).

    Example::

        >>> ds = NYUDataZip("nyu_data.zip", split="train", load_depth=False)  # doctest: +SKIP
        >>> ds[0]["name"]                                                      # doctest: +SKIP
        'data/nyu2_train/living_room_0038_out/37.jpg'
    """

    format_name = "nyu_data_zip"

    def __init__(
        self,
        path: str | os.PathLike,
        split: str = "train",
        load_depth: bool = True,
        max_depth: float = NYU_MAX_DEPTH,
    ) -> None:
        if split not in ("train", "test"):
            raise DataFormatError(f"{path}: split must be 'train' or 'test' for nyu_data.zip, got {split!r}")
        super().__init__(path, split, load_depth, max_depth)
        zf = _open_zip(self.path)
        try:
            names = zf.namelist()
            csv_member = self._find_csv(names, split)
            text = _read_member(zf, csv_member, self.path)
        finally:
            zf.close()
        self.csv_member = csv_member
        rows = self._parse_csv(text, csv_member)
        self.rgb_members, self.depth_members = self._resolve(rows, set(names), csv_member)
        self.names = list(self.rgb_members)
        self._zip = _LazyZip(self.path)
        log.info("%s", self.describe())

    def _find_csv(self, names: list[str], split: str) -> str:
        wanted = f"data/nyu2_{split}.csv"
        if wanted in names:
            return wanted
        # Tolerate a re-zipped archive with one extra top-level folder.
        nested = [n for n in names if n.endswith("/" + wanted)]
        if len(nested) == 1:
            return nested[0]
        hint = ""
        if any(n.rsplit("/", 1)[-1] == "eigen_test_rgb.npy" for n in names):
            hint = " This looks like DenseDepth's nyu_test.zip (eigen_test_*.npy): open it with NYUTestZip."
        shown = ", ".join(repr(n) for n in names[:5]) or "nothing"
        raise DataFormatError(
            f"{self.path}: expected member {wanted!r} (DenseDepth nyu_data.zip layout), "
            f"found {len(names)} members ({shown}{', ...' if len(names) > 5 else ''}).{hint}"
        )

    def _parse_csv(self, data: bytes, member: str) -> list[tuple[int, str, str]]:
        where = f"{self.path} member {member!r}"
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise DataFormatError(f"{where}: not UTF-8 text ({exc})") from None
        rows: list[tuple[int, str, str]] = []
        for lineno, line in enumerate(text.splitlines(), start=1):
            line = line.strip()
            if not line:
                continue
            fields = [f.strip() for f in line.split(",")]
            if len(fields) < 2 or not fields[0] or not fields[1]:
                raise DataFormatError(f"{where} line {lineno}: expected 'rgb_path,depth_path', got {line!r}")
            if not rows and not fields[0].lower().endswith(_IMAGE_SUFFIXES):
                continue  # a header row (DenseDepth's files have none, re-exports sometimes do)
            rows.append((lineno, fields[0], fields[1]))
        if not rows:
            raise DataFormatError(f"{where}: no rows (expected 'rgb_path,depth_path' lines)")
        return rows

    def _resolve(self, rows: list[tuple[int, str, str]], members: set[str], csv_member: str) -> tuple[list[str], list[str]]:
        # Rows name paths relative to the archive root ("data/nyu2_train/..."); when the
        # archive was re-zipped under an extra folder, prefix that folder.
        root = csv_member[: -len(f"data/nyu2_{self.split}.csv")] if csv_member.endswith(f"data/nyu2_{self.split}.csv") else ""

        def find(p: str) -> str | None:
            for cand in (p, root + p, p.lstrip("./")):
                if cand in members:
                    return cand
            return None

        rgb, depth, missing = [], [], []
        for lineno, r, d in rows:
            rm = find(r)
            dm = find(d) if self.load_depth else d
            if rm is None:
                missing.append((lineno, r))
            if dm is None:
                missing.append((lineno, d))
            rgb.append(rm)
            depth.append(dm)
        if missing:
            examples = "; ".join(f"line {ln}: {p!r}" for ln, p in missing[:5])
            more = f" (and {len(missing) - 5} more)" if len(missing) > 5 else ""
            raise DataFormatError(
                f"{self.path}: {len(missing)} path(s) listed in {csv_member!r} are not members of the zip: {examples}{more}"
            )
        return rgb, depth

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = self._check_index(index)
        zf = self._zip.get()
        rm = self.rgb_members[index]
        rgb = decode_image_bytes(_read_member(zf, rm, self.path), f"{self.path} member {rm!r}")
        if not self.load_depth:
            return self._sample(rgb, None, rm, "")
        dm = self.depth_members[index]
        where = f"{self.path} member {dm!r}"
        raw = decode_image_bytes(_read_member(zf, dm, self.path), where, depth=True)
        if raw.dtype == np.uint8:
            depth = raw.astype(np.float32) / 255.0 * 10.0
        elif raw.dtype == np.uint16:
            depth = raw.astype(np.float32) / 1000.0
        else:
            raise DataFormatError(f"{where}: depth PNG has dtype {raw.dtype}; expected 8-bit (train) or 16-bit mm (test)")
        return self._sample(rgb, depth, rm, where)


# --------------------------------------------------------------------------- labeled .mat


def _load_mat_any(path: Path) -> dict[str, np.ndarray]:
    """Read a small MATLAB file of either flavour (v5 via scipy, v7.3 via h5py) into arrays."""
    import scipy.io

    try:
        return {k: v for k, v in scipy.io.loadmat(str(path)).items() if not k.startswith("__")}
    except NotImplementedError:  # scipy's way of saying "this is v7.3 / HDF5"
        pass
    except (scipy.io.matlab.MatReadError, ValueError, TypeError, OSError, EOFError, struct.error) as exc:
        import h5py

        if not h5py.is_hdf5(str(path)):
            raise DataFormatError(f"{path}: not a readable MATLAB .mat file ({exc})") from None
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
    arrays = _load_mat_any(path)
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


class _LazyH5:
    """An h5py file opened on first use and re-opened after a fork (HDF5 handles are per process)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._f: Any = None
        self._pid: int | None = None

    def get(self) -> Any:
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


class NYULabeledMat(_NYUBase):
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
        self._h5 = _LazyH5(p)
        log.info("%s", self.describe())

    @staticmethod
    def _v5_hint(p: Path) -> str:
        try:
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


# --------------------------------------------------------------------------- nyu_test.zip


def _npy_header(fh: Any, where: str) -> tuple[tuple[int, ...], bool, np.dtype, int]:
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


def _local_data_offset(path: Path, info: zipfile.ZipInfo) -> int:
    """Byte offset of a member's data in the zip (after its local header)."""
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        header = fh.read(30)
    if len(header) != 30 or header[:4] != b"PK\x03\x04":
        raise DataFormatError(f"{path}: member {info.filename!r} has a damaged local header")
    name_len, extra_len = struct.unpack("<HH", header[26:30])
    return info.header_offset + 30 + name_len + extra_len


class NYUTestZip(_NYUBase):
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
                "(train on nyu_data.zip or the labeled .mat)"
            )
        super().__init__(path, split, load_depth, max_depth)
        p = self.path
        zf = _open_zip(p)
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
                shape, fortran, dtype, hdr_len = _npy_header(fh, where)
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
            crop = np.load(io.BytesIO(_read_member(zf, self._infos[self.CROP].filename, self.path)), allow_pickle=False)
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
            offset = _local_data_offset(self.path, info) + hdr_len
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
            zf = _open_zip(self.path)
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
