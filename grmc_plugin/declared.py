"""Constraints declared next to the field they constrain: type, bounds, choices, "a multiple of".

A config dataclass field or a method's constructor argument states its rule
in its annotation, once::

    lr: Annotated[float, Bound(ge=0)] = 0.015
    lr_schedule: Literal["cosine", "step", "constant"] = "cosine"
    queue_size: Annotated[int, Bound(ge=1), MultipleOf("batch_size")] = 16384

:func:`check_values` enforces every declaration of a mapping of values with a
one-line :class:`~grmc_plugin.errors.ConfigError` that names the key. The
config loader calls it on each YAML section, a method's constructor on its
arguments (:meth:`~grmc_plugin.methods.base.PretrainMethod.check_arguments`),
the CLI takes its choices from :func:`choices`, and the test that walks every
key (tests/test_config_values.py) derives its out-of-range values from
:func:`declarations`. Rules that tie several values together in other ways
(``low <= high``, a crop range) stay in the class's own check.

    >>> from typing import Annotated, Literal
    >>> class Sgd:
    ...     def __init__(self, lr: Annotated[float, Bound(ge=0)] = 0.1,
    ...                  schedule: Literal["cosine", "constant"] = "cosine") -> None: ...
    >>> check_values({"lr": -1.0}, declarations(Sgd))
    Traceback (most recent call last):
    ...
    grmc_plugin.errors.ConfigError: lr must be a number >= 0, got -1.0
    >>> check_values({"schedule": "step"}, declarations(Sgd), "model", "run.yaml")
    Traceback (most recent call last):
    ...
    grmc_plugin.errors.ConfigError: run.yaml: model.schedule must be one of 'cosine', 'constant', got 'step'
"""

from __future__ import annotations

import collections.abc
import dataclasses
import math
import os
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Callable, Mapping

from grmc_plugin.errors import ConfigError

__all__ = ["Bound", "MultipleOf", "Declared", "declarations", "argument_types", "check_values", "choices",
           "Probability", "NonNegative", "Positive", "PositiveInt", "NonNegativeInt", "HueFraction"]


@dataclass(frozen=True)
class Bound:
    """A numeric value's range: ``ge`` / ``gt`` below, ``le`` / ``lt`` above (each optional); always finite."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    def holds(self, value: float) -> bool:
        return math.isfinite(value) and not (
            (self.ge is not None and value < self.ge) or (self.gt is not None and value <= self.gt)
            or (self.le is not None and value > self.le) or (self.lt is not None and value >= self.lt))

    def describe(self, integer: bool) -> str:
        """``"a positive integer"``, ``"in [0, 1)"``, ``"a number >= 0"``: how an error states the rule."""
        low = (f"[{_num(self.ge)}" if self.ge is not None else f"({_num(self.gt)}") if (
            self.ge is not None or self.gt is not None) else None
        high = (f"{_num(self.le)}]" if self.le is not None else f"{_num(self.lt)})") if (
            self.le is not None or self.lt is not None) else None
        if low and high:
            return f"{'an integer' if integer else 'a number'} in {low}, {high}"
        if integer and self.ge == 1:
            return "a positive integer"
        if not integer and self.gt == 0 and not high:
            return "a positive number"
        kind = "an integer" if integer else "a number"
        if low:
            return f"{kind} {'>=' if self.ge is not None else '>'} {_num(self.ge if self.ge is not None else self.gt)}"
        if high:
            return f"{kind} {'<=' if self.le is not None else '<'} {_num(self.le if self.le is not None else self.lt)}"
        return f"a finite {'integer' if integer else 'number'}"

    def above(self) -> float | None:
        """A value just above the upper bound (``None`` without one): what the key walk tries."""
        if self.le is not None:
            return self.le + (1 if float(self.le).is_integer() else 0.5)
        return self.lt if self.lt is not None else None


#: the declarations several arguments share, each written once
Probability = Annotated[float, Bound(ge=0, le=1)]
NonNegative = Annotated[float, Bound(ge=0)]
Positive = Annotated[float, Bound(gt=0)]
PositiveInt = Annotated[int, Bound(ge=1)]
NonNegativeInt = Annotated[int, Bound(ge=0)]
HueFraction = Annotated[float, Bound(ge=0, le=0.5)]  # a fraction of the hue circle


def _num(x: float | None) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


@dataclass(frozen=True)
class MultipleOf:
    """The value is a whole multiple of the value of another key of the same mapping (``why`` ends the error)."""

    key: str
    why: str = ""


@dataclass(frozen=True)
class Declared:
    """One key's declaration: its type (without the metadata), its bounds and the key it must be a multiple of."""

    hint: Any
    bounds: tuple[Bound, ...] = ()
    multiple_of: MultipleOf | None = None


def _hints(obj: Any) -> dict[str, Any]:
    try:
        return typing.get_type_hints(obj, include_extras=True) if obj is not None else {}
    except Exception:  # an annotation that cannot be evaluated: the constructor checks instead
        return {}


def _declared(hint: Any) -> Declared:
    if typing.get_origin(hint) is not typing.Annotated:
        return Declared(hint)
    base, *meta = typing.get_args(hint)
    bounds = tuple(m for m in meta if isinstance(m, Bound))
    multiple = next((m for m in meta if isinstance(m, MultipleOf)), None)
    return Declared(base, bounds, multiple)


def declarations(target: Any) -> dict[str, Declared]:
    """Each field of a dataclass, or each ``__init__`` argument along a class's MRO, with its declaration."""
    if dataclasses.is_dataclass(target):
        raw = _hints(target)
    else:
        raw = {}
        for klass in reversed(getattr(target, "__mro__", (target,))):
            if klass is not object:
                raw.update({k: v for k, v in _hints(getattr(klass, "__init__", None)).items() if k != "return"})
    return {name: _declared(hint) for name, hint in raw.items()}


def argument_types(target: Any) -> dict[str, Any]:
    """The plain types of :func:`declarations` (the metadata stripped)."""
    return {name: d.hint for name, d in declarations(target).items()}


def choices(target: Any, key: str) -> list[Any]:
    """The values a ``Literal`` field (or argument) allows: the CLI's ``choices=``."""
    hint = declarations(target)[key].hint
    args = [a for a in typing.get_args(hint) if a is not type(None)] if typing.get_origin(hint) in (
        typing.Union, types.UnionType) else [hint]
    return [v for a in args if typing.get_origin(a) is typing.Literal for v in typing.get_args(a)]


def check_values(values: Mapping[str, Any], declared: Mapping[str, Declared], section: str = "",
                 source: str = "", *, label: Callable[[str], str] | None = None, bounds: bool = True) -> None:
    """A one-line :class:`ConfigError` for the first value that breaks its declaration.

    ``section`` and ``source`` prefix the key as the user wrote it
    (``run.yaml: model.lr``), or ``label(key)`` names it (a command-line
    flag); keys without a declaration pass. ``bounds=False`` checks the types only.
    """
    where = f"{source}: " if source else ""

    def named(key: str) -> str:
        return where + (label(key) if label else f"{section}.{key}" if section else key)

    for key, value in values.items():
        decl = declared.get(key)
        if decl is None:
            continue
        name = named(key)
        if not _matches(value, decl.hint):
            raise ConfigError(f"{name} must be {_describe(decl.hint)}, got {value!r}")
        if not bounds or value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        for bound in decl.bounds:
            if not bound.holds(value):
                raise ConfigError(f"{name} must be {bound.describe(_integer(decl.hint))}, got {value!r}")
    for key, value in values.items():
        decl = declared.get(key)
        multiple = decl.multiple_of if decl is not None else None
        of = values.get(multiple.key) if multiple is not None else None
        if bounds and multiple is not None and isinstance(value, int) and isinstance(of, int) and of > 0 and value % of:
            raise ConfigError(f"{named(key)} ({value}) must be a multiple of {multiple.key} ({of})"
                              + (f" {multiple.why}" if multiple.why else ""))


def _integer(hint: Any) -> bool:
    """Whether a numeric annotation takes integers only (``int``, ``int | None``), not any number."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        return int in args and float not in args
    return hint is int


def _matches(value: Any, hint: Any) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any or hint is object:
        return True
    if origin is typing.Annotated:
        return _matches(value, args[0])
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is typing.Literal:
        return value in args
    if origin in (list, tuple, collections.abc.Sequence):
        if not isinstance(value, (list, tuple)):
            return False
        if origin is tuple and args and args[-1] is not Ellipsis:
            return len(value) == len(args) and all(_matches(v, a) for v, a in zip(value, args))
        return all(_matches(v, args[0]) for v in value) if args else True
    if origin in (dict, collections.abc.Mapping):
        return isinstance(value, dict)
    if isinstance(hint, type) and hint.__module__ in ("os", "pathlib"):  # os.PathLike, Path: a path string
        return isinstance(value, (str, os.PathLike))
    return True  # anything else: the constructor decides


def _describe(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        return _describe(args[0])
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (list, tuple, collections.abc.Sequence):
        plural = {int: "integers", float: "numbers", str: "strings", bool: "true/false values"}
        return f"a list of {plural.get(args[0], _describe(args[0])) if args else 'values'}"
    if origin in (dict, collections.abc.Mapping):
        return "a mapping of names to values"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", type(None): "null"}
    return names.get(hint, getattr(hint, "__name__", str(hint)))
