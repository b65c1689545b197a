"""The main job on the embedded synthetic scenes (same as ``grmc demo``), sized for 2 CPU cores.

Pretrains grmc and moco on synthetic images, fine-tunes a DenseDepth head from grmc, moco and random
initialisation with 10 labels over three seeds and from random init on the whole pool of 1000 labels
over two (16 epochs of each budget's labels), evaluates next to an image-blind prior, prints the
table, the instrument's calibration (does random init learn from the labels?), the verdicts and the
claim check, and writes a report:

    python examples/demo.py                      # report in runs/demo/report/index.html
    python examples/demo.py --out /tmp/demo --seeds 0 1 2 3 4 5   # six fine-tuning seeds
    python examples/demo.py --validation         # score on held-out training-distribution scenes instead
    python examples/demo.py --methods random --labels 10 30 100 300 1000 --whole-pool-seeds 3 --validation
"""

import sys

from grmc_plugin.cli import demo_main

if __name__ == "__main__":
    sys.exit(demo_main())
