"""GRMC: momentum contrast with an RGB query and a gradient-field key.

The MoCo machinery (key encoder, queue, InfoNCE, shuffle-BN) is
:class:`~grmc_plugin.methods.moco_base.MoCoBase`; GRMC adds the key input:
the gradient field of the query's crop (:mod:`grmc_plugin.transforms`).

Example::

    >>> import torch
    >>> from grmc_plugin import GradMoCo
    >>> model = GradMoCo(arch="resnet18", input_size=(64, 64), batch_size=4, queue_size=16)
    >>> query, key = torch.randn(4, 3, 64, 64), torch.rand(4, 3, 64, 64)
    >>> loss = model.training_step((query, key), 0)
    >>> bool(torch.isfinite(loss)), tuple(model(query).shape)  # forward: the query embedding
    (True, (4, 128))
"""

from __future__ import annotations

from typing import Any, Literal, Sequence

import torch

from grmc_plugin.checks import check_range
from grmc_plugin.declared import NonNegative, Probability
from grmc_plugin.errors import ConfigError
from grmc_plugin.gradient_field import gradient_field_torch
from grmc_plugin.methods.moco_base import MoCoBase
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import KEY_MEAN, KEY_STD, GradientFieldCollate, GradientFieldPairTransform

__all__ = ["MoCoBase", "GradMoCo"]


@register_method("grmc")
class GradMoCo(MoCoBase):
    """GRMC (the paper's method): RGB query, gradient-field key.

    Args (besides :class:`MoCoBase`'s):
        low, high: Canny thresholds of the gradient field (50, 200).
        key_standardize: standardize the [0, 1] key with fixed statistics.
        color_jitter: optional query-only ``(brightness, contrast, saturation, hue)``.
        key_field: ``"loader"`` (OpenCV in the DataLoader workers, the
            reference) or ``"device"`` (the loader ships the uint8 crop and the
            batched torch field is computed on the training device).
        hflip_prob, crop_scale: the shared geometric augmentation.
    """

    def __init__(
        self,
        low: NonNegative = 50,  # Canny's hysteresis thresholds, on Sobel magnitudes
        high: NonNegative = 200,
        key_standardize: bool = False,
        color_jitter: Sequence[float] | None = None,
        key_field: Literal["loader", "device"] = "loader",
        hflip_prob: Probability = 0.5,
        crop_scale: Sequence[float] = (0.5, 1.0),
        **moco: Any,
    ) -> None:
        super().__init__(**moco)  # checks every declared argument first
        # checked here, under its config name, before the transform sees it
        crop_scale = check_range("crop_scale", crop_scale, 0.0, 1.0, positive=True)
        if low > high:
            raise ConfigError(f"low ({low}) must not exceed high ({high}): they are Canny's hysteresis thresholds")
        self.pair_transform = GradientFieldPairTransform(
            input_size=self.input_size,
            scale=tuple(crop_scale),
            hflip_prob=hflip_prob,
            low=low,
            high=high,
            key_standardize=key_standardize,
            color_jitter=color_jitter,
            key_field="none" if key_field == "device" else "loader",
            key_channels=1,  # repeated to the encoder's 3 channels on the device (prepare_key)
            mean=self.input_mean,
            std=self.input_std,
        )

    def collate_fn(self) -> GradientFieldCollate:
        return GradientFieldCollate(self.pair_transform)

    def prepare_key(self, key: torch.Tensor) -> torch.Tensor:
        if self.hparams.key_field != "device":
            # the loader ships the one-channel field; a 3-channel key (a batch built elsewhere) is used as is
            return key.expand(-1, 3, -1, -1) if key.ndim == 4 and key.shape[1] == 1 else key

        field = gradient_field_torch(key, self.hparams.low, self.hparams.high)
        if self.hparams.key_standardize:
            field = (field - KEY_MEAN) / KEY_STD
        return field.expand(-1, 3, -1, -1).contiguous()
