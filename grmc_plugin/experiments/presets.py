"""Presets and layered settings of ``grmc benchmark`` and ``grmc demo``.

A preset (``--profile cpu``, ``--quick``, ``--tiny``, the paper's NYU
settings) is a YAML file of settings keys in ``grmc_plugin/configs/presets/``,
named ``<command>_<preset>.yaml``. Every command resolves its settings in one
order, lowest first::

    the settings class's defaults < the preset < --config FILE < explicit flags < --set KEY=VALUE

A value the caller gave wins over the preset even when it equals the default:
the preset fills only the fields the caller did not pass (:func:`with_preset`),
so ``--profile cpu --seeds 0`` runs one seed. A *section* (a field the class
lists in ``SECTIONS``: ``pretrain`` and ``finetune``, partial ``grmc pretrain``
and ``grmc finetune`` configs) is a mapping that every layer updates key by
key at every depth, as ``grmc pretrain``'s ``--set model.queue_size=...``
updates its config: ``--set pretrain.model.queue_size=1024`` changes that key
and keeps the preset's others; a key set to ``null`` is left to the run's
default. A length given in steps replaces a lower layer's in epochs and the
other way round (:func:`apply_length_rule`).

Example::

    >>> sorted(load_preset("demo", "tiny"))[:3]
    ['finetune', 'input_size', 'labels']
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
           "merge_sections", "get_path", "flags_into_sections", "flag_values", "section_flag_label",
           "apply_length_rule"]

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
        sections = sections_of(cls)
        for key, value in preset.items():
            if key not in given and key not in sections:
                setattr(self, key, value)
        label = getattr(cls, "setting_label", lambda path: path)
        for key in sections:  # defaults < preset < the caller's, key by key
            caller = getattr(self, key) if key in given else None
            lower = merge_sections(key, _field_default(fields[key]), preset.get(key))
            apply_length_rule(lower, caller, label, key)
            setattr(self, key, merge_sections(key, lower, caller))
        for name in names:  # YAML, the command line and callers give lists: hold every sequence as a tuple
            if isinstance(getattr(self, name), list):
                setattr(self, name, tuple(getattr(self, name)))

    cls.__init__ = __init__  # type: ignore[method-assign]
    return cls


def sections_of(cls: type) -> tuple[str, ...]:
    """The fields of ``cls`` that layer key by key (its ``SECTIONS``)."""
    return tuple(getattr(cls, "SECTIONS", ()))


def merge_sections(name: str, *layers: Mapping[str, Any] | None) -> dict[str, Any]:
    """One section from its layers, lowest first: later keys win, and a mapping merges into a mapping key by key.

    So ``{"trainer": {"max_steps": 9}}`` over a preset's ``trainer`` keeps its
    other keys. A ``None`` value stays, so that it keeps overriding the layers
    below when the settings are copied; it means "not given" to the run (its default).
    """
    merged: dict[str, Any] = {}
    for layer in layers:
        if layer is None:
            continue
        if not isinstance(layer, Mapping) or not all(isinstance(k, str) for k in layer):
            raise ConfigError(f"{name} must be a mapping of names to values, got {layer!r}")
        for key, value in layer.items():
            below = merged.get(key)
            if isinstance(value, Mapping):
                merged[key] = merge_sections(f"{name}.{key}", below if isinstance(below, Mapping) else None, value)
            else:
                merged[key] = value
    return merged


def get_path(section: Mapping[str, Any], path: str) -> Any:
    """The value at a dotted ``path`` of nested mappings (``"trainer.max_steps"``), or ``None`` where there is none."""
    value: Any = section
    for key in path.split("."):
        if not isinstance(value, Mapping):
            return None
        value = value.get(key)
    return value


def _at_path(path: str, value: Any) -> dict[str, Any]:
    """``"trainer.max_steps", 9`` -> ``{"trainer": {"max_steps": 9}}``."""
    head, _, rest = path.partition(".")
    return {head: _at_path(rest, value) if rest else value}


def flags_into_sections(flags: Mapping[str, Any], section_flags: Mapping[str, tuple[str, ...]]) -> dict[str, Any]:
    """Parsed flags with each section key's flag moved to the dotted paths it sets.

    ``section_flags`` maps a flag's dest to the paths it sets
    (``{"pretrain_steps": ("pretrain.trainer.max_steps",)}``; one flag may set several).
    """
    given = {path: flags[dest] for dest, paths in section_flags.items() if dest in flags for path in paths}
    sections = {path.partition(".")[0] for paths in section_flags.values() for path in paths}
    return {**{k: v for k, v in flags.items() if k not in section_flags}, **_nest(given, sorted(sections))}


def flag_values(settings: Any, section_flags: Mapping[str, tuple[str, ...]],
                unset: Callable[[str], Any] = lambda path: None) -> dict[str, Any]:
    """``settings`` as its flags name it: its fields, and each section key that has a flag (by the flag's dest).

    A flag reads the first path it sets; where the section holds nothing (or
    ``None``) there, it is ``unset(path)``: what the run gets.
    """
    plain = dataclasses.asdict(settings)

    def value(path: str) -> Any:
        given = get_path(plain, path)
        return unset(path) if given is None else given

    return {**plain, **{dest: value(paths[0]) for dest, paths in section_flags.items()}}


def section_flag_label(section_flags: Mapping[str, tuple[str, ...]]) -> Callable[[str], str]:
    """How an error names a section key: the flag that sets its dotted path (``--pretrain-steps``), or the path."""
    flags = {path: "--" + dest.replace("_", "-") for dest, paths in section_flags.items() for path in paths}
    return lambda path: flags.get(path, path)


def apply_length_rule(lower: dict[str, Any], caller: Mapping[str, Any] | None, label: Callable[[str], str],
                      section: str) -> None:
    """A run's length given in steps (epochs) by the caller replaces the lower layers' in epochs (steps).

    In ``section``'s ``trainer``: ``max_steps`` and ``max_epochs`` are
    alternatives, and ``min_steps`` (the floor of a length in epochs) goes
    with ``max_epochs``. Both given by one caller is an error naming them.
    """
    given = get_path(caller or {}, "trainer") or {}
    steps, epochs = given.get("max_steps") is not None, given.get("max_epochs") is not None
    if steps and epochs:
        raise ConfigError(f"give {label(f'{section}.trainer.max_steps')} or "
                          f"{label(f'{section}.trainer.max_epochs')}, not both")
    trainer = lower.get("trainer")
    if not isinstance(trainer, dict) or not (steps or epochs):
        return
    dropped = ("max_epochs", "min_steps") if steps else ("max_steps",)
    lower["trainer"] = {**trainer, **{key: None for key in dropped if key in trainer}}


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

    Every key is checked against ``cls``' fields and their annotations, and
    each section key by the class's ``check_layer`` (so an error names the
    file it is in); the preset comes below all of them when the settings are resolved.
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
            if key not in sections:
                values[key] = value
                continue
            values[key] = merge_sections(f"{source}: {command}.{key}", values.get(key), value)
            try:
                getattr(cls, "check_layer", lambda layer: None)({key: value})
            except ConfigError as err:  # a flag names itself; a file or --set is named
                raise ConfigError(str(err) if layer is flags else f"{source}: {err}") from None
    return values


def _nest(sets: dict[str, Any], sections: Sequence[str]) -> dict[str, Any]:
    """``{"pretrain.model.queue_size": 1024}`` -> ``{"pretrain": {"model": {"queue_size": 1024}}}`` (sections only)."""
    out: dict[str, Any] = {}
    for key, value in sets.items():
        head, dot, rest = key.partition(".")
        if dot and head in sections and rest:
            out[head] = merge_sections(head, out.get(head), _at_path(rest, value))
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
