"""The MoCo machinery GRMC and the MoCo v2 baseline share.

Built from lightly's MoCo parts: ``MoCoProjectionHead``, ``NTXentLoss`` with a
memory bank as the queue of negatives, ``update_momentum`` /
``deactivate_requires_grad`` for the key encoder, ``batch_shuffle`` /
``batch_unshuffle`` for shuffle-BN and ``cosine_schedule``. A subclass only
decides what the key *input* is (its collate and :meth:`MoCoBase.prepare_key`).

A batch is ``(query, key)`` as this package's collates build it, or lightly's
own layout ``((query, key), targets, filenames)``::

    >>> import torch
    >>> from grmc_plugin import GradMoCo
    >>> model = GradMoCo(arch="resnet18", input_size=(32, 32), batch_size=2, queue_size=4,
    ...                  proj_hidden_dim=8, proj_out_dim=4)
    >>> query, key = torch.randn(2, 3, 32, 32), torch.rand(2, 3, 32, 32)
    >>> tuple(model(query).shape)  # the query embedding, as lightly's MoCo examples' forward
    (2, 4)
    >>> loss = model.training_step(((query, key), torch.zeros(2), ["a.png", "b.png"]), 0)
    >>> bool(torch.isfinite(loss))
    True
"""

from __future__ import annotations

import copy
import warnings
from typing import Annotated, Any, Callable, Literal, Mapping, Sequence

import torch
from lightly.loss import NTXentLoss
from lightly.models.modules import MoCoProjectionHead
from lightly.models.utils import batch_shuffle, batch_unshuffle, deactivate_requires_grad, update_momentum
from lightly.utils.scheduler import cosine_schedule
from torch import nn

from grmc_plugin.checks import check_multiple
from grmc_plugin.declared import Bound, MultipleOf
from grmc_plugin.errors import CheckpointError, ConfigError
from grmc_plugin.methods.base import PretrainMethod

__all__ = ["MoCoBase", "split_pair_batch", "bank_state", "restore_bank"]


def split_pair_batch(batch: Sequence[Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(query, key)`` of a batch in this package's layout or in lightly's.

    Native: ``(query, key, ...)`` with tensors first (the collates of
    ``grmc`` and ``moco``). lightly: ``((query, key), targets, filenames)``,
    what a ``LightlyDataset`` with a two-view transform yields through the
    default collate.

        >>> import torch
        >>> q, k = torch.zeros(2, 3, 4, 4), torch.ones(2, 3, 4, 4)
        >>> split_pair_batch((q, k))[1] is k, split_pair_batch(([q, k], torch.zeros(2), ["a", "b"]))[1] is k
        (True, True)
    """
    first = batch[0]
    if isinstance(first, (tuple, list)):
        if len(first) != 2:
            raise ValueError(f"a lightly-layout batch holds exactly two views (query, key), got {len(first)}")
        return first[0], first[1]
    return first, batch[1]


def bank_state(bank: nn.Module) -> dict[str, Any]:
    """A lightly memory bank (a non-persistent buffer, so not in the state_dict) as checkpoint entries."""
    return {"bank": bank.bank.detach().cpu().clone(), "ptr": int(bank.bank_ptr)}


def restore_bank(bank: nn.Module, saved: Mapping[str, Any] | None, key: str, writer: str = "this method") -> None:
    """Put :func:`bank_state`'s entries back; a missing or differently sized bank is one line naming ``key``."""
    if saved is None:
        raise CheckpointError(f"checkpoint has no {key!r}: it was not written by {writer}")
    if tuple(saved["bank"].shape) != tuple(bank.bank.shape):
        raise CheckpointError(f"checkpoint {key} has shape {tuple(saved['bank'].shape)}, this model expects "
                              f"{tuple(bank.bank.shape)} (queue_size or proj_out_dim differ)")
    with torch.no_grad():
        bank.bank.copy_(saved["bank"].to(bank.bank.device))
        bank.bank_ptr.fill_(int(saved["ptr"]))


#: why the queue is a whole number of batches
_QUEUE_WHY = "so that every queue slot is overwritten by a real key"

#: Odd stride between the seeds of consecutive steps' key permutations.
_PERMUTATION_STRIDE = 7919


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
            (on by default, as in SimCLR's code and MoCo v3; lightly's
            ``MoCoProjectionHead(batch_norm=True)``). It removes the component
            all embeddings of a batch share, which at a random initialization
            dominates them (pooled ReLU features of any two images are alike),
            so short runs from a random init do not nearly collapse. The paper
            describes its head as two fully-connected layers with ReLU and no
            BatchNorm: ``proj_batch_norm=False`` (``--protocol paper``).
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

    @classmethod
    def check_arguments(cls, args: Mapping[str, Any]) -> None:
        """The base's checks, then the queue's, the key encoder's and the head's (see the base)."""
        super().check_arguments(args)  # every declared rule, the queue's multiple of the batch included
        batch, bn_splits = args["batch_size"], args["bn_splits"]
        check_multiple("batch_size", batch, "bn_splits", bn_splits)
        if args["proj_batch_norm"] and batch // bn_splits < 2:
            raise ConfigError(f"proj_batch_norm needs at least 2 images per BatchNorm group, got batch_size "
                              f"{batch} in {bn_splits} group(s): raise batch_size, lower bn_splits "
                              "or set proj_batch_norm false")

    def __init__(
        self,
        queue_size: Annotated[int, Bound(ge=1), MultipleOf("batch_size", _QUEUE_WHY)] = 16384,
        temperature: Annotated[float, Bound(gt=0)] = 0.07,
        key_momentum: Annotated[float, Bound(ge=0, le=1)] = 0.999,
        momentum_schedule: Literal["constant", "cosine"] = "constant",
        proj_hidden_dim: Annotated[int, Bound(ge=1)] = 2048,
        proj_out_dim: Annotated[int, Bound(ge=1)] = 128,
        proj_batch_norm: bool = True,
        shuffle_bn: bool = True,
        bn_splits: Annotated[int, Bound(ge=1)] = 1,
        **base: Any,
    ) -> None:
        super().__init__(**base)  # checks every argument first (check_arguments)
        self.queue_size = queue_size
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

    def _grouped(self, encoder: Callable[[torch.Tensor], Any], x: torch.Tensor) -> Any:
        """``encoder`` over ``bn_splits`` groups of the batch, each with its own BatchNorm statistics.

        An encoder may return a tensor or a tuple of tensors (DenseCL's global,
        location and dense outputs); each output is concatenated over the groups.
        """
        splits = self._splits()
        if splits == 1 or x.shape[0] % splits:
            return encoder(x)
        parts = [encoder(chunk) for chunk in x.chunk(splits)]
        if isinstance(parts[0], tuple):
            return tuple(torch.cat(outputs) for outputs in zip(*parts))
        return torch.cat(parts)

    def query_forward(self, x: torch.Tensor) -> Any:
        """The query encoder's output(s) for one BatchNorm group (a subclass with more heads overrides both)."""
        return self.projection_head(self.backbone(x))

    def key_forward(self, x: torch.Tensor) -> Any:
        """The key encoder's output(s) for one BatchNorm group, the momentum twin of :meth:`query_forward`."""
        return self.projection_head_momentum(self.backbone_momentum(x))

    def encode_query(self, query: torch.Tensor) -> Any:
        return self._grouped(self.query_forward, query)

    def _key_permutation(self, n: int, device: torch.device) -> torch.Tensor:
        """The single-device key shuffle, drawn from its own generator.

        The global torch generator's state depends on whether augmentations ran
        in the main process (``num_workers=0``) or in workers, and BatchNorm
        sums the batch in its order, so drawing from it would make the weights
        depend on the worker count. A generator seeded by the run's seed and the
        step gives the same permutation for any worker count and after a resume.
        """
        seed = (torch.initial_seed() + _PERMUTATION_STRIDE * int(self.global_step)) % 2**63
        generator = torch.Generator().manual_seed(seed)
        return torch.randperm(n, generator=generator).to(device)

    @torch.no_grad()
    def encode_key(self, key: torch.Tensor) -> Any:
        distributed = self._distributed()
        if self.hparams.shuffle_bn and distributed:
            key, shuffle = batch_shuffle(key, distributed=True)
        elif self.hparams.shuffle_bn:
            shuffle = self._key_permutation(key.shape[0], key.device)
            key = key[shuffle]
        out = self._grouped(self.key_forward, key)
        if self.hparams.shuffle_bn:
            if isinstance(out, tuple):
                return tuple(batch_unshuffle(t, shuffle, distributed=distributed) for t in out)
            out = batch_unshuffle(out, shuffle, distributed=distributed)
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The query embedding (projection-head output) of images ``x``, like lightly's MoCo examples."""
        if self.hparams.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.encode_query(x)

    def training_step(self, batch: Sequence[Any], batch_idx: int) -> torch.Tensor:
        """One MoCo step on ``(query, key)`` or lightly's ``((query, key), targets, filenames)``."""
        query, key = split_pair_batch(batch)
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
        similarities = self._similarities(q, k)  # before the loss: the queue *before* this batch enters it
        # InfoNCE over 16K negatives at tau = 0.07 is sensitive to rounding:
        # compute it in float32 even under bf16/fp16 autocast.
        with torch.autocast(device_type=q.device.type, enabled=False):
            loss = self.criterion(q.float(), k.float())
        world = self.trainer.world_size if self._trainer is not None else 1
        self.queue_filled.add_(q.shape[0] * world).clamp_(max=self.queue_size)
        if self._trainer is not None:
            self.log("train/loss", loss, prog_bar=True)
            self.log("train/momentum", m)
            for name, value in similarities.items():
                self.log(f"train/{name}", value)
            self.log("train/queue_filled", self.queue_filled.float() / self.queue_size)
            self.log_lr()
        return loss

    @torch.no_grad()
    def _similarities(self, q: torch.Tensor, k: torch.Tensor) -> dict[str, torch.Tensor]:
        """Mean cosine similarities of a step: query-positive, query-queue and query-query."""
        qn = nn.functional.normalize(q.detach(), dim=1)
        kn = nn.functional.normalize(k, dim=1)
        pos = (qn * kn).sum(dim=1).mean()
        neg = (qn @ self.queue.T).mean()
        # Queries against each other: a collapse shows here even while the
        # queue's stale keys (from older key encoders) still look far away.
        b = qn.shape[0]
        batch_sim = ((qn @ qn.T).sum() - b) / max(b * (b - 1), 1)
        return {"pos_sim": pos, "neg_sim": neg, "batch_sim": batch_sim}

    def on_train_start(self) -> None:
        world = self.trainer.world_size
        if self.hparams.shuffle_bn and world == 1 and int(self.hparams.bn_splits) == 1:
            # one BatchNorm over the whole key batch sees the same statistics in any order
            warnings.warn("shuffle_bn on one device with bn_splits 1 does nothing: set model.bn_splits (e.g. 8 for "
                          "groups of 8) to emulate it, or train on several devices", UserWarning, stacklevel=2)
        check_multiple("queue_size", self.queue_size, "the global batch", self.batch_size * world,
                       f"({self.batch_size} x {world} processes)")

    # lightly's memory bank is a non-persistent buffer, so it is not in the
    # state_dict: carry it in the checkpoint ourselves so a resumed run
    # continues with exactly the same negatives.
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_save_checkpoint(checkpoint)
        checkpoint["grmc_queue"] = bank_state(self.criterion.memory_bank)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_load_checkpoint(checkpoint)
        restore_bank(self.criterion.memory_bank, checkpoint.get("grmc_queue"), "grmc_queue",
                     writer="a MoCo-style grmc_plugin method")
