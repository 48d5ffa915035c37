"""A campaign on 1 core against 2 (issue 15: at least 1.8 times faster on 2), in the same run.

    python benchmarks/bench_campaign.py                 # the first 48 runs of configs/campaigns/robustness-10hz.yaml
    python benchmarks/bench_campaign.py --runs 0 --repeats 1    # the whole campaign (432 runs), once each
    python benchmarks/bench_campaign.py --dask          # also on a 2-process Dask LocalCluster

The runs go through the command's own path (plan, then executors.execute: --jobs 1 runs in this
process, --jobs 2 on a pool of two processes), alternated 1, 2, 1, 2, ... so that a load from
elsewhere on the machine hits both; it prints each time, the medians, their ratio and the
machine's load average around each measurement (a shared machine: other people's processes
take CPU from both settings, the 2-core one the most; "cores obtained" is the CPU time the runs
got over the wall time: 2.0 on an idle machine with --jobs 2). The tables are checked equal.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pumhil.offline.campaign import executors  # noqa: E402
from pumhil.offline.campaign.plan import plan  # noqa: E402
from pumhil.offline.campaign.spec import load_campaign  # noqa: E402

DEFAULT_SPEC = ROOT / "configs" / "campaigns" / "robustness-10hz.yaml"


def cpu_s() -> float:
    """CPU time of this process and its reaped children (the pool's workers, once it is shut down)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def timed(fn):
    """(wall s, result, load average before, after, CPU s used)."""
    load0, c0 = os.getloadavg()[0], cpu_s()
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out, load0, os.getloadavg()[0], cpu_s() - c0


def dask_cluster_run(tasks):
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        executors.execute(tasks[:2], "dask", scheduler=c.scheduler_address)  # workers import pumhil first
        return timed(lambda: executors.execute(tasks, "dask", scheduler=c.scheduler_address))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("spec", nargs="?", default=str(DEFAULT_SPEC), help="campaign file")
    ap.add_argument("--runs", type=int, default=48, help="the first N runs of the campaign (0: all)")
    ap.add_argument("--repeats", type=int, default=3, help="measurements per setting, alternated")
    ap.add_argument("--dask", action="store_true", help="also on a Dask LocalCluster of 2 worker processes")
    a = ap.parse_args()
    tasks = plan(load_campaign(a.spec)).tasks
    if a.runs:
        tasks = tasks[: a.runs]
    cpus = executors.default_jobs()
    print(f"campaign {a.spec}: {len(tasks)} runs; {cpus} CPUs for this process, os.cpu_count() {os.cpu_count()}")
    times: dict[int, list[float]] = {1: [], 2: []}
    tables = {}
    for rep in range(a.repeats):
        for jobs in (1, 2):
            dt, out, l0, l1, cpu = timed(lambda j=jobs: executors.execute(tasks, "local", jobs=j))
            times[jobs].append(dt)
            tables[jobs] = out
            print(f"  repeat {rep + 1}, --jobs {jobs}: {dt:7.2f} s ({len(tasks) / dt:5.1f} runs/s), "
                  f"CPU {cpu:6.2f} s ({cpu / dt:4.2f} cores obtained), load average {l0:.2f} -> {l1:.2f}",
                  flush=True)
    m1, m2 = statistics.median(times[1]), statistics.median(times[2])
    print(f"median on 1 core: {m1:.2f} s; on 2 cores: {m2:.2f} s; ratio 1 core / 2 cores: {m1 / m2:.2f} "
          f"(pairs: {', '.join(f'{t1 / t2:.2f}' for t1, t2 in zip(times[1], times[2]))})")
    print(f"same table on 1 and 2 cores: {'yes' if tables[1] == tables[2] else 'NO'}")
    if a.dask:
        dt, out, l0, l1, _cpu = dask_cluster_run(tasks)
        print(f"Dask LocalCluster, 2 worker processes: {dt:.2f} s, ratio 1 core / Dask {m1 / dt:.2f}, "
              f"load average {l0:.2f} -> {l1:.2f}; same table: {'yes' if out == tables[1] else 'NO'}")
    return 0 if tables[1] == tables[2] else 1


if __name__ == "__main__":
    sys.exit(main())
