"""Depth metrics and the NYU / Make3D evaluation protocols.

``compute_depth_metrics`` scores predictions against ground truth on valid
pixels (``min_depth < gt < max_depth``, and the mask), with predictions clipped
to ``[min_depth, max_depth]``: the threshold accuracies d1..d3 (``max(gt/p,
p/gt) < 1.25^k``), rel, sq_rel, rms, rms_log and log10. By default each image
is scored on its own and the scores are averaged over images (how the paper's
Table 1 was computed); ``mode="pooled"`` pools every valid pixel of every image
(DenseDepth's own numbers).

``evaluate`` runs a ``DepthNet``/``DepthModel`` over a dataset in the shared
sample format and applies a protocol:

* ``"nyu"``: valid where ``1e-3 < gt < 10`` m, Eigen crop (on by default),
  prediction upsampled bilinearly to the ground-truth resolution;
* ``"make3d"`` (C1): valid where ``0 < gt < 70`` m, a central 2:1 crop of the
  image and the matching rows of the ground-truth grid, prediction resized to
  that grid; report rel / rms / log10 (no median scaling).

Example::

    >>> import numpy as np
    >>> from grmc_plugin.metrics import compute_depth_metrics, format_table_row
    >>> gt = np.full((4, 4), 2.0); pred = gt * 1.1
    >>> m = compute_depth_metrics(pred, gt)
    >>> round(m["rel"], 3), m["d1"]
    (0.1, 1.0)
    >>> format_table_row(m)
    '1.000 | 1.000 | 1.000 | 0.100 | 0.200 | 0.041'
"""

from __future__ import annotations

import warnings
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from grmc_plugin.data.crops import CENTER_CROP, NYU_CROPS, eigen_crop_bounds, eigen_crop_mask, make3d_crop_rows
from grmc_plugin.data.make3d import MAKE3D_MAX_DEPTH
from grmc_plugin.data.transforms_depth import sample_to_tensors
from grmc_plugin.errors import ConfigError, DataFormatError
from grmc_plugin.runtime import progress_bar

__all__ = [
    "METRIC_NAMES",
    "PAPER_TABLE_ROW",
    "MAKE3D_TABLE_ROW",
    "compute_depth_metrics",
    "depth_metric_sums",
    "metrics_from_sums",
    "eigen_crop_mask",
    "eigen_crop_bounds",
    "make3d_crop_rows",
    "upsample_to",
    "evaluate",
    "format_table_row",
]

METRIC_NAMES = ("d1", "d2", "d3", "rel", "sq_rel", "rms", "rms_log", "log10")
PAPER_TABLE_ROW = ("d1", "d2", "d3", "rel", "rms", "log10")
MAKE3D_TABLE_ROW = ("rel", "rms", "log10")

# Per-image sufficient statistics; every metric is a function of these sums.
_SUM_KEYS = ("n", "t1", "t2", "t3", "abs_rel", "sq_rel", "sq", "sq_log", "log10")

MAKE3D_INPUT_SIZE = (320, 640)


def _to_numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        x = x.numpy() if x.dtype != torch.bool else x.numpy().astype(bool)
    arr = np.asarray(x)
    if arr.dtype == object:
        raise ValueError(f"{name}: expected a numeric array, got dtype object")
    return arr


def _batched(arr: np.ndarray, name: str) -> np.ndarray:
    """Shape to (B, H, W): accepts (H, W), (B, H, W) and (B, 1, H, W)."""
    if arr.ndim == 2:
        return arr[None]
    if arr.ndim == 3:
        return arr
    if arr.ndim == 4 and arr.shape[1] == 1:
        return arr[:, 0]
    raise ValueError(f"{name}: expected (H, W), (B, H, W) or (B, 1, H, W), got shape {arr.shape}")


def depth_metric_sums(
    pred: Any,
    gt: Any,
    mask: Any | None = None,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 10.0,
    clip_min: float | None = None,
) -> dict[str, np.ndarray]:
    """Per-image sums (arrays of length B) from which every metric follows.

    Valid pixels: ``mask & isfinite(gt) & (min_depth < gt < max_depth)``;
    predictions are clipped to ``[clip_min, max_depth]`` (``clip_min`` defaults
    to ``min_depth``; the GRMC authors' code clipped at 0.1 m). Non-finite
    predictions are an error: they would make every number meaningless.
    Computed in float64.
    """
    p = _batched(_to_numpy(pred, "pred"), "pred").astype(np.float64)
    g = _batched(_to_numpy(gt, "gt"), "gt").astype(np.float64)
    if p.shape != g.shape:
        raise ValueError(
            f"prediction shape {p.shape} != ground-truth shape {g.shape}; upsample the prediction "
            "to the ground-truth resolution first (grmc_plugin.metrics.upsample_to)"
        )
    if not (0 < min_depth < max_depth):
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(g) & (g > min_depth) & (g < max_depth)
    if mask is not None:
        m = _batched(_to_numpy(mask, "mask"), "mask").astype(bool)
        if m.shape != g.shape:
            raise ValueError(f"mask shape {m.shape} != ground-truth shape {g.shape}")
        valid &= m
    if not np.isfinite(p[valid]).all():
        raise ValueError("prediction has NaN/inf at valid ground-truth pixels")
    low = min_depth if clip_min is None else float(clip_min)
    if not 0 < low < max_depth:
        raise ValueError(f"need 0 < clip_min < max_depth, got {low}, {max_depth}")
    p = np.clip(np.nan_to_num(p, nan=low), low, max_depth)
    g = np.where(valid, g, 1.0)  # placeholder keeps logs finite; masked out below
    w = valid.astype(np.float64)
    thr = np.maximum(g / p, p / g)
    err = g - p
    log_err = np.log(g) - np.log(p)
    axes = (1, 2)
    return {
        "n": w.sum(axes),
        "t1": (w * (thr < 1.25)).sum(axes),
        "t2": (w * (thr < 1.25**2)).sum(axes),
        "t3": (w * (thr < 1.25**3)).sum(axes),
        "abs_rel": (w * np.abs(err) / g).sum(axes),
        "sq_rel": (w * err**2 / g).sum(axes),
        "sq": (w * err**2).sum(axes),
        "sq_log": (w * log_err**2).sum(axes),
        "log10": (w * np.abs(np.log10(g) - np.log10(p))).sum(axes),
    }


def metrics_from_sums(sums: Mapping[str, Any]) -> dict[str, float]:
    """Metrics from (already summed) statistics; ``n`` must be positive."""
    n = float(np.sum(sums["n"]))
    if n <= 0:
        raise ValueError("no valid ground-truth pixels to score")
    s = {k: float(np.sum(sums[k])) for k in _SUM_KEYS}
    return {
        "d1": s["t1"] / n,
        "d2": s["t2"] / n,
        "d3": s["t3"] / n,
        "rel": s["abs_rel"] / n,
        "sq_rel": s["sq_rel"] / n,
        "rms": float(np.sqrt(s["sq"] / n)),
        "rms_log": float(np.sqrt(s["sq_log"] / n)),
        "log10": s["log10"] / n,
    }


def _per_image(sums: Mapping[str, np.ndarray]) -> list[dict[str, float] | None]:
    out: list[dict[str, float] | None] = []
    for i in range(len(sums["n"])):
        one = {k: sums[k][i] for k in _SUM_KEYS}
        out.append(metrics_from_sums(one) if one["n"] > 0 else None)
    return out


def _combine(per_image: Sequence[dict[str, float] | None], sums: Mapping[str, Any], mode: str) -> dict[str, float]:
    if mode == "pooled":
        return metrics_from_sums(sums)
    scored = [m for m in per_image if m is not None]
    if not scored:
        raise ValueError("no valid ground-truth pixels to score")
    if len(scored) < len(per_image):
        warnings.warn(
            f"{len(per_image) - len(scored)} of {len(per_image)} images have no valid ground-truth pixel "
            "and are left out of the per-image mean",
            stacklevel=3,
        )
    return {k: float(np.mean([m[k] for m in scored])) for k in METRIC_NAMES}


def _check_mode(mode: str) -> None:
    if mode not in ("per_image", "pooled"):
        raise ConfigError(f"mode must be 'per_image' or 'pooled', got {mode!r}")


def compute_depth_metrics(
    pred: Any,
    gt: Any,
    mask: Any | None = None,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 10.0,
    mode: str = "per_image",
) -> dict[str, float]:
    """d1, d2, d3, rel, sq_rel, rms, rms_log, log10 of ``pred`` against ``gt`` (metres).

    ``pred``, ``gt`` and ``mask`` are NumPy arrays or torch tensors of one shape:
    ``(H, W)``, ``(B, H, W)`` or ``(B, 1, H, W)``. ``mode="per_image"`` averages
    per-image scores (images without a valid pixel are left out, with a
    warning); ``"pooled"`` scores all valid pixels together. Raises
    ``ValueError`` when nothing is valid.
    """
    _check_mode(mode)
    sums = depth_metric_sums(pred, gt, mask, min_depth=min_depth, max_depth=max_depth)
    return _combine(_per_image(sums), sums, mode)


# --------------------------------------------------------------------------------------
# resizing (the crops themselves are defined once, in grmc_plugin.data.crops)
# --------------------------------------------------------------------------------------
def upsample_to(pred: Any, size: Sequence[int]) -> torch.Tensor:
    """Bilinear resize of a ``(B, 1, h, w)`` (or ``(h, w)``) prediction to ``size = (H, W)``."""
    t = torch.as_tensor(pred)
    squeeze = t.ndim == 2
    if squeeze:
        t = t[None, None]
    if t.ndim == 3:
        t = t[:, None]
    size = (int(size[0]), int(size[1]))
    if tuple(t.shape[-2:]) != size:
        t = F.interpolate(t.float(), size=size, mode="bilinear", align_corners=False)
    return t[0, 0] if squeeze else t


# --------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------
def _sample_tensors(sample: Mapping[str, Any], index: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray, str]:
    """(image (3,H,W) float in [0,1], depth HxW metres, mask HxW bool, name): the scoring view of a sample."""
    t = sample_to_tensors(sample, evaluation=True, index=index)
    return t["image"], t["depth"][0].numpy(), t["mask"][0].numpy(), str(t["name"])


def _predict_fn(model: Any):
    predict = getattr(model, "predict", None)
    if predict is None:
        raise TypeError(f"evaluate needs a DepthNet/DepthModel (anything with predict(image01, flip_tta)), got {type(model).__name__}")
    return predict


def _progress(iterable: Iterable, total: int, enabled: bool) -> Iterable:
    return progress_bar(total, "evaluate", enabled, iterable)


# (image, depth, mask, name) of one sample, after the protocol's crop.
_Item = tuple[torch.Tensor, np.ndarray, np.ndarray, str]


def _check_evaluate_args(
    protocol: str, mode: str, batch_size: int, max_depth: float | None, input_size: Sequence[int] | str | None
) -> tuple[float, tuple[int, int] | None]:
    """Validate ``evaluate``'s settings; return ``(max_depth, input_size)`` with the protocol's defaults filled in."""
    _check_mode(mode)
    if protocol not in ("nyu", "make3d"):
        raise ConfigError(f"protocol must be 'nyu' or 'make3d', got {protocol!r}")
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    if max_depth is None:
        max_depth = 10.0 if protocol == "nyu" else MAKE3D_MAX_DEPTH
    if input_size == "auto":
        input_size = MAKE3D_INPUT_SIZE if protocol == "make3d" else None
    elif input_size is not None:
        input_size = (int(input_size[0]), int(input_size[1]))
    return max_depth, input_size


def _prepare_sample(sample: Mapping[str, Any], index: int, protocol: str) -> _Item:
    """One sample as tensors; for Make3D, cut to the central rows of image and ground truth."""
    image, depth, mask, name = _sample_tensors(sample, index)
    if protocol == "make3d":
        r0, r1 = make3d_crop_rows(image.shape[-2], kind="image")
        g0, g1 = make3d_crop_rows(depth.shape[0], kind="gt")
        image, depth, mask = image[:, r0:r1], depth[g0:g1], mask[g0:g1]
    return image, depth, mask, name


def _same_size_batches(items: Iterable[_Item], batch_size: int) -> Iterable[list[_Item]]:
    """Consecutive items in batches of up to ``batch_size``; a change of image or depth size starts a new batch.

    Lazy, so each batch is scored before the next samples are loaded.
    """
    group: list[_Item] = []
    for item in items:
        if group and (item[0].shape != group[0][0].shape or item[1].shape != group[0][1].shape):
            yield group
            group = []
        group.append(item)
        if len(group) >= batch_size:
            yield group
            group = []
    if group:
        yield group


def _score_batch(
    group: Sequence[_Item],
    predict: Any,
    *,
    device: str | torch.device,
    input_size: tuple[int, int] | None,
    flip_tta: bool,
    crop_box: Sequence[int] | None,
    min_depth: float,
    max_depth: float,
    clip_min: float | None,
) -> dict[str, np.ndarray]:
    """Predict one batch and return its per-image metric sums (``depth_metric_sums``) at ground-truth resolution."""
    images = torch.stack([g[0] for g in group]).to(device)
    if input_size is not None and tuple(images.shape[-2:]) != tuple(input_size):
        images = F.interpolate(images, size=input_size, mode="bilinear", align_corners=False, antialias=True)
    with torch.no_grad():
        pred = predict(images, flip_tta=flip_tta)
    pred = torch.as_tensor(pred).float().cpu()
    if pred.ndim == 3:
        pred = pred[:, None]
    gt = np.stack([g[1] for g in group])
    mask = np.stack([g[2] for g in group])
    pred = upsample_to(pred, gt.shape[-2:])
    if crop_box is not None:
        mask = mask & eigen_crop_mask(*gt.shape[-2:], crop_box)[None]
    return depth_metric_sums(pred, gt, mask, min_depth=min_depth, max_depth=max_depth, clip_min=clip_min)


def _evaluation_result(
    metrics: Mapping[str, float],
    names: Sequence[str],
    sums: Mapping[str, np.ndarray],
    per_image: Sequence[dict[str, float] | None],
    **settings: Any,
) -> dict[str, Any]:
    """``evaluate``'s return value: the metrics, counts, ``settings`` and one ``per_image`` row per image."""
    result: dict[str, Any] = dict(metrics)
    result.update(
        num_images=len(per_image),
        num_scored=int(sum(m is not None for m in per_image)),
        **settings,
        per_image=[
            {"name": nm, "num_pixels": int(sums["n"][i]), **(m if m is not None else {k: None for k in METRIC_NAMES})}
            for i, (nm, m) in enumerate(zip(names, per_image))
        ],
    )
    return result


def evaluate(
    model: Any,
    dataset: Any,
    *,
    protocol: str = "nyu",
    flip_tta: bool = True,
    eigen_crop: bool = True,
    mode: str = "per_image",
    batch_size: int = 1,
    device: str | torch.device = "cpu",
    progress: bool = False,
    input_size: Sequence[int] | str | None = "auto",
    min_depth: float = 1e-3,
    max_depth: float | None = None,
    crop: str = "densedepth",
    clip_min: float | None = None,
) -> dict[str, Any]:
    """Score ``model`` on ``dataset`` (samples in the shared format) under a protocol.

    ``protocol="nyu"``: the network sees each image as it is; its prediction
    (with flip TTA by default) is upsampled bilinearly to the ground truth and
    scored where ``min_depth < gt < max_depth`` (10 m) inside ``crop``:
    ``"densedepth"`` (``[20:460, 24:616]``, DenseDepth's and the authors'),
    ``"eigen"`` (``[45:471, 41:601]``, BTS / AdaBins), ``"file"`` (the crop the
    dataset read from its file, e.g. ``nyu_test.zip``'s ``eigen_test_crop.npy``)
    ``"center"`` (the central 90 % of rows and columns, ``CENTER_CROP``: for
    data without a protocol crop) or ``"none"`` (``eigen_crop=False`` is ``"none"`` too). Predictions are
    clipped to ``[clip_min, max_depth]`` (``clip_min``: ``min_depth`` unless
    given; the authors' code used 0.1). The crop and clip used are returned. ``protocol="make3d"`` (C1): the image's central
    rows (``make3d_crop_rows(H, kind="image")``) are resized to ``input_size``
    ("auto": 320 x 640, i.e. NYU's width at the crop's 2:1 aspect; ``None``:
    as they are), the prediction is resized bilinearly to the ground-truth rows
    ``make3d_crop_rows(h, kind="gt")`` and scored where ``gt < 70`` m
    (``min_depth`` 1e-3 stands in for C1's ``gt > 0``: laser depths are metres).
    For NYU ``input_size="auto"`` means as they are; a size resizes the image.

    Returns the metrics (``METRIC_NAMES``) averaged per ``mode``, plus
    ``num_images``, ``num_scored`` and ``per_image`` (a list of
    ``{"name", "num_pixels", <metrics>}``; metrics are None for an image
    without valid pixels), and the settings used.
    """
    max_depth, input_size = _check_evaluate_args(protocol, mode, batch_size, max_depth, input_size)
    predict = _predict_fn(model)
    n = len(dataset)
    if n == 0:
        raise DataFormatError("evaluate: the dataset is empty")

    was_training = getattr(model, "training", False)
    if hasattr(model, "to"):
        model.to(device)
    if hasattr(model, "eval"):
        model.eval()

    crop_name, crop_box = _crop_box(dataset, protocol, crop if eigen_crop else "none")
    names: list[str] = []
    all_sums: list[dict[str, np.ndarray]] = []
    try:
        items = (_prepare_sample(dataset[i], i, protocol) for i in _progress(range(n), n, progress))
        for group in _same_size_batches(items, batch_size):
            all_sums.append(_score_batch(group, predict, device=device, input_size=input_size, flip_tta=flip_tta,
                                         crop_box=crop_box, min_depth=min_depth, max_depth=max_depth,
                                         clip_min=clip_min))
            names.extend(g[3] for g in group)
    finally:
        if hasattr(model, "train"):
            model.train(was_training)

    sums = {k: np.concatenate([s[k] for s in all_sums]) for k in _SUM_KEYS}
    per_image = _per_image(sums)
    try:
        # Called here, not in a helper: _combine's warning (stacklevel=3) must point at evaluate's caller.
        metrics = _combine(per_image, sums, mode)
    except ValueError:
        raise DataFormatError(f"evaluate: none of the {n} images has a valid ground-truth pixel under protocol {protocol!r}") from None
    return _evaluation_result(
        metrics, names, sums, per_image, protocol=protocol, mode=mode, flip_tta=flip_tta,
        eigen_crop=crop_box is not None, crop=crop_name, crop_box=list(crop_box) if crop_box is not None else None,
        min_depth=min_depth, max_depth=max_depth, clip=[min_depth if clip_min is None else float(clip_min), max_depth],
    )


def scoring_note(result: Mapping[str, Any]) -> str:
    """How an evaluation was scored, printed under its table: the crop and the prediction clip."""
    lo, hi = result["clip"]
    return f"scored: {crop_description(result)}; predictions clipped to [{lo:g}, {hi:g}] m"


def crop_description(result: Mapping[str, Any]) -> str:
    """``"densedepth crop [20:460, 24:616]"`` for an ``evaluate`` result (rows / cols at 480 x 640).

        >>> crop_description({"crop": "eigen", "crop_box": [45, 470, 41, 600], "protocol": "nyu"})
        'eigen crop [45:471, 41:601]'
    """
    box = result.get("crop_box")
    if result.get("protocol") == "make3d":
        return "Make3D C1 central rows"
    if box is None:
        return "no crop"
    if result.get("crop") == "center":
        return "center crop (the central 90 % of rows and columns)"
    return f"{result.get('crop')} crop [{box[0]}:{box[1] + 1}, {box[2]}:{box[3] + 1}]"


#: ``evaluate(crop=...)`` choices for NYU-protocol data (``center``: the central 90 %, for your own data)
NYU_CROP_CHOICES = ("densedepth", "eigen", "file", "center", "none")


def _crop_box(dataset: Any, protocol: str, crop: str) -> tuple[str, tuple[int, ...] | None]:
    """The crop name and inclusive ``[top, bottom, left, right]`` box at 480 x 640 (``None``: no crop)."""

    if crop not in NYU_CROP_CHOICES:
        raise ValueError(f"evaluate: crop must be one of {', '.join(NYU_CROP_CHOICES)}, got {crop!r}")
    if protocol != "nyu" or crop == "none":
        return "none", None
    if crop == "file":
        box, inner = None, dataset
        while box is None and inner is not None:  # through subsets (LabeledSubset.dataset)
            box, inner = getattr(inner, "eigen_crop", None), getattr(inner, "dataset", None)
        if box is None:
            raise DataFormatError(f"evaluate: crop 'file' needs a dataset that reads its crop from its file "
                                  f"(nyu_test.zip), but {type(dataset).__name__} has none")
        return "file", tuple(int(v) for v in box)
    if crop == "center":
        return crop, CENTER_CROP
    return crop, NYU_CROPS[crop]


def format_table_row(metrics: Mapping[str, Any], columns: Sequence[str] = PAPER_TABLE_ROW, *, digits: int = 3) -> str:
    """``"0.801 | 0.952 | ..."`` in the paper's column order (``MAKE3D_TABLE_ROW`` for Make3D)."""
    missing = [c for c in columns if metrics.get(c) is None]
    if missing:
        raise KeyError(f"metrics lack {missing} (have {sorted(k for k in metrics if k in METRIC_NAMES)})")
    return " | ".join(f"{float(metrics[c]):.{digits}f}" for c in columns)
