"""``pumhil run``'s side of the dashboard: whether to show one, its spec from the run's plan,
and the handle that starts the process, tells it how the run ended and puts the terminal back."""

from __future__ import annotations

import multiprocessing as mp
import os
from typing import TYPE_CHECKING, Any

from pumhil.ops.dashboard import process
from pumhil.ops.dashboard.state import DashSpec
from pumhil.ops.dashboard.terminal import in_foreground, restore_tty, save_tty

if TYPE_CHECKING:
    from pumhil.ops.run import RunPlan

__all__ = ["Dashboard", "wanted", "spec_for", "maybe_start"]

#: What the dashboard's final frame needs of the run's metrics.
FINAL_KEYS = ("status", "stop_reason", "stop", "exit_code", "x", "y", "ae_um", "timing", "bus",
              "drives_disabled_confirmed", "events", "mode")


class Dashboard:
    """The parent's handle of the dashboard process (``pumhil run`` on a terminal)."""

    def __init__(self, spec: DashSpec):
        self.spec = spec
        ctx = mp.get_context("spawn")
        recv_end, self._tx = ctx.Pipe(duplex=False)
        self._stop_key = ctx.RawValue("b", 0)   # process.STOP_KEYS index + 1 of the stop's key
        self._tty_saved = save_tty()
        self.proc = ctx.Process(target=process.main, args=(spec, recv_end, self._stop_key),
                                name="pumhil-dashboard", daemon=True)
        self._recv_end = recv_end

    def start(self) -> Dashboard:
        self.proc.start()
        self._recv_end.close()
        return self

    def stop_text(self, loop_text: str) -> str:
        """An operator stop's text: ``q`` when the dashboard's SIGINT for it stopped the loop
        (the loop can only name the signal; a Ctrl-C reached pumhil run too: SIGINT it is)."""
        from pumhil.ops.dashboard.ending import operator_stop_text

        if loop_text == "operator stop (SIGINT)" and self._stop_key.value == process.STOP_KEYS.index("q") + 1:
            return operator_stop_text("q")
        return loop_text

    def finish(self, doc: dict[str, Any], timeout_s: float = 5.0) -> None:
        """Tell the dashboard how the run ended; it draws the final frame and exits."""
        try:
            self._tx.send({k: doc.get(k) for k in FINAL_KEYS})
        except (OSError, BrokenPipeError):
            pass
        self.close(timeout_s)

    def close(self, timeout_s: float = 2.0) -> None:
        """Wait for the process (terminate it after ``timeout_s``); the terminal as it was."""
        clean = True
        if self.proc.pid is not None:
            self.proc.join(timeout_s)
            if self.proc.exitcode is None:
                self.proc.terminate()
                self.proc.join(2.0)
            clean = self.proc.exitcode == 0
        restore_tty(self._tty_saved, left_screen=clean)
        try:
            self._tx.close()
        except OSError:
            pass


def wanted(plan: RunPlan) -> bool:
    """A dashboard for this run? On a terminal, unless ``--no-dashboard``/``--quiet``."""
    if not getattr(plan, "dashboard", True) or getattr(plan, "quiet", False):
        return False
    if os.environ.get("TERM") == "dumb":
        return False
    return in_foreground()


def spec_for(plan: RunPlan, snapshot_ring: str, loop_pid: int) -> DashSpec:
    """The dashboard's spec for a run's plan."""
    from pumhil.controllers.telemetry import initial_estimates
    from pumhil.protocol.timing import stage_heartbeats, stage_pdo_dlcs

    stage, exp = plan.stage, plan.experiment
    duration = exp.duration_s if plan.duration_s is None else min(plan.duration_s, exp.duration_s)
    mode = ("simulator, lockstep" if plan.lockstep else "simulator, real time") if plan.sim else "bus"
    return DashSpec(
        snapshot_ring=snapshot_ring, loop_pid=loop_pid, run_dir=str(plan.out_dir),
        experiment=exp.name, controller=plan.controller, mode=mode, duration_s=duration,
        evaluation_start_s=exp.evaluation.start_s, evaluation_end_s=exp.evaluation.end_s,
        node_ids=(stage.axes.x.node_id, stage.axes.y.node_id), bitrate=plan.bitrate,
        pdo_dlcs=stage_pdo_dlcs(stage),  # the frames pumhil check counts, not the bridge's
        heartbeats=stage_heartbeats(stage),
        period_s=stage.loop.period_s, lockstep=plan.lockstep,
        following_error_um=stage.limits.following_error_mm * 1000.0,
        late_threshold_us=stage.safety.late_threshold_s * 1e6,
        initial_estimates=initial_estimates(plan.controller, stage),
        telemetry_names=tuple(plan.telemetry_names),
        loop_cpu=stage.loop.cpu)


def maybe_start(plan: RunPlan, snapshot_ring: str, loop_pid: int) -> Dashboard | None:
    """Start the dashboard process when :func:`wanted`; None otherwise (then ``pumhil run``
    prints its plain progress lines instead)."""
    if not wanted(plan):
        return None
    return Dashboard(spec_for(plan, snapshot_ring, loop_pid)).start()
