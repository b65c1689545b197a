"""Presets and layered settings of ``grmc benchmark`` and ``grmc demo``.

A preset (``--profile cpu``, ``--quick``, ``--tiny``, the paper's NYU
settings) is a YAML file of settings keys in ``grmc_plugin/configs/presets/``,
named ``<command>_<preset>.yaml``. Every command resolves its settings in one
order, lowest first::

    the settings class's defaults < the preset < --config FILE < explicit flags < --set KEY=VALUE

A value the caller gave wins over the preset even when it equals the default:
the preset fills only the fields the caller did not pass (:func:`with_preset`),
so ``--profile cpu --seeds 0`` runs one seed. A *section* (a field the class
lists in ``SECTIONS``, such as ``pretrain_model``) is a mapping that every
layer updates key by key, as ``grmc pretrain``'s ``--set model.queue_size=...``
updates its config: ``--set pretrain_model.queue_size=1024`` changes that key
and keeps the preset's others; a key set to ``null`` is left to the method's default.

Example::

    >>> sorted(load_preset("demo", "tiny"))[:3]
    ['finetune_batch_size', 'finetune_epochs', 'finetune_steps']
    >>> preset_names("benchmark")
    ['cpu', 'nyu', 'quick', 'synthetic']
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypeVar

import yaml

from grmc_plugin.config import load_yaml
from grmc_plugin.declared import check_values, declarations
from grmc_plugin.errors import ConfigError

__all__ = ["PRESET_DIR", "with_preset", "preset_names", "load_preset", "layered_values", "sections_of",
           "merge_sections", "flags_into_sections", "flag_values"]

#: where the preset files live (shipped with the package)
PRESET_DIR = Path(__file__).resolve().parents[1] / "configs" / "presets"

T = TypeVar("T")


def with_preset(cls: type[T]) -> type[T]:
    """Fill in a preset when a settings dataclass is built (applied after ``@dataclass``).

    The class's ``preset_values(given)`` returns the preset's values (plus any
    value a rule derives from what was given); every field the caller did not
    pass takes them, so the object holds the settings it will run with from
    the start. ``dataclasses.replace`` passes every field: a copy keeps the
    values it was made from, preset included.
    """
    init = cls.__init__
    fields = {f.name: f for f in dataclasses.fields(cls)}

    @functools.wraps(init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        names = list(fields)
        given = frozenset(names[:len(args)]) | frozenset(kwargs)
        preset = self.preset_values(given)
        unknown = sorted(set(preset) - set(names))
        if unknown:  # a preset file is ours: a stale key is a bug that must not pass silently
            raise ConfigError(f"preset: unknown key(s) {unknown}; valid keys: {', '.join(names)}")
        for key, value in preset.items():
            if key not in given:
                setattr(self, key, value)
        for key in sections_of(cls):  # defaults < preset < the caller's, key by key
            layers = [_field_default(fields[key]), preset.get(key), getattr(self, key) if key in given else None]
            setattr(self, key, merge_sections(key, *layers))
        for name in names:  # YAML, the command line and callers give lists: hold every sequence as a tuple
            if isinstance(getattr(self, name), list):
                setattr(self, name, tuple(getattr(self, name)))

    cls.__init__ = __init__  # type: ignore[method-assign]
    return cls


def sections_of(cls: type) -> tuple[str, ...]:
    """The fields of ``cls`` that layer key by key (its ``SECTIONS``)."""
    return tuple(getattr(cls, "SECTIONS", ()))


def merge_sections(name: str, *layers: Mapping[str, Any] | None) -> dict[str, Any]:
    """One section from its layers, lowest first: later keys win.

    A ``None`` value stays, so that it keeps overriding the layers below when
    the settings are copied; it means "not given" to the method (its default).
    """
    merged: dict[str, Any] = {}
    for layer in layers:
        if layer is None:
            continue
        if not isinstance(layer, Mapping) or not all(isinstance(k, str) for k in layer):
            raise ConfigError(f"{name} must be a mapping of names to values, got {layer!r}")
        merged.update(layer)
    return merged


def flags_into_sections(flags: Mapping[str, Any], section_flags: Mapping[str, tuple[str, str]]) -> dict[str, Any]:
    """Parsed flags with each section key's flag moved into its section.

    ``section_flags`` maps a flag's dest to the ``(section, key)`` it sets
    (``{"queue_size": ("pretrain_model", "queue_size")}``).
    """
    out = {k: v for k, v in flags.items() if k not in section_flags}
    for dest, (section, key) in section_flags.items():
        if dest in flags:
            out[section] = {**out.get(section, {}), key: flags[dest]}
    return out


def flag_values(settings: Any, section_flags: Mapping[str, tuple[str, str]],
                unset: Callable[[str, str], Any] = lambda section, key: None) -> dict[str, Any]:
    """``settings`` as its flags name it: its fields, and each section key that has a flag (by the flag's dest).

    A key the section does not hold (or holds as ``None``) is ``unset(section, key)``: what it runs with.
    """
    def value(section: str, key: str) -> Any:
        given = getattr(settings, section).get(key)
        return unset(section, key) if given is None else given

    return {**dataclasses.asdict(settings), **{dest: value(*where) for dest, where in section_flags.items()}}


def _field_default(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None if f.default is dataclasses.MISSING else f.default


def preset_names(command: str) -> list[str]:
    """The presets shipped for ``command`` (``benchmark`` or ``demo``)."""
    return sorted(p.stem[len(command) + 1:] for p in PRESET_DIR.glob(f"{command}_*.yaml"))


def load_preset(command: str, name: str) -> dict[str, Any]:
    """The settings of preset ``name`` of ``command``, as written in its YAML file."""
    path = PRESET_DIR / f"{command}_{name}.yaml"
    if not path.is_file():
        raise ConfigError(f"{command}: no preset {name!r} (presets: {', '.join(preset_names(command))})")
    return load_yaml(path)


def layered_values(cls: type, config: str | None, flags: Mapping[str, Any], sets: Sequence[str],
                   command: str) -> dict[str, Any]:
    """The keyword arguments of ``cls`` from ``--config FILE`` < explicit ``flags`` < ``--set KEY=VALUE``.

    Every key is checked against ``cls``' fields and their annotations; the
    preset comes below all of them when the settings are resolved.
    """
    names = [f.name for f in dataclasses.fields(cls)]
    sections = sections_of(cls)
    values: dict[str, Any] = {}
    layers: list[tuple[str, Mapping[str, Any]]] = []
    if config:
        layers.append((str(config), load_yaml(config)))
    layers.append(("command line", flags))
    layers.append(("--set", _nest(dict(_parse_set(text, command) for text in sets), sections)))
    for source, layer in layers:
        unknown = sorted(set(layer) - set(names))
        if unknown:
            raise ConfigError(f"{source}: unknown {command} setting(s) {unknown}; valid keys: {', '.join(names)}")
        # types only: the bounds are checked once the preset is in, by the class's validate()
        check_values(layer, declarations(cls), command, source, bounds=False)
        for key, value in layer.items():
            values[key] = merge_sections(f"{source}: {command}.{key}", values.get(key), value) if (
                key in sections) else value
    return values


def _nest(sets: dict[str, Any], sections: Sequence[str]) -> dict[str, Any]:
    """``{"pretrain_model.queue_size": 1024}`` -> ``{"pretrain_model": {"queue_size": 1024}}`` (sections only)."""
    out: dict[str, Any] = {}
    for key, value in sets.items():
        head, dot, rest = key.partition(".")
        if dot and head in sections and rest:
            out[head] = {**out.get(head, {}), rest: value}
        else:
            out[key] = value
    return out


def _parse_set(text: str, command: str) -> tuple[str, Any]:
    """``"seeds=[0, 1]"`` -> ``("seeds", [0, 1])`` (the value is read as YAML)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set {text!r} must look like KEY=VALUE (e.g. seeds=[0,1]); keys: grmc {command} "
                          "--print-config")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        value = raw
    return key.strip(), value
