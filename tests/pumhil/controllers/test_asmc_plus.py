"""ASMC+ (pumhil/controllers/asmc_plus.py, issue 17): its math against hand-worked cases, each
change (P1)-(P8) on its own, everything off equal to ASMC to the last bit, the stage config's
section, and the entry point."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pumhil.config import load_experiment, load_stage
from pumhil.config.schema import ConfigError
from pumhil.controllers import PAPER_MODELS, AxisModel, Reference, registry
from pumhil.controllers.asmc import AsmcController, AsmcParams
from pumhil.controllers.asmc_plus import (
    AsmcPlusController,
    AsmcPlusParams,
    adapt,
    breakaway_shape,
    build,
    extrapolate_reference,
    friction_shape,
    matched_reference_velocity,
    params_from_stage,
    project,
    reference_jerk,
)
from pumhil.controllers.telemetry import initial_estimates, is_estimate

ROOT = Path(__file__).resolve().parents[3]
WX = 2 * math.pi * 100  # 628.3185307179587
MX, MY = PAPER_MODELS
REST = Reference((0.0, 0.0), (0.0, 0.0), (0.0, 0.0))

#: every change of controllers.asmc_plus off: ASMC+ is then ASMC
ALL_OFF = ["controllers.asmc_plus.projection=false", "controllers.asmc_plus.gain_adaptation=false",
           "controllers.asmc_plus.friction_feedforward=false", "controllers.asmc_plus.breakaway=false",
           "controllers.asmc_plus.matched_velocity_error=false", "controllers.asmc_plus.desired_regressor=false",
           "controllers.asmc_plus.feedforward_lead_s={x: 0, y: 0}", "controllers.asmc_plus.gamma_x=null",
           "controllers.asmc_plus.gamma_y=null"]

#: no adaptation, no switching term: the command is the feedforward plus a linear feedback
QUIET = dict(gamma_x=(0.0,) * 5, gamma_y=(0.0,) * 4, beta=(0.0, 0.0),
             theta0_x=(0.0,) * 5, theta0_y=(0.0,) * 4)


# ---------------------------------------------------------------------------- the math


def test_projection_and_adaptation_step_by_hand() -> None:
    """(P1), (P2): theta - dt (grad + l (theta - theta0)), then clipped to [lo, hi]."""
    assert project(5.0, 0.0, 4.0) == 4.0 and project(-1.0, 0.0, 4.0) == 0.0 and project(2.5, 0.0, 4.0) == 2.5
    # 10 - 0.01 (100 + 0) = 9
    assert adapt(10.0, 100.0, 0.01, 0.0, 0.0, -math.inf, math.inf) == pytest.approx(9.0, rel=1e-15)
    # leakage toward theta0 = 2: 10 - 0.01 (0 + 5 (10 - 2)) = 9.6
    assert adapt(10.0, 0.0, 0.01, 5.0, 2.0, -math.inf, math.inf) == pytest.approx(9.6, rel=1e-15)
    # the step would leave the box [9.5, 20]: clipped
    assert adapt(10.0, 100.0, 0.01, 0.0, 0.0, 9.5, 20.0) == 9.5


def test_reference_extrapolation_by_hand() -> None:
    """(P6) q = 1 mm, qd = 2 mm/s, qdd = 100 mm/s^2, j = (100 - 90)/1e-3 = 1e4 mm/s^3, L = 1 ms:
    q+ = 1 + 2e-3 + 0.5 * 100 * 1e-6 = 1.00205; qd+ = 2 + 100e-3 + 0.5 * 1e4 * 1e-6 = 2.105;
    qdd+ = 100 + 1e4 * 1e-3 = 110."""
    j = reference_jerk(100.0, 90.0, 1e-3)
    assert j == pytest.approx(1e4, rel=1e-12)
    q, v, a = extrapolate_reference(1.0, 2.0, 100.0, j, 1e-3)
    assert (q, v, a) == pytest.approx((1.00205, 2.105, 110.0), rel=1e-12)
    assert extrapolate_reference(1.0, 2.0, 100.0, j, 0.0) == (1.0, 2.0, 100.0)


def test_friction_shapes_by_hand() -> None:
    """(P4) sign (the paper, sign(0) = 0) or tanh(w / v_c); (P5) sign(w) exp(-(w/v_b)^2)."""
    assert [friction_shape(w, None) for w in (-3.0, 0.0, 1e-9)] == [-1.0, 0.0, 1.0]
    assert friction_shape(0.5, 0.5) == pytest.approx(math.tanh(1.0), rel=1e-15)  # 0.7615941559557649
    assert friction_shape(-50.0, 0.5) == pytest.approx(-1.0, abs=1e-15)
    assert breakaway_shape(0.0, 1.0) == 0.0
    assert breakaway_shape(1e-6, 1.0) == pytest.approx(1.0, rel=1e-11)  # full at a reversal
    assert breakaway_shape(-1.0, 1.0) == pytest.approx(-math.exp(-1.0), rel=1e-15)  # -0.36787944117144233
    assert abs(breakaway_shape(3.0, 1.0)) < 2e-4  # gone at 3 v_b


def test_matched_reference_velocity_by_hand() -> None:
    """(P7) the backward difference: (0.0021 - 0.002) / 1e-3 = 0.1 mm/s."""
    assert matched_reference_velocity(0.0021, 0.002, 1e-3) == pytest.approx(0.1, rel=1e-12)


# ---------------------------------------------------------------------------- everything off is ASMC


def test_paper_defaults_are_asmc_to_the_bit(stage_sim, circle, run_loop) -> None:
    """Every change off (the dataclass defaults): the same commands, estimates and telemetry as
    ASMC, compared with ==, on a plant with friction and coupling, quantised encoder."""
    p = AsmcPlusParams.paper_defaults()
    assert p.leakage_per_s == 0.0 and p.gamma_b0inv_v_s4_mm3 == (0.0, 0.0) and not p.friction_feedforward
    assert p.breakaway_velocity_mm_s is None and p.feedforward_lead_s == (0.0, 0.0)
    assert not p.matched_velocity_error and not p.desired_regressor and p.fs_min_mm_s2 is None
    out = {}
    for ctrl in (AsmcController(), AsmcPlusController(p)):
        plant = stage_sim(PAPER_MODELS, substeps=5, f1_mm_s2=(-300.0, -200.0), f2_mm_s2=(40.0, -30.0),
                          c1_mm_s2=25.0)
        u: list = []
        tel: list = []
        ref = lambda t: circle(t, 0.5, 5.0)  # noqa: E731

        def log(k: int, c: AsmcController, u: list = u, tel: list = tel) -> None:
            u.append((c._u_x, c._u_y))
            tel.append(c.telemetry())

        run_loop(ctrl, plant, ref, 1500, measured_velocity=True, quantise=True, on_step=log)
        out[ctrl.name] = (u, tel)
    ua, ta = out["asmc"]
    up, tp = out["asmc_plus"]
    assert ua == up
    assert all({k: t[k] for k in a} == a for a, t in zip(ta, tp))
    assert up[-1] != (0.0, 0.0)


def test_all_off_in_the_stage_config_is_asmc_to_the_bit() -> None:
    """controllers.asmc_plus with every change off, through compare's lockstep bus model (the
    loop's own ControlStep): asmc_plus and asmc give the same records, bit for bit."""
    from pumhil.offline.compare import BusLockstep, simulate

    stage = load_stage(None, ALL_OFF)
    exp = load_experiment("circle-10hz", stage.limits)
    bus = BusLockstep.for_stage(stage)
    a = simulate(exp, "asmc", stage, bus=bus, duration_s=0.8)
    p = simulate(exp, "asmc_plus", stage, bus=bus, duration_s=0.8)
    assert len(a.t_s) == len(p.t_s) > 700
    assert np.array_equal(a.u_v, p.u_v) and np.array_equal(a.pos_mm, p.pos_mm)
    for k, v in a.telemetry.items():
        assert np.array_equal(v, p.telemetry[k]), k


# ---------------------------------------------------------------------------- each change


def test_gain_adaptation_first_two_updates_by_hand() -> None:
    """(P3) alone (Gamma = 0), gamma_rho = 1e-8, stage at rest at 0, x_d = 1e-3 mm,
    qdd_d = (200, 100) mm/s^2, dt = 1 ms.

    Update 1, X: sigma = -w 1.001e-3 = -0.6289468492486766; u_a = qdd_d = 200 (q = qd = 0,
        friction estimates 0); the feedback -k1 de - k2 e - ks sigma - beta sign(sigma) =
        0.6283185307179586 + 395.1789602196179 + 0.001 = 395.80827875033583;
        u = rho0 u_a + fb / b0 = (200 + 395.80827875033583) / 4940 = 0.12060896330978457 V
        the rate: gamma u_a sigma = 1e-8 * 200 * sigma = -1.2578936984973533e-06
    Update 2: rho = 1/4940 - 1e-3 * (-1.2578936984973533e-06) = 2.0243040769126933e-4
        (b0_hat = 4939.96930305609); sigma = -w 1.002e-3 = -0.6295751677793946,
        fb = 396.2030629263794; u = rho 200 + fb / 4940 = 0.12068913071363431 V
    Y: e = 0, sigma = 0: u = 100 / 2299 = 0.04349717268377556 V both times, its rho unmoved.
    """
    p = AsmcPlusParams.paper_defaults(gamma_x=(0.0,) * 5, gamma_y=(0.0,) * 4, gamma_b0inv_v_s4_mm3=(1e-8, 1e-8),
                                      b0_min_mm_s2_per_v=(1000.0, 500.0), b0_max_mm_s2_per_v=(20000.0, 10000.0))
    c = AsmcPlusController(p)
    ref = Reference((1e-3, 0.0), (0.0, 0.0), (200.0, 100.0))
    ux, uy = c.update((0.0, 0.0), (0.0, 0.0), ref, 1e-3)
    assert ux == pytest.approx(0.12060896330978457, rel=1e-12)
    assert uy == pytest.approx(0.04349717268377556, rel=1e-12)
    assert c.b0_mm_s2_per_v == pytest.approx((4940.0, 2299.0), rel=1e-15)  # explicit Euler: not yet moved
    ux, uy = c.update((0.0, 0.0), (0.0, 0.0), ref, 1e-3)
    assert c.b0_mm_s2_per_v[0] == pytest.approx(4939.96930305609, rel=1e-12)
    assert c.b0_mm_s2_per_v[1] == pytest.approx(2299.0, rel=1e-15)
    assert ux == pytest.approx(0.12068913071363431, rel=1e-12)
    assert uy == pytest.approx(0.04349717268377556, rel=1e-12)
    assert c.telemetry()["theta_x_b0_mm_s2_per_v"] == c.b0_mm_s2_per_v[0]


def test_gain_estimate_stays_in_its_box_away_from_zero() -> None:
    """(P3) with a huge rate: b0_hat is clipped to [1000, 20000] (rho never crosses zero)."""
    p = AsmcPlusParams.paper_defaults(gamma_b0inv_v_s4_mm3=(1.0, 1.0), b0_min_mm_s2_per_v=(1000.0, 500.0),
                                      b0_max_mm_s2_per_v=(20000.0, 10000.0))
    c = AsmcPlusController(p)
    seen = []
    for k in range(50):
        sgn = 1.0 if k % 10 < 5 else -1.0
        c.update((0.01 * sgn, -0.01 * sgn), (0.0, 0.0), Reference((0.0, 0.0), (0.0, 0.0), (500.0, 500.0)), 1e-3)
        seen.append(c.b0_mm_s2_per_v)
    tol = 1 + 1e-12
    assert all(1000.0 / tol <= bx <= 20000.0 * tol and 500.0 / tol <= by <= 10000.0 * tol for bx, by in seen)
    xs = [bx for bx, _ in seen]
    assert min(xs) == pytest.approx(1000.0, rel=1e-12) and max(xs) == pytest.approx(20000.0, rel=1e-12)


def test_gain_adaptation_learns_a_stage_weaker_than_its_model(stage_sim, circle, run_loop) -> None:
    """(P3) the stage gives 60 % of the identified gain (no friction, exact plant, true velocity):
    on a 1 mm, 10 Hz circle b0_hat moves most of the way to the truth and the error falls."""
    true = (AxisModel(0.6 * MX.b0, MX.a1, MX.a0), AxisModel(0.6 * MY.b0, MY.a1, MY.a0))
    errs = {}
    for gamma in (0.0, 3e-8):
        p = AsmcPlusParams.paper_defaults(gamma_b0inv_v_s4_mm3=(gamma, gamma), b0_min_mm_s2_per_v=(1000.0, 500.0),
                                          b0_max_mm_s2_per_v=(20000.0, 10000.0))
        c = AsmcPlusController(p)
        e = run_loop(c, stage_sim(true, substeps=5), lambda t: circle(t, 1.0, 10.0), 3000)
        errs[gamma] = math.sqrt(sum(ex * ex + ey * ey for ex, ey in e[-500:]) / 500)
        if gamma:
            for b_hat, b_nom, b_true in zip(c.b0_mm_s2_per_v, (MX.b0, MY.b0), (true[0].b0, true[1].b0)):
                assert abs(b_hat - b_true) < 0.3 * abs(b_nom - b_true), (b_hat, b_true)
    assert errs[3e-8] < 0.7 * errs[0.0]


def test_feedforward_lead_by_hand() -> None:
    """(P6) on a stage exactly on the reference (e = de = 0, sigma = 0; no estimates, no
    switching): the command is qdd+ / b0. Sample 1: no previous reference, j = 0: 100 / 4940.
    Sample 2: qdd_d = 110, j = (110 - 100) / 1e-3 = 1e4, L = 0.5 ms: qdd+ = 110 + 5 = 115."""
    p = AsmcPlusParams.paper_defaults(**QUIET, feedforward_lead_s=(0.5e-3, 0.5e-3))
    c = AsmcPlusController(p)
    ux, _ = c.update((0.0, 0.0), (0.0, 0.0), Reference((0.0, 0.0), (0.0, 0.0), (100.0, 0.0)), 1e-3)
    assert ux == pytest.approx(100.0 / MX.b0, rel=1e-12)
    ux, _ = c.update((0.0, 0.0), (0.0, 0.0), Reference((0.0, 0.0), (0.0, 0.0), (110.0, 0.0)), 1e-3)
    assert ux == pytest.approx(115.0 / MX.b0, rel=1e-12)
    c.reset((0.0, 0.0))  # forgets the previous reference: j = 0 again
    ux, _ = c.update((0.0, 0.0), (0.0, 0.0), Reference((0.0, 0.0), (0.0, 0.0), (110.0, 0.0)), 1e-3)
    assert ux == pytest.approx(110.0 / MX.b0, rel=1e-12)


def test_matched_velocity_error_by_hand() -> None:
    """(P7) the reference moves 0 -> 1e-3 mm in 1 ms with qd_d = 2 mm/s (its velocity at the
    sample, not its mean over the period); the stage follows exactly, its estimate reads the
    mean, 1 mm/s. The paper's de = 1 - 2 = -1 mm/s, so sigma = -1 + k2 int(e) = -1; matched,
    de = 1 - (1e-3 - 0)/1e-3 = 0 and sigma = 0."""
    sig = {}
    for matched in (False, True):
        c = AsmcPlusController(AsmcPlusParams.paper_defaults(**QUIET, matched_velocity_error=matched))
        c.update((0.0, 0.0), (0.0, 0.0), Reference((0.0, 0.0), (2.0, 0.0), (0.0, 0.0)), 1e-3)
        c.update((1e-3, 0.0), (1.0, 0.0), Reference((1e-3, 0.0), (2.0, 0.0), (0.0, 0.0)), 1e-3)
        sig[matched] = c.sigma_mm_s[0]
    assert sig[False] == pytest.approx(-1.0, rel=1e-12)
    assert sig[True] == pytest.approx(0.0, abs=1e-12)


def test_friction_feedforward_takes_the_desired_velocity() -> None:
    """(P4) f1 = -1000 mm/s^2 (opposing motion), the stage still moving backwards (-1 mm/s)
    while the reference already moves forwards (+1 mm/s), on the reference (e = 0):
    u_a = -sign(w) f1 = +1000 mm/s^2 with w the desired velocity, -1000 with the measured one;
    with tanh(w / 2) on the desired velocity: 1000 tanh(0.5) = 462.1171572600098."""
    t0x = (0.0, 0.0, -1000.0, 0.0, 0.0)
    ref = Reference((0.0, 0.0), (1.0, 0.0), (0.0, 0.0))
    got = {}
    for ff, scale in ((False, None), (True, None), (True, 2.0)):
        p = AsmcPlusParams.paper_defaults(**{**QUIET, "theta0_x": t0x}, friction_feedforward=ff,
                                          friction_velocity_scale_mm_s=scale)
        c = AsmcPlusController(p)
        ux, _ = c.update((0.0, 0.0), (-1.0, 0.0), ref, 1e-3)
        fb = (-WX * -2.0 - WX * (-2.0 + 0.0))  # -k1 de - ks sigma with de = sigma = -2 mm/s
        got[(ff, scale)] = ux * MX.b0 - fb
    assert got[(False, None)] == pytest.approx(-1000.0, rel=1e-9)
    assert got[(True, None)] == pytest.approx(1000.0, rel=1e-9)
    assert got[(True, 2.0)] == pytest.approx(462.1171572600098, rel=1e-9)


def test_breakaway_column_and_its_adaptation_by_hand() -> None:
    """(P5) v_b = 1 mm/s, f_s = 0 at first, gamma = 100, desired velocity 0.5 mm/s (friction
    feedforward), the stage 1e-3 mm behind: sigma = -w 1.001e-3 = -0.6289468492486766 mm/s.
    The column -sign(w) exp(-0.25) = -0.7788007830714049; the step at the next sample:
    f_s = 0 - dt gamma (-b) sigma... = -1e-3 * 100 * 0.7788007830714049 * 0.6289468492486766
    = -0.04898242987051622 mm/s^2 (negative: it opposes the motion, as f1)."""
    p = AsmcPlusParams.paper_defaults(gamma_x=(0.0,) * 5, gamma_y=(0.0,) * 4, friction_feedforward=True,
                                      breakaway_velocity_mm_s=1.0, gamma_breakaway=(100.0, 100.0))
    c = AsmcPlusController(p)
    ref = Reference((1e-3, 0.0), (0.5, 0.0), (0.0, 0.0))
    c.update((0.0, 0.0), (0.5, 0.0), ref, 1e-3)
    assert c.fs_mm_s2 == (0.0, 0.0)
    u1 = c.update((0.0, 0.0), (0.5, 0.0), ref, 1e-3)[0]
    assert c.fs_mm_s2[0] == pytest.approx(-0.04898242987051622, rel=1e-12)
    assert c.fs_mm_s2[1] == 0.0  # Y at rest: w = 0, its column is 0
    # and it enters the command as -b f_s / b0: compare with f_s held at 0 (gamma 0)
    c0 = AsmcPlusController(dataclasses.replace(p, gamma_breakaway=(0.0, 0.0)))
    c0.update((0.0, 0.0), (0.5, 0.0), ref, 1e-3)
    u0 = c0.update((0.0, 0.0), (0.5, 0.0), ref, 1e-3)[0]
    assert (u1 - u0) * MX.b0 == pytest.approx(-0.7788007830714049 * -0.04898242987051622, rel=1e-9)


def test_desired_regressor_by_hand() -> None:
    """(P8) a1 = 202, a0 = 248.4 estimates, the desired state (q_d, qd_d) = (0.1 mm, 2 mm/s),
    the stage at (0.1 mm, 1.5 mm/s) (e = 0, de = -0.5 mm/s); k1 = k2 = 1, ks = 0, beta = 0.
    The paper: u_a = 202 * 1.5 + 248.4 * 0.1 = 327.84; feedback -k1 de = 0.5 -> 328.34.
    Desired: u_a = 202 * 2 + 248.4 * 0.1 = 428.84, plus the nominal a1 de + a0 e = -101 as
    feedback, minus k1 de: 428.84 - 101 + 0.5 = 328.34 -- the same linear loop at nominal
    estimates, the compensation taken on the desired state."""
    out = {}
    for desired in (False, True):
        p = AsmcPlusParams.paper_defaults(k1=(1.0, 1.0), k2=(1.0, 1.0), ks=(0.0, 0.0), beta=(0.0, 0.0),
                                          gamma_x=(0.0,) * 5, gamma_y=(0.0,) * 4, desired_regressor=desired)
        c = AsmcPlusController(p)
        ux, _ = c.update((0.1, 0.0), (1.5, 0.0), Reference((0.1, 0.0), (2.0, 0.0), (0.0, 0.0)), 1e-3)
        out[desired] = ux * MX.b0
    assert out[False] == pytest.approx(328.34, rel=1e-12)
    assert out[True] == pytest.approx(out[False], rel=1e-12)
    # off the nominal estimates the two differ by (a1_hat - a1) (qd_d - qd): 10 * 0.5
    out2 = {}
    for desired in (False, True):
        p = AsmcPlusParams.paper_defaults(k1=(1.0, 1.0), k2=(1.0, 1.0), ks=(0.0, 0.0), beta=(0.0, 0.0),
                                          gamma_x=(0.0,) * 5, gamma_y=(0.0,) * 4, desired_regressor=desired,
                                          theta0_x=(212.0, 248.4, 0.0, 0.0, 0.0))
        c = AsmcPlusController(p)
        ux, _ = c.update((0.1, 0.0), (1.5, 0.0), Reference((0.1, 0.0), (2.0, 0.0), (0.0, 0.0)), 1e-3)
        out2[desired] = ux * MX.b0
    assert out2[True] - out2[False] == pytest.approx(10.0 * 0.5, rel=1e-9)


def test_projection_keeps_every_estimate_in_its_box(stage_sim, circle, run_loop) -> None:
    """(P1) with a friction outside the box and the rates of the stage config: no estimate ever
    leaves its interval, and the friction estimates sit on their bound."""
    stage = load_stage(None)
    p = dataclasses.replace(params_from_stage(stage), feedforward_lead_s=(0.0, 0.0),
                            theta_min_x=(0.0, 0.0, -150.0, -50.0, -50.0), theta_max_x=(1000.0, 2000.0, 0.0, 50.0, 50.0),
                            theta_min_y=(0.0, 0.0, -150.0, -50.0), theta_max_y=(1000.0, 2000.0, 0.0, 50.0),
                            fs_min_mm_s2=(-20.0, -20.0), fs_max_mm_s2=(0.0, 0.0))
    c = AsmcPlusController(p)
    plant = stage_sim((AxisModel(0.6 * MX.b0, MX.a1, MX.a0), AxisModel(0.8 * MY.b0, MY.a1, MY.a0)), substeps=5,
                      f1_mm_s2=(-600.0, -600.0), f2_mm_s2=(100.0, -100.0))
    seen: list[dict] = []
    run_loop(c, plant, lambda t: circle(t, 0.5, 2.0), 1500, measured_velocity=True, quantise=True,
             on_step=lambda k, ctl: seen.append(ctl.telemetry()))
    box = {"theta_x_f1_mm_s2": (-150.0, 0.0), "theta_y_f1_mm_s2": (-150.0, 0.0), "theta_x_f2c2_mm_s2": (-50.0, 50.0),
           "theta_y_f2_mm_s2": (-50.0, 50.0), "theta_x_fs_mm_s2": (-20.0, 0.0), "theta_y_fs_mm_s2": (-20.0, 0.0),
           "theta_x_b0_mm_s2_per_v": (1000.0, 20000.0), "theta_y_b0_mm_s2_per_v": (500.0, 10000.0)}
    for name, (lo, hi) in box.items():
        values = [t[name] for t in seen]
        slack = 1e-12 * max(abs(lo), abs(hi))  # b0_hat is 1/rho_hat: a rounding either side
        assert lo - slack <= min(values) and max(values) <= hi + slack, name
    assert min(t["theta_x_f1_mm_s2"] for t in seen) == -150.0  # the true 600 lies outside: clipped


def test_leakage_pulls_toward_the_initial_estimates() -> None:
    """(P2) sigma = 0 after a displacement: the estimates return toward theta(0) at l = 50 1/s
    (one step of 1 ms: the displacement shrinks by 1 - 0.05)."""
    p = AsmcPlusParams.paper_defaults(leakage_per_s=50.0)
    c = AsmcPlusController(p)
    c._theta_x[2] = -100.0  # a friction estimate some excitation left behind
    c.update((0.0, 0.0), (0.0, 0.0), REST, 1e-3)
    assert c.theta_x[2] == pytest.approx(-100.0 * (1 - 50.0 * 1e-3), rel=1e-12)
    assert c.theta_x[0] == MX.a1  # at theta(0) already: unmoved


# ---------------------------------------------------------------------------- parameters and config


@pytest.mark.parametrize(("field", "value", "match"), [
    ("leakage_per_s", -1.0, "leakage_per_s"),
    ("gamma_b0inv_v_s4_mm3", (1e-8, 1e-8), "needs b0_min_mm_s2_per_v"),
    ("b0_min_mm_s2_per_v", (0.0, 500.0), "b0_min_mm_s2_per_v and b0_max_mm_s2_per_v go together"),
    ("friction_velocity_scale_mm_s", 0.0, "friction_velocity_scale_mm_s"),
    ("breakaway_velocity_mm_s", -1.0, "breakaway_velocity_mm_s"),
    ("gamma_breakaway", (1.0, -1.0), r"gamma_breakaway\[1\]"),
    ("feedforward_lead_s", (0.0, 0.01), r"feedforward_lead_s\[1\]"),
    ("matched_velocity_error", "yes", "matched_velocity_error"),
    ("fs_min_mm_s2", (1.0, 0.0), "fs_min_mm_s2 and fs_max_mm_s2 go together"),
])
def test_invalid_params_name_the_parameter(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(AsmcPlusParams.paper_defaults(), **{field: value})


def test_boxes_must_hold_the_initial_estimates_and_stay_away_from_zero() -> None:
    base = AsmcPlusParams.paper_defaults()
    with pytest.raises(ValueError, match="must contain the nominal b0 of x"):
        dataclasses.replace(base, b0_min_mm_s2_per_v=(5000.0, 500.0), b0_max_mm_s2_per_v=(9000.0, 9000.0))
    with pytest.raises(ValueError, match=r"b0_min_mm_s2_per_v\[1\] must be > 0"):
        dataclasses.replace(base, b0_min_mm_s2_per_v=(1000.0, 0.0), b0_max_mm_s2_per_v=(9000.0, 9000.0))
    with pytest.raises(ValueError, match="must contain the initial break-away estimate 0"):
        dataclasses.replace(base, fs_min_mm_s2=(-10.0, -10.0), fs_max_mm_s2=(-1.0, 0.0))
    with pytest.raises(ValueError, match=r"theta0_x\[0\]"):  # ASMC's own rule, inherited
        dataclasses.replace(base, theta_min_x=(300.0, 0, -1, -1, -1), theta_max_x=(400.0, 500, 1, 1, 1))


def test_the_stage_config_gives_the_parameters() -> None:
    """controllers.asmc_plus of configs/stage.yaml: the boxes in theta's order, the lead the bus
    latency plus half a period, ASMC's gains and settings underneath."""
    from pumhil.protocol.timing import lockstep_latency_s

    stage = load_stage(None)
    p = params_from_stage(stage)
    asmc = registry.build("asmc", stage)
    assert isinstance(asmc, AsmcController)
    assert {f.name: getattr(p, f.name) for f in dataclasses.fields(AsmcParams)
            if f.name not in ("gamma_x", "gamma_y", "theta_min_x", "theta_max_x", "theta_min_y", "theta_max_y")} \
        == {f.name: getattr(asmc.params, f.name) for f in dataclasses.fields(AsmcParams)
            if f.name not in ("gamma_x", "gamma_y", "theta_min_x", "theta_max_x", "theta_min_y", "theta_max_y")}
    assert p.gamma_x == (10.0, 10.0, 10000.0, 10.0, 1.0) and p.gamma_y == (10.0, 10.0, 3000.0, 10.0)
    assert p.theta_min_x == (0.0, 0.0, -10000.0, -2000.0, -2000.0) and p.theta_max_y == (1000.0, 2000.0, 0.0, 2000.0)
    assert p.fs_min_mm_s2 == (-5000.0, -3000.0) and p.b0_max_mm_s2_per_v == (20000.0, 10000.0)
    lat = lockstep_latency_s(stage)
    assert p.feedforward_lead_s == pytest.approx((lat[0] + 0.5e-3, lat[1] + 0.5e-3), rel=1e-12)
    assert p.gamma_b0inv_v_s4_mm3 == (3e-8, 3e-8) and p.breakaway_velocity_mm_s == 1.0
    assert p.friction_feedforward and p.matched_velocity_error and p.desired_regressor
    # an explicit lead, and the rates given back to ASMC's
    s2 = load_stage(None, ["controllers.asmc_plus.feedforward_lead_s={x: 0.0002, y: 0.0003}",
                           "controllers.asmc_plus.gamma_x=null", "controllers.delay_compensation_s=0.0004"])
    p2 = params_from_stage(s2)
    assert p2.feedforward_lead_s == (0.0002, 0.0003) and p2.gamma_x == s2.controllers.asmc.gamma_x
    assert p2.delay_compensation_s == 0.0004
    off = params_from_stage(load_stage(None, ALL_OFF))
    assert off.theta_min_x is None and off.gamma_b0inv_v_s4_mm3 == (0.0, 0.0) and off.breakaway_velocity_mm_s is None


@pytest.mark.parametrize(("item", "key", "fragment"), [
    ("controllers.asmc_plus.box_x.a1_per_s=[300, 400]", "controllers.asmc_plus.box_x.a1_per_s",
     "must contain the initial estimate axes.x.a1 = 202, got [300.0, 400.0]"),
    ("controllers.asmc_plus.box_y.b0_mm_s2_per_v=[0, 9000]", "controllers.asmc_plus.box_y.b0_mm_s2_per_v",
     "min must be > 0"),
    ("controllers.asmc_plus.box_x.f1_mm_s2=[0, -5]", "controllers.asmc_plus.box_x.f1_mm_s2", "min <= max"),
    ("controllers.asmc_plus.feedforward_lead_s={x: 0.01, y: 0}", "controllers.asmc_plus.feedforward_lead_s.x",
     "must be in [0, 0.005] s, got 0.01"),
    ("controllers.asmc_plus.gamma_breakaway={x: -1, y: 0}", "controllers.asmc_plus.gamma_breakaway.x", ">= 0"),
    ("controllers.asmc_plus.box_x.f2c2_mm_s=[0, 1]", "controllers.asmc_plus.box_x.f2c2_mm_s",
     "did you mean 'f2c2_mm_s2'"),
    ("controllers.asmc_plus.leakage_per_s=-1", "controllers.asmc_plus.leakage_per_s", ">= 0"),
])
def test_bad_config_names_key_and_value(item: str, key: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_stage(None, [item])
    assert err.value.key == key and fragment in str(err.value), str(err.value)


def test_a_bad_box_in_the_file_names_the_file(tmp_path) -> None:
    text = (ROOT / "configs" / "stage.yaml").read_text()
    bad = text.replace("      a0_per_s2: [0.0, 2000.0]\n", "      a0_per_s2: [500.0, 2000.0]\n", 1)
    assert bad != text
    path = tmp_path / "stage.yaml"
    path.write_text(bad)
    with pytest.raises(ConfigError) as err:
        load_stage(path)
    msg = str(err.value)
    assert msg.startswith(str(path)) and "controllers.asmc_plus.box_x.a0_per_s2" in msg and "248.4" in msg


# ---------------------------------------------------------------------------- registry, telemetry


def test_the_entry_point_is_declared_and_installed() -> None:
    """pyproject.toml registers asmc_plus in the group the registry reads; an install that
    predates it (pip install -e . writes the metadata once) needs pip install -e . again."""
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert doc["project"]["entry-points"][registry.GROUP]["asmc_plus"] == "pumhil.controllers.asmc_plus:build"
    assert "asmc_plus" in registry.names(), "stale install metadata: run pip install -e ."
    c = registry.build("asmc_plus", load_stage(None), delay_compensation_s=None)
    assert isinstance(c, AsmcPlusController) and c.name == "asmc_plus"
    assert registry.build("asmc_plus", None).params == AsmcPlusParams.from_asmc(AsmcParams.paper_defaults())
    with pytest.raises(registry.ControllerPluginError, match="no option 'gain'"):
        registry.build("asmc_plus", None, gain=2.0)


def test_build_takes_options_and_params() -> None:
    p = AsmcPlusParams.paper_defaults(leakage_per_s=1.0)
    assert build(None, p).params is p
    assert build(None, delay_compensation_s=0.0003).params.delay_compensation_s == 0.0003
    with pytest.raises(TypeError, match="AsmcPlusParams"):
        build(None, AsmcParams.paper_defaults())  # type: ignore[arg-type]


def test_telemetry_names_extend_asmcs() -> None:
    c = build(load_stage(None))
    names = c.telemetry_names()
    asmc_names = AsmcController().telemetry_names()
    assert names[:len(asmc_names)] == asmc_names
    assert names[len(asmc_names):] == ("theta_x_fs_mm_s2", "theta_x_b0_mm_s2_per_v", "theta_y_fs_mm_s2",
                                       "theta_y_b0_mm_s2_per_v")
    c.update((0.1, 0.2), (1.0, 2.0), REST, 1e-3)
    assert tuple(c.telemetry()) == names
    assert all(is_estimate(n) for n in names if n.startswith("theta_"))
    init = initial_estimates("asmc_plus", load_stage(None))
    assert init["theta_x_b0_mm_s2_per_v"] == pytest.approx(MX.b0, rel=1e-15) and init["theta_y_a0_per_s2"] == MY.a0


def test_asmc_plus_beats_asmc_over_the_bus() -> None:
    """A regression guard, not the benchmark (benchmarks/bench_asmc_plus.py): 2.5 s of the
    10 Hz circle over compare's lockstep bus model, window 2.0-2.5 s, the stage config as
    shipped; every estimate inside its box."""
    from pumhil.offline.compare import BusLockstep, simulate

    stage = load_stage(None)
    exp = load_experiment("circle-10hz", stage.limits)
    bus = BusLockstep.for_stage(stage)
    a = simulate(exp, "asmc", stage, bus=bus, duration_s=2.5)
    p = simulate(exp, "asmc_plus", stage, bus=bus, duration_s=2.5)
    assert not p.diverged and p.info["trip"] is None
    for axis in ("x", "y"):
        assert p.metrics[axis]["rms_um"] < 0.5 * a.metrics[axis]["rms_um"], (axis, p.metrics, a.metrics)
    o = stage.controllers.asmc_plus
    for axis, box in (("x", o.box_x), ("y", o.box_y)):
        for f in dataclasses.fields(box):
            lo, hi = getattr(box, f.name)
            v = p.telemetry[f"theta_{axis}_{f.name}"]
            assert lo <= v.min() and v.max() <= hi, (axis, f.name)
