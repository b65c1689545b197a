"""Time of one Adam update of a depth network: torch's per-tensor loop vs foreach vs fused.

Usage::

    python benchmarks/bench_optimizer.py [--arch resnet18] [--head densedepth]
        [--threads 1 2] [--steps 20] [--device cpu|cuda]

What is timed: ``optimizer.step()`` alone, on the trainable parameters of
``DepthModel(encoder="random", arch, head)`` with fixed random gradients,
after three warm-up steps; the median over ``--steps`` steps. This is the
update that ``DepthModel(fused_adam=True)`` (``grmc demo``'s fine-tuning)
replaces: on the CPU torch's default Adam loops over the tensors. Prints one
markdown table. Not part of the test suite's timings (the test runs it for
two steps only).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Sequence

import torch

VARIANTS = {"for-loop (torch's CPU default)": dict(foreach=False), "foreach": dict(foreach=True),
            "fused": dict(fused=True)}


def time_updates(params: Sequence[torch.Tensor], steps: int, **options: bool) -> float:
    """Median milliseconds of one Adam step over ``params`` (their gradients are set)."""
    optimizer = torch.optim.Adam(params, lr=1e-3, **options)
    for _ in range(3):
        optimizer.step()
    times = []
    for _ in range(steps):
        if params[0].device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        optimizer.step()
        if params[0].device.type == "cuda":
            torch.cuda.synchronize()
        times.append((time.perf_counter() - start) * 1000)
    return statistics.median(times)


def main(argv: Sequence[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", default="resnet18")
    p.add_argument("--head", default="densedepth")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    args = p.parse_args(argv)

    from grmc_plugin.depth import DepthModel

    model = DepthModel(encoder="random", arch=args.arch, head=args.head).to(args.device)
    params = [q for q in model.parameters() if q.requires_grad]
    for q in params:
        q.grad = torch.randn_like(q)
    size = sum(q.numel() for q in params) / 1e6
    lines = [f"Adam step, {args.arch} + {args.head}: {size:.1f} M parameters in {len(params)} tensors, "
             f"{args.device}, torch {torch.__version__}, median of {args.steps} steps", "",
             "| torch threads | " + " | ".join(VARIANTS) + " |", "|---|" + "---|" * len(VARIANTS)]
    for threads in args.threads:
        torch.set_num_threads(threads)
        cells = [f"{time_updates(params, args.steps, **options):.1f} ms" for options in VARIANTS.values()]
        lines.append(f"| {threads} | " + " | ".join(cells) + " |")
    report = "\n".join(lines)
    print(report)
    return report


if __name__ == "__main__":
    main()
