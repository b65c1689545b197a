"""What the dense methods (``densecl``, ``vicregl``, ``detcon``) share around lightly's multi-view transforms.

* :func:`numpy_seeded_by_torch`: lightly's blur and solarization draw from
  numpy's global RNG; seeding it from torch's makes a view a function of
  torch's RNG alone, which the loader seeds per item (as ``moco`` does).
* :func:`follow_aspect`: every ``RandomResizedCrop`` inside a (nested) lightly
  transform gets an aspect-ratio range centred on W/H, so a 48x64 or 480x640
  view is not squashed from a square crop (``moco``'s ``keep_aspect``).

Each method declares its arguments' types and bounds in its constructor's
annotations (:mod:`grmc_plugin.declared`), lightly's names and defaults.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Annotated, Any, Iterator, Sequence

import numpy as np
import torch
from torchvision.transforms import v2 as T

from grmc_plugin.declared import Bound
from grmc_plugin.transforms import target_ratio

__all__ = ["numpy_seeded_by_torch", "follow_aspect", "Fraction", "JitterStrength"]

#: a weight or fraction in [0, 1] (a loss weight, a crop's area fraction)
Fraction = Annotated[float, Bound(ge=0, le=1)]
#: lightly's ``cj_strength`` where the method exposes no ``cj_hue``: the hue jitter is 0.2 x it,
#: and torchvision takes at most half the hue circle
JitterStrength = Annotated[float, Bound(ge=0, le=2.5)]


@contextmanager
def numpy_seeded_by_torch() -> Iterator[None]:
    """numpy's global RNG seeded from torch's for the block, and restored after it."""
    state = np.random.get_state()
    np.random.seed(int(torch.randint(0, 2**32 - 1, ())))
    try:
        yield
    finally:
        np.random.set_state(state)


def _is_crop(step: Any) -> bool:
    return isinstance(step, T.RandomResizedCrop) or type(step).__name__ == "RandomResizedCrop"


def follow_aspect(transform: Any, size: Sequence[int]) -> int:
    """Replace every ``RandomResizedCrop`` in ``transform``'s tree by one with the W/H aspect range; how many.

    The tree is walked through the ``transforms`` / ``transform`` / ``tr``
    attributes lightly's multi-view transforms and torchvision's ``Compose``
    use; only crops held in lists can be replaced (all of lightly 1.6's are).

        >>> from lightly.transforms import DetConSTransform
        >>> t = DetConSTransform(grid_size=(2, 2), input_size=(48, 64))
        >>> follow_aspect(t, (48, 64)), t.transforms[0].transforms[1].tr.transforms[0].ratio
        (2, (1.0, 1.7777777777777777))
    """
    ratio = target_ratio((int(size[0]), int(size[1])))
    seen: set[int] = set()
    stack, replaced = [transform], 0
    while stack:
        node = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        for attr in ("transforms", "transform", "tr"):
            child = getattr(node, attr, None)
            if isinstance(child, list):
                for i, step in enumerate(child):
                    if _is_crop(step):
                        # v2's crop precomputes log(ratio) in __init__: build a new one, not edit .ratio
                        child[i] = type(step)(step.size, scale=step.scale, ratio=ratio,
                                              interpolation=step.interpolation, antialias=True)
                        replaced += 1
                    else:
                        stack.append(step)
            elif isinstance(child, tuple):
                stack.extend(child)
            elif child is not None:
                stack.append(child)
    return replaced
