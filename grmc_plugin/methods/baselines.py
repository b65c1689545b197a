"""Deprecated: the baselines now live one per module; import them from there.

=============================================  ====================================
old name (``grmc_plugin.methods.baselines``)    new home
=============================================  ====================================
``MoCoV2``, ``MoCoV2PairTransform``,            :mod:`grmc_plugin.methods.moco`
``ViewPairCollate``
``RotNet``, ``RotationTransform``,              :mod:`grmc_plugin.methods.rotation`
``RotationCollate``
``ExemplarCNN``, ``ExemplarTransform``,         :mod:`grmc_plugin.methods.exemplar`
``ExemplarCollate``, ``ExemplarSubset``,
``hsv_jitter``
``RandomInit``, ``ImageNetInit``,               :mod:`grmc_plugin.methods.initializers`
``RGBCollate``, ``load_timm_backbone``
=============================================  ====================================

The method classes are also exported by :mod:`grmc_plugin.methods` and
:mod:`grmc_plugin`. This module only re-exports, so code written against it
keeps working; importing it warns once (``DeprecationWarning``).
"""

from __future__ import annotations

import warnings

# The private names too: code that reached into the old module keeps working.
from grmc_plugin.methods.classifier import ClassifierPretext as _ClassifierPretext  # noqa: F401
from grmc_plugin.methods.classifier import _classifier  # noqa: F401
from grmc_plugin.methods.exemplar import ExemplarCNN, ExemplarCollate, ExemplarSubset, ExemplarTransform, hsv_jitter
from grmc_plugin.methods.initializers import (  # noqa: F401
    ImageNetInit,
    RandomInit,
    RGBCollate,
    _NoTraining,
    _sha256,
    load_timm_backbone,
)
from grmc_plugin.methods.moco import MoCoV2, MoCoV2PairTransform, ViewPairCollate, _crops_following_aspect  # noqa: F401
from grmc_plugin.methods.moco_base import MoCoBase  # noqa: F401
from grmc_plugin.methods.rotation import RotationCollate, RotationTransform, RotNet
from grmc_plugin.checks import check_prob as _check_prob, check_range as _check_range  # noqa: F401
from grmc_plugin.transforms import _target_ratio, _to_normalized_tensor  # noqa: F401

__all__ = [
    "MoCoV2",
    "RotNet",
    "ExemplarCNN",
    "RandomInit",
    "ImageNetInit",
    "MoCoV2PairTransform",
    "ViewPairCollate",
    "RotationTransform",
    "RotationCollate",
    "ExemplarTransform",
    "ExemplarCollate",
    "ExemplarSubset",
    "RGBCollate",
    "hsv_jitter",
    "load_timm_backbone",
]

warnings.warn(
    "grmc_plugin.methods.baselines is deprecated: import the baselines from grmc_plugin.methods "
    "(or grmc_plugin.methods.moco / .rotation / .exemplar / .initializers)",
    DeprecationWarning,
    stacklevel=2,
)
