"""Datasets in the project's sample format; :func:`open_dataset` opens any of them from a path.

Where things live: :mod:`~grmc_plugin.data.sources` (``open_dataset``),
:mod:`~grmc_plugin.data.depth_datasets` (the depth-format registry and
detection), :mod:`~grmc_plugin.data.nyu` and :mod:`~grmc_plugin.data.make3d`
(the readers), :mod:`~grmc_plugin.data.folder` (unlabeled image folders),
:mod:`~grmc_plugin.data.synthetic` (the embedded scenes),
:mod:`~grmc_plugin.data.crops` (the evaluation crops) and
:mod:`~grmc_plugin.data.transforms_depth` (augmentation and the conversion of
a sample to tensors).
"""

from grmc_plugin.data.sources import SYNTHETIC, open_dataset

__all__ = ["open_dataset", "SYNTHETIC"]
