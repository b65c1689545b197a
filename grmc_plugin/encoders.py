"""One factory for timm encoders, whatever their source: ``build_encoder(source, arch)``.

Pretraining methods (their backbone), the depth network (its ``features_only``
encoder), the demo's figures and users all build encoders here, from one of

* ``"random"`` -- untrained;
* ``"imagenet:<file>"`` -- timm's weights from a local file (never downloaded);
* an export -- a ``.safetensors`` file or export directory (:mod:`grmc_plugin.export`);
* a pretraining checkpoint -- a ``.ckpt`` written by ``grmc pretrain``: its query encoder.

Every file is read through :mod:`grmc_plugin.backbones`, so a file that does
not fill the model is an :class:`~grmc_plugin.errors.EncoderLoadError`, never a
half-random encoder. The module sits above ``methods`` and ``depth`` (both
import it) and imports neither at load time.

    >>> import torch
    >>> from grmc_plugin.encoders import build_encoder
    >>> encoder, arch, info = build_encoder("random", "resnet18", features_only=True)
    >>> arch, info["init"], [f.shape[1] for f in encoder(torch.rand(1, 3, 64, 64))]
    ('resnet18', 'random', [64, 64, 128, 256, 512])
    >>> build_encoder("random", "resnet18").encoder.num_classes  # headless, like a method's backbone
    0
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple

import timm
from torch import nn

from grmc_plugin.backbones import features_model, load_timm_state_dict, load_timm_weights, resolve_taps
from grmc_plugin.errors import CheckpointError, ConfigError, EncoderLoadError
from grmc_plugin.export import checkpoint_encoder, export_weights_file, headless_state_dict, read_export_metadata
from grmc_plugin.io import file_sha256

__all__ = ["BuiltEncoder", "build_encoder", "he_init_", "IMAGENET_PREFIX", "CHECKPOINT_SUFFIX"]

IMAGENET_PREFIX = "imagenet:"
#: A source ending in this is a pretraining checkpoint, anything else that is not ``random`` / ``imagenet:`` an export.
CHECKPOINT_SUFFIX = ".ckpt"
_SOURCES = ("'random', 'imagenet:<file>', an exported .safetensors file / export directory, "
            "or a pretraining .ckpt checkpoint")


class BuiltEncoder(NamedTuple):
    """What :func:`build_encoder` returns; unpacks as ``encoder, arch, info``.

    ``info`` is the provenance that run records store: ``init`` (``random``,
    ``imagenet``, ``export`` or ``checkpoint``), ``source`` (the path, or None),
    ``arch``, and per source ``taps`` (random, ``features_only``),
    ``weights_sha256`` / ``timm_pretrained_tag`` (imagenet) or ``metadata``
    (export, checkpoint: what the export records).
    """

    encoder: nn.Module
    arch: str
    info: dict[str, Any]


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


def build_encoder(source: str | os.PathLike, arch: str | None = None, *, features_only: bool = False,
                  taps: str = "auto", **timm_kwargs: Any) -> BuiltEncoder:
    """A timm encoder of ``arch`` from ``source``; returns ``BuiltEncoder(encoder, arch, info)``.

    ``source`` is one of

    * ``"random"``: ``features_only`` -- timm's features model with an explicit
      He init (:func:`he_init_`, the paper's "random" baseline); plain --
      exactly ``timm.create_model(arch, pretrained=False, num_classes=0)``,
      timm's own init (what a pretraining method starts from; the same seed
      gives the same weights as before this factory existed);
    * ``"imagenet:<file>"``: timm's weights for ``arch`` from a local file
      (``.safetensors`` or a ``torch.load(weights_only=True)``-safe ``.pth``);
    * an export (``.safetensors`` file or export directory, optionally
      ``local-dir:``-prefixed): it names its own architecture;
    * a pretraining checkpoint (``*.ckpt`` from ``grmc pretrain``): its query
      encoder, the same tensors ``grmc export`` would write.

    For exports and checkpoints ``arch`` may be None; one that disagrees with
    the file is an ``EncoderLoadError``. ``features_only=True`` gives the
    depth network's encoder, whose ``taps`` are ``"timm"`` (``feature_info``),
    ``"densedepth"`` (DenseDepth's, DenseNets only) or ``"auto"`` (DenseDepth's
    for DenseNets, timm's otherwise). ``timm_kwargs`` go to
    ``timm.create_model`` (plain models are headless unless ``num_classes`` is
    given). Nothing is ever downloaded; every problem is a one-line
    ``ConfigError`` / ``EncoderLoadError`` naming the source.

        >>> build_encoder("nowhere.safetensors")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        grmc_plugin.errors.EncoderLoadError: nowhere.safetensors: no such encoder ...
    """
    if not isinstance(source, (str, os.PathLike)):
        raise ConfigError(f"encoder source must be {_SOURCES}; got {source!r}")
    source = os.fspath(source)
    if source == "random":
        return _random(_require_arch(arch, source), features_only, taps, timm_kwargs)
    if source.startswith(IMAGENET_PREFIX):
        return _imagenet(source[len(IMAGENET_PREFIX):], _require_arch(arch, source), features_only, taps, timm_kwargs)
    if source == "imagenet":
        raise EncoderLoadError("encoder 'imagenet' needs a local weights file: 'imagenet:/path/to/weights.safetensors'")
    path = Path(source[len("local-dir:"):] if source.startswith("local-dir:") else source).expanduser()
    if not path.exists():
        raise EncoderLoadError(f"{path}: no such encoder (an encoder source is {_SOURCES})")
    if path.suffix == CHECKPOINT_SUFFIX and path.is_file():
        return _checkpoint(path, arch, features_only, taps, timm_kwargs)
    return _export(path, arch, features_only, taps, timm_kwargs)


def _require_arch(arch: str | None, source: str) -> str:
    if not arch:
        raise ConfigError(f"encoder init {source!r} needs an architecture (arch=...)")
    if not timm.is_model(arch):
        raise ConfigError(f"unknown timm architecture {arch!r}")
    return arch


def _random(arch: str, features_only: bool, taps: str, kwargs: dict[str, Any]) -> BuiltEncoder:
    if not features_only:
        # exactly what methods always built: timm's init, the same RNG draws for the same seed
        encoder = timm.create_model(arch, pretrained=False, **{"num_classes": 0, **kwargs})
        return BuiltEncoder(encoder, arch, {"init": "random", "source": None, "arch": arch})
    encoder = he_init_(features_model(arch, taps=taps, **kwargs))
    return BuiltEncoder(encoder, arch, {"init": "random", "source": None, "arch": arch,
                                        "taps": resolve_taps(arch, taps)})


def _imagenet(file: str, arch: str, features_only: bool, taps: str, kwargs: dict[str, Any]) -> BuiltEncoder:
    if not file:
        raise EncoderLoadError("encoder 'imagenet:' needs a weights file: imagenet:/path/to/weights.safetensors")
    path = Path(file).expanduser()
    if not path.is_file():
        raise EncoderLoadError(f"{path}: ImageNet weights file not found (encoder 'imagenet:{file}'); "
                               "nothing is downloaded")
    if features_only:
        encoder = load_timm_weights(arch, path, features_only=True, taps=taps, **kwargs)
    else:
        encoder = load_timm_weights(arch, path, **{"num_classes": 0, **kwargs})

    cfg = getattr(encoder, "pretrained_cfg", None) or {}
    # which weights exactly: the file's hash, and timm's tag when the arch names one (resnet50.tv_in1k)
    return BuiltEncoder(encoder, arch, {"init": "imagenet", "source": file, "arch": arch,
                                        "weights_sha256": file_sha256(file),
                                        "timm_pretrained_tag": cfg.get("tag") if isinstance(cfg, dict) else None})


def _check_arch(path: Path, what: str, found: str | None, arch: str | None) -> str:
    """The file's own architecture; ``arch`` must agree with it (or stand in for a file that names none)."""
    if arch and found and arch != found:
        raise EncoderLoadError(f"{path}: encoder was {what} for architecture {found!r}, not {arch!r}")
    if not (found or arch):
        raise EncoderLoadError(f"{path}: export names no architecture; pass arch=...")
    return str(found or arch)


def _export(path: Path, arch: str | None, features_only: bool, taps: str, kwargs: dict[str, Any]) -> BuiltEncoder:
    meta = read_export_metadata(path)
    resolved = _check_arch(path, "exported", meta.get("architecture"), arch)
    weights = export_weights_file(path)
    kwargs = {"num_classes": 0, **kwargs}
    try:
        encoder = load_timm_weights(resolved, weights, features_only=features_only, taps=taps, **kwargs)
    except (EncoderLoadError, ConfigError):
        raise
    except Exception as exc:  # timm raises many types for a model it cannot build this way
        kind = "features_only" if features_only else "timm"
        raise EncoderLoadError(f"{path}: cannot build a {kind} encoder from this export "
                               f"({type(exc).__name__}: {exc})") from None
    return BuiltEncoder(encoder, resolved, {"init": "export", "source": str(path), "arch": resolved, "metadata": meta})


def _checkpoint(path: Path, arch: str | None, features_only: bool, taps: str, kwargs: dict[str, Any]) -> BuiltEncoder:
    try:
        query, found, meta = checkpoint_encoder(path)  # the same tensors and metadata `grmc export` writes
    except CheckpointError as exc:
        raise EncoderLoadError(str(exc)) from None
    resolved = _check_arch(path, "pretrained", found, arch)
    # num_classes=0 as for an export, so both build (and draw random numbers) alike
    encoder = load_timm_state_dict(resolved, headless_state_dict(query, resolved), source=path,
                                   features_only=features_only, taps=taps, **{"num_classes": 0, **kwargs})
    return BuiltEncoder(encoder, resolved, {"init": "checkpoint", "source": str(path), "arch": resolved,
                                            "metadata": meta})
