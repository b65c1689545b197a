"""The public entry points: :func:`render_scene` (one seed, one image) and the :class:`SyntheticRGBD` dataset.

    >>> s = render_scene(7, size=(48, 64))
    >>> s["rgb"].shape, s["depth"].dtype, bool(s["mask"].all())
    ((48, 64, 3), dtype('float32'), True)
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch.utils.data

from ...errors import ConfigError
from .renderer import _check_size, render
from .scenes import sample_scene

__all__ = ["SPLITS", "item_seed", "render_scene", "SyntheticRGBD"]

SPLITS = ("train", "test", "unlabeled")


def render_scene(
    seed: int,
    size: Tuple[int, int] = (96, 128),
    *,
    rgb_noise: float = 1.5,
    sensor_dropout: bool = False,
    name: Optional[str] = None,
) -> Dict[str, Any]:
    """Sample scene ``seed`` and render it at ``size = (H, W)``.

    Returns the ``render`` dict (``rgb``, ``depth``, ``mask``, ``name``, ``intrinsics``, ``face``)
    plus ``"scene"``: the :class:`Scene` that was drawn (room, objects, lights, camera).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"render_scene: seed must be a non-negative integer, got {seed!r}")
    scene = sample_scene(int(seed))
    out = render(scene, size, name=name or f"synthetic/{int(seed)}", rgb_noise=rgb_noise,
                 sensor_dropout=sensor_dropout, seed=int(seed))
    out["scene"] = scene
    return out


# --------------------------------------------------------------------------------------------
# Dataset
# --------------------------------------------------------------------------------------------


def item_seed(seed: int, split: str, index: int) -> int:
    """The scene seed of item ``index`` of ``split``.

    Injective in ``(seed, split, index)`` for ``index < 2**32``, so splits never share a scene.
    """
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {SPLITS}, got {split!r}")
    return ((int(seed) * len(SPLITS) + SPLITS.index(split)) << 32) + int(index)


class SyntheticRGBD(torch.utils.data.Dataset):
    """Lazily rendered synthetic indoor RGB-D images in the shared sample format.

    Item ``i`` is ``{"rgb": uint8 HxWx3, "depth": float32 HxW metres, "mask": bool HxW,
    "name": str}`` (only ``rgb`` and ``name`` when ``load_depth=False``) and is always
    the same image for a given ``(split, seed, size)``: it is rendered from
    ``item_seed(seed, split, i)``, so ``train``, ``test`` and ``unlabeled`` never
    overlap. Nothing is rendered up front; ``cache=True`` keeps rendered items in
    memory (per worker process).

    Args:
        num_images: number of items.
        size: ``(H, W)`` of every image.
        split: ``"train"`` (fine-tuning labels), ``"test"`` (evaluation) or ``"unlabeled"`` (pretraining).
        seed: base seed; different seeds give different datasets.
        load_depth: False drops ``depth``/``mask`` from the items (pretraining needs RGB only).
        cache: keep rendered items in memory.
        sensor_dropout: Kinect-like holes in the mask (off by default; depth is exact either way).
        rgb_noise: std of additive RGB noise in 8-bit levels.

    Example::

        >>> ds = SyntheticRGBD(num_images=8, size=(48, 64), split="unlabeled", load_depth=False)
        >>> len(ds), sorted(ds[3]), ds[3]["rgb"].shape
        (8, ['name', 'rgb'], (48, 64, 3))
    """

    def __init__(
        self,
        num_images: int = 1000,
        size: Tuple[int, int] = (96, 128),
        split: str = "train",
        seed: int = 0,
        load_depth: bool = True,
        cache: bool = False,
        sensor_dropout: bool = False,
        rgb_noise: float = 1.5,
    ) -> None:
        if isinstance(num_images, bool) or not isinstance(num_images, (int, np.integer)) or not 1 <= num_images < 2**32:
            raise ConfigError(f"SyntheticRGBD: num_images must be an integer in [1, 2**32), got {num_images!r}")
        if split not in SPLITS:
            raise ConfigError(f"SyntheticRGBD: split must be one of {SPLITS}, got {split!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"SyntheticRGBD: seed must be a non-negative integer, got {seed!r}")
        if not (isinstance(rgb_noise, (int, float)) and 0.0 <= rgb_noise < 64.0):
            raise ConfigError(f"SyntheticRGBD: rgb_noise must be a number in [0, 64), got {rgb_noise!r}")
        self.num_images = int(num_images)
        self.size = _check_size(size, "SyntheticRGBD: size")
        self.split = split
        self.seed = int(seed)
        self.load_depth = bool(load_depth)
        self.sensor_dropout = bool(sensor_dropout)
        self.rgb_noise = float(rgb_noise)
        self._cache: Optional[Dict[int, Dict[str, Any]]] = {} if cache else None

    def __len__(self) -> int:
        return self.num_images

    def name_of(self, index: int) -> str:
        return f"synthetic/{self.split}/seed{self.seed}/{index:06d}"

    @property
    def names(self) -> list[str]:
        """All item names, without rendering (label subsets are chosen by name)."""
        return [self.name_of(i) for i in range(len(self))]

    def __getitem__(self, index: int) -> Dict[str, Any]:
        if isinstance(index, (int, np.integer)) and -self.num_images <= index < 0:
            index += self.num_images
        if not isinstance(index, (int, np.integer)) or not 0 <= index < self.num_images:
            raise IndexError(f"SyntheticRGBD: index {index!r} out of range for {self.num_images} images")
        index = int(index)
        if self._cache is not None and index in self._cache:
            sample = self._cache[index]
        else:
            s = item_seed(self.seed, self.split, index)
            scene = sample_scene(s)
            out = render(scene, self.size, name=self.name_of(index), rgb_noise=self.rgb_noise,
                         sensor_dropout=self.sensor_dropout, seed=s)
            sample = {"rgb": out["rgb"], "name": out["name"]}
            if self.load_depth:
                sample["depth"] = out["depth"]
                sample["mask"] = out["mask"]
            if self._cache is not None:
                self._cache[index] = sample
        # Copies, so a transform that works in place cannot corrupt the cache.
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in sample.items()}

    def __repr__(self) -> str:
        h, w = self.size
        return (
            f"{type(self).__name__}(num_images={self.num_images}, size=({h}, {w}), split={self.split!r}, "
            f"seed={self.seed}, load_depth={self.load_depth}, cache={self._cache is not None}, "
            f"sensor_dropout={self.sensor_dropout}; procedural indoor scenes, exact z-depth in metres)"
        )
