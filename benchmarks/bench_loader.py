"""Does the GradMoCo DataLoader keep up with the training step?

Usage::

    python benchmarks/bench_loader.py [--device auto|cpu|cuda] [--quick]
        [--data DIR] [--arch resnet18] [--batch-size 32] [--input-size 128 128]
        [--workers 0 1 2] [--key-field loader|device]

Measures, for the batches ``grmc pretrain`` builds (``GradientFieldCollate``:
random crop + flip, normalized RGB query, OpenCV gradient-field key):

* DataLoader throughput (images/s, batches/s) with 0, 1, 2 worker processes on
  a folder of JPEGs (``--data``, or 480x640 JPEGs written from scikit-image's
  photographs to a temporary folder) and on the package's synthetic scenes
  (rendered on the fly at the training size, as ``grmc pretrain`` without
  ``--data`` does); the first batch (worker start-up) is not counted;
* the training step of the same setting on pre-built batches (see
  ``bench_pretrain_step.py``);
* the training loop fed by the DataLoader with the largest worker count on the
  JPEG folder, and how long each step waits for its batch: on a machine with
  few cores the workers also compete with the step for the same CPUs.

Prints the machine, one markdown table and a verdict. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pretrain_step import (  # noqa: E402  (a sibling script, not a package)
    DEFAULTS,
    build_batches,
    build_models,
    machine_lines,
    make_step,
    pick_device,
    source_images,
    sync,
    time_interleaved,
)


def write_jpeg_folder(root: Path, n: int, size: tuple[int, int] = (480, 640)) -> Path:
    from PIL import Image

    for i, img in enumerate(source_images(n, size)):
        sub = root / f"scene_{i % 4}"
        sub.mkdir(parents=True, exist_ok=True)
        Image.fromarray(img).save(sub / f"{i:05d}.jpg", quality=90)
    return root


def make_loader(dataset, model, batch_size: int, workers: int) -> DataLoader:
    # the same DataLoader arguments as grmc_plugin.training.pretrain
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        drop_last=True,
        num_workers=workers,
        collate_fn=model.collate_fn(),
        persistent_workers=workers > 0,
        pin_memory=torch.cuda.is_available(),
        generator=torch.Generator().manual_seed(0),
    )


def loader_throughput(dataset, model, batch_size: int, workers: int, max_batches: int) -> tuple[float, float]:
    """(images/s, batches/s) after the first batch."""
    loader = make_loader(dataset, model, batch_size, workers)
    it = iter(loader)
    next(it)  # worker start-up and the first batch are not counted
    n, start = 0, time.perf_counter()
    for _ in range(max_batches):
        try:
            q, _k = next(it)
        except StopIteration:
            break
        n += q.shape[0]
    dt = time.perf_counter() - start
    del it, loader
    return n / dt, n / batch_size / dt


def fed_loop(dataset, model, step, batch_size: int, workers: int, steps: int, warmup: int,
             device: torch.device) -> tuple[list[float], list[float]]:
    """Per step of the training loop that pulls its batches from the DataLoader: (wall seconds, seconds waiting for data)."""
    loader = make_loader(dataset, model, batch_size, workers)
    total, wait = [], []
    it = iter(loader)
    for i in range(warmup + steps):
        sync(device)
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        batch = tuple(t.to(device, non_blocking=True) for t in batch)
        t1 = time.perf_counter()
        step(batch)
        sync(device)
        if i >= warmup:
            total.append(time.perf_counter() - t0)
            wait.append(t1 - t0)
    del it, loader
    return total, wait


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="where the step runs")
    parser.add_argument("--quick", action="store_true", help="few images and steps (smoke run)")
    parser.add_argument("--data", help="folder of images (default: temporary 480x640 JPEGs)")
    parser.add_argument("--arch", default=DEFAULTS["arch"])
    parser.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"])
    parser.add_argument("--input-size", type=int, nargs=2, default=DEFAULTS["input_size"], metavar=("H", "W"))
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--key-field", choices=("loader", "device"), default="loader")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads of the step (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = pick_device(args.device, parser)
    machine = machine_lines(device)
    input_size = tuple(args.input_size)
    batch = args.batch_size
    n_images = batch * (6 if args.quick else 16)
    max_batches = 4 if args.quick else 12
    steps, warmup = (4, 2) if args.quick else (12, 3)

    from grmc_plugin.data.folder import ImageFolder
    from grmc_plugin.data.synthetic import SyntheticRGBD

    models = build_models(args.arch, batch, input_size, queue_size=64 * batch, channels_last=False, device=device)
    name = f"grmc_{args.key_field}"
    model = models[name]
    tmp = tempfile.TemporaryDirectory(prefix="grmc_bench_loader_")
    folder = Path(args.data) if args.data else write_jpeg_folder(Path(tmp.name), n_images)
    sources = {
        f"JPEG folder ({'--data' if args.data else '480x640 photos'})": ImageFolder(folder),
        f"synthetic scenes ({input_size[0]}x{input_size[1]}, rendered per item)": SyntheticRGBD(
            num_images=n_images, size=input_size, split="unlabeled", load_depth=False
        ),
    }

    rows = []
    for label, dataset in sources.items():
        for w in args.workers:
            ips, bps = loader_throughput(dataset, model, batch, w, max_batches)
            rows.append((label, w, ips, bps))

    batches = build_batches(models, 2, device)
    step = make_step(model, device, "32")

    def prebuilt() -> list[float]:
        return time_interleaved({name: step}, {name: batches[name]}, steps, warmup, device)[name]["wall"]

    # pre-built steps before and after the fed loop, so a change of the machine's
    # load during the run does not pass for a cost of the loader
    w_max = max(args.workers)
    before = prebuilt()
    fed, wait = fed_loop(next(iter(sources.values())), model, step, batch, w_max, steps, warmup, device)
    step_s = statistics.median(before + prebuilt())
    fed_s, wait_s = statistics.median(fed), statistics.median(wait)

    print(f"### DataLoader vs training step ({args.arch}, batch {batch}, {input_size[0]}x{input_size[1]}, "
          f"key_field={args.key_field}, step on {device.type})\n")
    print("\n".join(machine))
    print(f"- {len(sources[next(iter(sources))])} images per source, {max_batches} timed batches per loader, "
          f"{steps} timed steps per measurement; mode: {'quick' if args.quick else 'full'}")
    print(f"- load average {' / '.join(f'{v:.2f}' for v in os.getloadavg())} at the end\n")
    print("| what | workers | images/s | batches/s | vs step rate |")
    print("|---|---:|---:|---:|---:|")
    step_rate = 1.0 / step_s
    for label, w, ips, bps in rows:
        print(f"| loader alone: {label} | {w} | {ips:.1f} | {bps:.2f} | {bps / step_rate:.2f}x |")
    print(f"| training step, pre-built batches | - | {batch * step_rate:.1f} | {step_rate:.2f} | 1.00x |")
    print(f"| training loop fed by the loader (first source), median wait for data {wait_s * 1e3:.1f} ms/step "
          f"| {w_max} | {batch / fed_s:.1f} | {1 / fed_s:.2f} | {step_s / fed_s:.2f}x |")

    alone = {(label, w): bps for label, w, _, bps in rows}
    first = next(iter(sources))
    fast_enough = alone[(first, w_max)] >= step_rate
    no_wait = wait_s <= 0.05 * step_s
    keeps_up = fast_enough and no_wait
    print(f"\nVerdict: with {w_max} workers the loader alone delivers {alone[(first, w_max)]:.2f} batches/s "
          f"against {step_rate:.2f} steps/s ({'enough' if fast_enough else 'NOT enough'}); in the fed loop the step "
          f"waits {wait_s * 1e3:.1f} ms for data ({wait_s / step_s:.1%} of a step) and takes {fed_s / step_s:.2f}x "
          f"its pre-built time -> the loader {'keeps up' if keeps_up else 'does NOT keep up'} "
          "(criterion: enough throughput and a median wait <= 5% of the step).")
    tmp.cleanup()


if __name__ == "__main__":
    main()
