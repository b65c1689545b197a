"""The paper's protocol where it differs from our defaults: each switch alone, and the bundled configs."""

import pytest
import torch
import yaml

from grmc_plugin import GradMoCo
from grmc_plugin.cli import main
from grmc_plugin.depth import DepthModel
from grmc_plugin.losses import densedepth_loss, get_loss


def test_densedepth_loss_without_the_gradient_term():
    fn, domain = get_loss("densedepth_no_grad")
    assert domain == "inverse"
    torch.manual_seed(0)
    pred, depth = torch.rand(2, 1, 16, 16) * 50 + 10, torch.rand(2, 1, 16, 16) * 5 + 0.5
    mask = torch.ones_like(depth, dtype=torch.bool)
    assert torch.allclose(fn(pred, depth, mask), densedepth_loss(pred, depth, mask, w_grad=0.0))
    assert fn(pred, depth, mask) < densedepth_loss(pred, depth, mask)  # the gradient term is > 0 here


def test_query_in_0_1_from_pretraining_to_fine_tuning(tmp_path):
    import numpy as np

    model = GradMoCo(arch="resnet18", input_size=(32, 32), batch_size=2, queue_size=4, input_standardize=False)
    assert (model.input_mean, model.input_std) == ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    grey = np.full((32, 32, 3), 128, np.uint8)
    query, _ = model.collate_fn()([grey, grey])
    assert torch.allclose(query, torch.full_like(query, 128 / 255), atol=1e-3)  # no mean / std applied
    export = model.export(tmp_path / "enc.safetensors")
    # Fine-tuning the export follows it (input_standardize=None) and a checkpoint keeps it.
    depth = DepthModel(encoder=str(export), head="fcrn")
    assert depth.input_standardize is False
    assert torch.equal(depth.net.mean, torch.zeros(1, 3, 1, 1)) and torch.equal(depth.net.std, torch.ones(1, 3, 1, 1))
    assert DepthModel(encoder=str(export), head="fcrn", input_standardize=True).input_standardize is True
    assert DepthModel(encoder="random", arch="resnet18", head="fcrn").input_standardize is True
    import pytorch_lightning as pl

    trainer = pl.Trainer(max_steps=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, accelerator="cpu")
    trainer.strategy.connect(depth)
    trainer.save_checkpoint(tmp_path / "d.ckpt")
    assert DepthModel.load_from_checkpoint(tmp_path / "d.ckpt", weights_only=True).input_standardize is False


def test_paper_protocol_configs_resolve(capsys):
    assert main(["pretrain", "--config", "grmc_resnet50_nyu_paper", "--print-config"]) == 0
    model = yaml.safe_load(capsys.readouterr().out)["model"]
    assert (model["input_standardize"], model["lr_schedule"], model["lr_step_epochs"], model["lr_step_gamma"]) == (
        False, "step", 30, 0.1)
    assert main(["finetune", "--config", "densedepth_nyu_paper", "--encoder", "random", "--print-config"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert (cfg["model"]["loss"], cfg["model"]["lr"], cfg["data"]["batch_size"], cfg["trainer"]["max_epochs"]) == (
        "densedepth_no_grad", 1e-4, 4, 20)


@pytest.mark.parametrize("value", ["maybe", 3])
def test_input_standardize_must_be_a_boolean(value):
    from grmc_plugin.errors import ConfigError

    with pytest.raises(ConfigError, match="input_standardize"):
        GradMoCo(arch="resnet18", input_size=(32, 32), batch_size=2, queue_size=4, input_standardize=value)
