import hashlib
import inspect
import math

import numpy as np
import pytest
import pytorch_lightning as pl
import timm
import torch
from safetensors.torch import save_file
from torch.utils.data import DataLoader

from grmc_plugin import GradMoCo, get_method, list_methods
from grmc_plugin.config import PretrainConfig
from grmc_plugin.depth import build_encoder
from grmc_plugin.errors import CheckpointError, ConfigError, EncoderLoadError
from grmc_plugin.export import read_export_metadata
from grmc_plugin.methods import ExemplarCNN, ImageNetInit, MoCoBase, MoCoV2, RandomInit, RotNet
from grmc_plugin.methods.base import method_arguments
from grmc_plugin.methods.exemplar import hsv_jitter
from grmc_plugin.training import pretrain
from helpers import ListDataset, cpu_trainer, loader_for, params, small_images

CLASSES = {"moco": MoCoV2, "rotation": RotNet, "exemplar": ExemplarCNN, "random": RandomInit, "imagenet": ImageNetInit}
TINY = dict(arch="resnet18", input_size=(32, 32), batch_size=4)
EXTRA = {
    "moco": dict(queue_size=16, proj_hidden_dim=64, proj_out_dim=16),
    "rotation": {},
    "exemplar": dict(num_exemplars=8),
    "random": {},
    "imagenet": {},
}


@pytest.fixture(scope="module")
def imagenet_file(tmp_path_factory):
    """A timm resnet18 state dict *with* its 1000-way classifier, as a user would download it."""
    torch.manual_seed(1)
    model = timm.create_model("resnet18", pretrained=False)
    path = tmp_path_factory.mktemp("weights") / "resnet18.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path))
    return path, {k: v.clone() for k, v in model.state_dict().items()}


@pytest.fixture(scope="module")
def grmc_export(tmp_path_factory):
    return GradMoCo(**TINY, queue_size=16).export(tmp_path_factory.mktemp("grmc") / "grmc.safetensors")


def tiny(name, imagenet_file=None, **kw):
    args = dict(TINY, **EXTRA[name])
    if name == "imagenet":
        args["backbone_weights"] = str(imagenet_file[0])
    args.update(kw)
    return CLASSES[name](**args)


# ------------------------------------------------------------------------------ registry


def test_every_baseline_is_registered_and_listed():
    names = list_methods()
    for name, cls in CLASSES.items():
        assert name in names and get_method(name) is cls and cls.method_name == name
    assert {n for n, c in CLASSES.items() if c.requires_training} == {"moco", "rotation", "exemplar"}


def test_what_the_experiments_ask_of_a_method_goes_through_their_interface(imagenet_file):
    from grmc_plugin.experiments.method_view import method_view

    views = {n: method_view(n) for n in [*CLASSES, "grmc"]}
    assert {n for n, v in views.items() if v.takes("queue_size")} == {"moco", "grmc"}
    # exemplar: one class per image, at most the default 8000
    assert views["exemplar"].dataset_arguments(16) == {"num_exemplars": 16}
    assert views["exemplar"].dataset_arguments(10**5) == {"num_exemplars": 8000} == {
        "num_exemplars": method_arguments(ExemplarCNN)["num_exemplars"]}
    assert all(views[n].dataset_arguments(16) == {} for n in ("moco", "rotation", "random", "imagenet"))
    assert views["exemplar"].images_per_epoch(50688, {}) == 8000 and views["moco"].images_per_epoch(50688, {}) == 50688
    # the depth fine-tuner builds the untrained initializations itself
    assert views["random"].depth_encoder() == views["random"].depth_encoder("w.pth") == "random"
    assert views["imagenet"].depth_encoder(str(imagenet_file[0])) == f"imagenet:{imagenet_file[0]}"
    assert views["imagenet"].depth_encoder(None) is None
    assert all(views[n].depth_encoder("w.pth") is None for n in ("moco", "rotation", "exemplar"))
    build_encoder(views["random"].depth_encoder(), "resnet18")
    build_encoder(views["imagenet"].depth_encoder(str(imagenet_file[0])), "resnet18")
    # the method base carries no benchmark protocol
    from grmc_plugin.methods.base import PretrainMethod

    assert not any(hasattr(PretrainMethod, a) for a in ("uses_queue", "images_per_epoch", "dataset_arguments",
                                                        "depth_encoder"))


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_constructor_arguments_are_yaml_config_keys_and_hparams(name, imagenet_file):
    model = tiny(name, imagenet_file)
    args = method_arguments(CLASSES[name])
    assert set(args) <= set(model.hparams), sorted(set(args) - set(model.hparams))
    for key, default in args.items():
        # plain YAML values: None, bool, number, string, or a list/tuple of numbers
        assert default is None or isinstance(default, (bool, int, float, str, tuple, list)), (key, default)
    cfg = PretrainConfig.from_dict({"method": name, "model": dict(TINY, **EXTRA[name])})
    assert cfg.model["arch"] == "resnet18"


# ------------------------------------------------------------------------------ training


@pytest.mark.parametrize("name", ["moco", "rotation", "exemplar"])
@pytest.mark.slow
def test_trainable_baselines_take_real_steps(name, photos):
    pl.seed_everything(0)
    model = tiny(name)
    images = small_images(photos, n=8)
    data = model.prepare_dataset(ListDataset(images), seed=0)
    before = params(model.query_encoder)
    trainer = cpu_trainer(max_steps=2)
    trainer.fit(model, loader_for(model, [data[i] for i in range(len(data))], shuffle=True))
    assert trainer.global_step == 2
    metrics = trainer.callback_metrics
    assert torch.isfinite(metrics["train/loss"]) and float(metrics["train/loss"]) > 0
    assert "train/lr" in metrics
    if name != "moco":
        assert 0.0 <= float(metrics["train/acc"]) <= 1.0
    assert any(not torch.equal(a, b) for a, b in zip(before, params(model.query_encoder)))


def test_rotation_batches_hold_exact_rotations_of_one_square_crop(photos):
    torch.manual_seed(0)
    model = RotNet(arch="resnet18", input_size=(32, 48), batch_size=3)
    images, labels = model.collate_fn()([photos[0], None, {"rgb": photos[1]}, (photos[2], 0, "f.png")])
    assert images.shape == (12, 3, 32, 32)  # None dropped; side = min(H, W)
    assert labels.tolist() == [0, 1, 2, 3] * 3
    for i in range(3):
        upright = images[4 * i]
        for k in range(4):
            assert torch.equal(images[4 * i + k], torch.rot90(upright, k, dims=(1, 2)))
        # the four copies really differ (a rotation of a photo is not the photo)
        assert not torch.allclose(images[4 * i + 1], upright)
    assert not torch.allclose(images[0], images[4])  # different images, different crops
    # 90 degrees counter-clockwise as displayed: the top row becomes the left column, bottom-up
    torch.testing.assert_close(images[1][:, :, 0], images[0][:, 0, :].flip(-1), rtol=0, atol=0)
    assert model.head.out_features == 4
    assert model.export_metadata()["train_crop"] == [32, 32]


def test_rotation_mlp_head():
    model = RotNet(arch="resnet18", input_size=(32, 32), batch_size=2, head_hidden_dim=16)
    assert [m.__class__.__name__ for m in model.head] == ["Linear", "BatchNorm1d", "ReLU", "Linear"]
    assert model.head[-1].out_features == 4


# ------------------------------------------------------------------------------ moco


def test_moco_key_is_a_second_augmented_view(photos):
    torch.manual_seed(0)
    model = tiny("moco", input_size=(32, 48))
    query, key = model.collate_fn()([photos[0], photos[1], None, {"rgb": photos[2]}, photos[3]])
    assert query.shape == key.shape == (4, 3, 32, 48)
    for q, k in zip(query, key):
        assert (q - k).abs().mean() > 0.05  # independent crops and colour jitter
    # ImageNet-normalized RGB, not a [0, 1] gradient field
    assert float(query.min()) < -0.5
    # the crop's aspect range follows W/H = 1.5, like GRMC's
    crop = model.pair_transform.transform.transforms[0].transform.transforms[0]
    assert tuple(crop.size) == (32, 48)
    assert crop.ratio == pytest.approx((1.5 * 3 / 4, 1.5 * 4 / 3))
    # reproducible from torch's seed alone (lightly's blur uses numpy's RNG, which we seed from torch)
    blurry, views = tiny("moco", input_size=(32, 48), gaussian_blur=1.0), []
    for np_seed in (1, 2):
        np.random.seed(np_seed)
        torch.manual_seed(7)
        views.append(blurry.pair_transform(photos[0]))
    assert all(torch.equal(a, b) for a, b in zip(*views))
    plain = tiny("moco", input_size=(32, 48), keep_aspect=False)
    assert plain.pair_transform.transform.transforms[0].transform.transforms[0].ratio == pytest.approx((3 / 4, 4 / 3))


def test_moco_forward_and_lightly_batch_layout():
    # forward is the query embedding; lightly's ((query, key), targets, filenames)
    # batch gives exactly the loss of the native (query, key) batch.
    torch.manual_seed(3)
    query, key = torch.randn(4, 3, 32, 32), torch.randn(4, 3, 32, 32)
    losses = []
    for batch in ((query, key), ([query, key], torch.zeros(4, dtype=torch.long), [f"{i}.png" for i in range(4)])):
        torch.manual_seed(0)
        model = tiny("moco")
        assert model(query).shape == (4, 16)
        torch.manual_seed(1)
        losses.append(model.training_step(batch, 0))
    assert torch.equal(losses[0], losses[1]) and torch.isfinite(losses[0])


def test_moco_augmentation_defaults_are_lightlys_mocov2():
    from lightly.transforms import MoCoV2Transform

    lightly_defaults = {k: p.default for k, p in inspect.signature(MoCoV2Transform).parameters.items()}
    ours = method_arguments(MoCoV2)
    for key in ("min_scale", "cj_prob", "cj_strength", "cj_bright", "cj_contrast", "cj_sat", "cj_hue",
                "random_gray_scale", "gaussian_blur"):
        assert ours[key] == lightly_defaults[key], key
    assert tuple(ours["sigmas"]) == tuple(lightly_defaults["sigmas"])
    assert ours["hflip_prob"] == lightly_defaults["hf_prob"]


def test_moco_shares_grmcs_head_queue_loss_and_optimizer():
    moco, grmc = MoCoV2(arch="resnet18", lr_schedule="step"), GradMoCo(arch="resnet18", lr_schedule="step")
    shared = set(method_arguments(MoCoBase))
    assert {k: moco.hparams[k] for k in shared} == {k: grmc.hparams[k] for k in shared}
    assert (moco.hparams.queue_size, moco.hparams.temperature, moco.hparams.key_momentum) == (16384, 0.07, 0.999)
    assert (moco.hparams.lr, moco.hparams.momentum, moco.hparams.weight_decay) == (0.015, 0.9, 1e-4)
    assert moco.queue.shape == grmc.queue.shape == (16384, 128)
    assert repr(moco.projection_head) == repr(grmc.projection_head)
    assert moco.criterion.temperature == grmc.criterion.temperature
    opt_m, opt_g = moco.configure_optimizers()["optimizer"], grmc.configure_optimizers()["optimizer"]
    strip = lambda opt: [{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups]  # noqa: E731
    assert type(opt_m) is type(opt_g) and strip(opt_m) == strip(opt_g)
    # the training step and key encoding are MoCoBase's, untouched: only the key input differs
    assert MoCoV2.training_step is MoCoBase.training_step and MoCoV2.encode_key is MoCoBase.encode_key


# ------------------------------------------------------------------------------ exemplar


def _digest(image):
    return hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()


def test_exemplar_subset_is_seeded_and_classes_are_stable_across_epochs(photos):
    images = small_images(photos, n=12)
    source = ListDataset(images)
    model = tiny("exemplar")
    subset = model.prepare_dataset(source, seed=0)
    assert len(subset) == 8 and model.head.out_features == 8
    assert subset.indices == ExemplarCNN.prepare_dataset(tiny("exemplar"), source, seed=0).indices
    assert subset.indices != tiny("exemplar").prepare_dataset(source, seed=1).indices
    assert model.exemplar_indices.tolist() == subset.indices
    for i in range(len(subset)):
        assert subset[i]["exemplar"] == i and subset[i]["rgb"] is images[subset.indices[i]]

    seen, collate = [], model.collate_fn()

    def recording(batch):
        seen.append([(item["exemplar"], _digest(item["rgb"])) for item in batch])
        return collate(batch)

    loader = DataLoader(subset, batch_size=4, shuffle=True, drop_last=True, collate_fn=recording,
                        generator=torch.Generator().manual_seed(0))
    for _ in range(2):
        for batch_images, labels in loader:
            assert batch_images.shape == (4, 3, 32, 32) and labels.dtype == torch.long
    per_epoch = [sum(seen[:2], []), sum(seen[2:], [])]
    assert [label for label, _ in per_epoch[0]] != [label for label, _ in per_epoch[1]]  # really shuffled
    mapping = {}
    for label, digest in per_epoch[0] + per_epoch[1]:
        assert mapping.setdefault(label, digest) == digest  # one seed image per class, every epoch
    assert sorted(mapping) == list(range(8))
    assert all(mapping[c] == _digest(images[subset.indices[c]]) for c in range(8))


def test_exemplar_needs_enough_images_and_labelled_items(photos):
    model = tiny("exemplar")
    with pytest.raises(ConfigError, match=r"N=5 images: set model.num_exemplars <= 5"):
        model.prepare_dataset(ListDataset(small_images(photos, n=5)), seed=0)
    with pytest.raises(ValueError, match="prepare_dataset"):
        model.collate_fn()([photos[0]])


def test_exemplar_resume_on_another_subset_is_refused(photos):
    source = ListDataset(small_images(photos, n=12))
    a, b = tiny("exemplar"), tiny("exemplar")
    a.prepare_dataset(source, seed=0)
    b.prepare_dataset(source, seed=3)
    checkpoint = {"state_dict": a.state_dict()}
    a.on_load_checkpoint(checkpoint)  # same subset: fine
    with pytest.raises(CheckpointError, match="another exemplar subset"):
        b.on_load_checkpoint(checkpoint)


def test_exemplar_augmentation_is_heavy_and_hsv_jitter_is_dosovitskiys(photos):
    from PIL import Image

    torch.manual_seed(0)
    transform = tiny("exemplar").exemplar_transform
    a, b = transform(photos[0]), transform(photos[0])
    assert a.shape == (3, 32, 32) and (a - b).abs().mean() > 0.1
    pil = Image.fromarray(photos[1])
    same = np.asarray(hsv_jitter(pil, power=(1, 1), scale=(1, 1), shift=(0, 0), hue_shift=0.0), dtype=int)
    assert np.abs(same - np.asarray(pil, dtype=int)).mean() < 2.0  # only the uint8 HSV round trip
    black = np.asarray(hsv_jitter(pil, power=(1, 1), scale=(1, 1), shift=(-1, -1), hue_shift=0.0))
    assert black.max() == 0  # value shifted to 0
    brighter = np.asarray(hsv_jitter(pil, power=(0.25, 0.25), scale=(1, 1), shift=(0, 0), hue_shift=0.0))
    value = np.asarray(pil).max(axis=-1).astype(float) / 255  # HSV value = max channel
    expected = np.power(value, 0.25) * 255
    assert np.abs(brighter.max(axis=-1) - expected).mean() < 3.0  # v -> v ** 0.25, one draw for the image


# ------------------------------------------------------------------------------ random / imagenet


def test_random_is_explicit_kaiming_fan_out():
    torch.manual_seed(0)
    default = timm.create_model("resnet18", num_classes=0)
    assert float(default.layer1[0].bn2.weight.detach().abs().max()) == 0.0  # timm zero-inits the last BN of a block
    model = RandomInit(arch="resnet18")
    assert not model.requires_training
    assert torch.equal(model.backbone.layer1[0].bn2.weight, torch.ones(64))
    w = model.backbone.layer4[1].conv2.weight.detach()  # 512 x 512 x 3 x 3: fan_out = 512 * 9
    assert float(w.std()) == pytest.approx(math.sqrt(2 / (512 * 9)), rel=0.02)
    assert abs(float(w.mean())) < 1e-3
    with pytest.raises(ConfigError, match="backbone_weights"):
        RandomInit(arch="resnet18", backbone_weights="/some/file.safetensors")
    with pytest.raises(ConfigError, match="needs no training"):
        model.training_step(torch.zeros(1), 0)
    # the loader pretrain still builds for it yields normalized RGB batches
    assert model.collate_fn()([np.zeros((40, 50, 3), np.uint8), None]).shape == (1, 3, 480, 640)


def test_imagenet_loads_the_local_file_and_errors_are_clear(imagenet_file, tmp_path):
    path, weights = imagenet_file
    model = tiny("imagenet", imagenet_file)
    assert not model.requires_training and model.hparams.backbone_weights == str(path)
    state = model.backbone.state_dict()
    assert "fc.weight" not in state and all(torch.equal(v, weights[k]) for k, v in state.items())
    with pytest.raises(ConfigError, match="needs model.backbone_weights"):
        ImageNetInit(arch="resnet18")
    missing = tmp_path / "nope.safetensors"
    with pytest.raises(ConfigError, match=f"{missing} does not exist"):
        ImageNetInit(arch="resnet18", backbone_weights=str(missing))
    other = tmp_path / "resnet34.safetensors"
    save_file(timm.create_model("resnet34", num_classes=0).state_dict(), str(other))
    with pytest.raises(EncoderLoadError, match="not a timm 'resnet18' state dict"):
        ImageNetInit(arch="resnet18", backbone_weights=str(other))
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not weights")
    with pytest.raises(EncoderLoadError, match="cannot load 'resnet18' weights"):
        ImageNetInit(arch="resnet18", backbone_weights=str(garbage))


# ------------------------------------------------------------------------------ export


@pytest.mark.parametrize("name", sorted(CLASSES))
@pytest.mark.slow
def test_export_loads_in_depth_fine_tuning_with_exactly_the_weights(name, imagenet_file, grmc_export, tmp_path):
    torch.manual_seed(0)
    model = tiny(name, imagenet_file)
    path = model.export(tmp_path / f"{name}.safetensors")
    encoder, arch, info = build_encoder(str(path))
    assert arch == "resnet18" and info["init"] == "export"
    exported, loaded = model.query_encoder.state_dict(), encoder.state_dict()
    assert set(loaded) == set(exported) and all(torch.equal(loaded[k], exported[k]) for k in loaded)
    meta = read_export_metadata(path)
    grmc_meta = read_export_metadata(grmc_export)
    assert meta["method"] == name and meta["format"] == grmc_meta["format"] == "grmc-encoder"
    assert set(grmc_meta) - {"global_step", "epochs"} <= set(meta)
    if name == "imagenet":
        assert all(torch.equal(v, imagenet_file[1][k]) for k, v in loaded.items())
        assert meta["weights_sha256"] == hashlib.sha256(imagenet_file[0].read_bytes()).hexdigest()


@pytest.mark.parametrize("name", sorted(CLASSES))
@pytest.mark.slow
def test_pretrain_end_to_end(name, image_folder, imagenet_file, tmp_path):
    model_args = dict(TINY, **EXTRA[name])
    if name == "imagenet":
        model_args["backbone_weights"] = str(imagenet_file[0])
    cfg = PretrainConfig.from_dict(
        {
            "method": name,
            "model": model_args,
            "data": {"path": str(image_folder), "num_workers": 0},
            "trainer": {"run_dir": str(tmp_path / "run"), "max_steps": 2, "device": "cpu", "progress_bar": False,
                        "log_every_n_steps": 1},
        }
    )
    result = pretrain(cfg)
    trains = CLASSES[name].requires_training
    assert result["global_step"] == (2 if trains else 0)
    if trains:
        assert math.isfinite(result["metrics"]["train/loss"])
    encoder, _, _ = build_encoder(result["encoder"])
    from_dir, _, _ = build_encoder(result["encoder_dir"])
    state = encoder.state_dict()
    assert all(torch.equal(v, from_dir.state_dict()[k]) for k, v in state.items())
    meta = read_export_metadata(result["encoder"])
    assert meta["method"] == name and meta["global_step"] == result["global_step"]
    if trains:  # the checkpoint rebuilds the method (head sizes fixed by the config) with the exported weights
        from grmc_plugin.training import method_from_checkpoint

        restored = method_from_checkpoint(result["last_checkpoint"]).query_encoder.state_dict()
        assert all(torch.equal(v, restored[k]) for k, v in state.items())
    if name == "imagenet":
        assert all(torch.equal(v, imagenet_file[1][k]) for k, v in state.items())
    if name == "random":
        assert torch.equal(state["layer1.0.bn2.weight"], torch.ones(64))
    if name == "exemplar":
        assert "exemplar subset: 8 of 16 images, seed 0" in meta["dataset"]


def test_imagenet_runs_record_the_weights_hash_and_the_timm_tag(tmp_path):
    # The authors' ResNet-50 weights are torchvision's: timm's resnet50.tv_in1k, not the default a1_in1k.
    import hashlib

    import timm
    from safetensors.torch import save_file

    from grmc_plugin.depth import build_encoder
    from grmc_plugin.registry import get_method

    file = tmp_path / "resnet18_tv.safetensors"
    save_file({k: v.contiguous() for k, v in timm.create_model("resnet18.tv_in1k").state_dict().items()}, str(file))
    sha = hashlib.sha256(file.read_bytes()).hexdigest()
    _, arch, info = build_encoder(f"imagenet:{file}", "resnet18.tv_in1k")
    assert (arch, info["weights_sha256"], info["timm_pretrained_tag"]) == ("resnet18.tv_in1k", sha, "tv_in1k")
    meta = get_method("imagenet")(arch="resnet18.tv_in1k", backbone_weights=str(file)).export_metadata()
    assert (meta["weights_sha256"], meta["timm_pretrained_tag"]) == (sha, "tv_in1k")


def test_moco_refuses_a_hue_jitter_beyond_half_the_circle_before_building_anything():
    with pytest.raises(ConfigError, match=r"cj_strength x cj_hue must be <= 0\.5") as info:
        MoCoV2.check_arguments({**method_arguments(MoCoV2), "cj_strength": 2.0, "cj_hue": 0.3})
    assert "\n" not in str(info.value)
