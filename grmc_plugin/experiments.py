"""The paper's experiments as resumable grids (``grmc benchmark``) and a CPU-sized demo (``grmc demo``).

``run_benchmark(BenchmarkSettings(...))`` runs the three tables of the paper's
Experiments section:

* Table 1 -- every pretraining method (random, imagenet, rotation, exemplar,
  moco, grmc) x every depth head (DenseDepth on DenseNet-161, FCRN on
  ResNet-50; ``arch=`` overrides both): pretrain on the unlabeled images,
  fine-tune on all labels, evaluate d1 d2 d3 rel rms log10;
* Table 2 -- DenseDepth from random and grmc with 1 / 3 / 5 / 10 % of the
  labels, and the label-efficiency factor (:func:`label_efficiency`);
* Table 3 -- the NYU-fine-tuned DenseDepth models of random / rotation / moco
  / grmc, zero-shot on Make3D (rel rms log10). Without a Make3D folder they
  are scored on a *shifted synthetic* split instead (unseen scenes, sensor
  holes, stronger RGB noise), which is labelled as such and never as Make3D.

Every cell is a run directory under ``out/`` with a ``cell.json`` written
atomically when it is complete; a rerun skips complete cells and resumes
interrupted ones from their last checkpoint. ``results.md`` lays the numbers
out like the paper (mean ± sample std over seeds; the paper's own numbers next
to them only when the data is NYU Depth v2) and ``results.csv`` has one row
per cell, seed and evaluation set with every metric.

``run_demo(DemoSettings())`` is the main job on the embedded synthetic scenes:
pretrain grmc and moco, fine-tune DenseDepth from grmc, moco and random
initialisations with few labels over several seeds, evaluate, and write a
report (Figs. 3-5 of the paper, a label-efficiency curve, training curves,
``index.md`` / ``index.html``).

Example (seconds on a CPU; ``tiny`` settings are for tests only)::

    >>> from grmc_plugin.experiments import label_efficiency
    >>> random_d1 = {0.01: 0.469, 0.03: 0.530, 0.05: 0.623, 0.10: 0.685}   # the paper's Table 2
    >>> label_efficiency(random_d1, target=0.598, at=0.01).text
    '4.4x'
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import json
import logging
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from grmc_plugin.errors import CheckpointError, ConfigError, GrmcError
from grmc_plugin.io import atomic_directory, atomic_write, atomic_write_json

__all__ = [
    "TABLE1_METHODS",
    "TABLE2_METHODS",
    "TABLE3_METHODS",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "LabelEfficiency",
    "label_efficiency",
    "CellSettingsError",
    "BenchmarkSettings",
    "run_benchmark",
    "DemoSettings",
    "run_demo",
    "demo_table",
    "demo_verdict",
    "benchmark_markdown",
    "materialize_unlabeled",
    "add_benchmark_parser",
    "add_demo_parser",
    "benchmark_main",
    "demo_main",
]

TABLE1_METHODS = ("random", "imagenet", "rotation", "exemplar", "moco", "grmc")
TABLE2_METHODS = ("random", "grmc")
TABLE3_METHODS = ("random", "rotation", "moco", "grmc")
HEADS = ("densedepth", "fcrn")
LABEL_FRACTIONS = (0.01, 0.03, 0.05, 0.10)
ROW_METRICS = ("d1", "d2", "d3", "rel", "rms", "log10")
ZERO_SHOT_METRICS = ("rel", "rms", "log10")
_HIGHER_IS_BETTER = {"d1", "d2", "d3"}
_NO_TRAINING = ("random", "imagenet")  # initialisations built directly by the depth model
_HEAD_TITLES = {"densedepth": "DenseDepth", "fcrn": "FCRN"}

# The paper's numbers (NYU Depth v2 test, 654 images; Make3D Test134). Facts from
# the paper's Tables I-III, shown only next to NYU results.
PAPER_TABLE1: dict[tuple[str, str], dict[str, float]] = {
    ("densedepth", "random"): dict(d1=0.743, d2=0.932, d3=0.980, rel=0.175, rms=0.599, log10=0.073),
    ("densedepth", "imagenet"): dict(d1=0.826, d2=0.967, d3=0.999, rel=0.131, rms=0.484, log10=0.057),
    ("densedepth", "rotation"): dict(d1=0.693, d2=0.911, d3=0.974, rel=0.189, rms=0.666, log10=0.082),
    ("densedepth", "exemplar"): dict(d1=0.516, d2=0.810, d3=0.938, rel=0.255, rms=0.923, log10=0.117),
    ("densedepth", "moco"): dict(d1=0.755, d2=0.933, d3=0.981, rel=0.168, rms=0.592, log10=0.071),
    ("densedepth", "grmc"): dict(d1=0.801, d2=0.952, d3=0.986, rel=0.147, rms=0.532, log10=0.062),
    ("fcrn", "random"): dict(d1=0.672, d2=0.899, d3=0.969, rel=0.207, rms=0.710, log10=0.087),
    ("fcrn", "grmc"): dict(d1=0.709, d2=0.917, d3=0.976, rel=0.192, rms=0.656, log10=0.080),
}
PAPER_TABLE2: dict[str, dict[float, dict[str, float]]] = {
    "random": {
        0.01: dict(d1=0.469, d2=0.767, d3=0.909),
        0.03: dict(d1=0.530, d2=0.813, d3=0.931),
        0.05: dict(d1=0.623, d2=0.878, d3=0.960),
        0.10: dict(d1=0.685, d2=0.909, d3=0.973),
    },
    "grmc": {
        0.01: dict(d1=0.598, d2=0.870, d3=0.957),
        0.03: dict(d1=0.654, d2=0.904, d3=0.974),
        0.05: dict(d1=0.701, d2=0.921, d3=0.978),
        0.10: dict(d1=0.737, d2=0.934, d3=0.984),
    },
}
PAPER_TABLE3: dict[str, dict[str, float]] = {
    "random": dict(rel=0.355, rms=10.82, log10=0.479),
    "rotation": dict(rel=0.379, rms=11.08, log10=0.497),
    "moco": dict(rel=0.349, rms=10.83, log10=0.476),
    "grmc": dict(rel=0.339, rms=10.68, log10=0.468),
}

# The held-out synthetic split that stands in for Make3D when no Make3D folder is
# given: scenes from another base seed, Kinect-like holes in the ground truth and
# four times the RGB noise of the training renders.
SHIFT_SPLIT = dict(split="test", seed=7, sensor_dropout=True, rgb_noise=6.0)
SHIFT_DESCRIPTION = (
    "shifted synthetic split (NOT Make3D): unseen scenes (SyntheticRGBD test split, base seed 7), "
    "sensor_dropout=True, rgb_noise=6.0 (training renders: 1.5)"
)
# The demo's validation split (used to choose its defaults, never the test split).
VALIDATION_SPLIT = dict(split="train", seed=1)


# ======================================================================================
# label efficiency
# ======================================================================================
@dataclass(frozen=True)
class LabelEfficiency:
    """How many times more labels a baseline needs to reach ``target``.

    ``factor`` is ``fraction / at`` where ``fraction`` is where the baseline's
    curve (piecewise linear in log-fraction) first reaches ``target``; it is
    ``None`` when the curve never gets there within the measured range
    (``max_factor`` is then the largest factor the curve could have shown).
    """

    target: float
    at: float
    factor: float | None
    fraction: float | None
    max_factor: float
    higher_is_better: bool = True

    @property
    def reached(self) -> bool:
        return self.factor is not None

    @property
    def text(self) -> str:
        if self.factor is None:
            return f"> {self.max_factor:g}x" if self.max_factor > 1 else "not reached"
        if self.factor <= 1.0:
            return "<= 1x"
        return f"{self.factor:.1f}x"

    def describe(self, baseline: str = "random", method: str = "grmc", metric: str = "d1",
                 unit: Callable[[float], str] | None = None) -> str:
        """One sentence; ``unit`` formats a label amount (default: a fraction as a percentage)."""
        unit = unit or _pct
        at = unit(self.at)
        if self.factor is None:
            top = unit(self.at * self.max_factor)
            return (f"{baseline} does not reach {method}'s {metric} at {at} ({self.target:.3f}) anywhere in the "
                    f"measured range ({at}-{top})")
        if self.factor <= 1.0:
            return (f"{baseline} already reaches {method}'s {metric} at {at} ({self.target:.3f}) with the same "
                    "labels: no label-efficiency gain (<= 1x)")
        return (f"{baseline} needs {self.text} the labels ({unit(self.fraction)}, interpolated) to reach "
                f"{method}'s {metric} at {at} ({self.target:.3f})")


def label_efficiency(
    baseline: Mapping[float, float], target: float, at: float, *, higher_is_better: bool = True
) -> LabelEfficiency:
    """Label-efficiency factor of a method over a baseline curve.

    ``baseline`` maps label fractions (or counts) to the baseline's metric,
    ``target`` is the method's metric at fraction ``at`` (which must be a
    point of the baseline's curve). Going up from ``at``, the first segment
    where the baseline crosses ``target`` is interpolated linearly in
    ``log(fraction)`` (the axis of the paper's label-efficiency plots).

        >>> label_efficiency({0.01: 0.5, 0.1: 0.6}, target=0.7, at=0.01).text
        '> 10x'
    """
    points = sorted((float(f), float(v)) for f, v in baseline.items())
    if not points:
        raise ValueError("label_efficiency: the baseline curve is empty")
    if any(f <= 0 or not math.isfinite(f) for f, _ in points):
        raise ValueError(f"label_efficiency: fractions must be positive numbers, got {[f for f, _ in points]}")
    if any(not math.isfinite(v) for _, v in points):
        raise ValueError(f"label_efficiency: non-finite baseline values {[v for _, v in points]}")
    if not math.isfinite(target):
        raise ValueError(f"label_efficiency: target must be finite, got {target}")
    at = float(at)
    if not any(math.isclose(f, at, rel_tol=1e-9) for f, _ in points):
        raise ValueError(f"label_efficiency: the baseline has no point at the method's fraction {at:g} "
                         f"(has {[f for f, _ in points]})")
    sign = 1.0 if higher_is_better else -1.0
    curve = [(f, sign * v) for f, v in points if f >= at * (1 - 1e-9)]
    goal = sign * float(target)
    max_factor = curve[-1][0] / at
    if curve[0][1] >= goal:
        return LabelEfficiency(float(target), at, 1.0, at, max_factor, higher_is_better)
    for (f0, v0), (f1, v1) in zip(curve, curve[1:]):
        if v0 < goal <= v1:
            t = (goal - v0) / (v1 - v0)
            frac = math.exp(math.log(f0) + t * (math.log(f1) - math.log(f0)))
            return LabelEfficiency(float(target), at, frac / at, frac, max_factor, higher_is_better)
    return LabelEfficiency(float(target), at, None, None, max_factor, higher_is_better)


def _pct(fraction: float | None) -> str:
    return "-" if fraction is None else f"{100.0 * fraction:.3g} %"


# ======================================================================================
# small helpers
# ======================================================================================
def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


def _mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if arr.size == 0:
        return float("nan"), None
    return float(arr.mean()), (float(arr.std(ddof=1)) if arr.size > 1 else None)


def _fmt(values: Sequence[float], digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    mean, std = _mean_std(values)
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _arch_for(head: str, arch: str | None) -> str:
    from grmc_plugin.depth import DEFAULT_ARCH

    return arch or DEFAULT_ARCH[head]


def _steps_multiple(steps: int, every: int) -> tuple[int, int]:
    """``(max_steps, checkpoint_every)`` with the final step landing on a checkpoint.

    Lightning's ModelCheckpoint does not save ``last.ckpt`` again at the end of
    training once it saved one on a step interval, so a run whose length is
    not a multiple of the interval would leave a stale checkpoint behind.
    """
    steps = max(1, int(steps))
    every = max(1, min(int(every), steps))
    return int(math.ceil(steps / every) * every), every


def _load_avg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):  # pragma: no cover - Windows
        return None


@contextlib.contextmanager
def _quiet_lightning() -> Iterator[None]:
    """Silence Lightning's per-run banners and the warnings that tiny CPU runs always trigger."""
    names = ("pytorch_lightning", "lightning.pytorch", "lightning_fabric", "lightning")
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    with warnings.catch_warnings():
        for pattern in (
            ".*does not have many workers.*",
            ".*smaller than the logging interval.*",
            ".*isinstance\\(treespec, LeafSpec\\).*",
            ".*GPU available but not used.*",
            ".*exists and is not empty.*",
            ".*Checkpoint directory.*",
            ".*no `val_dataloader`.*",
        ):
            warnings.filterwarnings("ignore", message=pattern)
        try:
            yield
        finally:
            for lg, level in zip(loggers, levels):
                lg.setLevel(level)


@contextlib.contextmanager
def _cached_synthetic() -> Iterator[dict]:
    """Let ``finetune()`` render each synthetic labeled image once per process, not once per epoch.

    ``grmc_plugin.finetuning.open_labeled`` builds an uncached ``SyntheticRGBD``
    when no data path is given; with few labels and hundreds of steps that
    would render the same scenes hundreds of times. Inside this block it
    returns one cached dataset per ``(split, size, count)`` instead (same
    scenes, same names: only the rendering is memoised). Fine-tuning then runs
    with ``num_workers=0`` so the cache lives in this process.
    """
    import grmc_plugin.finetuning as finetuning

    original = finetuning.open_labeled
    datasets: dict[tuple, Any] = {}

    def open_labeled(path, split, *, synthetic_images=1000, synthetic_size=(96, 128)):
        if path is not None:
            return original(path, split, synthetic_images=synthetic_images, synthetic_size=synthetic_size)
        key = (split, int(synthetic_images), tuple(int(s) for s in synthetic_size))
        if key not in datasets:
            datasets[key] = _synthetic(key[1], key[2], split=split)
        return datasets[key]

    finetuning.open_labeled = open_labeled
    try:
        yield datasets
    finally:
        finetuning.open_labeled = original


def _synthetic(n: int, size: Sequence[int], **kwargs: Any):
    """A cached ``SyntheticRGBD`` that also lists its sample names.

    Choosing a labeled subset needs every sample's name; without a ``names``
    attribute ``grmc_plugin.data.labels.dataset_names`` would render the whole
    pool just to read them.
    """
    from grmc_plugin.data.synthetic import SyntheticRGBD

    ds = SyntheticRGBD(num_images=int(n), size=tuple(int(s) for s in size), cache=True, **kwargs)
    if getattr(ds, "names", None) is None:
        ds.names = [ds.name_of(i) for i in range(len(ds))]
    return ds


def materialize_unlabeled(root: str | os.PathLike, num_images: int, size: Sequence[int], *, seed: int = 0,
                          num_workers: int = 0) -> Path:
    """Render the synthetic ``unlabeled`` split once into a PNG folder (skipped when already complete).

    Pretraining reads the folder like any image folder; rendering each scene
    once instead of once per epoch is what makes CPU pretraining affordable.
    The images are exactly ``SyntheticRGBD(num_images, size, split="unlabeled", seed=seed)``.
    """
    import cv2
    import torch

    root = Path(root)
    spec = {"num_images": int(num_images), "size": [int(s) for s in size], "split": "unlabeled", "seed": int(seed)}
    marker = root / "synthetic.json"
    if marker.is_file():
        try:
            if json.loads(marker.read_text()) == spec:
                return root
        except json.JSONDecodeError:
            pass
    from grmc_plugin.data.synthetic import SyntheticRGBD

    ds = SyntheticRGBD(num_images=int(num_images), size=tuple(size), split="unlabeled", seed=seed, load_depth=False)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=num_workers,
                                         collate_fn=lambda s: s)
    with atomic_directory(root) as tmp:
        for i, sample in enumerate(loader):
            ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(sample["rgb"]), cv2.COLOR_RGB2BGR))
            if not ok:  # pragma: no cover - OpenCV always encodes uint8 PNGs
                raise RuntimeError(f"could not encode synthetic image {i}")
            (tmp / f"{i:06d}.png").write_bytes(buf.tobytes())
        (tmp / "synthetic.json").write_text(json.dumps(spec))
    return root


# ======================================================================================
# cells: resumable units of work
# ======================================================================================
class CellSettingsError(ConfigError):
    """A finished cell of the output directory was run with other settings (never mixed silently)."""


class _Cells:
    """Bookkeeping of finished / skipped cells, shared by the benchmark and the demo."""

    def __init__(self, root: str | os.PathLike, progress: Any = None) -> None:
        self.roots = sorted({os.fspath(root), os.path.abspath(root)}, key=len, reverse=True)
        self.trained = 0
        self.skipped = 0
        self.evaluated = 0
        self.progress = progress
        self.log: list[str] = []

    def note(self, text: str) -> None:
        self.log.append(text)
        if self.progress is not None:
            self.progress.set_postfix_str(text[:60], refresh=True)

    def portable(self, obj: Any) -> Any:
        """``obj`` (JSON-like) with paths below the output directory written as ``<out>/...``.

        Cells compare their settings in this form, so an output directory can
        be moved or copied and still resumes.
        """
        if isinstance(obj, dict):
            return {k: self.portable(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [self.portable(v) for v in obj]
        if isinstance(obj, str):
            for root in self.roots:
                if obj == root or obj.startswith(root.rstrip(os.sep) + os.sep):
                    return "<out>" + obj[len(root.rstrip(os.sep)):]
        return obj

    def read(self, path: Path, config: Mapping[str, Any]) -> dict | None:
        marker = path / "cell.json"
        if not marker.is_file():
            return None
        try:
            state = json.loads(marker.read_text())
        except json.JSONDecodeError:
            return None  # a torn file cannot happen (atomic writes), but never trust a foreign one
        saved, wanted = state.get("config"), self.portable(_jsonable(config))
        if saved != wanted:
            diff = sorted(_diff_keys(saved or {}, wanted))
            raise CellSettingsError(
                f"{path}: this cell was run with other settings (differences: {', '.join(diff[:8]) or '?'}); "
                "use another --out directory, or delete the cell's directory to redo it"
            )
        return self.local(state)

    def local(self, obj: Any) -> Any:
        """The inverse of :meth:`portable` for this output directory."""
        if isinstance(obj, dict):
            return {k: self.local(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [self.local(v) for v in obj]
        if isinstance(obj, str) and (obj == "<out>" or obj.startswith("<out>" + os.sep)):
            return self.roots[-1] + obj[len("<out>"):]
        return obj

    def write(self, path: Path, state: Mapping[str, Any]) -> None:
        atomic_write_json(path / "cell.json", self.portable(_jsonable(state)))


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(key), b.get(key), f"{prefix}{key}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def _pretrain_cell(cells: _Cells, run_dir: Path, cfg_dict: dict, *, keep_checkpoint: bool = True) -> dict:
    """Pretrain once (resuming an interrupted run); returns pretrain()'s result.

    Without ``keep_checkpoint`` the Lightning checkpoint is deleted once the
    encoder is exported and the cell recorded (it is only needed to resume).
    """
    from grmc_plugin.config import PretrainConfig
    from grmc_plugin.training import pretrain

    state = cells.read(run_dir, cfg_dict)
    if state is not None:
        cells.skipped += 1
        return state["result"]
    cfg = PretrainConfig.from_dict(cfg_dict, source=str(run_dir))
    last = run_dir / "checkpoints" / "last.ckpt"
    start = time.time()
    with _quiet_lightning():
        result = pretrain(cfg, resume="auto" if last.is_file() else None)
    cells.trained += 1
    cells.write(run_dir, {"config": cfg_dict, "result": result, "elapsed_s": round(time.time() - start, 2)})
    if not keep_checkpoint and last.is_file():
        last.unlink()
    return result


def _finetune_cell(
    cells: _Cells,
    run_dir: Path,
    cfg_dict: dict,
    evaluations: Mapping[str, Callable[[str], dict]],
    *,
    keep_checkpoint: bool = True,
) -> dict:
    """Fine-tune (or resume) and run every evaluation not yet recorded; returns the cell state."""
    from grmc_plugin.config import FinetuneConfig
    from grmc_plugin.finetuning import finetune, write_metrics

    state = cells.read(run_dir, cfg_dict)
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    missing = [name for name in evaluations if state is None or name not in state.get("evals", {})]
    if state is not None and not missing:
        cells.skipped += 1
        return state
    if state is None or not ckpt.is_file():
        if state is not None:
            cells.note(f"{run_dir.name}: checkpoint was pruned, fine-tuning again for {missing}")
        cfg = FinetuneConfig.from_dict(cfg_dict, source=str(run_dir))
        start = time.time()
        with _quiet_lightning():
            result = finetune(cfg, resume="auto" if ckpt.is_file() else None)
        _check_final_checkpoint(Path(result["checkpoint"]), int(result["global_step"]))
        cells.trained += 1
        evals = dict(state.get("evals", {})) if state is not None else {}
        state = {"config": cfg_dict, "finetune": result, "evals": evals, "elapsed_s": round(time.time() - start, 2)}
        cells.write(run_dir, state)
    for name in missing:
        metrics = evaluations[name](str(ckpt))
        write_metrics(metrics, run_dir / f"eval_{name}")
        state["evals"][name] = {k: v for k, v in metrics.items() if k != "per_image"}
        cells.evaluated += 1
        cells.write(run_dir, state)
    if not keep_checkpoint and ckpt.is_file():
        ckpt.unlink()
    return state


def _check_final_checkpoint(path: Path, global_step: int) -> None:
    import torch

    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if int(ckpt.get("global_step", -1)) != global_step:
        raise CheckpointError(
            f"{path}: holds step {ckpt.get('global_step')} but training ended at step {global_step}; "
            "refusing to evaluate a stale checkpoint"
        )


# ======================================================================================
# evaluation sets
# ======================================================================================
def _synthetic_evaluator(dataset: Any, device: str, batch_size: int = 16) -> Callable[[str], dict]:
    def run(ckpt: str) -> dict:
        from grmc_plugin.finetuning import _device, load_depth_model
        from grmc_plugin.metrics import evaluate

        model = load_depth_model(ckpt)
        result = evaluate(model, dataset, protocol="nyu", flip_tta=True, eigen_crop=True, batch_size=batch_size,
                          device=_device(device))
        result["model"] = ckpt
        result["data"] = repr(dataset)
        return result

    return run


def _file_evaluator(path: str, device: str) -> Callable[[str], dict]:
    def run(ckpt: str) -> dict:
        from grmc_plugin.finetuning import evaluate_checkpoint

        return evaluate_checkpoint(ckpt, path, device=device, progress=False)

    return run


# ======================================================================================
# the benchmark
# ======================================================================================
_PRESETS: dict[str, dict[str, Any]] = {
    # The paper's Implementation Details (NYU Depth v2): 480x640, batch 64, K 16384;
    # fine-tuning Adam 1e-4, batch 4 at the native resolution (epochs: DenseDepth's 20).
    "nyu": dict(input_size=None, pretrain_batch_size=64, queue_size=16384, key_momentum=0.999,
                pretrain_steps=None, pretrain_epochs=200, finetune_batch_size=4, finetune_steps=None,
                finetune_epochs=20, num_workers=8, checkpoint_every=2000),
    # CPU-sized, on the embedded synthetic scenes: hours on a laptop for the full grid.
    "synthetic": dict(input_size=(96, 128), pretrain_batch_size=32, queue_size=1024, key_momentum=0.99,
                      pretrain_steps=1000, pretrain_epochs=None, finetune_batch_size=8, finetune_steps=500,
                      finetune_epochs=None, synthetic_unlabeled=2000, synthetic_train=1000, synthetic_test=200,
                      num_workers=2, checkpoint_every=500),
    # Every cell of every table in a few CPU minutes; the numbers mean nothing. 200
    # training scenes make 1 % two labels: at 32x32 the deepest features are 1x1, and
    # BatchNorm cannot train on a batch of one such map.
    "quick": dict(arch="resnet18", input_size=(32, 32), pretrain_batch_size=8, queue_size=16, key_momentum=0.99,
                  pretrain_steps=3, pretrain_epochs=None, finetune_batch_size=4, finetune_steps=3,
                  finetune_epochs=None, synthetic_unlabeled=16, synthetic_train=200, synthetic_test=8,
                  num_workers=0, checkpoint_every=500, share_pretraining=True, keep_checkpoints=False),
}


@dataclass
class BenchmarkSettings:
    """What ``grmc benchmark`` runs; ``None`` fields take the preset's value.

    The preset is ``"nyu"`` when ``nyu`` is given (the paper's settings),
    ``"quick"`` with ``quick=True`` (tiny settings on synthetic data, every
    cell filled in minutes) and ``"synthetic"`` otherwise (CPU-sized).

    Example::

        >>> s = BenchmarkSettings(quick=True).resolved()
        >>> s.arch, s.input_size, s.finetune_steps
        ('resnet18', (32, 32), 3)
    """

    out: str = "runs/benchmark"
    nyu: str | None = None
    nyu_test: str | None = None
    make3d: str | None = None
    imagenet_weights: Mapping[str, str] | str | None = None
    quick: bool = False
    tables: Sequence[int] = (1, 2, 3)
    methods: Sequence[str] = TABLE1_METHODS
    heads: Sequence[str] = HEADS
    arch: str | None = None
    seeds: Sequence[int] = (0,)
    label_fractions: Sequence[float] = LABEL_FRACTIONS
    share_pretraining: bool | None = None
    keep_checkpoints: bool | None = None
    input_size: Sequence[int] | None = None
    pretrain_batch_size: int | None = None
    queue_size: int | None = None
    key_momentum: float | None = None
    pretrain_steps: int | None = None
    pretrain_epochs: int | None = None
    finetune_batch_size: int | None = None
    finetune_steps: int | None = None
    finetune_epochs: int | None = None
    finetune_lr: float = 1e-4
    synthetic_unlabeled: int | None = None
    synthetic_train: int | None = None
    synthetic_test: int | None = None
    num_workers: int | None = None
    checkpoint_every: int | None = None
    device: str = "auto"
    progress: bool = True

    @property
    def preset(self) -> str:
        return "nyu" if self.nyu else ("quick" if self.quick else "synthetic")

    def resolved(self) -> "BenchmarkSettings":
        values = dataclasses.asdict(self)
        values["imagenet_weights"] = self.imagenet_weights  # asdict would copy a Mapping into a dict anyway
        for key, value in _PRESETS[self.preset].items():
            if values.get(key) is None:
                values[key] = value
        if self.nyu and self.quick:
            raise ConfigError("--quick runs on synthetic data; it cannot be combined with --nyu")
        values["share_pretraining"] = bool(values["share_pretraining"])
        values["keep_checkpoints"] = True if values["keep_checkpoints"] is None else bool(values["keep_checkpoints"])
        values["input_size"] = tuple(values["input_size"]) if values["input_size"] is not None else None
        out = BenchmarkSettings(**values)
        out.validate()
        return out

    def validate(self) -> None:
        from grmc_plugin.depth import list_heads
        from grmc_plugin.registry import list_methods

        _import_baselines()
        known = list_methods()
        bad = [m for m in self.methods if m not in known]
        if bad:
            raise ConfigError(f"--methods: unknown method(s) {bad}; registered: {', '.join(known)}")
        bad = [h for h in self.heads if h not in list_heads()]
        if bad:
            raise ConfigError(f"--heads: unknown head(s) {bad}; available: {', '.join(list_heads())}")
        bad = [t for t in self.tables if t not in (1, 2, 3)]
        if bad:
            raise ConfigError(f"--tables: the paper has tables 1, 2 and 3, got {bad}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or any(s < 0 for s in self.seeds):
            raise ConfigError(f"--seeds must be distinct integers >= 0, got {list(self.seeds)}")
        bad = [f for f in self.label_fractions if not 0 < f <= 1]
        if bad:
            hint = " (give fractions: 0.01 for 1 %)" if any(1 < f <= 100 for f in bad) else ""
            raise ConfigError(f"--label-fractions must lie in (0, 1], got {bad}{hint}")
        if self.arch is not None:
            import timm

            if not timm.is_model(self.arch):
                raise ConfigError(f"--arch {self.arch!r} is not a timm model name")
        for path, flag in ((self.nyu, "--nyu"), (self.nyu_test, "--nyu-test"), (self.make3d, "--make3d")):
            if path is not None and not Path(path).exists():
                raise ConfigError(f"{flag} {path}: no such file or directory")
        if self.nyu_test and not self.nyu:
            raise ConfigError("--nyu-test needs --nyu (the NYU training data to fine-tune on)")
        if {"grmc", "moco"} & set(self.methods) and self.queue_size and self.pretrain_batch_size and (
                self.queue_size % self.pretrain_batch_size):
            raise ConfigError(f"--queue-size ({self.queue_size}) must be a multiple of the pretraining batch "
                              f"({self.pretrain_batch_size})")
        for arch, file in self.imagenet_files().items():
            if not Path(file).is_file():
                raise ConfigError(f"--imagenet-weights {file}: no such file (a local timm weights file for {arch})")

    def imagenet_files(self) -> dict[str, str]:
        """``{arch or "*": weights file}`` from ``imagenet_weights`` (a path, or a mapping)."""
        w = self.imagenet_weights
        if not w:
            return {}
        if isinstance(w, (str, os.PathLike)):
            return {"*": os.fspath(w)}
        return {str(k): os.fspath(v) for k, v in w.items()}

    def imagenet_file(self, arch: str) -> str | None:
        files = self.imagenet_files()
        return files.get(arch) or files.get("*")

    @property
    def on_nyu(self) -> bool:
        return bool(self.nyu)


def _import_baselines() -> None:
    # The baselines register themselves when their module is imported.
    with contextlib.suppress(ImportError):
        import grmc_plugin.methods.baselines  # noqa: F401


def _pretrain_config(s: BenchmarkSettings, method: str, arch: str, seed: int, run_dir: Path,
                     data_path: str | None, num_unlabeled: int | None) -> dict:
    model: dict[str, Any] = {"arch": arch, "batch_size": s.pretrain_batch_size}
    model["input_size"] = list(s.input_size) if s.input_size is not None else [480, 640]
    if method in ("grmc", "moco"):
        model.update(queue_size=s.queue_size, key_momentum=s.key_momentum)
    if method == "exemplar" and num_unlabeled is not None:
        model["num_exemplars"] = int(min(8000, num_unlabeled))
    trainer: dict[str, Any] = {"run_dir": str(run_dir), "seed": int(seed), "device": s.device, "progress_bar": False}
    if s.pretrain_steps:
        steps, every = _steps_multiple(s.pretrain_steps, s.checkpoint_every)
        trainer.update(max_steps=steps, max_epochs=10**6, checkpoint_every_n_steps=every,
                       log_every_n_steps=max(1, min(10, steps // 5)))
    else:
        trainer.update(max_epochs=int(s.pretrain_epochs), checkpoint_every_n_steps=s.checkpoint_every)
    return {"method": method, "model": model,
            "data": {"path": data_path, "num_workers": int(s.num_workers)}, "trainer": trainer}


def _finetune_config(s: BenchmarkSettings, encoder: str, arch: str, head: str, seed: int, run_dir: Path,
                     fraction: float | None, num_labeled: int) -> dict:
    data: dict[str, Any] = {"path": s.nyu, "batch_size": int(s.finetune_batch_size), "subset_seed": int(seed),
                            "label_fraction": fraction}
    if s.nyu:
        data["num_workers"] = int(s.num_workers)
    else:
        data.update(num_workers=0, synthetic_images=int(s.synthetic_train), synthetic_size=list(s.input_size))
    trainer: dict[str, Any] = {"run_dir": str(run_dir), "seed": int(seed), "device": s.device, "progress_bar": False}
    if s.finetune_steps:
        total = s.finetune_steps
    else:  # epochs -> steps, so that the last step lands on a checkpoint (see _steps_multiple)
        total = int(s.finetune_epochs) * math.ceil(num_labeled / min(int(s.finetune_batch_size), num_labeled))
    steps, every = _steps_multiple(total, s.checkpoint_every)
    trainer.update(max_steps=steps, max_epochs=10**6, checkpoint_every_n_steps=every,
                   log_every_n_steps=max(1, min(10, steps // 5)))
    return {"model": {"encoder": encoder, "arch": arch, "head": head, "lr": float(s.finetune_lr)},
            "data": data, "trainer": trainer}


def _num_train(s: BenchmarkSettings) -> int:
    if not s.nyu:
        return int(s.synthetic_train)
    from grmc_plugin.data.depth_datasets import open_depth_dataset

    return len(open_depth_dataset(s.nyu, split="train", load_depth=False))


def _fraction_key(fraction: float | None) -> str:
    return "all" if fraction is None else f"{100 * fraction:g}pct"


def run_benchmark(settings: BenchmarkSettings) -> dict[str, Any]:
    """Run (or resume) the grid; writes ``results.md``, ``results.csv`` and ``results.json`` under ``out``.

    Returns ``{"rows": [...], "markdown": str, "paths": {...}, "trained": n,
    "skipped": n, "evaluated": n, "failed": [...]}``.
    """
    from grmc_plugin.data.labels import num_labeled as count_labels

    s = settings.resolved()
    out = Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    _import_baselines()

    # ---- which cells --------------------------------------------------------------
    # A Table-1 DenseDepth cell also serves Table 3 (the same model, another evaluation set).
    ft_cells: list[dict[str, Any]] = []
    for head in s.heads:
        for method in s.methods:
            for seed in s.seeds:
                tables = [1] if 1 in s.tables else []
                if 3 in s.tables and head == "densedepth" and method in TABLE3_METHODS:
                    tables.append(3)
                if tables:
                    ft_cells.append(dict(head=head, method=method, fraction=None, seed=seed, tables=tables))
    if 2 in s.tables and "densedepth" in s.heads:
        for method in (m for m in TABLE2_METHODS if m in s.methods):
            for fraction in sorted(s.label_fractions):
                for seed in s.seeds:
                    if fraction >= 1.0:
                        continue  # the 100 % point is Table 1's cell
                    ft_cells.append(dict(head="densedepth", method=method, fraction=fraction, seed=seed, tables=[2]))

    # ---- evaluation sets -----------------------------------------------------------
    evaluators: dict[str, Callable[[str], dict]] = {}
    eval_desc: dict[str, str] = {}
    if s.nyu:
        test_path = s.nyu_test or s.nyu
        evaluators["test"] = _file_evaluator(test_path, s.device)
        eval_desc["test"] = f"NYU Depth v2 test split of {test_path} (Eigen crop, flip TTA, per-image mean)"
    else:
        evaluators["test"] = _synthetic_evaluator(_synthetic(s.synthetic_test, s.input_size, split="test"), s.device)
        eval_desc["test"] = (f"synthetic test split (SyntheticRGBD, {s.synthetic_test} images of "
                             f"{s.input_size[0]}x{s.input_size[1]}; Eigen crop scaled, flip TTA, per-image mean)")
    if s.make3d:
        zero_shot = "make3d"
        evaluators[zero_shot] = _file_evaluator(s.make3d, s.device)
        eval_desc[zero_shot] = f"Make3D ({s.make3d}), C1 protocol (gt < 70 m), central crop, zero-shot"
    else:
        zero_shot = "shift"
        size = s.input_size or (480, 640)
        n = s.synthetic_test or 200
        evaluators[zero_shot] = _synthetic_evaluator(_synthetic(n, size, **SHIFT_SPLIT), s.device)
        eval_desc[zero_shot] = f"{SHIFT_DESCRIPTION}; {n} images of {size[0]}x{size[1]}"

    total_steps = len(ft_cells)
    archs = {head: _arch_for(head, s.arch) for head in s.heads}
    pre_methods = sorted({c["method"] for c in ft_cells if c["method"] not in _NO_TRAINING})
    pre_seeds = [s.seeds[0]] if s.share_pretraining else list(s.seeds)
    total_steps += len(pre_methods) * len(set(archs.values())) * len(pre_seeds)

    progress = _progress_bar(total_steps, "benchmark", s.progress)
    cells = _Cells(out, progress)
    failed: list[str] = []
    try:
        # ---- pretraining ---------------------------------------------------------------
        data_path, num_unlabeled = s.nyu, None
        if pre_methods and not s.nyu:
            cells.note("rendering the unlabeled synthetic images")
            data_path = str(materialize_unlabeled(out / "data" / "unlabeled", s.synthetic_unlabeled, s.input_size,
                                                  num_workers=min(2, int(s.num_workers))))
            num_unlabeled = int(s.synthetic_unlabeled)
        elif pre_methods:
            from grmc_plugin.training import open_unlabeled

            num_unlabeled = len(open_unlabeled(s.nyu))
        encoders: dict[tuple[str, str, int], str] = {}
        for arch in sorted(set(archs.values())):
            for method in pre_methods:
                for seed in pre_seeds:
                    run_dir = out / "pretrain" / f"{method}-{arch}-seed{seed}"
                    cells.note(f"pretrain {method} / {arch} / seed {seed}")
                    cfg = _pretrain_config(s, method, arch, seed, run_dir, data_path, num_unlabeled)
                    try:
                        encoders[(method, arch, seed)] = _pretrain_cell(
                            cells, run_dir, cfg, keep_checkpoint=bool(s.keep_checkpoints))["encoder"]
                    except CellSettingsError:
                        raise
                    except GrmcError as exc:
                        failed.append(f"pretrain {method}/{arch}/seed {seed}: {exc}")
                    _advance(progress)

        # ---- fine-tuning + evaluation ----------------------------------------------------
        num_train = _num_train(s)
        rows: list[dict[str, Any]] = []
        with _cached_synthetic():
            for cell in ft_cells:
                head, method, fraction, seed = cell["head"], cell["method"], cell["fraction"], cell["seed"]
                arch = archs[head]
                n_lab = count_labels(num_train, fraction=fraction) if fraction is not None else num_train
                base = dict(head=head, arch=arch, method=method, label_fraction=fraction, num_labeled=n_lab,
                            seed=seed)
                sets = (["test"] if (1 in cell["tables"] or 2 in cell["tables"]) else []) + (
                    [zero_shot] if 3 in cell["tables"] else [])
                run_dir = out / "finetune" / f"{head}-{arch}" / method / _fraction_key(fraction) / f"seed{seed}"
                status, state = "ok", None
                if method == "random":
                    encoder = "random"
                elif method == "imagenet":
                    file = s.imagenet_file(arch)
                    encoder = f"imagenet:{file}" if file else None
                    if not file:
                        status = "not run (no --imagenet-weights)"
                else:
                    encoder = encoders.get((method, arch, pre_seeds[0] if s.share_pretraining else seed))
                    if encoder is None:
                        status = "not run (pretraining failed)"
                if encoder is not None:
                    cells.note(f"fine-tune {head} / {method} / {_fraction_key(fraction)} / seed {seed}")
                    cfg = _finetune_config(s, encoder, arch, head, seed, run_dir, fraction, n_lab)
                    try:
                        state = _finetune_cell(cells, run_dir, cfg, {k: evaluators[k] for k in sets},
                                               keep_checkpoint=bool(s.keep_checkpoints))
                    except CellSettingsError:
                        raise
                    except GrmcError as exc:
                        status = f"failed: {exc}"
                        failed.append(f"fine-tune {head}/{method}/{_fraction_key(fraction)}/seed {seed}: {exc}")
                _advance(progress)
                for table in cell["tables"]:
                    eval_set = zero_shot if table == 3 else "test"
                    row = dict(table=table, **base, eval_set=eval_set, eval_data=eval_desc[eval_set],
                               status=status, run_dir=str(run_dir))
                    if state is not None:
                        row["num_labeled"] = int(state["finetune"].get("num_labeled", n_lab))
                        metrics = state["evals"].get(eval_set, {})
                        row.update({k: metrics.get(k) for k in _all_metrics()})
                        row["num_images"] = metrics.get("num_images")
                    rows.append(row)
    finally:
        if progress is not None:
            progress.close()

    markdown = benchmark_markdown(rows, s, eval_desc, zero_shot)
    paths = _write_benchmark_outputs(out, rows, markdown, s)
    return {"rows": rows, "markdown": markdown, "paths": paths, "trained": cells.trained,
            "skipped": cells.skipped, "evaluated": cells.evaluated, "failed": failed}


def _all_metrics() -> tuple[str, ...]:
    from grmc_plugin.metrics import METRIC_NAMES

    return tuple(METRIC_NAMES)


def _progress_bar(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm ships with Lightning
        return None
    return tqdm(total=total, desc=desc, file=sys.stderr, dynamic_ncols=True)


def _advance(progress: Any, n: int = 1) -> None:
    if progress is not None:
        progress.update(n)


_CSV_COLUMNS = ("table", "head", "arch", "method", "label_fraction", "num_labeled", "seed", "eval_set", "status",
                "d1", "d2", "d3", "rel", "sq_rel", "rms", "rms_log", "log10", "num_images", "eval_data", "run_dir")


def _shared(path: Path) -> Path:
    """Make a results file readable like any other file (atomic writes create it 0600)."""
    umask = os.umask(0o022)
    os.umask(umask)
    with contextlib.suppress(OSError):
        os.chmod(path, 0o666 & ~umask)
    return Path(path)


def _write_csv(path: Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> Path:
    def writer(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
            w.writeheader()
            for row in rows:
                w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in columns})

    return _shared(atomic_write(path, writer))


def _write_benchmark_outputs(out: Path, rows: list[dict], markdown: str, s: BenchmarkSettings) -> dict[str, str]:
    md = _shared(atomic_write(out / "results.md", lambda p: p.write_text(markdown, encoding="utf-8")))
    csv_path = _write_csv(out / "results.csv", rows, _CSV_COLUMNS)
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(s).items()}
    settings["imagenet_weights"] = s.imagenet_files()
    js = _shared(atomic_write_json(out / "results.json", {"settings": settings, "preset": s.preset, "rows": rows}))
    return {"markdown": str(md), "csv": str(csv_path), "json": str(js)}


def _group(rows: Sequence[Mapping[str, Any]], **match: Any) -> list[Mapping[str, Any]]:
    return [r for r in rows if all(r.get(k) == v for k, v in match.items())]


def _cell_text(rows: Sequence[Mapping[str, Any]], metric: str) -> str:
    ok = [r for r in rows if r["status"] == "ok" and r.get(metric) is not None]
    return _fmt([r[metric] for r in ok])


def _status_text(rows: Sequence[Mapping[str, Any]]) -> str | None:
    bad = sorted({r["status"] for r in rows if r["status"] != "ok"})
    return "; ".join(bad) if bad else None


def benchmark_markdown(rows: Sequence[Mapping[str, Any]], s: BenchmarkSettings, eval_desc: Mapping[str, str],
                       zero_shot: str) -> str:
    """``results.md``: the paper's three tables filled with this run's numbers."""
    seeds = list(s.seeds)
    lines = ["# GRMC benchmark: the paper's Tables I-III", ""]
    if s.on_nyu:
        lines += [f"Data: NYU Depth v2 ({s.nyu}); the paper's own numbers are shown in the rows marked *paper*."]
    else:
        lines += ["Data: the embedded **synthetic** indoor scenes (`grmc_plugin.data.synthetic`). These numbers are "
                  "**not comparable** with the paper's NYU Depth v2 results, which are therefore not shown."]
    pre = "shared across seeds (seed %d)" % seeds[0] if s.share_pretraining else "one run per seed"
    lines += [
        "",
        f"Preset `{s.preset}`; seeds {' '.join(map(str, seeds))} (mean ± sample std over seeds where there are "
        f"several); pretraining {pre}.",
        f"Pretraining: input {_size_text(s.input_size)}, batch {s.pretrain_batch_size}, queue {s.queue_size}, key "
        f"momentum {s.key_momentum}, " + (f"{s.pretrain_steps} steps" if s.pretrain_steps else
                                          f"{s.pretrain_epochs} epochs") + ".",
        f"Fine-tuning: Adam lr {s.finetune_lr:g}, batch {s.finetune_batch_size}, " +
        (f"{s.finetune_steps} steps" if s.finetune_steps else f"{s.finetune_epochs} epochs") + ".",
        f"Test set: {eval_desc.get('test', '-')}.",
        "",
    ]
    from grmc_plugin.depth import DEFAULT_ARCH

    if 1 in s.tables:
        lines += ["## Table 1: depth estimation by encoder initialisation", "",
                  "| model | init | | d1 ↑ | d2 ↑ | d3 ↑ | rel ↓ | rms ↓ | log10 ↓ |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for head in s.heads:
            arch = _arch_for(head, s.arch)
            first = True
            for method in s.methods:
                group = _group(rows, table=1, head=head, method=method)
                if not group:
                    continue
                model = f"{_HEAD_TITLES.get(head, head)} / {arch}" if first else ""
                first = False
                n = sum(r["status"] == "ok" for r in group)
                status = _status_text(group)
                if n == 0:
                    lines.append(f"| {model} | {method} | | {status} | | | | | |")
                else:
                    cells = " | ".join(_cell_text(group, m) for m in ROW_METRICS)
                    tag = f"{n} seed{'s' if n > 1 else ''}" + (f"; {status}" if status else "")
                    lines.append(f"| {model} | {method} | {tag} | {cells} |")
                paper = PAPER_TABLE1.get((head, method))
                if s.on_nyu and paper and arch == DEFAULT_ARCH.get(head):
                    lines.append("| | | *paper* | " + " | ".join(f"*{paper[m]:.3f}*" for m in ROW_METRICS) + " |")
        lines.append("")

    if 2 in s.tables and "densedepth" in s.heads:
        fractions = sorted(f for f in s.label_fractions if f < 1.0)
        arch = _arch_for("densedepth", s.arch)
        lines += [f"## Table 2: label efficiency (DenseDepth / {arch})", ""]
        t2 = [r for r in rows if r["table"] == 2]
        counts = {f: next((r["num_labeled"] for r in t2 if r["label_fraction"] == f), None) for f in fractions}
        lines += ["| init | metric | " + " | ".join(f"{_pct(f)} ({counts[f]} labels)" for f in fractions) + " |",
                  "|---|---|" + "---|" * len(fractions)]
        for metric in ("d1", "d2", "d3"):
            for method in TABLE2_METHODS:
                if method not in s.methods:
                    continue
                cells = [_cell_text(_group(t2, method=method, label_fraction=f), metric) for f in fractions]
                lines.append(f"| {method} | {metric} | " + " | ".join(cells) + " |")
                paper = PAPER_TABLE2.get(method)
                if s.on_nyu and paper and arch == DEFAULT_ARCH["densedepth"]:
                    lines.append(f"| *paper* {method} | {metric} | " + " | ".join(
                        f"*{paper[f][metric]:.3f}*" if f in paper else "" for f in fractions) + " |")
        eff = _table2_efficiency(t2, fractions)
        lines += ["", f"Label efficiency (d1, mean over seeds): {eff}."]
        if s.on_nyu:
            lines += ["The paper reports about x3 at 1 % and x2 at 5 % (random needs 3 % / 10 % of the labels "
                      "to match grmc at 1 % / 5 %)."]
        lines.append("")

    if 3 in s.tables and "densedepth" in s.heads:
        arch = _arch_for("densedepth", s.arch)
        title = "Make3D, zero-shot" if zero_shot == "make3d" else "shifted synthetic split, zero-shot (NOT Make3D)"
        lines += [f"## Table 3: {title} (DenseDepth / {arch}, fine-tuned on the training data only)", "",
                  f"Evaluation set: {eval_desc[zero_shot]}.", ""]
        if zero_shot != "make3d":
            lines += ["No `--make3d` folder was given, so the Make3D column is replaced by this synthetic split; "
                      "the paper's Make3D numbers are not comparable and not shown.", ""]
        lines += ["| init | | rel ↓ | rms ↓ | log10 ↓ |", "|---|---|---|---|---|"]
        for method in TABLE3_METHODS:
            group = _group(rows, table=3, method=method)
            if not group:
                continue
            n = sum(r["status"] == "ok" for r in group)
            status = _status_text(group)
            if n == 0:
                lines.append(f"| {method} | {status} | | | |")
            else:
                lines.append(f"| {method} | {n} seed{'s' if n > 1 else ''} | " +
                             " | ".join(_cell_text(group, m) for m in ZERO_SHOT_METRICS) + " |")
            paper = PAPER_TABLE3.get(method)
            if s.on_nyu and zero_shot == "make3d" and paper and arch == DEFAULT_ARCH["densedepth"]:
                lines.append("| | *paper* | " + " | ".join(
                    f"*{paper[m]:.3f}*" if m != "rms" else f"*{paper[m]:.2f}*" for m in ZERO_SHOT_METRICS) + " |")
        lines.append("")
    if any(r["status"].startswith("failed") for r in rows):
        lines += ["## Failed cells", ""]
        lines += [f"- {r['head']} / {r['method']} / {_fraction_key(r['label_fraction'])} / seed {r['seed']}: "
                  f"{r['status']}" for r in rows if r["status"].startswith("failed")]
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _size_text(size: Sequence[int] | None) -> str:
    return "480x640 (native)" if size is None else f"{size[0]}x{size[1]}"


def _curve(rows: Sequence[Mapping[str, Any]], method: str, fractions: Sequence[float],
           metric: str = "d1") -> dict[float, float]:
    out = {}
    for f in fractions:
        values = [r[metric] for r in _group(rows, method=method, label_fraction=f)
                  if r["status"] == "ok" and r.get(metric) is not None]
        if values:
            out[f] = float(np.mean(values))
    return out


def _table2_efficiency(t2: Sequence[Mapping[str, Any]], fractions: Sequence[float]) -> str:
    if not fractions:
        return "no label fractions"
    base, ours = _curve(t2, "random", fractions), _curve(t2, "grmc", fractions)
    at = min(fractions)
    if at not in base or at not in ours:
        return "not computed (random and grmc both need a result at the smallest fraction)"
    eff = label_efficiency(base, ours[at], at)
    return f"**{eff.text}**: {eff.describe()}"


# ======================================================================================
# the demo
# ======================================================================================
@dataclass
class DemoSettings:
    """``grmc demo``: GRMC vs MoCo vs random initialisation on the embedded synthetic scenes.

    Defaults are sized for <= 15 minutes on 2 CPU cores (see the README's Demo
    section for what they measured). The same budgets apply to every method:
    grmc and moco pretrain with identical MoCo settings and steps, and every
    initialisation is fine-tuned with the same labels (per seed), steps, batch
    and learning rate. Pretraining is run once (``pretrain_seed``) and shared
    by the fine-tuning seeds.

    ``eval_split="validation"`` scores on held-out *training-distribution*
    scenes instead of the test split; the defaults were checked there, never
    on the test split.

    Example::

        >>> DemoSettings(tiny=True).resolved().input_size
        (32, 32)
    """

    out: str = "runs/demo"
    arch: str = "resnet18"
    head: str = "densedepth"
    # NYU's 3:4 aspect at 3/20 of its size: 3x3 deepest features, ~0.6 s per
    # pretraining step of 32 on 2 cores.
    input_size: Sequence[int] = (72, 96)
    unlabeled_images: int = 800  # rendered once (~15 s); 150 steps of 32 are 6 epochs
    pretrain_steps: int = 150
    pretrain_batch_size: int = 32
    queue_size: int = 1024  # 32 batches of negatives: refreshed ~5 times in 150 steps
    # The paper's 0.999 suits 10^5 steps; after 150 steps it would leave the key
    # encoder 86 % at its random init. 0.99 keeps ~20 %.
    key_momentum: float = 0.99
    pretrain_lr: float = 0.015  # the paper's SGD lr (cosine to 0 here)
    pretrain_seed: int = 0
    pretrain_methods: Sequence[str] = ("grmc", "moco")
    train_images: int = 1000
    labels: Sequence[int] = (10, 100)  # 1 % and 10 % of the training scenes, the ends of the paper's Table 2
    curve_methods: Sequence[str] = ("random", "grmc")
    smallest_only_methods: Sequence[str] = ("moco",)
    finetune_steps: int = 150  # ~25 s per run; 15 runs
    finetune_batch_size: int = 8
    finetune_lr: float = 1e-4  # the paper's Adam lr
    seeds: Sequence[int] = (0, 1, 2)
    test_images: int = 100
    eval_split: str = "test"
    num_workers: int = 0
    device: str = "cpu"
    keep_checkpoints: str = "figures"
    progress: bool = True
    tiny: bool = False

    def resolved(self) -> "DemoSettings":
        values = dataclasses.asdict(self)
        if self.tiny:
            values.update(input_size=(32, 32), unlabeled_images=8, pretrain_steps=2, pretrain_batch_size=4,
                          queue_size=8, train_images=20, labels=(2, 4), finetune_steps=2, finetune_batch_size=2,
                          seeds=tuple(self.seeds[:2]) if len(self.seeds) >= 2 else tuple(self.seeds),
                          test_images=4)
        values["input_size"] = tuple(int(v) for v in values["input_size"])
        values["labels"] = tuple(sorted(int(v) for v in values["labels"]))
        values["seeds"] = tuple(int(v) for v in values["seeds"])
        out = DemoSettings(**values)
        out.validate()
        return out

    def validate(self) -> None:
        if self.eval_split not in ("test", "validation"):
            raise ConfigError(f"eval_split must be 'test' or 'validation', got {self.eval_split!r}")
        if not self.labels or self.labels[0] < 1 or self.labels[-1] > self.train_images:
            raise ConfigError(f"labels must be counts in [1, train_images={self.train_images}], "
                              f"got {list(self.labels)}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"seeds must be distinct, got {list(self.seeds)}")
        if self.keep_checkpoints not in ("all", "figures"):
            raise ConfigError(f"keep_checkpoints must be 'all' or 'figures', got {self.keep_checkpoints!r}")
        if self.queue_size % self.pretrain_batch_size:
            raise ConfigError(f"queue_size ({self.queue_size}) must be a multiple of the pretraining batch "
                              f"({self.pretrain_batch_size})")
        if self.unlabeled_images < self.pretrain_batch_size:
            raise ConfigError(f"unlabeled_images ({self.unlabeled_images}) must be >= the pretraining batch "
                              f"({self.pretrain_batch_size})")


def _demo_runs(s: DemoSettings) -> list[tuple[str, int, int]]:
    """``(method, labels, seed)`` of every fine-tuning run of the demo."""
    runs = []
    for labels in s.labels:
        for method in (*s.curve_methods, *s.smallest_only_methods):
            if method in s.smallest_only_methods and method not in s.curve_methods and labels != s.labels[0]:
                continue
            for seed in s.seeds:
                runs.append((method, labels, seed))
    return runs


def run_demo(settings: DemoSettings | None = None) -> dict[str, Any]:
    """Pretrain, fine-tune, evaluate and write the report; returns the table, verdict, timing and paths."""
    import torch

    s = (settings or DemoSettings()).resolved()
    _import_baselines()
    started, load_start = time.time(), _load_avg()
    out = Path(s.out)
    report = out / "report"
    report.mkdir(parents=True, exist_ok=True)
    runs = _demo_runs(s)
    progress = _progress_bar(1 + len(s.pretrain_methods) + len(runs) + 1, "demo", s.progress)
    cells = _Cells(out, progress)
    try:
        # ---- data ---------------------------------------------------------------------
        cells.note("rendering synthetic scenes")
        folder = materialize_unlabeled(out / "data" / "unlabeled", s.unlabeled_images, s.input_size,
                                       num_workers=min(2, s.num_workers))
        if s.eval_split == "validation":
            eval_set = _synthetic(s.test_images, s.input_size, **VALIDATION_SPLIT)
            eval_name = f"validation split (SyntheticRGBD train scenes, base seed {VALIDATION_SPLIT['seed']})"
        else:
            eval_set = _synthetic(s.test_images, s.input_size, split="test")
            eval_name = "synthetic test split (SyntheticRGBD split='test', base seed 0)"
        _advance(progress)

        # ---- pretraining (shared by every fine-tuning seed) ----------------------------------
        encoders: dict[str, str] = {}
        pretrain_dirs: dict[str, Path] = {}
        for method in s.pretrain_methods:
            cells.note(f"pretrain {method}")
            run_dir = out / "pretrain" / method
            steps, every = _steps_multiple(s.pretrain_steps, s.pretrain_steps)
            cfg = {
                "method": method,
                "model": {"arch": s.arch, "input_size": list(s.input_size), "batch_size": s.pretrain_batch_size,
                          "queue_size": s.queue_size, "key_momentum": s.key_momentum, "lr": s.pretrain_lr},
                "data": {"path": str(folder), "num_workers": s.num_workers},
                "trainer": {"run_dir": str(run_dir), "max_steps": steps, "max_epochs": 10**6, "seed": s.pretrain_seed,
                            "device": s.device, "progress_bar": False, "checkpoint_every_n_steps": every,
                            "log_every_n_steps": max(1, min(5, steps // 10))},
            }
            encoders[method] = _pretrain_cell(cells, run_dir, cfg, keep_checkpoint=s.keep_checkpoints == "all")[
                "encoder"]
            pretrain_dirs[method] = run_dir
            _advance(progress)

        # ---- fine-tuning + evaluation -----------------------------------------------------------
        evaluate_fn = _synthetic_evaluator(eval_set, s.device)
        results: list[dict[str, Any]] = []
        with _cached_synthetic():
            for method, labels, seed in runs:
                cells.note(f"fine-tune {method}, {labels} labels, seed {seed}")
                run_dir = out / "finetune" / method / f"labels{labels}" / f"seed{seed}"
                steps, every = _steps_multiple(s.finetune_steps, s.finetune_steps)
                encoder = "random" if method == "random" else encoders[method]
                cfg = {
                    "model": {"encoder": encoder, "arch": s.arch, "head": s.head, "lr": s.finetune_lr},
                    "data": {"num_labels": labels, "subset_seed": seed, "batch_size": s.finetune_batch_size,
                             "num_workers": 0, "synthetic_images": s.train_images,
                             "synthetic_size": list(s.input_size)},
                    "trainer": {"run_dir": str(run_dir), "max_steps": steps, "max_epochs": 10**6, "seed": seed,
                                "device": s.device, "progress_bar": False, "checkpoint_every_n_steps": every,
                                "log_every_n_steps": max(1, min(10, steps // 5))},
                }
                # the report's figures use the first seed at the smallest budget
                keep = s.keep_checkpoints == "all" or (seed == s.seeds[0] and labels == s.labels[0])
                state = _finetune_cell(cells, run_dir, cfg, {"eval": evaluate_fn}, keep_checkpoint=keep)
                metrics = state["evals"]["eval"]
                results.append(dict(method=method, labels=labels, fraction=labels / s.train_images, seed=seed,
                                    run_dir=str(run_dir), **{k: metrics.get(k) for k in _all_metrics()}))
                _advance(progress)

        # ---- report --------------------------------------------------------------------------------
        cells.note("figures")
        with torch.no_grad(), _quiet_lightning():
            figures = _demo_figures(s, report, encoders, pretrain_dirs, results, eval_set, out)
        _advance(progress)
    finally:
        if progress is not None:
            progress.close()

    wall = time.time() - started
    timing = {"wall_s": round(wall, 1), "load_avg_start": load_start, "load_avg_end": _load_avg(),
              "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
              "trained_runs": cells.trained, "skipped_runs": cells.skipped,
              "compute_s_of_all_runs": round(_demo_compute_seconds(out), 1)}
    previous = _previous_full_run(report / "results.json", s)
    if cells.trained and not cells.skipped:
        timing["full_run"] = {k: timing[k] for k in ("wall_s", "load_avg_start", "load_avg_end")}
    elif previous:
        timing["full_run"] = previous
    verdict = demo_verdict(results, s)
    table = demo_table(results, s)
    notes = _demo_notes(s, timing, verdict, eval_name)
    index = _write_demo_index(report, s, table, figures, notes)
    _write_csv(report / "results.csv", results,
               ("method", "labels", "fraction", "seed", *_all_metrics(), "run_dir"))
    _shared(atomic_write_json(report / "results.json", {"settings": _jsonable(dataclasses.asdict(s)),
                                                        "results": results, "verdict": verdict, "timing": timing}))
    return {"table": table, "verdict": verdict, "timing": timing, "results": results, "figures": figures,
            "index": str(index), "report_dir": str(report), "trained": cells.trained, "skipped": cells.skipped}


def _previous_full_run(path: Path, s: DemoSettings) -> dict | None:
    """The timing of an earlier invocation that ran every cell itself (same settings), if any."""
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    same = old.get("settings", {})
    mine = _jsonable(dataclasses.asdict(s))
    keys = set(mine) - {"progress", "out"}
    if any(same.get(k) != mine[k] for k in keys):
        return None
    return (old.get("timing") or {}).get("full_run")


def _demo_compute_seconds(out: Path) -> float:
    total = 0.0
    for marker in out.glob("**/cell.json"):
        with contextlib.suppress(Exception):
            total += float(json.loads(marker.read_text()).get("elapsed_s") or 0.0)
    return total


def demo_table(results: Sequence[Mapping[str, Any]], s: DemoSettings) -> str:
    """The demo's Markdown table: one row per (init, label budget), mean ± std over seeds."""
    lines = ["| init | labels | seeds | d1 ↑ | d2 ↑ | d3 ↑ | rel ↓ | rms ↓ | log10 ↓ |",
             "|---|---|---|---|---|---|---|---|---|"]
    for labels in s.labels:
        for method in (*s.curve_methods, *(m for m in s.smallest_only_methods if m not in s.curve_methods)):
            group = [r for r in results if r["method"] == method and r["labels"] == labels]
            if not group:
                continue
            lines.append(f"| {method} | {labels} ({_pct(labels / s.train_images)}) | {len(group)} | " +
                         " | ".join(_fmt([r[m] for r in group]) for m in ROW_METRICS) + " |")
    return "\n".join(lines)


def demo_verdict(results: Sequence[Mapping[str, Any]], s: DemoSettings, method: str = "grmc",
                 baseline: str = "random") -> dict[str, Any]:
    """Did ``method`` beat ``baseline`` in d1 at the smallest label budget? Paired by seed."""
    labels = s.labels[0]
    ours = {r["seed"]: r["d1"] for r in results if r["method"] == method and r["labels"] == labels}
    base = {r["seed"]: r["d1"] for r in results if r["method"] == baseline and r["labels"] == labels}
    seeds = sorted(set(ours) & set(base))
    diffs = [ours[k] - base[k] for k in seeds]
    m_mean, m_std = _mean_std([ours[k] for k in seeds])
    b_mean, b_std = _mean_std([base[k] for k in seeds])
    d_mean, d_std = _mean_std(diffs)
    wins = sum(d > 0 for d in diffs)
    beats = bool(seeds) and d_mean > 0
    text = (
        f"At the smallest budget ({labels} labels), {method} d1 = {_fmt([ours[k] for k in seeds])} and "
        f"{baseline} d1 = {_fmt([base[k] for k in seeds])} over {len(seeds)} fine-tuning seeds; paired difference "
        f"{method} - {baseline} = {_fmt(diffs)} ({wins} of {len(seeds)} seeds in favour of {method}). "
    )
    if not seeds:
        text = f"No paired {method}/{baseline} results at {labels} labels."
    elif beats:
        text += f"**{method} beats {baseline} in d1 at the smallest budget** (by the mean over seeds)."
        if d_std is not None and d_mean <= d_std:
            text += " The difference is within one standard deviation of the per-seed differences."
    else:
        text += f"**{method} does NOT beat {baseline} in d1 at the smallest budget** on this run."
    efficiency = None
    curve = {}
    for r in results:
        if r["method"] == baseline:
            curve.setdefault(r["labels"], []).append(r["d1"])
    if seeds and labels in curve:
        eff = label_efficiency({k: float(np.mean(v)) for k, v in curve.items()}, m_mean, labels)
        efficiency = eff.text
        text += (" Label efficiency (d1, means over seeds): "
                 f"{eff.describe(baseline, method, unit=lambda n: f'{n:.0f} labels')}.")
    return {"labels": labels, "seeds": seeds, "method_d1": [ours[k] for k in seeds],
            "baseline_d1": [base[k] for k in seeds], "method_mean": m_mean, "method_std": m_std,
            "baseline_mean": b_mean, "baseline_std": b_std, "diff_mean": d_mean, "diff_std": d_std,
            "wins": wins, "beats": beats, "label_efficiency": efficiency, "text": text}


def _demo_notes(s: DemoSettings, timing: Mapping[str, Any], verdict: Mapping[str, Any], eval_name: str) -> str:
    load = timing.get("load_avg_start"), timing.get("load_avg_end")
    resumed = timing["skipped_runs"] > 0
    lines = [
        "Synthetic indoor scenes (`grmc_plugin.data.synthetic`), not NYU Depth v2: the numbers are not comparable "
        "with the paper's.",
        "",
        "## Claim",
        "",
        verdict["text"],
        "",
        "## Settings",
        "",
        f"- encoder `{s.arch}`, head `{s.head}`, input {s.input_size[0]}x{s.input_size[1]}",
        f"- pretraining ({', '.join(s.pretrain_methods)}; identical MoCo settings): {s.unlabeled_images} unlabeled "
        f"images, {s.pretrain_steps} steps, batch {s.pretrain_batch_size}, queue {s.queue_size}, key momentum "
        f"{s.key_momentum}, SGD lr {s.pretrain_lr} (cosine); run once with seed {s.pretrain_seed} and shared by "
        "the fine-tuning seeds",
        f"- fine-tuning (every init alike): labels {', '.join(map(str, s.labels))} of {s.train_images} training "
        f"scenes (the same labeled subset for every init of a seed), {s.finetune_steps} steps, batch "
        f"{s.finetune_batch_size}, Adam lr {s.finetune_lr:g}; seeds {', '.join(map(str, s.seeds))}",
        f"- evaluation: {eval_name}, {s.test_images} images, Eigen crop (scaled), flip TTA, per-image mean",
        "",
        "## Timing",
        "",
        f"- wall time of this invocation: {timing['wall_s']:.0f} s ({timing['wall_s'] / 60:.1f} min)"
        + (" -- resumed: finished runs were skipped" if resumed else ""),
        f"- load average (1, 5, 15 min) at start {load[0]}, at end {load[1]}; {timing['cpu_count']} CPUs, "
        f"{timing['torch_threads']} torch threads",
        f"- pretraining and fine-tuning runs, summed: {timing['compute_s_of_all_runs']:.0f} s (evaluation, "
        "rendering and figures excluded)",
    ]
    full = timing.get("full_run")
    if resumed and full:
        lines.append(f"- the invocation that ran every cell took {full['wall_s']:.0f} s "
                     f"({full['wall_s'] / 60:.1f} min), load average {full['load_avg_start']} -> "
                     f"{full['load_avg_end']}")
    lines += ["", "The defaults were checked on a validation split of training-distribution scenes "
              "(`grmc demo --validation`), never on the test split."]
    return "\n".join(lines)


def _write_demo_index(report: Path, s: DemoSettings, table: str, figures: Mapping[str, Path], notes: str) -> Path:
    from grmc_plugin.report import write_report_index

    tables = "## Results (mean ± sample std over fine-tuning seeds)\n\n" + table
    return write_report_index(report, title="grmc demo: gradient-field MoCo vs MoCo vs random initialisation",
                              tables_markdown=tables, figures=figures, notes=notes)


def _demo_figures(s: DemoSettings, report: Path, encoders: Mapping[str, str], pretrain_dirs: Mapping[str, Path],
                  results: Sequence[Mapping[str, Any]], eval_set: Any, out: Path) -> dict[str, Path]:
    from grmc_plugin.depth import predict_depth
    from grmc_plugin.export import create_encoder
    from grmc_plugin.finetuning import load_depth_model
    from grmc_plugin.report import (plot_first_layer_kernels, plot_gradient_field, plot_label_efficiency,
                                    plot_predictions, plot_training_curves)

    figures: dict[str, Path] = {}
    # Fig. 3 on a larger render of the first pretraining scene, so the edges are visible.
    scene = _synthetic(1, (240, 320), split="unlabeled", load_depth=False)[0]["rgb"]
    figures["Fig. 3: image, Sobel magnitude, Canny mask and gradient field (the GRMC key)"] = plot_gradient_field(
        scene, report / "fig3_gradient_field.png")

    seed0, smallest = s.seeds[0], s.labels[0]
    ckpts = {m: out / "finetune" / m / f"labels{smallest}" / f"seed{seed0}" / "checkpoints" / "last.ckpt"
             for m in dict.fromkeys((*s.curve_methods, *s.smallest_only_methods))}
    models = {m: load_depth_model(p) for m, p in ckpts.items() if p.is_file()}

    kernels: dict[str, Any] = {}
    for method in s.pretrain_methods:
        kernels[f"{method}: after pretraining"] = create_encoder(encoders[method])
        if method in models:
            kernels[f"{method}: after fine-tuning ({smallest} labels)"] = models[method].net
    if "random" in models:
        kernels[f"random: after fine-tuning ({smallest} labels)"] = models["random"].net
    figures["Fig. 5: first-layer kernels after pretraining and after fine-tuning"] = plot_first_layer_kernels(
        kernels, report / "fig5_kernels.png")

    picks = list(range(min(4, len(eval_set))))
    samples = [eval_set[i] for i in picks]
    preds = {m: [predict_depth(model, smp["rgb"]) for smp in samples] for m, model in models.items()}
    figures[f"Fig. 4: RGB, ground truth and predictions ({smallest} labels, seed {seed0})"] = plot_predictions(
        [smp["rgb"] for smp in samples], [np.where(smp["mask"], smp["depth"], 0.0) for smp in samples], preds,
        report / "fig4_predictions.png", names=[smp["name"].rsplit("/", 1)[-1] for smp in samples])

    curves: dict[str, dict[float, list[float]]] = {}
    for r in results:
        curves.setdefault(r["method"], {}).setdefault(r["fraction"], []).append(r["d1"])
    figures["Label efficiency: d1 against the fraction of labelled training scenes"] = plot_label_efficiency(
        curves, report / "label_efficiency_d1.png", metric="d1")

    logs = {}
    for method, run_dir in pretrain_dirs.items():
        versions = sorted((run_dir / "logs").glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name[8:]))
        if versions:
            logs[method] = versions[-1]
    if logs:
        with contextlib.suppress(ValueError):  # too few logged steps (tiny runs): no curve to draw
            figures["Pretraining curves: contrastive loss and positive / negative similarity"] = plot_training_curves(
                logs, report / "pretraining_curves.png", keys=("train/loss",))
    return figures


# ======================================================================================
# command line
# ======================================================================================
def _imagenet_arg(values: Sequence[str] | None) -> dict[str, str] | None:
    if not values:
        return None
    out: dict[str, str] = {}
    for value in values:
        arch, sep, file = value.partition("=")
        if sep and arch and not Path(value).exists():
            out[arch] = file
        else:
            out["*"] = value
    return out


def _benchmark_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/benchmark", help="results and run directories (default runs/benchmark)")
    p.add_argument("--nyu", help="NYU Depth v2 training data (nyu_data.zip / nyu_depth_v2_labeled.mat): pretraining "
                   "+ fine-tuning with the paper's settings; default: the embedded synthetic scenes")
    p.add_argument("--nyu-test", help="NYU test file (nyu_test.zip); default: the test split of --nyu")
    p.add_argument("--make3d", help="Make3D folder (Test134 + Gridlaserdata) for Table 3; default: a shifted "
                   "synthetic split, labelled as such")
    p.add_argument("--imagenet-weights", nargs="+", metavar="[ARCH=]FILE",
                   help="local timm ImageNet weights for the imagenet row (one file, or ARCH=FILE per architecture)")
    p.add_argument("--quick", action="store_true", help="tiny settings on synthetic data: every cell in minutes")
    p.add_argument("--tables", nargs="+", type=int, default=[1, 2, 3], choices=[1, 2, 3])
    p.add_argument("--methods", nargs="+", default=list(TABLE1_METHODS))
    p.add_argument("--heads", nargs="+", default=list(HEADS))
    p.add_argument("--arch", help="one timm encoder for every head (default: densenet161 / resnet50)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--label-fractions", nargs="+", type=float, default=list(LABEL_FRACTIONS))
    p.add_argument("--share-pretraining", action="store_true", default=None,
                   help="pretrain once (first seed) and fine-tune every seed from it")
    p.add_argument("--input-size", nargs=2, type=int, metavar=("H", "W"))
    p.add_argument("--batch-size", type=int, dest="pretrain_batch_size", help="pretraining batch")
    p.add_argument("--queue-size", type=int)
    p.add_argument("--pretrain-steps", type=int)
    p.add_argument("--pretrain-epochs", type=int)
    p.add_argument("--finetune-batch-size", type=int)
    p.add_argument("--finetune-steps", type=int)
    p.add_argument("--finetune-epochs", type=int)
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--num-workers", type=int)
    p.add_argument("--no-progress", action="store_true")


def benchmark_settings_from_args(args: argparse.Namespace) -> BenchmarkSettings:
    if args.pretrain_steps and args.pretrain_epochs:
        raise ConfigError("give --pretrain-steps or --pretrain-epochs, not both")
    if args.finetune_steps and args.finetune_epochs:
        raise ConfigError("give --finetune-steps or --finetune-epochs, not both")
    return BenchmarkSettings(
        out=args.out, nyu=args.nyu, nyu_test=args.nyu_test, make3d=args.make3d,
        imagenet_weights=_imagenet_arg(args.imagenet_weights), quick=args.quick, tables=tuple(args.tables),
        methods=tuple(args.methods), heads=tuple(args.heads), arch=args.arch, seeds=tuple(args.seeds),
        label_fractions=tuple(args.label_fractions), share_pretraining=args.share_pretraining,
        input_size=tuple(args.input_size) if args.input_size else None,
        pretrain_batch_size=args.pretrain_batch_size, queue_size=args.queue_size,
        pretrain_steps=args.pretrain_steps, pretrain_epochs=args.pretrain_epochs,
        finetune_batch_size=args.finetune_batch_size, finetune_steps=args.finetune_steps,
        finetune_epochs=args.finetune_epochs, device=args.device, num_workers=args.num_workers,
        progress=not args.no_progress,
    )


def cmd_benchmark(args: argparse.Namespace) -> int:
    result = run_benchmark(benchmark_settings_from_args(args))
    print(result["markdown"])
    print(f"wrote {result['paths']['markdown']} and {result['paths']['csv']} "
          f"({result['trained']} runs trained, {result['skipped']} finished cells skipped)")
    for failure in result["failed"]:
        print(f"failed: {failure}", file=sys.stderr)
    return 1 if result["failed"] else 0


def add_benchmark_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``grmc benchmark`` (the paper's Tables 1-3 as a resumable grid)."""
    p = subparsers.add_parser(
        "benchmark", help="run the paper's Tables 1-3 (pretrain x fine-tune x evaluate), resumable",
        description="Pretrain every method, fine-tune every head, evaluate, and write results.md / results.csv. "
                    "A rerun skips finished cells. Default data: the embedded synthetic scenes.")
    _benchmark_arguments(p)
    p.set_defaults(func=cmd_benchmark)
    return p


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    d = DemoSettings()
    p.add_argument("--out", default=d.out, help=f"run directory; the report goes to OUT/report (default {d.out})")
    p.add_argument("--seeds", nargs="+", type=int, default=list(d.seeds), help="fine-tuning seeds")
    p.add_argument("--arch", default=d.arch)
    p.add_argument("--input-size", nargs=2, type=int, default=list(d.input_size), metavar=("H", "W"))
    p.add_argument("--pretrain-steps", type=int, default=d.pretrain_steps)
    p.add_argument("--finetune-steps", type=int, default=d.finetune_steps)
    p.add_argument("--labels", nargs="+", type=int, default=list(d.labels), help="label budgets (counts)")
    p.add_argument("--validation", action="store_true",
                   help="score on a validation split of training-distribution scenes instead of the test split")
    p.add_argument("--num-workers", type=int, default=d.num_workers, help="pretraining DataLoader workers")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default=d.device)
    p.add_argument("--tiny", action="store_true", help="seconds-long smoke run (tests); the numbers mean nothing")
    p.add_argument("--no-progress", action="store_true")


def demo_settings_from_args(args: argparse.Namespace) -> DemoSettings:
    return DemoSettings(out=args.out, seeds=tuple(args.seeds), arch=args.arch, input_size=tuple(args.input_size),
                        pretrain_steps=args.pretrain_steps, finetune_steps=args.finetune_steps,
                        labels=tuple(args.labels), eval_split="validation" if args.validation else "test",
                        num_workers=args.num_workers, device=args.device, tiny=args.tiny,
                        progress=not args.no_progress)


def cmd_demo(args: argparse.Namespace) -> int:
    result = run_demo(demo_settings_from_args(args))
    print(result["table"])
    print()
    print(result["verdict"]["text"].replace("**", ""))
    t = result["timing"]
    print(f"\nwall time {t['wall_s']:.0f} s, load average {t['load_avg_start']} -> {t['load_avg_end']}; "
          f"report: {result['index']} (+ index.html)")
    return 0


def add_demo_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``grmc demo`` (the main job on the embedded synthetic scenes, CPU-sized, with a report)."""
    p = subparsers.add_parser(
        "demo", help="pretrain grmc and moco, fine-tune with few labels, evaluate and write a report (CPU, minutes)",
        description="The main job on the embedded synthetic scenes in about 15 minutes on 2 CPU cores: "
                    "grmc vs moco vs random initialisation with few labels, over several seeds.")
    _demo_arguments(p)
    p.set_defaults(func=cmd_demo)
    return p


def _standalone(add: Callable[[argparse._SubParsersAction], argparse.ArgumentParser], name: str,
                argv: Sequence[str] | None) -> int:
    parser = argparse.ArgumentParser(prog=f"grmc {name}")
    sub = parser.add_subparsers(dest="command")
    add(sub)
    args = parser.parse_args([name, *(sys.argv[1:] if argv is None else argv)])
    from grmc_plugin.cli import run_command

    return run_command(args, name, resume_hint="run the same command again to resume")


def benchmark_main(argv: Sequence[str] | None = None) -> int:
    """``grmc benchmark`` as a standalone entry point (``examples/reproduce_paper.py``)."""
    return _standalone(add_benchmark_parser, "benchmark", argv)


def demo_main(argv: Sequence[str] | None = None) -> int:
    """``grmc demo`` as a standalone entry point (``examples/demo.py``)."""
    return _standalone(add_demo_parser, "demo", argv)
