"""Where code runs and how it reports progress: the ``--device`` resolution and the one progress bar.

    >>> resolve_device("cpu"), accelerator_for("cpu")
    ('cpu', 'cpu')
    >>> progress_bar(10, "evaluate", enabled=False, iterable=[1, 2])
    [1, 2]
    >>> sorted(numerics_environment())[:3]
    ['cpu', 'cpu_kernels', 'cuda_device']
"""

from __future__ import annotations

import platform
import sys
from importlib import metadata
from typing import Any, Iterable

import torch

from grmc_plugin._version import __version__
from grmc_plugin.errors import ConfigError

__all__ = ["resolve_device", "accelerator_for", "fast_precision", "progress_bar", "cpu_model", "cpu_record", "numerics_environment", "run_environment",
           "environment_text"]


def resolve_device(name: str) -> str:
    """A ``--device`` value as a torch device: ``"auto"`` is CUDA when torch sees a GPU, else CPU.

    Asking for ``"cuda"`` without one is a one-line error rather than a
    failure deep inside the first ``.to()``.
    """
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda was requested but torch sees no CUDA device")
    return name


def fast_precision(device: str) -> str:
    """The faster of ``"bf16-mixed"`` and ``"32-true"`` for training on ``device``.

    bfloat16 pays only where the hardware has it: a CPU with AVX512-BF16 or
    AMX, a GPU that supports it. Elsewhere torch emulates it, and a CPU step
    is many times slower than in float32.
    """
    if resolve_device(device) == "cuda":
        return "bf16-mixed" if torch.cuda.is_bf16_supported() else "32-true"
    cpu = getattr(torch, "cpu", None)
    native = any(bool(getattr(cpu, name, lambda: False)()) for name in ("_is_avx512_bf16_supported",
                                                                         "_is_amx_tile_supported"))
    return "bf16-mixed" if native else "32-true"


def accelerator_for(device: str) -> str:
    """The Lightning ``accelerator`` for a ``--device`` value (``"auto"`` is left to Lightning)."""
    if device in ("cuda", "gpu"):
        resolve_device("cuda")  # the same error when there is no GPU
        return "gpu"
    return device  # "auto" or "cpu"


def progress_bar(total: int, desc: str, enabled: bool = True, iterable: Iterable | None = None) -> Any:
    """A tqdm bar on stderr over ``iterable`` (or a manual one, ``.update(n)``, without it).

    Disabled, or without tqdm, it is ``iterable`` itself (``None`` for a
    manual bar), so callers need no second code path.
    """
    if not enabled:
        return iterable
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm ships with Lightning
        return iterable
    return tqdm(iterable, total=total, desc=desc, file=sys.stderr, dynamic_ncols=True)


#: the packages whose versions a run's numbers depend on, by distribution name
_NUMERICS_PACKAGES = ("torch", "timm", "lightly", "pytorch-lightning", "numpy", "opencv-python-headless")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else what :mod:`platform` knows."""
    try:  # Linux names the CPU here; platform.processor() is often empty there
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_record() -> dict[str, str]:
    """``{"cpu": model name, "cpu_kernels": the kernels torch picked}``: a CPU run's last digits depend on both."""
    return {"cpu": cpu_model(), "cpu_kernels": torch.backends.cpu.get_cpu_capability()}


def numerics_environment() -> dict[str, Any]:
    """What a run's last digits depend on besides its settings: package versions, CPU and its kernels.

    The same code, settings and seeds give other float sums on a CPU whose
    kernels torch picks differently (AVX2 vs AVX-512) or with another library
    build, so a results file records this next to its numbers: a table that
    does not reproduce can then be told apart from a bug.
    """
    versions = {}
    for name in _NUMERICS_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"python": platform.python_version(), "platform": f"{platform.system()} {platform.machine()}",
            **cpu_record(), "cuda_device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "packages": versions}


def run_environment(seed: int) -> dict[str, Any]:
    """A run directory's ``environment.json``: :func:`numerics_environment` plus the version, the CUDA
    build torch runs on (None on CPU), the seed and the command line."""

    return {"grmc_plugin": __version__, **numerics_environment(),
            "cuda": torch.version.cuda if torch.cuda.is_available() else None, "seed": seed, "argv": list(sys.argv)}


def environment_text(env: dict[str, Any]) -> str:
    """One line for a report: ``Python 3.11.7, Linux x86_64, <cpu> (torch CPU kernels AVX512), torch 2.14.1, ...``."""
    found = env.get("packages", {})
    # in one order, whatever order a results.json round trip gave the keys
    order = [k for k in _NUMERICS_PACKAGES if k in found] + sorted(set(found) - set(_NUMERICS_PACKAGES))
    packages = ", ".join(f"{k} {found[k]}" for k in order if found[k])
    gpu = f", GPU {env['cuda_device']}" if env.get("cuda_device") else ""
    return (f"Python {env.get('python')}, {env.get('platform')}, {env.get('cpu')} (torch CPU kernels "
            f"{env.get('cpu_kernels')}){gpu}; {packages}")
