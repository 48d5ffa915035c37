"""``pumhil latency``: can this PC hold 1 kHz? A bare periodic loop at the loop's own settings.

As LinuxCNC's latency-test and cyclictest do, but with exactly what ``pumhil run``'s loop does
between two cycles (pumhil/rt/loop.py ``_Clock``): a process pinned to ``loop.cpu``, SCHED_FIFO
at ``loop.priority`` (or the normal scheduler with ``loop.scheduler: other``), memory locked,
1 ns timer slack, absolute deadlines, sleep until ``loop.spin_s`` before each, then spin. It
records how late each wake-up is and measures the machine's steal time (a VM's host taking
the CPU away) over the test. The verdict compares the longest stall with what a run tolerates:
the sample window (a later TPDO is a missing sample), the late-cycle threshold, and the drives'
command watchdog (5 periods without an RPDO stop the stage).
"""

from __future__ import annotations

import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from pumhil.exitcodes import EXIT_BAD_INPUT, EXIT_BUS_FAILURE, EXIT_OK

__all__ = ["LatencyResult", "measure", "steal_ticks", "summarise", "verdict", "main"]

#: The drives' command watchdog, periods without an RPDO (docs/protocol.md section 6.1).
WATCHDOG_PERIODS = 5


def steal_ticks() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs from /proc/stat; (0, 0) where it is not there."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def _periodic(period_ns: int, spin_ns: int, n: int, settings: tuple, conn: Any) -> None:
    """The child: set up as the loop does, then ``n`` periods; sends the lateness (ns)."""
    from pumhil.rt.osrt import setup_realtime

    warnings = setup_realtime(*settings)
    late = np.empty(n, dtype=np.int64)
    mono, sleep = time.monotonic_ns, time.sleep
    deadline = mono() + period_ns
    for i in range(n):
        now = mono()
        wake = deadline - spin_ns
        if now < wake:
            sleep((wake - now) * 1e-9)
        while mono() < deadline:
            pass
        t = mono()
        late[i] = t - deadline
        deadline += period_ns
        if t >= deadline:  # as the loop: no burst of catch-up cycles after a stall
            deadline += period_ns * ((t - deadline) // period_ns + 1)
    conn.send((warnings, late))
    conn.close()


@dataclass
class LatencyResult:
    seconds: float
    period_s: float
    lateness_us: np.ndarray
    steal_share: float       # of all CPU time over the test
    warnings: list[str]
    settings: str


def measure(stage: Any, seconds: float) -> LatencyResult:
    """Run the bare periodic loop for ``seconds`` in a process of its own."""
    lc = stage.loop
    period_ns = int(round(lc.period_s * 1e9))
    n = max(1, int(seconds / lc.period_s))
    ctx = mp.get_context("spawn")
    r, w = ctx.Pipe(duplex=False)
    settings = (lc.priority, lc.cpu, lc.realtime, lc.scheduler == "fifo")
    proc = ctx.Process(target=_periodic, args=(period_ns, int(lc.spin_s * 1e9), n, settings, w),
                       name="pumhil-latency")
    s0 = steal_ticks()
    proc.start()
    w.close()
    warnings, late = r.recv()
    proc.join(5.0)
    s1 = steal_ticks()
    total = s1[1] - s0[1]
    how = (f"CPU {lc.cpu if lc.cpu is not None else 'last'}, "
           f"{'SCHED_FIFO ' + str(lc.priority) if lc.scheduler == 'fifo' else 'normal scheduler'}"
           f"{'' if lc.realtime else ', real time off'}, spin {lc.spin_s * 1e6:.0f} us")
    return LatencyResult(seconds, lc.period_s, late / 1000.0,
                         (s1[0] - s0[0]) / total if total > 0 else 0.0, list(warnings), how)


def summarise(late_us: np.ndarray) -> dict[str, float]:
    """Wake-up lateness percentiles and maximum, us."""
    if not len(late_us):
        return {"p50": 0.0, "p99": 0.0, "p99_9": 0.0, "max": 0.0}
    p50, p99, p999 = np.percentile(late_us, [50, 99, 99.9])
    return {"p50": float(p50), "p99": float(p99), "p99_9": float(p999), "max": float(late_us.max())}


def verdict(res: LatencyResult, stage: Any) -> tuple[bool, list[str]]:
    """Whether a 1 kHz run can be expected to hold, and the lines that say why."""
    s = summarise(res.lateness_us)
    lc, sc = stage.loop, stage.safety
    window_us = lc.sample_timeout_s * 1e6
    late_us = sc.late_threshold_s * 1e6
    watchdog_us = WATCHDOG_PERIODS * res.period_s * 1e6
    over_late = int(np.sum(res.lateness_us > late_us))
    lines = [f"longest stall {s['max']:.0f} us: against the sample window {window_us:.0f} us, "
             f"the late-cycle threshold {late_us:.0f} us, the drives' watchdog "
             f"{watchdog_us:.0f} us ({WATCHDOG_PERIODS} periods)",
             f"wake-ups later than {late_us:.0f} us: {over_late} of {len(res.lateness_us)}"]
    ok = s["max"] < watchdog_us and s["p99_9"] < late_us
    fixes = []
    if res.warnings:
        fixes += [f"fix: {w}" for w in res.warnings]
    if res.steal_share > 0.01:
        fixes.append(f"fix: {res.steal_share * 100:.1f} % of the CPU time was stolen by the "
                     f"VM's host: use a dedicated machine, or a VM with pinned, dedicated CPUs")
    if s["max"] >= watchdog_us:
        fixes.append("fix: a stall as long as the drives' watchdog stops the stage: isolate the "
                     "loop's CPU (isolcpus=, nohz_full=), a PREEMPT_RT kernel, no VM")
    elif s["p99_9"] >= late_us:
        fixes.append("fix: too many late wake-ups: isolate the loop's CPU (isolcpus=), raise "
                     "loop.spin_s, or use --lockstep on the simulator")
    return ok, lines + fixes


def render(res: LatencyResult, ok: bool, lines: list[str]) -> str:
    s = summarise(res.lateness_us)
    head = (f"latency over {res.seconds:g} s at {1 / res.period_s:g} Hz ({res.settings}): "
            f"wake-up lateness p50 {s['p50']:.1f}, p99 {s['p99']:.1f}, p99.9 {s['p99_9']:.1f}, "
            f"max {s['max']:.0f} us; steal time {res.steal_share * 100:.2f} %")
    tail = ("ok: this PC can be expected to hold 1 kHz" if ok
            else "error: this PC cannot be expected to hold 1 kHz without stops")
    return "\n".join([head, *lines, tail])


def main(args: Any) -> int:
    from pumhil.config import load_stage

    if not (0 < args.seconds <= 3600):
        print(f"pumhil: error: --seconds {args.seconds}: must be in (0, 3600]", file=sys.stderr)
        return EXIT_BAD_INPUT
    stage = load_stage(args.stage, args.overrides)
    res = measure(stage, args.seconds)
    ok, lines = verdict(res, stage)
    print(render(res, ok, lines))
    if args.json:
        import json
        from pathlib import Path

        Path(args.json).write_text(json.dumps(
            {"seconds": res.seconds, "lateness_us": summarise(res.lateness_us),
             "steal_share": res.steal_share, "ok": ok, "lines": lines,
             "settings": res.settings}, indent=2) + "\n")
    return EXIT_OK if ok else EXIT_BUS_FAILURE
