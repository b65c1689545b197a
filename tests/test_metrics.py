import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from grmc_plugin.errors import ConfigError, DataFormatError
from grmc_plugin.metrics import (
    METRIC_NAMES,
    PAPER_TABLE_ROW,
    compute_depth_metrics,
    eigen_crop_bounds,
    eigen_crop_mask,
    evaluate,
    format_table_row,
    make3d_crop_rows,
    upsample_to,
)



# ---------------------------------------------------------------- reference implementation
def ref_image(p, g, m, lo, hi):
    """Plain per-pixel-list implementation of the spec's formulas."""
    keep = m & (g > lo) & (g < hi)
    g = g[keep].astype(np.float64)
    p = np.clip(p[keep].astype(np.float64), lo, hi)
    thr = np.maximum(g / p, p / g)
    return {
        "d1": np.mean(thr < 1.25),
        "d2": np.mean(thr < 1.25**2),
        "d3": np.mean(thr < 1.25**3),
        "rel": np.mean(np.abs(g - p) / g),
        "sq_rel": np.mean((g - p) ** 2 / g),
        "rms": np.sqrt(np.mean((g - p) ** 2)),
        "rms_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
        "log10": np.mean(np.abs(np.log10(g) - np.log10(p))),
    }


def ref_metrics(pred, gt, mask, mode, lo=1e-3, hi=10.0):
    if mode == "pooled":
        return ref_image(pred.reshape(-1), gt.reshape(-1), mask.reshape(-1), lo, hi)
    per = [ref_image(pred[i], gt[i], mask[i], lo, hi) for i in range(len(gt))]
    return {k: np.mean([m[k] for m in per]) for k in per[0]}


def make_maps(seed=0, b=3, h=20, w=24):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.3, 9.5, size=(b, h, w))
    gt[rng.random(gt.shape) < 0.1] = 0.0  # holes
    gt[rng.random(gt.shape) < 0.05] = 12.0  # beyond max_depth
    pred = gt * rng.uniform(0.6, 1.5, size=gt.shape) + rng.normal(0, 0.2, size=gt.shape)
    pred[0, 0, :5] = -1.0  # below the clip range
    pred[1, 1, :5] = 30.0  # above it
    mask = rng.random(gt.shape) > 0.15
    return pred, gt, mask


@pytest.mark.parametrize("mode", ["per_image", "pooled"])
def test_metrics_agree_with_reference(mode):
    pred, gt, mask = make_maps()
    ours = compute_depth_metrics(pred, gt, mask, mode=mode)
    ref = ref_metrics(pred, gt, mask, mode)
    assert set(ours) == set(METRIC_NAMES)
    for k in METRIC_NAMES:
        assert abs(ours[k] - ref[k]) < 1e-6, k
    # torch input, (B, 1, H, W) layout: same numbers
    t = compute_depth_metrics(
        torch.from_numpy(pred).float()[:, None], torch.from_numpy(gt).float()[:, None], torch.from_numpy(mask)[:, None], mode=mode
    )
    for k in METRIC_NAMES:
        assert abs(t[k] - ref[k]) < 1e-5, k


def test_modes_differ_when_images_differ_in_size_of_valid_area():
    pred, gt, mask = make_maps(1)
    mask[0] = False
    mask[0, :2, :2] = True  # image 0: four pixels
    a = compute_depth_metrics(pred, gt, mask, mode="per_image")
    b = compute_depth_metrics(pred, gt, mask, mode="pooled")
    assert abs(a["rel"] - b["rel"]) > 1e-4


def test_metric_edge_cases():
    gt = np.full((4, 4), 2.0)
    m = compute_depth_metrics(gt * 1.3, gt)
    assert m["d1"] == 0.0 and m["d2"] == 1.0
    assert math.isclose(m["rel"], 0.3) and math.isclose(m["rms"], 0.6)
    with pytest.raises(ValueError, match="no valid"):
        compute_depth_metrics(gt, np.zeros((4, 4)))
    with pytest.raises(ValueError, match="upsample"):
        compute_depth_metrics(np.ones((2, 2)), gt)
    with pytest.raises(ConfigError):
        compute_depth_metrics(gt, gt, mode="mean")
    with pytest.warns(UserWarning, match="no valid ground-truth"):
        out = compute_depth_metrics(np.stack([gt, gt * 1.3]), np.stack([np.zeros((4, 4)), gt]))
    assert math.isclose(out["rel"], 0.3, rel_tol=1e-9)


def test_eigen_crop():
    m = eigen_crop_mask(480, 640)
    rows, cols = np.where(m)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (20, 459, 24, 615)
    assert m.sum() == 440 * 592
    assert eigen_crop_bounds(240, 320) == (10, 230, 12, 308)
    assert eigen_crop_bounds(48, 64) == (2, 46, 2, 62)


def test_make3d_rows():
    assert make3d_crop_rows(2272, kind="image") == (710, 1562)
    assert make3d_crop_rows(55, kind="gt") == (17, 38)
    assert make3d_crop_rows(71, kind="image") == (22, 49)


def test_upsample_to_and_table_row():
    x = torch.arange(4.0).view(1, 1, 2, 2)
    up = upsample_to(x, (4, 4))
    assert up.shape == (1, 1, 4, 4)
    assert torch.allclose(up, F.interpolate(x, size=(4, 4), mode="bilinear", align_corners=False))
    row = format_table_row({"d1": 0.8012, "d2": 0.952, "d3": 0.98649, "rel": 0.147, "rms": 0.532, "log10": 0.0624})
    assert row == "0.801 | 0.952 | 0.986 | 0.147 | 0.532 | 0.062"
    with pytest.raises(KeyError, match="log10"):
        format_table_row({k: 0.1 for k in PAPER_TABLE_ROW if k != "log10"})


# ---------------------------------------------------------------- evaluate
class ListDataset:
    def __init__(self, samples):
        self.samples = samples

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


class ConstantModel(nn.Module):
    """Predicts a fixed depth at half resolution and records what it was shown."""

    def __init__(self, value):
        super().__init__()
        self.value = value
        self.seen = []

    def predict(self, image01, flip_tta=True):
        self.seen.append(image01.clone())
        b, _, h, w = image01.shape
        return torch.full((b, 1, h // 2, w // 2), float(self.value))


def sample(rgb, depth, mask=None, name="s"):
    mask = depth > 0 if mask is None else mask
    return {"rgb": rgb, "depth": depth.astype(np.float32), "mask": mask, "name": name}


def test_evaluate_nyu_applies_eigen_crop_and_gt_range():
    h, w = 48, 64
    depth = np.full((h, w), 2.0, np.float32)
    top, bottom, left, right = eigen_crop_bounds(h, w)
    border = ~eigen_crop_mask(h, w)
    depth[border] = 5.0  # wrong only outside the crop
    depth[top, left : left + 4] = 11.0  # beyond 10 m: never scored
    rgb = np.zeros((h, w, 3), np.uint8)
    ds = ListDataset([sample(rgb, depth, name="a"), sample(rgb, depth, name="b")])
    res = evaluate(ConstantModel(2.0), ds, protocol="nyu")
    assert res["d1"] == 1.0 and res["rel"] == 0.0 and res["num_images"] == 2
    assert [p["name"] for p in res["per_image"]] == ["a", "b"]
    assert res["per_image"][0]["num_pixels"] == (bottom - top) * (right - left) - 4
    nocrop = evaluate(ConstantModel(2.0), ds, protocol="nyu", eigen_crop=False, batch_size=2)
    frac = border.sum() / (h * w - 4)
    assert abs(nocrop["rel"] - frac * 3.0 / 5.0) < 1e-6


def test_evaluate_make3d_protocol():
    ih, iw, gh, gw = 71, 53, 55, 9
    rgb = np.random.default_rng(0).integers(0, 255, size=(ih, iw, 3), dtype=np.uint8)
    depth = np.full((gh, gw), 1.0, np.float32)  # rows outside the crop: 1 m, must not count
    g0, g1 = 17, 38
    rng = np.random.default_rng(1)
    inner = rng.uniform(2.0, 60.0, size=(g1 - g0, gw)).astype(np.float32)
    inner[0, :3] = 80.0  # beyond 70 m
    inner[1, :2] = 0.0  # no return
    depth[g0:g1] = inner
    model = ConstantModel(5.0)
    res = evaluate(model, ListDataset([sample(rgb, depth)]), protocol="make3d", input_size=None, flip_tta=False)
    # the network saw exactly the central rows of the image
    r0, r1 = make3d_crop_rows(ih, kind="image")
    assert (r0, r1) == (22, 49)
    expected_img = torch.from_numpy(rgb[r0:r1]).permute(2, 0, 1).float()[None] / 255.0
    assert torch.equal(model.seen[0], expected_img)
    keep = (inner > 0) & (inner < 70)
    g = inner[keep].astype(np.float64)
    assert res["per_image"][0]["num_pixels"] == keep.sum()
    assert abs(res["rel"] - np.mean(np.abs(g - 5.0) / g)) < 1e-6
    assert abs(res["rms"] - np.sqrt(np.mean((g - 5.0) ** 2))) < 1e-6
    assert abs(res["log10"] - np.mean(np.abs(np.log10(g) - np.log10(5.0)))) < 1e-6
    # default: the 2:1 crop is resized to 320 x 640 before the network
    model2 = ConstantModel(5.0)
    evaluate(model2, ListDataset([sample(rgb, depth)]), protocol="make3d")
    assert model2.seen[0].shape[-2:] == (320, 640)


def test_evaluate_errors():
    rgb = np.zeros((8, 8, 3), np.uint8)
    empty = ListDataset([sample(rgb, np.zeros((8, 8), np.float32))])
    with pytest.raises(DataFormatError, match="valid ground-truth pixel"):
        evaluate(ConstantModel(1.0), empty)
    with pytest.raises(DataFormatError, match="depth"):
        evaluate(ConstantModel(1.0), ListDataset([{"rgb": rgb, "name": "x"}]))
    with pytest.raises(ConfigError):
        evaluate(ConstantModel(1.0), empty, protocol="kitti")


def test_evaluate_flip_tta_with_real_net():
    from grmc_plugin.depth import DepthNet, build_encoder

    torch.manual_seed(0)
    net = DepthNet(build_encoder("random", "resnet18", features_only=True)[0], head="fcrn").eval()
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 255, size=(32, 48, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 9.0, size=(32, 48)).astype(np.float32)
    ds = ListDataset([sample(rgb, depth)])
    x = torch.from_numpy(rgb).permute(2, 0, 1).float()[None] / 255.0
    with torch.no_grad():
        plain = net(x)
        tta = 0.5 * (plain + torch.flip(net(torch.flip(x, dims=[-1])), dims=[-1]))
    assert not torch.allclose(plain, tta)  # the network is not symmetric
    for flip, p in ((True, tta), (False, plain)):
        ref = compute_depth_metrics(upsample_to(p, (32, 48)), depth, eigen_crop_mask(32, 48))
        res = evaluate(net, ds, flip_tta=flip)
        for k in METRIC_NAMES:
            assert abs(res[k] - ref[k]) < 1e-6, (flip, k)


def test_nyu_crop_choices_and_prediction_clip():
    # densedepth [20:460, 24:616] (the default), eigen [45:471, 41:601], file (the dataset's own), none;
    # and the prediction clip: [min_depth, max] by default, the authors' 0.1 m on request.
    from grmc_plugin.data.crops import NYU_CROPS, eigen_crop_bounds
    from grmc_plugin.errors import DataFormatError

    assert eigen_crop_bounds(480, 640, NYU_CROPS["eigen"]) == (45, 471, 41, 601)
    assert eigen_crop_bounds(480, 640) == (20, 460, 24, 616)
    gt = np.full((480, 640), 2.0, np.float32)
    sample = {"rgb": np.zeros((480, 640, 3), np.uint8), "depth": gt, "mask": np.ones_like(gt, bool)}

    class Data(list):
        eigen_crop = (100, 199, 100, 299)  # what a file would store: rows [100:200], cols [100:300]

    class Constant(nn.Module):
        def __init__(self, value):
            super().__init__()
            self.value = value

        def predict(self, x, flip_tta=True):
            return torch.full((x.shape[0], 1, 240, 320), self.value)

    counts = {}
    for crop in ("densedepth", "eigen", "file", "none"):
        result = evaluate(Constant(2.0), Data([sample]), crop=crop)
        counts[crop] = result["per_image"][0]["num_pixels"]
        assert result["crop"] == crop and result["d1"] == 1.0
    assert counts == {"densedepth": 440 * 592, "eigen": 426 * 560, "file": 100 * 200, "none": 480 * 640}
    with pytest.raises(DataFormatError, match="crop 'file'"):
        evaluate(Constant(1.0), [sample], crop="file")
    # A prediction of 0.05 m: clipped to 0.001 it is off by 40x, to 0.1 m by 20x.
    near = Constant(0.05)
    default, authors = evaluate(near, [sample]), evaluate(near, [sample], clip_min=0.1)
    assert default["clip"] == [1e-3, 10.0] and authors["clip"] == [0.1, 10.0]
    assert default["rel"] == pytest.approx((2.0 - 0.05) / 2.0) and authors["rel"] == pytest.approx((2.0 - 0.1) / 2.0)
