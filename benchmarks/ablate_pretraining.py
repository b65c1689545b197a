"""Ablate the pretraining defaults that decide whether MoCo learns, on a finished ``--profile cpu`` run.

Usage::

    python benchmarks/ablate_pretraining.py --study runs/profile [--out runs/ablation]
        [--method grmc] [--seeds 0 1] [--variants query01 no_proj_bn] [--jobs 2]

Each variant reruns the study's own pretraining cell (``STUDY/pretrain/METHOD-ARCH-seedN``,
its recorded config) with one setting changed, in a one-thread ``grmc pretrain`` process
like the study's cells, and prints the online depth probe (a ridge readout of log-depth on
the frozen encoder's features, scored on synthetic *validation* scenes) and the loss beside
the study's run:

- ``query01``: the RGB query in [0, 1] like the gradient-field key (``input_standardize:
  false``, the paper's), instead of standardized with the backbone's mean / std;
- ``no_proj_bn``: no BatchNorm in the projection head (``proj_batch_norm: false``, the
  method's default; the study turns it on);
- ``no_shuffle_bn``: no shuffle-BN (``shuffle_bn: false``).

Nothing is fine-tuned or read from the test split, so a default settled here is settled on
validation. Finished variant runs are skipped on a rerun.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from statistics import mean
from typing import Sequence

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run_curves, beside this script
from run_curves import read_metrics  # noqa: E402

VARIANTS = {"query01": {"input_standardize": False}, "no_proj_bn": {"proj_batch_norm": False},
            "no_shuffle_bn": {"shuffle_bn": False}}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ablate_pretraining.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--study", required=True, help="the output folder of a finished grmc benchmark run")
    p.add_argument("--out", default="runs/ablation", help="where the variant runs go")
    p.add_argument("--method", default="grmc")
    p.add_argument("--arch", default="resnet18")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1], help="pretraining seeds of the study")
    p.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=["query01", "no_proj_bn"])
    p.add_argument("--jobs", type=int, default=2, help="variant runs at once (each on one thread)")
    return p


def _study_run(args: argparse.Namespace, seed: int) -> Path:
    run = Path(args.study) / "pretrain" / f"{args.method}-{args.arch}-seed{seed}"
    if not (run / "cell.json").is_file():
        raise SystemExit(f"ablate_pretraining.py: {run} is not a finished pretraining cell (no cell.json)")
    return run


def _local(obj: object, study: Path) -> object:
    """A cell's recorded config with its ``<out>/...`` paths (portable across moves) made real again."""
    if isinstance(obj, dict):
        return {k: _local(v, study) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_local(v, study) for v in obj]
    if isinstance(obj, str) and (obj == "<out>" or obj.startswith("<out>/")):
        return str(study) + obj[len("<out>"):]
    return obj


def _variant_config(args: argparse.Namespace, seed: int, variant: str) -> tuple[Path, dict]:
    cfg = _local(json.loads((_study_run(args, seed) / "cell.json").read_text())["config"], Path(args.study).resolve())
    run_dir = Path(args.out) / f"{args.method}-{variant}-seed{seed}"
    cfg["model"].update(VARIANTS[variant])
    cfg["trainer"]["run_dir"] = str(run_dir)
    return run_dir, cfg


def _run(run_dir: Path, cfg: dict) -> str | None:
    """Pretrain one variant (skipped when finished before); an error message, or None."""
    if (run_dir / "encoder.json").is_file():
        return None  # finished on an earlier invocation
    run_dir.mkdir(parents=True, exist_ok=True)
    config = run_dir / "ablation.yaml"
    config.write_text(yaml.safe_dump(cfg, sort_keys=False), encoding="utf-8")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    resume = ["--resume"] if (run_dir / "checkpoints" / "last.ckpt").is_file() else []  # an interrupted run
    done = subprocess.run([sys.executable, "-m", "grmc_plugin.cli", "pretrain", "--config", str(config),
                           "--no-progress", *resume], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                          text=True)
    if done.returncode:
        tail = done.stderr.strip().splitlines()[-1:] or ["no message"]
        return f"{run_dir}: grmc pretrain failed ({tail[0]})"
    return None


def _summary(label: str, run_dir: Path) -> str:
    steps = read_metrics(run_dir)
    probe = [(s, m["probe/d1"]) for s, m in sorted(steps.items()) if "probe/d1" in m]
    loss = [m["train/loss"] for s, m in sorted(steps.items()) if "train/loss" in m]
    tail = [v for _, v in probe[-3:]]
    curve = " ".join(f"{v:.3f}" for _, v in probe)
    return (f"| {label} | {curve} | {mean(tail):.3f} | {mean(loss[:5]):.2f} -> {mean(loss[-5:]):.2f} |"
            if probe and loss else f"| {label} | (no probe or loss logged) | | |")


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    todo = [_variant_config(args, seed, v) for v in args.variants for seed in args.seeds]
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        errors = [e for e in pool.map(lambda job: _run(*job), todo) if e]
    lines = [f"# {args.method} pretraining ablations on {args.study}", "",
             "| run | probe d1 at each probed step | mean of the last 3 | loss, first -> last 5 logged |",
             "|---|---|---|---|"]
    for seed in args.seeds:
        lines.append(_summary(f"study (seed {seed})", _study_run(args, seed)))
        lines += [_summary(f"{v} (seed {seed})", Path(args.out) / f"{args.method}-{v}-seed{seed}")
                  for v in args.variants]
    print("\n".join(lines))
    for error in errors:
        print(f"ablate_pretraining.py: {error}", file=sys.stderr)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
