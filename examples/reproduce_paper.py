"""Reproduce the paper's Tables 1-3 (same as ``grmc benchmark``).

    # every cell of all three tables on synthetic data, in minutes on a CPU (numbers mean nothing)
    python examples/reproduce_paper.py --quick --out runs/benchmark_quick
    # CPU-sized grid on the embedded synthetic scenes (hours), three seeds
    python examples/reproduce_paper.py --arch resnet18 --seeds 0 1 2 --out runs/benchmark_synthetic
    # the paper's settings on NYU Depth v2 (GPU; days), with Make3D and the ImageNet row
    python examples/reproduce_paper.py --nyu nyu_data.zip --nyu-test nyu_test.zip --make3d /data/make3d \
        --imagenet-weights densenet161=/weights/densenet161.safetensors resnet50=/weights/resnet50.safetensors

Rerunning the same command skips finished cells and resumes interrupted ones.
Results: OUT/results.md (the paper's layout) and OUT/results.csv (every metric, one row per cell and seed).
"""

import sys

from grmc_plugin.cli import benchmark_main

if __name__ == "__main__":
    sys.exit(benchmark_main())
