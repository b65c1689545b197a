"""Depth losses: DenseDepth's SSIM + gradient + L1 on inverse depth, and FCRN's berHu.

Every loss takes ``(pred, target_depth_m, mask)`` with shapes ``(B, 1, H, W)``:
``target_depth_m`` is metric depth in metres and ``mask`` (bool) marks the
pixels that carry a measurement. What ``pred`` means depends on the loss
(``densedepth_loss``: DenseDepth's inverse target ``y``; ``berhu_loss``:
metres); ``LOSS_DOMAINS`` says which, so a depth model can hand each loss the
quantity it expects; ``register_loss`` adds one by name. A batch without a
single valid pixel gives a zero loss that is still attached to the graph (so
``backward()`` works and nothing is NaN).

Example::

    >>> import torch
    >>> from grmc_plugin.losses import berhu_loss, densedepth_loss, depth_to_inverse
    >>> gt = torch.full((2, 1, 32, 32), 2.0)
    >>> mask = torch.ones_like(gt, dtype=torch.bool)
    >>> float(berhu_loss(gt.clone(), gt, mask))
    0.0
    >>> round(float(densedepth_loss(depth_to_inverse(gt), gt, mask)), 6)
    0.0
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F

from grmc_plugin.registry import Registry

__all__ = [
    "DENSEDEPTH_MAX_DEPTH_CM",
    "DENSEDEPTH_MIN_DEPTH_CM",
    "depth_to_inverse",
    "inverse_to_depth",
    "gaussian_window",
    "ssim",
    "densedepth_loss",
    "berhu_loss",
    "LOSSES",
    "LOSS_DOMAINS",
    "register_loss",
    "get_loss",
    "list_losses",
]

# DenseDepth's target: y = max_depth_cm / depth_cm, depth clamped to [10, 1000] cm,
# so y lies in [1, 100] (hence SSIM's val_range of 100).
DENSEDEPTH_MAX_DEPTH_CM = 1000.0
DENSEDEPTH_MIN_DEPTH_CM = 10.0
DENSEDEPTH_VAL_RANGE = 100.0
# Smallest y accepted when inverting: 1/10 of the smallest trainable y, so an
# untrained head that outputs <= 0 maps to a large (later clipped) depth, not inf.
_MIN_INVERSE = 0.1


def depth_to_inverse(depth_m: torch.Tensor) -> torch.Tensor:
    """Metres -> DenseDepth's target ``y = 1000 / clamp(depth_cm, 10, 1000)``."""
    depth_cm = (depth_m * 100.0).clamp(DENSEDEPTH_MIN_DEPTH_CM, DENSEDEPTH_MAX_DEPTH_CM)
    return DENSEDEPTH_MAX_DEPTH_CM / depth_cm


def inverse_to_depth(y: torch.Tensor) -> torch.Tensor:
    """DenseDepth output ``y`` -> metres (``depth_cm = 1000 / y``).

    This is the single place where the inverse target is turned back into depth;
    ``DepthNet`` and the losses both use it.
    """
    return DENSEDEPTH_MAX_DEPTH_CM / y.clamp(min=_MIN_INVERSE) / 100.0


def _zero_with_grad(pred: torch.Tensor) -> torch.Tensor:
    # Multiplying keeps the graph (and the device/dtype); nan_to_num guards the
    # case where an unmasked pixel of pred itself is inf.
    return torch.nan_to_num(pred, nan=0.0, posinf=0.0, neginf=0.0).sum() * 0.0


def _check(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if pred.shape != target.shape:
        raise ValueError(
            f"prediction shape {tuple(pred.shape)} != target shape {tuple(target.shape)}; "
            "resize the ground truth to the output resolution first"
        )
    if pred.ndim != 4:
        raise ValueError(f"expected (B, C, H, W) tensors, got shape {tuple(pred.shape)}")
    if mask is None:
        return torch.ones_like(target, dtype=torch.bool)
    if mask.shape != target.shape:
        raise ValueError(f"mask shape {tuple(mask.shape)} != target shape {tuple(target.shape)}")
    return mask.to(torch.bool)


def gaussian_window(size: int = 11, sigma: float = 1.5, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Normalised ``size x size`` Gaussian kernel as a ``(1, 1, size, size)`` tensor."""
    coords = torch.arange(size, dtype=torch.float64, device=device) - (size - 1) / 2.0
    g = torch.exp(-(coords**2) / (2.0 * sigma**2))
    g = g / g.sum()
    return torch.outer(g, g).to(dtype)[None, None]


def ssim(
    img1: torch.Tensor,
    img2: torch.Tensor,
    *,
    val_range: float = DENSEDEPTH_VAL_RANGE,
    window_size: int = 11,
    sigma: float = 1.5,
    mask: torch.Tensor | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """Structural similarity with a Gaussian window (no padding: only full windows count).

    ``val_range`` is the dynamic range ``L`` in the stabilisers
    ``C1 = (0.01 L)^2`` and ``C2 = (0.03 L)^2``. With ``mask`` only windows
    whose pixels are all valid are averaged: a window that straddles a hole
    would compare the prediction with whatever fills the hole. ``reduction``
    ``"none"`` returns the SSIM map, ``"mean"`` its (masked) mean; a mean over
    no window is 0 with a gradient. Images smaller than the window are compared
    with a window shrunk to the image.
    """
    if img1.shape != img2.shape or img1.ndim != 4:
        raise ValueError(f"ssim needs two (B, C, H, W) tensors of one shape, got {tuple(img1.shape)} and {tuple(img2.shape)}")
    channels = img1.shape[1]
    size = min(window_size, img1.shape[-2], img1.shape[-1])
    window = gaussian_window(size, sigma, dtype=img1.dtype, device=img1.device).expand(channels, 1, size, size)

    def filt(x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, window, groups=channels)

    mu1, mu2 = filt(img1), filt(img2)
    mu1_sq, mu2_sq, mu12 = mu1 * mu1, mu2 * mu2, mu1 * mu2
    var1 = filt(img1 * img1) - mu1_sq
    var2 = filt(img2 * img2) - mu2_sq
    cov = filt(img1 * img2) - mu12
    c1 = (0.01 * val_range) ** 2
    c2 = (0.03 * val_range) ** 2
    ssim_map = ((2 * mu12 + c1) * (2 * cov + c2)) / ((mu1_sq + mu2_sq + c1) * (var1 + var2 + c2))
    if reduction == "none":
        return ssim_map
    if reduction != "mean":
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    if mask is None:
        return ssim_map.mean()
    box = torch.ones(channels, 1, size, size, dtype=img1.dtype, device=img1.device)
    invalid = F.conv2d((~mask.to(torch.bool)).to(img1.dtype), box, groups=channels)
    full = invalid < 0.5
    if not bool(full.any()):
        return _zero_with_grad(ssim_map)
    return ssim_map[full].mean()


def _masked_mean(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    if not bool(valid.any()):
        return _zero_with_grad(x)
    return x[valid].mean()


def densedepth_loss(
    pred_y: torch.Tensor,
    target_depth_m: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    w_ssim: float = 1.0,
    w_grad: float = 1.0,
    w_l1: float = 0.1,
) -> torch.Tensor:
    """DenseDepth's loss on the inverse target ``y = 1000 / depth_cm``.

    ``w_ssim * clamp((1 - SSIM) / 2, 0, 1) + w_grad * (mean|dy| + mean|dx|) + w_l1 * mean|pred - y|``,
    where ``dx``/``dy`` are the forward differences of ``pred - y`` (i.e. the
    difference of the two images' gradients), taken only between two valid
    pixels; SSIM uses an 11x11 Gaussian window (sigma 1.5) and ``val_range=100``.
    """
    mask = _check(pred_y, target_depth_m, mask)
    valid = mask & (target_depth_m > 0)
    if not bool(valid.any()):
        return _zero_with_grad(pred_y)
    y = depth_to_inverse(target_depth_m)
    # Holes get the prediction's value (no gradient flows through the target) so
    # that nothing downstream sees their arbitrary fill.
    y = torch.where(valid, y, pred_y.detach())

    diff = pred_y - y
    l_depth = _masked_mean(diff.abs(), valid)

    dx = diff[..., :, 1:] - diff[..., :, :-1]
    dy = diff[..., 1:, :] - diff[..., :-1, :]
    valid_dx = valid[..., :, 1:] & valid[..., :, :-1]
    valid_dy = valid[..., 1:, :] & valid[..., :-1, :]
    l_edges = _masked_mean(dx.abs(), valid_dx) + _masked_mean(dy.abs(), valid_dy)

    l_ssim = ((1.0 - ssim(pred_y, y, val_range=DENSEDEPTH_VAL_RANGE, mask=valid)) * 0.5).clamp(0.0, 1.0)
    return w_ssim * l_ssim + w_grad * l_edges + w_l1 * l_depth


def berhu_loss(
    pred_m: torch.Tensor,
    target_m: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    threshold: float = 0.2,
) -> torch.Tensor:
    """Reverse Huber (berHu) on metric depth over valid pixels (mask and depth > 0).

    ``|x|`` for ``|x| <= c`` and ``(x^2 + c^2) / (2c)`` beyond, with
    ``c = threshold * max|x|`` over the batch's valid pixels (treated as a
    constant, as in Laina et al.).
    """
    mask = _check(pred_m, target_m, mask)
    valid = mask & (target_m > 0)
    if not bool(valid.any()):
        return _zero_with_grad(pred_m)
    x = (pred_m - target_m)[valid]
    absx = x.abs()
    # Floor on c only matters for a (near-)perfect batch; it keeps the unused
    # quadratic branch finite so torch.where's gradient is not NaN.
    c = (threshold * absx.max().detach()).clamp(min=1e-6)
    quad = (x * x + c * c) / (2.0 * c)
    return torch.where(absx <= c, absx, quad).mean()


LossFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
LOSS_DOMAIN_KINDS = ("metric", "inverse")

#: Depth losses by name; ``register_loss`` adds one (built-ins: ``densedepth``, ``densedepth_no_grad``,
#: ``berhu``), as does a module named by an entry point in the ``grmc_plugin.losses`` group.
LOSSES: Registry[LossFn] = Registry("depth loss", entry_point_group="grmc_plugin.losses")
# What each loss expects as ``pred``: "inverse" (DenseDepth's y) or "metric" (metres).
LOSS_DOMAINS: dict[str, str] = {}


def register_loss(name: str, *, domain: str = "metric") -> Callable[[LossFn], LossFn]:
    """Decorator registering a depth loss ``fn(pred, target_depth_m, mask)`` under ``name``.

    ``domain`` says what ``pred`` is: ``"metric"`` (metres) or ``"inverse"``
    (DenseDepth's ``y``); ``DepthModel`` converts its head's output to it.

        >>> @register_loss("l1_doc")
        ... def l1_doc(pred, target, mask):
        ...     return (pred - target).abs()[mask].mean()
        >>> get_loss("l1_doc") == (l1_doc, "metric")
        True
    """
    if domain not in LOSS_DOMAIN_KINDS:
        raise ValueError(f"depth loss {name!r}: domain must be one of {LOSS_DOMAIN_KINDS}, got {domain!r}")

    def decorator(fn: LossFn) -> LossFn:
        LOSSES.register(name, fn)  # raises before the domain is recorded if the name is taken
        LOSS_DOMAINS[name] = domain
        return fn

    return decorator


def densedepth_no_grad_loss(pred_y: torch.Tensor, target_depth_m: torch.Tensor,
                            mask: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`densedepth_loss` without its gradient term (SSIM + 0.1 L1), as the GRMC authors' training script."""
    return densedepth_loss(pred_y, target_depth_m, mask, w_grad=0.0)


register_loss("densedepth", domain="inverse")(densedepth_loss)
register_loss("densedepth_no_grad", domain="inverse")(densedepth_no_grad_loss)
register_loss("berhu", domain="metric")(berhu_loss)


def list_losses(pattern: str = "*") -> list[str]:
    """Registered depth loss names matching a shell pattern.

        >>> list_losses("densedepth*")
        ['densedepth', 'densedepth_no_grad']
    """
    return LOSSES.list(pattern)


def get_loss(name: str) -> tuple[LossFn, str]:
    """``(loss_fn, domain)`` for a registered loss name (a one-line ``ConfigError`` otherwise)."""
    return LOSSES.get(name), LOSS_DOMAINS[name]
