"""The training curves of a ``grmc demo`` run as numbers: what its report plots, over every seed.

The report draws one seed's curves; docs/results.md quotes the fine-tuning
validation d1 as a mean over all fine-tuning seeds and the pretraining loss and
similarities over windows of steps. This prints both from the run directory's
``metrics.csv`` files, so those numbers come from a command::

    python benchmarks/run_curves.py runs/demo
    python benchmarks/run_curves.py runs/demo --windows 0-49 75-124 --labels 10

* fine-tuning: for each protocol, init and label budget, the mean ``val/d1``
  over the seeds at every validation step (and how many seeds logged it);
* pretraining: for each method and pretraining seed, the probe's d1 / rel at
  every probed step and, per window of steps, the mean [min, max] of the
  logged per-batch ``train/loss``, ``train/pos_sim``, ``train/neg_sim`` and
  ``train/batch_sim``.

A resumed run logs to several ``logs/version_N`` folders; they are merged, the
later version winning where two logged the same step.
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path
from statistics import mean
from typing import Iterable

PRETRAIN_KEYS = ("train/loss", "train/pos_sim", "train/neg_sim", "train/batch_sim")


def read_metrics(run_dir: Path) -> dict[int, dict[str, float]]:
    """``{step: {metric: value}}`` over every ``logs/version_N/metrics.csv`` of ``run_dir``, later versions last."""
    files = sorted(run_dir.glob("logs/version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[1]))
    steps: dict[int, dict[str, float]] = {}
    for f in files:
        with open(f, newline="") as fh:
            for row in csv.DictReader(fh):
                if not row.get("step"):
                    continue
                values = {k: float(v) for k, v in row.items() if k not in ("step", "epoch") and v not in ("", None)}
                steps.setdefault(int(row["step"]), {}).update(values)
    return steps


def _seed_dirs(parent: Path) -> list[tuple[int, Path]]:
    found = [(int(m.group(1)), p) for p in parent.glob("seed*") if (m := re.fullmatch(r"seed(\d+)", p.name))]
    return sorted(found)


def finetune_curves(out: Path, labels: int | None = None) -> list[str]:
    """One line per (protocol, init, labels): mean val/d1 over seeds at each validation step."""
    lines = []
    for protocol in ("finetune", "frozen"):
        for method_dir in sorted((out / protocol).glob("*")):
            for label_dir in sorted(method_dir.glob("labels*"), key=lambda p: int(p.name[6:] or 0)):
                n = int(label_dir.name[6:])
                if labels is not None and n != labels:
                    continue
                per_step: dict[int, list[float]] = {}
                for _, run in _seed_dirs(label_dir):
                    for step, values in read_metrics(run).items():
                        if "val/d1" in values:
                            per_step.setdefault(step, []).append(values["val/d1"])
                if per_step:
                    seeds = max(map(len, per_step.values()))
                    cells = " ".join(f"{s}:{mean(v):.3f}" + ("" if len(v) == seeds else f"(n={len(v)})")
                                     for s, v in sorted(per_step.items()))
                    lines.append(f"{protocol:8s} {method_dir.name:8s} {n:4d} labels, {seeds} seeds, val/d1 at step: "
                                 + cells)
    return lines


def _window_text(steps: dict[int, dict[str, float]], key: str, lo: int, hi: int) -> str:
    values = [v[key] for s, v in steps.items() if lo <= s <= hi and key in v]
    if not values:
        return "-"
    return f"{mean(values):.3f} [{min(values):.3f}, {max(values):.3f}]"


def pretrain_curves(out: Path, windows: Iterable[tuple[int, int]]) -> list[str]:
    """Per pretraining run: the probe at each probed step, then each window's mean [min, max] per metric."""
    lines = []
    windows = list(windows)
    for method_dir in sorted((out / "pretrain").glob("*")):
        for seed, run in _seed_dirs(method_dir):
            steps = read_metrics(run)
            probe = [(s, v["probe/d1"], v.get("probe/rel")) for s, v in sorted(steps.items()) if "probe/d1" in v]
            lines.append(f"{method_dir.name} seed {seed}: probe d1 / rel at step "
                         + " ".join(f"{s}:{d1:.3f}/{rel:.3f}" if rel is not None else f"{s}:{d1:.3f}"
                                    for s, d1, rel in probe))
            for lo, hi in windows:
                lines.append(f"  steps {lo}-{hi}: " + "; ".join(
                    f"{key[6:]} {_window_text(steps, key, lo, hi)}" for key in PRETRAIN_KEYS))
    return lines


def _window(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)-(\d+)", text)
    if not m or int(m.group(1)) > int(m.group(2)):
        raise argparse.ArgumentTypeError(f"a window is FIRST-LAST steps, e.g. 0-49, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a grmc demo output directory (e.g. runs/demo)")
    parser.add_argument("--windows", type=_window, nargs="+", default=[(0, 49), (50, 99), (100, 124)],
                        help="pretraining step windows FIRST-LAST (default: 0-49 50-99 100-124)")
    parser.add_argument("--labels", type=int, default=None, help="only this label budget's fine-tuning curves")
    args = parser.parse_args(argv)
    if not any((args.run / d).is_dir() for d in ("pretrain", "finetune", "frozen")):
        print(f"error: {args.run}: not a grmc demo output directory (no pretrain/, finetune/ or frozen/ in it)",
              file=sys.stderr)
        return 2
    print("# fine-tuning validation d1, mean over seeds\n")
    print("\n".join(finetune_curves(args.run, args.labels)) or "(no validation curves logged)")
    print("\n# pretraining: probe, and per window the per-batch mean [min, max]\n")
    print("\n".join(pretrain_curves(args.run, args.windows)) or "(no pretraining runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
