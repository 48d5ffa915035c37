"""Delay compensation (pumhil.controllers.prediction), shared by the three controllers."""

from __future__ import annotations

import dataclasses
import math
import random

import numpy as np
import pytest
import scipy.linalg

from pumhil.controllers import CONTROLLERS, PAPER_MODELS, PARAMS, Reference, make_controller
from pumhil.controllers.prediction import advance_reference, at_actuation, predict_state

MX = PAPER_MODELS[0]


def test_zero_lead_is_the_identity() -> None:
    assert predict_state(1.25, -3.5, 2.0, MX.b0, MX.a1, MX.a0, 0.0) == (1.25, -3.5)
    assert advance_reference(1.25, -3.5, 7.0, 0.0) == (1.25, -3.5)


def test_prediction_is_second_order_on_the_nominal_model() -> None:
    """Against the exact response of qdd + a1 qd + a0 q = b0 u: the error falls as L^3."""
    q, qd, u = 0.3, 12.0, 0.8
    a = np.array([[0.0, 1.0, 0.0], [-MX.a0, -MX.a1, MX.b0 * u], [0.0, 0.0, 0.0]])
    errs = []
    for lead in (4e-4, 2e-4, 1e-4):
        exact = scipy.linalg.expm(a * lead) @ np.array([q, qd, 1.0])
        pq, pv = predict_state(q, qd, u, MX.b0, MX.a1, MX.a0, lead)
        errs.append(abs(pq - exact[0]))
        assert pv == pytest.approx(exact[1], abs=5e-3 * abs(qd))
    assert errs[0] / errs[1] == pytest.approx(8.0, rel=0.1)
    assert errs[1] / errs[2] == pytest.approx(8.0, rel=0.1)


def test_reference_advance_is_exact_for_a_parabola() -> None:
    # q_d(t) = 1 + 2 t + 3/2 t^2: at t = 0.1, 1.215 and 2.3
    assert advance_reference(1.0, 2.0, 3.0, 0.1) == pytest.approx((1.215, 2.3), rel=1e-14)


def _random_inputs(n: int, seed: int = 7) -> list:
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        q = (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1))
        qd = (rng.uniform(-20, 20), rng.uniform(-20, 20))
        ref = Reference(
            (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)),
            (rng.uniform(-20, 20), rng.uniform(-20, 20)),
            (rng.uniform(-500, 500), rng.uniform(-500, 500)),
        )
        out.append((q, qd, ref, rng.uniform(0.8e-3, 1.2e-3)))
    return out


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_zero_delay_compensation_is_exactly_the_plain_controller(name: str) -> None:
    plain = make_controller(name)
    zero = make_controller(name, dataclasses.replace(PARAMS[name].paper_defaults(), delay_compensation_s=0.0))
    lead = make_controller(name, delay_compensation_s=0.5e-3)
    differs = False
    for q, qd, ref, dt in _random_inputs(200):
        u0 = plain.update(q, qd, ref, dt)
        assert zero.update(q, qd, ref, dt) == u0  # bit for bit
        assert zero.telemetry() == plain.telemetry()
        differs |= lead.update(q, qd, ref, dt) != u0
    assert differs


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_compensation_restores_tracking_under_actuation_delay(name, stage_sim, circle, run_loop) -> None:
    """A 0.5 ms actuation delay (on top of the sample-and-hold) destabilises the X loop at the
    paper's gains; predicting the state 0.5 ms ahead brings the error back near the no-delay
    value."""
    def rms_um(lead_s: float, delay_substeps: int) -> float:
        plant = stage_sim(PAPER_MODELS, substeps=10, delay_substeps=delay_substeps)
        c = make_controller(name, delay_compensation_s=lead_s)
        errs = run_loop(c, plant, lambda t: circle(t, 1.0, 5.0), 1500, measured_velocity=True, quantise=True)
        tail = errs[500:]
        return 1e3 * math.sqrt(sum(ex * ex + ey * ey for ex, ey in tail) / len(tail))

    no_delay = rms_um(0.0, 0)
    uncompensated = rms_um(0.0, 5)
    compensated = rms_um(0.5e-3, 5)
    assert compensated < 1.5 * no_delay + 0.5
    assert uncompensated > 2.0 * compensated


def test_both_axes_at_actuation_by_hand():
    # X: qdd = 4 * 0.5 - 1 * 2 - 2 * 1 = -2; q = 1 + (2 - 0.1) 0.1, v = 2 - 0.2
    # Y: at rest on a zero command: stays; references: 0 + (1 + 0.5) 0.1, 1 + 10 * 0.1
    model = ((4.0, 1.0, 2.0), (3.0, 1.0, 1.0))
    got = at_actuation(1.0, 2.0, 0.0, 0.0, 0.0, 1.0, 10.0, 0.5, 0.0, 0.0, (0.5, 0.0), model, 0.1)
    assert got == pytest.approx((1.19, 1.8, 0.0, 0.0, 0.15, 2.0, 0.5, 0.0))
