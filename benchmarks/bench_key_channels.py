"""Is shipping GradMoCo's key as one channel (and repeating it on the device) a real saving?

Usage::

    python benchmarks/bench_key_channels.py [--device auto|cpu|cuda] [--quick]
        [--data DIR] [--batch-size 64] [--input-size 224 224] [--workers 0 2] [--rounds 3]

The gradient field is one channel; an RGB encoder wants three. GradMoCo's
loader ships the one-channel field and ``prepare_key`` repeats it on the
training device; the alternative repeats it in the loader (``key_channels=3``
of ``GradientFieldPairTransform``). For both, on the same images and crops:

* the bytes of a (query, key) batch, which DataLoader workers pass through
  shared memory and which the host-to-device copy moves;
* DataLoader images/s with each worker count, the two settings interleaved
  over ``--rounds`` rounds (median), so a change of the machine's load does not
  pass for a difference;
* on CUDA, the pinned host-to-device copy of one batch (ms, median of 20).

Prints one markdown table and a verdict. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_loader import loader_throughput, write_jpeg_folder  # noqa: E402  (a sibling script)
from bench_pretrain_step import machine_lines, pick_device, sync  # noqa: E402


def _model(channels: int, batch: int, size: tuple[int, int]):
    from grmc_plugin import GradMoCo

    model = GradMoCo(arch="resnet18", input_size=size, batch_size=batch, queue_size=4 * batch)
    model.pair_transform.key_channels = channels  # the loader's side only; prepare_key takes either
    return model


def _batch_bytes(model, dataset, batch: int) -> tuple[int, int]:
    query, key = model.collate_fn()([dataset[i] for i in range(batch)])
    return query.numel() * query.element_size(), key.numel() * key.element_size()


def _copy_ms(model, dataset, batch: int, device: torch.device) -> float | None:
    if device.type != "cuda":
        return None
    query, key = (t.pin_memory() for t in model.collate_fn()([dataset[i] for i in range(batch)]))
    times = []
    for _ in range(25):
        sync(device)
        t0 = time.perf_counter()
        query.to(device, non_blocking=True), key.to(device, non_blocking=True)
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times[5:]) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument("--quick", action="store_true", help="small batches, one round (smoke run)")
    parser.add_argument("--data", help="folder of images (default: temporary 480x640 JPEGs)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--input-size", type=int, nargs=2, default=[224, 224], metavar=("H", "W"))
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    device = pick_device(args.device, parser)
    size = tuple(args.input_size)
    batch, rounds = (8, 1) if args.quick else (args.batch_size, args.rounds)
    max_batches = 2 if args.quick else 6

    from grmc_plugin.data.folder import ImageFolder

    tmp = tempfile.TemporaryDirectory(prefix="grmc_bench_key_")
    folder = Path(args.data) if args.data else write_jpeg_folder(Path(tmp.name), batch * (max_batches + 2))
    dataset = ImageFolder(folder)
    models = {c: _model(c, batch, size) for c in (1, 3)}
    rates: dict[tuple[int, int], list[float]] = {}
    for _ in range(rounds):
        for w in args.workers:
            for c, model in models.items():
                torch.manual_seed(0)
                rates.setdefault((c, w), []).append(loader_throughput(dataset, model, batch, w, max_batches)[0])

    print(f"### GradMoCo key: one channel vs three (batch {batch}, {size[0]}x{size[1]}, {rounds} rounds)\n")
    print("\n".join(machine_lines(device)) + "\n")
    print("| key channels | query + key MB per batch | "
          + " | ".join(f"images/s, {w} workers" for w in args.workers) + " | H2D copy ms |")
    print("|---:|---:|" + "---:|" * len(args.workers) + "---:|")
    sizes = {}
    for c, model in models.items():
        q, k = _batch_bytes(model, dataset, batch)
        sizes[c] = q + k
        copy = _copy_ms(model, dataset, batch, device)
        print(f"| {c} | {q / 2**20:.1f} + {k / 2**20:.1f} = {(q + k) / 2**20:.1f} | "
              + " | ".join(f"{statistics.median(rates[c, w]):.1f}" for w in args.workers)
              + f" | {'-' if copy is None else f'{copy:.2f}'} |")
    gains = {w: statistics.median(rates[1, w]) / statistics.median(rates[3, w]) for w in args.workers}
    print(f"\nVerdict: one channel moves {sizes[1] / sizes[3]:.0%} of the bytes of three; the loader's images/s "
          "change by " + ", ".join(f"{g - 1:+.1%} with {w} workers" for w, g in gains.items())
          + " (one channel against three).")


if __name__ == "__main__":
    main()
