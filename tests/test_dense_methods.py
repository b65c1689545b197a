"""The dense pretraining methods (densecl, vicregl, detcon) and the feature maps they read from any timm encoder."""

from __future__ import annotations

import csv
import math
import re

import numpy as np
import pytest
import timm
import torch
from torch import nn

from grmc_plugin.cli import main
from grmc_plugin.errors import CheckpointError, ConfigError
from grmc_plugin.methods import DenseCL, DetConS, VICRegL
from grmc_plugin.methods.base import method_arguments
from grmc_plugin.methods.dense import feature_grid, features_and_pooled, spatial_features
from grmc_plugin.methods.detcon import KMeansMasks, region_weights, sample_region_ids
from grmc_plugin.registry import get_method, list_methods
from helpers import params, small_images

CLASSES = {"densecl": DenseCL, "vicregl": VICRegL, "detcon": DetConS}
TINY = dict(arch="resnet18", input_size=(48, 48), batch_size=8)  # ResNet-18 gives a 2 x 2 map at 48 x 48
HEADS = {
    "densecl": dict(queue_size=64, proj_hidden_dim=64, proj_out_dim=32),
    "vicregl": dict(proj_hidden_dim=128, proj_out_dim=128, local_proj_dim=32),
    "detcon": dict(proj_hidden_dim=64, proj_out_dim=32),
}


def tiny(name, **kw):
    return CLASSES[name](**{**TINY, **HEADS[name], **kw})


@pytest.fixture(scope="module")
def images(photos):
    return small_images(photos, n=8, size=48)


def _banks(model):
    return [c.memory_bank for c in (model.criterion, model.dense_criterion)] if isinstance(model, DenseCL) else []


# ------------------------------------------------------------------------------ registry


def test_the_methods_are_registered_and_listed(capsys):
    for name, cls in CLASSES.items():
        assert get_method(name) is cls and cls.method_name == name and cls.requires_training
    assert set(CLASSES) <= set(list_methods())
    assert main(["methods"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in CLASSES)


def test_densecl_takes_the_shared_moco_settings_and_defaults():
    from grmc_plugin.experiments.method_view import method_view
    from grmc_plugin.methods import MoCoBase

    for key in ("queue_size", "key_momentum", "bn_splits", "proj_batch_norm", "temperature", "momentum_schedule"):
        assert method_view("densecl").takes(key)
    ours, moco = method_arguments(DenseCL), method_arguments(MoCoBase)
    assert all(ours[k] == v for k, v in moco.items())  # the same MoCo settings as grmc and moco
    from grmc_plugin.methods import MoCoV2

    # and moco's augmentation arguments, declared once in MoCoV2, with their defaults
    assert issubclass(DenseCL, MoCoV2) and all(ours[k] == v for k, v in method_arguments(MoCoV2).items())
    assert method_view("detcon").takes("proj_batch_norm") and not method_view("vicregl").takes("queue_size")
    # with the paper's MoCo v2 settings the global head is lightly's DenseCLProjectionHead, layer for layer
    from lightly.models.modules import DenseCLProjectionHead

    model = tiny("densecl", proj_batch_norm=False)
    reference = DenseCLProjectionHead(512, 64, 32)
    assert [type(m) for m in model.projection_head.modules()][1:] == [type(m) for m in reference.modules()][1:]
    assert {k: v.shape for k, v in model.projection_head.state_dict().items()} == {
        k: v.shape for k, v in reference.state_dict().items()}


# ------------------------------------------------------------------------------ (a) training


def _first_conv_grad(model):
    grad = model.backbone.conv1.weight.grad
    return 0.0 if grad is None else float(grad.abs().sum())


@pytest.mark.parametrize("name", sorted(CLASSES))
@pytest.mark.slow
def test_loss_falls_when_overfitting_a_fixed_batch_and_the_encoder_learns(name, images):
    torch.manual_seed(0)
    model = tiny(name)
    batch = model.collate_fn()(images)
    # DenseCL against its initial banks: enqueued copies of the same 8 images would be negatives of themselves
    banks = [bank.bank.clone() for bank in _banks(model)]
    before = params(model.backbone)
    optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.05, momentum=0.9)
    losses = []
    for step in range(15):  # the last 5 losses' mean, over the first: densecl 0.07, detcon 0.27, vicregl 0.62
        loss = model.training_step(batch, step)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        for bank, saved in zip(_banks(model), banks):
            bank.bank.copy_(saved)
    assert all(math.isfinite(v) for v in losses)
    assert np.mean(losses[-5:]) < 0.75 * losses[0], losses
    # the gradient reaches the stem (no weight decay here: only gradients move the weights)
    assert _first_conv_grad(model) > 0
    assert all(not torch.equal(a, b) for a, b in zip(before, params(model.backbone)) if a.ndim == 4)


@pytest.mark.parametrize("name, kwargs, dense_head", [
    ("densecl", {"dense_weight": 1.0}, "dense_head"),
    ("vicregl", {"alpha": 0.0}, "local_projection_head"),
    ("detcon", {}, "projection_head"),
])
def test_the_dense_term_alone_trains_the_encoder(name, kwargs, dense_head, images):
    torch.manual_seed(0)
    model = tiny(name, **kwargs)
    model.training_step(model.collate_fn()(images), 0).backward()
    assert _first_conv_grad(model) > 0
    assert all(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in getattr(model, dense_head).parameters()
               if p.ndim == 2)


def test_densecl_pairs_each_query_location_with_its_most_similar_key_location(images):
    torch.manual_seed(0)
    model = tiny("densecl", proj_batch_norm=False)
    query, key = model.collate_fn()(images)
    with torch.no_grad():
        _, q_loc, _ = model.encode_query(query)
        _, k_loc, k_dense = model.encode_key(key)
    assert q_loc.shape == (8, 4, 512) and k_dense.shape == (8, 4, 32)  # 2 x 2 locations of 512 channels
    from lightly.models.utils import select_most_similar

    chosen = select_most_similar(q_loc, k_loc, k_dense)
    sims = torch.einsum("bnc,bmc->bnm", nn.functional.normalize(q_loc, dim=-1), nn.functional.normalize(k_loc, dim=-1))
    best = k_dense.gather(1, sims.argmax(-1, keepdim=True).expand(-1, -1, 32))
    assert torch.equal(chosen, best)


def test_vicregl_grids_have_one_image_position_per_map_location(images):
    model = tiny("vicregl", n_local_views=2, input_size=(64, 96))
    views, grids, local_views, local_grids = model.collate_fn()(images[:2])
    assert views.shape == (2, 2, 3, 64, 96) and grids.shape == (2, 2, 2, 3, 2)  # ResNet-18: a 2 x 3 map
    assert local_views.shape[:2] == (2, 2) and local_grids.shape[-1] == 2
    with torch.no_grad():
        z, z_local = model.encode(views[0])
    assert z_local.shape[1:3] == grids.shape[2:4]
    # columns run left to right in x, rows top to bottom in y (a flip reverses one of them)
    dx = grids[..., 1:, 0] - grids[..., :-1, 0]
    dy = grids[..., 1:, :, 1] - grids[..., :-1, :, 1]
    assert bool(((dx > 0).all(-1) | (dx < 0).all(-1)).all()) and bool((dy > 0).all())


@pytest.mark.parametrize("flip", [False, True])
def test_vicregl_grid_points_are_the_crop_cells_centres_and_flip_with_the_view(flip):
    from PIL import Image

    from grmc_plugin.methods.vicregl import GridCropAndFlip

    image = np.zeros((32, 48, 3), np.uint8)
    image[:, :16] = 255  # a white left third
    crop = GridCropAndFlip((32, 48), (2, 3), scale=(1.0, 1.0), hf_prob=float(flip))
    crop.resized_crop.get_params = lambda *_: (0, 0, 32, 48)  # (top, left, h, w): the whole image, not a draw
    view, grid = crop(Image.fromarray(image))
    columns = [8.0, 24.0, 40.0]  # cells 16 px wide and 16 px tall
    assert grid[0, :, 0].tolist() == (columns[::-1] if flip else columns) and grid[:, 0, 1].tolist() == [8.0, 24.0]
    left_is_white = np.asarray(view)[:, :16].mean() > 200
    assert left_is_white != flip  # the grid's first column is where the view's first column came from


def test_detcon_masks_are_computed_from_the_image_and_shared_by_both_views():
    image = np.zeros((60, 80, 3), np.uint8)
    image[:30] = (200, 40, 40)  # a red top half over a black bottom half
    labels = KMeansMasks(grid=(2, 2), spatial_weight=0.5)(image)
    assert torch.equal(labels, KMeansMasks(grid=(2, 2), spatial_weight=0.5)(image))  # no random initialization
    top, bottom = set(labels[:30].unique().tolist()), set(labels[30:].unique().tolist())
    assert not top & bottom  # no segment crosses the colour edge
    model = tiny("detcon", mask_grid=(2, 2), min_scale=1.0, hflip_prob=0.0)  # whole-image views: every region
    (_, mask0), (_, mask1) = model.views(image)
    assert set(mask0.unique().tolist()) == set(mask1.unique().tolist()) == set(labels.unique().tolist())
    ids0, ids1 = sample_region_ids(mask0, mask1, 16)
    assert torch.equal(ids0, ids1)
    weights = region_weights(mask0, ids0, (2, 2))
    assert bool((weights.sum((-2, -1)) > 0).all()) and float(weights.max()) <= 1.0  # every sampled region counts
    # the regions of a view partition every map cell
    assert torch.allclose(region_weights(mask0, mask0.unique(), (2, 2)).sum(0), torch.ones(2, 2))


# ------------------------------------------------------------------------------ (b) export


def _perturbed(module):
    with torch.no_grad():
        for i, p in enumerate(module.parameters()):
            p.add_(0.01 * (i + 1))  # unlike any fresh initialization: a load cannot pass by chance
    return module


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_the_export_loads_in_timm_and_gives_the_backbones_features(name, tmp_path):
    model = tiny(name)
    backbone = _perturbed(model.backbone).eval()
    file = model.export(tmp_path / "encoder.safetensors")
    directory = model.export(tmp_path / "encoder")
    x = torch.rand(2, 3, 48, 48)
    with torch.no_grad():
        dense, pooled = features_and_pooled(backbone, x)
    for loaded in (timm.create_model("resnet18", pretrained=True, pretrained_cfg_overlay=dict(file=str(file),
                                                                                             num_classes=0)),
                   timm.create_model(f"local-dir:{directory}", pretrained=True)):
        loaded.eval()
        with torch.no_grad():
            assert torch.equal(loaded(x), pooled)
            assert torch.equal(spatial_features(loaded, x), dense)
    assert not torch.equal(timm.create_model("resnet18", num_classes=0).eval()(x), pooled)


# ------------------------------------------------------------------------------ (c) bad values
BAD = {
    "densecl": {"dense_weight": 1.5, "min_scale": 0, "cj_prob": 2, "cj_strength": -1, "cj_bright": -1,
                "cj_contrast": "x", "cj_sat": -0.5, "cj_hue": 0.6, "random_gray_scale": 2, "gaussian_blur": -1,
                "sigmas": [2.0, 1.0], "hflip_prob": 1.5, "keep_aspect": "yes"},
    "vicregl": {"proj_hidden_dim": 0, "proj_out_dim": 2.5, "local_proj_dim": -1, "alpha": 1.5, "lambda_param": -1,
                "mu_param": math.inf, "nu_param": "x", "num_matches": [20], "n_local_views": -1,
                "global_crop_scale": [0.5, 2], "local_crop_scale": [0, 0.2], "cj_prob": 2, "cj_strength": 3,
                "random_gray_scale": -1, "gaussian_blur": 2, "solarize_prob": 2, "hflip_prob": 2},
    "detcon": {"proj_hidden_dim": 0, "proj_out_dim": 2.5, "proj_batch_norm": 1, "temperature": 0, "num_masks": 0,
               "mask_method": "felzenszwalb", "mask_grid": [1, 1], "mask_spatial_weight": 0, "min_scale": 1.5,
               "cj_prob": 2, "cj_strength": -1, "random_gray_scale": 2, "gaussian_blur_t1": 2,
               "gaussian_blur_t2": -0.5, "hflip_prob": 2, "keep_aspect": "yes"},
}
# rules between values, each with the key its message names
TIED = [
    ("densecl", {"cj_strength": 2.0, "cj_hue": 0.3}, "cj_strength x cj_hue"),
    ("densecl", {"queue_size": 100}, "queue_size"),  # MoCoBase's: a multiple of the batch
    ("vicregl", {"num_matches": [20, 0]}, "num_matches"),
    ("detcon", {"mask_grid": [16, 16]}, "mask_grid"),
    ("detcon", {"batch_size": 1, "num_masks": 1}, "proj_batch_norm"),
]


def _own_arguments(cls):
    """The arguments beyond the shared base's (MoCoBase's or PretrainMethod's): densecl's include the
    MoCo v2 augmentation it inherits from moco, whose rules must reach it too."""
    from grmc_plugin.methods import MoCoBase, PretrainMethod

    base = MoCoBase if issubclass(cls, MoCoBase) else PretrainMethod
    return [n for n in method_arguments(cls) if n not in method_arguments(base)]


def test_every_new_argument_has_a_bad_value_below():
    for name, cls in CLASSES.items():
        assert sorted(_own_arguments(cls)) == sorted(BAD[name]), name


@pytest.mark.parametrize("name, key, value", [(n, k, v) for n, bad in BAD.items() for k, v in bad.items()])
def test_a_bad_value_is_one_line_naming_the_key(name, key, value):
    cls = CLASSES[name]
    args = {**method_arguments(cls), **TINY, **HEADS[name], key: value}
    cls.check_arguments({**method_arguments(cls), **TINY, **HEADS[name]})  # the rest is fine
    with pytest.raises(ConfigError) as err:
        cls.check_arguments(args)
    message = str(err.value)
    assert key in message and "\n" not in message, message


@pytest.mark.parametrize("name, values, key", TIED)
def test_a_bad_combination_is_one_line_naming_the_key(name, values, key):
    cls = CLASSES[name]
    with pytest.raises(ConfigError, match=re.escape(key)) as err:
        cls.check_arguments({**method_arguments(cls), **TINY, **HEADS[name], **values})
    assert "\n" not in str(err.value)


def test_the_constructor_checks_before_building_anything():
    with pytest.raises(ConfigError, match="dense_weight must be a number in"):
        DenseCL(**TINY, dense_weight=2)
    with pytest.raises(ConfigError, match="mask_method"):
        DetConS(**TINY, mask_method="slic")


# ------------------------------------------------------------------------------ (d) feature maps
def _tiny_swin(size):
    return timm.create_model("swin_tiny_patch4_window7_224", num_classes=0, img_size=size, window_size=4,
                             embed_dim=24, depths=(1, 1, 1, 1), num_heads=(1, 1, 1, 1))


def test_spatial_features_of_a_cnn_is_its_last_map():
    cnn = timm.create_model("resnet18", num_classes=0).eval()
    x = torch.rand(2, 3, 48, 64)
    with torch.no_grad():
        dense, pooled = features_and_pooled(cnn, x)
        assert torch.equal(dense, cnn.forward_features(x)) and dense.shape == (2, 512, 2, 2)
        assert torch.allclose(pooled, cnn(x)) and torch.allclose(pooled, dense.mean((-2, -1)))


def test_spatial_features_of_an_nhwc_swin_is_channels_first():
    swin = _tiny_swin((32, 64)).eval()
    x = torch.rand(2, 3, 32, 64)
    with torch.no_grad():
        nhwc = swin.forward_features(x)
        dense, pooled = features_and_pooled(swin, x)
    assert swin.output_fmt == "NHWC" and nhwc.shape == (2, 1, 2, 192)
    assert dense.shape == (2, 192, 1, 2) and torch.equal(dense, nhwc.permute(0, 3, 1, 2))
    assert torch.allclose(pooled, swin(x))


@pytest.mark.parametrize("reg_tokens", [0, 4])
def test_spatial_features_of_a_vit_drops_prefix_tokens_and_keeps_a_non_square_grid(reg_tokens):
    vit = timm.create_model("vit_tiny_patch16_224", num_classes=0, img_size=(48, 64), depth=1,
                            reg_tokens=reg_tokens).eval()
    x = torch.rand(2, 3, 48, 64)
    with torch.no_grad():
        tokens = vit.forward_features(x)
        dense = spatial_features(vit, x)
    prefix = vit.num_prefix_tokens
    assert prefix == 1 + reg_tokens and tokens.shape == (2, prefix + 12, 192) and dense.shape == (2, 192, 3, 4)
    for i, j in ((0, 0), (0, 3), (2, 1)):  # patch (i, j) is token prefix + 4 i + j: row-major
        assert torch.equal(dense[:, :, i, j], tokens[:, prefix + 4 * i + j])
    assert feature_grid(vit, (48, 64)) == (192, 3, 4)


class _Stub(nn.Module):
    def __init__(self, out, **attrs):
        super().__init__()
        self.out = out
        self.conv = nn.Conv2d(3, 4, 1)
        self.__dict__.update(attrs)

    def forward_features(self, x):
        return self.out(x)

    def forward_head(self, x):
        return x


@pytest.mark.parametrize("stub, match", [
    (_Stub(lambda x: [x, x]), "returns list, not one feature map"),  # CoaT, CrossViT: several maps
    (_Stub(lambda x: torch.zeros(x.shape[0], 1, 8)), "form no patch grid"),  # PiT: the class token alone
    (_Stub(lambda x: torch.zeros(x.shape[0], 8, 8), num_prefix_tokens=1), "7 tokens of a 48x64 input form no"),
    (_Stub(lambda x: torch.zeros(x.shape[0], 8)), r"returns shape \(1, 8\), no spatial map"),
    (nn.Conv2d(3, 4, 1), "not a timm model"),
])
def test_an_encoder_without_a_map_is_one_line(stub, match):
    with pytest.raises(ConfigError, match=match) as err:
        feature_grid(stub, (48, 64))
    assert "\n" not in str(err.value)


def test_a_vit_built_for_another_size_is_one_line_at_construction():
    with pytest.raises(ConfigError, match="cannot encode a 48x64 input_size") as err:
        DetConS(arch="vit_tiny_patch16_224", input_size=(48, 64), batch_size=2, proj_hidden_dim=8, proj_out_dim=8)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name", sorted(CLASSES))
@pytest.mark.slow
def test_a_vit_backbone_trains(name, images):
    torch.manual_seed(0)
    model = CLASSES[name](**HEADS[name], arch="vit_tiny_patch16_224", input_size=(224, 224), batch_size=2)
    loss = model.training_step(model.collate_fn()(images[:2]), 0)
    loss.backward()
    assert math.isfinite(float(loss)) and float(model.backbone.patch_embed.proj.weight.grad.abs().sum()) > 0


# ------------------------------------------------------------------------------ Lightning, checkpoints, CLI
def _cli_args(name, run, data):
    args = ["--method", name, "--arch", "resnet18", "--input-size", "48", "48", "--batch-size", "4", "--device",
            "cpu", "--num-workers", "0", "--no-progress", "--run-dir", str(run), "--set", "trainer.log_every_n_steps=1",
            *[f"--set=model.{k}={v}" for k, v in HEADS[name].items() if k != "queue_size"]]
    if name == "densecl":
        args += ["--queue-size", "16"]
    return args + (["--data", str(data)] if data else ["--set", "data.synthetic_images=8"])


@pytest.mark.parametrize("name", sorted(CLASSES))
@pytest.mark.slow
def test_cli_pretrain_with_the_probe_then_finetune_the_export(name, image_folder, tmp_path, capsys):
    run = tmp_path / "pretrain"
    rc = main(["pretrain", *_cli_args(name, run, image_folder), "--max-steps", "2", "--set", "probe.data=synthetic",
               "--set", "probe.every_n_steps=1", "--set", "probe.num_train=4", "--set", "probe.num_val=2"])
    assert rc == 0, capsys.readouterr().err
    rows = list(csv.DictReader((run / "logs" / "version_0" / "metrics.csv").open()))
    assert [int(r["step"]) for r in rows if r.get("probe/d1")] == [0, 1, 2]
    assert all(math.isfinite(float(r["train/loss"])) for r in rows if r.get("train/loss"))
    rc = main(["finetune", "--encoder", str(run / "encoder.safetensors"), "--head", "fcrn", "--num-labels", "4",
               "--input-size", "48", "48", "--batch-size", "4", "--max-steps", "1", "--device", "cpu", "--no-progress",
               "--run-dir", str(tmp_path / "finetune"), "--set", "data.synthetic_images=8",
               "--set", "data.num_workers=0"])
    assert rc == 0, capsys.readouterr().err
    ckpt = torch.load(tmp_path / "finetune" / "checkpoints" / "last.ckpt", weights_only=True)
    exported = timm.create_model("resnet18", pretrained=True, pretrained_cfg_overlay=dict(
        file=str(run / "encoder.safetensors"), num_classes=0)).state_dict()
    trained = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    assert all(torch.equal(trained[f"backbone.{k}"], v) for k, v in exported.items())
    assert ckpt["global_step"] == 1


@pytest.mark.slow
def test_densecl_resumes_with_both_banks(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["pretrain", *_cli_args("densecl", run, None), "--max-steps", "1"]) == 0
    first = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert first["grmc_dense_queue"]["ptr"] == 0  # 4 images x 2 x 2 locations fill all 16 slots, and wrap
    model = tiny("densecl", queue_size=16, batch_size=4)
    model.on_load_checkpoint(first)
    assert torch.equal(model.dense_queue, first["grmc_dense_queue"]["bank"])
    assert torch.equal(model.queue, first["grmc_queue"]["bank"]) and model.queue_ptr == 4
    assert main(["pretrain", *_cli_args("densecl", run, None), "--max-steps", "2", "--resume"]) == 0
    second = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert second["global_step"] == 2 and second["grmc_queue"]["ptr"] == 8
    assert not torch.equal(second["grmc_dense_queue"]["bank"], first["grmc_dense_queue"]["bank"])
    del first["grmc_dense_queue"]
    with pytest.raises(CheckpointError, match="grmc_dense_queue"):
        model.on_load_checkpoint(first)


def test_detcon_pools_each_region_as_the_weighted_mean_of_its_map_cells():
    torch.manual_seed(0)
    model = tiny("detcon").eval()  # BatchNorm on running statistics: one region's embedding is its own
    x = torch.rand(2, 3, 48, 48)
    weights = torch.rand(2, 3, 2, 2)
    weights[:, 0] = torch.tensor([[1.0, 0.0], [0.0, 0.0]])  # region 0: the top-left cell alone
    with torch.no_grad():
        dense = spatial_features(model.backbone, x)
        expected = torch.einsum("bmhw,bchw->bmc", weights, dense) / weights.sum((-2, -1))[..., None]
        z = model(x, weights)
        assert torch.allclose(z, model.projection_head(expected.reshape(6, -1)).reshape(2, 3, -1), atol=1e-5)
        assert torch.allclose(z[:, 0], model.projection_head(dense[:, :, 0, 0]), atol=1e-5)
