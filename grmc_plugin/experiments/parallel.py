"""``grmc benchmark --jobs N``: the benchmark's cells in N worker processes.

A 2-core CPU trains these small models faster as two one-thread processes than
as one two-thread process (convolutions at 72x96 scale poorly across threads),
and a cell's numbers depend on the number of torch threads it ran with (float
sums are ordered differently). So the workers each run one cell at a time with
a fixed thread count, and ``grmc benchmark --profile cpu`` runs every cell with
one thread: its table is the same with ``--jobs 1``, ``--jobs 2`` or
``--jobs 16``, on any number of cores.

The pretraining cells are submitted first; a fine-tuning cell is submitted as
soon as the encoder it starts from exists. Workers write only their own cells'
directories (the resumable store of :mod:`~grmc_plugin.experiments.cells`);
the parent then assembles the results with the ordinary serial pass, which
finds every cell finished.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, NamedTuple

from grmc_plugin.errors import ConfigError, GrmcError
from grmc_plugin.registry import UnknownNameError

if TYPE_CHECKING:  # pragma: no cover
    from grmc_plugin.experiments.benchmark import BenchmarkSettings
    from grmc_plugin.experiments.grid import _Run

__all__ = ["usable_cores", "job_count", "torch_threads", "fill_cells"]


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS / Windows
        return os.cpu_count() or 1


def job_count(s: "BenchmarkSettings") -> int:
    """The worker processes for ``s.jobs`` (0: one per usable core, at most 8, and 1 on a GPU)."""
    from grmc_plugin.runtime import resolve_device

    if s.jobs:
        return int(s.jobs)
    return 1 if resolve_device(s.device) == "cuda" else max(1, min(8, usable_cores()))


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads (unchanged for ``None``)."""
    import torch

    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


class _Done(NamedTuple):
    """What a worker reports for one cell."""

    encoder: str | None  # a pretraining cell's encoder
    failures: dict[str, str]  # run dir -> error
    trained: int
    evaluated: int


_WORKER: dict[str, Any] = {}


def _worker_start(settings: "BenchmarkSettings", threads: int, plugins: list[str]) -> None:
    # Ctrl-C reaches the whole process group: the parent stops the workers, who must not print tracebacks.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import torch

        from grmc_plugin.experiments.cells import _Cells, _import_baselines
        from grmc_plugin.experiments.grid import _evaluation_sets, _plan, _Run
        from grmc_plugin.registry import import_plugins

        torch.set_num_threads(threads)
        import_plugins(plugins)  # a third-party method or head registers in this process too
        _import_baselines()
        out = Path(settings.out)
        _WORKER["run"] = _Run(settings, out, _plan(settings), _evaluation_sets(settings), _Cells(out))
    except Exception as err:  # raised again by the first task, so the parent reports it (not "a worker died")
        _WORKER["error"] = err


def _worker_run() -> "_Run":
    if "error" in _WORKER:
        err = _WORKER["error"]
        if isinstance(err, UnknownNameError):  # e.g. a method registered in a notebook, not in an importable module
            raise ConfigError(f"{err} (in a --jobs worker process: register it in a module and pass --import "
                              "MODULE, or run with --jobs 1)") from None
        raise err
    return _WORKER["run"]


def _report(run: "_Run", encoder: str | None, before: tuple[int, int]) -> _Done:
    failures = dict(run.failures)
    run.failures.clear()
    run.failed.clear()
    return _Done(encoder, failures, run.cells.trained - before[0], run.cells.evaluated - before[1])


def _pretrain_task(source: tuple[str | None, int | None], key: tuple[str, str, int]) -> _Done:
    from grmc_plugin.experiments.grid import _pretrain_one

    run = _worker_run()
    before = (run.cells.trained, run.cells.evaluated)
    return _report(run, _pretrain_one(run, source, *key), before)


def _finetune_task(index: int, encoders: dict[tuple[str, str, int], str], num_train: int) -> _Done:
    from grmc_plugin.experiments.grid import _finetune_cell_rows

    run = _worker_run()
    before = (run.cells.trained, run.cells.evaluated)
    _finetune_cell_rows(run, run.plan.finetunes[index], encoders, num_train)
    return _report(run, None, before)


def _needs(run: "_Run", cell: dict[str, Any]) -> tuple[str, str, int] | None:
    """The pretraining ``(method, arch, seed)`` a fine-tuning cell starts from (``None``: none)."""
    from grmc_plugin.experiments.grid import _pretrain_seed_for
    from grmc_plugin.registry import get_method

    if not get_method(cell["method"]).requires_training:
        return None
    return cell["method"], run.plan.archs[cell["head"]], _pretrain_seed_for(run.s, run.plan, cell["seed"])


def fill_cells(run: "_Run", jobs: int, threads: int) -> int:
    """Train and evaluate every unfinished cell of ``run`` in ``jobs`` processes; returns the cells they ran.

    Failures are recorded in ``run.given_up`` (the serial pass reports them
    without trying again); an error in the settings of a finished cell, or a
    bug, stops the whole run as it would without ``--jobs``.
    """
    from grmc_plugin.experiments.grid import _num_train, _pretraining_keys, _unlabeled_source
    from grmc_plugin.experiments.cells import _advance
    from grmc_plugin.registry import imported_plugins

    source = _unlabeled_source(run)  # rendered once, here, before any worker reads it
    num_train = _num_train(run.s)
    waiting: dict[tuple[str, str, int], list[int]] = {}
    ready: list[int] = []
    for index, cell in enumerate(run.plan.finetunes):
        need = _needs(run, cell)
        (waiting.setdefault(need, []) if need else ready).append(index)
    encoders: dict[tuple[str, str, int], str] = {}
    ran = 0
    context = multiprocessing.get_context("spawn")  # fork after OpenMP started can deadlock
    pool = ProcessPoolExecutor(jobs, mp_context=context, initializer=_worker_start,
                               initargs=(run.s, threads, imported_plugins()))
    futures: dict[Future, tuple[str, Any]] = {}
    try:
        for key in _pretraining_keys(run.plan):
            futures[pool.submit(_pretrain_task, source, key)] = ("pretrain", key)
        for index in ready:
            futures[pool.submit(_finetune_task, index, {}, num_train)] = ("finetune", index)
        while futures:
            finished, _ = wait(futures, return_when=FIRST_COMPLETED)
            for future in finished:
                kind, key = futures.pop(future)
                done = future.result()
                run.given_up.update(done.failures)
                run.cells.trained += done.trained
                run.cells.evaluated += done.evaluated
                ran += bool(done.trained or done.evaluated)
                _advance(run.cells.progress)
                if kind == "pretrain" and done.encoder is not None:
                    encoders[key] = done.encoder
                    for index in waiting.pop(key, []):
                        futures[pool.submit(_finetune_task, index, dict(encoders), num_train)] = ("finetune", index)
                elif kind == "pretrain":  # its fine-tuning cells cannot run: the serial pass reports them
                    _advance(run.cells.progress, len(waiting.pop(key, [])))
    except BrokenProcessPool as err:
        _stop(pool)
        raise GrmcError(f"{run.out}: a benchmark worker process died ({err}); out of memory? Rerun with fewer "
                        "--jobs: finished cells are kept") from None
    except BaseException:
        _stop(pool)  # an error, a bug or Ctrl-C: do not wait hours for the running cells
        raise
    pool.shutdown(wait=True)
    return ran


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the workers now (their cells resume on the next run)."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
