"""The ``pretrain`` and ``finetune`` sections of ``grmc benchmark`` and ``grmc demo``.

Each is a partial ``grmc pretrain`` / ``grmc finetune`` config (docs/configs.md)
that every cell of the grid shares: the keys mean what they mean there, and the
config classes that declare them (:class:`~grmc_plugin.config.TrainerConfig`,
:class:`~grmc_plugin.config.DataConfig`, ...) check their values. ``model`` holds
the method's or DepthModel's arguments (checked by
:mod:`~grmc_plugin.experiments.method_view` and
:mod:`~grmc_plugin.experiments.finetune_view`); the other subsections hold the
keys a grid reads, which each settings class lists in a *layout*
(``{"trainer": ("max_steps", "max_epochs"), ...}``). The grid sets the rest of a
cell's config itself (run directory, seed, device, data path, label subset).

Example::

    >>> section = {"trainer": {"max_epochs": 20, "min_steps": 150}, "data": {"batch_size": 8}}
    >>> check_stage(section, "finetune", {"trainer": ("max_steps", "max_epochs", "min_steps"),
    ...                                   "data": ("batch_size",)}, label=str)
    >>> stage_value(section, "finetune", "trainer.max_epochs"), stage_value(section, "finetune", "data.num_workers")
    (20, 2)
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping, Sequence

from grmc_plugin.config import FinetuneConfig, PretrainConfig
from grmc_plugin.declared import check_values, declarations
from grmc_plugin.errors import ConfigError
from grmc_plugin.experiments.finetune_view import check_finetune_section
from grmc_plugin.experiments.method_view import check_pretrain_section
from grmc_plugin.experiments.presets import get_path

__all__ = ["STAGE_CONFIGS", "check_sections", "check_stage", "stage_value"]

#: the run config each section is a part of
STAGE_CONFIGS = {"pretrain": PretrainConfig, "finetune": FinetuneConfig}


@functools.lru_cache(maxsize=None)
def _default_part(stage: str, sub: str) -> Any:
    """The default ``sub`` section (a dataclass) of ``stage``'s run config: fine-tuning's trainer trains 20 epochs."""
    return getattr(STAGE_CONFIGS[stage](), sub)


def check_sections(settings: Any, layouts: Mapping[str, Mapping[str, Sequence[str]]],
                   budgets: Mapping[str, Mapping[str, str]], label: Callable[[str], str], tied: bool = True) -> None:
    """Check the ``pretrain`` and ``finetune`` sections of ``settings`` (a settings object or one layer's mapping).

    ``layouts[stage]`` lists the keys the grid reads beside ``model``;
    ``budgets[stage]`` the ``model`` arguments the grid sets itself, and the
    setting that holds each. ``tied=False`` checks each key alone (one
    layer of settings, whose other keys may come from another layer).
    """
    for stage in ("pretrain", "finetune"):
        section = settings.get(stage) if isinstance(settings, Mapping) else getattr(settings, stage)
        if section is None:
            continue
        check_stage(section, stage, layouts[stage], label, tied)
        model, name = get_path(section, "model") or {}, (lambda key, stage=stage: label(f"{stage}.model.{key}"))
        if stage == "pretrain":
            check_pretrain_section(model, name, budgets[stage])
        else:
            check_finetune_section(model, name, budgets[stage], tied)


def check_stage(section: Mapping[str, Any], stage: str, layout: Mapping[str, Sequence[str]],
                label: Callable[[str], str], tied: bool = True) -> None:
    """A one-line :class:`ConfigError` for a subsection or key the grid does not read, or a bad value.

    ``label(path)`` names a key in an error (its flag, or the dotted path
    ``finetune.trainer.max_epochs``). ``model`` is left to the method and
    DepthModel views; a ``max_steps`` must be a count (the grid has no
    unlimited run), and (``tied``) ``min_steps`` floors a length in epochs only.
    """
    if not isinstance(section, Mapping):
        raise ConfigError(f"{stage} must be a mapping of names to values, got {section!r}")
    subsections = ("model", *layout)
    for sub, keys in section.items():
        if sub not in subsections:
            raise ConfigError(f"{stage}.{sub}: not a subsection the grid reads ({stage}: {', '.join(subsections)})")
        if not isinstance(keys, Mapping):
            raise ConfigError(f"{stage}.{sub} must be a mapping of names to values, got {keys!r}")
        if sub == "model":
            continue
        for key, value in keys.items():
            if key not in layout[sub]:
                raise ConfigError(f"{label(f'{stage}.{sub}.{key}')}: the grid sets a cell's other {sub} keys "
                                  f"itself; {stage}.{sub} takes {', '.join(layout[sub])}")
            if value is not None:
                check_values({key: value}, declarations(type(_default_part(stage, sub))),
                             label=lambda k, sub=sub: label(f"{stage}.{sub}.{k}"))
    steps = get_path(section, "trainer.max_steps")
    if steps is not None and steps < 1:
        hint = f" (null: the length is {stage}.trainer.max_epochs)" if "max_epochs" in layout["trainer"] else ""
        raise ConfigError(f"{label(f'{stage}.trainer.max_steps')} must be at least 1, got {steps}{hint}")
    if tied and steps is not None and get_path(section, "trainer.min_steps") is not None:
        raise ConfigError(f"{label(f'{stage}.trainer.min_steps')} is the floor of a length in epochs: give "
                          f"{label(f'{stage}.trainer.max_epochs')} with it, not {label(f'{stage}.trainer.max_steps')}")


def stage_value(section: Mapping[str, Any], stage: str, path: str) -> Any:
    """What every cell runs with at ``path`` (``"data.batch_size"``): the section's value, or the run config's default."""
    value = get_path(section, path)
    if value is not None:
        return value
    sub, _, key = path.partition(".")
    return getattr(_default_part(stage, sub), key)

