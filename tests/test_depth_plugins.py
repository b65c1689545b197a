"""Third-party depth heads and losses: one file, one decorator, usable from Python and from ``grmc``.

Also the one timm-weights loader (``load_timm_weights``) that the ``imagenet:``
encoder and the pretraining baselines share.
"""

import sys
import textwrap
import warnings

import pytest
import timm
import torch
from safetensors.torch import save_file
from torch import nn

from depth_fixtures import make_nyu_data_zip
from grmc_plugin.cli import main
from grmc_plugin.depth import (
    DEFAULT_ARCH,
    DEFAULT_LOSS,
    DepthHead,
    DepthModel,
    build_encoder,
    load_timm_weights,
    register_head,
)
from grmc_plugin.errors import ConfigError, EncoderLoadError
from grmc_plugin.losses import berhu_loss, densedepth_loss, get_loss, register_loss

FAST = ["--device", "cpu", "--num-workers", "0", "--no-progress"]


@register_head("plugin_test_conv")
class ConvHead(DepthHead):
    """What a user writes: a head that sets none of DepthHead's defaults."""

    def __init__(self, feature_info):
        super().__init__()
        self.proj = nn.Conv2d(feature_info.channels()[-1], 1, 1)

    def forward(self, features, output_size):
        return nn.functional.interpolate(self.proj(features[-1]), size=output_size, mode="bilinear")


@register_head("plugin_test_inverse")
class InverseHead(ConvHead):
    output_kind = "inverse"
    default_arch = "resnet18"


@register_head("plugin_test_factory")
def factory_head(feature_info, decoder_width=0.5):
    """A plain factory function: no class attributes at all."""
    return ConvHead(feature_info)


def _batch(n=2, size=32):
    g = torch.Generator().manual_seed(0)
    depth = 1.0 + 4.0 * torch.rand(n, 1, size, size, generator=g)
    return {"image": torch.rand(n, 3, size, size, generator=g), "depth": depth, "mask": depth > 1.5}


def _train_step(model):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log outside a Trainer
        loss = model.training_step(_batch(), 0)
    loss.backward()
    return loss


def test_third_party_head_needs_no_arch_or_loss():
    torch.manual_seed(0)
    model = DepthModel(head="plugin_test_conv")
    # the base defaults: ResNet-50 and the loss native to metric output
    assert model.hparams.arch == "resnet50" and model.arch == "resnet50"
    assert (model.loss_fn, model.loss_domain) == (berhu_loss, "metric")
    assert model.eval()(torch.rand(1, 3, 32, 32)).shape == (1, 1, 16, 16)
    model.train()
    loss = _train_step(model)
    assert torch.isfinite(loss) and model.net.head.proj.weight.grad is not None


def test_head_class_attributes_choose_the_defaults():
    model = DepthModel(head="plugin_test_inverse")
    assert model.arch == "resnet18" and model.net.output_kind == "inverse"
    assert (model.loss_fn, model.loss_domain) == (densedepth_loss, "inverse")
    assert torch.isfinite(_train_step(model))
    # an explicit loss still wins, in its own domain
    assert DepthModel(head="plugin_test_inverse", loss="berhu").loss_domain == "metric"
    factory = DepthModel(head="plugin_test_factory", arch="resnet18")
    assert factory.loss_domain == "metric" and torch.isfinite(_train_step(factory))
    assert DEFAULT_ARCH["plugin_test_factory"] == "resnet50" and DEFAULT_LOSS["plugin_test_inverse"] == "densedepth"
    assert {"densedepth": "densenet161", "fcrn": "resnet50"}.items() <= dict(DEFAULT_ARCH).items()
    assert {"densedepth": "densedepth", "fcrn": "berhu"}.items() <= dict(DEFAULT_LOSS).items()
    assert DEFAULT_ARCH.get("no_such_head") is None


def test_unknown_head_and_bad_output_kind_are_one_line_errors():
    with pytest.raises(ConfigError, match=r"^unknown depth head 'nope'; registered: .*densedepth, fcrn") as err:
        DepthModel(encoder="random", arch="resnet18", head="nope")
    assert isinstance(err.value, KeyError) and "\n" not in str(err.value)

    class Odd(DepthHead):
        output_kind = "disparity"

    with pytest.raises(ValueError, match="output_kind 'disparity'"):
        register_head("plugin_test_odd")(Odd)


def test_third_party_loss():
    @register_loss("plugin_test_l1", domain="metric")
    def l1(pred, target, mask):
        return (pred - target).abs()[mask].mean()

    assert get_loss("plugin_test_l1") == (l1, "metric")
    model = DepthModel(encoder="random", arch="resnet18", head="densedepth", loss="plugin_test_l1")
    assert model.loss_fn is l1 and torch.isfinite(_train_step(model))
    with pytest.raises(ConfigError, match="^unknown depth loss 'l2'; registered: .*berhu") as err:
        DepthModel(encoder="random", arch="resnet18", head="fcrn", loss="l2")
    assert isinstance(err.value, KeyError)
    with pytest.raises(ValueError, match="already registered"):
        register_loss("berhu")(l1)
    with pytest.raises(ValueError, match="domain"):
        register_loss("plugin_test_bad", domain="log")


PLUGIN = '''
    import torch
    from grmc_plugin.depth import DepthHead, register_head


    @register_head("cli_plugin_head")
    class CliPluginHead(DepthHead):
        def __init__(self, feature_info):
            super().__init__()
            self.proj = torch.nn.Conv2d(feature_info.channels()[-1], 1, 1)

        def forward(self, features, output_size):
            return torch.nn.functional.interpolate(self.proj(features[-1]), size=output_size, mode="bilinear")
'''


@pytest.mark.slow
def test_third_party_head_from_the_cli(tmp_path, capsys, monkeypatch):
    (tmp_path / "grmc_cli_plugin_head.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.syspath_prepend(str(tmp_path))
    data_zip, _ = make_nyu_data_zip(tmp_path / "nyu_data.zip", n_train=4, n_test=2, size=(48, 48))
    run = tmp_path / "ft"
    args = ["finetune", "--head", "cli_plugin_head", "--encoder", "random", "--arch", "resnet18", "--data",
            str(data_zip), "--num-labels", "2", "--max-steps", "2", "--batch-size", "2", "--run-dir", str(run), *FAST]
    if "grmc_cli_plugin_head" not in sys.modules:  # without --import the name is unknown, in one line
        rc = main(args)
        err = capsys.readouterr().err
        assert rc == 2 and "unknown depth head 'cli_plugin_head'; registered:" in err and "Traceback" not in err
    rc = main(["--import", "grmc_cli_plugin_head", *args])
    assert rc == 0, capsys.readouterr().err
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    hp = ckpt["hyper_parameters"]
    assert ckpt["global_step"] == 2 and hp["head"] == "cli_plugin_head" and hp["loss"] is None
    assert any(k.startswith("net.head.proj.") for k in ckpt["state_dict"])


# ------------------------------------------------------------------------------ load_timm_weights
def test_load_timm_weights_by_name_and_into_a_model(resnet18_file):
    path, ref = resnet18_file
    backbone = load_timm_weights("resnet18", path, num_classes=0)  # classifier in the file, none in the model
    assert "fc.weight" not in backbone.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in backbone.state_dict().items())
    model = timm.create_model("resnet18")  # with a classifier: it is loaded too
    assert load_timm_weights(model, str(path)) is model and torch.equal(model.fc.weight, ref["fc.weight"])
    features = load_timm_weights("resnet18", path, features_only=True)
    assert features.eval()(torch.rand(1, 3, 32, 32))[-1].shape[1] == 512
    assert all(torch.equal(v, ref[k]) for k, v in features.state_dict().items())
    with pytest.raises(TypeError, match="architecture name"):
        load_timm_weights(features, path)


@pytest.mark.slow
def test_load_timm_weights_errors_name_file_arch_and_keys(resnet18_file, tmp_path):
    path, ref = resnet18_file
    with pytest.raises(EncoderLoadError, match="nowhere.safetensors.*'resnet18'.*not found"):
        load_timm_weights("resnet18", tmp_path / "nowhere.safetensors")
    part = tmp_path / "part.safetensors"
    save_file({k: v.contiguous() for k, v in ref.items() if not k.startswith("layer4.1")}, str(part))
    with pytest.raises(EncoderLoadError, match=r"part.safetensors: not a timm 'resnet18' state dict: 10 missing "
                                               r"tensors \(e.g. \['layer4.1.conv1.weight'") as err:
        load_timm_weights("resnet18", part, num_classes=0)
    assert "\n" not in str(err.value)
    # a file of another architecture whose tensors all fit: only the extra ones give it away
    deeper = tmp_path / "resnet34.safetensors"
    save_file(timm.create_model("resnet34", num_classes=0).state_dict(), str(deeper))
    with pytest.raises(EncoderLoadError, match="not a timm 'resnet18' state dict: .* unexpected tensors"):
        load_timm_weights("resnet18", deeper, num_classes=0)
    with pytest.raises(EncoderLoadError, match="unexpected tensors"):
        build_encoder(f"imagenet:{deeper}", "resnet18", features_only=True)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not weights")
    with pytest.raises(EncoderLoadError, match="garbage.safetensors: cannot load 'resnet18' weights"):
        load_timm_weights("resnet18", garbage)
    with pytest.raises(EncoderLoadError, match="cannot load 'resnet18' weights.*size mismatch"):
        load_timm_weights(timm.create_model("resnet18", num_classes=0, in_chans=1), path)
