"""Training-step time of GradMoCo vs plain MoCo (same MoCoBase machinery, RGB key).

Usage::

    python benchmarks/bench_pretrain_step.py [--device auto|cpu|cuda] [--quick]
        [--arch resnet18] [--batch-size 32] [--input-size 128 128] [--rounds N]
        [--channels-last] [--precision 32|bf16|16]

What is timed: one optimizer step (momentum update, key encoder forward,
query encoder forward + backward, InfoNCE against the queue, SGD update) on
batches built *before* timing, so data loading is excluded. Three variants
share the process and are interleaved step by step (the order alternates
every round), after a warm-up:

* ``MoCo``: :class:`~grmc_plugin.methods.grmc.MoCoBase` fed a second RGB view
  as the key -- the plain lightly MoCo step with the same backbone;
* ``GradMoCo key_field=loader``: the key is the gradient field built with
  OpenCV in the DataLoader (here: in the pre-built batch), as the reference does;
* ``GradMoCo key_field=device``: the batch carries the uint8 crop and the step
  computes ``gradient_field_torch`` on the training device.

The only difference between the variants is the key input, so the
loader-variant ratio GradMoCo/MoCo should be 1 up to noise (the issue's
acceptance: <= 1.05 at resnet18 / batch 32 / 128x128 on CPU). Prints the
machine and one markdown table of median ms/step. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from contextlib import nullcontext
from typing import Any, Callable

import numpy as np
import torch

from grmc_plugin.runtime import cpu_model

DEFAULTS = dict(arch="resnet18", batch_size=32, input_size=(128, 128))


# ----------------------------------------------------------------------------- machine
def machine_lines(device: torch.device | None = None) -> list[str]:
    """One-line-per-fact description of the machine and the library versions."""
    import cv2
    import lightly
    import timm

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = " / ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    lines = [
        f"- CPU: {cpu_model()}, {os.cpu_count()} logical cores ({cores} usable), "
        f"load average {load} (1/5/15 min) at start",
        f"- Python {platform.python_version()}, torch {torch.__version__} ({torch.get_num_threads()} thread(s)), "
        f"timm {timm.__version__}, lightly {lightly.__version__}, OpenCV {cv2.__version__}",
    ]
    if device is not None and device.type == "cuda":
        lines.append(f"- GPU: {torch.cuda.get_device_name(device)} (CUDA {torch.version.cuda})")
    elif torch.cuda.is_available():
        lines.append(f"- GPU present but not used: {torch.cuda.get_device_name(0)}")
    else:
        lines.append("- GPU: none")
    return lines


def pick_device(name: str, parser: argparse.ArgumentParser) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: torch.cuda.is_available() is False")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# ----------------------------------------------------------------------------- images
def source_images(n: int, size: tuple[int, int] = (480, 640)) -> list[np.ndarray]:
    """n RGB uint8 photographs (scikit-image samples, random crops) of (H, W) ``size``; synthetic scenes otherwise."""
    import cv2

    try:
        import skimage.data as sk

        names = ("astronaut", "coffee", "chelsea", "rocket", "camera", "immunohistochemistry", "coins", "page")
        src = []
        for name in names:
            img = getattr(sk, name)()
            src.append(np.stack([img] * 3, -1) if img.ndim == 2 else np.ascontiguousarray(img[..., :3]))
    except Exception:  # no scikit-image: the package's synthetic indoor scenes
        from grmc_plugin.data.synthetic import SyntheticRGBD

        ds = SyntheticRGBD(num_images=8, size=size, split="unlabeled", load_depth=False)
        src = [ds[i]["rgb"] for i in range(8)]
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        img = src[i % len(src)]
        h, w = img.shape[:2]
        ch, cw = int(h * rng.uniform(0.6, 1.0)), int(w * rng.uniform(0.6, 1.0))
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        crop = np.ascontiguousarray(img[y0 : y0 + ch, x0 : x0 + cw])
        out.append(cv2.resize(crop, (size[1], size[0]), interpolation=cv2.INTER_AREA))
    return out


# ----------------------------------------------------------------------------- models and steps
def build_models(arch: str, batch_size: int, input_size: tuple[int, int], queue_size: int,
                 channels_last: bool, device: torch.device) -> dict[str, Any]:
    """The three variants with the *same* initial query weights (RGB-key MoCo, GradMoCo loader, GradMoCo device)."""
    from grmc_plugin.methods.grmc import GradMoCo, MoCoBase

    common = dict(arch=arch, batch_size=batch_size, input_size=input_size, queue_size=queue_size,
                  channels_last=channels_last, lr_schedule="constant")
    torch.manual_seed(0)
    models = {
        "moco": MoCoBase(**common),
        "grmc_loader": GradMoCo(key_field="loader", **common),
        "grmc_device": GradMoCo(key_field="device", **common),
    }
    state = models["moco"].state_dict()
    for m in models.values():
        m.load_state_dict(state)
        m.criterion.memory_bank.bank.copy_(models["moco"].queue)
        m.to(device).train()
    return models


def build_batches(models: dict[str, Any], n_batches: int, device: torch.device) -> dict[str, list]:
    """Pre-built batches per variant, already on the device (the transfer is not timed either)."""
    grmc = models["grmc_loader"]
    batch = grmc.batch_size
    # sources a bit larger than the crop, as a DataLoader would see them
    h, w = grmc.input_size
    images = source_images(n_batches * batch, (int(h * 1.25), int(w * 1.25)))
    loader_collate = grmc.collate_fn()
    device_collate = models["grmc_device"].collate_fn()
    rgb_pair = grmc.pair_transform
    out: dict[str, list] = {"moco": [], "grmc_loader": [], "grmc_device": []}
    for b in range(n_batches):
        chunk = images[b * batch : (b + 1) * batch]
        out["grmc_loader"].append(loader_collate(chunk))
        out["grmc_device"].append(device_collate(chunk))
        # MoCo: two independent RGB views (the key is a second crop of the same image)
        q = torch.stack([rgb_pair.query_from_crop(rgb_pair.crop(img)) for img in chunk])
        k = torch.stack([rgb_pair.query_from_crop(rgb_pair.crop(img)) for img in chunk])
        out["moco"].append((q, k))
    pin = device.type == "cuda"
    return {name: [tuple((t.pin_memory() if pin else t).to(device) for t in bt) for bt in batches]
            for name, batches in out.items()}


def make_step(model: Any, device: torch.device, precision: str) -> Callable[[tuple], float]:
    optimizer = model.configure_optimizers()  # lr_schedule="constant": the plain SGD of the paper
    dtype = {"bf16": torch.bfloat16, "16": torch.float16}.get(precision)
    scaler = torch.amp.GradScaler(device.type) if precision == "16" else None

    def step(batch: tuple) -> float:
        optimizer.zero_grad(set_to_none=True)
        ctx = torch.autocast(device.type, dtype=dtype) if dtype is not None else nullcontext()
        with ctx:
            loss = model.training_step(batch, 0)
        if scaler is not None:
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
        else:
            loss.backward()
            optimizer.step()
        return float(loss.detach())  # a sync, like Lightning's logging of the loss

    return step


def time_interleaved(steps: dict[str, Callable[[tuple], float]], batches: dict[str, list], rounds: int,
                     warmup: int, device: torch.device) -> dict[str, dict[str, list[float]]]:
    """Wall and CPU seconds per step of every variant, one step of each per round, order alternating.

    CPU time (``time.process_time``, all threads of this process) does not
    count the time the process was descheduled, so on a machine shared with
    other jobs it is the steadier measure of the work a step does.
    """
    names = list(steps)
    times: dict[str, dict[str, list[float]]] = {n: {"wall": [], "cpu": []} for n in names}
    for r in range(warmup + rounds):
        order = names if r % 2 == 0 else names[::-1]
        for name in order:
            batch = batches[name][r % len(batches[name])]
            sync(device)
            c0, t0 = time.process_time(), time.perf_counter()
            loss = steps[name](batch)
            sync(device)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            if not np.isfinite(loss):
                raise RuntimeError(f"{name}: non-finite loss {loss}")
            if r >= warmup:
                times[name]["wall"].append(dt)
                times[name]["cpu"].append(dc)
    return times


# ----------------------------------------------------------------------------- main
LABELS = {
    "moco": "MoCo (RGB key, same MoCoBase)",
    "grmc_loader": "GradMoCo, key_field=loader (OpenCV field in the loader)",
    "grmc_device": "GradMoCo, key_field=device (`gradient_field_torch` in the step)",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument("--quick", action="store_true", help="fewer rounds (smoke run)")
    parser.add_argument("--arch", default=DEFAULTS["arch"])
    parser.add_argument("--batch-size", type=int, default=DEFAULTS["batch_size"])
    parser.add_argument("--input-size", type=int, nargs=2, default=DEFAULTS["input_size"], metavar=("H", "W"))
    parser.add_argument("--queue-size", type=int, default=None, help="default: 64 x batch size")
    parser.add_argument("--rounds", type=int, default=None, help="timed steps per variant (default 8 quick, 30 full)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed steps per variant (default 2 quick, 3 full)")
    parser.add_argument("--channels-last", action="store_true")
    parser.add_argument("--precision", choices=("32", "bf16", "16"), default="32",
                        help="autocast dtype of the step (16 needs CUDA)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    args = parser.parse_args()
    device = pick_device(args.device, parser)
    if args.precision == "16" and device.type != "cuda":
        parser.error("--precision 16 needs --device cuda")
    if args.threads:
        torch.set_num_threads(args.threads)
    rounds = args.rounds or (8 if args.quick else 30)
    warmup = args.warmup if args.warmup is not None else (2 if args.quick else 3)
    input_size = tuple(args.input_size)
    queue = args.queue_size or 64 * args.batch_size
    machine = machine_lines(device)  # load average before we add to it

    models = build_models(args.arch, args.batch_size, input_size, queue, args.channels_last, device)
    batches = build_batches(models, 4, device)
    steps = {name: make_step(m, device, args.precision) for name, m in models.items()}
    t0 = time.perf_counter()
    times = time_interleaved(steps, batches, rounds, warmup, device)
    elapsed = time.perf_counter() - t0

    cpu_col = device.type == "cpu"
    wall = {n: np.asarray(t["wall"]) * 1e3 for n, t in times.items()}
    cpu = {n: np.asarray(t["cpu"]) * 1e3 for n, t in times.items()}
    med = {n: float(np.median(w)) for n, w in wall.items()}
    med_cpu = {n: float(np.median(c)) for n, c in cpu.items()}
    print(f"### Pretraining step: GradMoCo vs MoCo ({args.arch}, batch {args.batch_size}, "
          f"{input_size[0]}x{input_size[1]}, {device.type}, precision {args.precision}"
          f"{', channels_last' if args.channels_last else ''})\n")
    print("\n".join(machine))
    print(f"- {rounds} interleaved timed steps per variant after {warmup} warm-up steps, pre-built batches "
          f"(data loading excluded), queue {queue}; {elapsed:.0f} s of timing; mode: {'quick' if args.quick else 'full'}")
    print(f"- load average {' / '.join(f'{v:.2f}' for v in os.getloadavg())} at the end\n")
    head = "| variant | median ms/step (wall) | IQR ms | ratio to MoCo | median of paired ratios |"
    rule = "|---|---:|---:|---:|---:|"
    if cpu_col:
        head += " median CPU ms/step | CPU ratio to MoCo |"
        rule += "---:|---:|"
    print(head)
    print(rule)
    for name in ("moco", "grmc_loader", "grmc_device"):
        q1, q3 = np.percentile(wall[name], [25, 75])
        paired = float(np.median(wall[name] / wall["moco"]))
        row = (f"| {LABELS[name]} | {med[name]:.1f} | {q1:.1f}-{q3:.1f} | {med[name] / med['moco']:.3f} "
               f"| {paired:.3f} |")
        if cpu_col:
            row += f" {med_cpu[name]:.1f} | {med_cpu[name] / med_cpu['moco']:.3f} |"
        print(row)
    ratio = med["grmc_loader"] / med["moco"]
    verdict = "within" if ratio <= 1.05 else "ABOVE"
    line = f"\nGradMoCo (loader field) / MoCo, wall medians = {ratio:.3f} ({verdict} the 1.05 acceptance bound)"
    if cpu_col:
        line += f"; CPU-time medians = {med_cpu['grmc_loader'] / med_cpu['moco']:.3f}"
    print(line)


if __name__ == "__main__":
    main()
