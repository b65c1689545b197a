"""Figures and the index page of ``grmc demo``'s report (the paper's Figs. 3-5 and more).

Every ``plot_*`` function draws one figure, writes it as a PNG atomically (a
killed run never leaves half a file) and returns the path. One module per figure:

* :mod:`.fields` -- :func:`plot_gradient_field`, Fig. 3: image, Sobel
  magnitude ``|E|``, Canny mask ``B`` and gradient field ``G = B * |E|``;
* :mod:`.kernels` -- :func:`plot_first_layer_kernels`, Fig. 5: the first RGB
  convolution's kernels of one or more encoders (e.g. after pretraining /
  after fine-tuning), found by :func:`first_rgb_conv`;
* :mod:`.predictions` -- :func:`plot_predictions`, Fig. 4: RGB, ground truth
  and one depth map per method;
* :mod:`.label_efficiency` -- :func:`plot_label_efficiency`: a metric against
  the fraction of labelled images;
* :mod:`.curves` -- :func:`plot_training_curves`: loss and positive/negative
  similarity from Lightning ``metrics.csv`` files (:func:`read_lightning_metrics`);
* :mod:`.index` -- :func:`write_report_index` ties tables and figures
  together in ``index.md`` and a self-contained ``index.html``;

and two modules they share: :mod:`.figure` (Agg canvas, colours, axes style,
atomic PNG saving) and :mod:`.arrays` (images and depth maps made displayable).

matplotlib is an optional extra (``pip install 'grmc-plugin[viz]'``) imported
only when a figure is drawn; see :mod:`.figure` for why no ``pyplot``.

Each figure module's docstring has a runnable example (:mod:`.fields` draws Fig. 3).
"""

from __future__ import annotations

from grmc_plugin.report.curves import plot_training_curves, read_lightning_metrics
from grmc_plugin.report.fields import plot_gradient_field
from grmc_plugin.report.figure import DEPTH_CMAP, DPI, INVALID_COLOR, method_color  # noqa: F401 (INVALID_COLOR: tests)
from grmc_plugin.report.index import write_report_index
from grmc_plugin.report.kernels import (  # noqa: F401 (kernel_mosaic: imported from here by the tests)
    kernel_mosaic,
    first_layer_kernels,
    first_rgb_conv,
    plot_first_layer_kernels,
)
from grmc_plugin.report.label_efficiency import plot_label_efficiency
from grmc_plugin.report.predictions import plot_predictions

__all__ = [
    "DPI",
    "DEPTH_CMAP",
    "method_color",
    "first_rgb_conv",
    "first_layer_kernels",
    "read_lightning_metrics",
    "plot_gradient_field",
    "plot_first_layer_kernels",
    "plot_predictions",
    "plot_label_efficiency",
    "plot_training_curves",
    "write_report_index",
]
