"""NYU Depth v2 loaders (nyu_data.zip, labeled .mat + splits.mat, nyu_test.zip), format detection,
and the fine-tuning transforms, on tiny files built in the real on-disk layouts."""

from __future__ import annotations

import pickle
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from depth_fixtures import (  # noqa: E402
    make_nyu_data_zip,
    make_nyu_labeled_mat,
    make_nyu_splits_mat,
    make_nyu_test_zip,
    rewrite_zip,
)

from grmc_plugin.data import nyu as nyu_mod  # noqa: E402
from grmc_plugin.data import open_dataset
from grmc_plugin.data.depth_datasets import detect_depth_format  # noqa: E402
from grmc_plugin.data.nyu import EIGEN_CROP, NYUDataZip, NYULabeledMat, NYUTestZip, eigen_crop_slices  # noqa: E402
from grmc_plugin.data.transforms_depth import DepthEvalTransform, DepthTrainTransform  # noqa: E402
from grmc_plugin.errors import DataFormatError  # noqa: E402

SIZE = (48, 64)  # H x W, deliberately non-square so a wrong transpose shows


@pytest.fixture(scope="module")
def data_zip(tmp_path_factory):
    return make_nyu_data_zip(tmp_path_factory.mktemp("nyu") / "nyu_data.zip", n_train=8, n_test=4, size=SIZE)


@pytest.fixture(scope="module")
def labeled(tmp_path_factory):
    d = tmp_path_factory.mktemp("mat")
    path, written = make_nyu_labeled_mat(d / "nyu_depth_v2_labeled.mat", n=10, size=SIZE)
    make_nyu_splits_mat(d / "splits.mat", train_idx=[1, 2, 4, 7, 8, 10], test_idx=[3, 5, 6, 9])
    return path, written


# ----------------------------------------------------------------------------- nyu_data.zip


@pytest.mark.parametrize("split,n", [("train", 8), ("test", 4)])
def test_data_zip_values_in_metres(data_zip, split, n):
    path, written = data_zip
    ds = open_dataset(path, split=split)
    assert isinstance(ds, NYUDataZip) and len(ds) == n
    assert f"[{split}]: {n} samples; the complete file has " in ds.describe()
    for i in (0, n - 1):
        s, w = ds[i], written[split][i]
        assert s["rgb"].dtype == np.uint8 and s["rgb"].shape == (*SIZE, 3)
        assert s["depth"].dtype == np.float32 and s["depth"].shape == SIZE and s["mask"].dtype == bool
        assert s["name"] == w["rgb_member"]
        np.testing.assert_array_equal(s["rgb"], w["rgb"])
        np.testing.assert_allclose(s["depth"], w["depth"], rtol=0, atol=1e-6)
        assert s["mask"][0, 0] == np.False_  # train: saturated 10 m; test: 0 (hole)
        assert s["mask"].sum() == s["mask"].size - 1
    if split == "train":  # 8-bit PNG: value 51 -> 2 m exactly
        raw = written[split][0]["raw"]
        assert float(ds[0]["depth"][1, 1]) == pytest.approx(raw[1, 1] / 255.0 * 10.0)
        assert float(ds[0]["depth"].max()) == pytest.approx(10.0)
    else:  # 16-bit millimetres
        assert float(ds[0]["depth"][1, 1]) == pytest.approx(written[split][0]["raw"][1, 1] / 1000.0)
    # the train jpg is lossy but the loader returns the right picture (not BGR, not transposed)
    assert np.abs(ds[0]["rgb"].astype(int) - written[split][0]["rgb_source"]).mean() < 12


def test_data_zip_rgb_only_never_reads_depth(data_zip, tmp_path):
    src, written = data_zip
    depth_members = {w["depth_member"]: b"not a png" for w in written["train"]}
    broken = rewrite_zip(src, tmp_path / "nyu_data.zip", replace=depth_members)
    ds = open_dataset(broken, split="train", load_depth=False)
    s = ds[3]
    assert set(s) == {"rgb", "name"} and s["rgb"].shape == (*SIZE, 3)
    # ... while the labeled view names the unreadable member
    with pytest.raises(DataFormatError, match=r"nyu_data\.zip member 'data/nyu2_train/.*\.png'.*cannot decode"):
        open_dataset(broken, split="train")[0]


def test_data_zip_reopens_per_process_and_pickles(data_zip, monkeypatch):
    ds = NYUDataZip(data_zip[0], split="test")
    ds[0]
    first = ds._rgb._fh
    assert ds._rgb._file() is first  # same process: handle reused
    monkeypatch.setattr(nyu_mod.os, "getpid", lambda: -12345)  # as seen from a forked DataLoader worker
    assert ds._rgb._file() is not first
    monkeypatch.undo()
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._rgb._fh is None
    np.testing.assert_array_equal(clone[1]["depth"], ds[1]["depth"])


def test_data_zip_reads_one_item_in_constant_work(tmp_path, monkeypatch):
    """Reading an item costs one seek + one read of about its own size, whatever the archive holds.

    The index is flat arrays (no per-member Python objects a worker would
    copy), and no ZipFile is opened after indexing.
    """
    import zipfile as zipfile_mod

    small, _ = make_nyu_data_zip(tmp_path / "small.zip", n_train=4, n_test=1, size=SIZE)
    big, _ = make_nyu_data_zip(tmp_path / "big.zip", n_train=300, n_test=1, size=SIZE)
    reads: list[int] = []

    class CountingFile:
        def __init__(self, fh):
            self.fh = fh

        def seek(self, *a):
            return self.fh.seek(*a)

        def read(self, n=-1):
            assert n >= 0, "a member read must never read to the end of the file"
            data = self.fh.read(n)
            reads.append(len(data))
            return data

    costs = {}
    for path in (small, big):
        ds = NYUDataZip(path, split="train")
        assert ds._rgb.offsets.dtype == np.int64 and isinstance(ds._rgb.offsets, np.ndarray)
        assert not isinstance(ds.names, list) and ds.names[:2] == list(ds.rgb_members[:2])
        ds._rgb._fh, ds._rgb._pid = CountingFile(open(path, "rb")), nyu_mod.os.getpid()
        monkeypatch.setattr(zipfile_mod, "ZipFile", None)  # any ZipFile use now fails
        reads.clear()
        ds._rgb.read(0)
        costs[path.name] = (len(reads), sum(reads), int(ds._rgb.compressed[0]))
        monkeypatch.undo()
    (n_small, bytes_small, size_small), (n_big, bytes_big, size_big) = costs["small.zip"], costs["big.zip"]
    assert n_small == n_big == 1
    assert bytes_small - size_small == bytes_big - size_big  # header + slack, not archive-dependent
    ds = NYUDataZip(big, split="train")
    for obj in (ds, ds._rgb, ds._depth):  # no Python object per item anywhere in the index
        assert not [k for k, v in vars(obj).items() if isinstance(v, (list, tuple, dict, set)) and len(v) >= 300]


def test_data_zip_with_forked_workers(data_zip):
    ds = NYUDataZip(data_zip[0], split="train")
    ds[0]  # open in the parent first: workers must not share this handle
    loader = torch.utils.data.DataLoader(
        _Mapped(ds, DepthEvalTransform()), batch_size=2, num_workers=2, multiprocessing_context="fork"
    )
    batches = list(loader)
    depth = torch.cat([b["depth"] for b in batches])
    expected = torch.stack([torch.from_numpy(w["depth"])[None] for w in data_zip[1]["train"]])
    assert torch.allclose(depth, expected, atol=1e-6)


class _Mapped(torch.utils.data.Dataset):
    def __init__(self, ds, t):
        self.ds, self.t = ds, t

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        return self.t(self.ds[i])


def test_data_zip_errors(data_zip, tmp_path):
    src, written = data_zip
    raw = src.read_bytes()
    trunc = tmp_path / "truncated.zip"
    trunc.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataFormatError, match=r"truncated\.zip: not a readable zip archive"):
        NYUDataZip(trunc)
    with pytest.raises(DataFormatError, match=r"truncated\.zip: not a readable zip"):
        open_dataset(trunc)

    no_csv = rewrite_zip(src, tmp_path / "no_csv.zip", drop=["data/nyu2_train.csv"])
    with pytest.raises(DataFormatError, match=r"no_csv\.zip: expected member 'data/nyu2_train\.csv'"):
        NYUDataZip(no_csv, split="train")
    NYUDataZip(no_csv, split="test")  # the other split is still fine

    gone = written["train"][2]["rgb_member"]
    missing = rewrite_zip(src, tmp_path / "missing.zip", drop=[gone])
    with pytest.raises(DataFormatError, match=rf"missing\.zip: 1 path\(s\) listed in 'data/nyu2_train\.csv'.*line 3: '{gone}'"):
        NYUDataZip(missing, split="train")

    bad_rgb = rewrite_zip(src, tmp_path / "badimg.zip", replace={written["test"][1]["rgb_member"]: b"\x89PNG garbage"})
    ds = NYUDataZip(bad_rgb, split="test")
    ds[0]
    with pytest.raises(DataFormatError, match=r"badimg\.zip member 'data/nyu2_test/00001_colors\.png': cannot decode the image"):
        ds[1]

    bad_row = rewrite_zip(src, tmp_path / "badrow.zip", replace={"data/nyu2_test.csv": b"data/nyu2_test/00000_colors.png\n"})
    with pytest.raises(DataFormatError, match=r"badrow\.zip member 'data/nyu2_test\.csv' line 1: expected 'rgb_path,depth_path'"):
        NYUDataZip(bad_row, split="test")


def test_data_zip_corrupt_member_crc(data_zip, tmp_path):
    src, written = data_zip
    stored = rewrite_zip(src, tmp_path / "stored.zip", compression=zipfile.ZIP_STORED)
    member = written["test"][0]["depth_member"]
    with zipfile.ZipFile(stored) as zf:
        info = zf.getinfo(member)
    data = bytearray(stored.read_bytes())
    start = nyu_mod.local_data_offset(stored, info)
    data[start + 40 : start + 60] = b"\x00" * 20  # bit rot inside the member
    stored.write_bytes(bytes(data))
    ds = NYUDataZip(stored, split="test")
    with pytest.raises(DataFormatError, match=rf"stored\.zip: member '{member}' is corrupt"):
        ds[0]


def test_data_zip_nested_folder_and_header(data_zip, tmp_path):
    """A re-zipped archive (extra top folder, header row) still resolves the CSV paths."""
    src, written = data_zip
    out = tmp_path / "rezipped.zip"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == "data/nyu2_test.csv":
                data = b"rgb,depth\n" + data
            zout.writestr("nyu_data/" + info.filename, data)
    ds = open_dataset(out, split="test")
    assert len(ds) == 4 and ds.names[0] == "nyu_data/" + written["test"][0]["rgb_member"]
    np.testing.assert_allclose(ds[3]["depth"], written["test"][3]["depth"], atol=1e-6)


# ----------------------------------------------------------------------------- labeled .mat


def test_labeled_mat_splits_and_layout(labeled):
    path, written = labeled
    assert detect_depth_format(path) == "nyu_labeled_mat"
    train = open_dataset(path, split="train")
    test = open_dataset(path, split="test")
    assert isinstance(train, NYULabeledMat) and (len(train), len(test)) == (6, 4)
    assert len(NYULabeledMat(path, split="all")) == 10
    assert list(test.indices) == [2, 4, 5, 8]  # 1-based testNdxs [3, 5, 6, 9]
    s = test[1]
    assert s["rgb"].shape == (*SIZE, 3) and s["depth"].shape == SIZE  # 48 x 64, not 64 x 48
    np.testing.assert_array_equal(s["rgb"], written["images"][4])
    np.testing.assert_array_equal(s["depth"], written["depths"][4])
    assert s["name"] == "nyu_depth_v2_labeled.mat#0005" and s["mask"].all()
    rgb_only = NYULabeledMat(path, split="train", load_depth=False)[0]
    assert set(rgb_only) == {"rgb", "name"}
    assert tuple(train.eigen_crop) == EIGEN_CROP


def test_labeled_mat_splits_v73_and_explicit_path(labeled, tmp_path):
    path, written = labeled
    sp = make_nyu_splits_mat(tmp_path / "my_splits.mat", [10, 9], [1], version="7.3")
    ds = NYULabeledMat(path, split="train", splits=sp)
    assert list(ds.indices) == [9, 8]
    np.testing.assert_array_equal(ds[0]["rgb"], written["images"][9])


def test_labeled_mat_errors(tmp_path):
    d = tmp_path
    no_depths, _ = make_nyu_labeled_mat(d / "nodepth.mat", n=3, keys=("images",))
    with pytest.raises(DataFormatError, match=r"nodepth\.mat: no 'depths' dataset"):
        NYULabeledMat(no_depths, split="all")
    assert len(NYULabeledMat(no_depths, split="all", load_depth=False)) == 3  # pretraining needs no depth

    no_images, _ = make_nyu_labeled_mat(d / "noimg.mat", n=3, keys=("depths",))
    with pytest.raises(DataFormatError, match=r"noimg\.mat: no 'images' dataset"):
        NYULabeledMat(no_images, split="all")

    ok, _ = make_nyu_labeled_mat(d / "ok.mat", n=4)
    with pytest.raises(DataFormatError, match=r"ok\.mat: split 'train' needs NYU's splits\.mat.*not found at .*splits\.mat"):
        NYULabeledMat(ok, split="train")
    nokeys = make_nyu_splits_mat(d / "nokeys.mat", [1], [2], keys=("trainNdxs",))
    with pytest.raises(DataFormatError, match=r"nokeys\.mat: missing variable 'testNdxs'"):
        NYULabeledMat(ok, split="test", splits=nokeys)
    zero_based = make_nyu_splits_mat(d / "zero.mat", [0, 1], [2, 3])
    with pytest.raises(DataFormatError, match=r"zero\.mat: trainNdxs holds indices 0\.\.1, outside 1\.\.4"):
        NYULabeledMat(ok, split="train", splits=zero_based)
    with pytest.raises(DataFormatError, match=r"zero\.mat: not a MATLAB v7\.3 \(HDF5\) file.*it is splits\.mat"):
        NYULabeledMat(zero_based, split="all")

    import h5py

    wrong = d / "wrong.mat"
    with h5py.File(wrong, "w") as f:
        f["images"] = np.zeros((2, 3, 8, 6), np.uint8)
        f["depths"] = np.zeros((2, 6, 8), np.float32)  # H and W swapped relative to images
    with pytest.raises(DataFormatError, match=r"wrong\.mat: 'depths' has shape \(2, 6, 8\); expected \(2, 8, 6\)"):
        NYULabeledMat(wrong, split="all")
    with h5py.File(wrong, "w") as f:
        f["images"] = np.zeros((2, 8, 6, 3), np.uint8)  # already "python order": not the official file
    with pytest.raises(DataFormatError, match=r"wrong\.mat: 'images' has shape \(2, 8, 6, 3\); expected \(N, 3, W, H\)"):
        NYULabeledMat(wrong, split="all", load_depth=False)

    trunc = d / "trunc.mat"
    trunc.write_bytes(ok.read_bytes()[:1500])  # an interrupted download: signature there, data not
    with pytest.raises(DataFormatError, match=r"trunc\.mat: cannot open as HDF5 / MATLAB v7\.3 \(truncated or corrupt"):
        open_dataset(trunc, split="all")

    mm, _ = make_nyu_labeled_mat(d / "mm.mat", n=2, depth_scale=1000.0)
    with pytest.raises(DataFormatError, match=r"mm\.mat 'depths'\[0\]: depth values reach \d+.*looks like millimetres"):
        NYULabeledMat(mm, split="all")


def test_labeled_mat_nonfinite_depth_masked_and_counted(tmp_path):
    path, written = make_nyu_labeled_mat(tmp_path / "nan.mat", n=2, nonfinite=5)
    ds = NYULabeledMat(path, split="all")
    with pytest.warns(UserWarning, match=r"nan\.mat 'depths' image 1: 5 non-finite depth pixels masked out"):
        s = ds[0]
    assert ds.nonfinite_pixels == 5
    assert np.isfinite(s["depth"]).all() and (s["depth"].reshape(-1)[:5] == 0).all()
    assert not s["mask"].reshape(-1)[:5].any() and s["mask"].reshape(-1)[5:].all()


# ----------------------------------------------------------------------------- nyu_test.zip


@pytest.mark.parametrize("compression", [zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED])
def test_test_zip_values_and_crop(tmp_path, compression):
    path, written = make_nyu_test_zip(tmp_path / "nyu_test.zip", n=4, size=SIZE, compression=compression)
    assert detect_depth_format(path) == "nyu_test_zip"
    ds = open_dataset(path, split="test")
    assert isinstance(ds, NYUTestZip) and len(ds) == 4
    assert ds.eigen_crop == written["crop"] and ds.eigen_crop != EIGEN_CROP
    for i in range(4):
        s = ds[i]
        np.testing.assert_array_equal(s["rgb"], written["rgb"][i])
        np.testing.assert_array_equal(s["depth"], written["depth"][i])
        assert s["mask"][0, 0] == np.False_ and s["mask"].sum() == s["mask"].size - 1
    rows, cols = eigen_crop_slices(ds.eigen_crop)
    t, b, l, r = written["crop"]
    assert ds[0]["depth"][rows, cols].shape == (b - t + 1, r - l + 1)  # inclusive
    assert set(NYUTestZip(path, load_depth=False)[0]) == {"rgb", "name"}


def test_eigen_crop_real_size():
    rows, cols = eigen_crop_slices(EIGEN_CROP)
    assert np.zeros((480, 640))[rows, cols].shape == (440, 592)


def test_test_zip_errors(tmp_path):
    mm, _ = make_nyu_test_zip(tmp_path / "mm.zip", depth_scale=1000.0)
    with pytest.raises(DataFormatError, match=r"mm\.zip member 'eigen_test_depth\.npy' image 0: depth values reach \d{4}.*millimetres"):
        NYUTestZip(mm)
    short, _ = make_nyu_test_zip(tmp_path / "short.zip", n=4, depth_shape=(3, *SIZE))
    with pytest.raises(DataFormatError, match=r"short\.zip member 'eigen_test_depth\.npy': shape \(3, 48, 64\).*expected \(4, 48, 64\)"):
        NYUTestZip(short)
    nodepth, _ = make_nyu_test_zip(tmp_path / "nodepth.zip", members=("eigen_test_rgb.npy", "eigen_test_crop.npy"))
    with pytest.raises(DataFormatError, match=r"nodepth\.zip: missing member\(s\) \['eigen_test_depth\.npy'\]"):
        NYUTestZip(nodepth)
    assert len(NYUTestZip(nodepth, load_depth=False)) == 4
    ok, _ = make_nyu_test_zip(tmp_path / "ok.zip")
    with pytest.raises(DataFormatError, match=r"ok\.zip: nyu_test\.zip holds only the 654 Eigen test images"):
        open_dataset(ok, split="train")
    badcrop, _ = make_nyu_test_zip(tmp_path / "badcrop.zip", crop=EIGEN_CROP)  # 480x640 crop on 48x64 images
    with pytest.raises(DataFormatError, match=r"badcrop\.zip member 'eigen_test_crop\.npy': crop .* does not fit 48x64"):
        NYUTestZip(badcrop)
    # a truncated member (the array is shorter than its header says)
    trunc = tmp_path / "trunc.zip"
    with zipfile.ZipFile(ok) as zin, zipfile.ZipFile(trunc, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            zout.writestr(info.filename, data[:-100] if info.filename == "eigen_test_rgb.npy" else data)
    with pytest.raises(DataFormatError, match=r"trunc\.zip member 'eigen_test_rgb\.npy': \d+ bytes but its header promises"):
        NYUTestZip(trunc)


def test_test_zip_nonfinite_never_nan(tmp_path):
    path, written = make_nyu_test_zip(tmp_path / "t.zip", n=2)
    # inject NaN/inf by rewriting the depth member
    import io

    depth = written["depth"].copy()
    depth[1, 5, 5], depth[1, 6, 6] = np.nan, np.inf
    buf = io.BytesIO()
    np.save(buf, depth)
    fixed = rewrite_zip(path, tmp_path / "nan.zip", replace={"eigen_test_depth.npy": buf.getvalue()}, compression=zipfile.ZIP_STORED)
    ds = NYUTestZip(fixed)
    with pytest.warns(UserWarning, match="2 non-finite"):
        s = ds[1]
    assert np.isfinite(s["depth"]).all() and not s["mask"][5, 5] and not s["mask"][6, 6] and ds.nonfinite_pixels == 2


# ----------------------------------------------------------------------------- detection


def test_detection_errors_name_file_and_expectation(tmp_path):
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    with pytest.raises(DataFormatError, match=r"notes\.txt: unrecognised file.*expected a DenseDepth nyu_data\.zip"):
        open_dataset(txt)
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as zf:
        zf.writestr("readme.md", "x")
    with pytest.raises(DataFormatError, match=r"other\.zip: zip with an unknown layout.*'readme\.md'.*expected"):
        open_dataset(other)
    with pytest.raises(DataFormatError, match=r"missing\.zip: no such file"):
        open_dataset(tmp_path / "missing.zip")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(DataFormatError, match=r"empty_dir: directory is not a Make3D folder"):
        open_dataset(tmp_path / "empty_dir")
    ok, _ = make_nyu_test_zip(tmp_path / "ok.zip")
    with pytest.raises(DataFormatError, match=r"nyu_test_zip format does not take option\(s\) \['splits'\]"):
        open_dataset(ok, split="test", splits="x.mat")


# ----------------------------------------------------------------------------- transforms


def _sample(h=6, w=8):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    depth = np.arange(h * w, dtype=np.float32).reshape(h, w) + 1.0
    mask = np.zeros((h, w), bool)
    mask[:, :2] = True  # asymmetric, so a flip shows
    return {"rgb": rgb, "depth": depth, "mask": mask, "name": "s"}


def test_train_transform_flip_moves_rgb_depth_mask_together():
    s = _sample()
    out = DepthTrainTransform(hflip_p=1.0, channel_swap_p=0.0)(s)
    assert out["image"].dtype == torch.float32 and out["image"].shape == (3, 6, 8)
    assert out["depth"].shape == (1, 6, 8) and out["mask"].dtype == torch.bool and out["name"] == "s"
    img = out["image"].permute(1, 2, 0).numpy() * 255
    for y, x in [(0, 0), (2, 5), (5, 7)]:  # pixel (y, x) came from (y, W-1-x) in all three arrays
        np.testing.assert_allclose(img[y, x], s["rgb"][y, 7 - x], atol=1e-4)
        assert out["depth"][0, y, x].item() == s["depth"][y, 7 - x]
        assert out["mask"][0, y, x].item() == s["mask"][y, 7 - x]
    none = DepthTrainTransform(hflip_p=0.0, channel_swap_p=0.0)(s)
    np.testing.assert_array_equal(none["depth"][0].numpy(), s["depth"])
    assert torch.allclose(none["image"], torch.from_numpy(s["rgb"]).permute(2, 0, 1).float() / 255)


def test_train_transform_channel_swap_only_permutes_channels():
    s = _sample()
    t = DepthTrainTransform(hflip_p=0.0, channel_swap_p=1.0, seed=1)
    seen = set()
    for _ in range(40):
        out = t(s)
        img = (out["image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        perm = [next(c for c in range(3) if np.array_equal(img[..., k], s["rgb"][..., c])) for k in range(3)]
        assert sorted(perm) == [0, 1, 2] and perm != [0, 1, 2]
        seen.add(tuple(perm))
        np.testing.assert_array_equal(out["depth"][0].numpy(), s["depth"])  # geometry untouched
        np.testing.assert_array_equal(out["mask"][0].numpy(), s["mask"])
    assert len(seen) >= 3


def test_train_transform_probabilities_and_seed():
    s = _sample()
    t = DepthTrainTransform(channel_swap_p=0.0, seed=7)
    flips = [t(s)["depth"][0, 0, 0].item() != s["depth"][0, 0] for _ in range(200)]
    assert 70 < sum(flips) < 130  # p = 0.5
    t2 = DepthTrainTransform(channel_swap_p=0.0, seed=7)
    assert [t2(s)["depth"][0, 0, 0].item() != s["depth"][0, 0] for _ in range(200)] == flips  # reproducible
    with pytest.raises(ValueError, match="hflip_p must be a probability"):
        DepthTrainTransform(hflip_p=1.5)


def test_resize_bilinear_rgb_nearest_depth():
    s = _sample(12, 16)
    out = DepthEvalTransform(size=(6, 20))(s)
    assert out["image"].shape == (3, 6, 20) and out["depth"].shape == (1, 6, 20) and out["mask"].shape == (1, 6, 20)
    assert set(np.unique(out["depth"].numpy())) <= set(np.unique(s["depth"]))  # nearest: no invented depths
    assert out["mask"][0, :, 0].all() and not out["mask"][0, :, -1].any()
    t = DepthTrainTransform(size=(6, 20), hflip_p=1.0, channel_swap_p=0.0)(s)
    assert t["mask"][0, :, -1].all() and not t["mask"][0, :, 0].any()
    # rgb-only samples (pretraining) work too
    assert set(DepthEvalTransform()({"rgb": s["rgb"], "name": "x"})) == {"image", "name"}


def test_transform_on_real_layout_sample(data_zip):
    ds = NYUDataZip(data_zip[0], split="test")
    out = DepthTrainTransform(hflip_p=1.0, channel_swap_p=0.0)(ds[0])
    expected = np.ascontiguousarray(data_zip[1]["test"][0]["depth"][:, ::-1])
    np.testing.assert_allclose(out["depth"][0].numpy(), expected, atol=1e-6)
    assert out["mask"][0, 0, -1].item() is False  # the hole at (0, 0) moved to (0, W-1)


def test_member_table_reads_members_with_long_local_extra_fields(tmp_path):
    """A local header whose extra field is longer than the read-ahead slack (zipfile reads these fine)."""
    import struct

    from grmc_plugin.data.nyu import ZipMemberTable

    path = tmp_path / "extra.zip"
    payloads = {"tiny.bin": b"12345", "big.bin": bytes(range(256)) * 40}
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in payloads.items():
            for method in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                info = zipfile.ZipInfo(f"{method}/{name}")
                info.compress_type = method
                info.extra = struct.pack("<HH", 0xCAFE, 400) + b"x" * 400  # an unknown, well-formed extra block
                zf.writestr(info, data)
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        table = ZipMemberTable(path, zf, names)
        for i, name in enumerate(names):
            assert table.read(i) == zf.read(name) == payloads[name.split("/")[1]]
    table.close()
