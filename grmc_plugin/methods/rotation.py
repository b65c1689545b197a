"""``rotation``: RotNet (Gidaris et al. 2018), predict which of 0/90/180/270 degrees was applied.

Our choice where the paper leaves it open: training uses a square crop of
side ``min(H, W)``: rotating a non-square crop by 90 degrees changes its
shape, and a square keeps all four copies in one batch (Gidaris et al. found
feeding all four together best).

Example::

    >>> import torch
    >>> from grmc_plugin.methods.rotation import RotNet
    >>> model = RotNet(arch="resnet18", input_size=(32, 48), batch_size=2)
    >>> images, labels = model.collate_fn()([torch.rand(40, 50, 3).numpy()] * 2)
    >>> tuple(images.shape), labels.tolist()   # 4 rotations of a 32x32 crop per image
    ((8, 3, 32, 32), [0, 1, 2, 3, 0, 1, 2, 3])
    >>> bool(torch.isfinite(model.training_step((images, labels), 0)))
    True
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torchvision.transforms import v2 as T
from torchvision.transforms.v2 import functional as TF

from grmc_plugin.methods.classifier import ClassifierPretext, classifier_head
from grmc_plugin.checks import check_range
from grmc_plugin.declared import NonNegativeInt, Probability, check_values, declarations
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    first_image,
    to_normalized_tensor,
    to_pil_rgb,
)

__all__ = ["RotNet", "RotationTransform", "RotationCollate"]


class RotationTransform:
    """Image -> ``(4, 3, S, S)``: one square crop rotated by 0, 90, 180 and 270 degrees.

    Rotations are ``torch.rot90`` of the normalized crop (counter-clockwise as
    displayed), so the four copies are exact rotations of each other; copy
    ``k`` has label ``k``.
    """

    def __init__(
        self,
        side: int,
        scale: Sequence[float] = (0.5, 1.0),
        hflip_prob: Probability = 0.5,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
    ) -> None:
        check_values({"hflip_prob": hflip_prob}, declarations(RotationTransform))
        self.side = int(side)
        self.scale = check_range("crop_scale", scale, 0.0, 1.0, positive=True)
        self.hflip_prob = float(hflip_prob)
        self.mean, self.std = tuple(mean), tuple(std)
        self._crop = T.RandomResizedCrop((self.side, self.side), scale=self.scale, ratio=(3 / 4, 4 / 3), antialias=True)

    def crop(self, image: Any) -> torch.Tensor:
        pil = self._crop(to_pil_rgb(image))
        if torch.rand(()) < self.hflip_prob:
            pil = TF.horizontal_flip(pil)
        return to_normalized_tensor(pil, self.mean, self.std)

    def __call__(self, image: Any) -> torch.Tensor:
        x = self.crop(image)
        return torch.stack([torch.rot90(x, k, dims=(1, 2)) for k in range(4)])


class RotationCollate:
    """Items -> ``(images (4B, 3, S, S), labels (4B,))``, the 4 rotations of an image adjacent."""

    def __init__(self, transform: RotationTransform) -> None:
        self.transform = transform

    def __call__(self, batch: Sequence[Any]) -> tuple[torch.Tensor, torch.Tensor]:
        stacks = [self.transform(first_image(item)) for item in batch if item is not None]
        if not stacks:
            raise ValueError("RotationCollate: every item of this batch was unreadable (None)")
        labels = torch.arange(4).repeat(len(stacks))
        return torch.cat(stacks), labels


@register_method("rotation")
class RotNet(ClassifierPretext):
    """Rotation prediction (Gidaris et al. 2018): which of 0/90/180/270 degrees was applied.

    Every image contributes all four rotations of one square crop of side
    ``min(input_size)`` to the same batch, so a step sees ``4 x batch_size``
    crops. The head is linear on the pooled features (``head_hidden_dim=0``)
    or a small MLP. Loss: cross-entropy; logs ``train/loss`` and ``train/acc``.

    Args (besides :class:`PretrainMethod`'s):
        head_hidden_dim: 0 for a linear head, else Linear-BN-ReLU-Linear of that width.
        crop_scale: RandomResizedCrop area range (GRMC's (0.5, 1.0)).
        hflip_prob: horizontal flip before rotating (0.5).
    """

    def __init__(
        self,
        head_hidden_dim: NonNegativeInt = 0,
        crop_scale: Sequence[float] = (0.5, 1.0),
        hflip_prob: Probability = 0.5,
        **base: Any,
    ) -> None:
        super().__init__(**base)
        self.crop_side = min(self.input_size)
        self.rotation_transform = RotationTransform(self.crop_side, scale=crop_scale, hflip_prob=hflip_prob,
                                                    mean=self.input_mean, std=self.input_std)
        self.head = classifier_head(self.feature_dim, 4, head_hidden_dim)

    def collate_fn(self) -> RotationCollate:
        return RotationCollate(self.rotation_transform)

    def export_metadata(self) -> dict[str, Any]:
        meta = super().export_metadata()
        meta["train_crop"] = [self.crop_side, self.crop_side]
        return meta
