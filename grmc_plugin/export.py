"""Exported encoders: the query encoder as a timm-native, headless state dict.

Two layouts, both safetensors (tensors only, nothing is unpickled on load):

* a file ``encoder.safetensors`` with a sidecar ``encoder.json`` describing
  what produced it. timm loads it with::

      timm.create_model("resnet50", pretrained=True,
                        pretrained_cfg_overlay=grmc_plugin.timm_overlay("encoder.safetensors"))

  for the default classifier (a fresh head), ``num_classes=N``,
  ``num_classes=0`` and ``features_only=True``;
* a directory in timm's Hugging Face layout (``config.json`` +
  ``model.safetensors``) that loads with
  ``timm.create_model("local-dir:DIR", pretrained=True)``; the producer's
  metadata sits in ``config.json`` under ``"grmc"``.

Example::

    >>> import timm, tempfile, os
    >>> from grmc_plugin.export import export_encoder, read_export_metadata
    >>> enc = timm.create_model("resnet18", num_classes=0)
    >>> path = export_encoder(enc, os.path.join(tempfile.mkdtemp(), "enc.safetensors"),
    ...                       arch="resnet18", metadata={"method": "grmc"})
    >>> read_export_metadata(path)["architecture"]
    'resnet18'

:func:`grmc_plugin.encoders.build_encoder` builds a model from an export (or
from a pretraining checkpoint, through :func:`checkpoint_encoder`).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any, Mapping

import timm
import torch
from safetensors.torch import load_file, save_file
from timm.models import generate_default_cfgs, get_pretrained_cfg, register_model
from torch import nn

from grmc_plugin._version import __version__
from grmc_plugin.errors import EncoderLoadError
from grmc_plugin.io import atomic_directory, atomic_write, atomic_write_json

__all__ = [
    "EncoderLoadError",
    "export_encoder",
    "headless_state_dict",
    "load_encoder_state_dict",
    "read_export_metadata",
    "export_weights_file",
    "checkpoint_encoder",
    "export_checkpoint",
    "load_encoder_into",
    "timm_overlay",
    "register_grmc_models",
    "GRMC_TIMM_ARCHS",
]

FORMAT_NAME = "grmc-encoder"
FORMAT_VERSION = 1
HF_WEIGHTS = "model.safetensors"
HF_CONFIG = "config.json"


def _version() -> str:
    return __version__


def headless_state_dict(encoder: nn.Module, arch: str) -> dict[str, torch.Tensor]:
    """The state dict of ``encoder`` with exactly the keys of ``create_model(arch, num_classes=0)``.

    Raises ``ValueError`` if the module is not a headless ``arch`` (a stray
    prefix such as ``backbone.`` or a classifier would make timm's loader
    silently drop or reject weights).
    """
    with torch.device("meta"):  # keys and shapes only: no time spent initializing weights
        reference = timm.create_model(arch, pretrained=False, num_classes=0)
    want = reference.state_dict()
    have = {k: v.detach().cpu().contiguous().clone() for k, v in encoder.state_dict().items()}
    missing = sorted(set(want) - set(have))
    extra = sorted(set(have) - set(want))
    if missing or extra:
        raise ValueError(
            f"encoder is not a headless timm {arch!r}: {len(missing)} missing keys (e.g. {missing[:3]}), "
            f"{len(extra)} unexpected keys (e.g. {extra[:3]})"
        )
    for key, ref in want.items():
        if tuple(ref.shape) != tuple(have[key].shape):
            raise ValueError(
                f"encoder is not a timm {arch!r}: {key} has shape {tuple(have[key].shape)}, expected {tuple(ref.shape)}"
            )
    return have


def _metadata(arch: str, metadata: Mapping[str, Any] | None) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "plugin_version": _version(),
        "architecture": arch,
        "num_classes": 0,
    }
    meta.update(dict(metadata or {}))
    meta["architecture"] = arch
    json.dumps(meta, default=str)  # fail here, not half-way through a write
    return meta


def sidecar_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_suffix(".json")


def export_encoder(
    encoder: nn.Module,
    path: str | os.PathLike,
    *,
    arch: str,
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``encoder`` (a headless timm ``arch``) to ``path``.

    ``path`` ending in ``.safetensors`` gives a file plus a ``.json`` sidecar;
    any other path gives a timm ``local-dir:`` directory. Writes are atomic.
    """

    tensors = headless_state_dict(encoder, arch)
    meta = _metadata(arch, metadata)
    path = Path(path)
    if path.suffix == ".safetensors":
        str_meta = {"format": FORMAT_NAME, "architecture": arch}
        atomic_write(path, lambda p: save_file(tensors, str(p), metadata=str_meta))
        atomic_write_json(sidecar_path(path), meta)
        return path

    with torch.device("meta"):
        model = timm.create_model(arch, pretrained=False, num_classes=0)
    model.load_state_dict(tensors, strict=True, assign=True)
    with atomic_directory(path) as tmp:
        # timm writes config.json from the model's own pretrained_cfg, so the
        # directory carries the right mean/std/input size for this arch.
        from timm.models import save_for_hf

        save_for_hf(model, str(tmp), model_config={"grmc": meta}, safe_serialization=True)
    return path


def _resolve(path: str | os.PathLike) -> tuple[Path, Path | None, str]:
    """Return (weights file, metadata file, layout) for an export path."""
    p = Path(path)
    if str(path).startswith("local-dir:"):
        p = Path(str(path)[len("local-dir:") :])
    if not p.exists():
        raise EncoderLoadError(f"{p}: no such file or directory (expected an exported encoder)")
    if p.is_dir():
        weights = p / HF_WEIGHTS
        config = p / HF_CONFIG
        if not weights.is_file():
            raise EncoderLoadError(f"{p}: directory has no {HF_WEIGHTS}; not an exported encoder directory")
        return weights, (config if config.is_file() else None), "dir"
    if p.suffix != ".safetensors":
        raise EncoderLoadError(
            f"{p}: exported encoders are .safetensors files or export directories; "
            f"got a {p.suffix or 'suffix-less'} file (we never unpickle checkpoints)"
        )
    side = sidecar_path(p)
    return p, (side if side.is_file() else None), "file"


def export_weights_file(path: str | os.PathLike) -> Path:
    """The safetensors file holding an export's tensors (the file itself, or the directory's ``model.safetensors``).

    ``path`` may carry timm's ``local-dir:`` prefix. Anything that is not an
    export is an :class:`EncoderLoadError` naming it.

        >>> export_weights_file("nowhere.safetensors")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        grmc_plugin.errors.EncoderLoadError: nowhere.safetensors: no such file or directory ...
    """
    return _resolve(path)[0]


def read_export_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """Metadata of an exported encoder (the sidecar, or config.json's ``grmc`` field)."""
    weights, meta_file, layout = _resolve(path)
    meta: dict[str, Any] = {}
    if meta_file is not None:
        try:
            raw = json.loads(meta_file.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise EncoderLoadError(f"{meta_file}: unreadable metadata ({exc})") from None
        if layout == "dir":
            meta = dict(raw.get("grmc") or {})
            meta.setdefault("architecture", raw.get("architecture"))
        else:
            meta = dict(raw)
    if not meta.get("architecture"):
        # Fall back on the safetensors header, which we also write.
        from safetensors import safe_open

        try:
            with safe_open(str(weights), framework="pt") as fh:
                header = fh.metadata() or {}
        except Exception as exc:  # safetensors raises its own error types
            raise EncoderLoadError(f"{weights}: not a readable safetensors file ({exc})") from None
        if header.get("architecture"):
            meta["architecture"] = header["architecture"]
    return meta


def load_encoder_state_dict(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read an export: ``(state_dict, metadata)``. Never unpickles."""

    weights, _, _ = _resolve(path)
    meta = read_export_metadata(path)
    try:
        state = load_file(str(weights), device="cpu")
    except Exception as exc:
        raise EncoderLoadError(f"{weights}: not a readable safetensors file ({exc})") from None
    return state, meta


def _model_arch(model: nn.Module) -> str | None:
    cfg = getattr(model, "pretrained_cfg", None) or getattr(model, "default_cfg", None) or {}
    arch = cfg.get("architecture") if isinstance(cfg, Mapping) else getattr(cfg, "architecture", None)
    return arch


def load_encoder_into(model: nn.Module, path: str | os.PathLike, *, strict_arch: bool = True) -> nn.Module:
    """Load an export into an existing timm model (classifier, if any, is left as it is).

    A model of a different architecture than the export gets an
    ``EncoderLoadError`` naming both, instead of a wall of missing keys.
    """
    state, meta = load_encoder_state_dict(path)
    exported = meta.get("architecture")
    arch = _model_arch(model)
    if strict_arch and exported and arch and exported != arch:
        raise EncoderLoadError(f"{path}: encoder was exported for architecture {exported!r}, but the model is {arch!r}")
    target = model.state_dict()
    classifier_keys = set()
    if hasattr(model, "get_classifier"):
        head = model.get_classifier()
        for name, module in model.named_modules():
            if module is head and isinstance(head, nn.Module):
                classifier_keys = {k for k in target if k.startswith(name + ".")}
    missing = sorted(set(target) - set(state) - classifier_keys)
    unexpected = sorted(set(state) - set(target))
    bad_shapes = [k for k in state if k in target and tuple(state[k].shape) != tuple(target[k].shape)]
    if missing or unexpected or bad_shapes:
        raise EncoderLoadError(
            f"{path}: weights ({exported or 'unknown arch'}) do not fit model {arch or type(model).__name__}: "
            f"{len(missing)} missing, {len(unexpected)} unexpected, {len(bad_shapes)} wrong-shape tensors "
            f"(e.g. {(missing + unexpected + bad_shapes)[:3]})"
        )
    model.load_state_dict(state, strict=False)
    return model


def checkpoint_encoder(checkpoint: str | os.PathLike) -> tuple[nn.Module, str, dict[str, Any]]:
    """The query encoder of a pretraining checkpoint, its architecture and the metadata its export records.

    What ``grmc export`` writes, in memory: the method is rebuilt with
    :func:`grmc_plugin.training.method_from_checkpoint` (weights checked, read
    with ``weights_only=True``), and the metadata is the method's own plus the
    checkpoint's path and step, exactly as :func:`export_checkpoint` writes
    it. Rebuilding the method draws random initial weights before the
    checkpoint's replace them; that happens on a forked RNG, so loading a
    checkpoint never moves the caller's seed stream. A missing or foreign
    file is a :class:`~grmc_plugin.errors.CheckpointError` naming it.

        >>> checkpoint_encoder("nowhere.ckpt")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        grmc_plugin.errors.CheckpointError: nowhere.ckpt: ...
    """
    # imported here: training imports export (a cycle at the top)
    from grmc_plugin.checkpoints import load_checkpoint
    from grmc_plugin.training import method_from_checkpoint

    with torch.random.fork_rng(devices=[]):
        method = method_from_checkpoint(checkpoint)
    step = int(load_checkpoint(checkpoint, mmap=True).get("global_step", 0))  # mmap: a second read costs nothing
    meta = {**method.export_metadata(), "source_checkpoint": str(Path(checkpoint).resolve()), "global_step": step}
    return method.query_encoder, method.arch, _metadata(method.arch, meta)


def export_checkpoint(checkpoint: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Export the query encoder of a pretraining checkpoint to ``path`` (what ``grmc export`` does).

    ``path`` is a ``.safetensors`` file or a directory, as for :func:`export_encoder`.

        >>> export_checkpoint("nowhere.ckpt", "enc.safetensors")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        grmc_plugin.errors.CheckpointError: nowhere.ckpt: ...
    """
    encoder, arch, meta = checkpoint_encoder(checkpoint)
    return export_encoder(encoder, path, arch=arch, metadata=meta)


def timm_overlay(path: str | os.PathLike) -> dict[str, Any]:
    """``pretrained_cfg_overlay`` that makes timm load an exported ``.safetensors`` file."""
    return {"file": str(path), "num_classes": 0}


# --------------------------------------------------------------------------------------
# timm model names for GRMC encoders: ``grmc_resnet50.nyu`` and ``grmc_densenet161.nyu``
# --------------------------------------------------------------------------------------
GRMC_TIMM_ARCHS = ("resnet50", "densenet161", "resnet18")
_REGISTERED = False


def _make_builder(arch: str):
    def builder(pretrained: bool = False, pretrained_cfg: Any = None, pretrained_cfg_overlay: Any = None, **kwargs: Any):
        name = f"grmc_{arch}"
        if pretrained_cfg is None or isinstance(pretrained_cfg, str):
            cfg = get_pretrained_cfg(f"{name}.{pretrained_cfg or 'nyu'}")
            cfg_dict = cfg.to_dict() if cfg is not None else {}
        else:
            cfg_dict = dict(pretrained_cfg if isinstance(pretrained_cfg, Mapping) else pretrained_cfg.to_dict())
        cfg_dict.update(dict(pretrained_cfg_overlay or {}))
        cfg_dict["architecture"] = arch
        if pretrained and not cfg_dict.get("file"):
            raise RuntimeError(
                f"{name}: GRMC weights are never downloaded; pass "
                "pretrained_cfg_overlay=dict(file='path/to/encoder.safetensors')"
            )
        return timm.create_model(arch, pretrained=pretrained, pretrained_cfg=cfg_dict, **kwargs)

    builder.__name__ = f"grmc_{arch}"
    builder.__qualname__ = builder.__name__
    builder.__module__ = __name__
    builder.__doc__ = f"timm {arch} with GRMC-pretrained weights from a local export (tag .nyu)."
    return builder


def register_grmc_models() -> list[str]:
    """Register ``grmc_<arch>`` (tag ``.nyu``) model names with timm's public registry.

    The names only fix the architecture and preprocessing; the weights always
    come from a file the user points to via ``pretrained_cfg_overlay``.
    """
    global _REGISTERED
    names = [f"grmc_{a}" for a in GRMC_TIMM_ARCHS]
    if _REGISTERED:
        return names

    cfgs = {}
    for arch in GRMC_TIMM_ARCHS:
        base = get_pretrained_cfg(arch)
        base_dict = base.to_dict() if base is not None else {}
        keep = {k: base_dict[k] for k in ("input_size", "mean", "std", "first_conv", "classifier", "pool_size", "crop_pct", "interpolation") if k in base_dict}
        cfgs[f"grmc_{arch}.nyu"] = dict(keep, num_classes=0, license="mit", notes=("GRMC gradient-field MoCo on NYU Depth v2",))
    default_cfgs = generate_default_cfgs(cfgs)

    module = sys.modules[__name__]
    for arch in GRMC_TIMM_ARCHS:
        fn = _make_builder(arch)
        setattr(module, fn.__name__, fn)
        # register_model reads default_cfgs from the function's module.
        module.default_cfgs = default_cfgs  # type: ignore[attr-defined]
        register_model(fn)
    _REGISTERED = True
    return names
