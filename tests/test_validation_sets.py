"""The labeled sets the probe and the fine-tuning validation curves read: the train split by default,
spread over the file, and never the images a run trains on."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from depth_fixtures import make_nyu_data_zip, make_nyu_test_zip
from grmc_plugin.config import FinetuneConfig, ProbeConfig
from grmc_plugin.data import open_dataset
from grmc_plugin.data.depth_datasets import open_validation_set
from grmc_plugin.errors import ConfigError, DataFormatError


@pytest.fixture
def nyu_zip(tmp_path):
    path, written = make_nyu_data_zip(tmp_path / "nyu_data.zip", n_train=8, n_test=3, size=(32, 32))
    return path, [w["rgb_member"] for w in written["train"]]


def _names(dataset):
    return [dataset[i]["name"] for i in range(len(dataset))]


def test_samples_are_spread_over_the_file_and_skip_the_excluded_ones(nyu_zip):
    path, members = nyu_zip
    names = _names(open_dataset(path, split="train"))
    assert _names(open_validation_set(str(path), num_images=4)) == [names[i] for i in (0, 2, 4, 6)]
    # 6 left after excluding 0 and 2: picks 0, 1, 3, 4 of them
    assert _names(open_validation_set(str(path), num_images=4, exclude={0, 2})) == [names[i] for i in (1, 3, 5, 6)]
    assert _names(open_validation_set(str(path), exclude={7})) == names[:7]
    assert len(open_validation_set(str(path), num_images=100)) == 8


def test_probe_and_validation_read_the_train_split_by_default(nyu_zip, tmp_path):
    from grmc_plugin.training import build_probe

    path, _ = nyu_zip
    assert ProbeConfig().split == "train" and FinetuneConfig().data.val_split == "train"
    method = SimpleNamespace(input_size=(32, 32), input_mean=(0.5,) * 3, input_std=(0.5,) * 3)
    probe = build_probe(ProbeConfig(data=str(path), num_train=4, num_val=2), method)
    assert len(probe.train_images) == 4 and len(probe.val_images) == 2
    test_zip, _ = make_nyu_test_zip(tmp_path / "nyu_test.zip", n=6, size=(32, 32))
    with pytest.raises(DataFormatError, match="nyu_test.zip.*split must be 'test'"):
        build_probe(ProbeConfig(data=str(test_zip), num_train=4, num_val=2), method)
    # asked for explicitly, the test file is probed
    assert len(build_probe(ProbeConfig(data=str(test_zip), split="test", num_train=4, num_val=2), method).val_images) == 2


def test_validation_on_the_training_file_leaves_out_the_labeled_subset(nyu_zip):
    from grmc_plugin.data.labels import labeled_subset
    from grmc_plugin.finetuning import _validation_loader

    path, _ = nyu_zip
    cfg = FinetuneConfig.from_dict({"data": {"path": str(path), "val_data": str(path), "val_images": 8,
                                             "num_workers": 0}, "trainer": {"val_every_n_steps": 1}})
    base = open_dataset(path, split="train")
    labeled = labeled_subset(base, num_labels=3, seed=0)
    val = _validation_loader(cfg, None, labeled).dataset.dataset
    assert len(val) == 5 and not set(_names(val)) & set(labeled.names)
    with pytest.raises(ConfigError, match="every sample of it is labeled"):
        _validation_loader(cfg, None, None)
    # another split of the same file, or another file, is used as it is
    cfg.data.val_split = "test"
    assert len(_validation_loader(cfg, None, None).dataset.dataset) == 3
