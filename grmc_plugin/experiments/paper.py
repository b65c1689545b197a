"""What the paper's Experiments section compares, and its own numbers.

The method and head lists of Tables I-III, the label fractions and metric
columns, the paper's results (shown only next to NYU Depth v2 results) and the
synthetic stand-in splits (for Make3D, and the demo's validation split).
"""

from __future__ import annotations

from grmc_plugin.depth import DEFAULT_ARCH

__all__ = [
    "TABLE1_METHODS",
    "TABLE2_METHODS",
    "TABLE3_METHODS",
    "HEADS",
    "LABEL_FRACTIONS",
    "ROW_METRICS",
    "ZERO_SHOT_METRICS",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "SHIFT_SPLIT",
    "SHIFT_DESCRIPTION",
    "VALIDATION_SPLIT",
]

TABLE1_METHODS = ("random", "imagenet", "rotation", "exemplar", "moco", "grmc")
TABLE2_METHODS = ("random", "grmc")
TABLE3_METHODS = ("random", "rotation", "moco", "grmc")
HEADS = ("densedepth", "fcrn")
LABEL_FRACTIONS = (0.01, 0.03, 0.05, 0.10)
ROW_METRICS = ("d1", "d2", "d3", "rel", "rms", "log10")
ZERO_SHOT_METRICS = ("rel", "rms", "log10")
HEAD_TITLES = {"densedepth": "DenseDepth", "fcrn": "FCRN"}

# The paper's numbers (NYU Depth v2 test, 654 images; Make3D Test134). Facts from
# the paper's Tables I-III, shown only next to NYU results.
PAPER_TABLE1: dict[tuple[str, str], dict[str, float]] = {
    ("densedepth", "random"): dict(d1=0.743, d2=0.932, d3=0.980, rel=0.175, rms=0.599, log10=0.073),
    ("densedepth", "imagenet"): dict(d1=0.826, d2=0.967, d3=0.999, rel=0.131, rms=0.484, log10=0.057),
    ("densedepth", "rotation"): dict(d1=0.693, d2=0.911, d3=0.974, rel=0.189, rms=0.666, log10=0.082),
    ("densedepth", "exemplar"): dict(d1=0.516, d2=0.810, d3=0.938, rel=0.255, rms=0.923, log10=0.117),
    ("densedepth", "moco"): dict(d1=0.755, d2=0.933, d3=0.981, rel=0.168, rms=0.592, log10=0.071),
    ("densedepth", "grmc"): dict(d1=0.801, d2=0.952, d3=0.986, rel=0.147, rms=0.532, log10=0.062),
    ("fcrn", "random"): dict(d1=0.672, d2=0.899, d3=0.969, rel=0.207, rms=0.710, log10=0.087),
    ("fcrn", "grmc"): dict(d1=0.709, d2=0.917, d3=0.976, rel=0.192, rms=0.656, log10=0.080),
}
PAPER_TABLE2: dict[str, dict[float, dict[str, float]]] = {
    "random": {
        0.01: dict(d1=0.469, d2=0.767, d3=0.909),
        0.03: dict(d1=0.530, d2=0.813, d3=0.931),
        0.05: dict(d1=0.623, d2=0.878, d3=0.960),
        0.10: dict(d1=0.685, d2=0.909, d3=0.973),
    },
    "grmc": {
        0.01: dict(d1=0.598, d2=0.870, d3=0.957),
        0.03: dict(d1=0.654, d2=0.904, d3=0.974),
        0.05: dict(d1=0.701, d2=0.921, d3=0.978),
        0.10: dict(d1=0.737, d2=0.934, d3=0.984),
    },
}
PAPER_TABLE3: dict[str, dict[str, float]] = {
    "random": dict(rel=0.355, rms=10.82, log10=0.479),
    "rotation": dict(rel=0.379, rms=11.08, log10=0.497),
    "moco": dict(rel=0.349, rms=10.83, log10=0.476),
    "grmc": dict(rel=0.339, rms=10.68, log10=0.468),
}

# The held-out synthetic split that stands in for Make3D when no Make3D folder is
# given: scenes from another base seed, Kinect-like holes in the ground truth and
# four times the RGB noise of the training renders.
SHIFT_SPLIT = dict(split="test", seed=7, sensor_dropout=True, rgb_noise=6.0)
SHIFT_DESCRIPTION = (
    "shifted synthetic split (NOT Make3D): unseen scenes (SyntheticRGBD test split, base seed 7), "
    "sensor_dropout=True, rgb_noise=6.0 (training renders: 1.5)"
)
# The demo's validation split (used to choose its defaults, never the test split).
VALIDATION_SPLIT = dict(split="train", seed=1)


def arch_for(head: str, arch: str | None) -> str:
    """The encoder of ``head`` in the grid: ``arch`` when given, else the paper's (DenseNet-161 / ResNet-50)."""

    return arch or DEFAULT_ARCH[head]
