"""One control cycle, from the drives' samples to the commands: the same code in the real-time
loop (pumhil/rt/loop.py, over the bus) and in the offline bus model (pumhil/offline/compare.py, against
the plant). No I/O and no clock: the caller passes the samples and the time in.

A cycle (:meth:`ControlStep.cycle`):

1. samples: a TPDO whose sample time did not advance is stale, not fresh; the supervisor
   counts cycles without fresh samples and the age of the heartbeats;
2. positions: counts unwrapped (int32 wrap-safe), direction, resolution, offset; the true
   period from the drives' ``sample_time_us`` (what the controller sees as dt);
3. the phase sequence (:class:`pumhil.rt.phases.Phase`): the CiA 402 enable sequence, the
   lead-in move, the experiment, the ramp-down, the disable - or, on any trip, stopping;
4. while controlled: the reference, the velocity estimate, the motion checks, the controller,
   the experiment's input disturbance, the ramp, saturation and slew (the supervisor).

Phase clocks (lead-in, experiment, ramp-down) are integer microseconds of the drives' sample
clock: each control sample advances them by its true period.
"""

from __future__ import annotations

import sys
from typing import Protocol

from pumhil.config import Experiment, StageConfig
from pumhil.controllers.base import Controller, Reference
from pumhil.controllers.velocity import VelocityEstimator
from pumhil.motion.leadin import lead_in_us, min_jerk
from pumhil.protocol.cia402 import next_controlword_to_enable, state_of
from pumhil.protocol.codec import unwrap_counts, wrap_delta_u16
from pumhil.protocol.definitions import Controlword, State
from pumhil.rt.phases import Phase
from pumhil.rt.safety import Reason, Supervisor

__all__ = ["ControlStep", "Samples", "CONTROL_FIELDS"]

_NAN = float("nan")
_CW_DISABLE = int(Controlword.DISABLE_VOLTAGE)
_CW_ENABLED = int(Controlword.ENABLE_OPERATION)
_SOD_MASK, _SOD_VALUE = State.SWITCH_ON_DISABLED.value
_FAULT_MASK, _FAULT_VALUE = State.FAULT.value
_ENABLE, _LEAD_IN, _EXPERIMENT, _RAMP_DOWN, _DISABLE, _STOPPING = (int(p) for p in Phase)

#: The record columns :meth:`ControlStep.fields` fills, in pumhil/rt/records.py's order.
CONTROL_FIELDS = ("cycle", "phase", "t_s", "t_run_s", "dt_s", "ref_x_mm", "ref_y_mm",
                  "ref_vx_mm_s", "ref_vy_mm_s", "ref_ax_mm_s2", "ref_ay_mm_s2", "counts_x",
                  "counts_y", "pos_x_mm", "pos_y_mm", "vel_x_mm_s", "vel_y_mm_s", "u_ctrl_x_v",
                  "u_ctrl_y_v", "u_x_v", "u_y_v", "cw_x", "cw_y", "status_x", "status_y",
                  "sample_time_x_us", "sample_time_y_us", "missing")


class Samples(Protocol):
    """What the drives reported this cycle, per axis (pumhil.rt.drives.Drives has these)."""

    fresh: list[bool]
    counts: list[int]
    status: list[int]
    sample_us: list[int]


def _disabled(sw: int) -> bool:
    """docs/protocol.md section 8: switch on disabled or fault (0 V either way)."""
    return (sw & _SOD_MASK) == _SOD_VALUE or (sw & _FAULT_MASK) == _FAULT_VALUE


class ControlStep:
    """The per-run state of the control cycle. Outputs after :meth:`cycle`: :attr:`send` (an
    RPDO pair goes out this cycle), :attr:`cw_x`, :attr:`u_x_v`, :attr:`cw_y`, :attr:`u_y_v`,
    :attr:`tel_due` (the controller updated: read its telemetry), :attr:`done`."""

    def __init__(self, stage: StageConfig, experiment: Experiment, controller: Controller,
                 velocity: VelocityEstimator, supervisor: Supervisor, duration_s: float):
        lc, sc, ax, ay = stage.loop, stage.safety, stage.axes.x, stage.axes.y
        self.loop_cfg = lc
        self.ctrl, self.vel, self.sup = controller, velocity, supervisor
        self.traj = experiment.make_trajectory()
        self.dist_x, self.dist_y = experiment.disturbance.x, experiment.disturbance.y
        self.period_us = int(round(lc.period_s * 1e9)) // 1000
        self.period_s = self.period_us * 1e-6
        self.duration_us = int(round(duration_s * 1e6))
        self.exp_end_us = self.duration_us - self.period_us // 2
        self.ramp_us = int(round(lc.ramp_down_s * 1e6))
        self.enable_timeout_ns = int(lc.enable_timeout_s * 1e9)
        self.disable_wait_ns = int(lc.disable_wait_s * 1e9)
        self.axes = (ax, ay)
        self.start_pos = self.traj.start_mm()
        self.end_ref = Reference(self.traj.at(duration_s).pos_mm, (0.0, 0.0), (0.0, 0.0))
        self.reset_faults = sc.reset_faults_on_start
        self.warnings: list[str] = []
        self._init_state()

    def _init_state(self) -> None:
        self.phase = _ENABLE
        self.rec_phase = _ENABLE
        self.rec_t_exp_s = _NAN
        self.cycle_no = -1
        self.done = False
        self.send = False
        self.tel_due = False
        self.t_enable_start_ns: int | None = None
        self.t_stop_start_ns = 0
        self.seen = [False, False]          # a sample seen per axis
        self.seen_st = [0, 0]               # its sample time (the stale check)
        self.have_ctrl = False              # a control sample taken (both axes fresh)
        self.counts_x = self.counts_y = 0   # unwrapped counts at the last control sample
        self.st_x = 0                       # X sample time at the last control sample
        self.q_x = self.q_y = 0.0
        self.v_x = self.v_y = 0.0
        self.dq_x = self.dq_y = 0.0
        self.dt_us = self.period_us
        self.dt_s = self.period_s
        self.cw_x = self.cw_y = _CW_DISABLE
        self.u_x_v = self.u_y_v = self.uc_x_v = self.uc_y_v = 0.0
        self.ref = (_NAN,) * 6
        self.t_run_us = 0
        self.t_ph_us = 0                    # time in the current phase
        self.T_lead_us = 0
        self.lead_from = (0.0, 0.0)
        self.entry_done = False             # the controlled phases' first cycle is t = 0
        self.missing = 0
        self.missing_cycles = 0
        self.experiment_cycles = 0
        self.sw = (0, 0)
        self.sample_us = (0, 0)
        self.disabled_confirmed = False
        self._warned_fault = [False, False]
        self._ahead: tuple[int, Reference, float | None, float | None] | None = None

    # ------------------------------------------------------------------ the cycle
    def cycle(self, s: Samples, t_ns: int) -> None:
        """One cycle: this cycle's samples ``s`` at time ``t_ns`` (the loop's clock)."""
        self.cycle_no += 1
        if self.t_enable_start_ns is None:
            self.t_enable_start_ns = t_ns
        control = self._samples(s, t_ns)
        if control:
            self._positions(s)
        sup = self.sup
        if sup.trip is not None and self.phase < _DISABLE:
            self.phase, self.t_stop_start_ns = _STOPPING, t_ns
        if self.phase == _ENABLE:
            self._enable(control, t_ns)
        self.tel_due = False
        if control and _LEAD_IN <= self.phase <= _RAMP_DOWN:
            self._control(t_ns)
        if sup.trip is not None and self.phase < _DISABLE:
            self.phase, self.t_stop_start_ns = _STOPPING, t_ns
        if self.phase >= _DISABLE:
            self.u_x_v = self.u_y_v = 0.0
            self.cw_x = self.cw_y = _CW_DISABLE
        self.entry_done = _LEAD_IN <= self.phase <= _RAMP_DOWN
        # A cycle without both samples sends no RPDO: the drives hold their outputs for it,
        # and their command watchdog (5 SYNCs without an RPDO) stays a real backstop -
        # re-sending a held command while blind would feed it. The supervisor trips after
        # missing_samples_limit such cycles (3 < 5: the host stops first). The stop's
        # disable goes out blind too.
        self.send = control or self.phase >= _DISABLE
        # the record shows the phase the cycle ran in; the end of a phase counts from the next
        self.rec_phase, self.rec_t_exp_s = self.phase, self.t_exp_s
        self._end_of_run(t_ns)

    def _samples(self, s: Samples, t_ns: int) -> bool:
        """Fresh and stale samples, the supervisor's sample and heartbeat checks; returns
        whether this is a control sample (both axes fresh)."""
        fresh_x, fresh_y = s.fresh[0], s.fresh[1]
        st_x, st_y = s.sample_us[0], s.sample_us[1]
        seen, seen_st = self.seen, self.seen_st
        # unrolled per axis: this runs every cycle, and loops and lists cost more than it does
        stale_x = stale_y = False
        if fresh_x:
            if seen[0] and st_x == seen_st[0]:
                fresh_x, stale_x = False, True
            seen[0], seen_st[0] = True, st_x
        if fresh_y:
            if seen[1] and st_y == seen_st[1]:
                fresh_y, stale_y = False, True
            seen[1], seen_st[1] = True, st_y
        self.missing = missing = (0 if fresh_x else 1) | (0 if fresh_y else 2)
        if missing:
            self.missing_cycles += 1
        sup = self.sup
        if self.phase != _ENABLE:
            sup.check_samples(t_ns, fresh_x, fresh_y, stale_x, stale_y)
        sup.check_heartbeats(t_ns)
        self.sw = (s.status[0], s.status[1])
        self.sample_us = (st_x, st_y)
        return not missing

    def _positions(self, s: Samples) -> None:
        raw_x, raw_y = s.counts[0], s.counts[1]
        if self.have_ctrl:
            nx = unwrap_counts(self.counts_x, raw_x)
            ny = unwrap_counts(self.counts_y, raw_y)
            self.dt_us = wrap_delta_u16(self.st_x, s.sample_us[0]) or self.period_us
        else:
            nx, ny = raw_x, raw_y
            self.dt_us = self.period_us
        q_x = self.axes[0].position_mm(nx)
        q_y = self.axes[1].position_mm(ny)
        if self.have_ctrl:
            self.dq_x, self.dq_y = q_x - self.q_x, q_y - self.q_y
            self.t_run_us += self.dt_us
        self.counts_x, self.counts_y, self.st_x = nx, ny, s.sample_us[0]
        self.q_x, self.q_y = q_x, q_y
        self.dt_s = self.dt_us * 1e-6
        self.have_ctrl = True

    def _enable(self, control: bool, t_ns: int) -> None:
        """The CiA 402 enable sequence; the first cycle with both drives enabled starts the
        controller and the estimators."""
        sup = self.sup
        if control:
            sx, sy = state_of(self.sw[0]), state_of(self.sw[1])
            if sx is State.OPERATION_ENABLED and sy is State.OPERATION_ENABLED:
                self._start_control(t_ns)
            else:
                for i, st in ((0, sx), (1, sy)):
                    if st is State.FAULT:
                        self._fault_at_start(i, t_ns)
                self.cw_x = next_controlword_to_enable(sx, self.cw_x)
                self.cw_y = next_controlword_to_enable(sy, self.cw_y)
        assert self.t_enable_start_ns is not None
        if (self.phase == _ENABLE and sup.trip is None
                and t_ns - self.t_enable_start_ns > self.enable_timeout_ns):
            sup.stop(Reason.ENABLE_TIMEOUT,
                     f"drives not in operation enabled after {self.loop_cfg.enable_timeout_s:g} s "
                     f"(statuswords x 0x{self.sw[0]:04X}, y 0x{self.sw[1]:04X}"
                     f"{', samples missing' if self.missing else ''})", t_ns)
        self.u_x_v = self.u_y_v = self.uc_x_v = self.uc_y_v = 0.0

    def _start_control(self, t_ns: int) -> None:
        q = (self.q_x, self.q_y)
        self.ctrl.reset(q)
        self.vel.reset(q)
        self.sup.arm(t_ns)
        self.sup.reset_command()
        self.dq_x = self.dq_y = 0.0
        self.dt_us, self.dt_s = self.period_us, self.period_s
        dist = max(abs(self.start_pos[0] - q[0]), abs(self.start_pos[1] - q[1]))
        self.lead_from = q
        self.t_ph_us = 0
        self.T_lead_us = lead_in_us(dist, self.loop_cfg, self.period_us)
        self.phase = _LEAD_IN if self.T_lead_us else _EXPERIMENT

    def _fault_at_start(self, axis: int, t_ns: int) -> None:
        sw = self.sw[axis]
        if not self.reset_faults:
            self.sup.stop(Reason.DRIVE_FAULT, f"axis {'xy'[axis]}: the drive is in FAULT at "
                          f"start-up (statusword 0x{sw:04X}) and safety.reset_faults_on_start "
                          f"is false", t_ns, axis)
        elif not self._warned_fault[axis]:
            self._warned_fault[axis] = True
            msg = (f"axis {'xy'[axis]}: drive in FAULT at start-up (statusword 0x{sw:04X}): "
                   f"sending fault reset")
            self.warnings.append(msg)
            print(f"pumhil loop: warning: {msg}", file=sys.stderr, flush=True)

    def _reference(self) -> Reference:
        """The phase clock advances by the sample's true period; the reference of the phase."""
        if self.entry_done:
            self.t_ph_us += self.dt_us
        if self.phase == _LEAD_IN and self.t_ph_us >= self.T_lead_us:
            self.phase, self.t_ph_us = _EXPERIMENT, self.t_ph_us - self.T_lead_us
        if self.phase == _EXPERIMENT and self.t_ph_us > self.exp_end_us:
            self.phase, self.t_ph_us = _RAMP_DOWN, self.t_ph_us - self.duration_us
        t_ph = self.t_ph_us * 1e-6
        if self.phase == _EXPERIMENT:
            ahead = self._ahead
            if ahead is not None and ahead[0] == self.t_ph_us:
                return ahead[1]
            return self.traj.at(t_ph)
        if self.phase == _LEAD_IN:
            return Reference(*min_jerk(self.lead_from, self.start_pos, t_ph,
                                       self.T_lead_us * 1e-6))
        return self.end_ref

    def _control(self, t_ns: int) -> None:
        """Reference, velocity, motion checks, controller, disturbance, ramp, limits."""
        sup = self.sup
        ref = self._reference()
        (rpx, rpy), (rvx, rvy), (rax, ray) = ref.pos_mm, ref.vel_mm_s, ref.acc_mm_s2
        self.ref = (rpx, rpy, rvx, rvy, rax, ray)
        q = (self.q_x, self.q_y)
        self.v_x, self.v_y = self.vel.update(q, self.dt_s)
        ramping = self.phase == _RAMP_DOWN
        tr = sup.check_motion(t_ns, self.q_x, self.q_y, self.v_x, self.v_y, self.dq_x,
                              self.dq_y, self.dt_us / self.period_us,
                              rpx if not ramping else None, rpy)
        if tr is None:
            tr = sup.check_statuses(t_ns, self.sw[0], self.sw[1])
        if tr is None:
            self.uc_x_v, self.uc_y_v = self.ctrl.update(q, (self.v_x, self.v_y), ref, self.dt_s)
            ux, uy = self.uc_x_v, self.uc_y_v
            if self.phase == _EXPERIMENT:
                ahead = self._ahead
                if ahead is not None and ahead[0] == self.t_ph_us:
                    dx, dy = ahead[2], ahead[3]
                else:
                    dx, dy = self._disturbance(self.t_ph_us * 1e-6)
                if dx is not None:
                    ux += dx
                if dy is not None:
                    uy += dy
                self.experiment_cycles += 1
            elif ramping:
                k = 1.0 - self.t_ph_us / self.ramp_us if self.ramp_us > 0 else 0.0
                if k < 0.0:
                    k = 0.0
                ux *= k
                uy *= k
            self.u_x_v, self.u_y_v = sup.limit_command(t_ns, ux, uy, self.dt_s)
            self.tel_due = True
        self.cw_x = self.cw_y = _CW_ENABLED

    def _disturbance(self, t_ph: float) -> tuple[float | None, float | None]:
        """The experiment's input disturbance per axis at phase time ``t_ph`` (s), V."""
        dx, dy = self.dist_x, self.dist_y
        return (None if dx is None else dx.at(t_ph)), (None if dy is None else dy.at(t_ph))

    def look_ahead(self) -> None:
        """The reference and disturbance of the next cycle, for a sample a period on (the
        drives' clock nearly always gives one): the loop calls this after the RPDOs, so that
        the trajectory is off the sample-to-command path. A cycle whose phase time differs
        computes its own; the results are the same either way."""
        self._ahead = None
        if self.phase == _EXPERIMENT and self.entry_done:
            t_us = self.t_ph_us + self.period_us
            if t_us <= self.exp_end_us:
                t_ph = t_us * 1e-6
                self._ahead = (t_us, self.traj.at(t_ph), *self._disturbance(t_ph))

    def _end_of_run(self, t_ns: int) -> None:
        if self.phase == _RAMP_DOWN and self.t_ph_us >= self.ramp_us:
            self.phase, self.t_stop_start_ns = _DISABLE, t_ns
        elif self.phase >= _DISABLE:
            if self.t_stop_start_ns == 0:
                self.t_stop_start_ns = t_ns
            disabled = (not self.missing and t_ns > self.t_stop_start_ns
                        and _disabled(self.sw[0]) and _disabled(self.sw[1]))
            if disabled:
                self.disabled_confirmed = True
            if disabled or t_ns - self.t_stop_start_ns > self.disable_wait_ns:
                self.done = True

    # ------------------------------------------------------------------ what it did
    @property
    def t_exp_s(self) -> float:
        """Experiment time (the ramp-down's own clock after it; NaN in the other phases)."""
        if self.phase == _EXPERIMENT or self.phase == _RAMP_DOWN:
            return self.t_ph_us * 1e-6
        return _NAN

    def fields(self) -> tuple[float, ...]:
        """This cycle's values of :data:`CONTROL_FIELDS`."""
        r = self.ref
        return (self.cycle_no, self.rec_phase, self.rec_t_exp_s, self.t_run_us * 1e-6, self.dt_s,
                r[0], r[1], r[2], r[3], r[4], r[5], self.counts_x, self.counts_y,
                self.q_x, self.q_y, self.v_x, self.v_y, self.uc_x_v, self.uc_y_v,
                self.u_x_v, self.u_y_v, self.cw_x, self.cw_y, self.sw[0], self.sw[1],
                self.sample_us[0], self.sample_us[1], self.missing)
