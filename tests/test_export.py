import json

import pytest
import timm
import torch

from grmc_plugin import GradMoCo, build_encoder, load_encoder_into, register_grmc_models, timm_overlay
from grmc_plugin.errors import EncoderLoadError
from grmc_plugin.export import export_encoder, load_encoder_state_dict, read_export_metadata


def _perturbed(model):
    # Make the weights unlike any fresh initialization, so "loaded" cannot pass by chance.
    with torch.no_grad():
        for i, p in enumerate(model.parameters()):
            p.add_(0.01 * (i + 1))
    return model


def _assert_same_values(loaded_sd, reference_sd):
    """features_only renames modules (densenet: features.conv0 -> features_conv0) but keeps order."""
    a = list(loaded_sd.values())
    b = list(reference_sd.values())
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


@pytest.fixture(scope="module", params=["resnet50", "densenet161"])
def exported(request, tmp_path_factory):
    arch = request.param
    method = GradMoCo(arch=arch, input_size=(32, 32), batch_size=4, queue_size=16, proj_hidden_dim=32, proj_out_dim=8)
    _perturbed(method.backbone)
    out = tmp_path_factory.mktemp(arch)
    file = method.export(out / "encoder.safetensors", {"dataset": "unit test"})
    directory = method.export(out / "encoder")
    return arch, method.backbone.state_dict(), file, directory


@pytest.mark.slow
def test_timm_loads_the_file_with_every_documented_call(exported):
    arch, sd, file, _ = exported
    for kwargs in ({}, {"num_classes": 7}, {"num_classes": 0}):
        model = timm.create_model(arch, pretrained=True, pretrained_cfg_overlay=timm_overlay(file), **kwargs)
        msd = model.state_dict()
        for key, value in sd.items():
            assert torch.equal(msd[key], value), key
        assert model.num_classes == kwargs.get("num_classes", 0)
    feats = timm.create_model(arch, pretrained=True, features_only=True, pretrained_cfg_overlay=timm_overlay(file))
    _assert_same_values(feats.state_dict(), sd)
    # The README's literal call.
    model = timm.create_model(arch, pretrained=True, pretrained_cfg_overlay=dict(file=str(file), num_classes=0))
    assert torch.equal(next(iter(model.state_dict().values())), next(iter(sd.values())))


@pytest.mark.slow
def test_timm_loads_the_local_dir(exported):
    arch, sd, _, directory = exported
    for kwargs in ({}, {"num_classes": 5}):
        model = timm.create_model(f"local-dir:{directory}", pretrained=True, **kwargs)
        msd = model.state_dict()
        assert all(torch.equal(msd[k], v) for k, v in sd.items())
        assert model.pretrained_cfg["architecture"] == arch
    feats = timm.create_model(f"local-dir:{directory}", pretrained=True, features_only=True)
    _assert_same_values(feats.state_dict(), sd)
    config = json.loads((directory / "config.json").read_text())
    assert config["grmc"]["method"] == "grmc" and config["grmc"]["architecture"] == arch


@pytest.mark.slow
def test_checkpoint_path_works_headless(exported):
    arch, sd, file, _ = exported
    model = timm.create_model(arch, num_classes=0, checkpoint_path=str(file))
    assert all(torch.equal(model.state_dict()[k], v) for k, v in sd.items())


@pytest.mark.slow
def test_metadata_and_our_loaders(exported):
    arch, sd, file, directory = exported
    meta = read_export_metadata(file)
    for key in ("plugin_version", "method", "architecture", "input_size", "hparams"):
        assert key in meta
    assert meta["architecture"] == arch and meta["dataset"] == "unit test"
    assert read_export_metadata(directory)["architecture"] == arch
    state, _ = load_encoder_state_dict(file)
    assert state.keys() == sd.keys()
    enc = build_encoder(directory).encoder
    assert all(torch.equal(enc.state_dict()[k], v) for k, v in sd.items())
    model = load_encoder_into(timm.create_model(arch, num_classes=3), file)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in sd.items())


def test_other_architecture_gets_a_clear_error(exported):
    arch, _, file, directory = exported
    other = "resnet18" if arch != "resnet18" else "resnet34"
    with pytest.raises(EncoderLoadError, match=f"exported for architecture '{arch}'.*'{other}'"):
        load_encoder_into(timm.create_model(other, num_classes=0), file)
    with pytest.raises(EncoderLoadError, match=f"'{arch}', not '{other}'"):
        build_encoder(directory, arch=other)


@pytest.mark.slow
def test_registered_timm_names(exported):
    arch, sd, file, _ = exported
    names = register_grmc_models()
    assert f"grmc_{arch}" in names and timm.is_model(f"grmc_{arch}")
    model = timm.create_model(f"grmc_{arch}.nyu", pretrained=True, pretrained_cfg_overlay=dict(file=str(file)))
    assert all(torch.equal(model.state_dict()[k], v) for k, v in sd.items())
    with pytest.raises(RuntimeError, match="never downloaded"):
        timm.create_model(f"grmc_{arch}.nyu", pretrained=True)


def test_bad_exports(tmp_path):
    with pytest.raises(EncoderLoadError, match="no such file"):
        read_export_metadata(tmp_path / "missing.safetensors")
    pickle_file = tmp_path / "weights.pth"
    torch.save({"a": torch.zeros(1)}, pickle_file)
    with pytest.raises(EncoderLoadError, match="never unpickle"):
        load_encoder_state_dict(pickle_file)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00not a safetensors file")
    with pytest.raises(EncoderLoadError, match="garbage.safetensors: not a readable safetensors"):
        load_encoder_state_dict(garbage)
    empty_dir = tmp_path / "empty"
    empty_dir.mkdir()
    with pytest.raises(EncoderLoadError, match="no model.safetensors"):
        load_encoder_state_dict(empty_dir)
    wrapped = torch.nn.Sequential(timm.create_model("resnet18", num_classes=0))
    with pytest.raises(ValueError, match="not a headless timm 'resnet18'"):
        export_encoder(wrapped, tmp_path / "x.safetensors", arch="resnet18")


@pytest.mark.parametrize("arch", ["efficientnet_b0", "mobilenetv3_small_100"])
def test_features_encoder_from_an_export_loads_quietly_and_exactly(arch, tmp_path, caplog):
    # Their features models have no conv_head / bn2: those tensors are dropped before
    # loading, so timm's "Unexpected keys" warning never reaches the user.
    import logging

    from grmc_plugin.depth import build_encoder

    src = timm.create_model(arch, num_classes=0)
    torch.nn.init.normal_(next(iter(src.parameters())))  # not timm's default init: the copy must be real
    export_encoder(src, tmp_path / "enc.safetensors", arch=arch)
    with caplog.at_level(logging.INFO, logger="timm"):
        encoder, resolved, info = build_encoder(str(tmp_path / "enc.safetensors"), features_only=True)
    assert resolved == arch and not [r for r in caplog.records if "Unexpected" in r.getMessage()]
    own = src.state_dict()
    feats = encoder.state_dict()
    assert feats and all(torch.equal(v, own[k]) for k, v in feats.items())
