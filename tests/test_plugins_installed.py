"""A third-party package that is *installed* (entry points), and one named by a config's ``imports:`` key.

The installed package is what ``pip install`` leaves in a site directory: the
package itself and a ``*.dist-info`` with ``entry_points.txt``. ``grmc`` finds
its method, head and loss with no ``--import`` at all; it runs in a fresh
process because each registry scans entry points once per process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

from depth_fixtures import make_nyu_data_zip
from grmc_plugin.cli import main

FAST = ["--device", "cpu", "--num-workers", "0", "--no-progress"]

_METHOD = '''
from grmc_plugin.methods.base import PretrainMethod
from grmc_plugin.registry import register_method
from grmc_plugin.transforms import GradientFieldCollate


@register_method("{name}")
class TheirMethod(PretrainMethod):
    """A pretext that only shrinks the encoder's features: enough to train and export."""

    def collate_fn(self):
        return GradientFieldCollate(input_size=self.input_size)

    def training_step(self, batch, batch_idx):
        query, _ = batch
        return self.backbone(query).pow(2).mean()
'''

_HEAD_AND_LOSS = '''
import torch

from grmc_plugin.depth import DepthHead, register_head
from grmc_plugin.losses import register_loss


@register_loss("their_l1", domain="metric")
def their_l1(pred, target, mask):
    return (pred - target).abs()[mask].mean()


@register_head("their_head")
class TheirHead(DepthHead):
    output_kind = "metric"
    default_loss = "their_l1"
    default_arch = "resnet18"

    def __init__(self, feature_info):
        super().__init__()
        self.proj = torch.nn.Conv2d(feature_info.channels()[-1], 1, 1)

    def forward(self, features, output_size):
        out = torch.nn.functional.interpolate(self.proj(features[-1]), size=output_size, mode="bilinear")
        return 1.0 + torch.nn.functional.softplus(out)
'''


def _install(site: Path) -> None:
    """What ``pip install their-grmc-plugins`` writes: the package and its dist-info with entry points."""
    pkg = site / "their_grmc_plugins"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "method.py").write_text(_METHOD.format(name="their_method"))
    (pkg / "head.py").write_text(_HEAD_AND_LOSS)
    dist = site / "their_grmc_plugins-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: their-grmc-plugins\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(textwrap.dedent("""\
        [grmc_plugin.methods]
        their_method = their_grmc_plugins.method

        [grmc_plugin.heads]
        their_head = their_grmc_plugins.head

        [grmc_plugin.losses]
        their_l1 = their_grmc_plugins.head
        """))


_RUN_BOTH = """
import sys
from grmc_plugin.cli import main
from grmc_plugin.depth import list_heads
from grmc_plugin.losses import list_losses
from grmc_plugin.registry import list_methods

assert list_methods("their*") == ["their_method"], list_methods()
assert list_heads("their*") == ["their_head"] and list_losses("their*") == ["their_l1"]
pretrain, finetune = sys.argv[1].split("|"), sys.argv[2].split("|")
sys.exit(main(pretrain) or main(finetune))
"""


@pytest.mark.slow
def test_an_installed_package_registers_a_method_a_head_and_a_loss_through_entry_points(tmp_path):
    site = tmp_path / "site"
    _install(site)
    data_zip, _ = make_nyu_data_zip(tmp_path / "nyu_data.zip", n_train=4, n_test=2, size=(48, 48))
    pre, ft = tmp_path / "pre", tmp_path / "ft"
    pretrain = ["pretrain", "--method", "their_method", "--arch", "resnet18", "--input-size", "32", "32",
                "--batch-size", "4", "--max-steps", "2", "--run-dir", str(pre), "--set", "data.synthetic_images=8",
                *FAST]
    finetune = ["finetune", "--head", "their_head", "--encoder", str(pre / "encoder.safetensors"), "--data",
                str(data_zip), "--num-labels", "2", "--max-steps", "2", "--batch-size", "2", "--run-dir", str(ft),
                *FAST]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", _RUN_BOTH, "|".join(pretrain), "|".join(finetune)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (pre / "encoder.safetensors").is_file()
    assert yaml.safe_load((pre / "config.yaml").read_text())["method"] == "their_method"
    hp = yaml.safe_load((ft / "config.yaml").read_text())["model"]
    assert hp["head"] == "their_head"
    result = json.loads((ft / "result.json").read_text())
    assert result["global_step"] == 2
    # the head's own default loss, found through the losses entry point, is what trained
    import torch

    ckpt = torch.load(ft / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["hyper_parameters"]["head"] == "their_head"
    assert any(k.startswith("net.head.proj.") for k in ckpt["state_dict"])


def test_a_config_names_its_plugin_modules_under_imports(tmp_path, monkeypatch, capsys):
    import grmc_plugin.registry as registry

    (tmp_path / "their_config_method.py").write_text(_METHOD.format(name="their_config_method"))
    monkeypatch.chdir(tmp_path)  # import_plugins searches the working directory, like python -m
    monkeypatch.setattr(sys, "path", list(sys.path))  # its cwd entry does not outlive the test
    monkeypatch.setattr(registry.METHODS, "_entries", dict(registry.METHODS._entries))
    monkeypatch.setattr(registry, "_PLUGINS", [])
    config = tmp_path / "run.yaml"
    config.write_text(yaml.safe_dump({
        "imports": ["their_config_method"], "method": "their_config_method",
        "model": {"arch": "resnet18", "input_size": [32, 32], "batch_size": 4},
        "data": {"synthetic_images": 8}, "trainer": {"max_steps": 2}}))
    run = tmp_path / "run"
    rc = main(["pretrain", "--config", str(config), "--run-dir", str(run), *FAST])
    assert rc == 0, capsys.readouterr().err
    written = yaml.safe_load((run / "config.yaml").read_text())
    assert written["imports"] == ["their_config_method"] and written["method"] == "their_config_method"
    # the written config runs again as it is: it names the module its method needs
    rc = main(["pretrain", "--config", str(run / "config.yaml"), "--run-dir", str(tmp_path / "again"),
               "--print-config"])
    assert rc == 0 and "their_config_method" in capsys.readouterr().out

    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"imports": {"a": 1}}))
    assert main(["pretrain", "--config", str(bad), "--print-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "imports must be a list of module names" in err
    missing = tmp_path / "missing.yaml"
    missing.write_text(yaml.safe_dump({"imports": ["no_such_module_for_grmc"]}))
    assert main(["pretrain", "--config", str(missing), "--print-config"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no_such_module_for_grmc" in err
