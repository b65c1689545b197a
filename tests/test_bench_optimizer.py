"""``benchmarks/bench_optimizer.py`` keeps working: one row per thread count, a time for each Adam variant."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_optimizer.py"


@pytest.mark.slow
def test_two_steps_time_every_adam_variant():
    spec = importlib.util.spec_from_file_location("bench_optimizer", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    report = module.main(["--arch", "resnet18", "--head", "fcrn", "--threads", "1", "--steps", "2"])
    rows = [line for line in report.splitlines() if line.startswith("| 1 |")]
    assert len(rows) == 1
    times = [float(t) for t in re.findall(r"([0-9.]+) ms", rows[0])]
    assert len(times) == len(module.VARIANTS) and all(t > 0 for t in times)
    assert "M parameters" in report and "for-loop" in report
