"""GRMC: momentum contrast with an RGB query and a gradient-field key.

Built from lightly's MoCo parts: ``MoCoProjectionHead``, ``NTXentLoss`` with a
memory bank as the queue of negatives, ``update_momentum`` /
``deactivate_requires_grad`` for the key encoder, ``batch_shuffle`` /
``batch_unshuffle`` for shuffle-BN and ``cosine_schedule``.

Example::

    >>> import torch
    >>> from grmc_plugin import GradMoCo
    >>> model = GradMoCo(arch="resnet18", input_size=(64, 64), batch_size=4, queue_size=16)
    >>> query, key = torch.randn(4, 3, 64, 64), torch.rand(4, 3, 64, 64)
    >>> loss = model.training_step((query, key), 0)
    >>> bool(torch.isfinite(loss))
    True
"""

from __future__ import annotations

import copy
from typing import Any, Callable, Sequence

import torch
from lightly.loss import NTXentLoss
from lightly.models.modules import MoCoProjectionHead
from lightly.models.utils import batch_shuffle, batch_unshuffle, deactivate_requires_grad, update_momentum
from lightly.utils.scheduler import cosine_schedule
from torch import nn

from grmc_plugin.errors import CheckpointError, ConfigError
from grmc_plugin.methods.base import PretrainMethod
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import GradientFieldCollate, GradientFieldPairTransform

__all__ = ["MoCoBase", "GradMoCo", "GradientFieldMoCo"]


class MoCoBase(PretrainMethod):
    """Shared MoCo machinery: key encoder by momentum, projection heads, queue, InfoNCE.

    Subclasses only decide what the key *input* is (the gradient field for
    GRMC, a second colour/crop view for MoCo v2), so the key input is the
    only difference between the two methods.

    Args (besides :class:`PretrainMethod`'s):
        queue_size: K negatives (paper: 16384); must be a multiple of the global batch.
        temperature: InfoNCE tau (paper: 0.07).
        key_momentum: m of the key encoder update (MoCo: 0.999).
        momentum_schedule: ``"constant"`` (MoCo) or ``"cosine"`` (m -> 1 over training).
        proj_hidden_dim, proj_out_dim: MoCo v2 projection head (2048 -> 128;
            the authors' code used 256 outputs).
        proj_batch_norm: BatchNorm after each layer of the projection head
            (as in SimCLR, whose head the paper adopts, and MoCo v3; lightly's
            ``MoCoProjectionHead(batch_norm=True)``). It removes the component
            all embeddings of a batch share, which at a random initialization
            dominates them (pooled ReLU features of any two images are alike).
        shuffle_bn: shuffle the key batch through BatchNorm (distributed under DDP).
        bn_splits: on one device, emulate shuffle-BN as MoCo's single-GPU code
            does: the query batch (in order) and the shuffled key batch are cut
            into ``bn_splits`` groups that each get their own BatchNorm
            statistics, so a query and its positive key are (mostly) normalized
            with statistics of different images. Without it one device has one
            group and the permutation changes nothing: the batch statistics
            leak which keys belong to the current batch. Under DDP each device
            is already a group and this is ignored.
    """

    def __init__(
        self,
        queue_size: int = 16384,
        temperature: float = 0.07,
        key_momentum: float = 0.999,
        momentum_schedule: str = "constant",
        proj_hidden_dim: int = 2048,
        proj_out_dim: int = 128,
        proj_batch_norm: bool = False,
        shuffle_bn: bool = True,
        bn_splits: int = 1,
        **base: Any,
    ) -> None:
        super().__init__(**base)
        if isinstance(bn_splits, bool) or not isinstance(bn_splits, int) or bn_splits < 1:
            raise ConfigError(f"bn_splits must be a positive integer, got {bn_splits!r}")
        if self.batch_size % bn_splits:
            raise ConfigError(f"bn_splits ({bn_splits}) must divide batch_size ({self.batch_size})")
        if not isinstance(queue_size, int) or queue_size < 1:
            raise ConfigError(f"queue_size must be a positive integer, got {queue_size!r}")
        if queue_size % self.batch_size != 0:
            raise ConfigError(
                f"queue_size ({queue_size}) must be a multiple of batch_size ({self.batch_size}) so that "
                "every queue slot is overwritten by a real key"
            )
        if not temperature > 0:
            raise ConfigError(f"temperature must be > 0, got {temperature!r}")
        if not 0 <= key_momentum <= 1:
            raise ConfigError(f"key_momentum must be in [0, 1], got {key_momentum!r}")
        if momentum_schedule not in ("constant", "cosine"):
            raise ConfigError(f"momentum_schedule must be 'constant' or 'cosine', got {momentum_schedule!r}")
        self.queue_size = queue_size
        if not isinstance(proj_batch_norm, bool):
            raise ConfigError(f"proj_batch_norm must be true or false, got {proj_batch_norm!r}")
        self.projection_head = MoCoProjectionHead(self.feature_dim, proj_hidden_dim, proj_out_dim,
                                                  batch_norm=proj_batch_norm)
        self.backbone_momentum = copy.deepcopy(self.backbone)
        self.projection_head_momentum = copy.deepcopy(self.projection_head)
        deactivate_requires_grad(self.backbone_momentum)
        deactivate_requires_grad(self.projection_head_momentum)
        # gather_distributed: under DDP every rank enqueues the keys of all
        # ranks in rank order, so the queues stay identical; a no-op on 1 process.
        self.criterion = NTXentLoss(
            temperature=temperature, memory_bank_size=(queue_size, proj_out_dim), gather_distributed=True
        )
        # How many real keys have entered the queue (lightly starts it with
        # random unit vectors). Persistent, so it is in every checkpoint.
        self.register_buffer("queue_filled", torch.zeros((), dtype=torch.long))

    @property
    def queue(self) -> torch.Tensor:
        """The (K, out_dim) queue of negative keys (L2-normalized)."""
        return self.criterion.memory_bank.bank

    @property
    def queue_ptr(self) -> int:
        return int(self.criterion.memory_bank.bank_ptr)

    def current_key_momentum(self) -> float:
        hp = self.hparams
        if hp.momentum_schedule == "cosine" and self._trainer is not None:
            return float(cosine_schedule(self.global_step, self.total_steps(), hp.key_momentum, 1.0))
        return float(hp.key_momentum)

    def _distributed(self) -> bool:
        return self._trainer is not None and self.trainer.world_size > 1

    def prepare_key(self, key: torch.Tensor) -> torch.Tensor:
        """Turn the key input of a batch into the key encoder's input (hook for subclasses)."""
        return key

    def _splits(self) -> int:
        return 1 if self._distributed() else int(self.hparams.bn_splits)

    def _grouped(self, encoder: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        """``encoder`` over ``bn_splits`` groups of the batch, each with its own BatchNorm statistics."""
        splits = self._splits()
        if splits == 1 or x.shape[0] % splits:
            return encoder(x)
        return torch.cat([encoder(chunk) for chunk in x.chunk(splits)])

    def encode_query(self, query: torch.Tensor) -> torch.Tensor:
        return self._grouped(lambda x: self.projection_head(self.backbone(x)), query)

    @torch.no_grad()
    def encode_key(self, key: torch.Tensor) -> torch.Tensor:
        distributed = self._distributed()
        if self.hparams.shuffle_bn:
            key, shuffle = batch_shuffle(key, distributed=distributed)
        out = self._grouped(lambda x: self.projection_head_momentum(self.backbone_momentum(x)), key)
        if self.hparams.shuffle_bn:
            out = batch_unshuffle(out, shuffle, distributed=distributed)
        return out

    def training_step(self, batch: Sequence[torch.Tensor], batch_idx: int) -> torch.Tensor:
        query, key = batch[0], batch[1]
        if self.hparams.channels_last:
            query = query.contiguous(memory_format=torch.channels_last)
        m = self.current_key_momentum()
        # MoCo order: first move the key encoder towards the current query
        # encoder, then compute keys with it.
        update_momentum(self.backbone, self.backbone_momentum, m=m)
        update_momentum(self.projection_head, self.projection_head_momentum, m=m)
        key = self.prepare_key(key)
        if self.hparams.channels_last:
            key = key.contiguous(memory_format=torch.channels_last)
        k = self.encode_key(key)
        q = self.encode_query(query)
        with torch.no_grad():
            qn = nn.functional.normalize(q.detach(), dim=1)
            kn = nn.functional.normalize(k, dim=1)
            pos = (qn * kn).sum(dim=1).mean()
            neg = (qn @ self.queue.T).mean()  # the queue *before* this batch enters it
            # Queries against each other: a collapse shows here even while the
            # queue's stale keys (from older key encoders) still look far away.
            b = qn.shape[0]
            batch_sim = ((qn @ qn.T).sum() - b) / max(b * (b - 1), 1)
        # InfoNCE over 16K negatives at tau = 0.07 is sensitive to rounding:
        # compute it in float32 even under bf16/fp16 autocast.
        with torch.autocast(device_type=q.device.type, enabled=False):
            loss = self.criterion(q.float(), k.float())
        world = self.trainer.world_size if self._trainer is not None else 1
        self.queue_filled.add_(q.shape[0] * world).clamp_(max=self.queue_size)
        if self._trainer is not None:
            self.log("train/loss", loss, prog_bar=True)
            self.log("train/momentum", m)
            self.log("train/pos_sim", pos)
            self.log("train/neg_sim", neg)
            self.log("train/batch_sim", batch_sim)
            self.log("train/queue_filled", self.queue_filled.float() / self.queue_size)
            self.log_lr()
        return loss

    def on_train_start(self) -> None:
        world = self.trainer.world_size
        if self.queue_size % (self.batch_size * world) != 0:
            raise ConfigError(
                f"queue_size ({self.queue_size}) must be a multiple of the global batch "
                f"({self.batch_size} x {world} devices = {self.batch_size * world})"
            )

    # lightly's memory bank is a non-persistent buffer, so it is not in the
    # state_dict: carry it in the checkpoint ourselves so a resumed run
    # continues with exactly the same negatives.
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_save_checkpoint(checkpoint)
        bank = self.criterion.memory_bank
        checkpoint["grmc_queue"] = {"bank": bank.bank.detach().cpu().clone(), "ptr": int(bank.bank_ptr)}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_load_checkpoint(checkpoint)
        saved = checkpoint.get("grmc_queue")
        if saved is None:
            raise CheckpointError("checkpoint has no 'grmc_queue': it was not written by a MoCo-style grmc_plugin method")
        bank = self.criterion.memory_bank
        if tuple(saved["bank"].shape) != tuple(bank.bank.shape):
            raise CheckpointError(
                f"checkpoint queue has shape {tuple(saved['bank'].shape)}, this model expects {tuple(bank.bank.shape)} "
                "(queue_size or proj_out_dim differ)"
            )
        with torch.no_grad():
            bank.bank.copy_(saved["bank"].to(bank.bank.device))
            bank.bank_ptr.fill_(int(saved["ptr"]))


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
        low: float = 50,
        high: float = 200,
        key_standardize: bool = False,
        color_jitter: Sequence[float] | None = None,
        key_field: str = "loader",
        hflip_prob: float = 0.5,
        crop_scale: Sequence[float] = (0.5, 1.0),
        **moco: Any,
    ) -> None:
        super().__init__(**moco)
        if key_field not in ("loader", "device"):
            raise ConfigError(f"key_field must be 'loader' or 'device', got {key_field!r}")
        self.pair_transform = GradientFieldPairTransform(
            input_size=self.input_size,
            scale=tuple(crop_scale),
            hflip_prob=hflip_prob,
            low=low,
            high=high,
            key_standardize=key_standardize,
            color_jitter=color_jitter,
            key_field="none" if key_field == "device" else "loader",
        )

    def collate_fn(self) -> GradientFieldCollate:
        return GradientFieldCollate(self.pair_transform)

    def prepare_key(self, key: torch.Tensor) -> torch.Tensor:
        if self.hparams.key_field != "device":
            return key
        from grmc_plugin.gradient_field import gradient_field_torch

        field = gradient_field_torch(key, self.hparams.low, self.hparams.high)
        if self.hparams.key_standardize:
            from grmc_plugin.transforms import KEY_MEAN, KEY_STD

            field = (field - KEY_MEAN) / KEY_STD
        return field.expand(-1, 3, -1, -1).contiguous()


GradientFieldMoCo = GradMoCo
