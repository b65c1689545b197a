"""Figures and index page of the demo report (grmc_plugin.report)."""

from __future__ import annotations

import csv
import sys

import numpy as np
import pytest
import timm
import torch
from PIL import Image
from torch import nn

from grmc_plugin.data.synthetic import render_scene
from grmc_plugin.errors import DataFormatError
from grmc_plugin.report import (
    INVALID_COLOR,
    first_layer_kernels,
    first_rgb_conv,
    kernel_mosaic,
    plot_first_layer_kernels,
    plot_gradient_field,
    plot_label_efficiency,
    plot_predictions,
    plot_training_curves,
    read_lightning_metrics,
    write_report_index,
)

pytest.importorskip("matplotlib")

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_pixels(path, min_size=(300, 150), max_size=(4000, 3000)) -> np.ndarray:
    """Assert ``path`` is a complete PNG of a plausible size; return its RGB pixels."""
    with open(path, "rb") as fh:
        assert fh.read(8) == PNG_SIGNATURE
    with Image.open(path) as im:
        im.verify()  # detects truncated files
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
        rgb = np.asarray(im.convert("RGB"))
    assert min_size[0] <= w <= max_size[0] and min_size[1] <= h <= max_size[1], (w, h)
    assert rgb.std() > 10, "figure looks blank"
    assert not list(path.parent.glob(".*.tmp")), "atomic_write left a temporary file behind"
    return rgb


def count_color(rgb: np.ndarray, color, tol=3) -> int:
    target = np.round(np.asarray(color) * 255).astype(int)
    return int((np.abs(rgb.astype(int) - target).max(axis=-1) <= tol).sum())


@pytest.fixture(scope="module")
def scenes():
    return [render_scene(seed, size=(48, 64), sensor_dropout=True) for seed in (1, 2)]


@pytest.fixture(scope="module")
def encoders():
    torch.manual_seed(0)
    return {
        "resnet18": timm.create_model("resnet18", pretrained=False, num_classes=0),
        "efficientnet_b0": timm.create_model("efficientnet_b0", pretrained=False, num_classes=0),
    }


# ---------------------------------------------------------------------------- Fig. 3


def test_gradient_field_figure(tmp_path, scenes):
    out = plot_gradient_field(scenes[0]["rgb"], tmp_path / "fig3.png", low=40, high=120)
    assert out == tmp_path / "fig3.png"
    rgb = png_pixels(out)
    h, w = rgb.shape[:2]
    assert w > 3 * h  # four panels side by side
    # the thresholds matter: a stricter Canny keeps fewer edge pixels, so the figure changes
    strict = png_pixels(plot_gradient_field(Image.fromarray(scenes[0]["rgb"]), tmp_path / "strict.png"))
    assert strict.shape == rgb.shape and (strict != rgb).any()


def test_gradient_field_figure_rejects_bad_input(tmp_path, scenes):
    with pytest.raises(ValueError, match=r"\.png"):
        plot_gradient_field(scenes[0]["rgb"], tmp_path / "fig3.jpg")
    with pytest.raises(ValueError, match="expected"):
        plot_gradient_field(np.zeros((8, 8, 5), np.uint8), tmp_path / "fig3.png")
    with pytest.raises(ValueError, match="low threshold"):
        plot_gradient_field(scenes[0]["rgb"], tmp_path / "fig3.png", low=200, high=50)
    assert not (tmp_path / "fig3.png").exists()


# ---------------------------------------------------------------------------- Fig. 5


def test_first_rgb_conv_finds_the_stem_of_two_timm_families(encoders):
    name, conv = first_rgb_conv(encoders["resnet18"])
    assert name == "conv1" and tuple(conv.weight.shape) == (64, 3, 7, 7)
    name, conv = first_rgb_conv(encoders["efficientnet_b0"])
    assert name == "conv_stem" and tuple(conv.weight.shape) == (32, 3, 3, 3)
    kernels = first_layer_kernels(encoders["resnet18"])
    assert torch.equal(kernels, encoders["resnet18"].conv1.weight.detach())
    # a features_only wrapper (what the depth network uses) still exposes the same stem
    feat = timm.create_model("resnet18", pretrained=False, features_only=True, out_indices=(1,))
    assert tuple(first_layer_kernels(feat).shape) == (64, 3, 7, 7)


def test_first_rgb_conv_raises_without_rgb_conv():
    gray = nn.Sequential(nn.Conv2d(1, 8, 3), nn.ReLU(), nn.Conv2d(8, 3, 3), nn.Conv2d(3, 4, 3, groups=1))
    assert first_rgb_conv(gray)[0] == "3"  # the first conv *taking* 3 channels, wherever it is
    with pytest.raises(ValueError, match="no nn.Conv2d with 3 input channels"):
        first_rgb_conv(nn.Sequential(nn.Conv2d(1, 8, 3), nn.Conv2d(3, 3, 3, groups=3), nn.Linear(4, 4)))


def test_kernel_mosaic_normalises_each_kernel():
    weight = torch.zeros(5, 3, 3, 3)
    weight[0] = torch.linspace(-2.0, 5.0, 27).reshape(3, 3, 3)
    weight[1] = 1e-3 * torch.arange(27.0).reshape(3, 3, 3)  # tiny kernels still span [0, 1]
    # weight[2..4] are constant (zero): mid grey, not NaN
    mosaic, shown = kernel_mosaic(weight, max_kernels=4)
    assert shown == 4
    assert np.isfinite(mosaic).all() and mosaic.min() >= 0.0 and mosaic.max() <= 1.0
    scale = round(28 / 3)
    tile0 = mosaic[: 3 * scale, : 3 * scale]
    gap = max(2, 3 * scale // 9)
    tile1 = mosaic[: 3 * scale, 3 * scale + gap : 6 * scale + gap]
    for tile in (tile0, tile1):
        assert tile.min() == pytest.approx(0.0) and tile.max() == pytest.approx(1.0)
    tile2 = mosaic[3 * scale + gap : 6 * scale + gap, : 3 * scale]
    assert np.allclose(tile2, 0.5)
    # R, G, B come from input channels 0, 1, 2: channel 2 holds the largest weights of kernel 0
    assert tile0[..., 2].mean() > tile0[..., 1].mean() > tile0[..., 0].mean()


def test_kernel_figure(tmp_path, encoders):
    encoders = {"after pretraining": encoders["resnet18"], "efficientnet stem": encoders["efficientnet_b0"]}
    rgb = png_pixels(plot_first_layer_kernels(encoders, tmp_path / "fig5.png", max_kernels=36))
    assert rgb.shape[1] > rgb.shape[0]  # two grids side by side
    single = png_pixels(plot_first_layer_kernels({"one": encoders["after pretraining"]}, tmp_path / "one.png"))
    assert single.shape[1] < rgb.shape[1]


def test_kernel_figure_names_the_encoder_without_rgb_conv(tmp_path, encoders):
    bad = {"ok": encoders["resnet18"], "gray model": nn.Sequential(nn.Conv2d(1, 4, 3))}
    with pytest.raises(ValueError, match="gray model"):
        plot_first_layer_kernels(bad, tmp_path / "fig5.png")
    with pytest.raises(ValueError, match="non-empty"):
        plot_first_layer_kernels({}, tmp_path / "fig5.png")
    with pytest.raises(ValueError, match="max_kernels"):
        plot_first_layer_kernels({"ok": encoders["resnet18"]}, tmp_path / "fig5.png", max_kernels=0)
    assert not (tmp_path / "fig5.png").exists()


# ---------------------------------------------------------------------------- Fig. 4


def _predictions(scenes, rng):
    """Predictions at half resolution (as the heads make them) and one at full resolution."""
    import cv2

    # a network predicts everywhere, also where the sensor dropped pixels
    full = [np.where(s["mask"], s["depth"], np.median(s["depth"][s["mask"]])).astype(np.float32) for s in scenes]
    half = [cv2.resize(d, (32, 24), interpolation=cv2.INTER_AREA) for d in full]
    return {
        "random": [d * (1 + 0.2 * rng.standard_normal(d.shape)).astype(np.float32) for d in half],
        "moco": half,
        "grmc": [d * 1.05 for d in full],
    }


@pytest.mark.slow
def test_predictions_figure_handles_resolutions_and_invalid_pixels(tmp_path, scenes):
    rng = np.random.default_rng(0)
    rgbs = [np.kron(scenes[0]["rgb"], np.ones((2, 2, 1), np.uint8)), scenes[1]["rgb"]]  # 96x128 and 48x64
    gts = []
    for s in scenes:
        gt = np.where(s["mask"], s["depth"], 0.0).astype(np.float32)
        gt[:6, :10] = np.nan  # a hole of NaNs next to the sensor's zeros
        gts.append(gt)
    assert any((g == 0).any() for g in gts)
    preds = _predictions(scenes, rng)
    out = plot_predictions(rgbs, gts, preds, tmp_path / "fig4.png", max_depth=10.0, names=["a", "b"])
    with_holes = count_color(png_pixels(out), INVALID_COLOR)
    # the same figure with every ground-truth pixel valid: the neutral colour only remains
    # where the photographs happen to have it, so the difference is the invalid pixels
    clean = plot_predictions(rgbs, preds["grmc"], preds, tmp_path / "clean.png")
    without = count_color(png_pixels(clean), INVALID_COLOR)
    invalid = sum(int((~np.isfinite(g) | (g <= 0)).sum()) for g in gts)
    assert invalid >= 120
    assert with_holes - without > 5 * invalid  # each ground-truth pixel covers ~25 figure pixels


def test_predictions_figure_validates(tmp_path, scenes):
    rgbs = [s["rgb"] for s in scenes]
    gts = [s["depth"] for s in scenes]
    with pytest.raises(ValueError, match="'grmc' has 1 predictions for 2 images"):
        plot_predictions(rgbs, gts, {"grmc": gts[:1]}, tmp_path / "f.png")
    with pytest.raises(ValueError, match="2 images but 1"):
        plot_predictions(rgbs, gts[:1], {}, tmp_path / "f.png")
    with pytest.raises(ValueError, match=r"rgbs\[0\].*\[0, 1\]"):
        plot_predictions([s["rgb"] * 2.0 for s in scenes], gts, {}, tmp_path / "f.png")
    with pytest.raises(ValueError, match=r"preds\['x'\]\[1\]"):
        plot_predictions(rgbs, gts, {"x": [gts[0], np.zeros((2, 3, 4))]}, tmp_path / "f.png")
    # no valid ground truth at all: colours fall back to the predictions' range instead of failing
    png_pixels(plot_predictions(rgbs, [np.zeros_like(g) for g in gts], {"grmc": gts}, tmp_path / "f.png"))


# ---------------------------------------------------------------------------- label efficiency


def test_label_efficiency_single_and_several_seeds_and_paper(tmp_path):
    several = {
        "random": {0.01: [0.31, 0.33, 0.30], 0.1: [0.50, 0.52], 1.0: [0.70, 0.71, 0.69]},
        "grmc": {"0.01": [0.42], "0.1": [0.63], "1.0": [0.78]},  # JSON-style string keys, one seed
    }
    a = png_pixels(plot_label_efficiency(several, tmp_path / "le.png"))
    paper = {"grmc": {0.01: 0.5, 0.1: 0.7, 1.0: 0.85}, "moco": {0.1: 0.6}}
    b = png_pixels(plot_label_efficiency(several, tmp_path / "le_paper.png", paper=paper))
    assert a.shape == b.shape and (a != b).any()
    # a single point of a single seed, and one fraction with several seeds (error bar, not a band)
    single = {"grmc": {0.1: [0.6]}, "moco": {0.05: [0.4, 0.5, 0.45]}}
    png_pixels(plot_label_efficiency(single, tmp_path / "one.png", metric="rel"))


@pytest.mark.parametrize(
    "results, match",
    [
        ({"grmc": {10: [0.5]}}, r"\(0, 1\]"),
        ({"grmc": {"ten": [0.5]}}, "not a number"),
        ({"grmc": {0.1: []}}, "no value"),
        ({"grmc": {0.1: [0.5, float("nan")]}}, "non-finite"),
        ({"grmc": {}}, "no results"),
        ({}, "non-empty"),
    ],
)
def test_label_efficiency_rejects_bad_results(tmp_path, results, match):
    with pytest.raises(ValueError, match=match):
        plot_label_efficiency(results, tmp_path / "le.png")


# ---------------------------------------------------------------------------- training curves


def _write_metrics(path, rows, columns):
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow(row)
    return path


def _lightning_like(path, with_similarity=True, steps=60):
    """Rows as CSVLogger writes them: train rows and separate val rows with empty cells."""
    cols = ["epoch", "step", "train/loss", "train/lr", "val/loss"]
    if with_similarity:
        cols[3:3] = ["train/pos_sim", "train/neg_sim"]
    rows = []
    for step in range(steps - 1, -1, -1):  # out of order on purpose
        row = {"epoch": step // 20, "step": step, "train/loss": 5.0 * np.exp(-step / 20) + 1, "train/lr": 0.03}
        if with_similarity:
            row.update({"train/pos_sim": 0.9 - 0.5 * np.exp(-step / 10), "train/neg_sim": 0.05})
        rows.append(row)
        if step % 20 == 0:
            rows.append({"epoch": step // 20, "step": step, "val/loss": 1.5})
    return _write_metrics(path, rows, cols)


def test_read_lightning_metrics_skips_empty_cells(tmp_path):
    data = read_lightning_metrics(_lightning_like(tmp_path / "metrics.csv"))
    steps, loss = data["train/loss"]
    assert len(steps) == 60 and np.all(np.diff(steps) >= 0)
    assert loss[0] == pytest.approx(6.0)
    assert data["val/loss"][0].tolist() == [0.0, 20.0, 40.0]
    assert "epoch" not in data and "step" not in data


def test_training_curves_figure_tolerates_missing_columns(tmp_path):
    paths = {
        "moco": _lightning_like(tmp_path / "moco.csv"),
        "grmc": _lightning_like(tmp_path / "grmc.csv", steps=8),  # short: no smoothing
        "random": _lightning_like(tmp_path / "random.csv", with_similarity=False),
    }
    rgb = png_pixels(plot_training_curves(paths, tmp_path / "curves.png", keys=("train/loss", "train/lr")))
    assert rgb.shape[1] > 2 * rgb.shape[0]  # three panels
    # a key nobody logged is dropped with a warning; without similarity columns that panel goes silently
    with pytest.warns(UserWarning, match="train/momentum"):
        only_loss = plot_training_curves({"random": paths["random"]}, tmp_path / "c2.png",
                                         keys=("train/loss", "train/momentum"))
    one_panel = png_pixels(only_loss)
    assert one_panel.shape[1] < rgb.shape[1] / 2


def test_training_curves_figure_errors(tmp_path):
    only_val = _write_metrics(tmp_path / "v.csv", [{"step": 1, "val/loss": 2.0}], ["step", "val/loss"])
    with pytest.raises(ValueError, match="none of the files.*val/loss"):
        plot_training_curves({"x": only_val}, tmp_path / "c.png")
    no_step = _write_metrics(tmp_path / "s.csv", [{"train/loss": 2.0}], ["train/loss"])
    with pytest.raises(DataFormatError, match="no 'step' column"):
        plot_training_curves({"x": no_step}, tmp_path / "c.png")
    with pytest.raises(DataFormatError, match="not found"):
        plot_training_curves({"x": tmp_path / "missing.csv"}, tmp_path / "c.png")


# ---------------------------------------------------------------------------- index page


def test_report_index_references_every_figure(tmp_path, scenes):
    report = tmp_path / "report"
    fig3 = plot_gradient_field(scenes[0]["rgb"], report / "figures" / "fig 3.png")
    le = plot_label_efficiency({"grmc": {0.1: [0.6], 1.0: [0.8]}}, report / "le.png")
    table = "\n".join([
        "## NYU (synthetic)", "", "| method | d1 | rel |", "|:--|--:|--:|",
        "| random | 0.512 | 0.301 |", "| grmc | 0.634 | 0.222 |",
    ])
    figures = {"Gradient field [Fig. 3]": fig3, "Label efficiency": le}
    md_path = write_report_index(report, title="GRMC demo", tables_markdown=table, figures=figures,
                                 notes="Synthetic data: *not* comparable with NYU <numbers>.")
    assert md_path == report / "index.md"
    md = md_path.read_text()
    page = (report / "index.html").read_text()
    assert md.startswith("# GRMC demo")
    assert "| grmc | 0.634 | 0.222 |" in md
    assert "](figures/fig%203.png)" in md and "](le.png)" in md
    assert md.index("fig%203.png") < md.index("le.png")  # figures in the given order
    assert md.index("| grmc |") < md.index("fig%203.png")  # tables before figures
    assert r"![Gradient field \[Fig. 3\]]" in md
    for src in ("figures/fig%203.png", "le.png"):
        assert f'<img src="{src}"' in page
    assert "<table>" in page and '<td style="text-align:right">0.634</td>' in page
    assert "<h2>NYU (synthetic)</h2>" in page
    assert "&lt;numbers&gt;" in page and "<em>not</em>" in page  # escaped, not injected
    assert "<script" not in page and "http" not in page  # self-contained


def test_report_index_rejects_missing_figure(tmp_path):
    with pytest.raises(FileNotFoundError, match="'gone'"):
        write_report_index(tmp_path, title="t", tables_markdown="", figures={"gone": tmp_path / "gone.png"})
    assert not (tmp_path / "index.md").exists()


def test_missing_matplotlib_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ImportError, match=r"grmc-plugin\[viz\]"):
        plot_label_efficiency({"grmc": {0.1: [0.6]}}, tmp_path / "le.png")
    depth = np.ones((8, 8), np.float32)
    with pytest.raises(ImportError, match=r"grmc-plugin\[viz\]"):
        plot_predictions([np.zeros((8, 8, 3), np.uint8)], [depth], {"grmc": [depth]}, tmp_path / "p.png")
    assert not list(tmp_path.iterdir())
