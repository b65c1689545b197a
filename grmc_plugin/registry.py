"""One registry class for everything the library looks up by name.

Methods, depth heads, depth losses and labeled data formats are each a
:class:`Registry`: a decorator registers a thing under a short name (timm's
``@register_model`` idea), ``get`` finds it with a one-line error listing the
names that exist, ``list`` filters with a shell pattern like
``timm.list_models("resnet*")``. Third-party packages add entries without
touching this library, in either of two ways:

- an entry point in their ``pyproject.toml``, loaded the first time a registry
  is asked for a name::

      [project.entry-points."grmc_plugin.methods"]
      my_method = "my_package.my_method"

- ``grmc --import my_package.my_method ...`` (or a plain ``import`` before
  calling the Python API).

The method registry::

    >>> from grmc_plugin.registry import register_method, get_method, list_methods
    >>> from grmc_plugin.methods.base import PretrainMethod
    >>> @register_method("my_method_doc")
    ... class MyMethod(PretrainMethod):
    ...     pass
    >>> get_method("my_method_doc") is MyMethod
    True
    >>> list_methods("my_method_d*")
    ['my_method_doc']
"""

from __future__ import annotations

import fnmatch
import importlib
import os
import sys
from importlib import metadata
from typing import Any, Callable, Generic, Iterator, TypeVar

from grmc_plugin.errors import ConfigError

__all__ = ["Registry", "UnknownNameError", "import_plugins", "register_method", "get_method", "list_methods",
           "is_method", "METHODS"]

T = TypeVar("T")


class UnknownNameError(ConfigError, KeyError):
    """A registry was asked for a name nobody registered."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


class Registry(Generic[T]):
    """Name -> object, filled by a decorator.

    ``kind`` names the thing in error messages ("method", "depth head");
    ``builtin`` is the module whose import registers the library's own
    entries (imported lazily, so registries carry no import cycles);
    ``entry_point_group`` is where third-party packages register theirs.

    Registering a second, different object under a taken name is an error: a
    silent override would make a config mean different things depending on
    import order. Re-registering the same qualified name (a module imported
    twice, as pytest's doctest runner does) replaces the entry.

        >>> reg = Registry("widget")
        >>> @reg.register("square")
        ... def square(x):
        ...     return x * x
        >>> reg.get("square")(3), reg.list(), "square" in reg
        (9, ['square'], True)
        >>> try:
        ...     reg.get("cube")
        ... except KeyError as err:  # also a ConfigError: the CLI prints it as one line
        ...     print(err)
        unknown widget 'cube'; registered: square
    """

    def __init__(self, kind: str, *, builtin: str | None = None, entry_point_group: str | None = None,
                 on_register: Callable[[str, T], None] | None = None) -> None:
        self.kind = kind
        self.builtin = builtin
        self.entry_point_group = entry_point_group
        self._on_register = on_register
        self._entries: dict[str, T] = {}
        self._loaded = False

    # -------------------------------------------------------------- registering
    def register(self, name: str, obj: T | None = None) -> Any:
        """``@registry.register(name)`` decorator, or ``registry.register(name, obj)``."""
        if not isinstance(name, str) or not name or name != name.strip():
            raise ValueError(f"{self.kind} name must be a non-empty string without surrounding spaces, got {name!r}")

        def decorator(thing: T) -> T:
            existing = self._entries.get(name)
            if existing is not None and existing is not thing and _qualified(existing) != _qualified(thing):
                raise ValueError(f"{self.kind} {name!r} is already registered by {_qualified(existing)}")
            self._entries[name] = thing
            if self._on_register is not None:
                self._on_register(name, thing)
            return thing

        return decorator if obj is None else decorator(obj)

    # -------------------------------------------------------------- looking up
    def _ensure_loaded(self) -> None:
        if self._loaded:
            return
        self._loaded = True  # before importing: builtin modules register through this registry
        if self.builtin:
            try:
                importlib.import_module(self.builtin)
            except BaseException:
                self._loaded = False
                raise
        if self.entry_point_group:
            for ep in metadata.entry_points(group=self.entry_point_group):
                try:
                    ep.load()
                except Exception as err:  # a broken plugin must not break every command
                    raise ConfigError(f"{self.kind} plugin {ep.name!r} ({ep.value}, entry point group "
                                      f"{self.entry_point_group!r}) failed to import: {err}") from err

    def get(self, name: str) -> T:
        """The object registered as ``name``; a one-line error listing the names otherwise."""
        self._ensure_loaded()
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise UnknownNameError(f"unknown {self.kind} {name!r}; registered: {', '.join(self.list()) or 'none'}") from None

    def list(self, pattern: str = "*") -> list[str]:
        """Sorted names matching the shell ``pattern`` (``"moco*"``)."""
        self._ensure_loaded()
        return sorted(n for n in self._entries if fnmatch.fnmatchcase(n, pattern))

    def items(self) -> list[tuple[str, T]]:
        self._ensure_loaded()
        return sorted(self._entries.items())

    def __contains__(self, name: object) -> bool:
        self._ensure_loaded()
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.list())

    def __len__(self) -> int:
        self._ensure_loaded()
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {len(self._entries)} entries)"


def _qualified(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def import_plugins(modules: list[str] | tuple[str, ...]) -> None:
    """Import user modules (``grmc --import``) so that their decorators run.

    A module that cannot be imported is a one-line :class:`ConfigError`. The
    current directory is searched last, so ``--import my_method`` finds
    ``./my_method.py`` the way ``python -m`` would.
    """
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception as err:
            raise ConfigError(f"--import {name}: {type(err).__name__}: {err}") from err
        if name not in _PLUGINS:
            _PLUGINS.append(name)


_PLUGINS: list[str] = []


def imported_plugins() -> list[str]:
    """The modules :func:`import_plugins` imported, in order (a worker process imports them again)."""
    return list(_PLUGINS)


# ======================================================================================
# methods
# ======================================================================================
def _name_method(name: str, cls: Any) -> None:
    cls.method_name = name


METHODS: Registry[type] = Registry("method", builtin="grmc_plugin.methods", entry_point_group="grmc_plugin.methods",
                                   on_register=_name_method)


def register_method(name: str) -> Callable[[type], type]:
    """Class decorator that makes a pretraining method discoverable under ``name``."""
    return METHODS.register(name)


def get_method(name: str) -> type:
    """The method class registered under ``name``."""
    return METHODS.get(name)


def is_method(name: str) -> bool:
    return name in METHODS


def list_methods(pattern: str = "*") -> list[str]:
    """Sorted names of the registered methods that match ``pattern``."""
    return METHODS.list(pattern)
