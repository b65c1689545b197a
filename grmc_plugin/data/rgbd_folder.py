"""Your own RGB-D data: a folder of ``rgb/`` images paired by file stem with ``depth/`` maps.

Layout (format name ``rgbd_folder``, detected whenever a folder holds both
``rgb/`` and ``depth/``)::

    my_camera/
      rgb/0001.jpg     0002.jpg ...     (.jpg .jpeg .png .bmp .webp)
      depth/0001.png   0002.png ...     (16-bit PNG, or .npy float metres)
      train.txt        optional: one stem per line (``0001``)
      test.txt         optional

Depth encodings:

* 16-bit PNG: ``metres = stored value / depth_scale`` -- 1000 for
  millimetres (the default; RealSense, Azure Kinect), 256 for KITTI, 5000
  for TUM RGB-D. An 8-bit PNG is refused: it cannot hold depth at a useful
  precision (it is usually a visualisation, not the measurement).
* ``.npy``: a 2-D float array already in metres (``depth_scale`` is not used).
* ``.exr``: only where this OpenCV build reads EXR; otherwise convert to ``.npy``.

Pixels whose *stored* value equals ``invalid_value`` (0 by default: what
depth cameras write where they measured nothing), non-finite values and
values <= 0 get ``mask`` False and depth 0.

Splits: with ``train.txt`` / ``test.txt`` each split is the stems listed (in
file order). With only one of them, the other split is every remaining
stem (a hold-out). With neither, **every item is in both splits** and
:meth:`RGBDFolder.describe` says so: you then evaluate on your training
images, which tells you the fit, not how the model generalises -- write a
``test.txt`` for that. ``split="all"`` is every stem.

Images are read lazily (construction lists the stems and reads one pair to
catch layout mistakes early); EXIF orientation is ignored, since depth maps
are aligned with the sensor's pixel grid, not the displayed photo.

    >>> import tempfile, cv2, numpy as np
    >>> root = Path(tempfile.mkdtemp())
    >>> (root / "rgb").mkdir(); (root / "depth").mkdir()
    >>> _ = cv2.imwrite(str(root / "rgb" / "a.png"), np.zeros((4, 6, 3), np.uint8))
    >>> _ = cv2.imwrite(str(root / "depth" / "a.png"), np.full((4, 6), 1500, np.uint16))
    >>> ds = RGBDFolder(root, split="test")
    >>> s = ds[0]
    >>> s["rgb"].shape, s["depth"].dtype, float(s["depth"][0, 0]), bool(s["mask"].all()), s["name"]
    ((4, 6, 3), dtype('float32'), 1.5, True, 'a')
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from torch.utils.data import Dataset

from grmc_plugin.data.nyu.common import check_index, check_metres
from grmc_plugin.errors import DataFormatError
from grmc_plugin.io import atomic_write_bytes

__all__ = [
    "RGBDFolder",
    "RGB_EXTENSIONS",
    "DEPTH_EXTENSIONS",
    "DEFAULT_DEPTH_SCALE",
    "DEFAULT_INVALID_VALUE",
    "is_rgbd_folder",
    "read_depth_file",
    "write_depth_png",
]

log = logging.getLogger(__name__)

RGB_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
DEPTH_EXTENSIONS = (".png", ".npy", ".exr")
#: stored value / scale = metres; 1000 = millimetres
DEFAULT_DEPTH_SCALE = 1000.0
DEFAULT_INVALID_VALUE = 0.0
RGB_DIR, DEPTH_DIR = "rgb", "depth"
SPLIT_FILES = {"train": "train.txt", "test": "test.txt"}
# An .npy "in metres" whose values reach this is almost surely millimetres (outdoor LiDAR stays below ~300 m).
_NPY_METRE_LIMIT = 1000.0


def is_rgbd_folder(path: str | os.PathLike) -> bool:
    """True if ``path`` is a folder with ``rgb/`` and ``depth/`` subfolders."""
    p = Path(path)
    return (p / RGB_DIR).is_dir() and (p / DEPTH_DIR).is_dir()


def _check_scale(depth_scale: Any, invalid_value: Any) -> tuple[float, float]:
    for name, value in (("depth_scale", depth_scale), ("invalid_value", invalid_value)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise DataFormatError(f"{name} must be a finite number, got {value!r}")
    if depth_scale <= 0:
        raise DataFormatError(f"depth_scale must be > 0 (stored value / depth_scale = metres), got {depth_scale!r}")
    if invalid_value < 0:
        raise DataFormatError(f"invalid_value must be >= 0 (negative depths are always invalid), got {invalid_value!r}")
    return float(depth_scale), float(invalid_value)


def _read_png(path: Path) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataFormatError(f"{path}: cannot decode the depth PNG (empty, truncated or not a PNG)")
    if raw.dtype == np.uint8:
        raise DataFormatError(f"{path}: 8-bit depth PNG; depth must be a 16-bit PNG (stored value / depth_scale = "
                              "metres, e.g. millimetres with depth_scale 1000) or a .npy in metres; an 8-bit PNG is "
                              "usually a visualisation, not the measurement")
    if raw.dtype != np.uint16:
        raise DataFormatError(f"{path}: depth PNG of dtype {raw.dtype}; expected 16-bit (uint16)")
    if raw.ndim != 2:
        raise DataFormatError(f"{path}: depth PNG has {raw.shape[2]} channels; expected a single-channel 16-bit PNG")
    return raw


def _read_npy(path: Path) -> np.ndarray:
    try:
        raw = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise DataFormatError(f"{path}: not a readable .npy array ({exc})") from None
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[:, :, 0]
    if raw.ndim != 2 or not (np.issubdtype(raw.dtype, np.floating) or np.issubdtype(raw.dtype, np.integer)):
        raise DataFormatError(f"{path}: .npy depth has shape {raw.shape} dtype {raw.dtype}; expected a 2-D float "
                              "array in metres")
    raw = raw.astype(np.float32)
    check_metres(raw, str(path), limit=_NPY_METRE_LIMIT)
    return raw


def _read_exr(path: Path) -> np.ndarray:
    try:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error:
        raw = None
    if raw is None:
        raise DataFormatError(f"{path}: this OpenCV build cannot read EXR; convert the depth maps to .npy float32 "
                              "metres (np.save('depth/STEM.npy', depth_in_metres))")
    if raw.ndim == 3:
        raw = raw[:, :, 0]
    return raw.astype(np.float32)


def read_depth_file(
    path: str | os.PathLike,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    invalid_value: float = DEFAULT_INVALID_VALUE,
) -> tuple[np.ndarray, np.ndarray]:
    """``(depth float32 metres, mask bool)`` of one depth file (16-bit PNG, ``.npy`` or ``.exr``).

    ``invalid_value`` is compared with the stored value (the PNG's integer,
    the ``.npy``'s metres); those pixels, non-finite and non-positive ones get
    mask False and depth 0. Raises if no pixel is valid.

        >>> import tempfile, cv2, numpy as np
        >>> p = Path(tempfile.mkdtemp()) / "d.png"
        >>> _ = cv2.imwrite(str(p), np.array([[0, 256, 512]], np.uint16))
        >>> d, m = read_depth_file(p, depth_scale=256)
        >>> d.tolist(), m.tolist()
        ([[0.0, 1.0, 2.0]], [[False, True, True]])
    """
    path = Path(path)
    depth_scale, invalid_value = _check_scale(depth_scale, invalid_value)
    suffix = path.suffix.lower()
    if suffix == ".png":
        raw = _read_png(path)
        depth = raw.astype(np.float32) / np.float32(depth_scale)
    elif suffix == ".npy":
        depth = raw = _read_npy(path)
    elif suffix == ".exr":
        depth = raw = _read_exr(path)
    else:
        raise DataFormatError(f"{path}: unsupported depth file type {suffix!r}; expected {', '.join(DEPTH_EXTENSIONS)}")
    mask = np.isfinite(depth) & (raw != invalid_value) & (depth > 0)
    if not mask.any():
        raise DataFormatError(f"{path}: no valid depth pixel (every value is invalid: equal to invalid_value "
                              f"{invalid_value:g}, non-finite or <= 0)")
    depth = np.where(mask, depth, np.float32(0)).astype(np.float32)
    return depth, mask


def write_depth_png(path: str | os.PathLike, depth_m: np.ndarray, depth_scale: float = DEFAULT_DEPTH_SCALE) -> Path:
    """Write metres as a 16-bit PNG at ``depth_scale`` (the inverse of :func:`read_depth_file`), clipped to uint16.

        >>> import tempfile, numpy as np
        >>> p = write_depth_png(Path(tempfile.mkdtemp()) / "d.png", np.array([[1.0, 2.5]]), depth_scale=256)
        >>> read_depth_file(p, depth_scale=256)[0].tolist()
        [[1.0, 2.5]]
    """

    depth_scale, _ = _check_scale(depth_scale, 0.0)
    depth_m = np.asarray(depth_m)
    if not np.issubdtype(depth_m.dtype, np.floating):
        depth_m = depth_m.astype(np.float32)
    # computed in the input's float type: for float32 metres and 1000 this is exactly the old millimetre PNG
    stored = np.clip(np.rint(np.nan_to_num(depth_m) * depth_scale), 0, 65535)
    ok, buf = cv2.imencode(".png", stored.astype(np.uint16))
    if not ok:  # pragma: no cover - OpenCV encodes uint16 PNGs
        raise RuntimeError(f"could not encode {path}")
    return atomic_write_bytes(Path(path), buf.tobytes())


def _index(folder: Path, extensions: tuple[str, ...]) -> dict[str, Path]:
    """stem -> file of the wanted types directly in ``folder`` (hidden files skipped); a stem twice is an error."""
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if not p.is_file() or p.name.startswith(".") or p.suffix.lower() not in extensions:
            continue
        if p.stem in out:
            raise DataFormatError(f"{p}: stem {p.stem!r} appears twice in {folder} ({out[p.stem].name} and {p.name}); "
                                  "keep one file per stem")
        out[p.stem] = p
    if not out:
        found = sorted(p.name for p in folder.iterdir())[:5]
        raise DataFormatError(f"{folder}: no files of type {', '.join(extensions)} (found {found or 'nothing'})")
    return out


def _check_pairs(root: Path, images: dict[str, Path], depths: dict[str, Path]) -> None:
    only_rgb = sorted(set(images) - set(depths))
    only_depth = sorted(set(depths) - set(images))
    if not (only_rgb or only_depth):
        return
    parts = []
    if only_rgb:
        parts.append(f"{len(only_rgb)} image(s) without depth, e.g. {[images[s].name for s in only_rgb[:3]]}")
    if only_depth:
        parts.append(f"{len(only_depth)} depth map(s) without image, e.g. {[depths[s].name for s in only_depth[:3]]}")
    raise DataFormatError(f"{root}: rgb/ and depth/ do not pair up by stem (rgb/STEM.jpg <-> depth/STEM.png): "
                          + "; ".join(parts))


def _read_list(path: Path, known: dict[str, Path]) -> list[str]:
    """The stems listed in a split file (blank lines and ``#`` comments skipped; ``0001.jpg`` means ``0001``)."""
    stems: list[str] = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        entry = line.strip()
        if not entry or entry.startswith("#"):
            continue
        stem = entry if entry in known else Path(entry).stem
        if stem not in known:
            raise DataFormatError(f"{path}:{lineno}: stem {entry!r} has no file in {RGB_DIR}/ (or {DEPTH_DIR}/)")
        if stem not in stems:
            stems.append(stem)
    if not stems:
        raise DataFormatError(f"{path}: split list is empty (one stem per line)")
    return stems


def _split_stems(root: Path, split: str, known: dict[str, Path]) -> tuple[list[str], str]:
    """The stems of ``split`` and a note on where they came from (see the module docstring)."""
    if split not in ("train", "test", "all"):
        raise DataFormatError(f"{root}: split must be 'train', 'test' or 'all', got {split!r}")
    everything = sorted(known)
    if split == "all":
        return everything, "all items"
    lists = {s: root / f for s, f in SPLIT_FILES.items() if (root / f).is_file()}
    if not lists:
        return everything, "no train.txt/test.txt: every item is in both splits"
    if split in lists:
        return _read_list(lists[split], known), SPLIT_FILES[split]
    (other,) = lists
    taken = set(_read_list(lists[other], known))
    rest = [s for s in everything if s not in taken]
    if not rest:
        raise DataFormatError(f"{lists[other]}: lists every item, so no {split} items remain; add {SPLIT_FILES[split]}")
    return rest, f"the items not in {SPLIT_FILES[other]}"


class RGBDFolder(Dataset):
    """A ``rgb/`` + ``depth/`` folder as sample dicts (``rgb`` uint8 HxWx3, ``depth`` float32 m, ``mask``, ``name``).

    Args:
        root: the folder (see the module docstring for the layout).
        split: ``"train"``, ``"test"`` or ``"all"``.
        load_depth: ``False`` for RGB-only samples (pretraining; ``depth/`` is not read).
        depth_scale: 16-bit PNG stored value / ``depth_scale`` = metres (1000: mm).
        invalid_value: the stored value of missing pixels (mask False).
        max_depth: if given, the mask also drops ``depth >= max_depth``.

    ``name`` is the stem, so ``labeled_subset.txt`` and ``per_image.csv`` list stems.
    """

    format_name = "rgbd_folder"
    eigen_crop = None  # no crop stored with the data (evaluate's crop "file" is NYU-only)

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        load_depth: bool = True,
        depth_scale: float = DEFAULT_DEPTH_SCALE,
        invalid_value: float = DEFAULT_INVALID_VALUE,
        max_depth: float | None = None,
    ) -> None:
        self.path = Path(root)
        self.split = split
        self.load_depth = bool(load_depth)
        self.depth_scale, self.invalid_value = _check_scale(depth_scale, invalid_value)
        self.max_depth = None if max_depth is None else float(max_depth)
        if not is_rgbd_folder(self.path):
            raise DataFormatError(f"{self.path}: expected a folder with {RGB_DIR}/ and {DEPTH_DIR}/ subfolders")
        images = _index(self.path / RGB_DIR, RGB_EXTENSIONS)
        depths: dict[str, Path] = {}
        if self.load_depth:
            depths = _index(self.path / DEPTH_DIR, DEPTH_EXTENSIONS)
            _check_pairs(self.path, images, depths)
        self.stems, self.split_source = _split_stems(self.path, split, images)
        self.image_files = [images[s] for s in self.stems]
        self.depth_files = [depths[s] for s in self.stems] if self.load_depth else []
        self.names = list(self.stems)
        if self.load_depth:
            self[0]  # one pair now: a wrong encoding or size fails here, not inside a DataLoader worker later
        log.info("%s", self.describe())

    def describe(self) -> str:
        return f"rgbd_folder {self.path} [{self.split}]: {len(self)} samples ({self.split_source})"

    def __len__(self) -> int:
        return len(self.stems)

    def _read_rgb(self, path: Path) -> np.ndarray:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if bgr is None:
            raise DataFormatError(f"{path}: cannot decode the image (empty, truncated or not an image)")
        return np.ascontiguousarray(bgr[:, :, ::-1])

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = check_index(index, self)
        rgb = self._read_rgb(self.image_files[index])
        if not self.load_depth:
            return {"rgb": rgb, "name": self.names[index]}
        path = self.depth_files[index]
        depth, mask = read_depth_file(path, self.depth_scale, self.invalid_value)
        if depth.shape != rgb.shape[:2]:
            raise DataFormatError(f"{path}: depth is {depth.shape[0]}x{depth.shape[1]} but "
                                  f"{self.image_files[index].name} is {rgb.shape[0]}x{rgb.shape[1]}; pair each image "
                                  "with a depth map of the same size (register/resize the depth to the RGB camera)")
        if self.max_depth is not None:
            mask &= depth < self.max_depth
        return {"rgb": rgb, "depth": depth, "mask": mask, "name": self.names[index]}

    def __repr__(self) -> str:
        return f"RGBDFolder({str(self.path)!r}, split={self.split!r}, n={len(self)}, load_depth={self.load_depth})"
