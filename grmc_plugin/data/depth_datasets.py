"""The labeled depth formats: their registry, detection from a file's content, and opening one.

:func:`grmc_plugin.data.open_dataset` is the one entry point for opening data;
for a labeled path it comes here.

* ``nyu_data_zip`` -- DenseDepth ``nyu_data.zip`` (``data/nyu2_*.csv``): :class:`NYUDataZip`
* ``nyu_test_zip`` -- DenseDepth ``nyu_test.zip`` (``eigen_test_*.npy``): :class:`NYUTestZip`
* ``nyu_labeled_mat`` -- ``nyu_depth_v2_labeled.mat`` (+ ``splits.mat``): :class:`NYULabeledMat`
* ``make3d`` -- a folder with ``Test134/`` + ``Gridlaserdata/`` and/or ``Train400Img/`` +
  ``Train400Depth/``: :class:`Make3DDataset`
* ``rgbd_folder`` -- your own camera's data: a folder with ``rgb/`` + ``depth/`` paired by
  stem (16-bit PNG at ``depth_scale``, or ``.npy`` metres): :class:`~grmc_plugin.data.rgbd_folder.RGBDFolder`

Example::

    >>> from grmc_plugin.data import open_dataset
    >>> ds = open_dataset("nyu_data.zip", split="train", labeled=False)  # doctest: +SKIP
    >>> ds.describe()                                                             # doctest: +SKIP
    'nyu_data_zip nyu_data.zip [train]: 50,688 samples'
"""

from __future__ import annotations

import inspect
import os
import zipfile
from pathlib import Path
from typing import Any, Callable, Collection, Mapping

from torch.utils.data import Dataset

from grmc_plugin.data.labels import LabeledSubset
from grmc_plugin.data.make3d import Make3DDataset, is_make3d_root
from grmc_plugin.data.nyu import NYUDataZip, NYULabeledMat, NYUTestZip
from grmc_plugin.data.rgbd_folder import RGBDFolder, is_rgbd_folder
from grmc_plugin.data.sources import SYNTHETIC, open_dataset
from grmc_plugin.errors import DataFormatError
from grmc_plugin.registry import Registry, UnknownNameError

__all__ = ["DEPTH_FORMATS", "list_depth_formats", "register_depth_format", "detect_depth_format", "open_format", "open_validation_set",
           "SYNTHETIC_VALIDATION_SEED"]

#: format name -> dataset class; each class takes ``(path, split=..., load_depth=..., **kwargs)``.
#: Third-party formats register with :func:`register_depth_format` or an entry point
#: in the ``grmc_plugin.depth_formats`` group (see :mod:`grmc_plugin.registry`).
DEPTH_FORMATS: Registry[Callable[..., Dataset]] = Registry("depth data format",
                                                           entry_point_group="grmc_plugin.depth_formats")

_EXPECTED = (
    "a DenseDepth nyu_data.zip (data/nyu2_train.csv + data/nyu2_test.csv), a DenseDepth nyu_test.zip "
    "(eigen_test_rgb.npy, eigen_test_depth.npy, eigen_test_crop.npy), the official nyu_depth_v2_labeled.mat "
    "(MATLAB v7.3 with 'images' and 'depths'), or a Make3D folder (Test134/ + Gridlaserdata/, Train400Img/ + "
    "Train400Depth/)"
    ", or your own data as a folder with rgb/ and depth/ (files paired by stem)"
)


def list_depth_formats(pattern: str = "*") -> list[str]:
    """Registered labeled data format names matching a shell pattern.

        >>> list_depth_formats("nyu_*")
        ['nyu_data_zip', 'nyu_labeled_mat', 'nyu_test_zip']
    """
    return DEPTH_FORMATS.list(pattern)


def register_depth_format(name: str) -> Callable[[Callable[..., Dataset]], Callable[..., Dataset]]:
    """Register a dataset class under a format name (usable as ``open_dataset(..., format=name)``)."""
    return DEPTH_FORMATS.register(name)


for _name, _cls in (
    ("nyu_data_zip", NYUDataZip),
    ("nyu_test_zip", NYUTestZip),
    ("nyu_labeled_mat", NYULabeledMat),
    ("make3d", Make3DDataset),
    ("rgbd_folder", RGBDFolder),
):
    register_depth_format(_name)(_cls)


def _sniff_zip(path: Path) -> str:
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise DataFormatError(f"{path}: not a readable zip archive (truncated or corrupt download?): {exc}") from None
    bases = {n.rsplit("/", 1)[-1] for n in names}
    if bases & {"nyu2_train.csv", "nyu2_test.csv"}:
        return "nyu_data_zip"
    if "eigen_test_rgb.npy" in bases:
        return "nyu_test_zip"
    shown = ", ".join(repr(n) for n in names[:5]) or "nothing"
    raise DataFormatError(
        f"{path}: zip with an unknown layout (found {len(names)} members: {shown}{', ...' if len(names) > 5 else ''}); "
        f"expected {_EXPECTED}"
    )


def detect_depth_format(path: str | os.PathLike) -> str:
    """The format name of ``path`` (a key of :data:`DEPTH_FORMATS`), judged by content, not file name."""
    path = Path(path)
    if not path.exists():
        raise DataFormatError(f"{path}: no such file or directory (expected {_EXPECTED})")
    if path.is_dir():
        if is_rgbd_folder(path):  # checked first: a user's rgb/ + depth/ folder is never a Make3D tree
            return "rgbd_folder"
        if is_make3d_root(path):
            return "make3d"
        entries = sorted(p.name for p in path.iterdir())[:8]
        raise DataFormatError(f"{path}: directory is not a Make3D folder or an rgb/ + depth/ folder "
                              f"(found {entries}); expected {_EXPECTED}")
    with open(path, "rb") as fh:
        head = fh.read(1024)
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06") or zipfile.is_zipfile(path):
        return _sniff_zip(path)
    # h5py only for a .mat file: its import is not paid by zip and folder users
    import h5py

    if h5py.is_hdf5(str(path)):
        return "nyu_labeled_mat"
    if head.startswith(b"MATLAB 5.0 MAT-file"):
        raise DataFormatError(
            f"{path}: a MATLAB v5 file; the NYU labeled .mat is v7.3 (HDF5). If this is splits.mat, pass the "
            "labeled .mat as the data and this file as splits="
        )
    if path.suffix.lower() == ".zip":
        raise DataFormatError(f"{path}: not a readable zip archive (truncated or corrupt download?)")
    raise DataFormatError(f"{path}: unrecognised file ({head[:16]!r}...); expected {_EXPECTED}")


def open_format(path: str | os.PathLike, split: str, load_depth: bool, *, format: str | None = None,  # noqa: A002
                **kwargs: Any) -> Dataset:
    """The dataset class of ``format`` (detected from the content when ``None``) opened on ``path``.

    The labeled-file step of :func:`grmc_plugin.data.open_dataset`; options a
    format does not take are one error naming them, not a TypeError from inside.
    """
    name = format if format is not None else detect_depth_format(path)
    try:
        cls = DEPTH_FORMATS.get(name)
    except UnknownNameError as err:
        raise DataFormatError(str(err)) from None
    accepted = set(inspect.signature(cls).parameters)
    unknown = sorted(set(kwargs) - accepted)
    if unknown:  # e.g. splits= given for a zip: say so instead of a TypeError from deep inside
        raise DataFormatError(f"{path}: the {name} format does not take option(s) {unknown}; it takes {sorted(accepted)}")
    return cls(path, split=split, load_depth=load_depth, **kwargs)


#: Base seed of the synthetic *validation* scenes: the training distribution
#: (``split="train"``), disjoint from the demo's and benchmark's training
#: scenes (base seed 0) and from the test split. Settings are chosen on these.
SYNTHETIC_VALIDATION_SEED = 1


def open_validation_set(data: str, *, split: str = "train", num_images: int | None = None,
                        size: tuple[int, int] = (96, 128), depth_options: Mapping[str, float] | None = None,
                        exclude: Collection[int] = ()) -> Dataset:
    """A labeled set to validate or probe on: ``"synthetic"`` (validation scenes) or any depth file/folder.

    ``num_images`` keeps N samples spread evenly over the file (all when
    ``None``; the synthetic scenes need it): NYU's files are sorted by scene,
    so the first N frames would be one or two rooms. ``split`` applies to
    files; the default ``train`` keeps settings chosen on this set off the
    test split (``nyu_test.zip`` has only ``test``: ask for it to validate
    there anyway, and expect the test scores then to be optimistic).
    ``exclude``: sample indices of the file's split never to pick (the
    labeled subset, when fine-tuning validates on its own training file).
    ``depth_options`` (``depth_scale``, ``invalid_value``) apply when ``data``
    is an ``rgb/`` + ``depth/`` folder, the one format that stores depth at a
    scale; other formats know their own units.
    """
    if data == SYNTHETIC:
        if num_images is None:
            raise DataFormatError("the synthetic validation scenes need a number of images")
        return open_dataset(SYNTHETIC, "train", num_images=num_images, size=size, seed=SYNTHETIC_VALIDATION_SEED,
                            cache=True)
    options = dict(depth_options or {}) if is_rgbd_folder(Path(data)) else {}
    dataset = open_dataset(data, split=split, **options)
    skip = set(exclude)
    if not skip and (num_images is None or num_images >= len(dataset)):
        return dataset
    return _spread(dataset, num_images, skip)


def _spread(dataset: Dataset, n: int | None, exclude: set[int]) -> Dataset:
    """``n`` samples (all when ``None``) evenly spaced over ``dataset``'s indices outside ``exclude``, in order."""

    keep = [i for i in range(len(dataset)) if i not in exclude]
    if n is not None and n < len(keep):
        # distinct, because len(keep) / n > 1; in index order, so a probe's first
        # num_train and next num_val come from different stretches of a sorted file
        keep = [keep[k * len(keep) // n] for k in range(n)]
    return LabeledSubset(dataset, keep)
