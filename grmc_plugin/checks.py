"""Value checks shared by constructors and configs: a bad value is one line that names its key.

They raise :class:`~grmc_plugin.errors.ConfigError` under the name the user
wrote (``model.input_size``, ``crop_scale``), and never round a value into
range: 32.5 is not a size, and 2 is not a probability.

    >>> check_size([48, 64], "input_size"), check_size(32, "input_size", allow_int=True)
    ((48, 64), (32, 32))
    >>> check_size([48, 64.5], "input_size")
    Traceback (most recent call last):
    ...
    grmc_plugin.errors.ConfigError: input_size must be [H, W] of integers, got [48, 64.5]
"""

from __future__ import annotations

import numbers
from typing import Any, Sequence

from grmc_plugin.errors import ConfigError

__all__ = ["MAX_SEED", "check_size", "check_range", "check_prob", "check_positive", "check_int", "check_seed",
           "check_seeds", "check_timm_arch", "check_multiple"]

#: the largest seed: numpy's range, which Lightning's ``seed_everything`` enforces with a traceback
MAX_SEED = 2**32 - 1


def _integral(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return False
    return float(v).is_integer()


def check_size(value: Any, name: str, *, minimum: int = 1, maximum: int | None = None,
               allow_int: bool = False) -> tuple[int, int]:
    """``(H, W)`` from a pair of integers (or one integer for a square, with ``allow_int``), within bounds."""
    if hasattr(value, "tolist") and not isinstance(value, (list, tuple)):
        value = value.tolist()  # a numpy array or tensor of two sizes (or one, for a square)
    if allow_int and _integral(value):
        value = (value, value)
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 2 or not all(
            _integral(v) for v in value):
        shape = "an int or [H, W]" if allow_int else "[H, W]"
        raise ConfigError(f"{name} must be {shape} of integers, got {_shown(value)}")
    h, w = int(value[0]), int(value[1])
    if h < minimum or w < minimum or (maximum is not None and (h > maximum or w > maximum)):
        bounds = f"{minimum} <= H, W" + (f" <= {maximum}" if maximum is not None else "")
        raise ConfigError(f"{name} must be [H, W] with {bounds}, got {[h, w]}")
    return h, w


def _shown(value: Any) -> str:
    return repr(list(value)) if isinstance(value, tuple) else repr(value)


def check_range(name: str, value: Sequence[float], lo: float, hi: float, *,
                positive: bool = False) -> tuple[float, float]:
    """A ``[min, max]`` pair with ``lo <= min <= max <= hi`` (``min > 0`` too when ``positive``)."""
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a pair [min, max], got {value!r}") from None
    if not (lo <= a <= b <= hi) or (positive and a <= 0):
        raise ConfigError(f"{name} must satisfy {lo} {'<' if positive else '<='} min <= max <= {hi}, got {[a, b]}")
    return a, b


def check_prob(name: str, value: Any) -> None:
    """A probability in [0, 1]."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ConfigError(f"{name} must be a probability in [0, 1], got {value!r}")


def check_positive(name: str, value: Any, hint: str = "") -> None:
    """A finite number > 0 (not a bool, not a string); ``hint`` goes into the message after "number"."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < float("inf"):
        raise ConfigError(f"{name} must be a positive number{hint}, got {value!r}")


def check_int(name: str, value: Any, minimum: int = 1) -> None:
    """An integer (not a bool, not 2.0) of at least ``minimum``.

        >>> check_int("batch_size", 0)
        Traceback (most recent call last):
        ...
        grmc_plugin.errors.ConfigError: batch_size must be a positive integer, got 0
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ConfigError(f"{name} must be {what}, got {value!r}")


def check_seed(name: str, value: Any) -> None:
    """A seed in ``[0, MAX_SEED]``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= value <= MAX_SEED:
        raise ConfigError(f"{name} must be an integer in [0, {MAX_SEED}] (numpy's seed range), got {value!r}")


def check_seeds(name: str, values: Any) -> None:
    """A non-empty list of distinct seeds, each in ``[0, MAX_SEED]``.

        >>> check_seeds("seeds", [0, 0])
        Traceback (most recent call last):
        ...
        grmc_plugin.errors.ConfigError: seeds must be distinct integers in [0, 4294967295], got [0, 0]
    """
    ok = isinstance(values, Sequence) and not isinstance(values, (str, bytes)) and bool(values)
    if not ok or len(set(values)) != len(values) or not all(
            not isinstance(v, bool) and isinstance(v, numbers.Integral) and 0 <= v <= MAX_SEED for v in values):
        raise ConfigError(f"{name} must be distinct integers in [0, {MAX_SEED}], got {_shown(values)}")


def check_timm_arch(name: str, arch: Any) -> None:
    """A name ``timm.create_model`` knows (nothing is downloaded to check it)."""
    import timm  # timm's import costs about a second; the other checks here need none of it

    if not isinstance(arch, str) or not timm.is_model(arch):
        raise ConfigError(f"{name} {arch!r} is not a timm model name (see timm.list_models())")


def check_multiple(name: str, value: int, of_name: str, of: int, why: str = "") -> None:
    """``value`` is a whole multiple of ``of`` (both already checked to be positive integers).

        >>> check_multiple("queue_size", 100, "batch_size", 32)
        Traceback (most recent call last):
        ...
        grmc_plugin.errors.ConfigError: queue_size (100) must be a multiple of batch_size (32)
    """
    if value % of:
        raise ConfigError(f"{name} ({value}) must be a multiple of {of_name} ({of})" + (f" {why}" if why else ""))
