"""Training-step cost of every trainable pretraining method relative to MoCo, on one backbone / input / batch.

Usage::

    python benchmarks/step_cost.py [--device auto|cpu|cuda] [--quick] [--arch resnet18]
        [--batch-size 32] [--input-size 48 64] [--rounds N] [--threads N] [--methods moco grmc ...]

What is timed: one optimizer step as ``grmc pretrain`` takes it (the method's
``training_step``: momentum updates, key encoder, query encoder forward +
backward, loss, SGD update with ``lr_schedule="constant"``), on batches built
by each method's own ``collate_fn`` *before* timing, so data loading and
augmentation are excluded. The variants share the process and are
interleaved step by step (the order alternates every round), after a warm-up,
so a change of machine load hits all of them.

Each method runs with its own defaults except the shared MoCo settings of
``grmc demo`` (queue 512, key momentum 0.99, 4 shuffle-BN groups) for the
methods that take them, and ``num_exemplars`` = 8 batches of images for
Exemplar-CNN. VICRegL's expander is 4x the encoder's width by default (2048
for a ResNet-18); ``vicregl_8192`` is the paper's ResNet-50 width, 8192, whose
covariance term dominates the step.

Memory: each method once more in a fresh process (so no other model's
freed memory is resident), after building its model and batches and one
untimed step (which allocates SGD's momentum buffers): the peak over two more
steps above what was held before them, i.e. the step's activations and
temporaries (the gradients of the previous step are held before it, freed and
made again); on Linux resident memory (``VmHWM`` reset through
``/proc/self/clear_refs``, with glibc's mmap threshold fixed at 64 KiB so that
freed tensors leave the resident set), on CUDA ``torch.cuda.max_memory_allocated``.
Prints the machine and one markdown table of medians. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pretrain_step import (  # noqa: E402
    machine_lines,
    make_step,
    pick_device,
    source_images,
    sync,
    time_interleaved,
)

MOCO_SETTINGS = dict(queue_size=512, key_momentum=0.99, bn_splits=4)
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "moco": ("moco", MOCO_SETTINGS),
    "grmc": ("grmc", MOCO_SETTINGS),
    "densecl": ("densecl", MOCO_SETTINGS),
    "vicregl": ("vicregl", {}),
    "vicregl_8192": ("vicregl", dict(proj_hidden_dim=8192, proj_out_dim=8192)),
    "detcon": ("detcon", {}),
    "rotation": ("rotation", {}),
    "exemplar": ("exemplar", {}),
}


# ----------------------------------------------------------------------------- memory
def _status_kib(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")  # Linux >= 4.0: VmHWM := VmRSS
        return True
    except OSError:
        return False


def step_memory_mib(step: Callable[[tuple], float], batches: list, device: torch.device) -> float | None:
    """Peak memory of two steps above the memory held before them (MiB); None where it cannot be read."""
    sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
    elif _reset_peak_rss() and _status_kib("VmHWM") is not None:
        before = (_status_kib("VmRSS") or 0) * 1024
    else:
        return None
    for batch in batches[:2]:
        step(batch)
    sync(device)
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else (_status_kib("VmHWM") or 0) * 1024
    return (peak - before) / 2**20


def memory_in_fresh_process(name: str, args: argparse.Namespace) -> float | None:
    """:func:`step_memory_mib` of one variant, measured by this script in a new process."""
    import json
    import subprocess

    argv = [sys.executable, __file__, "--memory-of", name, "--device", args.device, "--arch", args.arch,
            "--batch-size", str(args.batch_size), "--input-size", *map(str, args.input_size)]
    if args.threads:
        argv += ["--threads", str(args.threads)]
    # a fixed mmap threshold: glibc then returns every freed tensor of >= 64 KiB to the system at once, so
    # resident memory follows what the step holds rather than what malloc keeps cached from earlier steps
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}
    done = subprocess.run(argv, capture_output=True, text=True, env=env)
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    return json.loads(lines[-1])["mib"] if done.returncode == 0 and lines else None


# ----------------------------------------------------------------------------- models and batches
def build(names: list[str], arch: str, batch_size: int, input_size: tuple[int, int], device: torch.device
          ) -> tuple[dict[str, Any], dict[str, list]]:
    """Every variant's model (lr constant: plain SGD) and 3 of its pre-built batches, on the device."""
    from grmc_plugin.registry import get_method

    h, w = input_size
    images = source_images(3 * batch_size, (int(h * 1.25), int(w * 1.25)))  # sources a bit larger than the crop
    models, batches = {}, {}
    for name in names:
        method, extra = VARIANTS[name]
        kwargs = dict(arch=arch, batch_size=batch_size, input_size=input_size, lr_schedule="constant", **extra)
        if method == "exemplar":
            kwargs["num_exemplars"] = 8 * batch_size
        torch.manual_seed(0)
        model = get_method(method)(**kwargs).to(device).train()
        collate = model.collate_fn()
        items: list[Any] = images
        if method == "exemplar":
            items = [{"rgb": img, "exemplar": i % kwargs["num_exemplars"]} for i, img in enumerate(images)]
        built = [collate(items[b * batch_size:(b + 1) * batch_size]) for b in range(3)]
        batches[name] = [tuple(t.to(device) for t in batch) for batch in built]
        models[name] = model
    return models, batches


# ----------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument("--quick", action="store_true", help="fewer rounds (smoke run)")
    parser.add_argument("--arch", default="resnet18")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--input-size", type=int, nargs=2, default=(48, 64), metavar=("H", "W"))
    parser.add_argument("--rounds", type=int, default=None, help="timed steps per variant (default 3 quick, 10 full)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed steps per variant (default 1 quick, 2 full)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--methods", nargs="+", default=list(VARIANTS), choices=list(VARIANTS),
                        help="variants to time (moco is always added: the ratios are to it)")
    parser.add_argument("--memory-of", choices=list(VARIANTS), help=argparse.SUPPRESS)  # the fresh process's job
    args = parser.parse_args()
    device = pick_device(args.device, parser)
    if args.threads:
        torch.set_num_threads(args.threads)
    input_size = (int(args.input_size[0]), int(args.input_size[1]))
    if args.memory_of:
        import json

        models, batches = build([args.memory_of], args.arch, args.batch_size, input_size, device)
        step = make_step(models[args.memory_of], device, "32")
        step(batches[args.memory_of][2])  # the momentum buffers: held before the measured steps
        print(json.dumps({"mib": step_memory_mib(step, batches[args.memory_of], device)}))
        return
    rounds = args.rounds or (3 if args.quick else 10)
    warmup = args.warmup if args.warmup is not None else (1 if args.quick else 2)
    names = ["moco", *[n for n in args.methods if n != "moco"]]
    machine = machine_lines(device)  # the load average before we add to it

    models, batches = build(names, args.arch, args.batch_size, input_size, device)
    steps = {name: make_step(m, device, "32") for name, m in models.items()}
    t0 = time.perf_counter()
    times = time_interleaved(steps, batches, rounds, warmup, device)
    elapsed = time.perf_counter() - t0
    memory = {name: memory_in_fresh_process(name, args) for name in names}

    wall = {n: np.asarray(t["wall"]) * 1e3 for n, t in times.items()}
    cpu = {n: np.asarray(t["cpu"]) * 1e3 for n, t in times.items()}
    med = {n: float(np.median(v)) for n, v in wall.items()}
    med_cpu = {n: float(np.median(v)) for n, v in cpu.items()}
    print(f"### Pretraining step cost vs MoCo ({args.arch}, batch {args.batch_size}, {input_size[0]}x{input_size[1]}, "
          f"{device.type}, float32)\n")
    print("\n".join(machine))
    print(f"- {rounds} interleaved timed steps per variant after {warmup} warm-up steps, pre-built batches (data "
          f"loading and augmentation excluded); {elapsed:.0f} s of timing; MoCo settings {MOCO_SETTINGS}")
    load = " / ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    print(f"- load average {load} at the end\n")
    mem_label = "peak step memory MiB (CUDA alloc.)" if device.type == "cuda" else "peak step RSS MiB"
    print(f"| method | trainable params (M) | median ms/step (wall) | ratio to MoCo | median of paired ratios "
          f"| median CPU ms/step | CPU ratio to MoCo | {mem_label} |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name in names:
        params = sum(p.numel() for p in models[name].parameters() if p.requires_grad) / 1e6
        paired = float(np.median(wall[name] / wall["moco"]))
        mem_text = f"{memory[name]:.0f}" if memory[name] is not None else "n/a"
        print(f"| {name} | {params:.1f} | {med[name]:.0f} | {med[name] / med['moco']:.2f} | {paired:.2f} "
              f"| {med_cpu[name]:.0f} | {med_cpu[name] / med_cpu['moco']:.2f} | {mem_text} |")


if __name__ == "__main__":
    main()
