import warnings
from functools import lru_cache

import numpy as np
import pytest
import timm
import torch
from torch import nn

from grmc_plugin.depth import (
    DepthHead,
    DepthModel,
    DepthNet,
    FCRNHead,
    build_encoder,
    create_head,
    get_head,
    list_heads,
    predict_depth,
    register_head,
)
from grmc_plugin.errors import ConfigError, EncoderLoadError
from grmc_plugin.export import export_encoder



ARCHS = ["densenet161", "resnet50", "convnext_atto", "efficientnet_b0", "mobilenetv3_small_100", "regnetx_002"]


@lru_cache(maxsize=None)
def _encoder(arch):
    torch.manual_seed(0)
    return build_encoder("random", arch, features_only=True)[0]


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.slow
def test_heads_shape_and_derived_channels(arch):
    enc = _encoder(arch)
    channels = enc.feature_info.channels()
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        feats = enc((x - 0.45) / 0.225)
        for name in ("densedepth", "fcrn"):
            head = create_head(name, enc.feature_info, decoder_width=0.5).eval()
            out = head(feats, (32, 32))
            assert out.shape == (2, 1, 32, 32), (arch, name)
            assert torch.isfinite(out).all()
            if name == "densedepth":
                assert head.conv_in.in_channels == channels[-1]
                assert head.conv_in.out_channels == int(channels[-1] * 0.5)
                assert len(head.up) == len(channels) - 1
                # each block concatenates the matching skip, deepest first
                skips = [b.conv_a.in_channels - w for b, w in zip(head.up, [head.conv_in.out_channels] + [b.conv_b.out_channels for b in head.up][:-1])]
                assert skips == list(reversed(channels[:-1]))
            else:
                assert head.conv_in[0].in_channels == channels[-1]
                assert len(head.up) == 4
                assert head.conv_out.in_channels == int(channels[-1] * 0.5) // 16


@pytest.mark.parametrize("head", ["densedepth", "fcrn"])
def test_depthnet_odd_sizes_and_metres(head):
    net = DepthNet(_encoder("convnext_atto"), head=head).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 70, 98))
    assert out.shape == (1, 1, 35, 49)
    if head == "densedepth":
        # DenseDepth's inverse target y=1000/cm is turned into metres: 10 / y
        raw = net.forward_raw(torch.rand(1, 3, 64, 64))
        assert torch.allclose(net.to_metres(torch.tensor([1.0, 10.0, 100.0])), torch.tensor([10.0, 1.0, 0.1]))
        assert net.output_kind == "inverse" and raw.shape == (1, 1, 32, 32)
    else:
        assert net.output_kind == "metric"


def test_normalization_uses_encoder_cfg():
    enc = timm.create_model("resnet18", features_only=True)
    net = DepthNet(enc, head="fcrn")
    assert torch.allclose(net.mean.flatten(), torch.tensor(enc.pretrained_cfg["mean"]))
    assert torch.allclose(net.std.flatten(), torch.tensor(enc.pretrained_cfg["std"]))
    assert "mean" not in net.state_dict()


def test_he_init_decoder():
    head = FCRNHead(_encoder("resnet18").feature_info)
    w = head.up[0].upper[0].weight.detach()  # 5x5 conv, fan_out = out * 25
    expected = (2.0 / (w.shape[0] * 25)) ** 0.5
    assert abs(float(w.std()) - expected) / expected < 0.05
    assert float(head.conv_out.bias.detach().abs().max()) == 0.0


class RampHead(DepthHead):
    """Third-party head: metric output = column index + 1, independent of the image."""

    def __init__(self, feature_info, scale: float = 1.0):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(scale))

    def forward(self, features, output_size):
        b = features[-1].shape[0]
        h, w = output_size
        ramp = torch.arange(1, w + 1, dtype=torch.float32).expand(b, 1, h, w)
        return ramp * self.scale


def test_third_party_head_and_flip_tta():
    register_head("test_ramp")(RampHead)
    assert "test_ramp" in list_heads() and {"densedepth", "fcrn"} <= set(list_heads())
    assert get_head("test_ramp") is RampHead
    # decoder_width is dropped for a head that does not take it
    net = DepthNet(_encoder("resnet18"), head="test_ramp", decoder_width=0.5).eval()
    x = torch.rand(1, 3, 64, 64)
    plain = net.predict(x, flip_tta=False)
    assert torch.equal(plain[0, 0, 0], torch.arange(1.0, 33.0))
    # mean of the ramp and the un-flipped prediction of the flipped image: constant (w+1)/2
    tta = net.predict(x, flip_tta=True)
    assert torch.allclose(tta, torch.full_like(tta, 16.5))
    big = predict_depth(net, (np.random.default_rng(0).random((40, 50, 3)) * 255).astype(np.uint8), flip_tta=False)
    assert big.shape == (40, 50) and big.dtype == np.float32
    with pytest.raises(ValueError, match="already registered"):
        register_head("fcrn")(RampHead)
    with pytest.raises(ConfigError, match="unknown depth head"):
        get_head("nope")


def _batch(seed=0, n=2, size=64):
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(n, 3, size, size, generator=g)
    yy = torch.linspace(1.0, 6.0, size).view(1, 1, size, 1)
    depth = (yy + 2.0 * image[:, :1]).expand(n, 1, size, size).contiguous()
    mask = torch.rand(n, 1, size, size, generator=g) > 0.1
    return {"image": image, "depth": depth, "mask": mask}


@pytest.mark.parametrize("head", ["densedepth", "fcrn"])
@pytest.mark.slow
def test_both_heads_train(head):
    torch.manual_seed(0)
    model = DepthModel(encoder="random", arch="resnet18", head=head, lr=1e-3)
    opt = model.configure_optimizers()
    batch = _batch(size=48)
    losses = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log outside a Trainer
        for _ in range(6):
            opt.zero_grad()
            loss = model.training_step(batch, 0)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses


def _export(tmp_path, arch="resnet18", name="enc.safetensors"):
    torch.manual_seed(1)
    src = timm.create_model(arch, num_classes=0)
    path = export_encoder(src, tmp_path / name, arch=arch, metadata={"method": "grmc"})
    return src, path


@pytest.mark.parametrize("layout", ["enc.safetensors", "enc_dir"])
@pytest.mark.slow
def test_build_encoder_from_export(tmp_path, layout):
    src, path = _export(tmp_path, name=layout)
    enc, arch, info = build_encoder(str(path), features_only=True)
    assert arch == "resnet18" and info["init"] == "export" and info["metadata"]["method"] == "grmc"
    ref = src.state_dict()
    got = enc.state_dict()
    assert len(got) > 50
    for k, v in got.items():
        assert torch.equal(v, ref[k]), k
    with pytest.raises(EncoderLoadError, match="resnet34"):
        build_encoder(str(path), "resnet34")
    with pytest.raises(EncoderLoadError, match="missing.safetensors"):
        build_encoder(str(tmp_path / "missing.safetensors"))


@pytest.mark.slow
def test_build_encoder_imagenet_file(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(2)
    full = timm.create_model("resnet18")  # with its classifier, like timm's own files
    file = tmp_path / "resnet18_in1k.safetensors"
    save_file({k: v.contiguous() for k, v in full.state_dict().items()}, str(file))
    enc, arch, info = build_encoder(f"imagenet:{file}", "resnet18", features_only=True)
    assert info["init"] == "imagenet" and arch == "resnet18"
    ref = full.state_dict()
    for k, v in enc.state_dict().items():
        assert torch.equal(v, ref[k]), k
    # a .pth state dict goes through torch.load(weights_only=True)
    pth = tmp_path / "resnet18.pth"
    torch.save(full.state_dict(), pth)
    enc2, _, _ = build_encoder(f"imagenet:{pth}", "resnet18", features_only=True)
    assert torch.equal(enc2.state_dict()["conv1.weight"], ref["conv1.weight"])
    with pytest.raises(EncoderLoadError, match="nowhere.safetensors"):
        build_encoder(f"imagenet:{tmp_path / 'nowhere.safetensors'}", "resnet18")
    with pytest.raises(EncoderLoadError, match="resnet34"):
        build_encoder(f"imagenet:{file}", "resnet34")  # wrong architecture: missing/misshapen tensors
    with pytest.raises(ConfigError, match="architecture"):
        build_encoder(f"imagenet:{file}", None)
    # timm loads features_only weights non-strictly; a truncated file must still fail
    part = tmp_path / "part.safetensors"
    save_file({k: v.contiguous() for k, v in full.state_dict().items() if not k.startswith("layer4")}, str(part))
    with pytest.raises(EncoderLoadError, match="layer4"):
        build_encoder(f"imagenet:{part}", "resnet18", features_only=True)


def test_random_init_is_he():
    enc, arch, info = build_encoder("random", "resnet18", features_only=True)
    w = enc.layer1[0].conv1.weight
    expected = (2.0 / (w.shape[0] * 9)) ** 0.5
    assert info == {"init": "random", "source": None, "arch": "resnet18", "taps": "timm"}
    assert abs(float(w.std()) - expected) / expected < 0.1
    with pytest.raises(ConfigError, match="unknown timm architecture"):
        build_encoder("random", "not_a_model")


@pytest.mark.slow
def test_checkpoint_round_trip(tmp_path):
    import pytorch_lightning as pl

    _, path = _export(tmp_path)
    model = DepthModel(encoder=str(path), head="fcrn")
    assert model.hparams.arch is None and model.arch == "resnet18"
    data = [{k: v[i] for k, v in _batch(3).items()} for i in range(2)]
    loader = torch.utils.data.DataLoader(data, batch_size=2)
    trainer = pl.Trainer(
        max_steps=1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    )
    trainer.fit(model, loader, val_dataloaders=loader)
    for key in ("train/loss", "val/loss", "val/d1", "val/rel", "val/rms"):
        assert key in trainer.callback_metrics, key
    assert 0.0 <= float(trainer.callback_metrics["val/d1"]) <= 1.0
    ckpt = tmp_path / "depth.ckpt"
    trainer.save_checkpoint(ckpt)
    path.unlink()  # the checkpoint must not need the encoder file
    loaded = DepthModel.load_from_checkpoint(ckpt, weights_only=True)
    assert loaded.hparams.encoder == "random"
    assert loaded.hparams.encoder_source == str(path) and loaded.hparams.arch == "resnet18"
    model.eval(), loaded.eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(model(x), loaded(x))


def test_frozen_encoder_protocol_trains_only_the_head_and_adapts_bn_statistics():
    torch.manual_seed(0)
    model = DepthModel(encoder="random", arch="resnet18", head="densedepth", lr=1e-3, freeze_encoder=True)
    enc_params = {k: v.clone() for k, v in model.net.encoder.named_parameters()}
    head_params = {k: v.clone() for k, v in model.net.head.named_parameters()}
    bn_stats = {k: v.clone() for k, v in model.net.encoder.state_dict().items() if "running_mean" in k}
    opt = model.configure_optimizers()
    assert {id(p) for g in opt.param_groups for p in g["params"]} == {id(p) for p in model.net.head.parameters()}
    batch = {"image": torch.rand(2, 3, 64, 64), "depth": torch.rand(2, 1, 64, 64) * 4 + 0.5}
    batch["mask"] = batch["depth"] > 0
    model.train()
    for _ in range(2):
        loss, _ = model._loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(torch.equal(v, dict(model.net.encoder.named_parameters())[k]) for k, v in enc_params.items())
    assert any(not torch.equal(v, dict(model.net.head.named_parameters())[k]) for k, v in head_params.items())
    now = model.net.encoder.state_dict()
    assert any(not torch.equal(v, now[k]) for k, v in bn_stats.items())
    with pytest.raises(ConfigError, match="freeze_encoder"):
        DepthModel(encoder="random", arch="resnet18", freeze_encoder="yes")


@pytest.mark.parametrize("arch, kwargs", [
    ("swin_tiny_patch4_window7_224", dict(img_size=64, window_size=2)),  # NHWC features
    ("vit_tiny_patch16_224", dict(img_size=64)),                        # three levels at one stride
    ("convnext_atto", {}),
    ("efficientnet_b0", {}),
    ("densenet121", {}),
])
@pytest.mark.parametrize("head", ["densedepth", "fcrn"])
@pytest.mark.slow
def test_heads_on_every_encoder_family(arch, kwargs, head):
    import timm

    from grmc_plugin.depth import DepthNet

    encoder = timm.create_model(arch, features_only=True, pretrained=False, **kwargs)
    net = DepthNet(encoder, head=head)
    assert net.channels_last_features == arch.startswith("swin")
    out = net(torch.rand(2, 3, 64, 64))
    assert out.shape == (2, 1, 32, 32) and torch.isfinite(out).all()
    out.mean().backward()  # the head and the encoder both get gradients
    assert all(p.grad is not None for p in net.head.parameters())


@pytest.mark.slow
def test_validation_batches_without_ground_truth_are_counted_and_reported_once():
    import pytorch_lightning as pl

    model = DepthModel(encoder="random", arch="resnet18", head="fcrn")
    valid = [{k: v[i] for k, v in _batch(3, size=32).items()} for i in range(2)]
    empty = [dict(sample, mask=torch.zeros_like(sample["mask"])) for sample in valid]
    val = torch.utils.data.DataLoader(valid + empty + empty, batch_size=2)  # 3 batches, 2 unscorable
    trainer = pl.Trainer(max_steps=2, val_check_interval=1, check_val_every_n_epoch=None, accelerator="cpu",
                         logger=False, enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0)
    with pytest.warns(UserWarning, match="2 of 3 batches have no valid ground-truth") as record:
        trainer.fit(model, torch.utils.data.DataLoader(valid, batch_size=2), val_dataloaders=val)
    assert sum("no valid ground-truth" in str(w.message) for w in record) == 1  # two validations, one warning
    assert 0.0 <= float(trainer.callback_metrics["val/d1"]) <= 1.0  # the scorable batch is still scored


@pytest.mark.slow
def test_densenets_get_densedepths_taps_by_default(tmp_path):
    # The paper's network: DenseDepth's relu0 / pool0 / transition1 / transition2 skips and norm5,
    # about 15.9 M decoder parameters on densenet161; every other encoder keeps timm's feature_info.
    from safetensors.torch import save_file

    from grmc_plugin.depth.encoders import build_encoder
    from grmc_plugin.errors import ConfigError

    model = DepthModel(encoder="random", arch="densenet161", head="densedepth")
    assert model.net.encoder.feature_info.channels() == [96, 96, 192, 384, 2208]
    assert sum(p.numel() for p in model.net.head.parameters()) == pytest.approx(15.93e6, rel=1e-3)
    timm_taps = DepthModel(encoder="random", arch="densenet161", head="densedepth", encoder_taps="timm")
    assert timm_taps.net.encoder.feature_info.channels() == [96, 384, 768, 2112, 2208]
    assert DepthModel(encoder="random", arch="resnet18", head="fcrn").net.encoder.feature_info.channels() == [
        64, 64, 128, 256, 512]
    with pytest.raises(ConfigError, match="not a DenseNet"):
        DepthModel(encoder="random", arch="resnet18", head="fcrn", encoder_taps="densedepth")
    # ImageNet weights land in the same tensors whichever taps read them.
    src = timm.create_model("densenet121", num_classes=0)
    file = tmp_path / "densenet121.safetensors"
    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(file))
    enc, _, _ = build_encoder(f"imagenet:{file}", "densenet121", features_only=True)
    assert enc.feature_info.channels() == [64, 64, 128, 256, 1024]
    own = src.state_dict()
    assert all(torch.equal(v, own[k.replace("features_", "features.", 1)]) for k, v in enc.state_dict().items())
    x = torch.rand(1, 3, 64, 64)
    src.eval(), enc.eval()
    assert torch.allclose(enc(x)[-1], src.forward_features(x), atol=1e-5)  # norm5 is the same map


@pytest.mark.slow
def test_fused_adam_is_the_same_update_in_one_kernel():
    torch.manual_seed(0)
    fused = DepthModel(encoder="random", arch="resnet18", head="fcrn", fused_adam=True)
    loop = DepthModel(encoder="random", arch="resnet18", head="fcrn")
    loop.load_state_dict(fused.state_dict())
    before = [p.detach().clone() for p in loop.parameters()]
    image = torch.rand(2, 3, 64, 64)
    for model in (fused, loop):
        optimizer = model.configure_optimizers()
        assert bool(optimizer.defaults.get("fused")) is (model is fused)
        for _ in range(2):
            optimizer.zero_grad()
            model.net(image).mean().backward()
            optimizer.step()
    assert any(not torch.equal(p, q) for p, q in zip(loop.parameters(), before))  # the step moved the weights
    # the same update up to float rounding; Adam normalizes the step, so a weight whose gradient is
    # rounding noise (near 0) can move by up to lr either way, but those are few and the mean is the
    # same, which another rule (no bias correction, AdamW, another eps) would move
    ours = torch.cat([(p - q).flatten() for p, q in zip(fused.parameters(), before)]).detach()
    theirs = torch.cat([(p - q).flatten() for p, q in zip(loop.parameters(), before)]).detach()
    differ = (ours - theirs).abs()
    assert float((differ > 1e-6).float().mean()) < 0.01
    assert float(differ.mean()) < 0.01 * float(theirs.abs().mean())
    assert fused.hparams.fused_adam is True  # recorded in the checkpoint's hyper-parameters
    with pytest.raises(ConfigError, match="fused_adam"):
        DepthModel(encoder="random", arch="resnet18", head="fcrn", fused_adam="yes")


def test_encoder_lr_scale_gives_the_encoder_its_share_of_the_lr():
    torch.manual_seed(0)
    model = DepthModel(encoder="random", arch="resnet18", head="fcrn", lr=1e-3, encoder_lr_scale=0.1)
    groups = model.configure_optimizers().param_groups
    encoder = {id(p) for p in model.net.encoder.parameters()}
    assert [g["lr"] for g in groups] == [pytest.approx(1e-4), 1e-3]
    assert {id(p) for p in groups[0]["params"]} == encoder  # every encoder weight, and only those
    head = [p for p in model.parameters() if id(p) not in encoder]
    assert head and {id(p) for p in groups[1]["params"]} == {id(p) for p in head}
    # Adam's first step moves each weight by ~lr: the encoder's 10x less than the head's
    optimizer = model.configure_optimizers()
    before = {id(p): p.detach().clone() for p in model.parameters()}
    model.net(torch.rand(2, 3, 64, 64)).mean().backward()
    optimizer.step()
    step = {id(p): float((p - before[id(p)]).abs().max()) for p in model.parameters()}
    assert max(step[i] for i in encoder) == pytest.approx(1e-4, rel=0.01)
    assert max(step[id(p)] for p in head) == pytest.approx(1e-3, rel=0.01)
    assert model.hparams.encoder_lr_scale == 0.1  # recorded in the checkpoint's hyper-parameters
    one = DepthModel(encoder="random", arch="resnet18", head="fcrn").configure_optimizers()
    assert len(one.param_groups) == 1  # the default keeps the optimizer earlier runs had
    for bad in (0, -1.0, float("nan"), "0.1", True):
        with pytest.raises(ConfigError, match="encoder_lr_scale"):
            DepthModel(encoder="random", arch="resnet18", head="fcrn", encoder_lr_scale=bad)
    with pytest.raises(ConfigError, match="freeze_encoder"):
        DepthModel(encoder="random", arch="resnet18", head="fcrn", encoder_lr_scale=0.5, freeze_encoder=True)


@pytest.mark.slow
def test_cosine_lr_schedule_decays_to_near_zero_at_the_last_step():
    import pytorch_lightning as pl

    class _Lrs(pl.Callback):
        def __init__(self) -> None:
            self.lrs: list[float] = []

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
            self.lrs.append(trainer.optimizers[0].param_groups[0]["lr"])

    samples = [{"image": torch.rand(3, 32, 32), "depth": torch.rand(1, 32, 32) * 5 + 0.5} for _ in range(8)]
    batches = torch.utils.data.DataLoader(samples, batch_size=2)
    seen = {}
    for schedule in ("constant", "cosine"):
        model = DepthModel(encoder="random", arch="resnet18", head="fcrn", lr=1e-3, lr_schedule=schedule)
        lrs = _Lrs()
        pl.Trainer(max_steps=4, accelerator="cpu", logger=False, enable_checkpointing=False,
                   enable_progress_bar=False, enable_model_summary=False, callbacks=[lrs]).fit(model, batches)
        seen[schedule] = lrs.lrs
        assert model.hparams.lr_schedule == schedule  # recorded in the checkpoint's hyper-parameters
    assert seen["constant"] == [1e-3] * 4
    cosine = seen["cosine"]
    assert cosine[0] == pytest.approx(1e-3) and all(a > b for a, b in zip(cosine, cosine[1:]))
    assert 0 < cosine[-1] < 0.2e-3  # the last real update still moves the weights
    with pytest.raises(ConfigError, match="lr_schedule"):
        DepthModel(encoder="random", arch="resnet18", head="fcrn", lr_schedule="step")
