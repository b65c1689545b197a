"""The shared base of the classification pretexts (``rotation``, ``exemplar``).

A backbone, a classification head on its pooled features and cross-entropy
against a label the pretext makes up (a rotation, a seed image's index).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from grmc_plugin.methods.base import PretrainMethod

__all__ = ["ClassifierPretext"]


def classifier_head(in_dim: int, num_classes: int, hidden_dim: int) -> nn.Module:
    """Linear (``hidden_dim`` 0) or Linear-BN-ReLU-Linear; the methods declare ``head_hidden_dim >= 0``."""
    if hidden_dim == 0:
        return nn.Linear(in_dim, num_classes)
    return nn.Sequential(
        nn.Linear(in_dim, hidden_dim),
        nn.BatchNorm1d(hidden_dim),
        nn.ReLU(inplace=True),
        nn.Linear(hidden_dim, num_classes),
    )


class ClassifierPretext(PretrainMethod):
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

