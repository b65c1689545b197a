"""The one way to open a dataset: :func:`open_dataset`.

Pretraining, fine-tuning, evaluation, the probe and the experiments all open
their data here, so a path means the same dataset everywhere:

* ``labeled=True`` (fine-tuning, evaluation): a depth file or folder, its
  format detected from the content and looked up in
  :data:`~grmc_plugin.data.depth_datasets.DEPTH_FORMATS`;
* ``labeled=False`` (pretraining): an image folder, or any of those depth
  formats read RGB only (depth is never decoded);
* ``"synthetic"`` (or ``None``): the embedded synthetic scenes
  (:class:`~grmc_plugin.data.synthetic.SyntheticRGBD`), labeled or the
  ``unlabeled`` pretraining split.

:func:`~grmc_plugin.data.depth_datasets.open_validation_set` builds on it to
pick a held-out validation subset.

Example::

    >>> from grmc_plugin.data import open_dataset
    >>> ds = open_dataset("synthetic", "test", num_images=2, size=(24, 32))
    >>> len(ds), sorted(ds[0])
    (2, ['depth', 'mask', 'name', 'rgb'])
    >>> sorted(open_dataset("synthetic", labeled=False, num_images=2, size=(24, 32))[0])
    ['name', 'rgb']
    >>> open_dataset("synthetic", "test", depth_scale=256)
    Traceback (most recent call last):
    ...
    grmc_plugin.errors.ConfigError: option(s) ['depth_scale'] need a data path; the synthetic scenes are in metres
"""

from __future__ import annotations

import inspect
import os
import warnings
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from grmc_plugin.data.folder import ImageFolder
from grmc_plugin.data.make3d import is_make3d_root
from grmc_plugin.data.rgbd_folder import is_rgbd_folder
from grmc_plugin.data.synthetic import SyntheticRGBD
from grmc_plugin.errors import ConfigError, DataFormatError

__all__ = ["open_dataset", "FOLDER_OPTIONS", "SYNTHETIC"]

#: The name of the embedded synthetic scenes wherever a data path is asked for.
SYNTHETIC = "synthetic"

#: Options only an image folder takes (:class:`~grmc_plugin.data.folder.ImageFolder`);
#: an unlabeled depth file ignores them (its images are checked when it is opened).
FOLDER_OPTIONS = ("on_bad_image", "bad_file_log")


def open_dataset(
    source: str | os.PathLike | None,
    split: str = "train",
    labeled: bool = True,
    *,
    format: str | None = None,  # noqa: A002 - mirrors the CLI flag
    **kwargs: Any,
) -> Dataset:
    """Open ``path`` as a dataset of sample dicts (``rgb`` uint8 HxWx3, ``name``; labeled: ``depth``, ``mask``).

    Args:
        source: a depth file or folder (NYU ``nyu_data.zip`` / ``nyu_test.zip`` /
            labeled ``.mat``, a Make3D folder, an ``rgb/`` + ``depth/`` folder,
            a registered format), an image folder (``labeled=False`` only), or
            ``"synthetic"`` / ``None`` for the embedded synthetic scenes.
        split: ``"train"`` / ``"test"`` (``"all"`` for the labeled .mat). For
            ``labeled=False``, ``nyu_test.zip`` is read as ``"test"`` (with a
            warning: those are the evaluation images) and the synthetic scenes'
            ``"train"`` is their ``"unlabeled"`` split.
        labeled: ``True`` for depth-labeled samples, ``False`` for RGB-only
            pretraining samples.
        format: a registered depth format name, skipping detection.
        **kwargs: passed on: to the depth format's class (``splits=``,
            ``max_depth=``, ``load_depth=``), to ``ImageFolder``
            (``on_bad_image=``, ``bad_file_log=``) or to ``SyntheticRGBD``
            (``num_images=``, ``size=``, ``seed=``, ``cache=``, ...). The synthetic
            scenes ignore the image-folder options and refuse depth-encoding
            ones (``depth_scale=``).
    """
    if source is None or (isinstance(source, str) and source == SYNTHETIC):
        return _synthetic(split, labeled, kwargs)
    # imported here: depth_datasets imports this module (a cycle at the top)
    from grmc_plugin.data.depth_datasets import open_format

    if labeled:
        return open_format(source, split, kwargs.pop("load_depth", True), format=format, **kwargs)
    return _unlabeled(Path(source), split, format, kwargs)


def _synthetic(split: str, labeled: bool, kwargs: dict[str, Any]) -> Dataset:
    kwargs = {k: v for k, v in kwargs.items() if k not in FOLDER_OPTIONS}
    unknown = sorted(set(kwargs) - set(inspect.signature(SyntheticRGBD).parameters))
    if unknown:
        raise ConfigError(f"option(s) {unknown} need a data path; the synthetic scenes are in metres")
    if "size" in kwargs:
        kwargs["size"] = tuple(kwargs["size"])
    if not labeled:
        split = "unlabeled" if split == "train" else split
        kwargs.setdefault("load_depth", False)
    return SyntheticRGBD(split=split, **kwargs)


def _unlabeled(p: Path, split: str, format: str | None, kwargs: dict[str, Any]) -> Dataset:  # noqa: A002
    # imported here: depth_datasets imports this module (a cycle at the top)
    from grmc_plugin.data.depth_datasets import detect_depth_format, open_format

    # an rgb/ + depth/ folder is read RGB only: a recursive image folder would take the depth PNGs for photos
    if format is None and p.is_dir() and not is_make3d_root(p) and not is_rgbd_folder(p):
        return ImageFolder(p, **kwargs)
    if not p.exists():
        raise DataFormatError(f"{p}: no such file or directory (expected an image folder or an NYU Depth v2 file)")
    name = format if format is not None else detect_depth_format(p)
    if name == "nyu_test_zip":
        # Accepted (the spec allows any NYU file's RGB images), but pretraining on the
        # evaluation images makes later test numbers optimistic: say so.
        warnings.warn(f"{p} holds the 654 NYU *test* images; do not evaluate on them after pretraining on them")
        split = "test"
    options = {k: v for k, v in kwargs.items() if k not in FOLDER_OPTIONS}
    return open_format(p, split, False, format=name, **options)
