import numpy as np
import pytest
import torch

from grmc_plugin.errors import ConfigError
from grmc_plugin.losses import (
    berhu_loss,
    densedepth_loss,
    depth_to_inverse,
    gaussian_window,
    get_loss,
    inverse_to_depth,
    ssim,
)



def _random_depth(shape, seed, lo=0.5, hi=9.0):
    g = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(shape, generator=g, dtype=torch.float64)


def test_inverse_target_and_back():
    d = torch.tensor([0.01, 0.1, 1.0, 2.5, 10.0, 30.0])
    y = depth_to_inverse(d)
    # 1000 / clamp(cm, 10, 1000)
    assert torch.allclose(y, torch.tensor([100.0, 100.0, 10.0, 4.0, 1.0, 1.0]))
    inside = torch.tensor([0.1, 1.0, 2.5, 10.0])
    assert torch.allclose(inverse_to_depth(depth_to_inverse(inside)), inside)
    # non-positive head outputs must not produce inf/negative depth
    assert torch.isfinite(inverse_to_depth(torch.tensor([0.0, -3.0]))).all()
    assert (inverse_to_depth(torch.tensor([0.0, -3.0])) > 0).all()


def test_gaussian_window():
    w = gaussian_window(11, 1.5, dtype=torch.float64)
    assert w.shape == (1, 1, 11, 11)
    assert abs(float(w.sum()) - 1.0) < 1e-12
    c = np.exp(-((np.arange(11) - 5.0) ** 2) / (2 * 1.5**2))
    ref = np.outer(c, c) / np.outer(c, c).sum()
    np.testing.assert_allclose(w[0, 0].numpy(), ref, atol=1e-12)


def test_ssim_matches_skimage():
    skm = pytest.importorskip("skimage.metrics")
    a = 1.0 + 99.0 * torch.rand(1, 1, 40, 36, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    b = (a + 15.0 * torch.randn(a.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))).clamp(1, 100)
    ours = float(ssim(a, b, val_range=100.0))
    ref = skm.structural_similarity(
        a[0, 0].numpy(), b[0, 0].numpy(), data_range=100.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    assert abs(ours - ref) < 1e-6
    assert abs(float(ssim(a, a.clone())) - 1.0) < 1e-9


def test_berhu_matches_reference():
    pred = _random_depth((2, 1, 12, 10), 0)
    gt = _random_depth((2, 1, 12, 10), 1)
    mask = torch.rand(gt.shape, generator=torch.Generator().manual_seed(2)) > 0.3
    gt[0, 0, 0, :] = 0.0  # no measurement: excluded even where mask is True
    mask[0, 0, 0, :] = True
    loss = berhu_loss(pred, gt, mask)

    p, g, m = pred.numpy(), gt.numpy(), mask.numpy() & (gt.numpy() > 0)
    x = (p - g)[m]
    c = 0.2 * np.abs(x).max()
    ref = np.where(np.abs(x) <= c, np.abs(x), (x**2 + c**2) / (2 * c)).mean()
    assert abs(float(loss) - ref) < 1e-10


def test_berhu_perfect_prediction_is_zero_with_finite_grad():
    gt = _random_depth((1, 1, 8, 8), 3)
    pred = gt.clone().requires_grad_(True)
    loss = berhu_loss(pred, gt, torch.ones_like(gt, dtype=torch.bool))
    loss.backward()
    assert float(loss.detach()) == 0.0
    assert torch.isfinite(pred.grad).all()


@pytest.mark.parametrize("fn", [berhu_loss, densedepth_loss])
def test_no_valid_pixel_gives_zero_loss_with_grad(fn):
    pred = torch.rand(2, 1, 16, 16, requires_grad=True)
    gt = torch.full((2, 1, 16, 16), float("nan"))
    mask = torch.zeros_like(gt, dtype=torch.bool)
    loss = fn(pred, gt, mask)
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()


def _numpy_densedepth(pred_y: np.ndarray, depth_m: np.ndarray) -> float:
    skm = pytest.importorskip("skimage.metrics")
    y = 1000.0 / np.clip(depth_m * 100.0, 10.0, 1000.0)
    s = np.mean(
        [
            skm.structural_similarity(
                pred_y[i, 0], y[i, 0], data_range=100.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
            )
            for i in range(pred_y.shape[0])
        ]
    )
    l_ssim = np.clip((1 - s) / 2, 0, 1)
    d = pred_y - y
    edges = np.abs(np.diff(d, axis=-1)).mean() + np.abs(np.diff(d, axis=-2)).mean()
    return float(l_ssim + edges + 0.1 * np.abs(d).mean())


def test_densedepth_loss_matches_reference_full_mask():
    depth = _random_depth((2, 1, 24, 20), 4, lo=0.05, hi=12.0)  # includes values outside [0.1, 10]
    pred_y = 1.0 + 99.0 * torch.rand(depth.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    ours = float(densedepth_loss(pred_y, depth, torch.ones_like(depth, dtype=torch.bool)))
    assert abs(ours - _numpy_densedepth(pred_y.numpy(), depth.numpy())) < 1e-6
    # a perfect prediction of the inverse target scores exactly zero
    assert abs(float(densedepth_loss(depth_to_inverse(depth), depth, None))) < 1e-9


def test_densedepth_loss_ignores_invalid_pixels():
    depth = _random_depth((1, 1, 32, 32), 6)
    mask = torch.ones_like(depth, dtype=torch.bool)
    mask[..., 20:, 20:] = False
    pred = (1.0 + 20 * torch.rand(depth.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(7))).requires_grad_(True)
    base = densedepth_loss(pred, depth, mask)
    garbage = depth.clone()
    garbage[..., 20:, 20:] = float("nan")
    other = densedepth_loss(pred, garbage, mask)
    assert abs(float(base) - float(other)) < 1e-12
    other.backward()
    assert torch.isfinite(pred.grad).all()
    # pixels with no measurement get no gradient from any term
    assert float(pred.grad[..., 21:, 21:].abs().max()) == 0.0


def test_get_loss():
    assert get_loss("berhu") == (berhu_loss, "metric")
    assert get_loss("densedepth") == (densedepth_loss, "inverse")
    with pytest.raises(ConfigError, match="unknown depth loss"):
        get_loss("l2")


def test_shape_mismatch_is_clear():
    with pytest.raises(ValueError, match="resize the ground truth"):
        berhu_loss(torch.rand(1, 1, 8, 8), torch.rand(1, 1, 16, 16), None)
