"""One-shot GPU check: the figures docs/performance.md lacks, in one markdown report.

Usage::

    python benchmarks/gpu_check.py [--device auto|cpu|cuda] [--tiny] [--out FILE]
        [--precision auto|32|bf16] [--channels-last | --no-channels-last]

Meant for a maintainer with one GPU, to run once and paste into docs/performance.md;
it is sized to finish in under 8 minutes on one recent GPU (an estimate: no
GPU was available to this project to time it). It measures, with the
functions of the sibling benchmark scripts:

1. the batched ``gradient_field_torch`` against the OpenCV ``gradient_field``:
   agreement (Canny masks, max abs difference) and images/s at 480x640, batch 64;
2. the step-time ratio GradMoCo / MoCo (same ``MoCoBase``, backbone, batch and
   input; the MoCo key is a second RGB view, i.e. the MoCo v2 step without its
   data loading) for ResNet-50 at 224x224 and 480x640, batch 64;
3. the peak GPU memory of a GradMoCo step (``torch.cuda.max_memory_allocated``)
   for ResNet-50 and DenseNet-161 at 480x640, batch 64, or the largest batch
   that fits (halved on every out-of-memory error; the report says which);
4. depth inference ms/image of ``DepthNet`` (DenseDepth / DenseNet-161, FCRN / ResNet-50);
5. the estimated GPU-hours of the paper's pretraining runs from the measured
   step time: 200 epochs x 50,688 images, batch 64 (200 x 792 steps), 480x640.

Defaults on CUDA: bf16 autocast and channels-last (what one would train
with); on the CPU fp32, contiguous. ``--tiny`` shrinks everything (32x32
inputs, batch 4, ResNet-18 / DenseNet-121, 1-2 timed repeats) so that the
script itself can be tested on a CPU in well under a minute; its numbers mean
nothing. Data loading is excluded from every step time (pre-built batches), so
the GPU-hours are a compute-only lower bound that assumes the DataLoader keeps
up (see ``bench_loader.py``).
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
# sibling scripts, not a package
from bench_depth_inference import build_net, time_forward  # noqa: E402
from bench_gradient_field import _pool, agreement, bench_opencv_loop, bench_torch  # noqa: E402
from bench_pretrain_step import (  # noqa: E402
    build_batches,
    build_models,
    machine_lines,
    make_step,
    pick_device,
    source_images,
    sync,
    time_interleaved,
)

#: the paper's pretraining runs: epochs, images per epoch, batch, input (H, W)
PAPER_EPOCHS, PAPER_IMAGES, PAPER_BATCH, PAPER_SIZE = 200, 50_688, 64, (480, 640)


@dataclass
class Settings:
    """Everything that differs between a real run and ``--tiny``."""

    device: torch.device
    precision: str  # "32" or "bf16"
    channels_last: bool
    tiny: bool
    batch: int
    field_size: tuple[int, int]  # (H, W)
    ratio_arch: str
    ratio_sizes: tuple[tuple[int, int], ...]
    memory_size: tuple[int, int]
    memory_archs: tuple[str, ...]
    depth_pairs: tuple[tuple[str, str], ...]
    depth_size: tuple[int, int]
    depth_batches: tuple[int, ...]
    rounds: int
    warmup: int
    min_time: float  # seconds per throughput measurement

    @property
    def cuda(self) -> bool:
        return self.device.type == "cuda"

    def queue_size(self, batch: int) -> int:
        # MoCoBase's default queue (a multiple of every power-of-two batch); tiny keeps it small
        return 64 * batch if self.tiny else 16384


def make_settings(device: torch.device, tiny: bool, precision: str, channels_last: bool | None) -> Settings:
    cuda = device.type == "cuda"
    if precision == "auto":
        precision = "bf16" if cuda else "32"
    if channels_last is None:
        channels_last = cuda
    if tiny:
        return Settings(device, precision, channels_last, True, batch=4, field_size=(32, 32),
                        ratio_arch="resnet18", ratio_sizes=((32, 32), (32, 48)), memory_size=(32, 48),
                        memory_archs=("resnet18", "densenet121"),
                        depth_pairs=(("densedepth", "densenet121"), ("fcrn", "resnet18")),
                        depth_size=(32, 32), depth_batches=(1,), rounds=2, warmup=1, min_time=0.0)
    return Settings(device, precision, channels_last, False, batch=PAPER_BATCH, field_size=PAPER_SIZE,
                    ratio_arch="resnet50", ratio_sizes=((224, 224), PAPER_SIZE), memory_size=PAPER_SIZE,
                    memory_archs=("resnet50", "densenet161"),
                    depth_pairs=(("densedepth", "densenet161"), ("fcrn", "resnet50")),
                    depth_size=PAPER_SIZE, depth_batches=(1, 8), rounds=10, warmup=3,
                    min_time=2.0 if cuda else 0.5)


# ----------------------------------------------------------------------------- helpers
def free_memory(device: torch.device) -> None:
    """Drop what earlier measurements left behind, so peaks and OOMs belong to the current one."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def fit_batch(measure: Callable[[int], Any], batch: int, device: torch.device) -> tuple[Any, int]:
    """``measure(batch)``, halving the batch on every CUDA out-of-memory error; returns (result, batch used)."""
    while True:
        free_memory(device)
        try:
            return measure(batch), batch
        except torch.cuda.OutOfMemoryError:
            if batch == 1:
                raise
        # outside the except block: the traceback (and the tensors its frames hold) is gone
        batch //= 2


def batch_note(used: int, asked: int) -> str:
    return f"{used}" if used == asked else f"{used} (batch {asked} ran out of memory; halved)"


def ms(seconds: Sequence[float]) -> float:
    return float(np.median(seconds)) * 1e3


# ----------------------------------------------------------------------------- 1. gradient field
def section_gradient_field(s: Settings) -> list[str]:
    h, w = s.field_size
    images = _pool((w, h), s.batch)
    cv_rate = bench_opencv_loop(images, s.min_time)
    same, max_diff = agreement(images, s.device)
    torch_rate = bench_torch(images, s.device, s.batch, s.min_time, h2d=False)
    lines = [
        f"### 1. Gradient field: `gradient_field_torch` vs OpenCV ({h}x{w}, batch {s.batch})\n",
        f"- agreement on {s.device.type}: Canny masks equal on {same:.4%} of pixels, "
        f"max |G_torch - G_cv2| = {max_diff:.3g}\n",
        "| implementation | where | images/s |",
        "|---|---|---:|",
        f"| OpenCV `gradient_field`, loop in one process | cpu | {cv_rate:.1f} |",
        f"| `gradient_field_torch`, batch already on the device | {s.device.type} | {torch_rate:.1f} |",
    ]
    if s.cuda:
        with_copy = bench_torch(images, s.device, s.batch, s.min_time, h2d=True)
        lines.append(f"| `gradient_field_torch` incl. the uint8 host-to-device copy | cuda | {with_copy:.1f} |")
    return lines


# ----------------------------------------------------------------------------- 2. step-time ratio
def measure_ratio(s: Settings, size: tuple[int, int], batch: int) -> dict[str, float]:
    """Median ms/step of MoCo and the two GradMoCo variants, interleaved (``bench_pretrain_step``)."""
    models = build_models(s.ratio_arch, batch, size, s.queue_size(batch), s.channels_last, s.device)
    batches = build_batches(models, 2, s.device)
    steps = {name: make_step(m, s.device, s.precision) for name, m in models.items()}
    times = time_interleaved(steps, batches, s.rounds, s.warmup, s.device)
    return {name: ms(t["wall"]) for name, t in times.items()}


def section_step_ratio(s: Settings) -> list[str]:
    lines = [
        f"### 2. Step time: GradMoCo / MoCo ({s.ratio_arch}, {precision_label(s)})\n",
        f"- {s.rounds} interleaved timed steps per variant after {s.warmup} warm-up step(s), pre-built batches; "
        "MoCo = the same MoCoBase with a second RGB view as key (the MoCo v2 step)\n",
        "| input | batch | MoCo ms/step | GradMoCo (loader field) ms/step | ratio | "
        "GradMoCo (`key_field=device`) ms/step | ratio |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for size in s.ratio_sizes:
        med, used = fit_batch(lambda b, size=size: measure_ratio(s, size, b), s.batch, s.device)
        moco, loader, dev = med["moco"], med["grmc_loader"], med["grmc_device"]
        lines.append(f"| {size[0]}x{size[1]} | {batch_note(used, s.batch)} | {moco:.1f} | {loader:.1f} | "
                     f"{loader / moco:.3f} | {dev:.1f} | {dev / moco:.3f} |")
    return lines


def precision_label(s: Settings) -> str:
    prec = "bf16 autocast" if s.precision == "bf16" else "fp32"
    return f"{prec}, {'channels_last' if s.channels_last else 'contiguous'}, {s.device.type}"


# ----------------------------------------------------------------------------- 3. memory (and step time)
def measure_grmc(s: Settings, arch: str, batch: int) -> dict[str, float | None]:
    """Median ms/step and peak allocated bytes of one GradMoCo (loader field) model alone on the device."""
    from grmc_plugin.methods.grmc import GradMoCo

    h, w = s.memory_size
    torch.manual_seed(0)
    model = GradMoCo(arch=arch, batch_size=batch, input_size=(h, w), queue_size=s.queue_size(batch),
                     channels_last=s.channels_last, lr_schedule="constant").to(s.device).train()
    collate = model.collate_fn()
    images = source_images(2 * batch, (int(h * 1.25), int(w * 1.25)))
    batches = [tuple(t.to(s.device) for t in collate(images[i * batch : (i + 1) * batch])) for i in range(2)]
    if s.cuda:
        sync(s.device)
        torch.cuda.reset_peak_memory_stats(s.device)
    times = time_interleaved({"grmc": make_step(model, s.device, s.precision)}, {"grmc": batches},
                             s.rounds, s.warmup, s.device)
    peak = float(torch.cuda.max_memory_allocated(s.device)) if s.cuda else None
    return {"ms": ms(times["grmc"]["wall"]), "peak": peak}


def section_memory(s: Settings) -> tuple[list[str], dict[str, tuple[float, int]]]:
    """The table, and per arch (median ms/step, batch used) for the GPU-hours."""
    h, w = s.memory_size
    lines = [
        f"### 3. Peak GPU memory of a GradMoCo step ({h}x{w}, {precision_label(s)})\n",
        "- `torch.cuda.max_memory_allocated` over warm-up and timed steps: weights, optimizer state, "
        "key encoder, queue and two pre-built batches included\n",
        "| encoder | batch | peak memory | median ms/step | images/s |",
        "|---|---|---:|---:|---:|",
    ]
    timings: dict[str, tuple[float, int]] = {}
    for arch in s.memory_archs:
        res, used = fit_batch(lambda b, arch=arch: measure_grmc(s, arch, b), s.batch, s.device)
        peak = "n/a" if res["peak"] is None else f"{res['peak'] / 2**30:.2f} GiB"
        lines.append(f"| {arch} | {batch_note(used, s.batch)} | {peak} | {res['ms']:.1f} | "
                     f"{used / res['ms'] * 1e3:.1f} |")
        timings[arch] = (res["ms"], used)
    return lines, timings


# ----------------------------------------------------------------------------- 4. depth inference
def section_depth(s: Settings) -> list[str]:
    h, w = s.depth_size
    min_reps, warmup = (1, 1) if s.tiny else ((10, 5) if s.cuda else (3, 1))
    lines = [
        f"### 4. Depth inference ({h}x{w}, `torch.inference_mode`, {precision_label(s)})\n",
        "| head / encoder | batch | ms/batch | ms/image | images/s |",
        "|---|---:|---:|---:|---:|",
    ]
    for head, arch in s.depth_pairs:
        free_memory(s.device)
        net = build_net(head, arch).to(s.device)
        if s.channels_last:
            net = net.to(memory_format=torch.channels_last)
        for b in s.depth_batches:
            x = torch.rand(b, 3, h, w, device=s.device)
            if s.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            sec = time_forward(net, x, s.device, s.precision == "bf16", s.min_time, min_reps, warmup)
            lines.append(f"| {head} / {arch} | {b} | {sec * 1e3:.1f} | {sec * 1e3 / b:.1f} | {b / sec:.2f} |")
        del net
    return lines


# ----------------------------------------------------------------------------- 5. GPU-hours
def gpu_hours(ms_per_step: float, batch: int) -> tuple[int, float]:
    """(optimizer steps, hours) of the paper's pretraining run at ``batch`` and the measured step time.

    >>> gpu_hours(1000.0, 64)
    (158400, 44.0)
    """
    steps = PAPER_EPOCHS * math.ceil(PAPER_IMAGES / batch)
    return steps, steps * ms_per_step / 1e3 / 3600


def section_gpu_hours(s: Settings, timings: dict[str, tuple[float, int]]) -> list[str]:
    lines = [f"### 5. Estimated GPU-hours of the paper's pretraining ({PAPER_EPOCHS} epochs x "
             f"{PAPER_IMAGES:,} images, {PAPER_SIZE[0]}x{PAPER_SIZE[1]}, batch {PAPER_BATCH})\n"]
    if s.tiny:
        lines.append("- **tiny run**: the arithmetic with tiny models and inputs, not an estimate")
    if not s.cuda:
        lines.append("- measured on the CPU: CPU-hours, not GPU-hours")
    for arch, (step_ms, batch) in timings.items():
        steps, hours = gpu_hours(step_ms, batch)
        lines.append(f"- {arch}: {PAPER_EPOCHS} x {steps // PAPER_EPOCHS:,} steps (batch {batch}) x "
                     f"{step_ms:.1f} ms/step = **{hours:.2f} GPU-hours**")
    lines.append("- step compute only (data loading excluded); add the DataLoader's shortfall if it does "
                 "not keep up, and multiply by the runs you need (seeds, methods)")
    return lines


# ----------------------------------------------------------------------------- main
def parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, torch.device]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument("--tiny", action="store_true", help="tiny models and inputs (a smoke test of the script)")
    parser.add_argument("--out", type=Path, default=None, help="also write the markdown report here")
    parser.add_argument("--precision", choices=("auto", "32", "bf16"), default="auto",
                        help="autocast dtype (auto: bf16 on CUDA, fp32 on the CPU)")
    parser.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None,
                        help="channels-last memory format (default: on for CUDA, off on the CPU)")
    args = parser.parse_args(argv)
    return args, pick_device(args.device, parser)


def main(argv: Sequence[str] | None = None) -> str:
    """Run every check, print the markdown report (and write it to ``--out``); returns it."""
    args, device = parse_args(argv)
    s = make_settings(device, args.tiny, args.precision, args.channels_last)
    start = time.perf_counter()
    parts = [
        [f"## GPU check ({'tiny' if s.tiny else 'full'} run, {precision_label(s)})\n", *machine_lines(device)],
        section_gradient_field(s),
        section_step_ratio(s),
    ]
    memory, timings = section_memory(s)
    parts += [memory, section_depth(s), section_gpu_hours(s, timings)]
    parts.append([f"- total time of the check: {time.perf_counter() - start:.0f} s"])
    report = "\n\n".join("\n".join(p) for p in parts) + "\n"
    print(report, end="")
    if args.out is not None:
        args.out.write_text(report)
    return report


if __name__ == "__main__":
    main()
