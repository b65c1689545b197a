"""The batched torch gradient field must reproduce the OpenCV reference.

Everything runs on the CPU and small images (<= 256 px a side); a CUDA
agreement test is added when a GPU is present.
"""

from __future__ import annotations

import importlib

import cv2
import numpy as np
import pytest
import torch
from scipy import ndimage

skdata = pytest.importorskip("skimage.data")

# ``grmc_plugin.gradient_field`` may be shadowed by the function of the same
# name re-exported from the package, so fetch the module itself.
gf = importlib.import_module("grmc_plugin.gradient_field")

PHOTOS = ("astronaut", "coffee", "chelsea", "camera", "immunohistochemistry", "rocket")
SIZES = ((160, 208), (256, 192))  # (H, W), deliberately not square nor multiples of 16


def _photo(name: str, size: tuple[int, int]) -> np.ndarray:
    img = getattr(skdata, name)()
    if img.ndim == 2:
        img = np.stack([img] * 3, axis=-1)
    h, w = size
    return cv2.resize(img[..., :3], (w, h), interpolation=cv2.INTER_AREA)


def _batch(*images: np.ndarray) -> torch.Tensor:
    """H x W x 3 uint8 arrays -> B x 3 x H x W tensor."""
    return torch.from_numpy(np.stack([np.ascontiguousarray(i.transpose(2, 0, 1)) for i in images]))


def _mask_agreement(a: np.ndarray, b: np.ndarray) -> float:
    return float((a == b).mean())


@pytest.fixture(scope="module")
def photos() -> dict[tuple[str, tuple[int, int]], np.ndarray]:
    return {(n, s): _photo(n, s) for n in PHOTOS for s in SIZES}


def test_luminance_bit_identical_for_every_colour() -> None:
    # all 2**24 RGB triples, in four chunks to keep memory small
    codes = np.arange(1 << 24, dtype=np.uint32).reshape(4, 1024, 4096)
    for chunk in codes:
        rgb = np.stack([(chunk >> 16) & 255, (chunk >> 8) & 255, chunk & 255], axis=-1).astype(np.uint8)
        expected = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        got = gf.to_luminance_torch(_batch(rgb))[0, 0].numpy()
        assert got.dtype == np.uint8
        np.testing.assert_array_equal(got, expected)
    # RGBA: alpha is ignored
    rgba = np.concatenate([rgb, rgb[..., :1][::-1]], axis=-1)
    got = gf.to_luminance_torch(torch.from_numpy(rgba.transpose(2, 0, 1).copy())[None])[0, 0].numpy()
    np.testing.assert_array_equal(got, cv2.cvtColor(rgba, cv2.COLOR_RGBA2GRAY))


def test_sobel_magnitude_bit_identical(photos) -> None:
    lum = gf.to_luminance(photos[("astronaut", SIZES[0])])
    got = gf.sobel_magnitude_torch(torch.from_numpy(lum)[None, None])[0, 0].numpy()
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, gf.sobel_magnitude(lum))


@pytest.mark.parametrize("name", PHOTOS)
def test_agrees_with_opencv_on_photographs(photos, name: str) -> None:
    for size in SIZES:
        img = photos[(name, size)]
        ref_mask = gf.canny_mask(gf.to_luminance(img))
        ref = gf.gradient_field(img)
        lum = gf.to_luminance_torch(_batch(img))
        mask = gf.canny_mask_torch(lum)[0, 0].numpy()
        got = gf.gradient_field_torch(_batch(img))[0, 0].numpy()
        agreement = _mask_agreement(mask, ref_mask)
        assert ref_mask.sum() > 500, "test image without edges proves nothing"
        # the contract: >= 99 % of the mask, 1e-3 on the field where both have an edge
        assert agreement >= 0.99, f"{name} {size}: Canny masks agree on {agreement:.4%} only"
        both = mask & ref_mask
        assert np.abs(got - ref)[both].max() <= 1e-3
        # what the implementation actually achieves: bit-identical output
        assert agreement == 1.0, f"{name} {size}: {int((mask != ref_mask).sum())} mask pixels differ"
        np.testing.assert_array_equal(got, ref)


def test_agrees_with_opencv_single_threaded_path(photos) -> None:
    # with one thread OpenCV may route Canny to its IPP backend; it must agree too
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        img = photos[("coffee", SIZES[1])]
        ref = gf.gradient_field(img)
    finally:
        cv2.setNumThreads(previous)
    np.testing.assert_array_equal(gf.gradient_field_torch(_batch(img))[0, 0].numpy(), ref)


@pytest.mark.parametrize("low, high", [(0, 0), (10.7, 30.2), (100, 100), (20, 60), (0, 1000)])
def test_thresholds_match_opencv(photos, low: float, high: float) -> None:
    img = photos[("chelsea", SIZES[0])]
    ref = gf.canny_mask(gf.to_luminance(img), low, high)
    mask = gf.canny_mask_torch(gf.to_luminance_torch(_batch(img)), low, high)[0, 0].numpy()
    np.testing.assert_array_equal(mask, ref)
    got = gf.gradient_field_torch(_batch(img), low, high)[0, 0].numpy()
    np.testing.assert_array_equal(got, gf.gradient_field(img, low, high))


def test_tiny_and_odd_sizes_match_reference() -> None:
    # borders dominate here: reflect-101 vs replicate and the zero ring of the NMS
    rng = np.random.default_rng(0)
    for h in (1, 2, 3, 5, 8):
        for w in (1, 2, 4, 7):
            img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            np.testing.assert_array_equal(
                gf.gradient_field_torch(_batch(img), 10, 40)[0, 0].numpy(), gf.gradient_field(img, 10, 40),
                err_msg=f"size {h}x{w}",
            )


def test_hysteresis_matches_connected_components() -> None:
    # dense random candidates form large, winding 8-connected components:
    # compare the label propagation with scipy's labelling
    rng = np.random.default_rng(1)
    cand = rng.random((3, 1, 96, 80)) < 0.45
    strong = cand & (rng.random(cand.shape) < 0.003)
    expected = np.zeros_like(cand)
    for i in range(cand.shape[0]):
        labels, _ = ndimage.label(cand[i, 0], structure=np.ones((3, 3)))
        seeds = np.unique(labels[strong[i, 0]])
        expected[i, 0] = np.isin(labels, seeds[seeds > 0])
    got = gf._hysteresis(torch.from_numpy(cand), torch.from_numpy(strong)).numpy()
    assert 0 < expected.sum() < cand.sum()
    np.testing.assert_array_equal(got, expected)


def _spiral(size: int, gap: int) -> list[tuple[int, int]]:
    """Corner points (x, y) of a square spiral walking inwards."""
    lo, hi = 2, size - 3
    points = [(lo, lo)]
    while hi - lo > gap:
        points += [(hi, lo), (hi, hi), (lo, hi), (lo, lo + gap)]
        lo, hi = lo + gap, hi - gap
        points.append((lo, lo))
    return points


def test_long_spiral_edge_is_followed_to_its_end() -> None:
    # a thin spiral line of weak contrast (~2000 px of weak edge) with strong
    # contrast only on its first few pixels: hysteresis must walk all of it
    img = np.zeros((128, 128), np.uint8)
    points = np.array(_spiral(128, 5), np.int32)
    cv2.polylines(img, [points], isClosed=False, color=30, thickness=1)
    cv2.line(img, tuple(points[0]), (points[0][0] + 6, points[0][1]), color=255, thickness=1)
    rgb = np.stack([img] * 3, axis=-1)
    ref = gf.canny_mask(gf.to_luminance(rgb), 50, 200)
    got = gf.canny_mask_torch(gf.to_luminance_torch(_batch(rgb)), 50, 200)[0, 0].numpy()
    labels, _ = ndimage.label(ref, structure=np.ones((3, 3)))
    assert np.bincount(labels.ravel())[1:].max() > 1500, "the spiral should be one long edge"
    np.testing.assert_array_equal(got, ref)


def test_constant_image_gives_zeros_not_nan() -> None:
    for value in (0, 128, 255):
        flat = torch.full((2, 3, 40, 50), value, dtype=torch.uint8)
        out = gf.gradient_field_torch(flat)
        assert out.shape == (2, 1, 40, 50) and out.dtype == torch.float32
        assert torch.isfinite(out).all() and not out.any()
    out = gf.gradient_field_torch(torch.full((1, 3, 16, 16), 0.5))
    assert torch.isfinite(out).all() and not out.any()


def test_float_uint8_uint16_inputs_agree(photos) -> None:
    img = photos[("camera", SIZES[0])]
    u8 = _batch(img)
    expected = gf.gradient_field_torch(u8)
    for dtype in (torch.float16, torch.float32, torch.float64):
        got = gf.gradient_field_torch((u8.to(torch.float64) / 255.0).to(dtype))
        torch.testing.assert_close(got, expected, rtol=0, atol=0, msg=f"{dtype}")
    u16 = u8.to(torch.int32) * 256 + 173  # the low byte is dropped
    torch.testing.assert_close(gf.gradient_field_torch(u16.to(torch.uint16)), expected, rtol=0, atol=0)
    # float input agrees with the reference's float handling as well
    np.testing.assert_array_equal(expected[0, 0].numpy(), gf.gradient_field(img.astype(np.float32) / 255.0))


def test_gray_input_matches_reference(photos) -> None:
    gray = gf.to_luminance(photos[("rocket", SIZES[1])])
    got = gf.gradient_field_torch(torch.from_numpy(gray)[None, None])
    np.testing.assert_array_equal(got[0, 0].numpy(), gf.gradient_field(gray))


def test_mixed_batch_equals_per_image_results(photos) -> None:
    images = [photos[(n, SIZES[0])] for n in ("astronaut", "coffee", "camera")]
    images.append(np.full_like(images[0], 77))  # an edgeless image inside a batch
    out = gf.gradient_field_torch(_batch(*images))
    for i, img in enumerate(images):
        np.testing.assert_array_equal(out[i, 0].numpy(), gf.gradient_field(img))
        np.testing.assert_array_equal(out[i], gf.gradient_field_torch(_batch(img))[0])
    peaks = out.amax(dim=(1, 2, 3))
    torch.testing.assert_close(peaks, torch.tensor([1.0, 1.0, 1.0, 0.0]))


def test_non_contiguous_and_grad_inputs() -> None:
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (1, 3, 40, 36), dtype=np.uint8)
    x = torch.from_numpy(img)
    expected = gf.gradient_field_torch(x)
    channels_last = x.contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(gf.gradient_field_torch(channels_last), expected, rtol=0, atol=0)
    xf = (x.float() / 255.0).requires_grad_(True)
    out = gf.gradient_field_torch(xf)
    assert not out.requires_grad
    torch.testing.assert_close(out, expected, rtol=0, atol=0)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((1, 3, 8, 8), np.uint8), "torch.Tensor"),
        (torch.zeros(3, 8, 8, dtype=torch.uint8), "unsqueeze"),
        (torch.zeros(1, 2, 8, 8, dtype=torch.uint8), "B x C x H x W"),
        (torch.zeros(1, 3, 0, 8, dtype=torch.uint8), "empty"),
        (torch.zeros(1, 3, 8, 8, dtype=torch.int32), "unsupported dtype"),
        (torch.zeros(1, 3, 8, 8, dtype=torch.bool), "unsupported dtype"),
        (torch.full((1, 3, 8, 8), 2.0), r"\[0, 1\]"),
        (torch.full((1, 3, 8, 8), -0.5), r"\[0, 1\]"),
        (torch.full((1, 3, 8, 8), float("nan")), "NaN"),
    ],
)
def test_bad_inputs_raise_value_error(bad, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        gf.gradient_field_torch(bad)


def test_bad_thresholds_and_luminance_raise_value_error() -> None:
    x = torch.zeros(1, 3, 8, 8, dtype=torch.uint8)
    with pytest.raises(ValueError, match="must not exceed"):
        gf.gradient_field_torch(x, low=100, high=50)
    with pytest.raises(ValueError, match="low threshold"):
        gf.gradient_field_torch(x, low=-1)
    with pytest.raises(ValueError, match="uint8 B x 1 x H x W"):
        gf.canny_mask_torch(torch.zeros(1, 1, 8, 8))


def test_unchecked_float_values_are_clamped() -> None:
    x = torch.rand(1, 3, 24, 24, generator=torch.Generator().manual_seed(0)) * 1.4 - 0.2
    expected = gf.gradient_field_torch(x.clamp(0, 1))
    torch.testing.assert_close(gf.gradient_field_torch(x, check_values=False), expected, rtol=0, atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu_and_opencv(photos) -> None:
    images = [photos[(n, SIZES[1])] for n in PHOTOS]
    batch = _batch(*images)
    out = gf.gradient_field_torch(batch.cuda())
    assert out.device.type == "cuda" and out.dtype == torch.float32
    masks = gf.canny_mask_torch(gf.to_luminance_torch(batch.cuda())).cpu().numpy()
    out = out.cpu()
    for i, img in enumerate(images):
        ref = gf.gradient_field(img)
        assert _mask_agreement(masks[i, 0], gf.canny_mask(gf.to_luminance(img))) >= 0.99
        np.testing.assert_allclose(out[i, 0].numpy(), ref, rtol=0, atol=1e-3)
    torch.testing.assert_close(out, gf.gradient_field_torch(batch), rtol=0, atol=0)
