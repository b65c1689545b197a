"""grmc_plugin: gradient-field momentum contrast (GRMC) for timm encoders.

    >>> from grmc_plugin import GradMoCo, list_methods
    >>> from grmc_plugin.gradient_field import gradient_field, gradient_field_torch

The gradient field functions are not re-exported here on purpose: a package
attribute named ``gradient_field`` would shadow the ``grmc_plugin.gradient_field``
module.
"""

from grmc_plugin._version import __version__

from grmc_plugin.registry import get_method, list_methods, register_method
from grmc_plugin.methods import ExemplarCNN, GradMoCo, ImageNetInit, MoCoV2, PretrainMethod, RandomInit, RotNet
from grmc_plugin.transforms import GradientFieldCollate, GradientFieldPairTransform
from grmc_plugin.encoders import BuiltEncoder, build_encoder
from grmc_plugin.export import export_checkpoint, export_encoder, load_encoder_into, register_grmc_models, timm_overlay

__all__ = [
    "__version__",
    "GradMoCo",
    "PretrainMethod",
    "MoCoV2",
    "RotNet",
    "ExemplarCNN",
    "RandomInit",
    "ImageNetInit",
    "GradientFieldCollate",
    "GradientFieldPairTransform",
    "register_method",
    "get_method",
    "list_methods",
    "build_encoder",
    "BuiltEncoder",
    "export_encoder",
    "export_checkpoint",
    "load_encoder_into",
    "timm_overlay",
    "register_grmc_models",
]


def __getattr__(name: str):
    # Depth and data pieces import lazily so `import grmc_plugin` stays light.
    lazy = {
        "DepthModel": "grmc_plugin.depth",
        "DepthNet": "grmc_plugin.depth",
        "register_head": "grmc_plugin.depth",
        "list_heads": "grmc_plugin.depth",
        "list_losses": "grmc_plugin.losses",
        "list_depth_formats": "grmc_plugin.data.depth_datasets",
        "predict_depth": "grmc_plugin.depth",
        "evaluate": "grmc_plugin.metrics",
        "compute_depth_metrics": "grmc_plugin.metrics",
        "SyntheticRGBD": "grmc_plugin.data.synthetic",
        "open_dataset": "grmc_plugin.data",
    }
    if name in lazy:
        # lazy: `import grmc_plugin` stays light; the heavy modules load on first use
        import importlib

        return getattr(importlib.import_module(lazy[name]), name)
    raise AttributeError(f"module 'grmc_plugin' has no attribute {name!r}")
