import numpy as np
import pytest
import torch
from PIL import Image

from grmc_plugin.gradient_field import gradient_field
from grmc_plugin.transforms import IMAGENET_MEAN, IMAGENET_STD, GradientFieldCollate, GradientFieldPairTransform


def test_query_and_key_come_from_the_same_crop(photos):
    torch.manual_seed(0)
    t = GradientFieldPairTransform(input_size=(48, 64))
    for rgb in photos:
        query, key = t(rgb)
        assert query.shape == key.shape == (3, 48, 64)
        # Undo the query normalization: the key must be the field of exactly that crop.
        mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
        crop = (query * std + mean).mul(255).round().clamp(0, 255).byte().permute(1, 2, 0).numpy()
        expected = gradient_field(crop)
        np.testing.assert_allclose(key[0].numpy(), expected, atol=1e-5)
        assert torch.equal(key[0], key[1]) and torch.equal(key[1], key[2])
        assert 0.0 <= float(key.min()) and float(key.max()) <= 1.0


def test_augmentation_is_random_and_seeded(photos):
    t = GradientFieldPairTransform(input_size=(32, 32))
    torch.manual_seed(1)
    a = t(photos[0])[0]
    b = t(photos[0])[0]
    torch.manual_seed(1)
    c = t(photos[0])[0]
    assert not torch.equal(a, b)
    assert torch.equal(a, c)


def test_flip_probability_one_mirrors_the_crop():
    img = np.zeros((40, 40, 3), np.uint8)
    img[:, :20] = 255  # bright left half
    t = GradientFieldPairTransform(input_size=(40, 40), scale=(1.0, 1.0), hflip_prob=1.0)
    query, _ = t(img)
    assert query[:, :, :10].mean() < query[:, :, 30:].mean()


def test_one_channel_key_is_the_three_channel_key_without_the_copies(photos):
    torch.manual_seed(0)
    q3, k3 = GradientFieldPairTransform(input_size=(32, 48))(photos[0])
    torch.manual_seed(0)
    q1, k1 = GradientFieldPairTransform(input_size=(32, 48), key_channels=1)(photos[0])
    assert torch.equal(q1, q3) and k1.shape == (1, 32, 48) and torch.equal(k1.expand(3, -1, -1), k3)
    assert k1.untyped_storage().nbytes() * 3 == k3.untyped_storage().nbytes()
    with pytest.raises(ValueError, match="key_channels"):
        GradientFieldPairTransform(key_channels=2)


def test_grmc_loader_ships_one_channel_and_the_step_feeds_the_encoder_three(photos):
    from grmc_plugin import GradMoCo

    model = GradMoCo(arch="resnet18", input_size=(32, 32), batch_size=4, queue_size=8)
    query, key = model.collate_fn()([photos[i] for i in range(4)])
    assert query.shape == (4, 3, 32, 32) and key.shape == (4, 1, 32, 32)
    seen = []
    model.backbone_momentum.register_forward_pre_hook(lambda m, args: seen.append(args[0].shape))
    assert torch.isfinite(model.training_step((query, key), 0))
    assert seen and all(shape[1] == 3 for shape in seen)
    three = key.expand(-1, 3, -1, -1).contiguous()  # a 3-channel batch built elsewhere is used as it is
    assert torch.equal(model.prepare_key(three), three) and torch.equal(model.prepare_key(key), three)


def test_key_standardize_and_device_mode(photos):
    torch.manual_seed(0)
    q1, k1 = GradientFieldPairTransform(input_size=(32, 32))(photos[0])
    torch.manual_seed(0)
    q2, k2 = GradientFieldPairTransform(input_size=(32, 32), key_standardize=True)(photos[0])
    assert torch.equal(q1, q2)
    torch.testing.assert_close(k2, (k1 - 0.03) / 0.10)
    torch.manual_seed(0)
    q3, crop = GradientFieldPairTransform(input_size=(32, 32), key_field="none")(photos[0])
    assert torch.equal(q1, q3) and crop.dtype == torch.uint8 and crop.shape == (3, 32, 32)


def test_collate_accepts_every_item_kind(photos):
    collate = GradientFieldCollate(input_size=(32, 48))
    pil = Image.fromarray(photos[0])
    gray = photos[1][:, :, 0]
    rgba = np.concatenate([photos[2], np.zeros(photos[2].shape[:2] + (1,), np.uint8)], -1)
    items = [pil, gray, rgba, (photos[3], 0, "x.png"), {"rgb": photos[4], "name": "y"}, None]
    query, key = collate(items)
    assert query.shape == key.shape == (5, 3, 32, 48)
    # Pre-made pairs (a LightlyDataset with the pair transform) are only stacked.
    pair = GradientFieldPairTransform(input_size=(32, 48))(photos[0])
    q, k = collate([(pair, 0, "a.png"), (pair, 0, "b.png")])
    assert torch.equal(q[0], pair[0]) and torch.equal(k[1], pair[1])


def test_collate_works_with_lightly_dataset(image_folder):
    from lightly.data import LightlyDataset

    dataset = LightlyDataset(str(image_folder), transform=GradientFieldPairTransform(input_size=(32, 32)))
    loader = torch.utils.data.DataLoader(dataset, batch_size=4, collate_fn=GradientFieldCollate())
    query, key = next(iter(loader))
    assert query.shape == key.shape == (4, 3, 32, 32)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(input_size=(0, 32)), "input_size"),
        (dict(scale=(0.0, 1.0)), "scale"),
        (dict(scale=(0.9, 0.5)), "scale"),
        (dict(hflip_prob=1.5), "hflip_prob"),
        (dict(low=300, high=200), "threshold"),
        (dict(key_field="gpu"), "key_field"),
    ],
)
def test_bad_transform_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GradientFieldPairTransform(**kwargs)


def test_collate_of_only_bad_items_is_a_clear_error():
    with pytest.raises(ValueError, match="unreadable"):
        GradientFieldCollate(input_size=(32, 32))([None, None])


# Each method with its photometric augmentation switched off, so a grey image stays grey.
_NO_JITTER = {
    "grmc": {"queue_size": 4},
    "moco": {"queue_size": 4, "cj_prob": 0.0, "random_gray_scale": 0.0, "gaussian_blur": 0.0},
    "rotation": {},
    "exemplar": {"num_exemplars": 2, "rotation_degrees": 0.0, "hsv_power": (1.0, 1.0), "hsv_scale": (1.0, 1.0),
                 "hsv_shift": (0.0, 0.0), "hue_shift": 0.0},
    "random": {},
}


@pytest.mark.parametrize("method", sorted(_NO_JITTER))
@pytest.mark.parametrize("arch", ["vit_tiny_patch16_224", "inception_v3", "resnet18"])
@pytest.mark.slow
def test_pretraining_normalizes_with_the_backbone_statistics(method, arch):
    # Fine-tuning normalizes with the encoder's timm pretrained_cfg; pretraining must too,
    # or a ViT / Inception encoder (mean = std = 0.5) sees differently scaled inputs.
    import timm

    from grmc_plugin.depth.encoders import normalization
    from grmc_plugin.registry import get_method

    model = get_method(method)(arch=arch, input_size=(64, 64), batch_size=2, **_NO_JITTER[method])
    mean, std = normalization(timm.create_model(arch, features_only=True, pretrained=False))
    assert (model.input_mean, model.input_std) == (mean, std)
    if arch != "resnet18":
        assert (mean, std) == ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
    grey = np.full((64, 64, 3), 128, np.uint8)
    if method == "exemplar":
        rgb = model.exemplar_transform(Image.fromarray(grey))
    else:
        rgb = model.collate_fn()([grey, grey])
        while isinstance(rgb, (tuple, list)):  # (query, key), ((view, view), ...), (images, labels)
            rgb = rgb[0]
    centre = rgb[..., 24:40, 24:40].reshape(*rgb.shape[:-2], -1).mean(-1).reshape(-1, 3).mean(0)
    want = (128 / 255 - torch.tensor(mean)) / torch.tensor(std)
    assert torch.allclose(centre.float(), want.float(), atol=0.03), (centre, want)


def test_seeded_draws_as_manual_seed_and_restores_the_outer_stream():
    from grmc_plugin.data.sampling import seeded

    torch.manual_seed(5)
    expected = torch.rand(4)
    torch.manual_seed(123)
    outer = torch.get_rng_state()
    with seeded(5):
        inside = torch.rand(4)
    assert torch.equal(inside, expected)  # the same stream as torch.manual_seed(5) gives the CPU
    assert torch.equal(torch.get_rng_state(), outer)  # and the caller's stream goes on untouched
