"""Your own RGB-D data: an rgb/ + depth/ folder (16-bit PNG at a scale, or .npy metres), read, split, detected and
used by grmc finetune / evaluate / predict / pretrain. Tiny 32 x 40 images in the real on-disk formats."""

import json

import cv2
import numpy as np
import pytest

from grmc_plugin.cli import main
from grmc_plugin.data import open_dataset
from grmc_plugin.data.depth_datasets import DEPTH_FORMATS, detect_depth_format
from grmc_plugin.data.rgbd_folder import RGBDFolder, read_depth_file
from grmc_plugin.errors import DataFormatError

H, W = 32, 40
FAST = ["--device", "cpu", "--num-workers", "0", "--no-progress"]


def _depth_m(i: int) -> np.ndarray:
    """A smooth 1-4 m ramp per item, with a hole of missing pixels in the corner."""
    ramp = 1.0 + 3.0 * np.linspace(0, 1, W)[None, :] * np.ones((H, 1)) * (0.5 + 0.1 * i)
    return np.clip(ramp, 0.5, 4.0)


def make_folder(root, n=4, scale=1000.0, rgb_ext=".png", depth_ext=".png", invalid=0):
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(0)
    truth = {}
    for i in range(n):
        stem = f"{i:04d}"
        cv2.imwrite(str(root / "rgb" / f"{stem}{rgb_ext}"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        metres = _depth_m(i)
        if depth_ext == ".png":
            stored = np.rint(metres * scale).astype(np.uint16)
            stored[:3, :3] = invalid
            cv2.imwrite(str(root / "depth" / f"{stem}.png"), stored)
            truth[stem] = stored.astype(np.float32) / np.float32(scale)
        else:
            metres = metres.astype(np.float32)
            metres[:3, :3] = invalid
            np.save(root / "depth" / f"{stem}.npy", metres)
            truth[stem] = metres
    return root, truth


def _one_line_error(excinfo, *needles):
    text = str(excinfo.value)
    assert "\n" not in text
    for needle in needles:
        assert needle in text, text


# ---------------------------------------------------------------------------- reading


@pytest.mark.parametrize("scale", [1000.0, 256.0, 5000.0])
def test_png_scales_give_metres(tmp_path, scale):
    root, truth = make_folder(tmp_path / "cam", scale=scale, rgb_ext=".jpg")
    ds = RGBDFolder(root, split="test", depth_scale=scale)
    assert len(ds) == 4 and ds.names == ["0000", "0001", "0002", "0003"]
    s = ds[1]
    assert s["rgb"].dtype == np.uint8 and s["rgb"].shape == (H, W, 3)
    assert s["depth"].dtype == np.float32 and s["depth"].shape == (H, W) and s["mask"].dtype == bool
    assert s["name"] == "0001"
    assert not s["mask"][:3, :3].any() and s["mask"].sum() == H * W - 9
    assert (s["depth"][:3, :3] == 0).all()
    np.testing.assert_allclose(s["depth"][s["mask"]], truth["0001"][s["mask"]], atol=1e-6)
    assert np.abs(s["depth"][s["mask"]] - _depth_m(1)[s["mask"]]).max() <= 0.5 / scale + 1e-6


def test_wrong_scale_is_off_by_the_ratio(tmp_path):
    root, _ = make_folder(tmp_path / "cam", scale=5000.0)
    tum = RGBDFolder(root, depth_scale=5000)[0]["depth"]
    mm = RGBDFolder(root)[0]["depth"]
    np.testing.assert_allclose(mm, tum * 5, rtol=1e-6)


def test_npy_metres_and_custom_invalid_value(tmp_path):
    root, truth = make_folder(tmp_path / "npy", depth_ext=".npy")
    s = RGBDFolder(root)[2]
    assert not s["mask"][:3, :3].any()
    np.testing.assert_allclose(s["depth"][s["mask"]], truth["0002"][s["mask"]])
    # a camera that writes 65535 where it measured nothing
    root, _ = make_folder(tmp_path / "sat", invalid=65535)
    s = RGBDFolder(root, invalid_value=65535)[0]
    assert not s["mask"][:3, :3].any() and s["mask"][3:, 3:].all() and (s["depth"][:3, :3] == 0).all()


def test_read_is_lazy(tmp_path, monkeypatch):
    root, _ = make_folder(tmp_path / "cam", n=5)
    calls = []
    import grmc_plugin.data.rgbd_folder as mod

    real = mod.read_depth_file
    monkeypatch.setattr(mod, "read_depth_file", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    ds = RGBDFolder(root)
    assert len(calls) <= 1  # only the one layout check
    ds[4]
    assert calls[-1].name == "0004.png"


def test_split_lists(tmp_path):
    root, _ = make_folder(tmp_path / "cam", n=5)
    assert len(RGBDFolder(root, split="train")) == len(RGBDFolder(root, split="test")) == 5
    assert "every item is in both splits" in RGBDFolder(root, split="test").describe()
    (root / "test.txt").write_text("0003\n\n# a comment\n0001.jpg\n")
    assert RGBDFolder(root, split="test").names == ["0003", "0001"]  # file order; an extension is tolerated
    assert RGBDFolder(root, split="train").names == ["0000", "0002", "0004"]  # the rest: a hold-out
    (root / "train.txt").write_text("0000\n0002\n")
    assert RGBDFolder(root, split="train").names == ["0000", "0002"]
    assert len(RGBDFolder(root, split="all")) == 5


# ---------------------------------------------------------------------------- errors


def test_unpaired_stems(tmp_path):
    root, _ = make_folder(tmp_path / "cam")
    (root / "depth" / "0002.png").unlink()
    cv2.imwrite(str(root / "depth" / "9999.png"), np.ones((H, W), np.uint16))
    with pytest.raises(DataFormatError) as e:
        RGBDFolder(root)
    _one_line_error(e, "do not pair up by stem", "0002.png", "9999.png")


def test_eight_bit_png(tmp_path):
    root, _ = make_folder(tmp_path / "cam")
    cv2.imwrite(str(root / "depth" / "0000.png"), np.full((H, W), 100, np.uint8))
    with pytest.raises(DataFormatError) as e:
        RGBDFolder(root)  # the first pair is read at construction
    _one_line_error(e, "0000.png", "8-bit depth PNG", "16-bit")


def test_all_invalid_depth(tmp_path):
    root, _ = make_folder(tmp_path / "cam")
    cv2.imwrite(str(root / "depth" / "0003.png"), np.zeros((H, W), np.uint16))
    ds = RGBDFolder(root)
    with pytest.raises(DataFormatError) as e:
        ds[3]
    _one_line_error(e, "0003.png", "no valid depth pixel")


def test_size_mismatch(tmp_path):
    root, _ = make_folder(tmp_path / "cam")
    cv2.imwrite(str(root / "depth" / "0001.png"), np.ones((H // 2, W // 2), np.uint16))
    with pytest.raises(DataFormatError) as e:
        RGBDFolder(root)[1]
    _one_line_error(e, "0001.png", "16x20", "0001.png is 32x40")


def test_empty_folders(tmp_path):
    (tmp_path / "cam" / "rgb").mkdir(parents=True)
    (tmp_path / "cam" / "depth").mkdir()
    with pytest.raises(DataFormatError) as e:
        RGBDFolder(tmp_path / "cam")
    _one_line_error(e, "rgb", "no files of type")
    cv2.imwrite(str(tmp_path / "cam" / "rgb" / "a.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(DataFormatError) as e:
        RGBDFolder(tmp_path / "cam")
    _one_line_error(e, "depth", "no files of type")


def test_split_list_stem_without_files(tmp_path):
    root, _ = make_folder(tmp_path / "cam")
    (root / "test.txt").write_text("0001\nmissing_7\n")
    with pytest.raises(DataFormatError) as e:
        RGBDFolder(root, split="test")
    _one_line_error(e, "test.txt:2", "missing_7")


def test_exr_and_bad_options(tmp_path):
    path = tmp_path / "d.exr"
    path.write_bytes(b"v/1\x01not really")
    with pytest.raises(DataFormatError) as e:
        read_depth_file(path)
    _one_line_error(e, "d.exr", ".npy")
    with pytest.raises(DataFormatError, match="depth_scale must be > 0"):
        read_depth_file(path, depth_scale=0)


# ---------------------------------------------------------------------------- detection and the CLI


def test_detected_through_open_dataset(tmp_path):
    root, _ = make_folder(tmp_path / "cam", scale=256.0)
    assert "rgbd_folder" in DEPTH_FORMATS and detect_depth_format(root) == "rgbd_folder"
    ds = open_dataset(root, "test", depth_scale=256)
    assert isinstance(ds, RGBDFolder) and ds.depth_scale == 256
    rgb_only = open_dataset(root, "train", labeled=False)  # pretraining: RGB only, depth/ never read as photos
    assert isinstance(rgb_only, RGBDFolder) and len(rgb_only) == 4 and sorted(rgb_only[0]) == ["name", "rgb"]


@pytest.mark.slow
def test_finetune_evaluate_predict_round_trip(tmp_path, capsys):
    root, _ = make_folder(tmp_path / "cam", n=4, scale=256.0)
    (root / "test.txt").write_text("0003\n")
    run = tmp_path / "ft"
    assert main(["finetune", "--encoder", "random", "--arch", "resnet18", "--head", "fcrn", "--data", str(root),
                 "--depth-scale", "256", "--max-steps", "2", "--batch-size", "2", "--run-dir", str(run), *FAST]) == 0
    assert "on 3 of 3 labeled samples" in capsys.readouterr().out
    ckpt = str(run / "checkpoints" / "last.ckpt")
    assert main(["evaluate", "--model", ckpt, "--data", str(root), "--depth-scale", "256", "--crop", "center",
                 "--max-depth", "5", "--device", "cpu", "--no-progress", "--out", str(tmp_path / "eval")]) == 0
    out = capsys.readouterr().out
    assert "center crop (the central 90 % of rows and columns); predictions clipped to [0.001, 5] m" in out
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["num_images"] == 1 and metrics["max_depth"] == 5.0 and metrics["crop"] == "center"
    assert metrics["per_image"][0]["name"] == "0003" and np.isfinite(metrics["rms"])

    assert main(["predict", "--model", ckpt, str(root / "rgb" / "0003.png"), "--depth-scale", "256", "--out",
                 str(tmp_path / "pred"), "--device", "cpu"]) == 0
    png = tmp_path / "pred" / "0003_depth.png"
    raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (H, W)
    metres, _ = read_depth_file(png, depth_scale=256)
    np.testing.assert_allclose(metres, raw / 256.0, atol=1e-6)
    # the same metres as the model predicts, to 1/256 m
    from grmc_plugin.depth import predict_depth
    from grmc_plugin.finetuning import load_depth_model

    model = load_depth_model(ckpt)
    pred = np.clip(predict_depth(model, RGBDFolder(root, split="test")[0]["rgb"]), model.hparams.min_depth,
                   model.hparams.max_depth)
    assert np.abs(metres - pred).max() <= 0.5 / 256 + 1e-5


def test_cli_errors_are_one_line(tmp_path, capsys):
    root, _ = make_folder(tmp_path / "cam")
    cv2.imwrite(str(root / "depth" / "0000.png"), np.full((H, W), 7, np.uint8))
    assert main(["finetune", "--data", str(root), "--max-steps", "1", "--run-dir", str(tmp_path / "r"), *FAST]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "0000.png" in err and "8-bit" in err
    assert main(["finetune", "--data", str(root), "--depth-scale", "0", "--run-dir", str(tmp_path / "r"), *FAST]) == 2
    assert "data.depth_scale must be a positive number" in capsys.readouterr().err


def test_pretrain_reads_only_the_rgb(tmp_path, capsys):
    root, _ = make_folder(tmp_path / "cam", n=4)
    cv2.imwrite(str(root / "depth" / "0000.png"), np.full((H, W), 7, np.uint8))  # depth is never decoded
    run = tmp_path / "pt"
    assert main(["pretrain", "--data", str(root), "--arch", "resnet18", "--input-size", "32", "32", "--batch-size",
                 "2", "--queue-size", "8", "--max-steps", "1", "--run-dir", str(run), *FAST]) == 0
    assert "exported encoder" in capsys.readouterr().out


def test_validation_folder_is_read_at_the_training_scale(tmp_path):
    """``data.val_data`` on an rgb/ + depth/ folder uses ``--depth-scale`` / ``--invalid-value`` too."""
    from grmc_plugin.config import FinetuneConfig
    from grmc_plugin.finetuning import _validation_loader

    root, truth = make_folder(tmp_path / "tum", scale=5000.0, invalid=7)
    # no train.txt / test.txt: every item is in both splits, so the test split is the whole folder too
    cfg = FinetuneConfig.from_dict({"data": {"path": str(root), "val_data": str(root), "val_split": "test",
                                             "depth_scale": 5000.0, "invalid_value": 7, "num_workers": 0},
                                    "trainer": {"val_every_n_steps": 1}})
    batch = next(iter(_validation_loader(cfg)))
    depth, mask = batch["depth"][0, 0].numpy(), batch["mask"][0, 0].numpy()
    assert not mask[:3, :3].any() and mask.sum() == H * W - 9
    np.testing.assert_allclose(depth[mask], truth["0000"][mask], atol=1e-5)
    # the other formats keep their own units: the options do not reach them
    from grmc_plugin.data.depth_datasets import open_validation_set

    assert len(open_validation_set("synthetic", num_images=2, size=(16, 16), depth_options={"depth_scale": 5000.0})) == 2


def test_probe_folder_is_read_at_its_depth_scale(tmp_path):
    """``probe.data`` on an rgb/ + depth/ folder takes ``probe.depth_scale`` / ``probe.invalid_value``."""
    from types import SimpleNamespace

    from grmc_plugin.config import ProbeConfig
    from grmc_plugin.errors import ConfigError
    from grmc_plugin.training import build_probe

    root, truth = make_folder(tmp_path / "tum", n=5, scale=5000.0, invalid=7)
    method = SimpleNamespace(input_size=(H, W), input_mean=(0.5, 0.5, 0.5), input_std=(0.5, 0.5, 0.5))
    cfg = ProbeConfig(data=str(root), num_train=4, num_val=1, depth_scale=5000.0, invalid_value=7)
    cfg.validate()
    probe = build_probe(cfg, method)
    depth = probe.train_depths[0, 0].numpy()
    valid = depth > 0
    assert not valid[:3, :3].any() and valid.sum() == H * W - 9
    np.testing.assert_allclose(depth[valid], truth["0000"][valid], atol=1e-5)
    with pytest.raises(ConfigError, match="probe.depth_scale must be a positive number"):
        ProbeConfig(depth_scale=0).validate()
