"""``grmc benchmark --jobs N`` and ``grmc demo --jobs N``: cells in N worker processes.

A 2-core CPU trains these small models faster as two one-thread processes than
as one two-thread process (convolutions at 72x96 scale poorly across threads),
and a cell's numbers depend on the number of torch threads it ran with (float
sums are ordered differently). So the workers each run one cell at a time with
a fixed thread count, and ``grmc benchmark --profile cpu`` and ``grmc demo``
run every cell with one thread: their tables are the same with ``--jobs 1``,
``--jobs 2`` or ``--jobs 16``, on any number of cores.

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
from typing import TYPE_CHECKING, Any, Callable, Hashable, Iterator, Mapping, NamedTuple, Sequence, Tuple

import torch

from grmc_plugin.errors import ConfigError, GrmcError
from grmc_plugin.registry import UnknownNameError, import_plugins, imported_plugins
from grmc_plugin.runtime import resolve_device

if TYPE_CHECKING:  # pragma: no cover
    # imported here: grid imports this module (a cycle at the top)
    from grmc_plugin.experiments.benchmark import BenchmarkSettings
    from grmc_plugin.experiments.grid import BenchmarkRun

__all__ = ["usable_cores", "job_count", "torch_threads", "run_in_workers", "worker_state", "fill_cells"]


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS / Windows
        return os.cpu_count() or 1


def job_count(s: "BenchmarkSettings") -> int:
    """The worker processes for ``s.jobs`` (0: one per usable core, at most 8, and 1 on a GPU)."""

    if s.jobs:
        return int(s.jobs)
    return 1 if resolve_device(s.device) == "cuda" else max(1, min(8, usable_cores()))


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads (unchanged for ``None``)."""

    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


#: a task for a worker: a module-level function and its (picklable) arguments
Task = Tuple[Callable[..., Any], tuple]

_WORKER: dict[str, Any] = {}


def _worker_start(build: Callable[..., Any], build_args: tuple, threads: int, plugins: list[str]) -> None:
    # Ctrl-C reaches the whole process group: the parent stops the workers, who must not print tracebacks.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        torch.set_num_threads(threads)
        import_plugins(plugins)  # a third-party method or head registers in this process too
        _WORKER["state"] = build(*build_args)
    except Exception as err:  # raised again by the first task, so the parent reports it (not "a worker died")
        _WORKER["error"] = err


def worker_state() -> Any:
    """What ``build(*build_args)`` returned in this worker process (its error, raised again, if it failed)."""
    if "error" in _WORKER:
        err = _WORKER["error"]
        if isinstance(err, UnknownNameError):  # e.g. a method registered in a notebook, not in an importable module
            raise ConfigError(f"{err} (in a --jobs worker process: register it in a module and pass --import "
                              "MODULE, or run with --jobs 1)") from None
        raise err
    return _WORKER["state"]


def run_in_workers(jobs: int, threads: int, build: Callable[..., Any], build_args: tuple,
                   roots: Mapping[Hashable, Task],
                   dependents: Sequence[tuple[Hashable | None, Callable[[dict], Task]]],
                   on_result: Callable[[Any], Any], *, on_orphans: Callable[[int], None] = lambda n: None,
                   what: str = "a") -> None:
    """Run ``roots`` and their ``dependents`` in ``jobs`` spawned processes of ``threads`` torch threads each.

    Each worker first runs ``build(*build_args)`` (see :func:`worker_state`).
    ``on_result`` gets every task's return value in the parent; for a root it
    returns the value its dependents need (``None``: the root failed, and
    ``on_orphans`` is told how many dependents will not run). A dependent
    ``(key, make)`` is submitted as ``make(values)`` once the root ``key`` has
    a value (at once for ``key=None``); ``values`` maps root keys to values.
    An exception in a task stops every worker and is raised here.
    """

    waiting: dict[Hashable, list[Callable[[dict], Task]]] = {}
    ready: list[Callable[[dict], Task]] = []
    for key, make in dependents:
        (waiting.setdefault(key, []) if key is not None else ready).append(make)
    values: dict[Hashable, Any] = {}
    context = multiprocessing.get_context("spawn")  # fork after OpenMP started can deadlock
    pool = ProcessPoolExecutor(jobs, mp_context=context, initializer=_worker_start,
                               initargs=(build, build_args, threads, imported_plugins()))
    futures: dict[Future, tuple[bool, Hashable]] = {}

    def submit(task: Task, is_root: bool, key: Hashable = None) -> None:
        futures[pool.submit(task[0], *task[1])] = (is_root, key)

    try:
        for key, task in roots.items():
            submit(task, True, key)
        for make in ready:
            submit(make(dict(values)), False)
        while futures:
            finished, _ = wait(futures, return_when=FIRST_COMPLETED)
            for future in finished:
                is_root, key = futures.pop(future)
                value = on_result(future.result())
                if not is_root:
                    continue
                if value is None:
                    on_orphans(len(waiting.pop(key, [])))
                    continue
                values[key] = value
                for make in waiting.pop(key, []):
                    submit(make(dict(values)), False)
    except BrokenProcessPool as err:
        _stop(pool)
        raise GrmcError(f"{what} worker process died ({err}); out of memory? Rerun with fewer --jobs: finished "
                        "cells are kept") from None
    except BaseException:
        _stop(pool)  # an error, a bug or Ctrl-C: do not wait hours for the running cells
        raise
    pool.shutdown(wait=True)


# ======================================================================================
# the benchmark's cells
# ======================================================================================
class _Done(NamedTuple):
    """What a worker reports for one benchmark cell."""

    encoder: str | None  # a pretraining cell's encoder
    failures: dict[str, str]  # run dir -> error
    trained: int
    evaluated: int


def _benchmark_run(settings: "BenchmarkSettings") -> "BenchmarkRun":
    # imported here: grid imports this module (a cycle at the top)
    from grmc_plugin.experiments.cells import Cells
    from grmc_plugin.experiments.grid import BenchmarkRun, evaluation_sets, plan_cells

    out = Path(settings.out)
    return BenchmarkRun(settings, out, plan_cells(settings), evaluation_sets(settings), Cells(out))


def _report(run: "BenchmarkRun", encoder: str | None, before: tuple[int, int]) -> _Done:
    failures = dict(run.failures)
    run.failures.clear()
    run.failed.clear()
    return _Done(encoder, failures, run.cells.trained - before[0], run.cells.evaluated - before[1])


def _pretrain_task(source: tuple[str | None, int | None], key: tuple[str, str, int]) -> _Done:
    # imported here: grid imports this module (a cycle at the top)
    from grmc_plugin.experiments.grid import pretrain_one

    run = worker_state()
    before = (run.cells.trained, run.cells.evaluated)
    return _report(run, pretrain_one(run, source, *key), before)


def _finetune_task(index: int, encoders: dict[tuple[str, str, int], str], num_train: int) -> _Done:
    # imported here: grid imports this module (a cycle at the top)
    from grmc_plugin.experiments.grid import finetune_cell_rows

    run = worker_state()
    before = (run.cells.trained, run.cells.evaluated)
    finetune_cell_rows(run, run.plan.finetunes[index], encoders, num_train)
    return _report(run, None, before)


def fill_cells(run: "BenchmarkRun", jobs: int, threads: int) -> int:
    """Train and evaluate every unfinished cell of ``run`` in ``jobs`` processes; returns the cells they ran.

    Failures are recorded in ``run.given_up`` (the serial pass reports them
    without trying again); an error in the settings of a finished cell, or a
    bug, stops the whole run as it would without ``--jobs``.
    """
    # imported here: grid imports this module (a cycle at the top)
    from grmc_plugin.experiments.cells import advance_progress
    from grmc_plugin.experiments.grid import pretraining_key, pretraining_keys, train_pool_size, unlabeled_source

    source = unlabeled_source(run)  # rendered once, here, before any worker reads it
    num_train = train_pool_size(run.s)
    ran = 0

    def on_result(done: _Done) -> str | None:
        nonlocal ran
        run.given_up.update(done.failures)
        run.cells.trained += done.trained
        run.cells.evaluated += done.evaluated
        ran += bool(done.trained or done.evaluated)
        advance_progress(run.cells.progress)
        return done.encoder

    def finetune(index: int) -> Callable[[dict], Task]:
        return lambda encoders: (_finetune_task, (index, encoders, num_train))

    roots = {key: (_pretrain_task, (source, key)) for key in pretraining_keys(run.plan)}
    dependents = [(pretraining_key(run, cell["method"], run.plan.archs[cell["head"]], cell["seed"]), finetune(index))
                  for index, cell in enumerate(run.plan.finetunes)]
    run_in_workers(jobs, threads, _benchmark_run, (run.s,), roots, dependents, on_result,
                   on_orphans=lambda n: advance_progress(run.cells.progress, n), what=f"{run.out}: a benchmark")
    return ran


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the workers now (their cells resume on the next run)."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
