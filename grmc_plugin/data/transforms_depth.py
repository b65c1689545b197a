"""Fine-tuning augmentation and to-tensor conversion for depth samples.

Input: the sample dict of every depth dataset (``rgb`` uint8 HxWx3, ``depth``
float32 HxW metres, ``mask`` bool HxW, ``name``). Output: ``image`` float32
3xHxW in [0, 1] (not mean/std normalized: the depth model normalizes with its
encoder's statistics), ``depth`` float32 1xHxW, ``mask`` bool 1xHxW, ``name``.

Augmentation as in the paper / DenseDepth: horizontal flip (p = 0.5, applied to
rgb, depth and mask together) and an RGB channel swap (p = 0.5, a random
non-identity permutation of the three channels; depth untouched).

Example::

    >>> import numpy as np
    >>> from grmc_plugin.data.transforms_depth import DepthTrainTransform
    >>> s = {"rgb": np.zeros((48, 64, 3), np.uint8), "depth": np.ones((48, 64), np.float32),
    ...      "mask": np.ones((48, 64), bool), "name": "a"}
    >>> out = DepthTrainTransform(size=(24, 32), seed=0)(s)
    >>> tuple(out["image"].shape), tuple(out["depth"].shape), out["mask"].dtype
    ((3, 24, 32), (1, 24, 32), torch.bool)
"""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch

from grmc_plugin.checks import check_size
from grmc_plugin.errors import ConfigError, DataFormatError

__all__ = ["DepthTrainTransform", "DepthEvalTransform", "resize_sample", "sample_to_tensors", "CHANNEL_PERMUTATIONS"]

#: The non-identity orderings of R, G, B (a "swap" that keeps RGB would be a no-op).
CHANNEL_PERMUTATIONS: tuple[tuple[int, int, int], ...] = ((0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))


def _check_size(size: Sequence[int] | None) -> tuple[int, int] | None:
    return None if size is None else check_size(size, "size")


def resize_sample(sample: dict[str, Any], size: Sequence[int]) -> dict[str, Any]:
    """Resize to ``size = (H, W)``: bilinear for rgb, nearest for depth and mask (no invented depths)."""

    h, w = _check_size(size)  # type: ignore[misc]
    out = dict(sample)
    rgb = sample["rgb"]
    if rgb.shape[:2] != (h, w):
        out["rgb"] = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_LINEAR)
    for key in ("depth", "mask"):
        if key in sample and sample[key].shape[:2] != (h, w):
            src = sample[key]
            arr = cv2.resize(src.astype(np.uint8) if src.dtype == bool else src, (w, h), interpolation=cv2.INTER_NEAREST)
            out[key] = arr.astype(bool) if src.dtype == bool else arr
    return out


def _as_array(x: Any, what: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        x = x.numpy() if x.dtype != torch.bool else x.numpy().astype(bool)
    arr = np.asarray(x)
    if arr.dtype == object:
        raise ValueError(f"{what}: expected a numeric array, got dtype object")
    return arr


def _squeeze_channel(arr: np.ndarray) -> np.ndarray:
    return arr.reshape(arr.shape[-2:]) if arr.ndim == 3 and arr.shape[0] == 1 else arr


def _image_tensor(sample: Mapping[str, Any], shown: Any, evaluation: bool) -> torch.Tensor:
    """(3, H, W) float32 in [0, 1] from ``rgb`` (or, for evaluation, an already converted ``image``)."""
    if not evaluation:
        rgb = sample["rgb"]
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise DataFormatError(f"sample {shown!r}: rgb must be uint8 HxWx3, got {rgb.dtype} {rgb.shape}")
        return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float().div_(255.0)
    if "rgb" in sample:
        rgb = np.asarray(sample["rgb"])
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise DataFormatError(f"sample {shown!r}: 'rgb' must be H x W x 3, got shape {rgb.shape}")
        image = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float()
        # a float rgb is taken to be in [0, 1] already
        return image.div_(255.0) if rgb.dtype == np.uint8 else image
    if "image" in sample:
        image = torch.as_tensor(sample["image"]).float()
        if image.ndim != 3 or image.shape[0] != 3:
            raise DataFormatError(f"sample {shown!r}: 'image' must be 3 x H x W, got shape {tuple(image.shape)}")
        return image
    raise DataFormatError(f"sample {shown!r} has neither 'rgb' nor 'image'")


def sample_to_tensors(sample: Mapping[str, Any], *, evaluation: bool = False, index: int | None = None) -> dict[str, Any]:
    """Sample dict -> tensor dict (see the module docstring); ``depth``/``mask`` only if present.

    The one conversion of the project's samples to tensors, for training
    (the transforms) and for scoring (:func:`grmc_plugin.metrics.evaluate`,
    the depth probe). ``evaluation=True`` is what scoring needs: depth is
    required, the sample may already be converted (an ``image`` tensor, a
    float ``rgb`` in [0, 1], 1 x H x W depth/mask), and the ground truth may
    be coarser than the image (Make3D's 55 x 305 laser grid), since
    predictions are resized to it. ``index`` names a sample without a ``name``.

        >>> import numpy as np
        >>> s = {"rgb": np.full((2, 3, 3), 255, np.uint8), "depth": np.ones((1, 2), np.float32)}
        >>> t = sample_to_tensors(s, evaluation=True, index=7)
        >>> tuple(t["image"].shape), float(t["image"].max()), tuple(t["depth"].shape), t["name"]
        ((3, 2, 3), 1.0, (1, 1, 2), 7)
    """
    name = sample.get("name", "" if index is None else index)
    shown = str(name) if evaluation else sample.get("name")  # as each caller has always reported it
    out: dict[str, Any] = {"image": _image_tensor(sample, shown, evaluation), "name": name}
    if "depth" not in sample:
        if evaluation:
            raise DataFormatError(f"sample {shown!r} has no 'depth': evaluation needs labeled data")
        return out
    depth = np.asarray(_as_array(sample["depth"], "depth"), dtype=np.float32)
    mask = sample.get("mask")
    mask = np.isfinite(depth) & (depth > 0) if mask is None else np.asarray(_as_array(mask, "mask"), dtype=bool)
    if evaluation:
        depth, mask = _squeeze_channel(depth), _squeeze_channel(mask)
        if depth.ndim != 2 or mask.shape != depth.shape:
            raise DataFormatError(f"sample {shown!r}: depth {depth.shape} / mask {mask.shape} must be one H x W shape")
    elif depth.shape != out["image"].shape[1:] or mask.shape != out["image"].shape[1:]:
        raise DataFormatError(
            f"sample {shown!r}: depth {depth.shape} / mask {mask.shape} do not match rgb {tuple(out['image'].shape[1:])}; "
            "pass size= to the transform to resize them together"
        )
    out["depth"] = torch.from_numpy(np.ascontiguousarray(depth))[None]
    out["mask"] = torch.from_numpy(np.ascontiguousarray(mask, dtype=bool))[None]
    return out


class DepthEvalTransform:
    """Optional resize to ``size = (H, W)``, then to tensors; no randomness.

    Example::

        >>> import numpy as np
        >>> s = {"rgb": np.full((4, 6, 3), 255, np.uint8), "name": "x"}
        >>> float(DepthEvalTransform()(s)["image"].max())
        1.0
    """

    def __init__(self, size: Sequence[int] | None = None) -> None:
        self.size = _check_size(size)

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        if self.size is not None:
            sample = resize_sample(sample, self.size)
        return sample_to_tensors(sample)

    def __repr__(self) -> str:
        return f"DepthEvalTransform(size={self.size})"


class DepthTrainTransform:
    """Resize (optional), horizontal flip and RGB channel swap, then to tensors.

    Args:
        size: ``(H, W)`` to resize every sample to (e.g. Make3D or a folder of
            mixed sizes); ``None`` keeps the native size (NYU: 480 x 640).
        hflip_p: probability of flipping rgb, depth and mask left-right together.
        channel_swap_p: probability of permuting the RGB channels (depth untouched).
        seed: ``None`` draws from torch's global RNG, which DataLoader seeds
            differently in every worker; an int gives a reproducible stream,
            offset by the worker id so workers do not repeat each other.

    Example::

        >>> import numpy as np
        >>> t = DepthTrainTransform(hflip_p=1.0, channel_swap_p=0.0)
        >>> s = {"rgb": np.arange(6, dtype=np.uint8).reshape(1, 2, 3), "depth": np.array([[1., 2.]], np.float32),
        ...      "mask": np.ones((1, 2), bool), "name": "x"}
        >>> t(s)["depth"].tolist()
        [[[2.0, 1.0]]]
    """

    def __init__(
        self,
        size: Sequence[int] | None = None,
        hflip_p: float = 0.5,
        channel_swap_p: float = 0.5,
        seed: int | None = None,
    ) -> None:
        for name, p in (("hflip_p", hflip_p), ("channel_swap_p", channel_swap_p)):
            if not 0.0 <= float(p) <= 1.0:
                raise ConfigError(f"{name} must be a probability in [0, 1], got {p!r}")
        self.size = _check_size(size)
        self.hflip_p = float(hflip_p)
        self.channel_swap_p = float(channel_swap_p)
        self.seed = seed
        self._gen: torch.Generator | None = None
        self._gen_key: tuple[int, int] | None = None

    def _generator(self) -> torch.Generator | None:
        if self.seed is None:
            return None
        info = torch.utils.data.get_worker_info()
        key = (os.getpid(), info.id if info is not None else -1)
        if self._gen is None or self._gen_key != key:
            # A forked worker inherits the parent's generator state; re-seed per worker instead.
            self._gen = torch.Generator().manual_seed(int(self.seed) + 1_000_003 * (key[1] + 1))
            self._gen_key = key
        return self._gen

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        if self.size is not None:
            sample = resize_sample(sample, self.size)
        gen = self._generator()
        draws = torch.rand(3, generator=gen)
        out = dict(sample)
        if draws[0].item() < self.hflip_p:
            for key in ("rgb", "depth", "mask"):
                if key in out:
                    out[key] = np.ascontiguousarray(out[key][:, ::-1])
        if draws[1].item() < self.channel_swap_p:
            perm = CHANNEL_PERMUTATIONS[min(int(draws[2].item() * len(CHANNEL_PERMUTATIONS)), len(CHANNEL_PERMUTATIONS) - 1)]
            out["rgb"] = np.ascontiguousarray(out["rgb"][:, :, list(perm)])
        return sample_to_tensors(out)

    def __repr__(self) -> str:
        return (
            f"DepthTrainTransform(size={self.size}, hflip_p={self.hflip_p}, "
            f"channel_swap_p={self.channel_swap_p}, seed={self.seed})"
        )
