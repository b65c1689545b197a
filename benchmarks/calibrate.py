"""Calibrate the label-efficiency study on random init and the image-blind prior only.

Usage::

    python benchmarks/calibrate.py [--out runs/calibration] [--labels 10 30 100 300] [--seeds 0 1 2]
        [--epochs 20] [--min-steps 150] [--lr-schedule cosine] [--input-size 72 96] [--train-images 1000]
        [--decoder-width 0.5] [--no-pool]

Two ``grmc demo`` runs with ``--methods random`` on the synthetic *validation*
scenes (never the test split): the budget ladder over ``--seeds``, and one
run of seed 0 on the whole labeled pool (criterion b; ``--no-pool`` skips it;
a ladder whose largest budget is the whole pool is its own criterion b).
Every budget trains ``--epochs`` epochs of its labels, at least
``--min-steps`` steps, with the demo's batch, Adam lr and ``--lr-schedule``.
No pretrained init is trained or read, so the protocol it settles cannot be
tuned toward a method. Prints the per-budget table and criteria (a)-(d)
(:mod:`grmc_plugin.experiments.calibration`) and writes them to
``OUT/calibration.md`` and ``OUT/calibration.json``. Reruns skip finished runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from grmc_plugin.declared import choices
from grmc_plugin.depth import DepthModel
from grmc_plugin.errors import GrmcError
from grmc_plugin.experiments.calibration import calibration_check
from grmc_plugin.experiments.demo import run_demo
from grmc_plugin.experiments.demo_settings import PRECISIONS, DemoSettings
from grmc_plugin.experiments.finetune_view import finetune_value
from grmc_plugin.io import atomic_write, atomic_write_json


def _parser() -> argparse.ArgumentParser:
    d = DemoSettings()
    p = argparse.ArgumentParser(prog="calibrate.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default="runs/calibration", help="run directory (ladder/, pool/, calibration.md)")
    p.add_argument("--labels", nargs="+", type=int, default=[10, 30, 100, 300], help="the budget ladder (counts)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="fine-tuning seeds of the ladder")
    p.add_argument("--epochs", type=int, default=20, help="epochs of each budget's labels")
    model = d.finetune["model"]
    p.add_argument("--min-steps", type=int, default=d.finetune["trainer"]["min_steps"],
                   help="fewest steps of any budget")
    p.add_argument("--lr-schedule", choices=choices(DepthModel, "lr_schedule"),
                   default=finetune_value(model, "lr_schedule"))
    p.add_argument("--lr", type=float, default=finetune_value(model, "lr"), help="Adam lr")
    p.add_argument("--decoder-width", type=float, default=finetune_value(model, "decoder_width"),
                   help="depth head channels / deepest encoder channels")
    p.add_argument("--input-size", nargs=2, type=int, default=list(d.input_size), metavar=("H", "W"))
    p.add_argument("--train-images", type=int, default=d.train_images, help="the pool of labeled training scenes")
    p.add_argument("--val-scenes", type=int, default=d.test_images, help="validation scenes scored")
    p.add_argument("--precision", choices=PRECISIONS, default=d.precision,
                   help="Lightning precision of every run")
    p.add_argument("--no-pool", action="store_true", help="skip the whole-pool run (criterion b)")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: one per core)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _settings(args: argparse.Namespace, out: Path, labels: Sequence[int], seeds: Sequence[int],
              threads: int | None = None) -> DemoSettings:
    jobs = 1 if threads else args.jobs
    return DemoSettings(out=str(out), curve_methods=("random",), smallest_only_methods=(), pretrain_methods=(),
                        whole_pool_methods=None, whole_pool_seeds=None,
                        labels=tuple(labels), seeds=tuple(seeds), pretrain_seeds=(0,), eval_split="validation",
                        finetune={"model": {"lr": args.lr, "lr_schedule": args.lr_schedule,
                                            "decoder_width": args.decoder_width},
                                  "trainer": {"max_epochs": args.epochs, "min_steps": args.min_steps}},
                        input_size=tuple(args.input_size), precision=args.precision,
                        train_images=args.train_images, test_images=args.val_scenes, jobs=jobs,
                        threads=threads, progress=not args.no_progress)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    out = Path(args.out)
    try:
        ladder = run_demo(_settings(args, out / "ladder", args.labels, args.seeds))["results"]
        pool: list = []
        if args.labels and max(args.labels) == args.train_images:
            pool = [r for r in ladder if r["labels"] == args.train_images]  # the ladder's top is the whole pool
        elif not args.no_pool:
            # one cell, one thread like every ladder cell (a cell's numbers depend on its thread count)
            pool = run_demo(_settings(args, out / "pool", [args.train_images], [args.seeds[0]], threads=1))["results"]
        check = calibration_check(ladder, pool)
    except (GrmcError, ValueError) as err:
        print(f"calibrate.py: {err}", file=sys.stderr)
        return 2
    text = "\n".join(["# Calibration: random init and the prior on the validation scenes\n",
                      f"Settings: {args.epochs} epochs of each budget's labels (at least {args.min_steps} steps), "
                      f"Adam {args.lr:g} ({args.lr_schedule}), decoder width {args.decoder_width:g}, "
                      f"input {args.input_size[0]}x{args.input_size[1]}, "
                      f"pool {args.train_images} scenes, seeds {' '.join(map(str, args.seeds))}, "
                      f"{args.val_scenes} validation scenes.\n", check.markdown(), "", check.summary()])
    print(text)
    atomic_write(out / "calibration.md", lambda p: p.write_text(text + "\n", encoding="utf-8"))
    atomic_write_json(out / "calibration.json", {"settings": vars(args), **check.to_dict()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
