"""pumhil.rt.step.ControlStep, pure: samples in, commands out, hand-worked cycle by cycle."""

from __future__ import annotations

import math

import pytest

from pumhil.config import load_experiment, load_stage
from pumhil.controllers.assembly import build_controller, build_velocity_estimator
from pumhil.protocol.cia402 import STATUSWORD_BASE, State, apply_controlword
from pumhil.rt.phases import Phase
from pumhil.rt.records import BASE_COLUMNS
from pumhil.rt.safety import Reason, Supervisor
from pumhil.rt.step import CONTROL_FIELDS, ControlStep

MS = 1_000_000


class Drives:
    """Two drives as the step sees them: counts, a CiA 402 state machine, a sample clock."""

    def __init__(self, counts=(0, 0)):
        self.fresh = [True, True]
        self.counts = list(counts)
        self.state = [State.SWITCH_ON_DISABLED, State.SWITCH_ON_DISABLED]
        self.status = [STATUSWORD_BASE[s] for s in self.state]
        self.sample_us = [0, 0]
        self.cw = [0, 0]

    def tick(self, us: int = 1000) -> None:
        self.sample_us = [(t + us) & 0xFFFF for t in self.sample_us]
        self.status = [STATUSWORD_BASE[s] for s in self.state]

    def receive(self, cw_x: int, cw_y: int) -> None:
        for i, cw in enumerate((cw_x, cw_y)):
            self.state[i] = apply_controlword(self.state[i], cw, self.cw[i])
            self.cw[i] = cw


def make(duration_s: float = 0.05, controller: str = "pid", **sets):
    stage = load_stage(None, [f"{k}={v}" for k, v in sets.items()])
    exp = load_experiment("circle-10hz", stage.limits)
    sup = Supervisor(stage.limits, stage.safety, stage.loop.period_s)
    step = ControlStep(stage, exp, build_controller(controller, stage),
                       build_velocity_estimator(stage), sup, duration_s)
    return step, sup


def run_cycle(step, drives, k):
    step.sup.on_heartbeat(k * MS, 0, 0x05)
    step.sup.on_heartbeat(k * MS, 1, 0x05)
    step.cycle(drives, k * MS)
    if step.send:
        drives.receive(step.cw_x, step.cw_y)
    drives.tick()


def test_the_fields_are_the_records_first_columns():
    assert BASE_COLUMNS[:len(CONTROL_FIELDS)] == CONTROL_FIELDS


def test_enable_sequence_is_shutdown_switch_on_enable_then_control():
    step, _ = make()
    d = Drives()
    cws, phases = [], []
    for k in range(5):
        run_cycle(step, d, k)
        cws.append(step.cw_x)
        phases.append(step.rec_phase)
    # CiA 402: 0x06 shutdown, 0x07 switch on, 0x0F enable operation; the 4th sample is the
    # first with both drives enabled: the controller starts there, at 0 V (at rest, on target)
    assert cws[:4] == [0x06, 0x07, 0x0F, 0x0F]
    assert phases[:3] == [Phase.ENABLE] * 3 and phases[3] == Phase.EXPERIMENT
    assert step.u_x_v == pytest.approx(0.0, abs=1e-6)


def test_counts_become_mm_with_direction_and_offset():
    step, _ = make(**{"axes.x.direction": -1, "axes.x.offset_mm": 0.5})
    d = Drives(counts=(10_000, -20_000))  # 0.1 um per count: 1 mm, -2 mm
    run_cycle(step, d, 0)
    assert step.q_x == pytest.approx(-1.0 + 0.5) and step.q_y == pytest.approx(-2.0)


def test_a_stale_sample_is_missing_and_sends_no_rpdo():
    step, _ = make()
    d = Drives()
    for k in range(6):
        run_cycle(step, d, k)
    d.sample_us = [(t - 1000) & 0xFFFF for t in d.sample_us]  # the clock did not advance
    d.sample_us[1] = (d.sample_us[1] + 1000) & 0xFFFF          # Y's did
    step.cycle(d, 6 * MS)
    assert step.missing == 1 and not step.send and step.missing_cycles == 1


def test_missing_samples_limit_stops_and_the_disable_goes_out_blind():
    step, sup = make(**{"safety.missing_samples_limit": 2})
    d = Drives()
    for k in range(6):
        run_cycle(step, d, k)
    d.fresh = [False, True]
    for k in range(6, 8):
        step.cycle(d, k * MS)
    assert sup.trip is not None and sup.trip.reason is Reason.MISSING_SAMPLES
    assert step.phase == Phase.STOPPING and step.send  # blind, but the disable is sent
    assert (step.cw_x, step.u_x_v, step.cw_y, step.u_y_v) == (0, 0.0, 0, 0.0)


def test_the_experiment_ramps_down_then_disables_and_confirms():
    step, _ = make(duration_s=0.01, **{"loop.ramp_down_s": 0.003})
    d = Drives()
    seen = []
    k = 0
    while not step.done and k < 100:
        run_cycle(step, d, k)
        seen.append(step.rec_phase)
        k += 1
    # 3 enable cycles, 10 experiment cycles (t = 0 .. 9 ms), the ramp (t = 0 .. 3 ms), disable
    assert seen.count(Phase.EXPERIMENT) == 10
    assert seen.count(Phase.RAMP_DOWN) == 4
    assert seen[-1] == Phase.DISABLE and step.done and step.disabled_confirmed
    assert step.experiment_cycles == 10


def test_the_lead_in_is_a_minimum_jerk_move_of_whole_periods():
    # the stage rests 1 mm from the circle's start (0, 0): lead-in 1 mm / 2 mm/s = 0.5 s
    step, _ = make()
    d = Drives(counts=(10_000, 0))
    for k in range(4):
        run_cycle(step, d, k)
    assert step.rec_phase == Phase.LEAD_IN and step.T_lead_us == 500_000
    assert step.ref[0] == pytest.approx(1.0) and step.ref[2] == pytest.approx(0.0)


def test_the_enable_times_out_on_the_step_clock():
    step, sup = make(**{"loop.enable_timeout_s": 0.01})
    d = Drives()
    d.state = [State.FAULT, State.SWITCH_ON_DISABLED]  # X never enables
    for k in range(20):
        step.sup.on_heartbeat(k * MS, 0, 0x05)
        step.cycle(d, k * MS)
        d.tick()
        if sup.trip is not None:
            break
    assert sup.trip is not None and sup.trip.reason is Reason.ENABLE_TIMEOUT
    assert 10 <= k <= 11  # the 10 ms, counted in the caller's clock
    assert math.isnan(step.fields()[2])  # no experiment time outside the experiment


def _run_with_jitter(look_ahead: bool, cycles: int = 400):
    """robustness-5hz (a reference and an input disturbance) on a sample clock that runs 1.1 ms
    every 7th period; returns every cycle's fields and the trajectory calls made in cycle()."""
    stage = load_stage(None, [])
    exp = load_experiment("robustness-5hz", stage.limits)
    sup = Supervisor(stage.limits, stage.safety, stage.loop.period_s)
    step = ControlStep(stage, exp, build_controller("asmc", stage),
                       build_velocity_estimator(stage), sup, exp.duration_s)
    at, calls = step.traj.at, [0]

    def counted(t_s):
        calls[0] += 1
        return at(t_s)

    step.traj.at = counted
    d, rows, in_cycle = Drives(), [], 0
    for k in range(cycles):
        before = calls[0]
        step.sup.on_heartbeat(k * MS, 0, 0x05)
        step.sup.on_heartbeat(k * MS, 1, 0x05)
        step.cycle(d, k * MS)
        in_cycle += calls[0] - before
        rows.append(step.fields())
        if step.send:
            d.receive(step.cw_x, step.cw_y)
        if look_ahead:
            step.look_ahead()
        if not math.isnan(step.ref[0]):  # the stage follows the reference, 0.2-0.4 um off
            d.counts = [round((step.ref[i] - ax.offset_mm) / ax.mm_per_count) + 2 + k % 3
                        for i, ax in enumerate((stage.axes.x, stage.axes.y))]
        d.tick(1100 if k % 7 == 6 else 1000)
    return rows, in_cycle, step


def test_the_look_ahead_changes_no_cycle_and_takes_the_trajectory_off_it():
    plain, calls_plain, s0 = _run_with_jitter(False)
    ahead, calls_ahead, s1 = _run_with_jitter(True)
    assert s0.experiment_cycles > 300 and s0.dist_x is not None
    assert ahead == plain
    # with the look-ahead the cycle computes the reference only after a 1.1 ms period
    assert calls_plain == s0.experiment_cycles
    assert 0 < calls_ahead <= calls_plain // 6
