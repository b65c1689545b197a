"""Encoders for depth networks: timm ``features_only`` backbones, He init, checked timm weights.

``build_encoder`` turns an encoder *initialization* (``"random"``, an
exported encoder, ``"imagenet:<file>"``) into a timm ``features_only``
model. ``load_timm_weights`` is the one place where a local timm weights
file is read into a model; a file that does not fill the backbone is an
:class:`~grmc_plugin.errors.EncoderLoadError`, never a half-random encoder.

    >>> import torch
    >>> from grmc_plugin.depth.encoders import build_encoder
    >>> encoder, arch, info = build_encoder("random", "resnet18")
    >>> arch, info["init"], [f.shape[1] for f in encoder(torch.rand(1, 3, 64, 64))]
    ('resnet18', 'random', [64, 64, 128, 256, 512])
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import timm
import torch
from torch import nn

from grmc_plugin.errors import ConfigError, EncoderLoadError

__all__ = ["IMAGENET_PREFIX", "he_init_", "build_encoder", "load_timm_weights", "normalization", "features_model",
           "densedepth_taps", "resolve_taps", "DENSEDEPTH_TAPS", "ENCODER_TAPS"]

IMAGENET_PREFIX = "imagenet:"


def he_init_(module: nn.Module) -> nn.Module:
    """He (Kaiming) normal init for every conv/linear, zero biases, unit norms.

    ``fan_out``/ReLU gain as in He et al. 2015 (and timm's own ResNet init);
    applied explicitly so "random" never depends on a library's default init.

        >>> layer = he_init_(nn.Sequential(nn.Conv2d(3, 8, 3), nn.BatchNorm2d(8)))
        >>> float(layer[0].bias.detach().abs().max()), float(layer[1].weight.detach().min())
        (0.0, 1.0)
    """
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm, nn.LayerNorm)):
            if getattr(m, "weight", None) is not None:
                nn.init.ones_(m.weight)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)
    return module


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
    else:
        if features_only or create_kwargs:
            raise TypeError("features_only / timm.create_model arguments apply only when an architecture name is given")
        model = model_or_arch
        if isinstance(model, _FEATURE_WRAPPERS):
            raise TypeError(f"{type(model).__name__} renames the model's modules: pass the architecture name "
                            "and features_only=True instead")
        cfg = getattr(model, "pretrained_cfg", None) or {}
        arch = (cfg.get("architecture") if isinstance(cfg, dict) else None) or type(model).__name__
    if not path.is_file():
        raise EncoderLoadError(f"{path}: weights file for {arch!r} not found; nothing is downloaded")
    _load_checked(model, _read_timm_state(path, arch), path, arch)
    if not features_only:
        return model
    if resolve_taps(arch, taps) == "densedepth":
        return densedepth_taps(model)  # wraps the loaded model itself: same tensors, checked above
    return _features_from(model, arch, path, create_kwargs)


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
    from timm.models import FeatureListNet

    f = model.features
    channels = (f.norm0.num_features, f.norm0.num_features, f.transition1.conv.out_channels,
                f.transition2.conv.out_channels, f.norm5.num_features)
    model.feature_info = [dict(num_chs=int(c), reduction=2 ** (i + 1), module=f"features.{name}")
                          for i, (c, name) in enumerate(zip(channels, DENSEDEPTH_TAPS))]
    features = FeatureListNet(model, out_indices=tuple(range(len(DENSEDEPTH_TAPS))), flatten_sequential=True)
    features.pretrained_cfg = getattr(model, "pretrained_cfg", None)  # its mean / std normalize the input
    return features


def features_model(arch: str, *, taps: str = "auto") -> nn.Module:
    """A randomly initialized ``features_only`` encoder of ``arch`` with the given ``taps``."""
    if resolve_taps(arch, taps) == "densedepth":
        return densedepth_taps(timm.create_model(arch, pretrained=False, num_classes=0))
    return timm.create_model(arch, pretrained=False, features_only=True)


def _features_from(model: nn.Module, arch: str, path: Path, create_kwargs: dict[str, Any]) -> nn.Module:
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
    # file (already checked above); source=None: never let a hub source win.
    overlay = {"file": str(path), "source": None}
    return timm.create_model(arch, pretrained=True, features_only=True, pretrained_cfg_overlay=overlay, **create_kwargs)


# --------------------------------------------------------------------------------------
# encoder initializations
# --------------------------------------------------------------------------------------
def _require_arch(arch: str | None, init: str) -> str:
    if not arch:
        raise ConfigError(f"encoder init {init!r} needs an architecture (arch=...)")
    if not timm.is_model(arch):
        raise ConfigError(f"unknown timm architecture {arch!r}")
    return arch


def _imagenet_encoder(file: str, arch: str, taps: str = "auto") -> nn.Module:
    if not file:
        raise EncoderLoadError("encoder 'imagenet:' needs a weights file: imagenet:/path/to/weights.safetensors")
    path = Path(file).expanduser()
    if not path.is_file():
        raise EncoderLoadError(f"{path}: ImageNet weights file not found (encoder 'imagenet:{file}'); nothing is downloaded")
    return load_timm_weights(arch, path, features_only=True, taps=taps)


def _export_encoder(init: str, arch: str | None, taps: str = "auto") -> tuple[nn.Module, str, dict[str, Any]]:
    from grmc_plugin.export import create_encoder, read_export_metadata

    path = Path(init[len("local-dir:") :] if init.startswith("local-dir:") else init).expanduser()
    if not path.exists():
        raise EncoderLoadError(
            f"{path}: no such encoder export (encoder must be 'random', 'imagenet:<file>', "
            "or a path to an exported .safetensors file / export directory)"
        )
    meta = read_export_metadata(path)
    exported = meta.get("architecture")
    if arch and exported and arch != exported:
        raise EncoderLoadError(f"{path}: encoder was exported for architecture {exported!r}, but arch={arch!r} was requested")
    try:
        encoder = create_encoder(path, arch=arch or None, features_only=True, taps=taps)
    except EncoderLoadError:
        raise
    except Exception as exc:
        raise EncoderLoadError(f"{path}: cannot build a features_only encoder from this export ({type(exc).__name__}: {exc})") from None
    resolved = exported or arch
    return encoder, str(resolved), {"init": "export", "source": str(path), "arch": resolved, "metadata": meta}


def build_encoder(init: str | os.PathLike, arch: str | None = None,
                  taps: str = "auto") -> tuple[nn.Module, str, dict[str, Any]]:
    """Create a timm ``features_only`` encoder; returns ``(encoder, arch, info)``.

    ``init`` is one of

    * ``"random"``: ``timm.create_model(arch, pretrained=False, features_only=True)``
      followed by an explicit He (Kaiming normal, fan_out) init of every conv
      and unit/zero norms (``he_init_``) -- the paper's "random" baseline;
    * a path to an exported encoder (``.safetensors`` file or export
      directory, see ``grmc_plugin.export``): the export names its own
      architecture; an ``arch`` that disagrees is an ``EncoderLoadError``;
    * ``"imagenet:<file>"``: timm's weights for ``arch`` from a local file
      (``.safetensors`` or a ``torch.load(weights_only=True)``-safe ``.pth``),
      read by :func:`load_timm_weights`.

    ``taps``: which feature maps the decoder gets: ``"timm"`` (the encoder's
    ``feature_info``), ``"densedepth"`` (DenseDepth's, DenseNets only), or
    ``"auto"`` (DenseDepth's for DenseNets, timm's otherwise).

    Nothing is ever downloaded. ``info`` records ``init`` (``random``,
    ``export`` or ``imagenet``), ``source`` (the path or None) and, for
    exports, their ``metadata``.
    """
    if not isinstance(init, (str, os.PathLike)):
        raise ConfigError(f"encoder init must be 'random', 'imagenet:<file>' or a path, got {init!r}")
    init = os.fspath(init)
    if init == "random":
        arch = _require_arch(arch, init)
        encoder = features_model(arch, taps=taps)
        he_init_(encoder)
        return encoder, arch, {"init": "random", "source": None, "arch": arch, "taps": resolve_taps(arch, taps)}
    if init.startswith(IMAGENET_PREFIX):
        arch = _require_arch(arch, init)
        file = init[len(IMAGENET_PREFIX) :]
        encoder = _imagenet_encoder(file, arch, taps)
        from grmc_plugin.io import file_sha256

        cfg = getattr(encoder, "pretrained_cfg", None) or {}
        # which weights exactly: the file's hash, and timm's tag when the arch names one (resnet50.tv_in1k)
        return encoder, arch, {"init": "imagenet", "source": file, "arch": arch, "weights_sha256": file_sha256(file),
                               "timm_pretrained_tag": cfg.get("tag") if isinstance(cfg, dict) else None}
    if init == "imagenet":
        raise EncoderLoadError("encoder 'imagenet' needs a local weights file: 'imagenet:/path/to/weights.safetensors'")
    return _export_encoder(init, arch, taps)


def normalization(encoder: nn.Module) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The ``(mean, std)`` an encoder expects (see :func:`grmc_plugin.transforms.backbone_normalization`)."""
    from grmc_plugin.transforms import backbone_normalization

    return backbone_normalization(encoder)
