"""What a user sees for bad input, at the command line: one line naming the file and the problem.

docs/errors.md lists these cases; this file is its proof.
"""

import pickle
import zipfile

import numpy as np
import pytest
import torch
import yaml
from PIL import Image

from depth_fixtures import make_nyu_data_zip, make_nyu_labeled_mat, make_nyu_splits_mat, make_nyu_test_zip
from grmc_plugin.cli import main

FAST = ["--device", "cpu", "--num-workers", "0", "--no-progress"]
PRETRAIN = ["pretrain", "--arch", "resnet18", "--input-size", "32", "32", "--batch-size", "4", "--queue-size", "16",
            "--max-steps", "1", *FAST]


def run_cli(argv, capsys):
    rc = main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def assert_clear(rc, err, *needles):
    assert rc == 2, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, f"{needle!r} not in {err!r}"


# ---------------------------------------------------------------- image folders
def _folder(tmp_path, n=8):
    root = tmp_path / "imgs"
    root.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        Image.fromarray(rng.integers(0, 255, (40, 40, 3), dtype=np.uint8)).save(root / f"ok_{i}.png")
    return root


@pytest.mark.slow
def test_unreadable_images_are_skipped_and_counted(tmp_path, capsys):
    root = _folder(tmp_path)
    (root / "empty.jpg").write_bytes(b"")
    (root / "notes.png").write_text("this is not an image")
    good = root / "ok_0.png"
    (root / "truncated.png").write_bytes(good.read_bytes()[:60])
    rc, out, _ = run_cli([*PRETRAIN, "--data", str(root), "--run-dir", str(tmp_path / "r")], capsys)
    assert rc == 0
    assert "skipped 3 unreadable image(s)" in out
    listed = (tmp_path / "r" / "skipped_images.tsv").read_text()
    assert "empty.jpg" in listed and "empty file (0 bytes)" in listed
    assert "notes.png" in listed and "not an image file" in listed
    assert "truncated.png" in listed and "truncated" in listed


def test_on_bad_image_error_names_the_file(tmp_path, capsys):
    root = _folder(tmp_path)
    (root / "broken.jpg").write_bytes(b"\xff\xd8\xff garbage")
    rc, _, err = run_cli([*PRETRAIN, "--data", str(root), "--on-bad-image", "error", "--run-dir", str(tmp_path / "r")], capsys)
    assert_clear(rc, err, "broken.jpg")


@pytest.mark.slow
def test_odd_but_valid_images_are_converted(tmp_path, capsys):
    root = tmp_path / "odd"
    root.mkdir()
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (40, 48, 3), dtype=np.uint8)
    Image.fromarray(rgb[:, :, 0]).save(root / "gray.png")
    Image.fromarray(np.dstack([rgb, np.full(rgb.shape[:2], 128, np.uint8)])).save(root / "rgba.png")
    Image.fromarray(rgb).convert("P").save(root / "palette.png")
    Image.fromarray((rgb[:, :, 0].astype(np.uint16) * 257)).save(root / "sixteen.png")
    Image.fromarray(rgb[:8, :8]).save(root / "tiny_8x8.png")  # smaller than the 32x32 crop
    Image.fromarray(np.full((40, 40, 3), 77, np.uint8)).save(root / "constant.png")  # no edges at all
    Image.fromarray(rgb).save(root / "upper.PNG")
    rc, out, err = run_cli([*PRETRAIN, "--batch-size", "7", "--queue-size", "14", "--data", str(root),
                            "--run-dir", str(tmp_path / "r")], capsys)
    assert rc == 0, err
    assert "skipped" not in out
    ckpt = torch.load(tmp_path / "r" / "checkpoints" / "last.ckpt", weights_only=True)
    assert torch.isfinite(ckpt["grmc_queue"]["bank"]).all()


def test_constant_image_gives_zero_key_not_nan():
    from grmc_plugin.transforms import GradientFieldPairTransform

    _, key = GradientFieldPairTransform(input_size=(32, 32))(np.full((40, 40, 3), 200, np.uint8))
    assert torch.equal(key, torch.zeros_like(key))


@pytest.mark.parametrize("make, needle", [
    (lambda p: p.mkdir(), "no images found"),
    (lambda p: None, "no such file or directory"),
])
def test_empty_or_missing_folder(tmp_path, capsys, make, needle):
    path = tmp_path / "nothing"
    make(path)
    rc, _, err = run_cli([*PRETRAIN, "--data", str(path), "--run-dir", str(tmp_path / "r")], capsys)
    assert_clear(rc, err, str(path), needle)


# ---------------------------------------------------------------- NYU / depth files
def test_truncated_zip(tmp_path, capsys):
    path, _ = make_nyu_data_zip(tmp_path / "nyu_data.zip")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    rc, _, err = run_cli(["finetune", "--data", str(path), "--run-dir", str(tmp_path / "r"), *FAST], capsys)
    assert_clear(rc, err, "nyu_data.zip")


def test_zip_with_the_wrong_layout(tmp_path, capsys):
    path = tmp_path / "nyu_data.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("images/0001.jpg", b"not relevant")
    rc, _, err = run_cli(["finetune", "--data", str(path), "--run-dir", str(tmp_path / "r"), *FAST], capsys)
    assert_clear(rc, err, "nyu_data.zip")


def test_zip_missing_its_csv(tmp_path, capsys):
    src, _ = make_nyu_data_zip(tmp_path / "src.zip")
    path = tmp_path / "nyu_data.zip"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(path, "w") as zout:
        for info in zin.infolist():
            if not info.filename.endswith("nyu2_train.csv"):
                zout.writestr(info, zin.read(info))
    rc, _, err = run_cli(["finetune", "--data", str(path), "--run-dir", str(tmp_path / "r"), *FAST], capsys)
    assert_clear(rc, err, "nyu_data.zip", "nyu2_train.csv")


def test_mat_without_depths(tmp_path, capsys):
    path, _ = make_nyu_labeled_mat(tmp_path / "nyu_depth_v2_labeled.mat", n=6)
    make_nyu_splits_mat(tmp_path / "splits.mat", [1, 2, 3, 4], [5, 6])
    import h5py

    with h5py.File(path, "a") as f:
        del f["depths"]
    rc, _, err = run_cli(["finetune", "--data", str(path), "--run-dir", str(tmp_path / "r"), *FAST], capsys)
    assert_clear(rc, err, "nyu_depth_v2_labeled.mat", "depths")


@pytest.mark.slow
def test_depth_in_millimetres_is_detected(tmp_path, capsys):
    path, _ = make_nyu_test_zip(tmp_path / "nyu_test.zip", n=2, depth_scale=1000.0)
    run = tmp_path / "ft"
    assert main(["finetune", "--arch", "resnet18", "--head", "fcrn", "--num-labels", "2", "--max-steps", "1",
                 "--run-dir", str(run), "--set", "data.synthetic_images=8", *FAST]) == 0
    capsys.readouterr()
    rc, _, err = run_cli(["evaluate", "--model", str(run / "checkpoints" / "last.ckpt"), "--data", str(path),
                          "--device", "cpu", "--no-progress"], capsys)
    assert_clear(rc, err, "nyu_test.zip", "millimetre")


def test_nan_inf_and_zero_depth_are_masked_not_scored():
    from grmc_plugin.metrics import compute_depth_metrics

    gt = np.full((8, 8), 2.0, np.float32)
    gt[0, :3] = [np.nan, np.inf, 0.0]
    pred = np.full((8, 8), 2.0, np.float32)
    m = compute_depth_metrics(pred, gt)
    assert m["rel"] == 0.0 and m["d1"] == 1.0 and all(np.isfinite(v) for v in m.values())


# ---------------------------------------------------------------- checkpoints and encoders
@pytest.mark.slow
def test_resume_with_a_checkpoint_for_another_architecture(tmp_path, capsys):
    root = _folder(tmp_path)
    run = tmp_path / "r"
    assert main([*PRETRAIN, "--data", str(root), "--run-dir", str(run)]) == 0
    capsys.readouterr()
    rc, _, err = run_cli([*PRETRAIN, "--arch", "resnet34", "--data", str(root), "--run-dir", str(run), "--resume"], capsys)
    assert_clear(rc, err, "last.ckpt", "'resnet18'", "'resnet34'")


def test_encoder_for_another_architecture(tmp_path, capsys):
    import timm

    from grmc_plugin.export import export_encoder

    enc = export_encoder(timm.create_model("resnet18", num_classes=0), tmp_path / "enc.safetensors", arch="resnet18")
    rc, _, err = run_cli(["finetune", "--encoder", str(enc), "--arch", "resnet50", "--run-dir", str(tmp_path / "r"),
                          *FAST], capsys)
    assert_clear(rc, err, "enc.safetensors", "resnet18", "resnet50")


class _Evil:
    """Unpickling this runs code: it creates a marker file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("where", ["export", "resume", "evaluate", "predict", "imagenet", "encoder"])
def test_malicious_pickle_is_never_executed(tmp_path, capsys, where):
    marker = tmp_path / "PWNED"
    evil = tmp_path / ("evil.pth" if where in ("imagenet", "encoder") else "last.ckpt")
    with open(evil, "wb") as fh:
        pickle.dump({"state_dict": _Evil(str(marker)), "global_step": 1}, fh)
    torch_file = tmp_path / "evil_torch.ckpt"
    torch.save({"payload": _Evil(str(marker))}, torch_file)  # the torch zip format, same payload
    image = tmp_path / "x.png"
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(image)
    for target in (evil, torch_file):
        argv = {
            "export": ["export", "--checkpoint", str(target), "--out", str(tmp_path / "o.safetensors")],
            "resume": [*PRETRAIN, "--run-dir", str(tmp_path / "r"), "--resume", str(target)],
            "evaluate": ["evaluate", "--model", str(target), "--device", "cpu", "--no-progress"],
            "predict": ["predict", "--model", str(target), str(image), "--out", str(tmp_path / "p"), "--device", "cpu"],
            "imagenet": ["finetune", "--encoder", f"imagenet:{target}", "--arch", "resnet18", "--run-dir",
                         str(tmp_path / "r"), *FAST],
            "encoder": ["finetune", "--encoder", str(target), "--run-dir", str(tmp_path / "r"), *FAST],
        }[where]
        rc, _, err = run_cli(argv, capsys)
        assert rc == 2 and "Traceback" not in err, err
        assert target.name in err
        assert not marker.exists(), f"{where}: unpickling ran code"


# ---------------------------------------------------------------- configs and arguments
def test_unknown_config_key_lists_the_valid_ones(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"method": "grmc", "model": {"arch": "resnet18", "queue_sise": 4096}}))
    rc, _, err = run_cli(["pretrain", "--config", str(cfg), "--print-config"], capsys)
    assert_clear(rc, err, str(cfg), "queue_sise", "valid keys:", "queue_size")


def test_config_that_is_not_yaml(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model: [unclosed")
    rc, _, err = run_cli(["pretrain", "--config", str(cfg)], capsys)
    assert_clear(rc, err, str(cfg), "not valid YAML")


@pytest.mark.parametrize("argv, needle", [
    (["pretrain", "--batch-size", "-4"], "batch_size must be a positive integer"),
    (["pretrain", "--batch-size", "4", "--queue-size", "10"], "queue_size (10) must be a multiple of batch_size (4)"),
    (["finetune", "--label-fraction", "1.5"], "label_fraction must be in (0, 1]"),
    (["finetune", "--label-fraction", "-0.1"], "label_fraction must be in (0, 1]"),
    (["pretrain", "--max-steps", "0"], "max_steps must be a positive integer or -1"),
    (["pretrain", "--precision", "8-bit"], "precision must be one of"),
])
def test_impossible_arguments(tmp_path, capsys, argv, needle):
    rc, _, err = run_cli([*argv, "--run-dir", str(tmp_path / "r"), "--device", "cpu", "--print-config"]
                         if argv[0] == "finetune" else [*argv, "--run-dir", str(tmp_path / "r"), "--device", "cpu"], capsys)
    assert_clear(rc, err, needle)


@pytest.mark.slow
def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, capsys):
    from grmc_plugin import GradMoCo, register_method

    @register_method("test_nan_after_two_steps")
    class NanAfterTwo(GradMoCo):
        def training_step(self, batch, batch_idx):
            loss = super().training_step(batch, batch_idx)
            return loss * float("nan") if self.global_step >= 2 else loss

    root = _folder(tmp_path)
    run = tmp_path / "r"
    rc, _, err = run_cli([*PRETRAIN, "--method", "test_nan_after_two_steps", "--max-steps", "5", "--data", str(root),
                          "--run-dir", str(run), "--set", "trainer.checkpoint_every_n_steps=1"], capsys)
    assert_clear(rc, err, "non-finite loss", "at step 2", str(run / "checkpoints" / "last.ckpt"))
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["state_dict"].values() if v.is_floating_point())
