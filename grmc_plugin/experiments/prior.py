"""The image-blind baseline: the mean depth map of the labeled images, scored like a network.

With few labels a depth network can score well by learning the scenes'
average layout (floor near at the bottom, far wall in the middle) without
reading the image. :class:`LabelMeanPrior` is that layout and nothing else:
the per-pixel geometric mean of the labeled depth maps (log space, where d1's
ratio threshold is symmetric). It sees the same labels as the fine-tuning runs
of a seed and never the image, so a network is only *using* the image where it
beats this row; a comparison of two inits that both sit at it says nothing
about their representations.

Example::

    >>> from grmc_plugin.data.synthetic import SyntheticRGBD
    >>> from grmc_plugin.experiments.prior import LabelMeanPrior
    >>> train = SyntheticRGBD(num_images=4, size=(24, 32), split="train", seed=3)
    >>> prior = LabelMeanPrior.fit(train, [0, 2])
    >>> import torch
    >>> tuple(prior.predict(torch.zeros(2, 3, 12, 16)).shape)
    (2, 1, 12, 16)
"""

from __future__ import annotations

from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from grmc_plugin.data.labels import dataset_names, select_labeled_subset
from grmc_plugin.data.transforms_depth import sample_to_tensors
from grmc_plugin.errors import DataFormatError

__all__ = ["LabelMeanPrior", "label_mean_priors"]

#: depths at or below this are not ground truth (the NYU protocol's lower bound)
_MIN_DEPTH = 1e-3


class LabelMeanPrior:
    """An image-blind depth "model": the same depth map for every image (``predict`` as a ``DepthNet``'s)."""

    def __init__(self, depth: np.ndarray) -> None:
        depth = np.asarray(depth, dtype=np.float32)
        if depth.ndim != 2 or not np.isfinite(depth).all() or depth.min() <= 0:
            raise DataFormatError(f"a depth prior is a positive H x W map, got shape {depth.shape}")
        self.depth = torch.from_numpy(depth)

    @classmethod
    def fit(cls, dataset: Any, indices: Sequence[int]) -> "LabelMeanPrior":
        """The per-pixel geometric mean of the valid depths of ``dataset[i]`` for ``i`` in ``indices``.

        A pixel that no labeled image covers gets the median of all their valid depths.
        """

        maps, masks = [], []
        for i in indices:
            t = sample_to_tensors(dataset[i], evaluation=True, index=i)
            depth, mask = t["depth"][0].numpy(), t["mask"][0].numpy().astype(bool)
            if maps and depth.shape != maps[0].shape:
                raise DataFormatError(f"labeled sample {t['name']!r}: depth {depth.shape} differs from the first "
                                      f"labeled sample's {maps[0].shape}; the label-mean prior needs one size")
            maps.append(depth)
            masks.append(mask & np.isfinite(depth) & (depth > _MIN_DEPTH))
        if not maps:
            raise DataFormatError("the label-mean prior needs at least one labeled sample")
        depth, valid = np.stack(maps), np.stack(masks)
        if not valid.any():
            raise DataFormatError("the labeled samples have no valid depth (every pixel masked or <= 1 mm)")
        logs = np.where(valid, np.log(np.where(valid, depth, 1.0)), 0.0)
        count = valid.sum(0)
        mean = np.exp(logs.sum(0) / np.maximum(count, 1))
        return cls(np.where(count > 0, mean, np.median(depth[valid])))

    def predict(self, images: torch.Tensor, flip_tta: bool = True) -> torch.Tensor:
        """The prior at the images' size, ``B x 1 x H x W`` (``flip_tta`` is accepted and has nothing to flip)."""
        out = self.depth[None, None].to(images.device)
        if tuple(out.shape[-2:]) != tuple(images.shape[-2:]):
            out = F.interpolate(out, size=images.shape[-2:], mode="bilinear", align_corners=False)
        return out.expand(images.shape[0], 1, *out.shape[-2:])


def label_mean_priors(train_set: Any, counts: Sequence[int], seeds: Sequence[int],
                      score: Callable[[LabelMeanPrior], dict[str, Any]]) -> Iterator[tuple[int, int, dict[str, Any]]]:
    """``(labels, seed, score(prior))`` for every label count and seed: the prior of that seed's labeled subset.

    The subset is chosen exactly as the fine-tuning runs choose theirs (by sample name, with the
    seed), so each prior sees the labels of the runs it is compared with.
    """

    names = dataset_names(train_set)
    for n in counts:
        for seed in seeds:
            yield n, seed, score(LabelMeanPrior.fit(train_set, select_labeled_subset(names, num_labels=n, seed=seed)))
