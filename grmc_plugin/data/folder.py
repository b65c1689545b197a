"""An unlabeled, recursive folder of images for pretraining.

Example::

    >>> from grmc_plugin.data.folder import ImageFolder
    >>> ds = ImageFolder("path/to/images")          # doctest: +SKIP
    >>> image = ds[0]                  # a PIL RGB image  # doctest: +SKIP
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

from PIL import Image, UnidentifiedImageError
from torch.utils.data import Dataset

from grmc_plugin.errors import DataFormatError

__all__ = ["IMAGE_EXTENSIONS", "ImageFolder", "list_images"]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


def list_images(root: str | os.PathLike) -> list[Path]:
    """All image files below ``root`` (recursive, sorted, by extension, case-insensitive)."""
    root = Path(root)
    if not root.exists():
        raise DataFormatError(f"{root}: no such directory")
    if not root.is_dir():
        raise DataFormatError(f"{root}: expected a directory of images")
    files = sorted(
        p for p in root.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file() and not p.name.startswith(".")
    )
    if not files:
        raise DataFormatError(f"{root}: no images found (looked recursively for {', '.join(IMAGE_EXTENSIONS)})")
    return files


def load_rgb(path: Path) -> Image.Image:
    """Decode an image fully and return it as RGB; errors name the file and the problem."""
    try:
        if path.stat().st_size == 0:
            raise DataFormatError(f"{path}: empty file (0 bytes)")
        with Image.open(path) as img:
            img.load()  # decode now: truncated files fail here, not inside a worker later
            if img.mode in ("I;16", "I;16B", "I;16L", "I"):
                # 16-bit grayscale: keep the high byte (PIL's convert would clip).
                import numpy as np

                arr = (np.asarray(img, dtype=np.uint32) >> 8).clip(0, 255).astype(np.uint8)
                return Image.fromarray(arr, mode="L").convert("RGB")
            return img.convert("RGB")
    except DataFormatError:
        raise
    except UnidentifiedImageError:
        raise DataFormatError(f"{path}: not an image file (PIL cannot identify it)") from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise DataFormatError(f"{path}: unreadable or truncated image ({exc})") from None


class ImageFolder(Dataset):
    """Every image below ``root`` as an RGB PIL image (gray, RGBA, palette and 16-bit are converted).

    Args:
        root: directory, searched recursively.
        on_bad_image: ``"skip"`` replaces an unreadable file by the next
            readable one (a warning names the file; ``bad_files`` and the
            optional ``bad_file_log`` collect it), ``"error"`` raises a
            :class:`DataFormatError` naming the file.
    """

    def __init__(self, root: str | os.PathLike, on_bad_image: str = "skip", bad_file_log: str | os.PathLike | None = None) -> None:
        if on_bad_image not in ("skip", "error"):
            raise DataFormatError(f"on_bad_image must be 'skip' or 'error', got {on_bad_image!r}")
        self.root = Path(root)
        self.files = list_images(self.root)
        self.on_bad_image = on_bad_image
        self.bad_files: set[str] = set()
        # DataLoader workers are separate processes: a shared append-only log
        # is how the main process learns which files they skipped.
        self.bad_file_log = Path(bad_file_log) if bad_file_log else None

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> Any:
        # A skipped file is replaced by the next readable one, so batches stay
        # full: MoCo's queue is only aligned when every step enqueues a whole batch.
        n = len(self.files)
        for offset in range(n):
            path = self.files[(index + offset) % n]
            try:
                return load_rgb(path)
            except DataFormatError as exc:
                if self.on_bad_image == "error":
                    raise
                self._record_bad(path, exc)
        raise DataFormatError(f"{self.root}: none of the {n} image files could be read")

    def _record_bad(self, path: Path, exc: Exception) -> None:
        if str(path) in self.bad_files:
            return
        self.bad_files.add(str(path))
        warnings.warn(f"skipping {exc}", stacklevel=3)
        if self.bad_file_log is not None:
            with open(self.bad_file_log, "a") as fh:
                fh.write(f"{path}\t{str(exc).replace(chr(10), ' ')}\n")

    def describe(self) -> str:
        return f"image folder {self.root} ({len(self)} images)"

    def __repr__(self) -> str:
        return f"ImageFolder(root={str(self.root)!r}, images={len(self)}, on_bad_image={self.on_bad_image!r})"
