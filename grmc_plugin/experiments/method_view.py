"""What ``grmc benchmark`` and ``grmc demo`` ask of a pretraining method: one small interface, owned here.

A method class is a LightningModule first; the experiments need a few more
answers from it without building it. :func:`method_view` asks them through
optional class-level hooks, with the defaults below for every method that
defines none, so the method base carries no benchmark protocol:

* ``images_per_epoch(num_images, model) -> int``: images one epoch reads from
  an unlabeled set of ``num_images`` (default: all). A schedule given in epochs
  of the whole set converts through it for a method that trains on a subset.
* ``dataset_arguments(num_images) -> dict``: constructor arguments that follow
  the size of the unlabeled set (default: none).
* ``depth_encoder(weights) -> str | None``: the depth fine-tuner's ``encoder``
  spec that builds the initialization without a pretraining run (default:
  ``None``, the method is pretrained and exported first).

Which shared settings a method takes (``queue_size``, ``key_momentum``,
``bn_splits``, ``proj_batch_norm``) is read off its constructor
(:meth:`MethodView.takes`), and ``requires_training`` is the method's own
attribute, which ``grmc pretrain`` reads too.

Example::

    >>> view = method_view("exemplar")
    >>> view.images_per_epoch(50688, {}), view.dataset_arguments(16), view.takes("queue_size")
    (8000, {'num_exemplars': 16}, False)
    >>> method_view("grmc").takes("queue_size"), method_view("random").depth_encoder()
    (True, 'random')
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from grmc_plugin.methods.base import method_arguments
from grmc_plugin.registry import get_method

__all__ = ["MethodView", "method_view"]


@dataclass(frozen=True)
class MethodView:
    """A registered method as the experiments see it (see the module docstring for the hooks)."""

    name: str
    cls: type

    @property
    def requires_training(self) -> bool:
        return bool(getattr(self.cls, "requires_training", True))

    def takes(self, argument: str) -> bool:
        """Whether the method's constructor takes ``argument``."""
        return argument in method_arguments(self.cls)

    def images_per_epoch(self, num_images: int, model: Mapping[str, Any]) -> int:
        hook = getattr(self.cls, "images_per_epoch", None)
        return int(hook(num_images, model)) if hook is not None else int(num_images)

    def dataset_arguments(self, num_images: int) -> dict[str, Any]:
        hook = getattr(self.cls, "dataset_arguments", None)
        return dict(hook(num_images)) if hook is not None else {}

    def depth_encoder(self, weights: str | None = None) -> str | None:
        hook = getattr(self.cls, "depth_encoder", None)
        return hook(weights) if hook is not None else None


def method_view(name: str) -> MethodView:
    """The registered method ``name`` behind the experiments' interface."""
    return MethodView(name, get_method(name))
