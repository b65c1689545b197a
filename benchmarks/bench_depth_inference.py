"""Depth-network inference throughput: DenseDepth/DenseNet-161 and FCRN/ResNet-50.

Usage::

    python benchmarks/bench_depth_inference.py [--device auto|cpu|cuda] [--quick]
        [--size 480 640] [--batch-sizes 1 8] [--channels-last] [--bf16]

Times ``DepthNet.forward`` (encoder + head + conversion to metres, output at
half resolution) under ``torch.inference_mode`` on random [0, 1] images, for
the paper's two pairings with randomly initialized weights (speed does not
depend on the weights). Per row: median ms per batch, ms per image and
images/s, after a warm-up. Sizes: 480x640 (NYU), or 240x320 with ``--quick``.
Devices: the CPU, plus CUDA when present (``--device``). ``--channels-last``
adds rows in channels-last memory format, ``--bf16`` rows under bf16 autocast
(CUDA only, where it pays). Prints the machine and one markdown table. Not part
of the test suite.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pretrain_step import machine_lines, sync  # noqa: E402  (a sibling script, not a package)

PAIRS = (("densedepth", "densenet161"), ("fcrn", "resnet50"))


def build_net(head: str, arch: str):
    from grmc_plugin.depth import DepthNet, build_encoder

    torch.manual_seed(0)
    return DepthNet(build_encoder("random", arch, features_only=True)[0], head=head).eval()


def time_forward(net, x: torch.Tensor, device: torch.device, bf16: bool, min_time: float, min_reps: int,
                 warmup: int) -> float:
    """Median seconds per forward of batch ``x``."""
    ctx = torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else nullcontext()
    times = []
    with torch.inference_mode(), ctx:
        for _ in range(warmup):
            net(x)
        sync(device)
        start = time.perf_counter()
        while len(times) < min_reps or time.perf_counter() - start < min_time:
            t0 = time.perf_counter()
            out = net(x)
            sync(device)
            times.append(time.perf_counter() - t0)
    if not torch.isfinite(out.float()).all():
        raise RuntimeError("non-finite depth")
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="auto: the CPU, plus CUDA when available")
    parser.add_argument("--quick", action="store_true", help="240x320 and short timings (smoke run)")
    parser.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"))
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--channels-last", action="store_true", help="add channels-last rows")
    parser.add_argument("--bf16", action="store_true", help="add bf16-autocast rows on CUDA")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads on the CPU")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: torch.cuda.is_available() is False")
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = {"cpu": [torch.device("cpu")], "cuda": [torch.device("cuda")]}.get(args.device)
    if devices is None:
        devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    h, w = args.size or ((240, 320) if args.quick else (480, 640))
    machine = machine_lines(devices[-1])

    rows = []
    for head, arch in PAIRS:
        base = build_net(head, arch)
        for device in devices:
            on_cpu = device.type == "cpu"
            min_time, min_reps, warmup = (0.0, 2, 1) if args.quick and on_cpu else ((1.0, 3, 1) if on_cpu else (2.0, 10, 5))
            variants = [("fp32", False, False)]
            if args.channels_last:
                variants.append(("fp32, channels_last", True, False))
            if args.bf16 and not on_cpu:
                variants.append(("bf16 autocast", False, True))
                if args.channels_last:
                    variants.append(("bf16 autocast, channels_last", True, True))
            for label, cl, bf16 in variants:
                net = base.to(device)
                if cl:
                    net = net.to(memory_format=torch.channels_last)
                for b in args.batch_sizes:
                    x = torch.rand(b, 3, h, w, device=device)
                    if cl:
                        x = x.contiguous(memory_format=torch.channels_last)
                    s = time_forward(net, x, device, bf16, min_time, min_reps, warmup)
                    where = torch.cuda.get_device_name(device) if device.type == "cuda" else \
                        f"cpu, {torch.get_num_threads()} thread(s)"
                    rows.append((f"{head} / {arch}", where, label, b, s))
                net.to(memory_format=torch.contiguous_format)
            base.to("cpu")

    print(f"### Depth inference throughput ({h}x{w} input, output {h // 2}x{w // 2}, torch.inference_mode)\n")
    print("\n".join(machine))
    print(f"- random weights and inputs; mode: {'quick' if args.quick else 'full'}\n")
    print("| head / encoder | device | variant | batch | ms/batch | ms/image | images/s |")
    print("|---|---|---|---:|---:|---:|---:|")
    for name, where, label, b, s in rows:
        print(f"| {name} | {where} | {label} | {b} | {s * 1e3:.1f} | {s * 1e3 / b:.1f} | {b / s:.2f} |")


if __name__ == "__main__":
    main()
