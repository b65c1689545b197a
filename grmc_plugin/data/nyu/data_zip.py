"""DenseDepth's ``nyu_data.zip``: ``data/nyu2_{train,test}.csv`` rows of ``rgb_path,depth_path``, read in place.

Train depth is an 8-bit PNG (metres = png / 255 * 10), test depth a 16-bit PNG
in millimetres; nothing of the ~4 GB archive is extracted.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from grmc_plugin.data.nyu.common import (
    NYU_MAX_DEPTH,
    NYUBase,
    ZipMemberTable,
    decode_image_bytes,
    log,
    open_zip,
    read_member,
)
from grmc_plugin.errors import DataFormatError

__all__ = ["NYUDataZip"]

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class NYUDataZip(NYUBase):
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
        zf = open_zip(self.path)
        try:
            names = zf.namelist()
            csv_member = self._find_csv(names, split)
            text = read_member(zf, csv_member, self.path)
            self.csv_member = csv_member
            rows = self._parse_csv(text, csv_member)
            rgb, depth = self._resolve(rows, set(names), csv_member)
            # Flat tables, not lists of strings: see ZipMemberTable (memory per worker, O(1) reads).
            self._rgb = ZipMemberTable(self.path, zf, rgb)
            self._depth = ZipMemberTable(self.path, zf, depth) if self.load_depth else None
        finally:
            zf.close()
        self.names = self._rgb.names
        log.info("%s", self.describe())

    @property
    def rgb_members(self) -> Sequence[str]:
        return self._rgb.names

    @property
    def depth_members(self) -> Sequence[str] | None:
        """The depth member of each sample (``None`` with ``load_depth=False``: not resolved)."""
        return self._depth.names if self._depth is not None else None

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
        rm = self._rgb.name(index)
        rgb = decode_image_bytes(self._rgb.read(index), f"{self.path} member {rm!r}")
        if self._depth is None:
            return self._sample(rgb, None, rm, "")
        dm = self._depth.name(index)
        where = f"{self.path} member {dm!r}"
        raw = decode_image_bytes(self._depth.read(index), where, depth=True)
        if raw.dtype == np.uint8:
            depth = raw.astype(np.float32) / 255.0 * 10.0
        elif raw.dtype == np.uint16:
            depth = raw.astype(np.float32) / 1000.0
        else:
            raise DataFormatError(f"{where}: depth PNG has dtype {raw.dtype}; expected 8-bit (train) or 16-bit mm (test)")
        return self._sample(rgb, depth, rm, where)
