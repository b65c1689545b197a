"""``grmc_plugin.build_encoder``: every encoder source, plain and ``features_only``, and its errors."""

import pytest
import timm
import torch

from grmc_plugin import BuiltEncoder, build_encoder, export_encoder
from grmc_plugin.errors import ConfigError, EncoderLoadError
from grmc_plugin.methods import ImageNetInit, PretrainMethod


def _same(model, ref):
    own = model.state_dict()
    return bool(own) and all(torch.equal(v, ref[k]) for k, v in own.items())


def _one_line_error(kind, match, source, *args, **kwargs):
    with pytest.raises(kind, match=match) as err:
        build_encoder(source, *args, **kwargs)
    assert "\n" not in str(err.value)
    return str(err.value)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(6)
    src = timm.create_model("resnet18", num_classes=0)
    root = tmp_path_factory.mktemp("export")
    meta = {"method": "grmc", "input_standardize": False}
    file = export_encoder(src, root / "enc.safetensors", arch="resnet18", metadata=meta)
    directory = export_encoder(src, root / "enc_dir", arch="resnet18", metadata=meta)
    return src.state_dict(), file, directory


def test_random_plain_is_timms_own_init_with_the_same_random_draws():
    # methods train this model: the same seed must give the same weights (and leave the stream alike)
    torch.manual_seed(0)
    built = build_encoder("random", "resnet18")
    after = torch.rand(3)
    torch.manual_seed(0)
    ref = timm.create_model("resnet18", pretrained=False, num_classes=0)
    assert isinstance(built, BuiltEncoder) and built.encoder.num_classes == 0
    assert _same(built.encoder, ref.state_dict()) and torch.equal(after, torch.rand(3))
    assert built.arch == "resnet18" and built.info == {"init": "random", "source": None, "arch": "resnet18"}
    assert build_encoder("random", "resnet18", num_classes=7).encoder.num_classes == 7
    torch.manual_seed(0)
    assert _same(PretrainMethod.build_backbone("resnet18"), ref.state_dict())


def test_random_features_only_is_he_init():
    enc, arch, info = build_encoder("random", "resnet18", features_only=True)
    assert info == {"init": "random", "source": None, "arch": "resnet18", "taps": "timm"}
    assert enc.feature_info.channels() == [64, 64, 128, 256, 512]
    # He init sets every norm to one (timm zero-inits each block's last BN)
    assert torch.equal(enc.layer1[0].bn2.weight.detach(), torch.ones(64))
    _one_line_error(ConfigError, "unknown timm architecture 'not_a_model'", "random", "not_a_model")
    _one_line_error(ConfigError, "needs an architecture", "random")


@pytest.mark.parametrize("features_only", [False, True])
def test_imagenet_file(resnet18_file, features_only):
    path, ref = resnet18_file
    enc, arch, info = build_encoder(f"imagenet:{path}", "resnet18", features_only=features_only)
    assert _same(enc, ref) and arch == "resnet18"
    assert (info["init"], info["source"], len(info["weights_sha256"])) == ("imagenet", str(path), 64)
    assert hasattr(enc, "feature_info") and callable(getattr(enc.feature_info, "channels", None)) == features_only


def test_imagenet_errors_name_the_file(resnet18_file, tmp_path):
    path, _ = resnet18_file
    msg = _one_line_error(EncoderLoadError, "nowhere.safetensors: ImageNet weights file not found",
                          f"imagenet:{tmp_path / 'nowhere.safetensors'}", "resnet18")
    assert "downloaded" in msg
    _one_line_error(EncoderLoadError, r"resnet18.safetensors: .*'resnet34'", f"imagenet:{path}", "resnet34")
    # the methods keep their own words for a missing model.backbone_weights
    with pytest.raises(ConfigError, match="backbone_weights: .*nowhere.pth does not exist"):
        PretrainMethod.build_backbone("resnet18", str(tmp_path / "nowhere.pth"))
    with pytest.raises(ConfigError, match="method 'imagenet' needs model.backbone_weights"):
        ImageNetInit(arch="resnet18")
    assert _same(ImageNetInit.build_backbone("resnet18", str(path)), resnet18_file[1])


@pytest.mark.parametrize("layout", ["file", "dir", "local-dir"])
@pytest.mark.parametrize("features_only", [False, True])
@pytest.mark.slow
def test_export(exported, layout, features_only):
    ref, file, directory = exported
    source = {"file": str(file), "dir": directory, "local-dir": f"local-dir:{directory}"}[layout]
    enc, arch, info = build_encoder(source, features_only=features_only)
    assert _same(enc, ref) and arch == "resnet18" and info["init"] == "export"
    assert info["metadata"]["method"] == "grmc" and info["metadata"]["input_standardize"] is False
    assert (enc.feature_info.channels()[-1] == 512) if features_only else enc.num_classes == 0


def test_export_errors(exported, tmp_path):
    _, file, directory = exported
    for source in (file, directory):
        _one_line_error(EncoderLoadError, "exported for architecture 'resnet18', not 'resnet34'", source, "resnet34")
    _one_line_error(EncoderLoadError, "missing.safetensors: no such encoder", tmp_path / "missing.safetensors")
    other = tmp_path / "weights.pth"
    other.write_bytes(b"x")
    _one_line_error(EncoderLoadError, "weights.pth: exported encoders are .safetensors", other)
    _one_line_error(ConfigError, "encoder source must be", 3)


def test_checkpoint_errors(tmp_path):
    _one_line_error(EncoderLoadError, "nowhere.ckpt: no such encoder", tmp_path / "nowhere.ckpt")
    foreign = tmp_path / "depth.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {}}, foreign)  # e.g. a fine-tuning checkpoint
    _one_line_error(EncoderLoadError, "depth.ckpt: not a grmc_plugin pretraining checkpoint", foreign)


# ------------------------------------------------------------------------------ pretraining checkpoints
@pytest.fixture(scope="module")
def pretrained(tmp_path_factory, photos):
    """A GRMC run of 2 steps on 16 small photographs: its last.ckpt and its own export."""
    from PIL import Image

    from grmc_plugin.config import PretrainConfig
    from grmc_plugin.training import pretrain

    root = tmp_path_factory.mktemp("pretrain")
    (root / "images").mkdir()
    for i in range(16):
        Image.fromarray(photos[i % len(photos)]).resize((64 + i, 48 + i)).save(root / "images" / f"{i:02d}.png")
    cfg = PretrainConfig.from_dict({
        "method": "grmc",
        "model": {"arch": "resnet18", "input_size": [32, 32], "batch_size": 4, "queue_size": 16,
                  "proj_hidden_dim": 64, "proj_out_dim": 16},
        "data": {"path": str(root / "images"), "num_workers": 0},
        "trainer": {"run_dir": str(root / "run"), "max_steps": 2, "device": "cpu", "progress_bar": False},
    })
    return pretrain(cfg)


@pytest.mark.slow
@pytest.mark.parametrize("features_only", [False, True])
def test_checkpoint_gives_the_weights_of_its_export(pretrained, features_only, tmp_path):
    from grmc_plugin.export import export_checkpoint
    from grmc_plugin.training import method_from_checkpoint

    ckpt = pretrained["last_checkpoint"]
    export = export_checkpoint(ckpt, tmp_path / "from_ckpt.safetensors")  # what `grmc export` writes
    torch.manual_seed(0)
    enc, arch, info = build_encoder(ckpt, features_only=features_only)
    after_ckpt = torch.rand(3)
    torch.manual_seed(0)
    ref, _, export_info = build_encoder(export, features_only=features_only)
    assert torch.equal(after_ckpt, torch.rand(3))  # rebuilding the method draws on a forked RNG
    assert _same(enc, ref.state_dict()) and arch == "resnet18"
    trained = method_from_checkpoint(ckpt).query_encoder.state_dict()
    assert _same(enc, trained) and not _same(enc, timm.create_model("resnet18", num_classes=0).state_dict())
    assert (info["init"], info["source"]) == ("checkpoint", ckpt)
    assert info["metadata"] == export_info["metadata"]
    assert info["metadata"]["method"] == "grmc" and info["metadata"]["global_step"] == 2


@pytest.mark.slow
def test_checkpoint_errors_and_depth_fine_tuning(pretrained):
    from grmc_plugin.depth import DepthModel

    ckpt = pretrained["last_checkpoint"]
    _one_line_error(EncoderLoadError, "last.ckpt: encoder was pretrained for architecture 'resnet18', not 'resnet34'",
                    ckpt, "resnet34")
    model = DepthModel(encoder=ckpt, head="fcrn")
    assert model.arch == "resnet18" and model.encoder_info["init"] == "checkpoint"
    assert _same(model.net.encoder, build_encoder(pretrained["encoder"], features_only=True).encoder.state_dict())
