"""Depth heads, looked up by name: the registry, the ``DepthHead`` base, the defaults a head declares.

A head is built from the encoder's timm ``feature_info`` alone, so it fits
every ``features_only`` backbone. A third-party head is one class and one
decorator; everything ``DepthModel`` needs beyond the class (what its output
means, which loss and which encoder to use when none is given) is a class
attribute with a base default:

    >>> import torch
    >>> import torch.nn.functional as F
    >>> from grmc_plugin.depth.heads import DepthHead, register_head, default_loss_for, default_arch_for
    >>> @register_head("my_head_doc")
    ... class MyHead(DepthHead):
    ...     def __init__(self, feature_info, **kwargs):
    ...         super().__init__()
    ...         self.proj = torch.nn.Conv2d(feature_info.channels()[-1], 1, 1)
    ...     def forward(self, features, output_size):
    ...         return F.interpolate(self.proj(features[-1]), size=output_size, mode="bilinear")
    >>> default_loss_for("my_head_doc"), default_arch_for("my_head_doc")  # metric output -> berHu
    ('berhu', 'resnet50')
    >>> default_loss_for("densedepth"), default_arch_for("densedepth")
    ('densedepth', 'densenet161')
"""

from __future__ import annotations

import inspect
from typing import Any, Callable, Iterator, Mapping

from torch import nn

from grmc_plugin.errors import ConfigError
from grmc_plugin.registry import Registry

__all__ = [
    "HEADS",
    "register_head",
    "get_head",
    "list_heads",
    "create_head",
    "DepthHead",
    "default_arch_for",
    "default_loss_for",
    "feature_levels",
    "DEFAULT_ARCH",
    "DEFAULT_LOSS",
]

OUTPUT_KINDS = ("metric", "inverse")
# The loss that works on a head's own output without a conversion: berHu on
# metres, DenseDepth's loss on DenseDepth's inverse target.
_NATIVE_LOSS = {"metric": "berhu", "inverse": "densedepth"}


class DepthHead(nn.Module):
    """Base class for heads: ``forward(features, output_size) -> (B, 1, h, w)``.

    ``features`` is the list of encoder features (shallowest first), ``output_size``
    the target ``(h, w)``. Class attributes a head may override:

    * ``output_kind``: what the channel means, ``"metric"`` (metres) or
      ``"inverse"`` (DenseDepth's ``1000 / depth_cm``);
    * ``default_loss``: the loss ``DepthModel`` uses when ``loss=None``; ``None``
      means the loss native to ``output_kind`` (berHu for metric output);
    * ``default_arch``: the timm encoder used when ``arch=None`` (ResNet-50,
      the encoder of the paper's FCRN, unless the head says otherwise).
    """

    output_kind: str = "metric"
    default_loss: str | None = None
    default_arch: str = "resnet50"


def _check_head(name: str, head: Any) -> None:
    # Fail at registration, where the mistake is, not at the first forward pass.
    kind = getattr(head, "output_kind", "metric")
    if kind not in OUTPUT_KINDS:
        raise ValueError(f"depth head {name!r} has output_kind {kind!r}; expected one of {OUTPUT_KINDS}")


# builtin: importing the depth package registers densedepth and fcrn; entry
# points let an installed package add heads without an explicit import.
HEADS: Registry[Callable[..., nn.Module]] = Registry(
    "depth head", builtin="grmc_plugin.depth", entry_point_group="grmc_plugin.heads", on_register=_check_head
)


def register_head(name: str) -> Callable[[Callable[..., nn.Module]], Callable[..., nn.Module]]:
    """Decorator registering a head class (or factory) under ``name``.

    The callable is invoked as ``cls(feature_info, **kwargs)`` where
    ``feature_info`` is the encoder's timm ``FeatureInfo`` (use its
    ``channels()`` / ``reduction()``); see :class:`DepthHead` for the rest.
    """
    return HEADS.register(name)


def get_head(name: str) -> Callable[..., nn.Module]:
    """The head class/factory registered as ``name`` (a one-line ``ConfigError`` otherwise)."""
    return HEADS.get(name)


def list_heads(pattern: str = "*") -> list[str]:
    """Sorted names of the registered heads that match the shell ``pattern``."""
    return HEADS.list(pattern)


def create_head(name: str, feature_info: Any, **kwargs: Any) -> nn.Module:
    """Instantiate head ``name``; keyword arguments it does not accept are dropped.

    Dropping lets ``DepthModel`` pass common options (``decoder_width``) to
    third-party heads that have no use for them.
    """
    fn = get_head(name)
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        params = {}
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        kwargs = {k: v for k, v in kwargs.items() if k in params}
    return fn(feature_info, **kwargs)


def default_loss_for(name: str) -> str:
    """The loss name head ``name`` trains with when none is given."""
    head = get_head(name)
    # getattr: a registered factory function has none of DepthHead's attributes.
    loss = getattr(head, "default_loss", None)
    return loss or _NATIVE_LOSS[getattr(head, "output_kind", "metric")]


def default_arch_for(name: str) -> str:
    """The timm encoder head ``name`` is paired with when none is given."""
    return getattr(get_head(name), "default_arch", None) or DepthHead.default_arch


def feature_levels(feature_info: Any) -> tuple[list[int], list[int]]:
    """``(channels, reductions)`` of an encoder's feature levels, shallowest first."""
    try:
        channels = [int(c) for c in feature_info.channels()]
        reductions = [int(r) for r in feature_info.reduction()]
    except AttributeError:
        raise ConfigError(
            "a depth head needs the encoder's timm feature_info (create the encoder with features_only=True)"
        ) from None
    if not channels:
        raise ConfigError("encoder reports no feature levels")
    return channels, reductions


class _HeadDefaults(Mapping[str, str]):
    """Read-only ``{head name: default}`` view over the registry (third-party heads included)."""

    def __init__(self, resolve: Callable[[str], str]) -> None:
        self._resolve = resolve

    def __getitem__(self, name: str) -> str:
        return self._resolve(name)  # an unknown name raises UnknownNameError, a KeyError

    def __iter__(self) -> Iterator[str]:
        return iter(HEADS.list())

    def __len__(self) -> int:
        return len(HEADS)

    def __repr__(self) -> str:
        return repr(dict(self))


#: The paper's pairings (DenseDepth with DenseNet-161, FCRN with ResNet-50), read from the head classes.
DEFAULT_ARCH: Mapping[str, str] = _HeadDefaults(default_arch_for)
#: Each head's loss (DenseDepth's loss for ``densedepth``, berHu for ``fcrn``), read from the head classes.
DEFAULT_LOSS: Mapping[str, str] = _HeadDefaults(default_loss_for)
