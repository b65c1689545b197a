"""Make3D (Saxena et al.): Train400 / Test134 images paired with laser depth grids.

The archives from make3d.cs.cornell.edu unpack to these folders (all accepted,
directly under ``root`` or one level deeper)::

    Test134.tar.gz        -> Test134/img-<stem>.jpg
    Test134Depth.tar.gz   -> Gridlaserdata/depth_sph_corr-<stem>.mat
    Train400Img.tar.gz    -> Train400Img/img-<stem>.jpg
    Train400Depth.tgz     -> Train400Depth/depth_sph_corr-<stem>.mat

Each ``.mat`` (MATLAB v5) holds ``Position3DGrid`` of shape 55 x 305 x 4 whose
channel 3 is the depth in metres. Images are 2272 x 1704 (rows x cols). Both are
returned at their native resolution; the evaluation crops and resizes.

Example::

    >>> from grmc_plugin.data.make3d import Make3DDataset
    >>> ds = Make3DDataset("make3d", split="test")   # doctest: +SKIP
    >>> s = ds[0]; s["rgb"].shape, s["depth"].shape   # doctest: +SKIP
    ((2272, 1704, 3), (55, 305))
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from torch.utils.data import Dataset

from grmc_plugin.data.nyu.common import check_index, check_metres, sanitize_depth
from grmc_plugin.errors import DataFormatError

__all__ = [
    "MAKE3D_MAX_DEPTH",
    "MAKE3D_DIRS",
    "MAKE3D_EXPECTED_SIZES",
    "Make3DDataset",
    "load_make3d_depth",
    "find_make3d_dirs",
    "is_make3d_root",
]

log = logging.getLogger(__name__)

#: Protocol C1 evaluates only 0 < gt < 70 m; the laser saturates near 81.92 m.
MAKE3D_MAX_DEPTH = 70.0

#: Accepted folder names per split: (image folders, depth folders), first match wins.
MAKE3D_DIRS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "test": (("Test134", "Test134Img"), ("Gridlaserdata", "Test134Depth")),
    "train": (("Train400Img", "Train400"), ("Train400Depth",)),
}
MAKE3D_EXPECTED_SIZES = {"test": 134, "train": 400}

IMAGE_PREFIX, DEPTH_PREFIX = "img-", "depth_sph_corr-"
GRID_KEY, DEPTH_CHANNEL = "Position3DGrid", 3


def _find_dir(root: Path, names: tuple[str, ...]) -> Path | None:
    # Directly under root, then one level deeper (people often extract into per-archive folders).
    for name in names:
        if (root / name).is_dir():
            return root / name
    for child in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else ():
        for name in names:
            if (child / name).is_dir():
                return child / name
    return None


def find_make3d_dirs(root: str | os.PathLike, split: str = "test") -> tuple[Path | None, Path | None]:
    """Locate ``(image_dir, depth_dir)`` of a split below ``root`` (``None`` where absent).

    ``root`` may also be the image folder itself (e.g. ``.../Test134``).
    """
    if split not in MAKE3D_DIRS:
        raise DataFormatError(f"Make3D split must be 'train' or 'test', got {split!r}")
    root = Path(root)
    img_names, depth_names = MAKE3D_DIRS[split]
    if root.name in img_names and root.is_dir():
        return root, _find_dir(root.parent, depth_names)
    return _find_dir(root, img_names), _find_dir(root, depth_names)


def is_make3d_root(root: str | os.PathLike) -> bool:
    """True if ``root`` holds the image folder of either Make3D split."""
    return any(find_make3d_dirs(root, s)[0] is not None for s in MAKE3D_DIRS)


def _stems(folder: Path, prefix: str, suffixes: tuple[str, ...]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.name.startswith(prefix) and p.suffix.lower() in suffixes:
            out[p.name[len(prefix) : -len(p.suffix)]] = p
    return out


def load_make3d_depth(path: str | os.PathLike) -> np.ndarray:
    """``Position3DGrid[:, :, 3]`` of a Make3D ``depth_sph_corr-*.mat`` as float32 metres (55 x 305)."""
    # scipy.io only for the Make3D .mat depth files (import cost)
    import scipy.io

    path = Path(path)
    try:
        mat = scipy.io.loadmat(str(path), variable_names=[GRID_KEY])
    except NotImplementedError:
        raise DataFormatError(f"{path}: MATLAB v7.3 file; Make3D depth files are MATLAB v5 (re-save with -v7)") from None
    except (scipy.io.matlab.MatReadError, ValueError, TypeError, OSError, EOFError) as exc:
        raise DataFormatError(f"{path}: not a readable MATLAB .mat file ({exc})") from None
    if GRID_KEY not in mat:
        try:
            found = [n for n, *_ in scipy.io.whosmat(str(path))]
        except Exception:  # noqa: BLE001 - only for the message
            found = []
        raise DataFormatError(f"{path}: no variable {GRID_KEY!r} (Make3D laser depth file); found {found}")
    grid = np.asarray(mat[GRID_KEY])
    if grid.ndim != 3 or grid.shape[2] != 4 or not np.issubdtype(grid.dtype, np.number):
        raise DataFormatError(
            f"{path}: {GRID_KEY} has shape {grid.shape} dtype {grid.dtype}; expected rows x cols x 4 numbers "
            "(55 x 305 x 4, depth in channel 3)"
        )
    depth = np.ascontiguousarray(grid[:, :, DEPTH_CHANNEL], dtype=np.float32)
    # The laser tops out near 82 m, so anything in the thousands is a unit mix-up.
    check_metres(depth, f"{path} {GRID_KEY}[:, :, {DEPTH_CHANNEL}]", limit=1000.0)
    return depth


class Make3DDataset(Dataset):
    """Make3D Test134 or Train400 as sample dicts (``rgb`` native size, ``depth`` the native 55 x 305 grid).

    Args:
        root: folder holding the extracted archives (see module docstring), or
            the image folder itself.
        split: ``"test"`` (Test134) or ``"train"`` (Train400).
        load_depth: ``False`` for images only (no depth folder needed).
        image_dir, depth_dir: explicit folders, overriding the search.
        max_depth: the mask keeps ``0 < depth < max_depth`` (70 m: protocol C1).

    Example::

        >>> ds = Make3DDataset("make3d", split="test")   # doctest: +SKIP
        >>> len(ds)                                      # doctest: +SKIP
        134
    """

    format_name = "make3d"
    eigen_crop = None  # NYU-only; Make3D uses its own central crop in the evaluation

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "test",
        load_depth: bool = True,
        image_dir: str | os.PathLike | None = None,
        depth_dir: str | os.PathLike | None = None,
        max_depth: float = MAKE3D_MAX_DEPTH,
    ) -> None:
        self.path = Path(root)
        self.split = split
        self.load_depth = bool(load_depth)
        self.max_depth = float(max_depth)
        self.nonfinite_pixels = 0
        if not self.path.exists():
            raise DataFormatError(f"{self.path}: no such directory (expected a Make3D folder)")
        found_img, found_depth = find_make3d_dirs(self.path, split)
        img_dir = Path(image_dir) if image_dir is not None else found_img
        dep_dir = Path(depth_dir) if depth_dir is not None else found_depth
        img_names, depth_names = MAKE3D_DIRS[split]
        if img_dir is None or not img_dir.is_dir():
            raise DataFormatError(
                f"{self.path}: no Make3D {split} image folder (looked for {' or '.join(img_names)}/ here and one level down; "
                f"found {sorted(p.name for p in self.path.iterdir()) if self.path.is_dir() else 'a file'})"
            )
        images = _stems(img_dir, IMAGE_PREFIX, (".jpg", ".jpeg", ".png"))
        if not images:
            raise DataFormatError(f"{img_dir}: no {IMAGE_PREFIX}<stem>.jpg images")
        self.image_dir, self.depth_dir = img_dir, None
        if self.load_depth:
            if dep_dir is None or not dep_dir.is_dir():
                raise DataFormatError(
                    f"{self.path}: no Make3D {split} depth folder (looked for {' or '.join(depth_names)}/ with "
                    f"{DEPTH_PREFIX}<stem>.mat files); extract the depth archive next to {img_dir.name}/"
                )
            depths = _stems(dep_dir, DEPTH_PREFIX, (".mat",))
            only_img = sorted(set(images) - set(depths))
            only_depth = sorted(set(depths) - set(images))
            if only_img or only_depth:
                parts = []
                if only_img:
                    parts.append(f"{len(only_img)} image(s) without depth, e.g. {[images[s].name for s in only_img[:3]]}")
                if only_depth:
                    parts.append(f"{len(only_depth)} depth file(s) without image, e.g. {[depths[s].name for s in only_depth[:3]]}")
                raise DataFormatError(
                    f"{img_dir} and {dep_dir}: images and depth files do not pair up by stem "
                    f"({IMAGE_PREFIX}<stem>.jpg <-> {DEPTH_PREFIX}<stem>.mat): " + "; ".join(parts)
                )
            self.depth_dir = dep_dir
            self.stems = sorted(images)
            self.depth_files = [depths[s] for s in self.stems]
            load_make3d_depth(self.depth_files[0])  # cheap layout check of one file now, not in a worker later
        else:
            self.stems = sorted(images)
            self.depth_files = []
        self.image_files = [images[s] for s in self.stems]
        self.names = [f"{img_dir.name}/{p.name}" for p in self.image_files]
        log.info("%s", self.describe())

    @property
    def expected_len(self) -> int:
        return MAKE3D_EXPECTED_SIZES[self.split]

    def describe(self) -> str:
        note = "" if len(self) == self.expected_len else f"; the complete set has {self.expected_len}"
        return f"make3d {self.image_dir} [{self.split}]: {len(self)} samples{note}"

    def __len__(self) -> int:
        return len(self.image_files)

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = check_index(index, self)
        path = self.image_files[index]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DataFormatError(f"{path}: cannot decode the image (not a valid JPEG/PNG?)")
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        name = self.names[index]
        if not self.load_depth:
            return {"rgb": rgb, "name": name}
        depth, mask, n_bad = sanitize_depth(load_make3d_depth(self.depth_files[index]), max_depth=self.max_depth)
        if n_bad:
            self.nonfinite_pixels += n_bad
            warnings.warn(f"{self.depth_files[index]}: {n_bad} non-finite depth values masked out")
        return {"rgb": rgb, "depth": depth, "mask": mask, "name": name}

    def __repr__(self) -> str:
        return f"Make3DDataset({str(self.path)!r}, split={self.split!r}, n={len(self)}, load_depth={self.load_depth})"
