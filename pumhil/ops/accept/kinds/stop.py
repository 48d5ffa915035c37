"""``stop``: the operator's stop during a run: latency to the disable, drives reported disabled.

The stop is the run's own SIGINT, as a Ctrl-C at ``pumhil run`` would be.
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pumhil.config import Experiment, StageConfig
from pumhil.exitcodes import EXIT_OPERATOR_STOP
from pumhil.ops.accept.checks import exit_check, read_records, stopped_safely, threshold_check
from pumhil.ops.accept.kinds import base
from pumhil.ops.accept.model import Check, Step
from pumhil.rt.phases import Phase

if TYPE_CHECKING:
    from pumhil.ops.accept.runner import Runner

STOP_METRICS = {"stop_latency_ms": ("ms", "from the operator's signal to the first disable frame"),
                "disabled_after_ms": ("ms", "from the signal until both drives reported disabled")}
#: how long the operator waits for the run to start and its experiment to reach after_s
OPERATOR_PATIENCE_S = 30.0
#: statusword bits of the CiA 402 state, and SWITCH_ON_DISABLED's value in them
STATE_MASK, SWITCH_ON_DISABLED = 0x4F, 0x40


@dataclass
class Stop(base.StepKind):
    """Stop the run ``after_s`` into its experiment (a file, or a gentle sine)."""

    kind = "stop"
    keys = ("after_s", "file", "controller", "thresholds")
    metrics = STOP_METRICS

    stage: StageConfig
    controller: str
    experiment: Experiment
    after: float

    @classmethod
    def prepare(cls, step: Step, ctx: base.Context, where: str) -> Stop | None:
        n0 = len(ctx.v.problems)
        stage = base.step_stage(ctx, step)
        ctrl = base.controller(ctx, step, where)
        after = ctx.v.optional(step.cfg, "after_s", where, 1.0, lo=0.05, hi=600.0)
        if "file" in step.cfg:
            exp = base.experiment(ctx, step, where, "file", stage)
        elif stage is not None:
            data = {"description": "acceptance: the operator stops the run",
                    "duration_s": (after or 1.0) + 5.0,
                    "trajectory": {"kind": "sine", "axis": "x", "amplitude_mm": 0.05,
                                   "frequency_hz": 0.5, "fade_in_s": 0.5},
                    "evaluation": {"start_s": 0.0}}
            exp = base.generated(ctx, step, where, "stop", data, stage)
        else:
            exp = None
        if len(ctx.v.problems) > n0 or stage is None or ctrl is None or exp is None or after is None:
            return None
        return cls(stage, ctrl, exp, after)

    def default_name(self, step: Step) -> str:
        return f"operator stop after {step.cfg.get('after_s', 1.0)} s"

    def run(self, runner: Runner, step: Step) -> None:
        sent: list[int] = []
        res = runner.run(step, self.stage, self.experiment, self.controller, tag="stop",
                         during=lambda: self._operator(runner.out, step, sent),
                         expect_stop=("operator",))
        m = res.metrics
        exit_check(step, res, EXIT_OPERATOR_STOP)
        reason = (m.get("stop") or {}).get("reason")
        step.checks.append(Check("stop reason", reason or "none", "operator",
                                 reason == "operator"))
        step.checks.append(Check("drives reported disabled", m.get("drives_disabled_confirmed"),
                                 "true", m.get("drives_disabled_confirmed") is True))
        vals = _latencies(*read_records(res.out), sent[0]) if sent else {}
        for metric, th in step.thresholds.items():
            step.checks.append(threshold_check(metric, th, vals.get(metric), STOP_METRICS[metric][0]))
        stopped_safely(step, res)

    def _operator(self, out: Path, step: Step, sent: list[int]) -> None:
        """The operator: once the run's experiment is ``after`` s in, SIGINT (its time in
        ``sent``)."""
        end = time.monotonic() + OPERATOR_PATIENCE_S
        folder = None
        while time.monotonic() < end and folder is None:
            for d in sorted(out.glob(f"{step.index:02d}-stop-*")):
                if (d / "snapshot.json").exists():
                    folder = d
            time.sleep(0.02)
        # wait until the experiment is after_s in, by its own time in the records (in
        # lockstep an experiment of after_s + 5 s can end within a second of wall time)
        tail = _RecordsTail(folder / "records.csv") if folder is not None else None
        while tail is not None and time.monotonic() < end:
            t_s = tail.experiment_time_s()
            if (t_s is not None and t_s >= self.after) or tail.ended():
                break  # (or the run has ended before: the checks say so)
            time.sleep(0.005)
        if tail is not None:
            tail.close()
        sent.append(time.monotonic_ns())
        # to the main thread, where Python runs signal handlers: a SIGINT a helper thread
        # took would wait for the main thread's next bytecode (up to its 20 ms poll)
        main = threading.main_thread().ident
        assert main is not None
        signal.pthread_kill(main, signal.SIGINT)


def _latencies(c: dict[str, int], d: Any, sent_ns: int) -> dict[str, float | None]:
    """From the signal to the first disable frame, and until both drives reported disabled."""
    lat = dis = None
    since = d[:, c["t_rpdo_ns"]] >= sent_ns
    after = np.nonzero(since & (d[:, c["cw_x"]] == 0))[0]
    if len(after):
        lat = (d[after[0], c["t_rpdo_ns"]] - sent_ns) / 1e6
    off = np.nonzero(since
                     & ((d[:, c["status_x"]].astype(int) & STATE_MASK) == SWITCH_ON_DISABLED)
                     & ((d[:, c["status_y"]].astype(int) & STATE_MASK) == SWITCH_ON_DISABLED))[0]
    if len(off):
        dis = (d[off[0], c["t_rpdo_ns"]] - sent_ns) / 1e6
    return {"stop_latency_ms": lat, "disabled_after_ms": dis}


class _RecordsTail:
    """The newest experiment time (``t_s`` of an experiment-phase row) of a records.csv
    being written, reading only what was added since the last call."""

    def __init__(self, path: Path):
        self.path = path
        self._f: Any = None
        self._cols: tuple[int, int] = (0, 0)
        self._part = ""
        self.t_s: float | None = None

    def experiment_time_s(self) -> float | None:
        if self._f is None and not self._open():
            return None
        text = self._part + self._f.read()
        lines = text.split("\n")
        self._part = lines.pop()  # an incomplete last line: read again next time
        iphase, it = self._cols
        for line in lines:
            parts = line.split(",")
            if len(parts) > max(iphase, it) and parts[iphase] == str(int(Phase.EXPERIMENT)):
                self.t_s = float(parts[it])
        return self.t_s

    def _open(self) -> bool:
        try:
            f = open(self.path, encoding="ascii")
        except OSError:
            return False
        header = f.readline()
        if not header.endswith("\n"):  # the writer has just created it
            f.close()
            return False
        names = header.strip().split(",")
        self._f, self._cols = f, (names.index("phase"), names.index("t_s"))
        return True

    def ended(self) -> bool:
        """The run has ended (its metrics.json is there)."""
        return (self.path.parent / "metrics.json").exists()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
