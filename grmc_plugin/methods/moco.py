"""``moco``: MoCo v2, RGB query and RGB key (He et al. 2020; Chen et al. 2020).

Query and key are two lightly ``MoCoV2Transform`` views of the RGB image;
head, queue, loss and optimizer are GRMC's (:class:`~grmc_plugin.methods.moco_base.MoCoBase`),
so the key input is the only difference from ``grmc``.

Our choice where the papers leave it open: lightly's ``MoCoV2Transform`` gets
the (H, W) tuple (its crop is a torchvision ``RandomResizedCrop``, which takes
one) and, by default (``keep_aspect=True``), that crop is swapped for one
whose aspect-ratio range is centred on W/H, like GRMC's crop, so a 480x640
view is not squashed.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Callable, ClassVar, Mapping, Sequence

import numpy as np
import torch
from lightly.transforms import MoCoV2Transform
from torchvision.transforms import v2 as T

from grmc_plugin.checks import check_range
from grmc_plugin.declared import Bound, HueFraction, NonNegative, Probability
from grmc_plugin.errors import ConfigError
from grmc_plugin.methods.moco_base import MoCoBase
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    GradientFieldCollate,
    size2,
    target_ratio,
    to_pil_rgb,
)

__all__ = ["MoCoV2", "MoCoV2PairTransform", "ViewPairCollate"]


def crops_following_aspect(transform: Any, size: tuple[int, int]) -> int:
    """Replace the RandomResizedCrop of every view of a lightly multi-view transform; returns how many."""
    ratio = target_ratio(size)
    seen: set[int] = set()
    replaced = 0
    for view in getattr(transform, "transforms", ()):
        steps = getattr(getattr(view, "transform", None), "transforms", None)
        if steps is None or id(steps) in seen:  # lightly reuses one view object for both views
            continue
        seen.add(id(steps))
        for i, step in enumerate(steps):
            if isinstance(step, T.RandomResizedCrop) or type(step).__name__ == "RandomResizedCrop":
                # v2's crop precomputes log(ratio) in __init__, so build a new one
                # rather than editing .ratio.
                steps[i] = type(step)(
                    step.size, scale=step.scale, ratio=ratio, interpolation=step.interpolation, antialias=True
                )
                replaced += 1
    return replaced


class MoCoV2PairTransform:
    """Image -> ``(query, key)``: two independent lightly ``MoCoV2Transform`` views.

    lightly types ``input_size`` as an int, but it only forwards it to
    torchvision's ``RandomResizedCrop``, which accepts ``(H, W)``; we pass the
    tuple. With ``keep_aspect`` the crop's aspect range follows W/H (as in
    GRMC's crop) instead of lightly's fixed (3/4, 4/3) around a square.
    Every other value is lightly's (defaults = ``MoCoV2Transform``'s).

    Example::

        >>> import numpy as np
        >>> t = MoCoV2PairTransform(input_size=(32, 48))
        >>> q, k = t(np.random.randint(0, 255, (60, 80, 3), np.uint8))
        >>> tuple(q.shape), tuple(k.shape)
        ((3, 32, 48), (3, 32, 48))
    """

    def __init__(
        self,
        input_size: int | Sequence[int] = (480, 640),
        min_scale: float = 0.2,
        cj_prob: float = 0.8,
        cj_strength: float = 1.0,
        cj_bright: float = 0.4,
        cj_contrast: float = 0.4,
        cj_sat: float = 0.4,
        cj_hue: float = 0.1,
        random_gray_scale: float = 0.2,
        gaussian_blur: float = 0.5,
        sigmas: Sequence[float] = (0.1, 2.0),
        hflip_prob: float = 0.5,
        keep_aspect: bool = True,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
    ) -> None:

        self.input_size = size2(input_size)
        self.transform = MoCoV2Transform(
            input_size=self.input_size,  # type: ignore[arg-type]  # a tuple works, see the docstring
            cj_prob=cj_prob,
            cj_strength=cj_strength,
            cj_bright=cj_bright,
            cj_contrast=cj_contrast,
            cj_sat=cj_sat,
            cj_hue=cj_hue,
            min_scale=min_scale,
            random_gray_scale=random_gray_scale,
            gaussian_blur=gaussian_blur,
            sigmas=tuple(sigmas),
            hf_prob=hflip_prob,
            normalize={"mean": list(mean), "std": list(std)},
        )
        if keep_aspect and crops_following_aspect(self.transform, self.input_size) == 0:
            raise RuntimeError(
                "lightly's MoCoV2Transform no longer exposes its RandomResizedCrop, so keep_aspect cannot be "
                "applied; set keep_aspect=False (lightly's square-centred aspect range) or pin lightly==1.6"
            )

    def __call__(self, image: Any) -> tuple[torch.Tensor, torch.Tensor]:
        # lightly's blur (and rotation) draw from numpy's global RNG; seeding it
        # from torch's makes the views a function of torch's RNG alone, like
        # every other augmentation here (seeded per item by the loader).
        state = np.random.get_state()
        np.random.seed(int(torch.randint(0, 2**32 - 1, ())))
        try:
            views = self.transform(to_pil_rgb(image))
        finally:
            np.random.set_state(state)
        return views[0], views[1]


class ViewPairCollate(GradientFieldCollate):
    """Items -> ``(query, key)`` batches for any pair transform.

    Only the transform differs from :class:`GradientFieldCollate`, whose item
    handling (PIL / arrays / ``(image, label, ...)`` / ``{"rgb": ...}`` /
    ready-made pairs; ``None`` dropped) is reused as is.
    """

    def __init__(self, transform: Callable[[Any], tuple[torch.Tensor, torch.Tensor]]) -> None:
        super().__init__(transform=transform)  # type: ignore[arg-type]


@register_method("moco")
class MoCoV2(MoCoBase):
    """MoCo v2 (He et al. 2020; Chen et al. 2020): two colour/crop views of the same RGB image.

    Encoder, projection head, queue, temperature, key momentum, shuffle-BN and
    optimizer come from :class:`MoCoBase` with GRMC's defaults, so the key
    input is the only difference from ``grmc``.

    Args (besides :class:`MoCoBase`'s), lightly's ``MoCoV2Transform`` names and defaults:
        min_scale: smallest crop area fraction (0.2).
        cj_prob, cj_strength, cj_bright, cj_contrast, cj_sat, cj_hue: colour jitter
            (p 0.8; 0.4, 0.4, 0.4, 0.1).
        random_gray_scale: grayscale probability (0.2).
        gaussian_blur, sigmas: blur probability (0.5) and sigma range (0.1, 2).
        hflip_prob: horizontal flip probability (0.5).
        keep_aspect: crop aspect range centred on W/H (True) or lightly's (False).

    Example::

        >>> import torch
        >>> model = MoCoV2(arch="resnet18", input_size=(32, 32), batch_size=2, queue_size=8)
        >>> query, key = model.collate_fn()([torch.rand(40, 40, 3).numpy()] * 2)
        >>> bool(torch.isfinite(model.training_step((query, key), 0)))
        True
    """

    #: the (query, key) views; a subclass with other views of the same arguments sets its own
    pair_transform_class: ClassVar[type] = MoCoV2PairTransform

    @classmethod
    def check_arguments(cls, args: Mapping[str, Any]) -> None:
        """Every declared rule (the base's), then the ones that tie augmentation values together."""
        super().check_arguments(args)
        if args["cj_strength"] * args["cj_hue"] > 0.5:
            raise ConfigError(f"cj_strength x cj_hue must be <= 0.5 (the hue jitter, a fraction of the hue circle), "
                              f"got {args['cj_strength']} x {args['cj_hue']}")
        check_range("sigmas", args["sigmas"], 0.0, math.inf, positive=True)

    def __init__(
        self,
        min_scale: Annotated[float, Bound(gt=0, le=1)] = 0.2,  # a fraction of the image area
        cj_prob: Probability = 0.8,
        cj_strength: NonNegative = 1.0,
        cj_bright: NonNegative = 0.4,
        cj_contrast: NonNegative = 0.4,
        cj_sat: NonNegative = 0.4,
        cj_hue: HueFraction = 0.1,
        random_gray_scale: Probability = 0.2,
        gaussian_blur: Probability = 0.5,
        sigmas: Sequence[float] = (0.1, 2.0),
        hflip_prob: Probability = 0.5,
        keep_aspect: bool = True,
        **moco: Any,
    ) -> None:
        super().__init__(**moco)  # checks every argument first (check_arguments)
        try:
            self.pair_transform = self.pair_transform_class(
                self.input_size,
                min_scale=min_scale,
                cj_prob=cj_prob,
                cj_strength=cj_strength,
                cj_bright=cj_bright,
                cj_contrast=cj_contrast,
                cj_sat=cj_sat,
                cj_hue=cj_hue,
                random_gray_scale=random_gray_scale,
                gaussian_blur=gaussian_blur,
                sigmas=sigmas,
                hflip_prob=hflip_prob,
                keep_aspect=keep_aspect,
                mean=self.input_mean,
                std=self.input_std,
            )
        except (ValueError, TypeError) as exc:  # torchvision rejects e.g. a negative jitter
            raise ConfigError(f"{self.method_name} augmentation: {exc}") from None

    def collate_fn(self) -> ViewPairCollate:
        return ViewPairCollate(self.pair_transform)
