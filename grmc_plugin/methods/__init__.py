"""Built-in pretraining methods; importing this package registers them."""

from grmc_plugin.methods.base import PretrainMethod, method_arguments
from grmc_plugin.methods.grmc import GradientFieldMoCo, GradMoCo, MoCoBase

__all__ = ["PretrainMethod", "MoCoBase", "GradMoCo", "GradientFieldMoCo", "method_arguments"]
