"""Make3D Test134 / Train400 in the archives' real folder layout."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io

sys.path.insert(0, str(Path(__file__).parent))
from depth_fixtures import make_make3d_dir  # noqa: E402

from grmc_plugin.data import open_dataset
from grmc_plugin.data.depth_datasets import detect_depth_format  # noqa: E402
from grmc_plugin.data.make3d import Make3DDataset  # noqa: E402
from grmc_plugin.errors import DataFormatError  # noqa: E402

IMAGE_SIZE = (64, 48)  # rows x cols: portrait like the real 2272 x 1704


@pytest.fixture()
def make3d(tmp_path):
    return make_make3d_dir(tmp_path / "make3d", n_test=3, n_train=2, image_size=IMAGE_SIZE)


@pytest.mark.parametrize("split,n", [("test", 3), ("train", 2)])
def test_make3d_pairs_values_native_sizes(make3d, split, n):
    root, written = make3d
    assert detect_depth_format(root) == "make3d"
    ds = open_dataset(root, split=split)
    assert isinstance(ds, Make3DDataset) and len(ds) == n
    assert ds.image_dir.name == ("Test134" if split == "test" else "Train400Img")
    by_stem = {w["stem"]: w for w in written[split]}
    for i in range(n):
        s = ds[i]
        stem = ds.stems[i]
        assert s["name"] == f"{ds.image_dir.name}/img-{stem}.jpg"
        assert s["rgb"].shape == (*IMAGE_SIZE, 3) and s["rgb"].dtype == np.uint8
        np.testing.assert_array_equal(s["rgb"], by_stem[stem]["rgb"])
        assert s["depth"].shape == (55, 305) and s["depth"].dtype == np.float32
        np.testing.assert_allclose(s["depth"], by_stem[stem]["depth"], rtol=1e-6)  # channel 3, metres
        expected_mask = (by_stem[stem]["depth"] > 0) & (by_stem[stem]["depth"] < 70.0)
        np.testing.assert_array_equal(s["mask"], expected_mask)
        assert not s["mask"][0, :5].any()  # the 81.92 m laser maximum is not a measurement
    assert set(Make3DDataset(root, split=split, load_depth=False)[0]) == {"rgb", "name"}


def test_make3d_nested_and_image_dir_paths(make3d, tmp_path):
    root, _ = make3d
    assert len(Make3DDataset(root / "Test134", split="test")) == 3  # pointing at the image folder itself
    outer = tmp_path / "outer"
    outer.mkdir()
    shutil.move(str(root), str(outer / "make3d"))  # archives extracted one level deeper
    assert len(open_dataset(outer, split="test")) == 3


def test_make3d_mismatched_pairs_listed(make3d):
    root, written = make3d
    stem = written["test"][1]["stem"]
    (root / "Gridlaserdata" / f"depth_sph_corr-{stem}.mat").unlink()
    scipy.io.savemat(str(root / "Gridlaserdata" / "depth_sph_corr-orphan.mat"), {"Position3DGrid": np.zeros((55, 305, 4))})
    with pytest.raises(DataFormatError) as exc:
        Make3DDataset(root, split="test")
    msg = str(exc.value)
    assert "Test134" in msg and "Gridlaserdata" in msg and "do not pair up by stem" in msg
    assert f"img-{stem}.jpg" in msg and "depth_sph_corr-orphan.mat" in msg
    assert "1 image(s) without depth" in msg and "1 depth file(s) without image" in msg


def test_make3d_missing_folders(make3d):
    root, _ = make3d
    shutil.rmtree(root / "Train400Depth")
    with pytest.raises(DataFormatError, match=r"no Make3D train depth folder \(looked for Train400Depth/"):
        Make3DDataset(root, split="train")
    assert len(Make3DDataset(root, split="train", load_depth=False)) == 2
    shutil.rmtree(root / "Test134")
    with pytest.raises(DataFormatError, match=r"no Make3D test image folder \(looked for Test134 or Test134Img/"):
        Make3DDataset(root, split="test")


def test_make3d_bad_depth_files(make3d):
    root, written = make3d
    stems = sorted(w["stem"] for w in written["test"])
    first = root / "Gridlaserdata" / f"depth_sph_corr-{stems[0]}.mat"
    scipy.io.savemat(str(first), {"Depth": np.zeros((55, 305))})
    with pytest.raises(DataFormatError, match=rf"depth_sph_corr-{stems[0]}\.mat: no variable 'Position3DGrid'.*\['Depth'\]"):
        Make3DDataset(root, split="test")  # the first file is checked at open time
    scipy.io.savemat(str(first), {"Position3DGrid": np.zeros((55, 305))})
    with pytest.raises(DataFormatError, match=r"Position3DGrid has shape \(55, 305\).*expected rows x cols x 4"):
        Make3DDataset(root, split="test")
    scipy.io.savemat(str(first), {"Position3DGrid": np.full((55, 305, 4), 5000.0)})
    with pytest.raises(DataFormatError, match=r"looks like millimetres"):
        Make3DDataset(root, split="test")
    first.write_bytes(b"garbage")
    with pytest.raises(DataFormatError, match=r"not a readable MATLAB \.mat file"):
        Make3DDataset(root, split="test")
    # a later file is only read at item time, and the error names it
    scipy.io.savemat(str(first), {"Position3DGrid": np.ones((55, 305, 4))})
    later = root / "Gridlaserdata" / f"depth_sph_corr-{stems[2]}.mat"
    later.write_bytes(b"")
    ds = Make3DDataset(root, split="test")
    ds[0]
    with pytest.raises(DataFormatError, match=rf"depth_sph_corr-{stems[2]}\.mat"):
        ds[2]
    img = root / "Test134" / f"img-{stems[1]}.jpg"
    img.write_bytes(b"not a jpeg")
    with pytest.raises(DataFormatError, match=rf"img-{stems[1]}\.jpg: cannot decode the image"):
        ds[1]


def test_make3d_nonfinite_depth_masked(make3d):
    root, written = make3d
    stem = sorted(w["stem"] for w in written["test"])[0]
    grid = np.full((55, 305, 4), 10.0)
    grid[3, 4, 3] = np.nan
    scipy.io.savemat(str(root / "Gridlaserdata" / f"depth_sph_corr-{stem}.mat"), {"Position3DGrid": grid})
    ds = Make3DDataset(root, split="test")
    with pytest.warns(UserWarning, match="1 non-finite"):
        s = ds[0]
    assert s["depth"][3, 4] == 0 and not s["mask"][3, 4] and s["mask"].sum() == 55 * 305 - 1 and ds.nonfinite_pixels == 1
