"""``benchmarks/run_curves.py``: a demo run's curves as numbers, over every seed and every resumed log."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from helpers import load_script

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "run_curves.py"


def _module():
    return load_script(SCRIPT)


def _log(run: Path, version: int, rows: list[dict]) -> None:
    f = run / "logs" / f"version_{version}" / "metrics.csv"
    f.parent.mkdir(parents=True)
    keys = sorted({k for r in rows for k in r})
    with open(f, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def test_fine_tuning_curves_are_means_over_seeds_and_resumed_logs_merge(tmp_path, capsys):
    rc = _module()
    for seed, d1 in enumerate((0.30, 0.40, 0.50)):
        run = tmp_path / "finetune" / "grmc" / "labels10" / f"seed{seed}"
        _log(run, 0, [{"step": 24, "val/d1": d1}, {"step": 9, "train/loss": 1.0, "epoch": 0}])
        # a resume logs to version_1; its step 49 is the one that counts, its 24 replaces version_0's
        _log(run, 1, [{"step": 49, "val/d1": d1 + 0.1}] + ([{"step": 24, "val/d1": 0.9}] if seed == 2 else []))
    _log(tmp_path / "frozen" / "random" / "labels10" / "seed0", 0, [{"step": 24, "val/d1": 0.2}])
    _log(tmp_path / "finetune" / "grmc" / "labels100" / "seed0", 0, [{"step": 24, "val/d1": 0.7}])
    lines = rc.finetune_curves(tmp_path, labels=10)
    assert lines == ["finetune grmc       10 labels, 3 seeds, val/d1 at step: 24:0.533 49:0.500",
                     "frozen   random     10 labels, 1 seeds, val/d1 at step: 24:0.200"]
    assert len(rc.finetune_curves(tmp_path)) == 3


def test_pretraining_windows_give_mean_min_max_and_the_probe(tmp_path, capsys):
    rc = _module()
    run = tmp_path / "pretrain" / "grmc" / "seed1"
    _log(run, 0, [{"step": 0, "probe/d1": 0.41, "probe/rel": 0.55}]
         + [{"step": s, "train/loss": 7.0 - s / 10, "train/pos_sim": 0.1} for s in (4, 9, 14, 19)]
         + [{"step": 20, "probe/d1": 0.45, "probe/rel": 0.50}])
    lines = rc.pretrain_curves(tmp_path, [(0, 9), (10, 19)])
    assert lines[0] == "grmc seed 1: probe d1 / rel at step 0:0.410/0.550 20:0.450/0.500"
    assert lines[1].startswith("  steps 0-9: loss 6.350 [6.100, 6.600]; pos_sim 0.100 [0.100, 0.100]; neg_sim -")
    assert lines[2].startswith("  steps 10-19: loss 5.350 [5.100, 5.600]")
    assert rc.main([str(tmp_path), "--windows", "0-19"]) == 0
    assert "steps 0-19: loss 5.850" in capsys.readouterr().out


def test_a_directory_that_is_no_demo_run_is_one_line(tmp_path, capsys):
    rc = _module()
    assert rc.main([str(tmp_path)]) == 2
    assert str(tmp_path) in capsys.readouterr().err
    with pytest.raises(SystemExit):
        rc.main([str(tmp_path), "--windows", "9-3"])
