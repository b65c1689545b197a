"""Label-fraction subsets for the data-efficiency experiments (1 / 3 / 5 / 10 % of the labels).

Every subset is a *prefix* of one seeded ordering of the samples, so for a fixed
seed the subsets are nested (1 % ⊂ 3 % ⊂ 5 % ⊂ 10 %) and comparisons across
fractions differ only by the added labels. The ordering is derived from a hash
of ``(seed, name)`` rather than from a random generator over positions: the same
names give the same subset regardless of the dataset's listing order and of
numpy's RNG implementation.

Example::

    >>> from grmc_plugin.data.labels import select_labeled_subset
    >>> small = select_labeled_subset(795, fraction=0.01, seed=0)
    >>> large = select_labeled_subset(795, fraction=0.10, seed=0)
    >>> len(small), len(large), set(small) <= set(large)
    (8, 80, True)
"""

from __future__ import annotations

import hashlib
import math
import os
from numbers import Integral, Real
from pathlib import Path
from typing import Any, Iterable, Sequence

from torch.utils.data import Dataset

from grmc_plugin.errors import ConfigError, DataFormatError
from grmc_plugin.io import atomic_write

__all__ = [
    "labeled_order",
    "num_labeled",
    "select_labeled_subset",
    "write_subset_file",
    "read_subset_file",
    "LabeledSubset",
    "labeled_subset",
    "subset_from_names",
    "dataset_names",
]

SUBSET_FILENAME = "labeled_subset.txt"


def _as_names(names_or_len: Sequence[str] | int) -> list[str]:
    if isinstance(names_or_len, bool):
        raise ConfigError(f"expected a number of samples or a list of names, got {names_or_len!r}")
    if isinstance(names_or_len, Integral):
        n = int(names_or_len)
        if n < 1:
            raise ConfigError(f"cannot select labels from {n} samples (the dataset is empty)")
        return [str(i) for i in range(n)]
    names = [str(x) for x in names_or_len]
    if not names:
        raise ConfigError("cannot select labels from an empty list of names")
    return names


def labeled_order(names_or_len: Sequence[str] | int, seed: int = 0) -> list[int]:
    """The full seeded ordering of positions; every labeled subset is a prefix of it."""
    names = _as_names(names_or_len)
    salt = f"{int(seed)}\x00".encode()
    keys = [hashlib.sha256(salt + n.encode("utf-8", "surrogatepass")).digest() for n in names]
    return sorted(range(len(names)), key=lambda i: (keys[i], i))


def num_labeled(n: int, *, fraction: float | None = None, num_labels: int | None = None) -> int:
    """How many samples a fraction (rounded, at least 1) or an absolute count gives out of ``n``."""
    if (fraction is None) == (num_labels is None):
        raise ConfigError("give exactly one of fraction (label fraction in (0, 1]) or num_labels (a count)")
    if fraction is not None:
        if isinstance(fraction, bool) or not isinstance(fraction, Real) or not math.isfinite(float(fraction)):
            raise ConfigError(f"label fraction must be a number in (0, 1], got {fraction!r}")
        f = float(fraction)
        if not 0.0 < f <= 1.0:
            hint = " (a percentage? 10 % is 0.1)" if 1.0 < f <= 100.0 else ""
            raise ConfigError(f"label fraction must be in (0, 1], got {fraction!r}{hint}")
        # The epsilon keeps e.g. 0.03 * 100 (= 3.0000000000000004) and 0.5 * 5 well-defined.
        return max(1, min(n, int(math.floor(f * n + 0.5 + 1e-9))))
    if isinstance(num_labels, bool) or not isinstance(num_labels, Integral):
        raise ConfigError(f"num_labels must be a whole number, got {num_labels!r}")
    k = int(num_labels)
    if not 1 <= k <= n:
        raise ConfigError(f"num_labels must be between 1 and the dataset size {n}, got {k}")
    return k


def select_labeled_subset(
    names_or_len: Sequence[str] | int,
    *,
    fraction: float | None = None,
    num_labels: int | None = None,
    seed: int = 0,
) -> list[int]:
    """Positions (ascending) of the labeled subset: a prefix of :func:`labeled_order`.

    Args:
        names_or_len: the sample names (preferred: the subset then follows the
            names, not their order) or the dataset length.
        fraction: label fraction in (0, 1]; rounded, at least one sample.
        num_labels: an absolute count in [1, N] instead of ``fraction``.
        seed: selects the ordering; subsets for the same seed are nested.
    """
    names = _as_names(names_or_len)
    k = num_labeled(len(names), fraction=fraction, num_labels=num_labels)
    return sorted(labeled_order(names, seed=seed)[:k])


def write_subset_file(path: str | os.PathLike, names: Iterable[str]) -> Path:
    """Atomically write the chosen sample names, one per line (so a run records its exact labels).

    ``path`` may be a run directory, in which case ``labeled_subset.txt`` is written inside it.
    """
    path = Path(path)
    if path.is_dir():
        path = path / SUBSET_FILENAME
    names = [str(n) for n in names]
    for n in names:
        if not n or n != n.strip() or "\n" in n or "\r" in n:
            raise ConfigError(f"sample name {n!r} cannot be written one-per-line (empty, padded or multi-line)")
    text = "".join(n + "\n" for n in names)
    return atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def read_subset_file(path: str | os.PathLike) -> list[str]:
    """Names written by :func:`write_subset_file` (``path`` may be the run directory)."""
    path = Path(path)
    if path.is_dir():
        path = path / SUBSET_FILENAME
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataFormatError(f"{path}: labeled-subset file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(f"{path}: unreadable labeled-subset file ({exc})") from None
    return [line.strip() for line in text.splitlines() if line.strip()]


def dataset_names(dataset: Any) -> list[str]:
    """Sample names of a dataset: its ``names`` attribute, else each item's ``"name"`` (slow)."""
    names = getattr(dataset, "names", None)
    if names is not None:
        return [str(n) for n in names]
    return [str(dataset[i]["name"]) for i in range(len(dataset))]


class LabeledSubset(Dataset):
    """A view of ``dataset`` at ``indices`` that keeps the sample names.

    Example::

        >>> base = [{"name": f"s{i}", "rgb": None} for i in range(10)]
        >>> sub = LabeledSubset(base, [1, 4])
        >>> len(sub), sub.names, sub[1]["name"]
        (2, ['s1', 's4'], 's4')
    """

    def __init__(self, dataset: Any, indices: Sequence[int]) -> None:
        n = len(dataset)
        self.dataset = dataset
        self.indices = [int(i) for i in indices]
        bad = [i for i in self.indices if not 0 <= i < n]
        if bad:
            raise ConfigError(f"subset indices {bad[:5]} are outside the dataset of {n} samples")
        all_names = dataset_names(dataset)
        self.names = [all_names[i] for i in self.indices]
        # Datasets expose evaluation metadata (e.g. eigen_crop); keep it visible through the view.
        self.eigen_crop = getattr(dataset, "eigen_crop", None)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> Any:
        return self.dataset[self.indices[index]]

    def write(self, path: str | os.PathLike) -> Path:
        """Record this subset's names (see :func:`write_subset_file`)."""
        return write_subset_file(path, self.names)

    def __repr__(self) -> str:
        return f"LabeledSubset(n={len(self)} of {len(self.dataset)})"


def labeled_subset(
    dataset: Any, *, fraction: float | None = None, num_labels: int | None = None, seed: int = 0
) -> LabeledSubset:
    """The labeled subset of ``dataset`` chosen by name (``--label-fraction``)."""
    names = dataset_names(dataset)
    if len(set(names)) != len(names):
        raise DataFormatError("dataset sample names are not unique; cannot choose a reproducible subset by name")
    return LabeledSubset(dataset, select_labeled_subset(names, fraction=fraction, num_labels=num_labels, seed=seed))


def subset_from_names(dataset: Any, names: Iterable[str], *, source: str = "subset file") -> LabeledSubset:
    """Rebuild a subset from recorded names (e.g. :func:`read_subset_file` when resuming a run)."""
    position = {n: i for i, n in enumerate(dataset_names(dataset))}
    names = list(names)
    missing = [n for n in names if n not in position]
    if missing:
        raise DataFormatError(
            f"{source}: {len(missing)} of {len(names)} recorded names are not in the dataset, e.g. {missing[:3]}"
        )
    return LabeledSubset(dataset, [position[n] for n in names])
