"""``benchmarks/gpu_check.py`` keeps working: a tiny CPU run has every section and a finite GPU-hours figure.

No GPU is needed (and none is used: ``--device cpu``); the tiny run takes
well under a minute on a 2-core CPU. The out-of-memory halving, which only a
GPU would trigger, is tested with a fake measurement.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import math
import re
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_check.py"
SECTIONS = (
    "## GPU check",
    "### 1. Gradient field",
    "### 2. Step time: GradMoCo / MoCo",
    "### 3. Peak GPU memory",
    "### 4. Depth inference",
    "### 5. Estimated GPU-hours",
)


@pytest.fixture(scope="module")
def gpu_check():
    """The script as a module (it is not in a package); registered so its dataclass can resolve its module."""
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["gpu_check"] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop("gpu_check", None)


@pytest.fixture(scope="module")
def tiny_report(gpu_check, tmp_path_factory) -> tuple[str, str]:
    from grmc_plugin.experiments.parallel import torch_threads

    # the script's main in this process (another interpreter would only add its start-up), on one thread,
    # as the suite's two workers share two cores
    out = tmp_path_factory.mktemp("gpu_check") / "report.md"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), torch_threads(1):
        gpu_check.main(["--device", "cpu", "--tiny", "--out", str(out)])
    return printed.getvalue(), out.read_text()


@pytest.mark.slow
def test_tiny_run_has_every_section(tiny_report):
    stdout, written = tiny_report
    assert written == stdout  # --out holds exactly the printed report
    for title in SECTIONS:
        assert title in written, title
    assert "Canny masks equal on" in written and "- Python" in written and "timm" in written
    assert "| n/a |" in written  # no GPU memory on the CPU


@pytest.mark.slow
def test_tiny_run_has_finite_gpu_hours(tiny_report):
    hours = [float(h) for h in re.findall(r"= \*\*([0-9.eE+-]+) GPU-hours\*\*", tiny_report[1])]
    assert len(hours) == 2  # one per encoder
    assert all(math.isfinite(h) and h > 0 for h in hours)


def test_gpu_hours_arithmetic(gpu_check):
    assert gpu_check.gpu_hours(1000.0, 64) == (200 * 792, 44.0)
    steps, _ = gpu_check.gpu_hours(1.0, 48)  # a batch that does not divide the epoch: the last step is partial
    assert steps == 200 * math.ceil(50_688 / 48)


@pytest.mark.slow
def test_fit_batch_halves_on_out_of_memory(gpu_check):
    tried = []

    def measure(batch: int) -> str:
        tried.append(batch)
        if batch > 16:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory (fake)")
        return f"ok at {batch}"

    assert gpu_check.fit_batch(measure, 64, torch.device("cpu")) == ("ok at 16", 16)
    assert tried == [64, 32, 16]
    assert "halved" in gpu_check.batch_note(16, 64) and gpu_check.batch_note(64, 64) == "64"
    with pytest.raises(torch.cuda.OutOfMemoryError):
        gpu_check.fit_batch(lambda b: measure(64), 2, torch.device("cpu"))
