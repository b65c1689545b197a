"""``benchmarks/bench_data_scale.py`` keeps working: a tiny run writes an ``nyu_data.zip`` and measures it.

The file it writes is read back with ``NYUDataZip`` to check it has the real
layout, and the report must hold a row per setting with the workers' memory
(``/proc``, so Linux only) and the ``grmc pretrain --data`` line.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from helpers import load_script

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_data_scale.py"

pytestmark = pytest.mark.skipif(not Path("/proc/self/smaps_rollup").is_file(), reason="needs Linux /proc")


def test_written_file_has_the_nyu_data_zip_layout(tmp_path):
    from grmc_plugin.data.nyu import NYUDataZip

    path = load_script(SCRIPT).write_nyu_data_zip(tmp_path / "nyu_data.zip", 130, (24, 32), n_test=3)
    train, test = NYUDataZip(path, split="train"), NYUDataZip(path, split="test")
    assert (len(train), len(test)) == (130, 3)
    sample = train[129]
    assert sample["rgb"].shape == (24, 32, 3) and sample["depth"].shape == (24, 32) and sample["mask"].any()
    assert sample["name"].startswith("data/nyu2_train/") and test[2]["depth"].max() > 1.0  # 16-bit mm test split


@pytest.mark.slow
def test_tiny_run_reports_every_setting(tmp_path, capsys):
    # the script's main here; it measures each setting in a fresh process of its own, as it does for a user
    assert load_script(SCRIPT).main(["--tiny", "--zip-dir", str(tmp_path)]) == 0
    stdout = capsys.readouterr().out
    rows = [line for line in stdout.splitlines() if re.match(r"\| 200 \|", line)]
    assert len(rows) == 2, stdout
    cells = [[c.strip() for c in row.strip("|").split("|")] for row in rows]
    assert [c[3] for c in cells] == ["0", "2"]
    assert all(float(c[1]) >= 0 and float(c[4]) > 0 for c in cells)  # index seconds, images/s
    assert cells[0][6] == "-" and len(re.findall(r"\d+ / \d+", cells[1][6])) == 2  # one RSS / USS per worker
    assert re.search(r"`grmc pretrain --data nyu_data_200_48x64\.zip --max-steps 1` \(resnet18, 1 worker\): \d+ s", stdout)
    assert (tmp_path / "nyu_data_200_48x64.zip").is_file()  # kept in --zip-dir, reused next time
