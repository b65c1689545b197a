"""Label-fraction subsets: nested, seeded, reproducible by name, recorded in the run directory."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from depth_fixtures import make_nyu_labeled_mat, make_nyu_splits_mat  # noqa: E402

from grmc_plugin.data.labels import (  # noqa: E402
    LabeledSubset,
    labeled_order,
    labeled_subset,
    num_labeled,
    read_subset_file,
    select_labeled_subset,
    subset_from_names,
    write_subset_file,
)
from grmc_plugin.data.nyu import NYULabeledMat  # noqa: E402
from grmc_plugin.errors import ConfigError, DataFormatError  # noqa: E402

NAMES = [f"data/nyu2_train/scene_{i // 50:03d}/{i}.jpg" for i in range(795)]


@pytest.mark.parametrize("seed", [0, 1, 17])
def test_subsets_are_nested_prefixes(seed):
    subsets = [set(select_labeled_subset(NAMES, fraction=f, seed=seed)) for f in (0.01, 0.03, 0.05, 0.10, 1.0)]
    assert [len(s) for s in subsets] == [8, 24, 40, 80, 795]  # rounded: 7.95, 23.85, 39.75, 79.5
    for small, large in zip(subsets, subsets[1:]):
        assert small < large
    order = labeled_order(NAMES, seed=seed)
    assert sorted(order) == list(range(795))
    assert subsets[1] == set(order[:24])
    assert set(select_labeled_subset(NAMES, num_labels=24, seed=seed)) == subsets[1]


def test_seed_and_order_independence():
    a = select_labeled_subset(NAMES, fraction=0.05, seed=0)
    assert a == select_labeled_subset(NAMES, fraction=0.05, seed=0) and a == sorted(a)
    assert a != select_labeled_subset(NAMES, fraction=0.05, seed=1)
    # the choice follows the names, not their position
    shuffled = NAMES[::-1]
    b = select_labeled_subset(shuffled, fraction=0.05, seed=0)
    assert {shuffled[i] for i in b} == {NAMES[i] for i in a}
    # an integer length behaves like names "0".."N-1"
    assert select_labeled_subset(100, fraction=0.1, seed=3) == select_labeled_subset([str(i) for i in range(100)], fraction=0.1, seed=3)


def test_counts_and_argument_errors():
    assert num_labeled(10, fraction=0.01) == 1  # never empty
    assert num_labeled(100, fraction=0.03) == 3 and num_labeled(5, fraction=0.5) == 3 and num_labeled(7, num_labels=7) == 7
    assert len(select_labeled_subset(3, fraction=0.001)) == 1
    for kwargs in ({"fraction": 0.0}, {"fraction": -0.1}, {"fraction": 1.01}, {"fraction": float("nan")}, {"fraction": True}):
        with pytest.raises(ConfigError, match="label fraction must be"):
            select_labeled_subset(10, **kwargs)
    with pytest.raises(ConfigError, match=r"a percentage\? 10 % is 0\.1"):
        select_labeled_subset(10, fraction=10)
    with pytest.raises(ConfigError, match="num_labels must be between 1 and the dataset size 10, got 11"):
        select_labeled_subset(10, num_labels=11)
    with pytest.raises(ConfigError, match="num_labels must be between 1"):
        select_labeled_subset(10, num_labels=0)
    with pytest.raises(ConfigError, match="exactly one of"):
        select_labeled_subset(10)
    with pytest.raises(ConfigError, match="exactly one of"):
        select_labeled_subset(10, fraction=0.1, num_labels=1)
    with pytest.raises(ConfigError, match="empty"):
        select_labeled_subset([], fraction=0.1)


def test_subset_file_roundtrip_atomic(tmp_path):
    names = [NAMES[i] for i in select_labeled_subset(NAMES, fraction=0.03)]
    run = tmp_path / "run"
    run.mkdir()
    written = write_subset_file(run, names)
    assert written == run / "labeled_subset.txt"
    assert written.read_text().splitlines() == names
    assert read_subset_file(run) == names and read_subset_file(written) == names
    assert [p.name for p in run.iterdir()] == ["labeled_subset.txt"]  # no temp files left behind
    with pytest.raises(ConfigError, match="cannot be written one-per-line"):
        write_subset_file(tmp_path / "x.txt", ["ok", "two\nlines"])
    assert not (tmp_path / "x.txt").exists()
    with pytest.raises(DataFormatError, match=r"nope\.txt: labeled-subset file not found"):
        read_subset_file(tmp_path / "nope.txt")


def test_labeled_subset_wrapper_on_real_layout(tmp_path):
    path, written = make_nyu_labeled_mat(tmp_path / "nyu_depth_v2_labeled.mat", n=12, size=(8, 12))
    make_nyu_splits_mat(tmp_path / "splits.mat", list(range(1, 11)), [11, 12])
    ds = NYULabeledMat(path, split="train")
    sub = labeled_subset(ds, fraction=0.3, seed=0)
    assert isinstance(sub, LabeledSubset) and len(sub) == 3
    assert sub.names == [ds.names[i] for i in sub.indices] and sub.eigen_crop == ds.eigen_crop
    for j, i in enumerate(sub.indices):
        assert sub[j]["name"] == ds.names[i]
        assert (sub[j]["rgb"] == written["images"][ds.indices[i]]).all()
    assert set(labeled_subset(ds, fraction=0.1, seed=0).indices) <= set(sub.indices)
    sub.write(tmp_path)
    again = subset_from_names(ds, read_subset_file(tmp_path), source=str(tmp_path / "labeled_subset.txt"))
    assert again.indices == sub.indices
    with pytest.raises(DataFormatError, match=r"labeled_subset\.txt: 1 of 2 recorded names are not in the dataset.*'ghost'"):
        subset_from_names(ds, [ds.names[0], "ghost"], source="labeled_subset.txt")
    with pytest.raises(ConfigError, match="outside the dataset of 10 samples"):
        LabeledSubset(ds, [0, 10])


def test_wrapper_without_names_attribute():
    base = [{"name": f"s{i}"} for i in range(20)]
    sub = labeled_subset(base, num_labels=4, seed=2)
    assert len(sub) == 4 and sub.names == [f"s{i}" for i in sub.indices]
    with pytest.raises(DataFormatError, match="not unique"):
        labeled_subset([{"name": "a"}, {"name": "a"}], num_labels=1)
