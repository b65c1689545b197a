"""Data order and augmentation randomness that survive a kill and a resume.

A resumed run must see exactly the batches, and exactly the random crops,
the uninterrupted run would have seen. So nothing random about the data
depends on process state: :class:`ResumableSampler` draws each epoch's
permutation from ``(seed, epoch)`` and yields ``(index, item_seed)``;
:class:`SeededDataset` runs ``dataset[index]`` under ``item_seed``, and
:class:`SeededCollate` runs the collate function (where the pretraining
augmentations happen) under a seed derived from the batch's item seeds. The
result is also independent of the number of DataLoader workers.

Example::

    >>> from grmc_plugin.data.sampling import ResumableSampler
    >>> s = ResumableSampler(10, seed=0, batch_size=4)
    >>> s.set_epoch(1); first = list(s)
    >>> s.resume(epoch=1, batches_done=1); list(s) == first[4:]
    True
"""

from __future__ import annotations

import hashlib
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

import torch
from torch.utils.data import Dataset, Sampler

__all__ = ["ResumableSampler", "SeededDataset", "SeededCollate", "SeededItem", "seeded", "derive_seed"]


def derive_seed(*parts: int) -> int:
    """A 63-bit seed from integers (stable across processes and Python versions)."""
    digest = hashlib.blake2b(",".join(str(int(p)) for p in parts).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Run a block with torch's CPU RNG seeded, restoring the outer state afterwards."""
    with torch.random.fork_rng(devices=[]):
        # the CPU generator alone, as torch.manual_seed seeds it: torch.manual_seed also seeds every
        # accelerator's generator (which fork_rng(devices=[]) does not restore) and, without one, formats
        # a stack trace per lazy call: ~2 ms per image, 7 % of a CPU pretraining step
        torch.default_generator.manual_seed(seed)
        yield


@dataclass
class SeededItem:
    item: Any
    seed: int


def _dist() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class ResumableSampler(Sampler):
    """Seeded per-epoch order, sharded across DDP ranks, able to resume mid-epoch.

    Yields ``(index, item_seed)``. ``len()`` is the full epoch (per rank), so
    Lightning's step counting does not change on resume; a resumed epoch
    simply ends earlier.
    """

    def __init__(self, num_items: int, seed: int = 0, batch_size: int = 1, shuffle: bool = True) -> None:
        self.num_items, self.seed, self.batch_size, self.shuffle = int(num_items), int(seed), int(batch_size), shuffle
        self.epoch = 0
        self._resume: tuple[int, int] | None = None

    def set_epoch(self, epoch: int) -> None:  # Lightning calls this before every epoch
        self.epoch = int(epoch)

    def resume(self, epoch: int, batches_done: int) -> None:
        self._resume = (int(epoch), int(batches_done))

    def _order(self) -> list[int]:
        if not self.shuffle:
            return list(range(self.num_items))
        g = torch.Generator().manual_seed(derive_seed(self.seed, self.epoch))
        return torch.randperm(self.num_items, generator=g).tolist()

    def __iter__(self) -> Iterator[tuple[int, int]]:
        rank, world = _dist()
        order = self._order()
        usable = (len(order) // world) * world  # every rank gets the same number of items
        positions = list(range(rank, usable, world))
        skip = 0
        if self._resume is not None and self._resume[0] == self.epoch:
            skip = self._resume[1] * self.batch_size
            self._resume = None
        for pos in positions[skip:]:
            yield order[pos], derive_seed(self.seed, self.epoch, pos)

    def __len__(self) -> int:
        _, world = _dist()
        return self.num_items // world

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "seed": self.seed}


class SeededDataset(Dataset):
    """``dataset[index]`` under the sampler's item seed (fine-tuning transforms run here)."""

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getattr__(self, name: str) -> Any:
        # Keep the wrapped dataset's metadata (names, bad_files, describe, ...) reachable.
        if name == "dataset":
            raise AttributeError(name)
        return getattr(self.dataset, name)

    def __getitem__(self, key: Any) -> SeededItem:
        index, seed = key if isinstance(key, tuple) else (key, derive_seed(key))
        with seeded(seed):
            return SeededItem(self.dataset[index], seed)


class SeededCollate:
    """Run ``collate_fn`` on the unwrapped items under a seed derived from their item seeds."""

    def __init__(self, collate_fn: Callable[[list[Any]], Any]) -> None:
        self.collate_fn = collate_fn

    def __call__(self, batch: Sequence[Any]) -> Any:
        items = [b.item if isinstance(b, SeededItem) else b for b in batch]
        seeds = [b.seed for b in batch if isinstance(b, SeededItem)]
        if not seeds:
            return self.collate_fn(items)
        with seeded(derive_seed(*seeds)):
            return self.collate_fn(items)
