"""Atomic writes leave files and directories with the user's umask permissions, not mkstemp's 0600."""

import os
import stat

import pytest

from grmc_plugin.io import atomic_directory, atomic_write_bytes, atomic_write_json


@pytest.fixture
def umask():
    def set_mask(mask):
        old = os.umask(mask)
        restore.append(old)

    restore = []
    yield set_mask
    for old in restore:
        os.umask(old)


@pytest.mark.parametrize("mask, file_mode, dir_mode", [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700), (0o002, 0o664, 0o775)])
def test_atomic_writes_respect_the_umask(tmp_path, umask, mask, file_mode, dir_mode):
    umask(mask)
    f = atomic_write_bytes(tmp_path / "a" / "last.ckpt", b"x")
    j = atomic_write_json(tmp_path / "config.json", {"a": 1})
    with atomic_directory(tmp_path / "encoder") as d:
        (d / "model.safetensors").write_bytes(b"y")
    assert stat.S_IMODE(f.stat().st_mode) == file_mode
    assert stat.S_IMODE(j.stat().st_mode) == file_mode
    assert stat.S_IMODE((tmp_path / "encoder").stat().st_mode) == dir_mode
    assert (tmp_path / "encoder" / "model.safetensors").read_bytes() == b"y"
    # The process umask is left as it was.
    assert os.umask(mask) == mask


def test_report_figures_are_world_readable(tmp_path, umask):
    pytest.importorskip("matplotlib")
    import numpy as np

    from grmc_plugin.report import plot_gradient_field

    umask(0o022)
    out = plot_gradient_field(np.zeros((32, 32, 3), np.uint8), tmp_path / "f.png")
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
