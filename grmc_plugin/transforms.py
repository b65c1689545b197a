"""(RGB query, gradient-field key) pairs from one geometric augmentation.

The paper derives the key from the *same* augmented crop as the query, so
the only difference between the two views is the modality. One
``RandomResizedCrop(scale=(0.5, 1))`` and one horizontal flip are drawn per
image; the query is that crop as ImageNet-normalized RGB, the key is the
gradient field of that crop replicated to 3 channels (in [0, 1] by default;
``key_standardize=True`` maps it to zero mean / unit std per channel using
fixed statistics instead, which some backbones with BatchNorm prefer; off by
default because the paper keeps both inputs in [0, 1]).

Example::

    >>> import numpy as np
    >>> from grmc_plugin.transforms import GradientFieldCollate
    >>> collate = GradientFieldCollate(input_size=(64, 64))
    >>> images = [np.random.randint(0, 255, (80, 90, 3), np.uint8) for _ in range(4)]
    >>> query, key = collate(images)
    >>> tuple(query.shape), tuple(key.shape)
    ((4, 3, 64, 64), (4, 3, 64, 64))
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from PIL import Image
from torchvision.transforms import v2 as T
from torchvision.transforms.v2 import functional as TF

from grmc_plugin.checks import check_size
from grmc_plugin.gradient_field import DEFAULT_HIGH, DEFAULT_LOW, gradient_field, to_uint8

__all__ = [
    "IMAGENET_MEAN",
    "backbone_normalization",
    "IMAGENET_STD",
    "GradientFieldPairTransform",
    "GradientFieldCollate",
    "to_pil_rgb",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Mean/std of gradient fields over NYU-like indoor images are dominated by
# zeros; these constants only matter when key_standardize=True.
KEY_MEAN = 0.03
KEY_STD = 0.10


def size2(size: int | Sequence[int]) -> tuple[int, int]:
    return check_size(size, "input_size", allow_int=True)


# Helpers the baselines' augmentations share (moco, rotation, exemplar, random/imagenet).
def target_ratio(size: tuple[int, int]) -> tuple[float, float]:
    # Same convention as GradientFieldPairTransform: the crop's aspect range is
    # centred on the output's, so resizing does not systematically squash it.
    r = size[1] / size[0]
    return (r * 3 / 4, r * 4 / 3)


def backbone_normalization(model: Any) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The ``(mean, std)`` a timm model expects, from its ``pretrained_cfg`` (ImageNet's otherwise).

    Pretraining and fine-tuning both normalize with these, so an encoder sees
    identically scaled inputs in both (timm's ViTs and Inception use 0.5 / 0.5).

        >>> import timm
        >>> backbone_normalization(timm.create_model("vit_tiny_patch16_224", pretrained=False))
        ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
    """
    cfg = getattr(model, "pretrained_cfg", None) or getattr(model, "default_cfg", None) or {}
    get = cfg.get if isinstance(cfg, dict) else (lambda k, d=None: getattr(cfg, k, d))
    mean = get("mean", None) or IMAGENET_MEAN
    std = get("std", None) or IMAGENET_STD
    return tuple(float(m) for m in mean), tuple(float(s) for s in std)


def to_normalized_tensor(pil: Image.Image, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    rgb = TF.pil_to_tensor(pil).float().div_(255.0)
    return TF.normalize(rgb, list(mean), list(std))


def to_pil_rgb(image: Any) -> Image.Image:
    """Accept PIL images and uint8/uint16/float arrays (gray, RGB, RGBA) as RGB PIL images."""
    if isinstance(image, Image.Image):
        return image if image.mode == "RGB" else image.convert("RGB")
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
        if image.ndim == 3 and image.shape[0] in (1, 3, 4) and image.shape[-1] not in (1, 3, 4):
            image = np.transpose(image, (1, 2, 0))
    if isinstance(image, np.ndarray):
        arr = image[:, :, 0] if image.ndim == 3 and image.shape[2] == 1 else image
        if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (3, 4)):
            raise ValueError(f"expected an H x W, H x W x 3 or H x W x 4 image, got shape {image.shape}")
        arr = to_uint8(arr)
        if arr.ndim == 2:
            arr = np.stack([arr] * 3, axis=-1)
        return Image.fromarray(np.ascontiguousarray(arr[:, :, :3]), mode="RGB")
    raise ValueError(f"expected a PIL image or an image array, got {type(image).__name__}")


class GradientFieldPairTransform:
    """Image -> ``(query, key)`` tensors of the same random crop.

    Args:
        input_size: output (H, W); the paper uses (480, 640) on NYU.
        scale: RandomResizedCrop area range (paper: (0.5, 1.0)).
        hflip_prob: probability of a horizontal flip.
        low, high: Canny thresholds of the gradient field.
        mean, std: query normalization (ImageNet by default, like timm).
        key_standardize: map the [0, 1] key to (key - 0.03) / 0.10.
        color_jitter: optional ``(brightness, contrast, saturation, hue)`` for
            the query only, applied after the key was computed; off by default.
        key_field: ``"loader"`` computes the key here with OpenCV; ``"none"``
            returns the uint8 crop as key so the model can build the field on
            its own device (``GradMoCo(key_field="device")``).
        key_channels: 3 repeats the one-channel field for an RGB encoder; 1
            ships it as it is, a third of the bytes through the loader's
            shared memory and the host-to-device copy (GradMoCo's loader does,
            and repeats it on the device in ``prepare_key``).
    """

    def __init__(
        self,
        input_size: int | Sequence[int] = (480, 640),
        scale: Sequence[float] = (0.5, 1.0),
        hflip_prob: float = 0.5,
        low: float = DEFAULT_LOW,
        high: float = DEFAULT_HIGH,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        key_standardize: bool = False,
        color_jitter: Sequence[float] | None = None,
        key_field: str = "loader",
        key_channels: int = 3,
    ) -> None:
        self.input_size = size2(input_size)
        lo, hi = float(scale[0]), float(scale[1])
        if not 0 < lo <= hi <= 1:
            raise ValueError(f"scale must satisfy 0 < min <= max <= 1, got {tuple(scale)}")
        if not 0 <= hflip_prob <= 1:
            raise ValueError(f"hflip_prob must be in [0, 1], got {hflip_prob}")
        if key_field not in ("loader", "none"):
            raise ValueError(f"key_field must be 'loader' or 'none', got {key_field!r}")
        if key_channels not in (1, 3) or isinstance(key_channels, bool):
            raise ValueError(f"key_channels must be 1 or 3, got {key_channels!r}")
        self.key_channels = int(key_channels)
        self.scale = (lo, hi)
        self.hflip_prob = float(hflip_prob)
        self.low, self.high = low, high
        gradient_field(np.zeros((4, 4), np.uint8), low, high)  # validates the thresholds now
        self.mean, self.std = tuple(mean), tuple(std)
        self.key_standardize = bool(key_standardize)
        self.key_field = key_field
        # Aspect ratio follows the target so a 480x640 crop is not squashed.
        ratio = self.input_size[1] / self.input_size[0]
        self._crop = T.RandomResizedCrop(
            self.input_size, scale=self.scale, ratio=(ratio * 3 / 4, ratio * 4 / 3), antialias=True
        )
        self._jitter = T.ColorJitter(*color_jitter) if color_jitter else None

    def crop(self, image: Any) -> np.ndarray:
        """The shared geometric augmentation: uint8 H x W x 3 of the crop."""
        pil = to_pil_rgb(image)
        pil = self._crop(pil)
        if torch.rand(()) < self.hflip_prob:
            pil = TF.horizontal_flip(pil)
        return np.array(pil, dtype=np.uint8)  # a writable copy for torch.from_numpy

    def query_from_crop(self, crop: np.ndarray) -> torch.Tensor:
        rgb = torch.from_numpy(np.ascontiguousarray(crop)).permute(2, 0, 1).float().div_(255.0)
        if self._jitter is not None:
            rgb = self._jitter(rgb)
        return TF.normalize(rgb, self.mean, self.std)

    def key_from_crop(self, crop: np.ndarray) -> torch.Tensor:
        field = torch.from_numpy(gradient_field(crop, self.low, self.high))
        if self.key_standardize:
            field = (field - KEY_MEAN) / KEY_STD
        field = field.unsqueeze(0)
        return field if self.key_channels == 1 else field.expand(3, -1, -1).contiguous()

    def __call__(self, image: Any) -> tuple[torch.Tensor, torch.Tensor]:
        crop = self.crop(image)
        query = self.query_from_crop(crop)
        if self.key_field == "none":
            return query, torch.from_numpy(np.ascontiguousarray(crop)).permute(2, 0, 1).contiguous()
        return query, self.key_from_crop(crop)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(input_size={self.input_size}, scale={self.scale}, hflip_prob={self.hflip_prob}, "
            f"low={self.low}, high={self.high}, key_standardize={self.key_standardize}, key_field={self.key_field!r})"
        )


def first_image(item: Any) -> Any:
    # lightly's LightlyDataset and torchvision folders yield (image, label, filename)
    # or (image, label); datasets of this package yield dicts with "rgb".
    if isinstance(item, dict):
        return item["rgb"]
    if isinstance(item, (tuple, list)) and not (len(item) == 2 and all(isinstance(t, torch.Tensor) for t in item)):
        return item[0]
    return item


class GradientFieldCollate:
    """Collate function: a list of images (or dataset items) -> ``(query, key)`` batches.

    Items may be PIL images, arrays, ``(image, label, filename)`` tuples,
    dicts with an ``"rgb"`` entry, or ``(query, key)`` pairs already made by
    :class:`GradientFieldPairTransform` (e.g. as a ``LightlyDataset``
    transform), which are only stacked. ``None`` items (images a dataset
    skipped as unreadable) are dropped.
    """

    def __init__(self, transform: GradientFieldPairTransform | None = None, **transform_kwargs: Any) -> None:
        if transform is not None and transform_kwargs:
            raise ValueError("pass either a transform or transform keyword arguments, not both")
        self.transform = transform if transform is not None else GradientFieldPairTransform(**transform_kwargs)

    def __call__(self, batch: Sequence[Any]) -> tuple[torch.Tensor, torch.Tensor]:
        queries, keys = [], []
        for item in batch:
            if item is None:
                continue
            image = first_image(item)
            if isinstance(image, (tuple, list)) and len(image) == 2 and all(isinstance(t, torch.Tensor) for t in image):
                q, k = image
            else:
                q, k = self.transform(image)
            queries.append(q)
            keys.append(k)
        if not queries:
            raise ValueError("GradientFieldCollate: every item of this batch was unreadable (None)")
        return torch.stack(queries), torch.stack(keys)
