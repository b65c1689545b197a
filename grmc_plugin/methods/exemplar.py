"""``exemplar``: Exemplar-CNN (Dosovitskiy et al. 2014), every seed image is its own class.

Each step classifies heavy augmentations of the seed images to their seed.
Our choices where the paper leaves them open: the augmentations are drawn on
the fly instead of storing a fixed set per seed, whole images are the seeds,
and the PCA contrast step is omitted.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Mapping, Sequence

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset
from torchvision.transforms import v2 as T
from torchvision.transforms.v2 import functional as TF

from grmc_plugin.errors import CheckpointError, ConfigError
from grmc_plugin.methods.classifier import ClassifierPretext, classifier_head
from grmc_plugin.checks import check_range
from grmc_plugin.declared import Bound, HueFraction, NonNegativeInt, Probability, check_values, declarations
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    first_image,
    size2,
    target_ratio,
    to_normalized_tensor,
    to_pil_rgb,
)

#: a rotation angle's magnitude (the transform rotates by up to +-this)
Degrees = Annotated[float, Bound(ge=0, le=180)]

__all__ = ["ExemplarCNN", "ExemplarTransform", "ExemplarCollate", "ExemplarSubset", "hsv_jitter"]


def hsv_jitter(
    image: Image.Image,
    power: Sequence[float] = (0.25, 4.0),
    scale: Sequence[float] = (0.7, 1.4),
    shift: Sequence[float] = (-0.1, 0.1),
    hue_shift: float = 0.1,
) -> Image.Image:
    """Dosovitskiy et al.'s colour augmentation in HSV space, one draw per image.

    Saturation and value (in [0, 1]) are each raised to a power drawn
    log-uniformly from ``power`` (so 1 is the median), multiplied by a factor
    from ``scale`` and shifted by one from ``shift``; hue is shifted
    (cyclically) by a value in ``[-hue_shift, hue_shift]``. Draws use torch's
    RNG, so DataLoader workers seeded by Lightning are reproducible.
    """
    u = torch.rand(7).tolist()
    hsv = np.asarray(image.convert("HSV"), dtype=np.float32) / 255.0
    hsv[..., 0] = np.mod(hsv[..., 0] + (2 * u[0] - 1) * hue_shift, 1.0)
    log_lo, log_hi = math.log(power[0]), math.log(power[1])
    for c, (a, b, d) in zip((1, 2), ((u[1], u[2], u[3]), (u[4], u[5], u[6]))):
        p = math.exp(log_lo + a * (log_hi - log_lo))
        m = scale[0] + b * (scale[1] - scale[0])
        s = shift[0] + d * (shift[1] - shift[0])
        hsv[..., c] = np.clip(np.power(hsv[..., c], p) * m + s, 0.0, 1.0)
    out = np.clip(np.rint(hsv * 255.0), 0, 255).astype(np.uint8)
    return Image.frombytes("HSV", image.size, np.ascontiguousarray(out).tobytes()).convert("RGB")


class ExemplarTransform:
    """Heavy augmentation of a seed image: rotation, scaled crop (translation), flip, HSV jitter.

    Rotation by an angle in ``[-rotation_degrees, rotation_degrees]`` is
    applied to the whole image first, so most crops avoid the empty corners.
    """

    def __init__(
        self,
        input_size: int | Sequence[int],
        scale: Sequence[float] = (0.3, 1.0),
        rotation_degrees: float = 20.0,
        hflip_prob: float = 0.5,
        hsv_power: Sequence[float] = (0.25, 4.0),
        hsv_scale: Sequence[float] = (0.7, 1.4),
        hsv_shift: Sequence[float] = (-0.1, 0.1),
        hue_shift: float = 0.1,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
    ) -> None:
        # the method declares these (one declaration, which its argument check reads too)
        check_values(dict(rotation_degrees=rotation_degrees, hflip_prob=hflip_prob, hue_shift=hue_shift),
                     declarations(ExemplarCNN))
        self.input_size = size2(input_size)
        self.scale = check_range("crop_scale", scale, 0.0, 1.0, positive=True)
        self.rotation_degrees = float(rotation_degrees)
        self.hflip_prob = float(hflip_prob)
        self.hsv_power = check_range("hsv_power", hsv_power, 0.0, math.inf, positive=True)
        self.hsv_scale = check_range("hsv_scale", hsv_scale, 0.0, math.inf)
        self.hsv_shift = check_range("hsv_shift", hsv_shift, -1.0, 1.0)
        self.hue_shift = float(hue_shift)
        self.mean, self.std = tuple(mean), tuple(std)
        ratio = target_ratio(self.input_size)
        self._crop = T.RandomResizedCrop(self.input_size, scale=self.scale, ratio=ratio, antialias=True)

    def __call__(self, image: Any) -> torch.Tensor:
        pil = to_pil_rgb(image)
        if self.rotation_degrees > 0:
            angle = float((2 * torch.rand(()) - 1) * self.rotation_degrees)
            pil = TF.rotate(pil, angle, interpolation=T.InterpolationMode.BILINEAR)
        pil = self._crop(pil)
        if torch.rand(()) < self.hflip_prob:
            pil = TF.horizontal_flip(pil)
        pil = hsv_jitter(pil, self.hsv_power, self.hsv_scale, self.hsv_shift, self.hue_shift)
        return to_normalized_tensor(pil, self.mean, self.std)


class ExemplarSubset(Dataset):
    """The seeded subset of seed images; item ``i`` is ``{"rgb": image, "exemplar": i}``.

    The class of a seed is its position in ``indices`` (sorted source
    indices), fixed for the whole run; an unreadable source item stays ``None``
    (the collate drops it). ``describe()`` and ``bad_files`` pass through.
    """

    def __init__(self, dataset: Any, num_exemplars: int, seed: int = 0) -> None:
        n = len(dataset)
        if num_exemplars > n:
            raise ConfigError(
                f"model.num_exemplars ({num_exemplars}) is larger than the dataset, which has N={n} images: "
                f"set model.num_exemplars <= {n}"
            )
        generator = torch.Generator().manual_seed(int(seed))
        self.dataset = dataset
        self.seed = int(seed)
        self.indices: list[int] = sorted(torch.randperm(n, generator=generator)[:num_exemplars].tolist())

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Any] | None:
        item = self.dataset[self.indices[i]]
        if item is None:
            return None
        return {"rgb": first_image(item), "exemplar": int(i)}

    @property
    def bad_files(self) -> list[Any]:
        return list(getattr(self.dataset, "bad_files", []) or [])

    def describe(self) -> str:
        describe = getattr(self.dataset, "describe", None)
        base = describe() if callable(describe) else repr(self.dataset)
        return f"{base} (exemplar subset: {len(self)} of {len(self.dataset)} images, seed {self.seed})"


class ExemplarCollate:
    """``ExemplarSubset`` items -> ``(images (B, 3, H, W), surrogate classes (B,))``."""

    def __init__(self, transform: ExemplarTransform) -> None:
        self.transform = transform

    def __call__(self, batch: Sequence[Any]) -> tuple[torch.Tensor, torch.Tensor]:
        images, labels = [], []
        for item in batch:
            if item is None:
                continue
            if not isinstance(item, dict) or "exemplar" not in item:
                raise ValueError(
                    "ExemplarCollate: items must carry their surrogate class ({'rgb': ..., 'exemplar': i}); "
                    "wrap the dataset with ExemplarCNN.prepare_dataset(dataset, seed) first"
                )
            images.append(self.transform(item["rgb"]))
            labels.append(int(item["exemplar"]))
        if not images:
            raise ValueError("ExemplarCollate: every item of this batch was unreadable (None)")
        return torch.stack(images), torch.tensor(labels, dtype=torch.long)


@register_method("exemplar")
class ExemplarCNN(ClassifierPretext):
    """Exemplar-CNN (Dosovitskiy et al. 2014/2016): every seed image is its own surrogate class.

    :meth:`prepare_dataset` draws ``num_exemplars`` seed images with the run's
    seed; each step classifies freshly augmented copies of them (rotation,
    scaled and translated crop, flip, HSV colour jitter) to their seed with a
    linear head. The head size is fixed by ``num_exemplars`` at construction,
    so checkpoints load; the chosen source indices are a buffer
    (``exemplar_indices``) and resuming on another subset is an error.

    Args (besides :class:`PretrainMethod`'s):
        num_exemplars: surrogate classes, must be <= the number of images.
            Default 8000, our choice: thousands of classes, as Dosovitskiy et
            al. used (the count is a hyperparameter they studied), and a head
            of 8000 x C weights that fits any backbone.
        head_hidden_dim: 0 for a linear head, else a Linear-BN-ReLU-Linear MLP.
        crop_scale: crop area range (0.3, 1.0); the aspect range follows W/H.
        rotation_degrees: max absolute rotation (20, as in the paper).
        hflip_prob: horizontal flip probability (0.5).
        hsv_power, hsv_scale, hsv_shift, hue_shift: the paper's HSV ranges
            ((1/4, 4), (0.7, 1.4), (-0.1, 0.1), 0.1), see :func:`hsv_jitter`.
    """

    #: The default ``num_exemplars``; a smaller unlabeled set gets one class per image.
    DEFAULT_NUM_EXEMPLARS = 8000

    @classmethod
    def dataset_arguments(cls, num_images: int) -> dict[str, Any]:
        """``num_exemplars``: the default, or every image of a smaller set.

            >>> ExemplarCNN.dataset_arguments(16), ExemplarCNN.dataset_arguments(10**6)
            ({'num_exemplars': 16}, {'num_exemplars': 8000})
        """
        return {"num_exemplars": int(min(cls.DEFAULT_NUM_EXEMPLARS, num_images))}

    @classmethod
    def images_per_epoch(cls, num_images: int, model: Mapping[str, Any]) -> int:
        """An epoch is one pass over the seed images.

            >>> ExemplarCNN.images_per_epoch(50688, {}), ExemplarCNN.images_per_epoch(100, {"num_exemplars": 40})
            (8000, 40)
        """
        return int(min(int(model.get("num_exemplars", cls.DEFAULT_NUM_EXEMPLARS)), num_images))

    def __init__(
        self,
        num_exemplars: Annotated[int, Bound(ge=2)] = DEFAULT_NUM_EXEMPLARS,
        head_hidden_dim: NonNegativeInt = 0,
        crop_scale: Sequence[float] = (0.3, 1.0),
        rotation_degrees: Degrees = 20.0,
        hflip_prob: Probability = 0.5,
        hsv_power: Sequence[float] = (0.25, 4.0),
        hsv_scale: Sequence[float] = (0.7, 1.4),
        hsv_shift: Sequence[float] = (-0.1, 0.1),
        hue_shift: HueFraction = 0.1,
        **base: Any,
    ) -> None:
        super().__init__(**base)  # checks every declared argument first
        self.exemplar_transform = ExemplarTransform(
            self.input_size,
            scale=crop_scale,
            rotation_degrees=rotation_degrees,
            hflip_prob=hflip_prob,
            hsv_power=hsv_power,
            hsv_scale=hsv_scale,
            hsv_shift=hsv_shift,
            hue_shift=hue_shift,
            mean=self.input_mean,
            std=self.input_std,
        )
        self.head = classifier_head(self.feature_dim, num_exemplars, head_hidden_dim)
        # -1 until prepare_dataset chose the subset.
        self.register_buffer("exemplar_indices", torch.full((num_exemplars,), -1, dtype=torch.long))

    def prepare_dataset(self, dataset: Any, seed: int = 0) -> ExemplarSubset:
        subset = ExemplarSubset(dataset, self.hparams.num_exemplars, seed=seed)
        self.exemplar_indices.copy_(torch.tensor(subset.indices, dtype=torch.long))
        return subset

    def collate_fn(self) -> ExemplarCollate:
        return ExemplarCollate(self.exemplar_transform)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_load_checkpoint(checkpoint)
        saved = (checkpoint.get("state_dict") or {}).get("exemplar_indices")
        current = self.exemplar_indices
        if saved is None or bool((current < 0).any()) or bool((saved < 0).any()):
            return
        if tuple(saved.shape) != tuple(current.shape) or not torch.equal(saved.cpu(), current.cpu()):
            raise CheckpointError(
                "checkpoint was trained on another exemplar subset (different data, trainer.seed or "
                "num_exemplars): its surrogate classes would no longer match their seed images"
            )
