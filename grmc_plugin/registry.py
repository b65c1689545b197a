"""Method registry, in the style of timm's ``@register_model``.

Every pretraining method (``grmc`` and the baselines) is a LightningModule
class registered under a short name. The CLI, the YAML configs and the
benchmark grid only ever refer to methods by that name, so a third-party
package can add a method without touching this library::

    >>> from grmc_plugin.registry import register_method, get_method
    >>> from grmc_plugin.methods.base import PretrainMethod
    >>> @register_method("my_method")
    ... class MyMethod(PretrainMethod):
    ...     ...
    >>> get_method("my_method") is MyMethod
    True
"""

from __future__ import annotations

from typing import Callable, TypeVar

__all__ = ["register_method", "get_method", "list_methods", "is_method"]

_METHODS: dict[str, type] = {}

T = TypeVar("T", bound=type)


def register_method(name: str) -> Callable[[T], T]:
    """Class decorator that makes a method discoverable under ``name``.

    Registering a second class under a name that is taken is an error: a
    silent override would make a config mean different things depending on
    import order.
    """
    if not isinstance(name, str) or not name or name != name.strip():
        raise ValueError(f"method name must be a non-empty string without surrounding spaces, got {name!r}")

    def decorator(cls: T) -> T:
        existing = _METHODS.get(name)
        if existing is not None and existing is not cls:
            # Re-importing the same module (e.g. under pytest) re-creates the
            # class object; same qualified name is the same method.
            same = (existing.__module__, existing.__qualname__) == (cls.__module__, cls.__qualname__)
            if not same:
                raise ValueError(
                    f"method {name!r} is already registered by {existing.__module__}.{existing.__qualname__}"
                )
        _METHODS[name] = cls
        cls.method_name = name  # type: ignore[attr-defined]
        return cls

    return decorator


def _ensure_builtin() -> None:
    # Importing the methods package runs the built-in @register_method calls.
    import grmc_plugin.methods  # noqa: F401


def get_method(name: str) -> type:
    """Return the method class registered under ``name``."""
    _ensure_builtin()
    try:
        return _METHODS[name]
    except KeyError:
        raise KeyError(f"unknown method {name!r}; registered methods: {', '.join(list_methods())}") from None


def is_method(name: str) -> bool:
    _ensure_builtin()
    return name in _METHODS


def list_methods() -> list[str]:
    """Sorted names of all registered methods."""
    _ensure_builtin()
    return sorted(_METHODS)
