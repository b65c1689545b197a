"""The paper's experiments as resumable grids (``grmc benchmark``) and a CPU-sized demo (``grmc demo``).

``run_benchmark(BenchmarkSettings(...))`` runs the three tables of the paper's
Experiments section:

* Table 1 -- every pretraining method (random, imagenet, rotation, exemplar,
  moco, grmc) x every depth head (DenseDepth on DenseNet-161, FCRN on
  ResNet-50; ``arch=`` overrides both): pretrain on the unlabeled images,
  fine-tune on all labels, evaluate d1 d2 d3 rel rms log10;
* Table 2 -- DenseDepth from random and grmc with 1 / 3 / 5 / 10 % of the
  labels, and the label-efficiency factor (:func:`label_efficiency`); on the
  embedded scenes also the image-blind ``prior`` row (each seed's labeled
  depth maps averaged, :mod:`~grmc_plugin.experiments.prior`);
* Table 3 -- the NYU-fine-tuned DenseDepth models of random / rotation / moco
  / grmc, zero-shot on Make3D (rel rms log10). Without a Make3D folder they
  are scored on a *shifted synthetic* split instead (unseen scenes, sensor
  holes, stronger RGB noise), which is labelled as such and never as Make3D.

Every cell is a run directory under ``out/`` with a ``cell.json`` written
atomically when it is complete; a rerun skips complete cells and resumes
interrupted ones from their last checkpoint. ``results.md`` lays the numbers
out like the paper (mean ± sample std over seeds; the paper's own numbers next
to them only when the data is NYU Depth v2) and ``results.csv`` has one row
per cell, seed and evaluation set with every metric.

``run_demo(DemoSettings())`` is the main job on the embedded synthetic scenes:
pretrain grmc and moco, fine-tune DenseDepth from grmc, moco and random
initialisations with few labels over several seeds, evaluate (next to the
image-blind label-mean prior), and write a report (Figs. 3-5 of the paper, a label-efficiency curve, training curves,
``index.md`` / ``index.html``).

The modules: :mod:`~grmc_plugin.experiments.paper` (the tables' methods,
heads, label fractions and the paper's numbers), :mod:`~grmc_plugin.experiments.efficiency`
(label efficiency), :mod:`~grmc_plugin.experiments.claim` (whether a run reproduces the paper's
claim), :mod:`~grmc_plugin.experiments.cells` (resumable cells and
their data), :mod:`~grmc_plugin.experiments.benchmark` (the grid),
:mod:`~grmc_plugin.experiments.tables` (``results.md``),
:mod:`~grmc_plugin.experiments.prior` (the image-blind baseline) and
:mod:`~grmc_plugin.experiments.demo` (the demo and its report). The command
lines (``grmc benchmark`` / ``grmc demo``) are in :mod:`~grmc_plugin.experiments.commands`.

Example (seconds on a CPU; ``tiny`` settings are for tests only)::

    >>> from grmc_plugin.experiments import label_efficiency
    >>> random_d1 = {0.01: 0.469, 0.03: 0.530, 0.05: 0.623, 0.10: 0.685}   # the paper's Table 2
    >>> label_efficiency(random_d1, target=0.598, at=0.01).text
    '4.4x'
"""

from grmc_plugin.experiments.benchmark import BenchmarkSettings, run_benchmark
from grmc_plugin.experiments.cells import CellSettingsError, materialize_unlabeled
from grmc_plugin.experiments.demo import DemoSettings, demo_table, demo_verdict, run_demo
from grmc_plugin.experiments.efficiency import LabelEfficiency, label_efficiency
from grmc_plugin.experiments.paper import (
    PAPER_TABLE1,
    PAPER_TABLE2,
    PAPER_TABLE3,
    TABLE1_METHODS,
    TABLE2_METHODS,
    TABLE3_METHODS,
)
from grmc_plugin.experiments.tables import benchmark_markdown

__all__ = [
    "TABLE1_METHODS",
    "TABLE2_METHODS",
    "TABLE3_METHODS",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "LabelEfficiency",
    "label_efficiency",
    "CellSettingsError",
    "BenchmarkSettings",
    "run_benchmark",
    "DemoSettings",
    "run_demo",
    "demo_table",
    "demo_verdict",
    "benchmark_markdown",
    "materialize_unlabeled",
]
