"""The example scripts run as written (tiny sizes)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import timm
import torch
from PIL import Image

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_lightning_example_fits_gradmoco_on_a_lightly_dataset(tmp_path):
    rng = np.random.default_rng(1)
    for i in range(8):
        Image.fromarray(rng.integers(0, 255, (40, 48, 3), dtype=np.uint8)).save(tmp_path / f"{i}.jpg")
    example = _load("lightning_grmc")
    out = example.main(["--data", str(tmp_path), "--size", "32", "32", "--batch-size", "4", "--queue-size", "8",
                        "--steps", "2", "--num-workers", "0", "--out", str(tmp_path / "enc.safetensors")])
    from safetensors.torch import load_file

    saved = load_file(out)
    model = timm.create_model("resnet18", pretrained=True, pretrained_cfg_overlay=dict(file=out, num_classes=0))
    assert all(torch.equal(model.state_dict()[k], v) for k, v in saved.items())
    from grmc_plugin.export import read_export_metadata

    meta = read_export_metadata(out)  # written from the Trainer that fitted it
    assert meta["method"] == "grmc" and meta["architecture"] == "resnet18" and meta["global_step"] == 2


@pytest.mark.slow
def test_lightly_style_example_trains_and_saves_a_timm_loadable_encoder(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for i in range(8):  # a folder, read through lightly's own LightlyDataset
        Image.fromarray(rng.integers(0, 255, (40, 48, 3), dtype=np.uint8)).save(tmp_path / f"{i}.png")
    example = _load("lightly_style_grmc")
    out = example.main(["--data", str(tmp_path), "--size", "32", "32", "--batch-size", "4", "--queue-size", "8",
                        "--steps", "3", "--out", str(tmp_path / "enc.safetensors")])
    assert "step    0  loss" in capsys.readouterr().out
    model = timm.create_model("resnet18", pretrained=True, pretrained_cfg_overlay=dict(file=str(out), num_classes=0))
    trained = example.GRMC("resnet18")  # same shapes; the saved weights must be the ones loaded
    from safetensors.torch import load_file

    saved = load_file(str(out))
    assert saved.keys() == trained.backbone.state_dict().keys()
    assert all(torch.equal(model.state_dict()[k], v) for k, v in saved.items())
    # The embedded synthetic scenes are the default data.
    example.main(["--size", "32", "32", "--batch-size", "4", "--queue-size", "8", "--steps", "1",
                  "--out", str(tmp_path / "syn.safetensors")])


def test_standalone_entry_points_read_like_the_grmc_subcommands(capsys):
    """examples/demo.py and examples/reproduce_paper.py parse as ``grmc demo`` / ``grmc benchmark``."""
    import pytest

    from grmc_plugin.cli import benchmark_main, demo_main

    for main, name in ((demo_main, "demo"), (benchmark_main, "benchmark")):
        with pytest.raises(SystemExit) as exit_help:
            main(["--help"])
        assert exit_help.value.code == 0
        assert capsys.readouterr().out.startswith(f"usage: grmc {name} [-h]")
        with pytest.raises(SystemExit) as exit_bad:
            main(["--no-such-option"])
        assert exit_bad.value.code == 2
        assert f"grmc {name}: error: unrecognized arguments: --no-such-option" in capsys.readouterr().err
