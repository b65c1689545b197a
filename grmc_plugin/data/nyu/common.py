"""What the three NYU readers share: units, depth sanity checks, image decoding, zip access, the base class.

The Eigen evaluation crop lives in :mod:`grmc_plugin.data.crops` (one
definition for the readers and the metrics); it is re-exported here because
the readers expose it as ``eigen_crop``.

    >>> import numpy as np
    >>> depth, mask, n_bad = sanitize_depth(np.array([[1.0, np.nan, 12.0]]), max_depth=NYU_MAX_DEPTH)
    >>> depth.tolist(), mask.tolist(), n_bad
    ([[1.0, 0.0, 12.0]], [[True, False, False]], 1)
"""

from __future__ import annotations

import logging
import os
import struct
import warnings
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from grmc_plugin.data.crops import EIGEN_CROP, eigen_crop_slices
from grmc_plugin.errors import DataFormatError

__all__ = [
    "EIGEN_CROP",
    "NYU_MAX_DEPTH",
    "NYU_EXPECTED_SIZES",
    "MILLIMETRE_THRESHOLD",
    "eigen_crop_slices",
    "sanitize_depth",
    "check_metres",
    "check_index",
    "decode_image_bytes",
]

log = logging.getLogger("grmc_plugin.data.nyu")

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


def check_index(index: int, dataset: Any) -> int:
    """``index`` of a map-style dataset with Python's negative indexing; an IndexError that names the data."""
    n = len(dataset)
    if index < 0:
        index += n
    if not 0 <= index < n:
        raise IndexError(f"index {index} out of range for {dataset.describe()}")
    return index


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


class NYUBase(Dataset):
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
        return check_index(index, self)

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


def open_zip(path: Path) -> zipfile.ZipFile:
    if not path.exists():
        raise DataFormatError(f"{path}: no such file")
    if path.is_dir():
        raise DataFormatError(f"{path}: is a directory, expected a .zip file")
    try:
        return zipfile.ZipFile(path)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise DataFormatError(f"{path}: not a readable zip archive (truncated or corrupt download?): {exc}") from None


def read_member(zf: zipfile.ZipFile, member: str, path: Path) -> bytes:
    try:
        return zf.read(member)
    except KeyError:
        raise DataFormatError(f"{path}: member {member!r} is missing from the zip") from None
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError) as exc:
        raise DataFormatError(f"{path}: member {member!r} is corrupt or truncated ({exc})") from None


def local_data_offset(path: Path, info: zipfile.ZipInfo) -> int:
    """Byte offset of a member's data in the zip (after its local header)."""
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        header = fh.read(30)
    if len(header) != 30 or header[:4] != b"PK\x03\x04":
        raise DataFormatError(f"{path}: member {info.filename!r} has a damaged local header")
    name_len, extra_len = struct.unpack("<HH", header[26:30])
    return info.header_offset + 30 + name_len + extra_len


class ZipMemberTable:
    """Where a list of zip members lies in the file: a few numpy arrays, read with one seek per member.

    ``zipfile.ZipFile`` keeps a Python object per member (~100,000 for
    ``nyu_data.zip``), and every DataLoader worker that opens the file builds
    its own set, while the references a forked worker touches un-share the
    parent's pages. This table holds offsets, sizes, CRCs and names in flat
    arrays (about 40 bytes per member plus the name), shared by forked
    workers without copies; each process opens the file once and reads a
    member with one seek and one read of its local header and data, so
    reading stays O(1) per item whatever the size of the archive.

        >>> import shutil, tempfile, zipfile
        >>> tmp = Path(tempfile.mkdtemp()); path = tmp / "m.zip"
        >>> with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        ...     zf.writestr("a.txt", b"hello " * 10)
        >>> with zipfile.ZipFile(path) as zf:
        ...     table = ZipMemberTable(path, zf, ["a.txt"])
        >>> table.read(0)[:11], table.names[0], len(table)
        (b'hello hello', 'a.txt', 1)
        >>> table.close(); shutil.rmtree(tmp)
    """

    # Local file header: signature, versions, flags, method, time, date, CRC, sizes,
    # name and extra lengths (APPNOTE 4.3.7); its extra field may differ from the central one.
    _LOCAL = struct.Struct("<4s5H3L2H")
    _SLACK = 256  # local name + extra read in the same call as the data

    def __init__(self, path: Path, zf: zipfile.ZipFile, members: list[str]) -> None:
        self.path = Path(path)
        infos = [zf.getinfo(m) for m in members]
        for info in infos:
            if info.flag_bits & 0x1:
                raise DataFormatError(f"{self.path}: member {info.filename!r} is encrypted")
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                raise DataFormatError(f"{self.path}: member {info.filename!r} uses zip compression method "
                                      f"{info.compress_type}; only stored and deflated members are read")
        self.offsets = np.array([i.header_offset for i in infos], np.int64)
        self.compressed = np.array([i.compress_size for i in infos], np.int64)
        self.sizes = np.array([i.file_size for i in infos], np.int64)
        self.crcs = np.array([i.CRC for i in infos], np.uint32)
        self.deflated = np.array([i.compress_type == zipfile.ZIP_DEFLATED for i in infos], bool)
        encoded = [m.encode("utf-8") for m in members]
        self._names = np.frombuffer(b"".join(encoded), np.uint8) if encoded else np.zeros(0, np.uint8)
        self._name_ends = np.cumsum([len(e) for e in encoded], dtype=np.int64)
        self._fh: Any = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self.offsets)

    def name(self, i: int) -> str:
        start = int(self._name_ends[i - 1]) if i else 0
        return self._names[start:int(self._name_ends[i])].tobytes().decode("utf-8")

    @property
    def names(self) -> "MemberNames":
        """The member names as a read-only sequence (decoded on access, never stored as a list)."""
        return MemberNames(self)

    def _file(self) -> Any:
        # One handle per process: forked workers must not share a file offset.
        if self._fh is None or self._pid != os.getpid():
            try:
                self._fh = open(self.path, "rb")
            except OSError as exc:
                raise DataFormatError(f"{self.path}: cannot open ({exc})") from None
            self._pid = os.getpid()
        return self._fh

    def read(self, i: int) -> bytes:
        """The uncompressed bytes of member ``i``, CRC-checked."""
        name, size = self.name(i), int(self.compressed[i])
        fh = self._file()
        fh.seek(int(self.offsets[i]))
        chunk = fh.read(self._LOCAL.size + self._SLACK + size)
        if len(chunk) < self._LOCAL.size or chunk[:4] != b"PK\x03\x04":
            raise DataFormatError(f"{self.path}: member {name!r} has a damaged local header (truncated file?)")
        fields = self._LOCAL.unpack_from(chunk)
        start = self._LOCAL.size + fields[-2] + fields[-1]
        if start + size <= len(chunk):
            data = chunk[start:start + size]
        else:  # a local name + extra field longer than the slack: read the data on its own
            fh.seek(int(self.offsets[i]) + start)
            data = fh.read(size)
        try:
            if len(data) != size:
                raise EOFError(f"{len(data)} of {size} bytes present")
            if self.deflated[i]:
                data = zlib.decompress(data, -15)
        except (zlib.error, EOFError) as exc:
            raise DataFormatError(f"{self.path}: member {name!r} is corrupt or truncated ({exc})") from None
        if len(data) != int(self.sizes[i]) or zlib.crc32(data) != int(self.crcs[i]):
            raise DataFormatError(f"{self.path}: member {name!r} is corrupt or truncated (CRC or size mismatch)")
        return data

    def close(self) -> None:
        if self._fh is not None and self._pid == os.getpid():
            self._fh.close()
        self._fh, self._pid = None, None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_fh": None, "_pid": None}


class MemberNames(Sequence):
    """``table.names``: a list-like view of a :class:`ZipMemberTable`'s names."""

    def __init__(self, table: ZipMemberTable) -> None:
        self._table = table

    def __len__(self) -> int:
        return len(self._table)

    def __getitem__(self, i: Any) -> Any:
        if isinstance(i, slice):
            return [self._table.name(j) for j in range(*i.indices(len(self)))]
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"member index {i} out of range ({n} members)")
        return self._table.name(i % n)

    def __eq__(self, other: Any) -> bool:
        return isinstance(other, Sequence) and len(other) == len(self) and all(a == b for a, b in zip(self, other))
