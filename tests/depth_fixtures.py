"""Builders of tiny depth datasets in the exact on-disk formats of the real downloads.

Plain helper module (not a conftest): ``from depth_fixtures import make_nyu_data_zip``.
Every builder returns ``(path, written)`` where ``written`` holds the arrays as
the loader should return them (metres, H x W), so tests compare values, not just shapes.
"""

from __future__ import annotations

import io
import time
import zipfile
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

__all__ = [
    "make_nyu_data_zip",
    "make_nyu_labeled_mat",
    "make_nyu_splits_mat",
    "make_nyu_test_zip",
    "make_make3d_dir",
    "rewrite_zip",
    "scaled_eigen_crop",
]

_SCENES = ("living_room_0038_out", "bedroom_0004_out", "kitchen_0003_out")


def _rgb(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    # Smooth content plus noise: JPEG survives it reasonably, and flips/channel swaps are visible.
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 / max(w - 1, 1), yy * 255 / max(h - 1, 1), (xx + yy) * 127 / max(h + w - 2, 1)], -1)
    return np.clip(base + rng.integers(0, 40, (h, w, 3)), 0, 255).astype(np.uint8)


def _encode(ext: str, img: np.ndarray) -> bytes:
    if img.ndim == 3:
        img = img[:, :, ::-1]  # RGB -> BGR for OpenCV
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


def make_nyu_data_zip(
    path: str | Path,
    n_train: int = 8,
    n_test: int = 4,
    size: tuple[int, int] = (48, 64),
    seed: int = 0,
) -> tuple[Path, dict[str, list[dict[str, Any]]]]:
    """DenseDepth's ``nyu_data.zip``: ``data/nyu2_{train,test}.csv`` + images, no header rows.

    Train: ``data/nyu2_train/<scene>/<i>.jpg`` with 8-bit ``<i>.png`` depth (metres = png/255*10; one
    pixel saturated at 255 = 10 m). Test: ``data/nyu2_test/<00000>_colors.png`` with 16-bit mm
    ``<00000>_depth.png`` (one pixel 0 = invalid). ``written[split][i]`` has ``rgb_member``,
    ``depth_member``, ``rgb`` (as decoded from the stored bytes), ``depth`` (metres).
    """
    path = Path(path)
    rng = np.random.default_rng(seed)
    h, w = size
    written: dict[str, list[dict[str, Any]]] = {"train": [], "test": []}
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for split, n in (("train", n_train), ("test", n_test)):
            rows = []
            for i in range(n):
                rgb = _rgb(rng, h, w)
                if split == "train":
                    scene = _SCENES[i % len(_SCENES)]
                    rm, dm = f"data/nyu2_train/{scene}/{i + 1}.jpg", f"data/nyu2_train/{scene}/{i + 1}.png"
                    raw = rng.integers(1, 255, (h, w)).astype(np.uint8)
                    raw[0, 0] = 255  # saturated: exactly 10 m, not a measurement
                    rgb_bytes = _encode(".jpg", rgb)
                    depth_m = raw.astype(np.float32) / 255.0 * 10.0
                else:
                    rm, dm = f"data/nyu2_test/{i:05d}_colors.png", f"data/nyu2_test/{i:05d}_depth.png"
                    raw = rng.integers(500, 9990, (h, w)).astype(np.uint16)
                    raw[0, 0] = 0  # Kinect hole
                    rgb_bytes = _encode(".png", rgb)
                    depth_m = raw.astype(np.float32) / 1000.0
                zf.writestr(rm, rgb_bytes)
                zf.writestr(dm, _encode(".png", raw))
                decoded = cv2.imdecode(np.frombuffer(rgb_bytes, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
                written[split].append({"rgb_member": rm, "depth_member": dm, "rgb": decoded, "rgb_source": rgb,
                                       "depth": depth_m, "raw": raw})
                rows.append(f"{rm},{dm}")
            zf.writestr(f"data/nyu2_{split}.csv", "\n".join(rows) + "\n")
    return path, written


def rewrite_zip(
    src: str | Path,
    dst: str | Path,
    *,
    drop: Sequence[str] = (),
    replace: dict[str, bytes] | None = None,
    compression: int = zipfile.ZIP_DEFLATED,
) -> Path:
    """Copy a zip, leaving out ``drop`` members and substituting ``replace`` contents (for broken variants)."""
    replace = replace or {}
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", compression=compression) as zout:
        for info in zin.infolist():
            if info.filename in drop:
                continue
            zout.writestr(info.filename, replace.get(info.filename, zin.read(info.filename)))
    return Path(dst)


def _matlab73_header(path: Path) -> None:
    # MATLAB v7.3 files are HDF5 with a 512-byte user block holding the MAT-file text header.
    text = f"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: {time.strftime('%a %b %d %H:%M:%S %Y')} HDF5 schema 1.00 ."
    header = text.encode("ascii").ljust(116, b" ") + b" " * 8 + b"\x00\x02" + b"IM"
    with open(path, "r+b") as fh:
        fh.write(header)


def make_nyu_labeled_mat(
    path: str | Path,
    n: int = 10,
    size: tuple[int, int] = (48, 64),
    *,
    keys: Sequence[str] = ("images", "depths"),
    depth_scale: float = 1.0,
    nonfinite: int = 0,
    seed: int = 0,
) -> tuple[Path, dict[str, np.ndarray]]:
    """``nyu_depth_v2_labeled.mat`` as MATLAB v7.3 writes it (h5py sees the column-major transpose).

    On disk ``images`` is (n, 3, W, H) uint8 and ``depths`` (n, W, H) float32 (real: (1449, 3, 640, 480)).
    ``written["images"]`` is n x H x W x 3 and ``written["depths"]`` n x H x W metres (before
    ``depth_scale``, which tests use to write millimetres; ``nonfinite`` NaN/inf pixels go into image 0).
    """
    import h5py

    path = Path(path)
    rng = np.random.default_rng(seed)
    h, w = size
    images = np.stack([_rgb(rng, h, w) for _ in range(n)])                 # n, H, W, 3
    depths = rng.uniform(0.7, 9.9, (n, h, w)).astype(np.float32)            # n, H, W
    stored = depths * np.float32(depth_scale)
    if nonfinite:
        flat = stored[0].reshape(-1)
        flat[:nonfinite] = np.where(np.arange(nonfinite) % 2 == 0, np.nan, np.inf)
    with h5py.File(path, "w", userblock_size=512) as f:
        if "images" in keys:
            f.create_dataset("images", data=images.transpose(0, 3, 2, 1))    # n, 3, W, H
        if "depths" in keys:
            f.create_dataset("depths", data=stored.transpose(0, 2, 1))       # n, W, H
        f.create_dataset("rawDepths", data=stored.transpose(0, 2, 1))
    _matlab73_header(path)
    return path, {"images": images, "depths": depths, "stored_depths": stored}


def make_nyu_splits_mat(
    path: str | Path, train_idx: Sequence[int], test_idx: Sequence[int], *, version: str = "5", keys: Sequence[str] = ("trainNdxs", "testNdxs")
) -> Path:
    """``splits.mat`` with 1-based ``trainNdxs`` / ``testNdxs`` column vectors (MATLAB v5 like the official file)."""
    path = Path(path)
    arrays = {"trainNdxs": np.asarray(train_idx, np.float64).reshape(-1, 1),
              "testNdxs": np.asarray(test_idx, np.float64).reshape(-1, 1)}
    arrays = {k: v for k, v in arrays.items() if k in keys}
    if version == "5":
        import scipy.io

        scipy.io.savemat(str(path), arrays)
    else:
        import h5py

        with h5py.File(path, "w", userblock_size=512) as f:
            for k, v in arrays.items():
                f.create_dataset(k, data=v.T)  # column vector -> (1, K) as MATLAB v7.3 stores it
        _matlab73_header(path)
    return path


def scaled_eigen_crop(size: tuple[int, int]) -> tuple[int, int, int, int]:
    """The Eigen crop [20, 459, 24, 615] of 480 x 640 scaled to ``size`` (exact at 480 x 640)."""
    h, w = size
    return (round(20 * h / 480), round(460 * h / 480) - 1, round(24 * w / 640), round(616 * w / 640) - 1)


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def make_nyu_test_zip(
    path: str | Path,
    n: int = 4,
    size: tuple[int, int] = (48, 64),
    *,
    compression: int = zipfile.ZIP_STORED,
    depth_scale: float = 1.0,
    crop: Sequence[int] | None = None,
    members: Sequence[str] = ("eigen_test_rgb.npy", "eigen_test_depth.npy", "eigen_test_crop.npy"),
    depth_shape: tuple[int, ...] | None = None,
    seed: int = 0,
) -> tuple[Path, dict[str, Any]]:
    """DenseDepth's ``nyu_test.zip``: ``eigen_test_{rgb,depth,crop}.npy`` at the archive root.

    ``written`` has ``rgb`` (n, H, W, 3) uint8, ``depth`` (n, H, W) float32 metres (one zero pixel per
    image) and ``crop`` (inclusive [top, bottom, left, right]; the real file's at 480 x 640).
    """
    path = Path(path)
    rng = np.random.default_rng(seed)
    h, w = size
    rgb = np.stack([_rgb(rng, h, w) for _ in range(n)])
    depth = rng.uniform(0.7, 9.9, (n, h, w)).astype(np.float32)
    depth[:, 0, 0] = 0.0
    crop = list(crop) if crop is not None else list(scaled_eigen_crop(size))
    stored_depth = depth * np.float32(depth_scale)
    if depth_shape is not None:
        stored_depth = np.resize(stored_depth, depth_shape)
    contents = {
        "eigen_test_rgb.npy": _npy_bytes(rgb),
        "eigen_test_depth.npy": _npy_bytes(stored_depth),
        "eigen_test_crop.npy": _npy_bytes(np.asarray(crop, dtype=np.int64)),
    }
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        for name in members:
            zf.writestr(name, contents[name])
    return path, {"rgb": rgb, "depth": depth, "crop": tuple(crop)}


_MAKE3D_STEMS = ("10.21op2-p-139t000", "combined1-p-154t000", "op1-p-108t000", "manmade1-p-282t0", "img2-p-20t000")


def _make3d_grid(rng: np.random.Generator) -> np.ndarray:
    grid = np.zeros((55, 305, 4), np.float64)
    depth = rng.uniform(2.0, 80.0, (55, 305))
    depth[0, :5] = 81.92  # laser maximum range: beyond the C1 cap
    grid[:, :, 0] = rng.normal(size=(55, 305))  # x, y, z of the laser points (unused)
    grid[:, :, 1] = rng.normal(size=(55, 305))
    grid[:, :, 2] = depth * 0.9
    grid[:, :, 3] = depth
    return grid


def make_make3d_dir(
    root: str | Path,
    n_test: int = 3,
    n_train: int = 2,
    image_size: tuple[int, int] = (64, 48),
    seed: int = 0,
) -> tuple[Path, dict[str, list[dict[str, Any]]]]:
    """Make3D as the official archives unpack: ``Test134/`` + ``Gridlaserdata/`` and ``Train400Img/`` + ``Train400Depth/``.

    Images are ``img-<stem>.jpg`` (real size 2272 x 1704 rows x cols, portrait; scaled down here to
    ``image_size``), depth ``depth_sph_corr-<stem>.mat`` (MATLAB v5) with ``Position3DGrid`` 55 x 305 x 4,
    depth in channel 3. ``written[split]`` lists dicts with ``stem``, ``rgb`` (decoded), ``depth`` (55 x 305).
    """
    import scipy.io

    root = Path(root)
    rng = np.random.default_rng(seed)
    h, w = image_size
    written: dict[str, list[dict[str, Any]]] = {"test": [], "train": []}
    layout = {"test": ("Test134", "Gridlaserdata", n_test), "train": ("Train400Img", "Train400Depth", n_train)}
    for split, (img_dir, depth_dir, n) in layout.items():
        if n == 0:
            continue
        (root / img_dir).mkdir(parents=True, exist_ok=True)
        (root / depth_dir).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            stem = f"{_MAKE3D_STEMS[i % len(_MAKE3D_STEMS)]}{'' if i < len(_MAKE3D_STEMS) else i}{'-tr' if split == 'train' else ''}"
            rgb = _rgb(rng, h, w)
            data = _encode(".jpg", rgb)
            (root / img_dir / f"img-{stem}.jpg").write_bytes(data)
            grid = _make3d_grid(rng)
            scipy.io.savemat(str(root / depth_dir / f"depth_sph_corr-{stem}.mat"), {"Position3DGrid": grid})
            decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
            written[split].append({"stem": stem, "rgb": decoded, "depth": grid[:, :, 3].astype(np.float32)})
    return root, written
