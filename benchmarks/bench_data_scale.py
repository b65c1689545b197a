"""What reading an NYU-sized ``nyu_data.zip`` costs as the number of pairs grows.

Usage::

    python benchmarks/bench_data_scale.py [--sizes 1000 10000 50688] [--workers 0 1 2]
        [--image-size 48 64] [--batches 40] [--zip-dir DIR] [--pretrain-steps 3] [--tiny]

For each size it writes (or reuses, in ``--zip-dir``) a file in DenseDepth's
``nyu_data.zip`` layout: ``data/nyu2_train.csv`` with N rows, N JPEG images and
N 8-bit PNG depth maps under ``data/nyu2_train/<scene>/``, deflated, plus a
small test split. The images are small (``--image-size``, 48x64 by default) so
that the file costs seconds to write: what grows with N is the index, which is
what this measures. Then, each in a fresh process so that memory figures start
clean:

* **index**: seconds to open the file as ``grmc pretrain --data`` does (RGB
  only) and the main process's resident memory (RSS) before and after;
* **loading**: images/s of the pretraining DataLoader (the resumable sampler,
  crop + flip, normalized query and gradient-field key) with 0, 1, 2 worker
  processes, after the first batch (worker start-up is not counted), and at
  the end the RSS and the USS (memory private to the process, what a worker
  really adds: pages it shares with the main process are not counted) of the
  main process and of each worker;
* **pretrain** (largest size only): ``grmc pretrain --data FILE`` for a few
  steps on resnet18 at the image size, wall time of the whole command.

Linux only (memory comes from ``/proc``). Prints the machine and markdown
tables. Not part of the test suite; ``--tiny`` is its smoke run
(``tests/test_bench_data_scale.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

SCENES = ("bathroom_0001_out", "bedroom_0004_out", "kitchen_0010_out", "living_room_0038_out", "office_0003_out")


def write_nyu_data_zip(path: Path, n_train: int, size: tuple[int, int], n_test: int = 8, seed: int = 0) -> Path:
    """``nyu_data.zip`` with ``n_train`` train pairs; images cycle through 64 distinct encodings (fast to write)."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = size
    pool = []
    for _ in range(64):
        rgb = np.full((h, w, 3), rng.integers(0, 90), np.uint8)
        for _ in range(4):  # rectangles, so Canny finds edges
            y, x = rng.integers(0, h - 8), rng.integers(0, w - 8)
            rgb[y:y + h // 4, x:x + w // 4] = rng.integers(60, 256, 3)
        depth = rng.integers(1, 255, (h, w)).astype(np.uint8)
        pool.append((cv2.imencode(".jpg", rgb)[1].tobytes(), cv2.imencode(".png", depth)[1].tobytes(),
                     cv2.imencode(".png", rgb)[1].tobytes(), cv2.imencode(".png", (depth.astype(np.uint16) * 40))[1].tobytes()))
    tmp = path.with_name(path.name + ".partial")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        rows = []
        for i in range(n_train):
            rgb, depth = pool[i % 64][:2]
            scene = SCENES[(i // 1000) % len(SCENES)] + f"_{i // 5000}"
            rm, dm = f"data/nyu2_train/{scene}/{i + 1}.jpg", f"data/nyu2_train/{scene}/{i + 1}.png"
            zf.writestr(rm, rgb)
            zf.writestr(dm, depth)
            rows.append(f"{rm},{dm}")
        zf.writestr("data/nyu2_train.csv", "\n".join(rows) + "\n")
        rows = []
        for i in range(n_test):
            rm, dm = f"data/nyu2_test/{i:05d}_colors.png", f"data/nyu2_test/{i:05d}_depth.png"
            zf.writestr(rm, pool[i][2])
            zf.writestr(dm, pool[i][3])
            rows.append(f"{rm},{dm}")
        zf.writestr("data/nyu2_test.csv", "\n".join(rows) + "\n")
    os.replace(tmp, path)
    return path


def memory_mb(pid: int | str = "self") -> dict[str, float]:
    """RSS and USS (private clean + dirty) of a process, in MB, from /proc."""
    rss = uss = 0
    with open(f"/proc/{pid}/smaps_rollup") as fh:
        for line in fh:
            key, _, rest = line.partition(":")
            if key == "Rss":
                rss = int(rest.split()[0])
            elif key in ("Private_Clean", "Private_Dirty"):
                uss += int(rest.split()[0])
    return {"rss": rss / 1024, "uss": uss / 1024}


def measure_one(path: Path, workers: int, batches: int, size: tuple[int, int], batch_size: int) -> dict:
    """In this (fresh) process: index the file, then run the pretraining DataLoader."""
    import torch

    from grmc_plugin.methods.grmc import GradMoCo
    from grmc_plugin.trainer import resumable_loader
    from grmc_plugin.data import open_dataset

    torch.set_num_threads(1)
    before = memory_mb()
    t0 = time.perf_counter()
    dataset = open_dataset(str(path), labeled=False)
    index_s = time.perf_counter() - t0
    indexed = memory_mb()
    method = GradMoCo(arch="resnet18", input_size=size, batch_size=batch_size, queue_size=batch_size * 4)
    dataset = method.prepare_dataset(dataset, seed=0)
    loader, _ = resumable_loader(dataset, batch_size=batch_size, seed=0, num_workers=workers,
                                 collate_fn=method.collate_fn(), drop_last=True)
    it = iter(loader)
    next(it)  # worker start-up is not counted
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    rate = batches * batch_size / (time.perf_counter() - t0)
    worker_pids = [w.pid for w in getattr(it, "_workers", [])]
    return {"n": len(dataset), "workers": workers, "index_s": index_s, "rss_before": before["rss"],
            "rss_indexed": indexed["rss"], "main": memory_mb(), "worker_mem": [memory_mb(p) for p in worker_pids],
            "images_per_s": rate}


def run_fresh(path: Path, workers: int, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, __file__, "--_measure", str(path), str(workers), str(args.batches), str(args.batch_size),
           *map(str, args.image_size)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    if proc.returncode != 0:
        raise SystemExit(f"measurement failed ({path}, {workers} workers):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_pretrain(path: Path, args: argparse.Namespace, run_dir: Path) -> float:
    grmc = Path(sys.executable).with_name("grmc")
    exe = [str(grmc)] if grmc.is_file() else [sys.executable, "-m", "grmc_plugin.cli"]
    h, w = args.image_size
    cmd = [*exe, "pretrain", "--data", str(path), "--device", "cpu", "--arch", "resnet18", "--input-size", str(h),
           str(w), "--batch-size", str(args.batch_size), "--queue-size", str(args.batch_size * 4), "--max-steps",
           str(args.pretrain_steps), "--num-workers", "1", "--no-progress", "--run-dir", str(run_dir)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        raise SystemExit(f"grmc pretrain failed on {path}:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    return time.perf_counter() - t0


def tables(results: list[dict], pretrain_s: float | None, args: argparse.Namespace, biggest: Path) -> str:
    out = ["| pairs | index (s) | main RSS after index (MB) | workers | images/s | main RSS / USS (MB) | "
           "each worker RSS / USS (MB) |", "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        per_worker = ", ".join(f"{m['rss']:.0f} / {m['uss']:.0f}" for m in r["worker_mem"]) or "-"
        out.append(f"| {r['n']:,} | {r['index_s']:.2f} | {r['rss_indexed']:.0f} (+{r['rss_indexed'] - r['rss_before']:.0f}) | "
                   f"{r['workers']} | {r['images_per_s']:.0f} | {r['main']['rss']:.0f} / {r['main']['uss']:.0f} | {per_worker} |")
    h, w = args.image_size
    out.append("")
    out.append(f"{h}x{w} JPEGs, batch {args.batch_size}, {args.batches} batches after the first, "
               "one torch thread per process.")
    if pretrain_s is not None:
        out.append(f"`grmc pretrain --data {biggest.name} --max-steps {args.pretrain_steps}` (resnet18, 1 worker): "
                   f"{pretrain_s:.0f} s for the whole command, start-up and export included.")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--_measure":
        path, workers, batches, batch_size, h, w = argv[1:]
        print(json.dumps(measure_one(Path(path), int(workers), int(batches), (int(h), int(w)), int(batch_size))))
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 50688], help="train pairs per file")
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--image-size", type=int, nargs=2, default=[48, 64], metavar=("H", "W"))
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--batches", type=int, default=40, help="batches timed per setting")
    p.add_argument("--zip-dir", type=Path, help="keep the generated files here (reused when present)")
    p.add_argument("--pretrain-steps", type=int, default=3, help="0: skip the grmc pretrain run")
    p.add_argument("--tiny", action="store_true", help="smoke run: 200 pairs, 0 and 2 workers, 3 batches, "
                   "1 pretraining step")
    args = p.parse_args(argv)
    if args.tiny:
        args.sizes, args.workers, args.batches, args.pretrain_steps, args.batch_size = [200], [0, 2], 3, 1, 8
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_pretrain_step import machine_lines

    with tempfile.TemporaryDirectory() as tmp:
        zip_dir = args.zip_dir or Path(tmp)
        zip_dir.mkdir(parents=True, exist_ok=True)
        results, biggest = [], None
        for n in args.sizes:
            path = zip_dir / f"nyu_data_{n}_{args.image_size[0]}x{args.image_size[1]}.zip"
            if not path.is_file():
                t0 = time.perf_counter()
                write_nyu_data_zip(path, n, tuple(args.image_size))
                print(f"wrote {path} ({path.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
            biggest = path
            for workers in args.workers:
                results.append(run_fresh(path, workers, args))
        pretrain_s = run_pretrain(biggest, args, Path(tmp) / "run") if args.pretrain_steps > 0 else None
    print("\n".join(machine_lines(None)))
    print()
    print(tables(results, pretrain_s, args, biggest))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
