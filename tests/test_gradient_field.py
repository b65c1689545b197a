import cv2
import numpy as np
import pytest
from PIL import Image

from grmc_plugin.gradient_field import gradient_field


def spec_field(rgb: np.ndarray, low: float = 50, high: float = 200) -> np.ndarray:
    """specs/method.md, written out step by step."""
    lum = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    iu = cv2.Sobel(lum, cv2.CV_32F, 1, 0, ksize=3)
    iv = cv2.Sobel(lum, cv2.CV_32F, 0, 1, ksize=3)
    e = np.sqrt(iu**2 + iv**2)
    b = cv2.Canny(lum, low, high, apertureSize=3, L2gradient=False) > 0
    g = (b * e).astype(np.float32)
    return g / g.max() if g.max() > 0 else g


def test_matches_spec_on_photographs(photos):
    for rgb in photos:
        g = gradient_field(rgb)
        assert g.dtype == np.float32 and g.shape == rgb.shape[:2]
        np.testing.assert_allclose(g, spec_field(rgb), atol=1e-5, rtol=0)
        assert g.max() == pytest.approx(1.0) and g.min() == 0.0
        assert 0.01 < (g > 0).mean() < 0.5  # a real edge map, not empty or everything


def test_thresholds_are_parameters(photos):
    rgb = photos[0]
    loose, strict = gradient_field(rgb, low=10, high=50), gradient_field(rgb, low=100, high=250)
    assert (loose > 0).sum() > (strict > 0).sum()
    np.testing.assert_allclose(loose, spec_field(rgb, 10, 50), atol=1e-5)


def test_constant_image_is_zero_not_nan():
    for value in (0, 128, 255):
        g = gradient_field(np.full((32, 40, 3), value, np.uint8))
        assert np.all(g == 0) and not np.isnan(g).any()


def test_magnitude_is_not_computed_in_uint8():
    # A dark-to-bright step gives a negative derivative in one direction: the
    # reference code's uint8 Sobel would drop it. Both edges must be present.
    img = np.zeros((32, 48, 3), np.uint8)
    img[:, 16:32] = 200
    g = gradient_field(img)
    assert g[:, 14:18].max() > 0.5 and g[:, 30:34].max() > 0.5


def test_every_input_kind_matches_uint8_rgb(photos):
    rgb = photos[1]
    lum = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    ref = gradient_field(rgb)
    rgba = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 7, np.uint8)], axis=-1)
    np.testing.assert_array_equal(gradient_field(rgba), ref)
    np.testing.assert_array_equal(gradient_field(rgb.astype(np.uint16) * 257), ref)
    np.testing.assert_array_equal(gradient_field(rgb.astype(np.float32) / 255.0), ref)
    np.testing.assert_array_equal(gradient_field(rgb.astype(np.float64) / 255.0), ref)
    np.testing.assert_array_equal(gradient_field(Image.fromarray(rgb)), ref)
    np.testing.assert_array_equal(gradient_field(Image.fromarray(rgba)), ref)
    # Grayscale is used as the luminance directly.
    gray_ref = gradient_field(np.stack([lum] * 3, -1))
    np.testing.assert_array_equal(gradient_field(lum), gray_ref)
    np.testing.assert_array_equal(gradient_field(lum[:, :, None]), gray_ref)
    np.testing.assert_array_equal(gradient_field(lum.astype(np.uint16) * 257), gray_ref)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((8, 8, 2), np.uint8), "H x W"),
        (np.zeros((2, 8, 8, 3), np.uint8), "H x W"),
        (np.zeros((8, 8, 3), np.int32), "dtype int32"),
        (np.zeros((8, 8, 3), bool), "dtype bool"),
        (np.full((8, 8, 3), 2.0, np.float32), r"\[0, 1\]"),
        (np.full((8, 8, 3), np.nan, np.float32), "NaN"),
        (np.zeros((0, 8, 3), np.uint8), "empty"),
        ("image.png", "type str"),
        ([[1, 2], [3, 4]], "type list"),
    ],
)
def test_bad_inputs_raise_value_error(bad, match):
    with pytest.raises(ValueError, match=match):
        gradient_field(bad)


@pytest.mark.parametrize("low, high", [(-1, 100), (200, 100), (float("nan"), 100), ("50", 200)])
def test_bad_thresholds(low, high):
    with pytest.raises(ValueError, match="threshold"):
        gradient_field(np.zeros((8, 8), np.uint8), low=low, high=high)
