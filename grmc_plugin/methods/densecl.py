"""``densecl``: DenseCL (Wang et al. 2021), MoCo v2 with a second, dense contrast between feature-map locations.

Composed from lightly's parts as in lightly's own DenseCL example:
``DenseCLProjectionHead`` on every location of the backbone's last feature
map, ``select_most_similar`` to pair each query location with the key
location most similar in *backbone* features, and a second
``NTXentLoss(memory_bank_size=...)`` whose bank holds the dense negatives.
The global branch, key encoder (``update_momentum`` /
``deactivate_requires_grad``), shuffle-BN, global queue and optimizer are
:class:`~grmc_plugin.methods.moco_base.MoCoBase`'s, so a benchmark gives it the
same MoCo settings (``queue_size``, ``key_momentum``, ``bn_splits``, ...) as
``grmc`` and ``moco``. Views are lightly's ``DenseCLTransform`` (MoCo v2's).

Example::

    >>> import numpy as np, torch
    >>> from grmc_plugin.methods.densecl import DenseCL
    >>> model = DenseCL(arch="resnet18", input_size=(48, 64), batch_size=2, queue_size=8,
    ...                 proj_hidden_dim=16, proj_out_dim=8)
    >>> query, key = model.collate_fn()([np.random.randint(0, 255, (60, 80, 3), np.uint8)] * 2)
    >>> loss = model.training_step((query, key), 0)
    >>> bool(torch.isfinite(loss)), tuple(model(query).shape), tuple(model.dense_queue.shape)
    (True, (2, 8), (8, 8))
"""

from __future__ import annotations

import copy
from typing import Any, Sequence

import torch
from lightly.loss import NTXentLoss
from lightly.models.modules import DenseCLProjectionHead
from lightly.models.utils import (
    deactivate_requires_grad,
    select_most_similar,
    update_momentum,
)
from lightly.transforms import DenseCLTransform
from torch import nn

from grmc_plugin.methods.dense import feature_grid, features_and_pooled
from grmc_plugin.methods.moco import MoCoV2, MoCoV2PairTransform, crops_following_aspect
from grmc_plugin.methods.moco_base import bank_state, restore_bank, split_pair_batch
from grmc_plugin.methods.views import Fraction
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import IMAGENET_MEAN, IMAGENET_STD, size2

__all__ = ["DenseCL", "DenseCLPairTransform"]

Encoded = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


class DenseCLPairTransform(MoCoV2PairTransform):
    """Image -> ``(query, key)``: two independent lightly ``DenseCLTransform`` views.

    ``MoCoV2PairTransform`` with lightly's ``DenseCLTransform`` in place of
    ``MoCoV2Transform`` (identical in lightly 1.6, so the views are ``moco``'s
    to the pixel for the same RNG); arguments, ``keep_aspect`` and the numpy
    seeding are its.

        >>> import numpy as np
        >>> q, k = DenseCLPairTransform(input_size=(32, 48))(np.random.randint(0, 255, (60, 80, 3), np.uint8))
        >>> tuple(q.shape), tuple(k.shape)
        ((3, 32, 48), (3, 32, 48))
    """

    def __init__(self, input_size: int | Sequence[int] = (480, 640), *, keep_aspect: bool = True,
                 hflip_prob: float = 0.5, sigmas: Sequence[float] = (0.1, 2.0), mean: Sequence[float] = IMAGENET_MEAN,
                 std: Sequence[float] = IMAGENET_STD, **lightly_args: Any) -> None:
        # the parent's __init__ would build a MoCoV2Transform: build DenseCL's with the same arguments instead
        self.input_size = size2(input_size)
        self.transform = DenseCLTransform(
            input_size=self.input_size,  # type: ignore[arg-type]  # torchvision's crop takes (H, W)
            hf_prob=hflip_prob, sigmas=tuple(sigmas), normalize={"mean": list(mean), "std": list(std)}, **lightly_args)
        if keep_aspect and crops_following_aspect(self.transform, self.input_size) == 0:
            raise RuntimeError("lightly's DenseCLTransform no longer exposes its RandomResizedCrop, so keep_aspect "
                               "cannot be applied; set keep_aspect=False or pin lightly==1.6")


@register_method("densecl")
class DenseCL(MoCoV2):
    """DenseCL (Wang et al. 2021): MoCo v2's global contrast plus a dense one over feature-map locations.

    Each location of the query's last feature map is projected by a
    ``DenseCLProjectionHead`` (the paper's 1x1 conv - ReLU - 1x1 conv); its
    positive is the key location whose *backbone* feature is most similar
    (``select_most_similar``), its negatives the dense memory bank. Loss:
    ``(1 - dense_weight) * global + dense_weight * dense``. Logs
    ``train/loss``, ``train/loss_global``, ``train/loss_dense`` and MoCo's
    similarities. The exported encoder is the query backbone, as for ``moco``.

    The MoCo settings are :class:`MoCoBase`'s defaults, shared with ``grmc``
    and ``moco`` (so the dense branch is the only difference from ``moco``);
    both banks use ``queue_size`` and ``temperature``. ``dense_weight`` 0.5 and
    the MoCo v2 augmentations are the paper's. Deviations:

    * MoCo settings: GRMC's queue 16384, temperature 0.07 and BatchNorm in the
      global head, where DenseCL has MoCo v2's 65536, 0.2 and no BatchNorm
      (``queue_size=65536, temperature=0.2, proj_batch_norm=false`` gives the
      paper's; then ``MoCoBase``'s global head is, layer for layer, lightly's
      ``DenseCLProjectionHead``). The dense head is always that head, the
      paper's 1x1 conv - ReLU - 1x1 conv;
    * optimizer: the base's SGD and lr schedule for every method (fair
      budget); the paper's is SGD lr 0.3 for batch 256, cosine;
    * the dense bank stores every key *location* (B x h x w per step) as
      lightly's example does; the authors' code enqueues one location-averaged
      key per image;
    * the feature map is whatever the backbone gives at ``input_size`` (7x7
      for ResNet-50 at 224 in the paper; 2x2 for ResNet-18 at 48x64, 15x20 at
      480x640: B x 300 rows of dense logits against the bank per step, at
      batch 64 and K 16384 1.3 GB of float32 logits plus their gradient);
    * the crop's aspect range follows W/H (``keep_aspect``, as ``moco``).

    Args (besides :class:`~grmc_plugin.methods.moco.MoCoV2`'s, whose augmentation arguments and rules
    drive lightly's ``DenseCLTransform``, the same as ``MoCoV2Transform``):
        dense_weight: lambda of the dense loss, in [0, 1] (0.5).
    """

    pair_transform_class = DenseCLPairTransform

    def __init__(self, dense_weight: Fraction = 0.5, **moco: Any) -> None:
        super().__init__(**moco)  # checks every argument first (check_arguments)
        hp = self.hparams
        channels, h, w = feature_grid(self.backbone, self.input_size)
        self.feature_hw = (h, w)
        self.dense_head = DenseCLProjectionHead(channels, hp.proj_hidden_dim, hp.proj_out_dim)
        self.dense_head_momentum = copy.deepcopy(self.dense_head)
        deactivate_requires_grad(self.dense_head_momentum)
        # the same K and tau as the global queue; gather_distributed keeps the ranks' banks identical
        self.dense_criterion = NTXentLoss(
            temperature=hp.temperature, memory_bank_size=(hp.queue_size, hp.proj_out_dim), gather_distributed=True
        )

    @property
    def dense_queue(self) -> torch.Tensor:
        """The (K, out_dim) bank of dense negatives (L2-normalized key locations)."""
        return self.dense_criterion.memory_bank.bank

    # ---------------------------------------------------------------- encoders
    @staticmethod
    def _encode(backbone: nn.Module, head: nn.Module, dense_head: nn.Module, x: torch.Tensor) -> Encoded:
        """``(global embedding (B, D), backbone locations (B, hw, C), dense embeddings (B, hw, D))``."""
        dense, pooled = features_and_pooled(backbone, x)
        locations = dense.flatten(2).transpose(1, 2)
        return head(pooled), locations, dense_head(locations)

    # MoCoBase groups them over bn_splits and shuffles / unshuffles the keys, each output alike
    def query_forward(self, x: torch.Tensor) -> Encoded:
        return self._encode(self.backbone, self.projection_head, self.dense_head, x)

    def key_forward(self, x: torch.Tensor) -> Encoded:
        return self._encode(self.backbone_momentum, self.projection_head_momentum, self.dense_head_momentum, x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The global query embedding of images ``x``, as ``moco``'s forward."""
        if self.hparams.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.encode_query(x)[0]

    # ---------------------------------------------------------------- training
    def training_step(self, batch: Sequence[Any], batch_idx: int) -> torch.Tensor:
        """One DenseCL step on ``(query, key)`` or lightly's ``((query, key), targets, filenames)``."""
        query, key = split_pair_batch(batch)
        if self.hparams.channels_last:
            query = query.contiguous(memory_format=torch.channels_last)
            key = key.contiguous(memory_format=torch.channels_last)
        m = self.current_key_momentum()
        # MoCo order: move the key encoder towards the query encoder first, then encode the keys with it
        for online, target in ((self.backbone, self.backbone_momentum),
                               (self.projection_head, self.projection_head_momentum),
                               (self.dense_head, self.dense_head_momentum)):
            update_momentum(online, target, m=m)
        k_global, k_locations, k_dense = self.encode_key(key)
        q_global, q_locations, q_dense = self.encode_query(query)
        similarities = self._similarities(q_global, k_global)  # before the loss enqueues this batch
        # each query location's positive: the key location nearest in backbone features (an argmax: no gradient)
        k_dense = select_most_similar(q_locations.detach(), k_locations, k_dense)
        # InfoNCE against a large bank is sensitive to rounding: float32 even under autocast
        with torch.autocast(device_type=q_global.device.type, enabled=False):
            loss_global = self.criterion(q_global.float(), k_global.float())
            loss_dense = self.dense_criterion(q_dense.flatten(0, 1).float(), k_dense.flatten(0, 1).float())
        w = float(self.hparams.dense_weight)
        loss = (1 - w) * loss_global + w * loss_dense
        world = self.trainer.world_size if self._trainer is not None else 1
        self.queue_filled.add_(q_global.shape[0] * world).clamp_(max=self.queue_size)
        if self._trainer is not None:
            self.log("train/loss", loss, prog_bar=True)
            self.log("train/loss_global", loss_global)
            self.log("train/loss_dense", loss_dense)
            self.log("train/momentum", m)
            for name, value in similarities.items():
                self.log(f"train/{name}", value)
            self.log("train/queue_filled", self.queue_filled.float() / self.queue_size)
            self.log_lr()
        return loss

    # lightly's banks are non-persistent buffers: MoCoBase carries the global one, this the dense one
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_save_checkpoint(checkpoint)
        checkpoint["grmc_dense_queue"] = bank_state(self.dense_criterion.memory_bank)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_load_checkpoint(checkpoint)
        restore_bank(self.dense_criterion.memory_bank, checkpoint.get("grmc_dense_queue"), "grmc_dense_queue")
