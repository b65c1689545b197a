"""The main job on the embedded synthetic scenes (same as ``grmc demo``): 13-18 minutes on 2 CPU cores.

Pretrains grmc and moco on synthetic images, fine-tunes a DenseDepth head from grmc, moco and random
initialisation with 10 labels over five seeds, evaluates next to an image-blind prior, prints the
table and the verdicts and writes a report:

    python examples/demo.py                      # report in runs/demo/report/index.html
    python examples/demo.py --out /tmp/demo --seeds 0 1 2 3 4 5 6 7 8 9   # ten fine-tuning seeds
    python examples/demo.py --validation         # score on held-out training-distribution scenes instead
    python examples/demo.py --labels 100 --finetune-lr-schedule cosine --frozen-readout   # the second readout (README)
"""

import sys

from grmc_plugin.cli import demo_main

if __name__ == "__main__":
    sys.exit(demo_main())
