"""The paper's baselines as registered pretraining methods.

Every baseline pretrains (or initializes) the same timm backbone as GRMC and
is exported by the same :meth:`PretrainMethod.export`, so the depth network
that loads it cannot tell the methods apart; only the pretext differs.

============  ==========================================================  ========
name          what initializes the encoder                                trains
============  ==========================================================  ========
``moco``      MoCo v2: query and key are two lightly ``MoCoV2Transform``  yes
              views of the RGB image; GRMC's head, queue, loss, optimizer
``rotation``  RotNet (Gidaris et al. 2018): 4-way 0/90/180/270 degrees    yes
``exemplar``  Exemplar-CNN (Dosovitskiy et al. 2014): a seed image is     yes
              its own class; classify heavy augmentations to their seed
``random``    He et al. 2015: Kaiming-normal (fan_out, ReLU) init         no
``imagenet``  timm's supervised ImageNet weights from a local file        no
============  ==========================================================  ========

Example::

    >>> import torch
    >>> from grmc_plugin.methods.baselines import RotNet
    >>> model = RotNet(arch="resnet18", input_size=(32, 48), batch_size=2)
    >>> images, labels = model.collate_fn()([torch.rand(40, 50, 3).numpy()] * 2)
    >>> tuple(images.shape), labels.tolist()   # 4 rotations of a 32x32 crop per image
    ((8, 3, 32, 32), [0, 1, 2, 3, 0, 1, 2, 3])
    >>> bool(torch.isfinite(model.training_step((images, labels), 0)))
    True

Choices the papers leave open (ours, documented where they are made):

* ``moco`` hands lightly's ``MoCoV2Transform`` the (H, W) tuple (its crop is a
  torchvision ``RandomResizedCrop``, which takes one) and, by default
  (``keep_aspect=True``), swaps that crop for one whose aspect-ratio range is
  centred on W/H, like GRMC's crop, so a 480x640 view is not squashed.
* ``rotation`` trains on a square crop of side ``min(H, W)``: rotating a
  non-square crop by 90 degrees changes its shape, and a square keeps all four
  copies in one batch (Gidaris et al. found feeding all four together best).
* ``exemplar`` draws the augmentations on the fly instead of storing a fixed set
  per seed, uses whole images as seeds, and omits the PCA contrast step.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import nn
from torch.utils.data import Dataset
from torchvision.transforms import v2 as T
from torchvision.transforms.v2 import functional as TF

from grmc_plugin.errors import CheckpointError, ConfigError, EncoderLoadError
from grmc_plugin.methods.base import PretrainMethod
from grmc_plugin.methods.grmc import MoCoBase
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import IMAGENET_MEAN, IMAGENET_STD, GradientFieldCollate, _first, _size2, to_pil_rgb

__all__ = [
    "MoCoV2",
    "RotNet",
    "ExemplarCNN",
    "RandomInit",
    "ImageNetInit",
    "MoCoV2PairTransform",
    "ViewPairCollate",
    "RotationTransform",
    "RotationCollate",
    "ExemplarTransform",
    "ExemplarCollate",
    "ExemplarSubset",
    "RGBCollate",
    "hsv_jitter",
    "load_timm_backbone",
]


# ======================================================================================
# shared pieces
# ======================================================================================
def _target_ratio(size: tuple[int, int]) -> tuple[float, float]:
    # Same convention as GradientFieldPairTransform: the crop's aspect range is
    # centred on the output's, so resizing does not systematically squash it.
    r = size[1] / size[0]
    return (r * 3 / 4, r * 4 / 3)


def _to_normalized_tensor(pil: Image.Image, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    rgb = TF.pil_to_tensor(pil).float().div_(255.0)
    return TF.normalize(rgb, list(mean), list(std))


def _check_range(
    name: str, value: Sequence[float], lo: float, hi: float, *, positive: bool = False
) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a pair [min, max], got {value!r}") from None
    if not (lo <= a <= b <= hi) or (positive and a <= 0):
        raise ConfigError(f"{name} must satisfy {lo} {'<' if positive else '<='} min <= max <= {hi}, got {[a, b]}")
    return a, b


def _check_prob(name: str, value: float) -> None:
    if not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ConfigError(f"{name} must be a probability in [0, 1], got {value!r}")


def _classifier(in_dim: int, num_classes: int, hidden_dim: int) -> nn.Module:
    if not isinstance(hidden_dim, int) or hidden_dim < 0:
        raise ConfigError(f"head_hidden_dim must be an integer >= 0 (0 = linear head), got {hidden_dim!r}")
    if hidden_dim == 0:
        return nn.Linear(in_dim, num_classes)
    return nn.Sequential(
        nn.Linear(in_dim, hidden_dim),
        nn.BatchNorm1d(hidden_dim),
        nn.ReLU(inplace=True),
        nn.Linear(hidden_dim, num_classes),
    )


class RGBCollate:
    """Items -> one ``(B, 3, H, W)`` batch: resized to ``input_size``, ImageNet-normalized.

    The batch format of the methods that do not train (``random``,
    ``imagenet``): ``grmc pretrain`` still builds a loader for them, and it is
    handy for feature extraction. ``None`` items are dropped.
    """

    def __init__(
        self,
        input_size: int | Sequence[int],
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
    ) -> None:
        self.input_size = _size2(input_size)
        self.mean, self.std = tuple(mean), tuple(std)
        self._resize = T.Resize(self.input_size, antialias=True)

    def __call__(self, batch: Sequence[Any]) -> torch.Tensor:
        images = [
            _to_normalized_tensor(self._resize(to_pil_rgb(_first(item))), self.mean, self.std)
            for item in batch
            if item is not None
        ]
        if not images:
            raise ValueError("RGBCollate: every item of this batch was unreadable (None)")
        return torch.stack(images)


class _NoTraining:
    """Mixin for initializations that are exported as built (``requires_training = False``)."""

    requires_training = False

    def collate_fn(self) -> RGBCollate:
        return RGBCollate(self.input_size)  # type: ignore[attr-defined]

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        raise ConfigError(
            f"method {self.method_name!r} needs no training (requires_training=False); "  # type: ignore[attr-defined]
            "export it directly with model.export(path) or `grmc pretrain`"
        )


# ======================================================================================
# moco: MoCo v2, RGB query and RGB key
# ======================================================================================
def _crops_following_aspect(transform: Any, size: tuple[int, int]) -> int:
    """Replace the RandomResizedCrop of every view of a lightly multi-view transform; returns how many."""
    ratio = _target_ratio(size)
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
        from lightly.transforms import MoCoV2Transform

        self.input_size = _size2(input_size)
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
        if keep_aspect and _crops_following_aspect(self.transform, self.input_size) == 0:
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

    def __init__(
        self,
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
        **moco: Any,
    ) -> None:
        super().__init__(**moco)
        if not isinstance(min_scale, (int, float)) or not 0 < min_scale <= 1:
            raise ConfigError(f"min_scale must be in (0, 1], got {min_scale!r}")
        probabilities = dict(
            cj_prob=cj_prob, random_gray_scale=random_gray_scale, gaussian_blur=gaussian_blur, hflip_prob=hflip_prob
        )
        for name, p in probabilities.items():
            _check_prob(name, p)
        _check_range("sigmas", sigmas, 0.0, math.inf, positive=True)
        try:
            self.pair_transform = MoCoV2PairTransform(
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
            )
        except (ValueError, TypeError) as exc:  # torchvision rejects e.g. a negative jitter
            raise ConfigError(f"moco augmentation: {exc}") from None

    def collate_fn(self) -> ViewPairCollate:
        return ViewPairCollate(self.pair_transform)


# ======================================================================================
# classification pretexts (rotation, exemplar)
# ======================================================================================
class _ClassifierPretext(PretrainMethod):
    """Backbone + classification head + cross-entropy; logs ``train/loss`` and ``train/acc``."""

    head: nn.Module

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if self.hparams.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        return self.head(self.backbone(images))

    def training_step(self, batch: Sequence[torch.Tensor], batch_idx: int) -> torch.Tensor:
        images, labels = batch[0], batch[1]
        logits = self(images)
        loss = F.cross_entropy(logits, labels)
        if self._trainer is not None:
            acc = (logits.detach().argmax(dim=1) == labels).float().mean()
            self.log("train/loss", loss, prog_bar=True)
            self.log("train/acc", acc, prog_bar=True)
            self.log_lr()
        return loss


# ---------------------------------------------------------------------------- rotation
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
        hflip_prob: float = 0.5,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
    ) -> None:
        self.side = int(side)
        self.scale = _check_range("crop_scale", scale, 0.0, 1.0, positive=True)
        _check_prob("hflip_prob", hflip_prob)
        self.hflip_prob = float(hflip_prob)
        self.mean, self.std = tuple(mean), tuple(std)
        self._crop = T.RandomResizedCrop((self.side, self.side), scale=self.scale, ratio=(3 / 4, 4 / 3), antialias=True)

    def crop(self, image: Any) -> torch.Tensor:
        pil = self._crop(to_pil_rgb(image))
        if torch.rand(()) < self.hflip_prob:
            pil = TF.horizontal_flip(pil)
        return _to_normalized_tensor(pil, self.mean, self.std)

    def __call__(self, image: Any) -> torch.Tensor:
        x = self.crop(image)
        return torch.stack([torch.rot90(x, k, dims=(1, 2)) for k in range(4)])


class RotationCollate:
    """Items -> ``(images (4B, 3, S, S), labels (4B,))``, the 4 rotations of an image adjacent."""

    def __init__(self, transform: RotationTransform) -> None:
        self.transform = transform

    def __call__(self, batch: Sequence[Any]) -> tuple[torch.Tensor, torch.Tensor]:
        stacks = [self.transform(_first(item)) for item in batch if item is not None]
        if not stacks:
            raise ValueError("RotationCollate: every item of this batch was unreadable (None)")
        labels = torch.arange(4).repeat(len(stacks))
        return torch.cat(stacks), labels


@register_method("rotation")
class RotNet(_ClassifierPretext):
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
        head_hidden_dim: int = 0,
        crop_scale: Sequence[float] = (0.5, 1.0),
        hflip_prob: float = 0.5,
        **base: Any,
    ) -> None:
        super().__init__(**base)
        self.crop_side = min(self.input_size)
        self.rotation_transform = RotationTransform(self.crop_side, scale=crop_scale, hflip_prob=hflip_prob)
        self.head = _classifier(self.feature_dim, 4, head_hidden_dim)

    def collate_fn(self) -> RotationCollate:
        return RotationCollate(self.rotation_transform)

    def export_metadata(self) -> dict[str, Any]:
        meta = super().export_metadata()
        meta["train_crop"] = [self.crop_side, self.crop_side]
        return meta


# ---------------------------------------------------------------------------- exemplar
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
        self.input_size = _size2(input_size)
        self.scale = _check_range("crop_scale", scale, 0.0, 1.0, positive=True)
        if not isinstance(rotation_degrees, (int, float)) or not 0 <= rotation_degrees <= 180:
            raise ConfigError(f"rotation_degrees must be in [0, 180], got {rotation_degrees!r}")
        _check_prob("hflip_prob", hflip_prob)
        self.rotation_degrees = float(rotation_degrees)
        self.hflip_prob = float(hflip_prob)
        self.hsv_power = _check_range("hsv_power", hsv_power, 0.0, math.inf, positive=True)
        self.hsv_scale = _check_range("hsv_scale", hsv_scale, 0.0, math.inf)
        self.hsv_shift = _check_range("hsv_shift", hsv_shift, -1.0, 1.0)
        if not isinstance(hue_shift, (int, float)) or not 0 <= hue_shift <= 0.5:
            raise ConfigError(f"hue_shift must be in [0, 0.5] (a fraction of the hue circle), got {hue_shift!r}")
        self.hue_shift = float(hue_shift)
        self.mean, self.std = tuple(mean), tuple(std)
        ratio = _target_ratio(self.input_size)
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
        return _to_normalized_tensor(pil, self.mean, self.std)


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
        return {"rgb": _first(item), "exemplar": int(i)}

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
class ExemplarCNN(_ClassifierPretext):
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

    def __init__(
        self,
        num_exemplars: int = 8000,
        head_hidden_dim: int = 0,
        crop_scale: Sequence[float] = (0.3, 1.0),
        rotation_degrees: float = 20.0,
        hflip_prob: float = 0.5,
        hsv_power: Sequence[float] = (0.25, 4.0),
        hsv_scale: Sequence[float] = (0.7, 1.4),
        hsv_shift: Sequence[float] = (-0.1, 0.1),
        hue_shift: float = 0.1,
        **base: Any,
    ) -> None:
        super().__init__(**base)
        if not isinstance(num_exemplars, int) or isinstance(num_exemplars, bool) or num_exemplars < 2:
            raise ConfigError(f"num_exemplars must be an integer >= 2, got {num_exemplars!r}")
        self.exemplar_transform = ExemplarTransform(
            self.input_size,
            scale=crop_scale,
            rotation_degrees=rotation_degrees,
            hflip_prob=hflip_prob,
            hsv_power=hsv_power,
            hsv_scale=hsv_scale,
            hsv_shift=hsv_shift,
            hue_shift=hue_shift,
        )
        self.head = _classifier(self.feature_dim, num_exemplars, head_hidden_dim)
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


# ======================================================================================
# random and imagenet: initializations exported without training
# ======================================================================================
@register_method("random")
class RandomInit(_NoTraining, PretrainMethod):
    """He et al. 2015 initialization, exported without training (``requires_training = False``).

    ``grmc_plugin.depth.he_init_`` is applied explicitly to the backbone:
    Kaiming-normal ``fan_out``/ReLU for every conv and linear weight, zero
    biases, unit/zero norm affines. timm's families otherwise initialize
    differently (e.g. ResNet zero-inits the last BN of each block,
    EfficientNet divides a depthwise conv's fan-out by its groups), so "random"
    means the same for every architecture, and the same as the depth
    fine-tuner's ``encoder: random``. The draw follows torch's seed
    (``trainer.seed`` in ``grmc pretrain``).

    Example::

        >>> model = RandomInit(arch="resnet18")
        >>> model.requires_training, float(model.backbone.layer1[0].bn2.weight.detach().min())
        (False, 1.0)
    """

    def __init__(self, **base: Any) -> None:
        if base.get("backbone_weights"):
            raise ConfigError("method 'random' starts from He initialization: remove model.backbone_weights")
        super().__init__(**base)
        from grmc_plugin.depth import he_init_

        he_init_(self.backbone)

    def export_metadata(self) -> dict[str, Any]:
        meta = super().export_metadata()
        meta["init"] = "kaiming_normal(fan_out, relu)"
        return meta


def load_timm_backbone(arch: str, weights: str | Path | None) -> nn.Module:
    """``timm.create_model(arch, num_classes=0)`` with weights from a local timm file, checked.

    The file is a timm state dict (``.safetensors``, or a ``.pth``/``.bin``
    that ``torch.load(weights_only=True)`` reads), with or without its
    classifier. Nothing is downloaded. Any encoder tensor that is missing
    from, or extra in, the file is an :class:`EncoderLoadError` (timm only
    logs these when it drops the classifier).
    """
    if not weights:
        raise ConfigError(
            "method 'imagenet' needs model.backbone_weights: the path of a local timm weights file for "
            f"{arch!r} (e.g. model.safetensors from the timm/{arch} Hugging Face repo); nothing is downloaded"
        )
    path = Path(weights).expanduser()
    if not path.is_file():
        raise ConfigError(f"model.backbone_weights: {path} does not exist (a local timm weights file for {arch!r})")
    from grmc_plugin.depth import _timm_load_log

    # source=None: never let a hub source in timm's pretrained_cfg win over the file.
    overlay = {"file": str(path), "source": None}
    try:
        with _timm_load_log() as log:
            model = _timm_create(arch, overlay)
    except Exception as exc:  # torch/timm/safetensors raise RuntimeError, KeyError, SafetensorError ...
        first = str(exc).strip().splitlines()[0][:300] if str(exc).strip() else ""
        raise EncoderLoadError(
            f"{path}: cannot load {arch!r} weights from this file ({type(exc).__name__}: {first})"
        ) from None
    for msg in log.messages:
        for tag in ("Missing keys", "Unexpected keys"):
            if msg.startswith(tag):
                keys = msg[msg.find("(") + 1 : msg.find(")")].split(", ")
                raise EncoderLoadError(
                    f"{path}: not a timm {arch!r} state dict: {len(keys)} {tag.split()[0].lower()} encoder tensors "
                    f"(e.g. {keys[:3]})"
                )
    return model


def _timm_create(arch: str, overlay: dict[str, Any]) -> nn.Module:
    import timm

    return timm.create_model(arch, pretrained=True, num_classes=0, pretrained_cfg_overlay=overlay)


def _sha256(path: Path) -> str | None:
    try:
        digest = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
        return digest.hexdigest()
    except OSError:
        return None


@register_method("imagenet")
class ImageNetInit(_NoTraining, PretrainMethod):
    """timm's supervised ImageNet weights from a local file, exported without training.

    ``backbone_weights`` (the base's argument) is required: a timm state dict
    for ``arch`` on disk (see :func:`load_timm_backbone`); a missing file is a
    :class:`ConfigError`, a file for another architecture an
    :class:`EncoderLoadError`. The export's metadata records the file and its
    SHA-256.

    Example::

        >>> ImageNetInit(arch="resnet18")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        grmc_plugin.errors.ConfigError: method 'imagenet' needs model.backbone_weights ...
    """

    def __init__(self, **base: Any) -> None:
        if not base.get("backbone_weights"):
            load_timm_backbone(base.get("arch", "resnet50"), None)  # raises the ConfigError
        super().__init__(**base)

    @staticmethod
    def build_backbone(arch: str, weights: str | None = None) -> nn.Module:
        return load_timm_backbone(arch, weights)

    def export_metadata(self) -> dict[str, Any]:
        meta = super().export_metadata()
        path = Path(self.hparams.backbone_weights).expanduser()
        meta["init"] = "imagenet"
        meta["weights_file"] = str(path)
        meta["weights_sha256"] = _sha256(path)
        return meta
