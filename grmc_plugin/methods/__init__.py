"""Built-in pretraining methods; importing this package registers them.

``grmc`` (the paper's method) and the baselines it compares against:
``moco``, ``rotation``, ``exemplar``, ``random`` and ``imagenet``.
"""

from grmc_plugin.methods.base import PretrainMethod, method_arguments
from grmc_plugin.methods.grmc import GradientFieldMoCo, GradMoCo, MoCoBase
from grmc_plugin.methods.baselines import ExemplarCNN, ImageNetInit, MoCoV2, RandomInit, RotNet

__all__ = [
    "PretrainMethod",
    "MoCoBase",
    "GradMoCo",
    "GradientFieldMoCo",
    "MoCoV2",
    "RotNet",
    "ExemplarCNN",
    "RandomInit",
    "ImageNetInit",
    "method_arguments",
]
