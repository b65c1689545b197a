"""timm backbones from local weight files, and which of their feature maps a depth decoder sees.

:func:`load_timm_weights` is the one place where a local timm weights file is
read into a model (:func:`load_timm_state_dict` for tensors already in memory,
e.g. from a pretraining checkpoint): it loads with ``load_state_dict(strict=False)``
and judges the missing / unexpected keys that reports, so a file that does not
fill the backbone is an :class:`~grmc_plugin.errors.EncoderLoadError`, never a
half-random encoder. :func:`features_model` / :func:`densedepth_taps` build
the ``features_only`` encoders the depth heads read (DenseDepth's taps for
DenseNets, timm's ``feature_info`` for the rest). :func:`grmc_plugin.encoders.build_encoder`
(every encoder source) loads through here, and this module imports none of
the exports, methods or depth modules.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import timm
import torch
from timm.models import FeatureListNet
from torch import nn

from grmc_plugin.errors import ConfigError, EncoderLoadError

__all__ = ["load_timm_weights", "load_timm_state_dict", "features_model", "densedepth_taps", "resolve_taps",
           "DENSEDEPTH_TAPS", "ENCODER_TAPS"]


# --------------------------------------------------------------------------------------
# timm weights from a local file
# --------------------------------------------------------------------------------------
_FEATURE_WRAPPERS = tuple(
    getattr(timm.models, n) for n in ("FeatureListNet", "FeatureDictNet", "FeatureHookNet", "FeatureGetterNet")
    if hasattr(timm.models, n)
)


def _classifier_prefixes(model: nn.Module) -> tuple[str, ...]:
    cfg = getattr(model, "pretrained_cfg", None) or {}
    names = cfg.get("classifier") if isinstance(cfg, dict) else getattr(cfg, "classifier", None)
    names = (names,) if isinstance(names, str) else tuple(names or ())
    return tuple(n + "." for n in names)


def _read_timm_state(path: Path, arch: str) -> dict[str, torch.Tensor]:
    try:
        # safetensors for .safetensors, torch.load(weights_only=True) for the rest: nothing is unpickled.
        return timm.models.load_state_dict(str(path), weights_only=True)
    except Exception as exc:  # safetensors, torch.load and timm raise many different types
        first = str(exc).strip().splitlines()[0][:300] if str(exc).strip() else ""
        raise EncoderLoadError(f"{path}: cannot load {arch!r} weights from this file ({type(exc).__name__}: {first})") from None


def _load_checked(model: nn.Module, state: dict[str, torch.Tensor], path: Path, arch: str) -> None:
    """``model.load_state_dict(state, strict=False)``, then judge its missing/unexpected keys.

    Classifier tensors are the one part a backbone may lack or not use (timm
    drops them for ``num_classes=0`` and for features), so they are dropped
    from ``state`` when the model has no slot of that shape and never count
    as missing. Everything else must match exactly.
    """
    classifier = _classifier_prefixes(model)
    own = model.state_dict()
    state = {k: v for k, v in state.items()
             if not (k.startswith(classifier) and (k not in own or own[k].shape != v.shape))}
    try:
        result = model.load_state_dict(state, strict=False)
    except Exception as exc:  # size mismatches are raised even with strict=False
        lines = str(exc).strip().splitlines()
        detail = next((line.strip() for line in lines if "size mismatch" in line), lines[0] if lines else "")
        raise EncoderLoadError(f"{path}: cannot load {arch!r} weights from this file ({type(exc).__name__}: {detail[:300]})") from None
    missing = [k for k in result.missing_keys if not k.startswith(classifier)]
    unexpected = list(result.unexpected_keys)
    if missing or unexpected:
        parts = [f"{len(keys)} {what} tensors (e.g. {keys[:5]})" for what, keys in (("missing", missing), ("unexpected", unexpected)) if keys]
        raise EncoderLoadError(f"{path}: not a timm {arch!r} state dict: " + ", ".join(parts))


def load_timm_weights(model_or_arch: nn.Module | str, file: str | os.PathLike, *, features_only: bool = False,
                      taps: str = "timm", **create_kwargs: Any) -> nn.Module:
    """A timm model with its weights from a local timm state-dict file, checked to be complete.

    ``model_or_arch`` is a timm model (loaded in place and returned) or an
    architecture name, created as ``timm.create_model(arch, pretrained=False,
    **create_kwargs)``; ``features_only=True`` (name only) returns timm's
    ``features_only`` model of it (``taps``: see :func:`features_model`). ``file`` is ``.safetensors`` or a
    ``torch.load(weights_only=True)``-safe ``.pth``/``.bin``, with or without
    the classifier. Nothing is downloaded. A tensor of the backbone missing
    from the file, a tensor the model does not have, or a shape that does not
    fit is an :class:`EncoderLoadError` naming the file, the architecture and
    the keys.

        >>> import tempfile, torch
        >>> from safetensors.torch import save_file
        >>> src = timm.create_model("resnet18")
        >>> file = os.path.join(tempfile.mkdtemp(), "resnet18.safetensors")
        >>> save_file({k: v for k, v in src.state_dict().items() if not k.startswith("layer4")}, file)
        >>> try:
        ...     load_timm_weights("resnet18", file, num_classes=0)
        ... except EncoderLoadError as err:
        ...     print(str(err).split(": ", 1)[1].split(" (")[0])
        not a timm 'resnet18' state dict: 25 missing tensors
    """
    path = Path(os.fspath(file)).expanduser()
    model, arch = _target_model(model_or_arch, features_only, create_kwargs)
    if not path.is_file():
        raise EncoderLoadError(f"{path}: weights file for {arch!r} not found; nothing is downloaded")
    return _load_and_wrap(model, arch, _read_timm_state(path, arch), path, features_only, taps, create_kwargs)


def load_timm_state_dict(model_or_arch: nn.Module | str, state: Mapping[str, torch.Tensor], *,
                         source: str | os.PathLike, features_only: bool = False, taps: str = "timm",
                         **create_kwargs: Any) -> nn.Module:
    """:func:`load_timm_weights` for a state dict already in memory (e.g. read from a pretraining checkpoint).

    The same model creation, the same checks, the same ``features_only``
    wrapping; ``source`` (the file the tensors came from) names them in errors.

        >>> src = timm.create_model("resnet18", num_classes=0)
        >>> enc = load_timm_state_dict("resnet18", src.state_dict(), source="mem", num_classes=0)
        >>> bool(torch.equal(enc.conv1.weight, src.conv1.weight))
        True
    """
    model, arch = _target_model(model_or_arch, features_only, create_kwargs)
    return _load_and_wrap(model, arch, dict(state), Path(os.fspath(source)), features_only, taps, create_kwargs)


def _target_model(model_or_arch: nn.Module | str, features_only: bool,
                  create_kwargs: dict[str, Any]) -> tuple[nn.Module, str]:
    """The model the tensors are loaded into, and its architecture name."""
    if isinstance(model_or_arch, str):
        arch = model_or_arch
        # Features models rename or drop modules, so the check runs on the plain model.
        kwargs = {"num_classes": 0, **create_kwargs} if features_only else create_kwargs
        if features_only:
            # The plain model only serves the check: building it must not move the seed stream,
            # or the head's initialization would depend on how the encoder was loaded.
            with torch.random.fork_rng(devices=[]):
                model = timm.create_model(arch, pretrained=False, **kwargs)
        else:
            model = timm.create_model(arch, pretrained=False, **kwargs)
        return model, arch
    if features_only or create_kwargs:
        raise TypeError("features_only / timm.create_model arguments apply only when an architecture name is given")
    model = model_or_arch
    if isinstance(model, _FEATURE_WRAPPERS):
        raise TypeError(f"{type(model).__name__} renames the model's modules: pass the architecture name "
                        "and features_only=True instead")
    cfg = getattr(model, "pretrained_cfg", None) or {}
    return model, (cfg.get("architecture") if isinstance(cfg, dict) else None) or type(model).__name__


def _load_and_wrap(model: nn.Module, arch: str, state: dict[str, torch.Tensor], path: Path, features_only: bool,
                   taps: str, create_kwargs: dict[str, Any]) -> nn.Module:
    _load_checked(model, state, path, arch)
    if not features_only:
        return model
    if resolve_taps(arch, taps) == "densedepth":
        return densedepth_taps(model)  # wraps the loaded model itself: same tensors, checked above
    return _features_from(model, arch, create_kwargs)


# --------------------------------------------------------------------------------------
# which feature maps the decoder sees
# --------------------------------------------------------------------------------------
#: DenseDepth's taps into a DenseNet: relu0 (timm's ``norm0`` is BatchNorm + ReLU), pool0,
#: transition1, transition2 as skips, norm5 as the deepest feature (strides 2 ... 32).
DENSEDEPTH_TAPS = ("norm0", "pool0", "transition1", "transition2", "norm5")
ENCODER_TAPS = ("auto", "timm", "densedepth")


def resolve_taps(arch: str, taps: str) -> str:
    """``"densedepth"`` or ``"timm"``: ``auto`` is DenseDepth's taps for DenseNets (the paper's network)."""
    if taps not in ENCODER_TAPS:
        raise ConfigError(f"encoder_taps must be one of {', '.join(ENCODER_TAPS)}, got {taps!r}")
    densenet = str(arch).split(".")[0].startswith("densenet")
    if taps == "densedepth" and not densenet:
        raise ConfigError(f"encoder_taps 'densedepth' taps a DenseNet's relu0 / pool0 / transition layers; "
                          f"{arch!r} is not a DenseNet (use 'timm' or 'auto')")
    return "densedepth" if taps == "densedepth" or (taps == "auto" and densenet) else "timm"


def densedepth_taps(model: nn.Module) -> nn.Module:
    """A timm ``FeatureListNet`` over a (headless) timm DenseNet with DenseDepth's taps.

        >>> enc = densedepth_taps(timm.create_model("densenet121", pretrained=False, num_classes=0))
        >>> enc.feature_info.channels(), enc.feature_info.reduction()
        ([64, 64, 128, 256, 1024], [2, 4, 8, 16, 32])
    """

    f = model.features
    channels = (f.norm0.num_features, f.norm0.num_features, f.transition1.conv.out_channels,
                f.transition2.conv.out_channels, f.norm5.num_features)
    model.feature_info = [dict(num_chs=int(c), reduction=2 ** (i + 1), module=f"features.{name}")
                          for i, (c, name) in enumerate(zip(channels, DENSEDEPTH_TAPS))]
    features = FeatureListNet(model, out_indices=tuple(range(len(DENSEDEPTH_TAPS))), flatten_sequential=True)
    features.pretrained_cfg = getattr(model, "pretrained_cfg", None)  # its mean / std normalize the input
    return features


def features_model(arch: str, *, taps: str = "auto", **create_kwargs: Any) -> nn.Module:
    """A randomly initialized ``features_only`` encoder of ``arch`` with the given ``taps``.

        >>> features_model("resnet18").feature_info.channels()
        [64, 64, 128, 256, 512]
    """
    if resolve_taps(arch, taps) == "densedepth":
        return densedepth_taps(timm.create_model(arch, pretrained=False, **{"num_classes": 0, **create_kwargs}))
    return timm.create_model(arch, pretrained=False, features_only=True, **create_kwargs)


def _features_from(model: nn.Module, arch: str, create_kwargs: dict[str, Any]) -> nn.Module:
    """timm's ``features_only`` model of ``arch`` with the (checked) weights of ``model``.

    Feature models keep a subset of the backbone's tensors under names timm
    derives from the original ones (``model.`` prefixed, or the leading module
    path flattened: ``stem.0`` -> ``stem_0``). Mapping them here and loading
    strictly drops what the features model does not use (EfficientNet's
    ``conv_head`` / ``bn2``) without timm's "Unexpected keys" warning.
    """
    features = timm.create_model(arch, pretrained=False, features_only=True, **create_kwargs)
    source = model.state_dict()
    by_name: dict[str, str] = {}
    for key in source:
        parts = key.split(".")
        by_name.setdefault(key, key)
        by_name.setdefault("model." + key, key)
        for j in range(2, min(len(parts), 4)):
            by_name.setdefault("_".join(parts[:j]) + "." + ".".join(parts[j:]), key)
    wanted = features.state_dict()
    if all(k in by_name and source[by_name[k]].shape == v.shape for k, v in wanted.items()):
        features.load_state_dict({k: source[by_name[k]] for k in wanted}, strict=True)
        return features
    # A wrapper whose names this mapping does not know: let timm build it from the
    # tensors already checked above (in memory, so a checkpoint's work too); source=None:
    # never let a hub source win.
    overlay = {"state_dict": source, "source": None}
    return timm.create_model(arch, pretrained=True, features_only=True, pretrained_cfg_overlay=overlay, **create_kwargs)
