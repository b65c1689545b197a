"""grmc_plugin: gradient-field momentum contrast (GRMC) for timm encoders.

    >>> from grmc_plugin import GradMoCo, gradient_field, list_methods
"""

__version__ = "0.1.0"

from grmc_plugin.gradient_field import gradient_field
from grmc_plugin.registry import get_method, list_methods, register_method
from grmc_plugin.export import create_encoder, export_encoder, load_encoder_into, timm_overlay, register_grmc_models

__all__ = [
    "__version__",
    "gradient_field",
    "register_method",
    "get_method",
    "list_methods",
    "export_encoder",
    "create_encoder",
    "load_encoder_into",
    "timm_overlay",
    "register_grmc_models",
]
