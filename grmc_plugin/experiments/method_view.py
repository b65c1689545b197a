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
attribute, which ``grmc pretrain`` reads too. A grid's ``pretrain.model``
section (the ``model:`` keys of a ``grmc pretrain`` config) goes to each
method whose constructor takes the key (:meth:`MethodView.section_arguments`);
:func:`check_pretrain_section` refuses a key no method takes and a value its
declaration refuses, before any cell runs.

Example::

    >>> view = method_view("exemplar")
    >>> view.images_per_epoch(50688, {}), view.dataset_arguments(16), view.takes("queue_size")
    (8000, {'num_exemplars': 16}, False)
    >>> method_view("grmc").takes("queue_size"), method_view("random").depth_encoder()
    (True, 'random')
    >>> method_view("rotation").section_arguments({"queue_size": 512, "lr_step_gamma": 0.5})
    {'lr_step_gamma': 0.5}
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

from grmc_plugin.declared import check_values, declarations
from grmc_plugin.errors import ConfigError
from grmc_plugin.methods.base import method_arguments
from grmc_plugin.registry import get_method, list_methods

__all__ = ["MethodView", "method_view", "check_pretrain_section"]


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

    def section_arguments(self, section: Mapping[str, Any]) -> dict[str, Any]:
        """The keys of a ``pretrain.model`` section that the method's constructor takes (``None``: its default)."""
        return {k: v for k, v in section.items() if v is not None and self.takes(k)}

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


def check_pretrain_section(section: Mapping[str, Any], name: Callable[[str], str],
                           budget: Mapping[str, str]) -> None:
    """A one-line :class:`ConfigError` for a ``pretrain.model`` key that no method takes, or a bad value.

    ``name(key)`` is how the error names the key (a flag, or
    ``pretrain.model.<key>``). ``budget`` maps the constructor arguments
    that the grid gives every method alike to the setting that holds them
    (``{"input_size": "--input-size"}``): they have that one home,
    never the section. A value is checked against the declaration of
    the first registered method that takes it; rules that tie it to other
    arguments (a queue that is a multiple of the batch) are each method's
    :meth:`~grmc_plugin.methods.base.PretrainMethod.check_arguments`, which
    the grid calls for the methods it pretrains.
    """
    trained = [v for v in map(method_view, list_methods()) if v.requires_training]
    for key, value in section.items():
        if key in budget:
            raise ConfigError(f"{name(key)}: every method gets the same {key}; set {budget[key]}, "
                              "not a pretrain.model key")
        takers = [v for v in trained if v.takes(key)]
        if not takers:
            raise ConfigError(f"{name(key)}: no registered pretraining method takes {key!r} "
                              f"(methods: {', '.join(v.name for v in trained)})")
        if value is not None:
            check_values({key: value}, declarations(takers[0].cls), label=name)
