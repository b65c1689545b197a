"""Tests for the embedded synthetic RGB-D scenes (grmc_plugin.data.synthetic)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from grmc_plugin.data.synthetic import (
    CEILING,
    FLOOR,
    WALL_X1,
    WALL_Y1,
    Box,
    Camera,
    Light,
    Material,
    Room,
    Scene,
    Sphere,
    SyntheticRGBD,
    item_seed,
    nyu_intrinsics,
    render,
    render_scene,
)
from grmc_plugin.errors import ConfigError
from grmc_plugin.gradient_field import gradient_field

SMALL = (48, 64)


def _pixel_rays(size):
    """Camera-frame rays (x, y, 1) of every pixel, recomputed here from the intrinsics."""
    fx, fy, cx, cy = nyu_intrinsics(size)
    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return (u - cx) / fx, (v - cy) / fy


def test_intrinsics_are_nyu_scaled():
    fx, fy, cx, cy = nyu_intrinsics((480, 640))
    assert fx == pytest.approx(518.86, abs=0.01) and fy == pytest.approx(519.47, abs=0.01)
    assert cx == pytest.approx(325.58, abs=0.01) and cy == pytest.approx(253.74, abs=0.01)
    hx, hy, hcx, hcy = nyu_intrinsics((240, 320))
    assert hx == pytest.approx(fx / 2) and hy == pytest.approx(fy / 2)
    # Same relative principal point in continuous (pixel-centre + 0.5) coordinates.
    assert (hcx + 0.5) * 2 == pytest.approx(cx + 0.5)


def test_render_scene_is_deterministic_and_seed_dependent():
    a = render_scene(5, SMALL)
    b = render_scene(5, SMALL)
    c = render_scene(6, SMALL)
    for key in ("rgb", "depth", "mask"):
        np.testing.assert_array_equal(a[key], b[key])
    assert a["rgb"].dtype == np.uint8 and a["rgb"].shape == SMALL + (3,)
    assert a["depth"].dtype == np.float32 and a["depth"].shape == SMALL
    assert a["mask"].dtype == np.bool_ and a["mask"].shape == SMALL
    assert not np.array_equal(a["rgb"], c["rgb"])
    assert not np.array_equal(a["depth"], c["depth"])


@pytest.mark.parametrize("seed", range(12))
def test_depth_range_mask_and_edges(seed):
    out = render_scene(seed, SMALL)
    depth, mask, rgb = out["depth"], out["mask"], out["rgb"]
    assert mask.mean() > 0.95
    assert np.all(np.isfinite(depth[mask]))
    assert depth[mask].min() > 0.3 and depth[mask].max() < 12.0
    # Varied, edgy images: not constant, and Canny/Sobel finds real edges.
    assert rgb.std() > 5.0
    g = gradient_field(rgb)
    assert g.max() == pytest.approx(1.0) and (g > 0).mean() > 0.01
    # Depth has structure too (not one flat wall).
    assert depth.max() - depth.min() > 0.2


def test_scenes_cover_nyu_like_depths():
    depths = np.concatenate([render_scene(s, (24, 32))["depth"].ravel() for s in range(30)])
    assert np.percentile(depths, 5) < 2.0
    assert np.percentile(depths, 99) > 4.0
    assert depths.max() < 12.0


def test_wall_at_known_distance_has_exact_z_depth():
    size = (48, 64)
    room = Room(width=6.0, length=4.0, height=2.8)
    # Looking along +x from x = 3.5: the wall x = 6 fills the view (its edges are outside the FOV).
    out = render(Scene(room=room, camera=Camera((3.5, 2.0, 1.4))), size, rgb_noise=0.0)
    assert np.all(out["face"] == WALL_X1)
    np.testing.assert_allclose(out["depth"], 2.5, atol=1e-4)
    # Looking along +y from y = 1.2 towards the wall y = 4: z-depth 2.8 everywhere, even off-axis.
    out = render(Scene(room=room, camera=Camera((3.0, 1.2, 1.4), yaw=math.pi / 2)), size, rgb_noise=0.0)
    assert np.all(out["face"] == WALL_Y1)
    np.testing.assert_allclose(out["depth"], 2.8, atol=1e-4)


def test_floor_follows_plane_equation():
    size = (48, 64)
    fx, fy, cx, cy = nyu_intrinsics(size)
    room = Room(width=9.5, length=4.0, height=2.8)
    out = render(Scene(room=room, camera=Camera((0.5, 2.0, 1.2))), size, rgb_noise=0.0)
    floor = out["face"] == FLOOR
    assert floor.sum() > 50
    v = np.nonzero(floor)[0].astype(np.float64)
    # Level camera at height h: the floor at image row v is at z = h * fy / (v - cy).
    np.testing.assert_allclose(out["depth"][floor], 1.2 * fy / (v - cy), rtol=1e-5)

    # A tilted, rolled, yawed camera: back-projected floor points lie on one plane at distance h.
    cam = Camera((2.0, 1.5, 1.55), yaw=0.7, pitch=-0.45, roll=0.05)
    out = render(Scene(room=Room(6.0, 5.0, 2.7), camera=cam), size, rgb_noise=0.0)
    floor = out["face"] == FLOOR
    ceiling = out["face"] == CEILING
    assert floor.sum() > 200 and not ceiling.any()
    x, y = _pixel_rays(size)
    z = out["depth"].astype(np.float64)
    pts = np.stack([x * z, y * z, z], axis=-1)[floor]
    centre = pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(pts - centre)
    normal = vt[-1]
    assert sv[-1] / math.sqrt(len(pts)) < 1e-5  # planar to float32 precision
    assert abs(float(normal @ centre)) == pytest.approx(1.55, abs=1e-4)  # the camera height


def test_objects_have_exact_depth():
    size = (48, 64)
    x, y = _pixel_rays(size)
    room = Room(width=8.0, length=6.0, height=3.0)
    cam = Camera((1.0, 3.0, 1.5))
    # A sphere 2.5 m ahead: compare with the ray/sphere solution computed here.
    sphere = Sphere((3.5, 3.0, 1.5), 0.5, Material("checker", ((1, 0, 0), (0, 0, 1))))
    out = render(Scene(room=room, camera=cam, objects=[sphere]), size, rgb_noise=0.0)
    hit = out["face"] == 6
    assert 50 < hit.sum() < hit.size
    # In the camera frame the sphere centre is (0, 0, 2.5) (camera x = -world y, y = -world z).
    a = x**2 + y**2 + 1.0
    b = -2.0 * 2.5
    c = 2.5**2 - 0.5**2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.where(disc > 0, disc, 0))) / (2 * a)
    np.testing.assert_allclose(out["depth"][hit], t[hit], atol=1e-4)
    assert np.all(disc[hit] >= -1e-9) and np.all(disc[~hit] <= 1e-3)

    # A box rotated by 90 degrees: half extent 0.5 along world x, so its front face is at x = 2.5.
    box = Box((3.0, 3.0, 1.5), (0.2, 0.5, 0.4), Material("stripes", ((1, 1, 1), (0, 0, 0))), yaw=math.pi / 2)
    out = render(Scene(room=room, camera=cam, objects=[box]), size, rgb_noise=0.0)
    hit = out["face"] == 6
    assert hit.sum() > 30
    np.testing.assert_allclose(out["depth"][hit], 1.5, atol=1e-4)
    # Its projection spans +-0.2 m laterally / +-0.4 m vertically at 1.5 m (world x-extent 0.5 -> y 0.2).
    assert np.all(np.abs(x[hit]) * 1.5 <= 0.2 + 1e-3) and np.all(np.abs(y[hit]) * 1.5 <= 0.4 + 1e-3)


def test_lights_and_shadows_change_shading():
    room = Room(width=6.0, length=6.0, height=3.0)
    cam = Camera((1.0, 3.0, 1.6), pitch=-0.5)
    box = Box((3.0, 3.0, 0.3), (0.3, 0.3, 0.3), Material("flat", ((0.8, 0.8, 0.8),), {"noise": 0.0}))
    light = Light((3.0, 3.0, 2.8), intensity=10.0)
    lit = render(Scene(room=room, camera=cam, objects=[box], lights=[light], shadows=False), (48, 64), rgb_noise=0)
    shd = render(Scene(room=room, camera=cam, objects=[box], lights=[light], shadows=True), (48, 64), rgb_noise=0)
    np.testing.assert_array_equal(lit["depth"], shd["depth"])
    darker = shd["rgb"].astype(int).sum(-1) < lit["rgb"].astype(int).sum(-1) - 30
    # The box shadows the floor behind/around it; the box top (facing the light) is never darker.
    assert darker.sum() > 5
    assert not np.any(darker & (shd["face"] == 6))


def test_sensor_dropout_makes_holes_but_keeps_exact_depth():
    clean = render_scene(3, SMALL)
    noisy = render_scene(3, SMALL, sensor_dropout=True)
    assert clean["mask"].all()
    assert 0.0 < (~noisy["mask"]).mean() < 0.3
    assert np.all(noisy["depth"][~noisy["mask"]] == 0)
    np.testing.assert_array_equal(noisy["depth"][noisy["mask"]], clean["depth"][noisy["mask"]])


def test_dataset_sample_format_and_determinism():
    ds = SyntheticRGBD(num_images=6, size=SMALL, split="train", seed=1)
    assert len(ds) == 6
    s = ds[2]
    assert set(s) == {"rgb", "depth", "mask", "name"}
    assert s["rgb"].dtype == np.uint8 and s["rgb"].shape == SMALL + (3,)
    assert s["depth"].dtype == np.float32 and s["depth"].shape == SMALL
    assert s["mask"].dtype == np.bool_ and s["mask"].shape == SMALL
    assert isinstance(s["name"], str) and "train" in s["name"]
    again = SyntheticRGBD(num_images=6, size=SMALL, split="train", seed=1)[2]
    for key in ("rgb", "depth", "mask"):
        np.testing.assert_array_equal(s[key], again[key])
    assert s["name"] == again["name"]
    np.testing.assert_array_equal(ds[-1]["rgb"], ds[5]["rgb"])
    other_seed = SyntheticRGBD(num_images=6, size=SMALL, split="train", seed=2)[2]
    assert not np.array_equal(s["rgb"], other_seed["rgb"])
    with pytest.raises(IndexError):
        ds[6]
    # The default collate of torch stacks the items.
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    assert batch["rgb"].shape == (2,) + SMALL + (3,) and batch["depth"].dtype == torch.float32


def test_splits_are_disjoint():
    n = 5
    sets = {sp: SyntheticRGBD(num_images=n, size=(24, 32), split=sp) for sp in ("train", "test", "unlabeled")}
    seeds = {sp: {item_seed(0, sp, i) for i in range(1000)} for sp in sets}
    assert not (seeds["train"] & seeds["test"]) and not (seeds["train"] & seeds["unlabeled"])
    assert not (seeds["test"] & seeds["unlabeled"])
    names = [ds[i]["name"] for ds in sets.values() for i in range(n)]
    assert len(set(names)) == len(names)
    images = [ds[i]["rgb"].tobytes() for ds in sets.values() for i in range(n)]
    assert len(set(images)) == len(images)


def test_unlabeled_cache_and_repr():
    ds = SyntheticRGBD(num_images=4, size=(24, 32), split="unlabeled", load_depth=False, cache=True)
    s = ds[1]
    assert set(s) == {"rgb", "name"}
    s["rgb"][:] = 0  # an in-place transform must not corrupt the cache
    assert ds[1]["rgb"].any()
    r = repr(ds)
    assert "SyntheticRGBD" in r and "unlabeled" in r and "(24, 32)" in r and "num_images=4" in r


@pytest.mark.parametrize(
    "kwargs",
    [{"num_images": 0}, {"split": "val"}, {"size": (4, 4)}, {"size": "big"}, {"seed": -1}, {"rgb_noise": -1.0}],
)
def test_bad_arguments_are_named(kwargs):
    with pytest.raises(ConfigError) as err:
        SyntheticRGBD(**kwargs)
    assert list(kwargs)[0] in str(err.value)


def test_camera_outside_room_is_rejected():
    with pytest.raises(ConfigError, match="Camera.position"):
        render(Scene(room=Room(3.0, 3.0, 2.5), camera=Camera((4.0, 1.0, 1.0))), (24, 32))


@pytest.mark.slow
def test_throughput_is_reasonable():
    # Lenient on purpose (about 10x slack on a quiet 2-core machine) so a loaded CI box does not flake.
    ds = SyntheticRGBD(num_images=200, size=(96, 128), split="unlabeled", seed=123)
    t0 = time.perf_counter()
    for i in range(len(ds)):
        ds[i]
    assert time.perf_counter() - t0 < 30.0


def test_texture_and_furniture_registries_are_library_registries():
    from grmc_plugin.data.synthetic import FURNITURE, TEXTURES, list_furniture, list_textures, register_texture
    from grmc_plugin.registry import Registry

    assert isinstance(TEXTURES, Registry) and isinstance(FURNITURE, Registry)
    assert list_furniture() == sorted(list_furniture()) and "table" in FURNITURE
    assert FURNITURE.get("table").weight == 1.5 and FURNITURE.get("pillar").weight == 0.25
    assert list_textures("w*") == ["window", "wood"]

    @register_texture("test_registry_plain")
    def plain(mat, u, v):
        return np.broadcast_to(mat.color(0), (u.shape[0], 3)).copy()

    out = render(Scene(room=Room(6.0, 4.0, 2.8, walls=[Material("test_registry_plain", ((0.5, 0.5, 0.5),))] * 4),
                       camera=Camera((3.5, 2.0, 1.4))), (24, 32), rgb_noise=0.0)
    assert np.all(out["rgb"] == out["rgb"][0, 0])  # one flat colour: the registered texture painted the wall
    with pytest.raises(ValueError, match="already registered"):
        register_texture("flat")(plain)
    with pytest.raises(ConfigError, match="Material.kind: unknown texture 'nope'"):
        render(Scene(room=Room(6.0, 4.0, 2.8, walls=[Material("nope")] * 4), camera=Camera((3.5, 2.0, 1.4))), (24, 32))
