import json
from importlib import metadata
import shutil
import subprocess
import warnings
import sys

import pytest
import timm
import torch
import yaml

from grmc_plugin import GradMoCo
from grmc_plugin.cli import main
from grmc_plugin.export import read_export_metadata

FAST = ["--input-size", "64", "64", "--batch-size", "4", "--queue-size", "16", "--num-workers", "0", "--no-progress"]


@pytest.mark.slow
def test_pretrain_on_a_folder_writes_checkpoint_and_timm_loadable_encoder(image_folder, tmp_path, capsys):
    run = tmp_path / "run"
    rc = main(["pretrain", "--data", str(image_folder), "--arch", "resnet18", "--max-steps", "2", "--device", "cpu",
               "--run-dir", str(run), *FAST])
    assert rc == 0
    assert (run / "checkpoints" / "last.ckpt").is_file()
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 2
    encoder = run / "encoder.safetensors"
    model = timm.create_model("resnet18", pretrained=True, pretrained_cfg_overlay=dict(file=str(encoder), num_classes=0))
    trained = {k[len("backbone."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("backbone.")}
    assert all(torch.equal(model.state_dict()[k], v) for k, v in trained.items())
    timm.create_model(f"local-dir:{run / 'encoder'}", pretrained=True)
    meta = read_export_metadata(encoder)
    assert meta["method"] == "grmc" and meta["global_step"] == 2 and "16 images" in meta["dataset"]
    resolved = yaml.safe_load((run / "config.yaml").read_text())
    assert resolved["model"]["arch"] == "resnet18" and resolved["trainer"]["max_steps"] == 2
    env = json.loads((run / "environment.json").read_text())
    # the one environment record: the results files' numerics_environment, plus version, seed and argv
    from grmc_plugin.runtime import numerics_environment

    assert {k: v for k, v in env.items() if k not in ("grmc_plugin", "cuda", "seed", "argv")} == numerics_environment()
    assert env["cuda"] == (torch.version.cuda if torch.cuda.is_available() else None)
    assert env["packages"]["torch"] == metadata.version("torch") and env["seed"] == 0 and env["grmc_plugin"]
    assert env["cpu_kernels"] == torch.backends.cpu.get_cpu_capability() and env["cpu"]
    out = capsys.readouterr().out
    assert "exported encoder" in out

    # --resume continues from last.ckpt with the saved step count.
    rc = main(["pretrain", "--data", str(image_folder), "--arch", "resnet18", "--max-steps", "3", "--device", "cpu",
               "--run-dir", str(run), "--resume", *FAST])
    assert rc == 0
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 3
    assert len(list((run / "logs").iterdir())) == 2  # the first run's logs are kept
    # ...and so are its config and environment, next to the resumed run's.
    assert yaml.safe_load((run / "config.resume-1.yaml").read_text())["trainer"]["max_steps"] == 2
    assert yaml.safe_load((run / "config.yaml").read_text())["trainer"]["max_steps"] == 3
    assert json.loads((run / "environment.resume-1.json").read_text())["seed"] == 0

    # grmc export turns any checkpoint into an encoder.
    out_file = tmp_path / "again.safetensors"
    assert main(["export", "--checkpoint", str(run / "checkpoints" / "last.ckpt"), "--out", str(out_file)]) == 0
    assert read_export_metadata(out_file)["global_step"] == 3


def test_yaml_config_and_overrides(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"method": "grmc", "model": {"arch": "resnet18", "lr": 0.1}, "trainer": {"seed": 3}}))
    assert main(["pretrain", "--config", str(cfg), "--lr", "0.2", "--set", "model.temperature=0.2", "--print-config"]) == 0
    resolved = yaml.safe_load(capsys.readouterr().out)
    assert (resolved["model"]["arch"], resolved["model"]["lr"], resolved["model"]["temperature"]) == ("resnet18", 0.2, 0.2)
    assert resolved["trainer"]["seed"] == 3
    # The method's own defaults are written out too, so the printed config describes the run fully...
    from grmc_plugin.methods.base import method_arguments

    assert set(resolved["model"]) == set(method_arguments(GradMoCo))
    assert resolved["model"]["queue_size"] == 16384 and resolved["model"]["input_size"] == [480, 640]
    # ...and it round-trips: fed back as --config it resolves to the same thing.
    again = tmp_path / "again.yaml"
    again.write_text(yaml.safe_dump(resolved))
    assert main(["pretrain", "--config", str(again), "--print-config"]) == 0
    assert yaml.safe_load(capsys.readouterr().out) == resolved


def test_bundled_configs_by_name(capsys):
    from grmc_plugin.config import bundled_configs

    assert bundled_configs() == ["densedepth_nyu_paper", "grmc_densenet161_nyu", "grmc_resnet50_nyu", "grmc_resnet50_nyu_paper"]
    assert main(["pretrain", "--config", "grmc_densenet161_nyu", "--print-config"]) == 0
    resolved = yaml.safe_load(capsys.readouterr().out)
    assert resolved["model"]["arch"] == "densenet161" and resolved["model"]["batch_size"] == 64
    assert main(["pretrain", "--config", "grmc_nope", "--print-config"]) == 2
    err = capsys.readouterr().err
    assert "grmc_nope" in err and "grmc_resnet50_nyu" in err and len(err.strip().splitlines()) == 1


def test_bundled_configs_are_package_data():
    # pyproject's package-data must name the folder the configs live in, or a wheel ships without them.
    import fnmatch
    import tomllib
    from pathlib import Path

    import grmc_plugin

    root = Path(grmc_plugin.__file__).parent
    patterns = tomllib.loads((root.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["grmc_plugin"]
    files = [p.relative_to(root).as_posix() for p in (root / "configs").glob("*.yaml")]
    assert files and all(any(fnmatch.fnmatch(f, pat) for pat in patterns) for f in files)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--arch", "resnet_nope"], "not a timm model"),
        (["--set", "model.bogus=1"], "unknown key(s) ['bogus'] in 'model'"),
        (["--set", "trainer.epochs=3"], "valid keys: run_dir"),
        (["--batch-size", "-2", "--max-steps", "1"], "batch_size must be a positive integer"),
        (["--devices", "0"], "trainer.devices must be a positive integer"),
        (["--data", "/does/not/exist", "--max-steps", "1"], "/does/not/exist: no such file"),
        (["--method", "nope"], "unknown method 'nope'"),
        (["--resume", "/no/such.ckpt"], "/no/such.ckpt does not exist"),
    ],
)
def test_bad_arguments_give_one_clear_line(argv, message, capsys, tmp_path):
    rc = main(["pretrain", "--run-dir", str(tmp_path / "r"), "--device", "cpu", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and "Traceback" not in err


def test_too_few_images_for_a_batch(image_folder, tmp_path, capsys):
    rc = main(["pretrain", "--data", str(image_folder), "--arch", "resnet18", "--batch-size", "32", "--queue-size", "64",
               "--run-dir", str(tmp_path / "r"), "--device", "cpu", "--num-workers", "0"])
    assert rc == 2 and "16 images, but one step needs batch_size x devices x num_nodes = 32" in capsys.readouterr().err


@pytest.mark.slow
def test_console_script_is_installed():
    exe = shutil.which("grmc") or shutil.which("grmc", path=str(__import__("pathlib").Path(sys.executable).parent))
    assert exe, "the grmc console script is not on PATH"
    out = subprocess.run([exe, "methods", "--json"], capture_output=True, text=True, check=True).stdout
    assert {"grmc", "moco", "rotation", "exemplar", "random", "imagenet"} <= set(json.loads(out))


@pytest.mark.parametrize("kind", ["nyu_data_zip", "nyu_test_zip", "nyu_labeled_mat"])
@pytest.mark.slow
def test_pretrain_on_the_rgb_of_every_nyu_file(kind, tmp_path):
    from depth_fixtures import make_nyu_data_zip, make_nyu_labeled_mat, make_nyu_splits_mat, make_nyu_test_zip

    if kind == "nyu_data_zip":
        path, _ = make_nyu_data_zip(tmp_path / "nyu_data.zip", n_train=8)
    elif kind == "nyu_test_zip":
        path, _ = make_nyu_test_zip(tmp_path / "nyu_test.zip", n=8)
    else:
        path, _ = make_nyu_labeled_mat(tmp_path / "nyu_depth_v2_labeled.mat", n=10)
        make_nyu_splits_mat(tmp_path / "splits.mat", list(range(1, 9)), [9, 10])
    run = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(["pretrain", "--data", str(path), "--arch", "resnet18", "--max-steps", "1", "--device", "cpu",
                   "--run-dir", str(run), *FAST])
    assert rc == 0
    assert str(path) in read_export_metadata(run / "encoder.safetensors")["dataset"]


@pytest.mark.slow
def test_pretrain_with_the_online_depth_probe_logs_probe_metrics(image_folder, tmp_path):
    import csv

    run = tmp_path / "run"
    rc = main(["pretrain", "--data", str(image_folder), "--arch", "resnet18", "--max-steps", "2", "--device", "cpu",
               "--run-dir", str(run), *FAST, "--set", "probe.data=synthetic", "--set", "probe.num_train=4",
               "--set", "probe.num_val=2", "--set", "probe.every_n_steps=1"])
    assert rc == 0
    rows = list(csv.DictReader(open(next(run.glob("logs/*/metrics.csv")))))
    probed = sorted(int(r["step"]) for r in rows if r.get("probe/d1"))
    assert probed == [0, 1, 2]
    assert all(0 <= float(r["probe/d1"]) <= 1 and float(r["probe/rel"]) > 0 for r in rows if r.get("probe/d1"))
    assert yaml.safe_load((run / "config.yaml").read_text())["probe"]["data"] == "synthetic"


@pytest.mark.parametrize("override, key", [("probe.num_train=2", "probe.num_train"),
                                           ("probe.every_n_steps=abc", "probe.every_n_steps"),
                                           ("probe.split=val", "probe.split"),
                                           ("probe.colour=1", "probe")])
def test_bad_probe_values_are_one_line_errors(override, key, capsys):
    assert main(["pretrain", "--set", override, "--print-config"]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err


@pytest.mark.slow
def test_trainer_logger_option(image_folder, tmp_path, capsys):
    import importlib.util

    run = tmp_path / "quiet"
    rc = main(["pretrain", "--data", str(image_folder), "--arch", "resnet18", "--max-steps", "1", "--device", "cpu",
               "--run-dir", str(run), "--set", "trainer.logger=none", *FAST])
    assert rc == 0 and (run / "checkpoints" / "last.ckpt").is_file() and not (run / "logs").exists()
    assert yaml.safe_load((run / "config.yaml").read_text())["trainer"]["logger"] == "none"
    assert main(["pretrain", "--run-dir", str(tmp_path / "r"), "--set", "trainer.logger=[csv,foo]", "--print-config"]) == 2
    assert "trainer.logger must be one of csv, tensorboard" in capsys.readouterr().err
    if importlib.util.find_spec("tensorboard") is None and importlib.util.find_spec("tensorboardX") is None:
        rc = main(["pretrain", "--data", str(image_folder), "--arch", "resnet18", "--max-steps", "1", "--device", "cpu",
                   "--run-dir", str(tmp_path / "tb"), "--set", "trainer.logger=[csv,tensorboard]", *FAST])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and err.endswith("pip install tensorboard") and len(err.splitlines()) == 1


def test_global_batch_size_is_split_over_the_devices(capsys):
    assert main(["pretrain", "--global-batch-size", "64", "--devices", "4", "--print-config"]) == 0
    resolved = yaml.safe_load(capsys.readouterr().out)
    assert resolved["model"]["batch_size"] == 16 and resolved["trainer"]["devices"] == 4
    assert main(["pretrain", "--global-batch-size", "64", "--print-config"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["model"]["batch_size"] == 64
    assert main(["pretrain", "--global-batch-size", "64", "--devices", "4", "--num-nodes", "2", "--print-config"]) == 0
    resolved = yaml.safe_load(capsys.readouterr().out)
    assert resolved["model"]["batch_size"] == 8 and resolved["trainer"]["num_nodes"] == 2
    for argv, message in ((["--global-batch-size", "30", "--devices", "4"], "multiple of --devices x --num-nodes (4)"),
                          (["--global-batch-size", "32", "--devices", "4", "--num-nodes", "3"],
                           "multiple of --devices x --num-nodes (12)"),
                          (["--global-batch-size", "64", "--batch-size", "8"], "not both")):
        assert main(["pretrain", *argv, "--print-config"]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
    # fine-tuning too: its batch is data.batch_size
    assert main(["finetune", "--global-batch-size", "8", "--devices", "2", "--print-config"]) == 0
    resolved = yaml.safe_load(capsys.readouterr().out)
    assert resolved["data"]["batch_size"] == 4 and resolved["trainer"]["devices"] == 2
    assert main(["finetune", "--global-batch-size", "9", "--devices", "2", "--print-config"]) == 2
    assert "multiple of --devices x --num-nodes (2)" in capsys.readouterr().err


@pytest.mark.slow
def test_pretrain_takes_a_dataset_object_as_it_is(image_folder, tmp_path):
    """``pretrain(cfg, dataset=...)``: lightly's own dataset of a folder, no path in the config at all."""
    from lightly.data import LightlyDataset

    from grmc_plugin.config import PretrainConfig
    from grmc_plugin.training import pretrain

    lightly_set = LightlyDataset(input_dir=str(image_folder))
    cfg = PretrainConfig.from_dict({
        "model": {"arch": "resnet18", "input_size": [32, 32], "batch_size": 4, "queue_size": 8},
        "data": {"num_workers": 0},
        "trainer": {"max_steps": 2, "run_dir": str(tmp_path / "run"), "device": "cpu", "progress_bar": False}})
    result = pretrain(cfg, dataset=lightly_set)
    assert result["global_step"] == 2
    meta = read_export_metadata(result["encoder"])
    # the export says what it was trained on: the object given, not the synthetic default
    assert "LightlyDataset" in meta["dataset"] and "Synthetic" not in meta["dataset"]
