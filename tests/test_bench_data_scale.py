"""``benchmarks/bench_data_scale.py`` keeps working: a tiny run writes an ``nyu_data.zip`` and measures it.

The file it writes is read back with ``NYUDataZip`` to check it has the real
layout, and the report must hold a row per setting with the workers' memory
(``/proc``, so Linux only) and the ``grmc pretrain --data`` line.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_data_scale.py"

pytestmark = pytest.mark.skipif(not Path("/proc/self/smaps_rollup").is_file(), reason="needs Linux /proc")


def test_written_file_has_the_nyu_data_zip_layout(tmp_path):
    from grmc_plugin.data.nyu import NYUDataZip

    spec = importlib.util.spec_from_file_location("bench_data_scale", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    path = module.write_nyu_data_zip(tmp_path / "nyu_data.zip", 130, (24, 32), n_test=3)
    train, test = NYUDataZip(path, split="train"), NYUDataZip(path, split="test")
    assert (len(train), len(test)) == (130, 3)
    sample = train[129]
    assert sample["rgb"].shape == (24, 32, 3) and sample["depth"].shape == (24, 32) and sample["mask"].any()
    assert sample["name"].startswith("data/nyu2_train/") and test[2]["depth"].max() > 1.0  # 16-bit mm test split


@pytest.mark.slow
def test_tiny_run_reports_every_setting(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", CUDA_VISIBLE_DEVICES="")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run([sys.executable, str(SCRIPT), "--tiny", "--zip-dir", str(tmp_path)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    rows = [line for line in proc.stdout.splitlines() if re.match(r"\| 200 \|", line)]
    assert len(rows) == 2, proc.stdout
    cells = [[c.strip() for c in row.strip("|").split("|")] for row in rows]
    assert [c[3] for c in cells] == ["0", "2"]
    assert all(float(c[1]) >= 0 and float(c[4]) > 0 for c in cells)  # index seconds, images/s
    assert cells[0][6] == "-" and len(re.findall(r"\d+ / \d+", cells[1][6])) == 2  # one RSS / USS per worker
    assert re.search(r"`grmc pretrain --data nyu_data_200_48x64\.zip --max-steps 1` \(resnet18, 1 worker\): \d+ s", proc.stdout)
    assert (tmp_path / "nyu_data_200_48x64.zip").is_file()  # kept in --zip-dir, reused next time
