"""The ``finetune.model`` section of ``grmc benchmark`` and ``grmc demo``: DepthModel's own arguments.

Every cell fine-tunes a :class:`~grmc_plugin.depth.DepthModel`. The grid sets
the arguments that make one cell unlike another (``encoder``, ``arch``,
``head``, ``freeze_encoder``, each held by a setting of its own); every other
constructor argument (``lr``, ``fused_adam``, ``lr_schedule``,
``decoder_width``, ``encoder_lr_scale``, ``loss``, ...) is a key of the
section, as in the ``model:`` section of a ``grmc finetune`` config, and
DepthModel's own annotations check its value. The section is the fine-tuning
counterpart of ``pretrain.model`` (:mod:`~grmc_plugin.experiments.method_view`).

Example::

    >>> finetune_arguments({"fused_adam": True, "decoder_width": 0.5, "loss": None}, frozen=False)
    {'fused_adam': True}
    >>> finetune_arguments({"encoder_lr_scale": 0.1}, frozen=True), finetune_value({}, "decoder_width")
    ({}, 0.5)
    >>> cell_arguments({"fused_adam": True}, frozen=False)
    {'lr': 0.0001, 'fused_adam': True}
"""

from __future__ import annotations

import functools
import inspect
from typing import Any, Callable, Mapping

from grmc_plugin.declared import check_values, declarations
from grmc_plugin.depth import DepthModel
from grmc_plugin.errors import ConfigError

__all__ = ["check_finetune_section", "finetune_arguments", "finetune_value", "cell_arguments"]


@functools.lru_cache(maxsize=1)
def _defaults() -> dict[str, Any]:
    """DepthModel's keyword arguments and their defaults."""
    params = inspect.signature(DepthModel.__init__).parameters.values()
    return {p.name: p.default for p in params if p.name != "self" and p.kind is not p.VAR_KEYWORD}


def check_finetune_section(section: Mapping[str, Any], name: Callable[[str], str],
                           budget: Mapping[str, str], tied: bool = True) -> None:
    """A one-line :class:`ConfigError` for a ``finetune.model`` key DepthModel does not take, or a bad value.

    ``name(key)`` is how the error names the key (a flag, or
    ``finetune.model.<key>``); ``budget`` maps the arguments that the grid
    sets per cell to the setting that holds them (``{"head": "--heads"}``).
    ``tied=False`` checks each key alone, not the names and rules between
    keys (one layer of settings, whose other keys may come from another).
    """
    known = [k for k in _defaults() if k not in budget]
    for key, value in section.items():
        if key in budget:
            raise ConfigError(f"{name(key)}: each cell's {key} comes from {budget[key]}, not a finetune.model key")
        if key not in known:
            raise ConfigError(f"{name(key)}: DepthModel takes no {key!r} (finetune.model keys: {', '.join(known)})")
        if value is not None:
            check_values({key: value}, declarations(DepthModel), label=name)
    if not tied:
        return
    given = {k: v for k, v in section.items() if v is not None}
    try:  # the names (loss) and the rules between keys (min_depth < max_depth), before any cell runs
        DepthModel.check_arguments({**_defaults(), **given})
    except ConfigError as err:
        raise ConfigError(f"finetune.model: {err}") from None


def finetune_arguments(section: Mapping[str, Any], frozen: bool) -> dict[str, Any]:
    """The section's keys that a cell's DepthModel gets.

    A key set to ``None`` or to DepthModel's default is left out, so a cell's
    recorded config (what a rerun compares to resume it) is the same whether
    a default was written or not; a frozen encoder has no lr, so it gets no
    ``encoder_lr_scale``.
    """
    defaults = _defaults()
    return {k: v for k, v in section.items() if v is not None and not _same(v, defaults.get(k))
            and not (frozen and k == "encoder_lr_scale")}


def cell_arguments(section: Mapping[str, Any], frozen: bool) -> dict[str, Any]:
    """The section's part of a cell's DepthModel arguments: ``lr`` always (every cell records it), then
    :func:`finetune_arguments`."""
    return {"lr": float(finetune_value(section, "lr")),
            **{k: v for k, v in finetune_arguments(section, frozen).items() if k != "lr"}}


def finetune_value(section: Mapping[str, Any], key: str) -> Any:
    """What a cell's DepthModel runs with for ``key``: the section's value, or DepthModel's default."""
    value = section.get(key)
    return _defaults()[key] if value is None else value


def _same(value: Any, default: Any) -> bool:
    # True == 1 in Python: a bool equals only a bool default
    return isinstance(value, bool) == isinstance(default, bool) and value == default
