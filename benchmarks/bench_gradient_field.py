"""Throughput of the gradient field: OpenCV per image vs the batched torch path.

Usage::

    python benchmarks/bench_gradient_field.py [--device auto|cpu|cuda] [--quick]

Prints the machine description and one markdown table of images per second at
640x480 and 320x240 for

* the OpenCV reference ``gradient_field`` called image by image in one process;
* the same inside a ``torch.utils.data.DataLoader`` with N worker processes
  (what a data pipeline that builds keys on the CPU gets);
* ``gradient_field_torch`` on a batch already on the device (CPU and, when
  present, CUDA; on CUDA also with the host-to-device copy of the uint8 batch).

Inputs are real photographs from scikit-image when it is installed (synthetic
textured images otherwise), so Canny has a realistic amount of work. Not part
of the test suite.
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import time
from typing import Callable

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

# the package re-exports a *function* called gradient_field, which shadows the
# submodule attribute; import the module itself
gf = importlib.import_module("grmc_plugin.gradient_field")

RESOLUTIONS = ((640, 480), (320, 240))  # (W, H)


def _source_images() -> list[np.ndarray]:
    try:
        from skimage import data

        names = ("astronaut", "coffee", "chelsea", "camera", "immunohistochemistry", "rocket", "coins", "page")
        images = []
        for name in names:
            img = getattr(data, name)()
            images.append(np.stack([img] * 3, axis=-1) if img.ndim == 2 else img[..., :3])
        return images
    except Exception:  # scikit-image missing: textured synthetic scenes
        rng = np.random.default_rng(0)
        images = []
        for _ in range(8):
            img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 3)
            for _ in range(20):
                x, y, r = (int(v) for v in rng.integers(0, 480, 3))
                cv2.circle(img, (x, y), r // 4 + 5, tuple(int(c) for c in rng.integers(0, 256, 3)), -1)
            images.append(img)
        return images


def _pool(size: tuple[int, int], n: int) -> list[np.ndarray]:
    """n RGB uint8 images of the given (W, H), resized and randomly flipped/cropped for variety."""
    src = _source_images()
    rng = np.random.default_rng(1)
    out = []
    for i in range(n):
        img = src[i % len(src)]
        h, w = img.shape[:2]
        ch, cw = int(h * rng.uniform(0.7, 1.0)), int(w * rng.uniform(0.7, 1.0))
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        crop = img[y0 : y0 + ch, x0 : x0 + cw]
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        out.append(np.ascontiguousarray(cv2.resize(crop, size, interpolation=cv2.INTER_AREA)))
    return out


class _FieldDataset(Dataset):
    """Builds the key (OpenCV gradient field) in ``__getitem__``, like a CPU data pipeline would."""

    def __init__(self, images: list[np.ndarray]) -> None:
        self.images = images

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> torch.Tensor:
        return torch.from_numpy(gf.gradient_field(self.images[i]))


def _worker_init(_: int) -> None:
    cv2.setNumThreads(1)  # one process per core; avoid oversubscription


def _timed(fn: Callable[[], int], min_time: float, min_reps: int) -> float:
    """Images per second of ``fn`` (which returns how many images it processed), after one warm-up call."""
    fn()
    done, reps, start = 0, 0, time.perf_counter()
    while reps < min_reps or time.perf_counter() - start < min_time:
        done += fn()
        reps += 1
    return done / (time.perf_counter() - start)


def bench_opencv_loop(images: list[np.ndarray], min_time: float) -> float:
    def run() -> int:
        for img in images:
            gf.gradient_field(img)
        return len(images)

    return _timed(run, min_time, 1)


def bench_dataloader(images: list[np.ndarray], workers: int, batch: int) -> float:
    loader = DataLoader(
        _FieldDataset(images),
        batch_size=batch,
        num_workers=workers,
        worker_init_fn=_worker_init if workers else None,
        shuffle=False,
    )
    it = iter(loader)
    next(it)  # worker start-up and the first batch are not counted
    done, start = 0, time.perf_counter()
    for out in it:
        done += out.shape[0]
    return done / (time.perf_counter() - start)


def bench_torch(images: list[np.ndarray], device: torch.device, batch: int, min_time: float, h2d: bool) -> float:
    host = torch.from_numpy(np.stack([i.transpose(2, 0, 1) for i in images[:batch]]))
    if device.type == "cuda":
        host = host.pin_memory()
    on_device = host.to(device)

    def run() -> int:
        x = host.to(device, non_blocking=True) if h2d else on_device
        gf.gradient_field_torch(x)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return batch

    return _timed(run, min_time, 2)


def agreement(images: list[np.ndarray], device: torch.device) -> tuple[float, float]:
    """(fraction of pixels whose Canny masks agree, max |G_torch - G_cv2|) of the two implementations."""
    batch = torch.from_numpy(np.stack([i.transpose(2, 0, 1) for i in images])).to(device)
    out = gf.gradient_field_torch(batch).cpu().numpy()[:, 0]
    ref = np.stack([gf.gradient_field(i) for i in images])
    masks = gf.canny_mask_torch(gf.to_luminance_torch(batch)).cpu().numpy()[:, 0]
    ref_masks = np.stack([gf.canny_mask(gf.to_luminance(i)) for i in images])
    return float((masks == ref_masks).mean()), float(np.abs(out - ref).max())


def _check_agreement(images: list[np.ndarray], device: torch.device) -> str:
    same, max_diff = agreement(images, device)
    return f"{device}: Canny masks agree on {same:.4%} of pixels, max |G_torch - G_cv2| = {max_diff:.3g}"


def machine_description(devices: list[torch.device]) -> list[str]:
    lines = [
        f"- CPU: {platform.processor() or platform.machine()}, {os.cpu_count()} logical cores "
        f"(affinity {len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else '?'})",
        f"- Python {platform.python_version()}, "
        f"torch {torch.__version__} ({torch.get_num_threads()} intra-op threads), "
        f"OpenCV {cv2.__version__} ({cv2.getNumThreads()} threads), numpy {np.__version__}",
    ]
    for d in devices:
        if d.type == "cuda":
            lines.append(f"- GPU: {torch.cuda.get_device_name(d)} (CUDA {torch.version.cuda})")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="devices for the torch path (auto: CPU, plus CUDA when available)")
    parser.add_argument("--quick", action="store_true", help="few images and short timings (smoke run)")
    args = parser.parse_args()

    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: torch.cuda.is_available() is False")
    devices = {"cpu": [torch.device("cpu")], "cuda": [torch.device("cuda")]}.get(args.device)
    if devices is None:
        devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    worker_counts = [0, 2] + [n for n in (4, 8, 16) if n <= cores and not args.quick]
    min_time = 1.0 if args.quick else 5.0
    loader_batch = 32
    torch_batch = {"cpu": 32, "cuda": 64}
    n_pool = {(640, 480): 96 if args.quick else 512, (320, 240): 192 if args.quick else 1024}

    rows: dict[str, dict[tuple[int, int], float]] = {}
    notes = []
    for size in RESOLUTIONS:
        images = _pool(size, n_pool[size])
        loop_key = f"| OpenCV `gradient_field`, loop in 1 process | {cv2.getNumThreads()} cv2 threads | 1 |"
        rows.setdefault(loop_key, {})[size] = bench_opencv_loop(images[:64], min_time)
        for workers in worker_counts:
            key = f"| OpenCV in `DataLoader` | {workers} workers | {loader_batch} |"
            rows.setdefault(key, {})[size] = bench_dataloader(images, workers, loader_batch)
        for device in devices:
            b = torch_batch[device.type]
            if device.type == "cuda":
                name = torch.cuda.get_device_name(device)
            else:
                name = f"cpu, {torch.get_num_threads()} threads"
            key = f"| `gradient_field_torch`, batch on device | {name} | {b} |"
            rows.setdefault(key, {})[size] = bench_torch(images, device, b, min_time, h2d=False)
            if device.type == "cuda":
                key = f"| `gradient_field_torch` incl. uint8 H2D copy | {name} | {b} |"
                rows.setdefault(key, {})[size] = bench_torch(images, device, b, min_time, h2d=True)
            if size == RESOLUTIONS[-1]:
                notes.append(_check_agreement(images[:8], device))

    print("### Gradient field throughput (images/s)\n")
    print("\n".join(machine_description(devices)))
    print(f"- inputs: {'scikit-image photographs' if _has_skimage() else 'synthetic images'}, "
          f"random crops resized to each resolution; mode: {'quick' if args.quick else 'full'}\n")
    print("| method | where | batch | 640x480 | 320x240 |")
    print("|---|---|---:|---:|---:|")
    for key, by_size in rows.items():
        print(key + "".join(f" {by_size[s]:.1f} |" for s in RESOLUTIONS))
    print()
    for note in notes:
        print(f"- agreement check, {note}")


def _has_skimage() -> bool:
    try:
        import skimage.data  # noqa: F401

        return True
    except Exception:
        return False


if __name__ == "__main__":
    main()
