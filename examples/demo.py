"""The main job on the embedded synthetic scenes (same as ``grmc demo``): about 15 minutes on 2 CPU cores.

Pretrains grmc and moco on synthetic images, fine-tunes a DenseDepth head from grmc, moco and random
initialisation with few labels over three seeds, evaluates, prints the table and writes a report:

    python examples/demo.py                      # report in runs/demo/report/index.html
    python examples/demo.py --out /tmp/demo --seeds 0 1 2 3 4
    python examples/demo.py --validation         # score on held-out training-distribution scenes instead
"""

import sys

from grmc_plugin.cli import demo_main

if __name__ == "__main__":
    sys.exit(demo_main())
