"""Depth networks: any timm ``features_only`` encoder + a decoder head chosen by name.

Heads are registered like timm models (``register_head``) and built from the
encoder's ``feature_info`` alone, so they fit every backbone (ResNet, DenseNet,
ConvNeXt, EfficientNet, ...). Built-ins:

* ``densedepth`` -- DenseDepth-style U-Net decoder (Alhashim & Wonka 2018); it
  predicts DenseDepth's inverse target ``y = 1000 / depth_cm``;
* ``fcrn`` -- FCRN up-projection decoder (Laina et al. 2016); metric depth.

Where things live:

* :mod:`grmc_plugin.depth.heads` -- the head registry, ``DepthHead`` and the
  defaults a head declares (``output_kind``, ``default_loss``, ``default_arch``);
  ``heads.densedepth`` / ``heads.fcrn`` -- the two built-in heads;
* :mod:`grmc_plugin.depth.encoders` -- the encoder's input ``normalization``; it
  re-exports :func:`grmc_plugin.encoders.build_encoder` (the one encoder factory:
  ``features_only=True`` gives the depth network's encoder), ``he_init_`` and
  ``load_timm_weights`` (checked local timm weights);
* :mod:`grmc_plugin.depth.model` -- ``DepthNet``, the ``DepthModel`` Lightning
  module, ``predict_depth``.

Example::

    >>> from grmc_plugin.depth import DepthModel, list_heads
    >>> list_heads("dense*"), list_heads("fcrn")
    (['densedepth'], ['fcrn'])
    >>> DepthModel(encoder="random", arch="resnet18", head="densedepth").hparams.head
    'densedepth'
"""

from __future__ import annotations

from grmc_plugin.depth.encoders import IMAGENET_PREFIX, BuiltEncoder, build_encoder, he_init_, load_timm_weights
from grmc_plugin.depth.heads import (
    DEFAULT_ARCH,
    DEFAULT_LOSS,
    HEADS,
    DepthHead,
    create_head,
    default_arch_for,
    default_loss_for,
    get_head,
    list_heads,
    register_head,
)

# Importing the built-in heads registers them (the head registry's ``builtin``).
from grmc_plugin.depth.heads.densedepth import DenseDepthHead
from grmc_plugin.depth.heads.fcrn import FCRNHead, UpProjection, unpool2x
from grmc_plugin.depth.model import DepthModel, DepthNet, predict_depth, resize_like

__all__ = [
    "IMAGENET_PREFIX",
    "UpProjection",
    "unpool2x",
    "register_head",
    "get_head",
    "list_heads",
    "create_head",
    "DepthHead",
    "DenseDepthHead",
    "FCRNHead",
    "he_init_",
    "build_encoder",
    "BuiltEncoder",
    "load_timm_weights",
    "DepthNet",
    "DepthModel",
    "predict_depth",
    "resize_like",
    "DEFAULT_ARCH",
    "DEFAULT_LOSS",
    "HEADS",
    "default_arch_for",
    "default_loss_for",
]
