"""End to end: grmc finetune on a tiny nyu_data.zip, grmc evaluate on a tiny nyu_test.zip, grmc predict."""

import json
import warnings

import cv2
import numpy as np
import pytest
import torch

from depth_fixtures import make_make3d_dir, make_nyu_data_zip, make_nyu_test_zip
from grmc_plugin.cli import main
from grmc_plugin.export import export_encoder

FAST = ["--device", "cpu", "--num-workers", "0", "--no-progress"]


@pytest.fixture()
def nyu(tmp_path):
    data_zip, written = make_nyu_data_zip(tmp_path / "nyu_data.zip", n_train=8, n_test=4, size=(64, 64))
    test_zip, _ = make_nyu_test_zip(tmp_path / "nyu_test.zip", n=3, size=(64, 64))
    return data_zip, test_zip, written


@pytest.mark.slow
def test_finetune_then_evaluate_end_to_end(nyu, tmp_path, capsys):
    data_zip, test_zip, _ = nyu
    import timm

    encoder = export_encoder(timm.create_model("resnet18", num_classes=0), tmp_path / "enc.safetensors",
                             arch="resnet18", metadata={"method": "grmc"})
    run = tmp_path / "ft"
    rc = main(["finetune", "--encoder", str(encoder), "--head", "densedepth", "--data", str(data_zip),
               "--label-fraction", "0.5", "--max-steps", "3", "--batch-size", "2", "--run-dir", str(run), *FAST])
    assert rc == 0
    out = capsys.readouterr().out
    assert "on 4 of 8 labeled samples" in out
    subset = (run / "labeled_subset.txt").read_text().split()
    assert len(subset) == 4 and all(name.startswith("data/nyu2_train/") for name in subset)
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 3 and ckpt["hyper_parameters"]["arch"] == "resnet18"

    rc = main(["evaluate", "--model", str(run / "checkpoints" / "last.ckpt"), "--data", str(test_zip),
               "--device", "cpu", "--no-progress", "--out", str(tmp_path / "eval")])
    assert rc == 0
    lines = capsys.readouterr().out.splitlines()
    assert [c.strip() for c in lines[0].split("|")] == ["d1", "d2", "d3", "rel", "rms", "log10"]
    values = [float(v) for v in lines[1].split("|")]
    assert len(values) == 6 and all(np.isfinite(values))
    assert lines[2] == "scored: densedepth crop [20:460, 24:616]; predictions clipped to [0.001, 10] m"
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["num_images"] == 3 and metrics["protocol"] == "nyu"
    for key in ("d1", "d2", "d3", "rel", "sq_rel", "rms", "rms_log", "log10"):
        assert np.isfinite(metrics[key])
    assert metrics["d1"] == pytest.approx(values[0], abs=1e-3)
    csv_header = (tmp_path / "eval" / "metrics.csv").read_text().splitlines()[0]
    assert "sq_rel" in csv_header and "rms_log" in csv_header
    assert len((tmp_path / "eval" / "per_image.csv").read_text().splitlines()) == 4
    # nyu_test.zip stores its own crop (eigen_test_crop.npy): --crop file scores inside it
    assert main(["evaluate", "--model", str(run / "checkpoints" / "last.ckpt"), "--data", str(test_zip), "--device",
                 "cpu", "--no-progress", "--out", str(tmp_path / "eval_file"), "--crop", "file", "--clip-min", "0.1"]) == 0
    metrics = json.loads((tmp_path / "eval_file" / "metrics.json").read_text())
    assert metrics["crop"] == "file" and metrics["clip"] == [0.1, 10.0] and metrics["crop_box"] is not None

    # Resume continues with the recorded labeled subset.
    rc = main(["finetune", "--encoder", str(encoder), "--head", "densedepth", "--data", str(data_zip),
               "--label-fraction", "0.5", "--max-steps", "4", "--batch-size", "2", "--run-dir", str(run), "--resume", *FAST])
    assert rc == 0 and torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 4
    assert (run / "labeled_subset.txt").read_text().split() == subset


@pytest.mark.slow
def test_fcrn_random_init_and_predict(nyu, tmp_path, capsys, monkeypatch):
    data_zip, _, written = nyu
    run = tmp_path / "fcrn"
    rc = main(["finetune", "--encoder", "random", "--arch", "resnet18", "--head", "fcrn", "--data", str(data_zip),
               "--num-labels", "2", "--max-steps", "2", "--run-dir", str(run), *FAST])
    assert rc == 0
    image = tmp_path / "photo.png"
    cv2.imwrite(str(image), cv2.cvtColor(written["train"][0]["rgb"], cv2.COLOR_RGB2BGR))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # e.g. torch's "NumPy array is not writable"
        rc = main(["predict", "--model", str(run / "checkpoints" / "last.ckpt"), str(image), "--out",
                   str(tmp_path / "pred"), "--device", "cpu"])
    assert rc == 0
    depth_mm = cv2.imread(str(tmp_path / "pred" / "photo_depth.png"), cv2.IMREAD_UNCHANGED)
    color = cv2.imread(str(tmp_path / "pred" / "photo_depth_color.png"), cv2.IMREAD_UNCHANGED)
    assert depth_mm.dtype == np.uint16 and depth_mm.shape == (64, 64)
    assert color.shape == (64, 64, 3) and color.dtype == np.uint8

    # A prediction outside the model's range (10 m here) is clipped to it, and the output says so.
    import grmc_plugin.inference

    real = grmc_plugin.inference.predict_depth  # the name grmc predict calls
    monkeypatch.setattr(grmc_plugin.inference, "predict_depth",
                        lambda *a, **k: real(*a, **k) * 0 + np.linspace(0, 100, 64))
    capsys.readouterr()
    assert main(["predict", "--model", str(run / "checkpoints" / "last.ckpt"), str(image), "--out",
                 str(tmp_path / "far"), "--device", "cpu"]) == 0
    assert "90.6 % of pixels clipped to the model's 0.001-10 m" in capsys.readouterr().out  # 58 of 64 columns
    assert cv2.imread(str(tmp_path / "far" / "photo_depth.png"), cv2.IMREAD_UNCHANGED).max() == 10000


@pytest.mark.slow
def test_evaluate_make3d_and_synthetic_defaults(tmp_path, capsys):
    run = tmp_path / "syn"
    assert main(["finetune", "--arch", "resnet18", "--head", "fcrn", "--num-labels", "4", "--max-steps", "1",
                 "--run-dir", str(run), "--set", "data.synthetic_images=20", *FAST]) == 0
    ckpt = str(run / "checkpoints" / "last.ckpt")
    root, _ = make_make3d_dir(tmp_path / "make3d", n_test=2, n_train=1)
    assert main(["evaluate", "--model", ckpt, "--data", str(root), "--device", "cpu", "--no-progress"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [c.strip() for c in lines[-4].split("|")] == ["rel", "rms", "log10"]
    assert lines[-2] == "scored: Make3D C1 central rows; predictions clipped to [0.001, 70] m"
    assert main(["evaluate", "--model", ckpt, "--device", "cpu", "--no-progress", "--limit", "3"]) == 0
    assert "3 of 3 images scored" in capsys.readouterr().out


def test_finetune_validation_curve_and_frozen_encoder(nyu, tmp_path, capsys):
    import csv

    data_zip, test_zip, _ = nyu
    run = tmp_path / "frozen"
    assert main(["finetune", "--data", str(data_zip), "--arch", "resnet18", "--num-labels", "4", "--max-steps", "4",
                 "--batch-size", "2", "--run-dir", str(run), "--set", "model.freeze_encoder=true",
                 "--set", f"data.val_data={data_zip}", "--set", "data.val_images=2",
                 "--set", "trainer.val_every_n_steps=2", *FAST]) == 0
    rows = list(csv.DictReader(open(next(run.glob("logs/*/metrics.csv")))))
    val_steps = [int(r["step"]) for r in rows if r.get("val/d1")]
    assert len(val_steps) == 2 and all(0 <= float(r["val/d1"]) <= 1 for r in rows if r.get("val/d1"))
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["hyper_parameters"]["freeze_encoder"] is True
    # the test file has only a test split: the default (train) is refused in one line naming the file
    assert main(["finetune", "--data", str(data_zip), "--arch", "resnet18", "--num-labels", "4", "--max-steps", "1",
                 "--run-dir", str(tmp_path / "on_test"), "--set", f"data.val_data={test_zip}",
                 "--set", "trainer.val_every_n_steps=1", *FAST]) == 2
    err = capsys.readouterr().err
    assert str(test_zip) in err and "split must be 'test'" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["finetune", "--label-fraction", "10"], "data.label_fraction must be in (0, 1], got 10.0 (10.0 % is 0.1)"),
        (["finetune", "--label-fraction", "0"], "data.label_fraction must be in (0, 1]"),
        (["finetune", "--num-labels", "0"], "data.num_labels must be a positive integer"),
        (["finetune", "--head", "unet9000"], "unet9000"),
        (["finetune", "--set", "model.bogus=1"], "unknown key(s) ['bogus'] in 'model'"),
        (["finetune", "--encoder", "/no/such/encoder.safetensors", "--max-steps", "1"], "/no/such/encoder.safetensors"),
        (["finetune", "--data", "/no/such/nyu_data.zip", "--max-steps", "1"], "/no/such/nyu_data.zip"),
        (["evaluate", "--model", "/no/such.ckpt"], "--model /no/such.ckpt: no such checkpoint file"),
        (["finetune", "--set", "trainer.val_every_n_steps=5", "--max-steps", "1"], "needs data.val_data"),
        (["finetune", "--set", "data.val_data=synthetic", "--max-steps", "1"], "trainer.val_every_n_steps is not"),
        (["finetune", "--set", "data.val_split=dev"], "data.val_split must be"),
    ],
)
def test_bad_depth_arguments(argv, message, capsys, tmp_path):
    rc = main([*argv, *(["--run-dir", str(tmp_path / "r")] if argv[0] == "finetune" else [])])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err
