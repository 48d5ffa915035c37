"""Where a campaign's runs execute: a process pool on this machine (``local``, compare's
``run_jobs``) or a Dask cluster (``dask``, the optional extra ``pumhil[dask]``). Both return
the outcomes in the runs' order, whatever order they finish in, and report each finished run
to the progress callback; the table does not depend on the executor.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from pumhil.config.schema import ConfigError
from pumhil.offline.campaign.runner import Task, run_task, task_label
from pumhil.offline.compare import Progress, run_jobs

EXECUTORS = ("local", "dask")
DASK_CONNECT_TIMEOUT_S = 10.0


def default_jobs() -> int:
    """Every CPU this process may run on (its affinity, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def run_local(tasks: list[Task], jobs: int, progress: Progress | None = None) -> list[dict[str, Any]]:
    """``jobs`` processes (1: in this process, no pool)."""
    return run_jobs(run_task, tasks, jobs, progress, task_label)


def _client(scheduler: str) -> Any:
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError("--executor", "dask", "needs dask.distributed, an optional extra: "
                          "pip install 'pumhil[dask]'") from None
    try:
        return Client(scheduler, timeout=DASK_CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError("--scheduler", scheduler, f"no Dask scheduler answers there within "
                          f"{DASK_CONNECT_TIMEOUT_S:g} s ({type(exc).__name__}: {exc}); start one with "
                          f"`dask scheduler` and workers with `dask worker ADDRESS`") from None


def run_dask(tasks: list[Task], scheduler: str, progress: Progress | None = None,
             fn: Callable[[Task], dict[str, Any]] = run_task) -> list[dict[str, Any]]:
    """On the Dask cluster at ``scheduler`` (``tcp://HOST:PORT``, or a LocalCluster's
    address). Each task carries its validated configs: the workers read no file, but must
    have the same pumhil (and any controller plugin) installed."""
    client = _client(scheduler)
    from distributed import as_completed  # there: _client has said what to install

    n = len(tasks)
    if progress is not None:
        progress(0, n, "")
    with client:
        futures = client.map(fn, tasks, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for done, fut in enumerate(as_completed(futures, loop=client.loop), 1):
            fut.result()  # a failed run fails here, with its own exception
            if progress is not None:
                progress(done, n, task_label(tasks[index[fut.key]]))
        return list(client.gather(futures))


def check_executor(executor: str, jobs: int | None, scheduler: str | None) -> None:
    """The executor's flags, before anything is created or run."""
    if executor not in EXECUTORS:
        raise ConfigError("--executor", executor, f"expected one of {', '.join(EXECUTORS)}")
    if executor == "local":
        if scheduler is not None:
            raise ConfigError("--scheduler", scheduler, "only with --executor dask")
        if jobs is not None and jobs < 1:
            raise ConfigError("--jobs", str(jobs), "must be at least 1")
        return
    if scheduler is None:
        raise ConfigError("--executor", "dask", "needs --scheduler tcp://HOST:PORT (the Dask scheduler)")
    if jobs is not None:
        raise ConfigError("--jobs", str(jobs), "the Dask cluster has its own workers: not with --executor dask")


def execute(tasks: list[Task], executor: str, *, jobs: int | None = None, scheduler: str | None = None,
            progress: Progress | None = None) -> list[dict[str, Any]]:
    """Every task's outcome, in order: ``local`` on ``jobs`` processes (default: every CPU
    this process may use), or ``dask`` on the cluster at ``scheduler``."""
    check_executor(executor, jobs, scheduler)
    if executor == "local":
        return run_local(tasks, default_jobs() if jobs is None else jobs, progress)
    assert scheduler is not None
    return run_dask(tasks, scheduler, progress)


__all__ = ["EXECUTORS", "check_executor", "default_jobs", "execute", "run_dask", "run_local"]
