"""Where code runs and how it reports progress: the ``--device`` resolution and the one progress bar.

    >>> resolve_device("cpu"), accelerator_for("cpu")
    ('cpu', 'cpu')
    >>> progress_bar(10, "evaluate", enabled=False, iterable=[1, 2])
    [1, 2]
"""

from __future__ import annotations

import sys
from typing import Any, Iterable

import torch

from grmc_plugin.errors import ConfigError

__all__ = ["resolve_device", "accelerator_for", "progress_bar"]


def resolve_device(name: str) -> str:
    """A ``--device`` value as a torch device: ``"auto"`` is CUDA when torch sees a GPU, else CPU.

    Asking for ``"cuda"`` without one is a one-line error rather than a
    failure deep inside the first ``.to()``.
    """
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but torch sees no CUDA device")
    return name


def accelerator_for(device: str) -> str:
    """The Lightning ``accelerator`` for a ``--device`` value (``"auto"`` is left to Lightning)."""
    if device in ("cuda", "gpu"):
        resolve_device("cuda")  # the same error when there is no GPU
        return "gpu"
    return device  # "auto" or "cpu"


def progress_bar(total: int, desc: str, enabled: bool = True, iterable: Iterable | None = None) -> Any:
    """A tqdm bar on stderr over ``iterable`` (or a manual one, ``.update(n)``, without it).

    Disabled, or without tqdm, it is ``iterable`` itself (``None`` for a
    manual bar), so callers need no second code path.
    """
    if not enabled:
        return iterable
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm ships with Lightning
        return iterable
    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, dynamic_ncols=True)
