"""The fit of eq (1) with Coulomb friction and dead zone (pumhil/offline/identify/fit.py,
validate.py), on hand-worked signals and on the simulator's plant stepped offline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.plant import StagePlant
from firmware_sim.truth import load_truth
from pumhil.offline.identify.excitation import design_multisine
from pumhil.offline.identify.fit import FitSettings, _kernels, dead_zone, fit_axis, regressors
from pumhil.offline.identify.validate import identify_axis

T = 1e-3


@pytest.mark.parametrize("sigma_s", [0.0015, 0.002, 0.005])
def test_kernels_have_the_moments_of_a_smoothed_derivative(sigma_s):
    g0, g1, g2, hold, (m,) = _kernels(sigma_s, T, 0.0004)
    tau = (np.arange(len(g0)) - m) * T
    assert g0.sum() == pytest.approx(1.0, abs=1e-6)
    assert g1.sum() == pytest.approx(0.0, abs=1e-6)
    assert (g1 * tau).sum() == pytest.approx(-1.0, abs=1e-5)
    # the moment whose truncation leaked q into q'' (a0 off by 6 %)
    assert g2.sum() == pytest.approx(0.0, abs=1e-3)
    assert (g2 * tau ** 2).sum() / 2 == pytest.approx(1.0, abs=1e-4)
    assert hold.sum() == pytest.approx(1.0, abs=1e-6)


def test_smoothed_derivatives_of_a_parabola_are_exact():
    t = np.arange(400) * T
    q = 3.0 * t ** 2 + 2.0 * t
    r = regressors(q, np.zeros_like(q), T, FitSettings(smoothing_s=0.002))
    mid = slice(50, 350)
    assert np.allclose(r.acc[mid], 6.0, atol=1e-6)
    assert np.allclose(r.vel[mid], 6.0 * t[mid] + 2.0, atol=1e-6)


def test_the_held_command_is_integrated_over_its_delayed_hold():
    # a unit step in the command at sample 100, acting from 100 T + L: the smoothed command is
    # the Gaussian's CDF centred at 100 T + L + T/2 ... up to T + L later: 0.5 at t = 100 T + L
    u = np.zeros(300)
    u[100:] = 1.0
    L = 0.0004
    r = regressors(np.zeros(300), u, T, FitSettings(smoothing_s=0.002, latency_s=L))
    sm = r.command(0.0)
    sigma = 0.002
    for n in (98, 100, 101, 103):
        want = 0.5 * (1 + math.erf((n * T - 100 * T - L) / (sigma * math.sqrt(2))))
        assert sm[n] == pytest.approx(want, abs=1e-9)


def test_dead_zone_by_hand():
    assert list(dead_zone(np.array([-1.0, -0.05, 0.0, 0.1, 0.3]), 0.1)) == pytest.approx([-0.9, 0, 0, 0, 0.2])


def _simulate(truth_overrides: dict, seconds: float = 16.0, latency_s: float = 0.0005):
    """The plant under a weak PI hold plus a multisine, stepped as a bus run steps it: the
    command computed at each sample acts from latency_s after it."""
    truth = load_truth(None, overrides={"encoder.noise_um": 0.1, **truth_overrides})
    plant = StagePlant(truth, seed=3)
    ms = design_multisine(2.0, 20.0, 0.2, 20, 6.0)
    n = int(seconds / T)
    t = np.arange(n) * T
    ref = 1.0 * np.sin(2 * math.pi * 0.1 * t)
    exc = ms.at(t)
    q = np.zeros(n)
    u = np.zeros(n)
    integ = 0.0
    for k in range(n):
        q[k] = plant.sample_counts()[0] * 1e-4
        e = ref[k] - q[k]
        integ += e * T
        u[k] = round((exc[k] + (300.0 * e + 3000.0 * integ) / 4940.0) * 1000) / 1000
        plant.advance(latency_s)
        plant.set_command((u[k], 0.0))
        plant.advance(T - latency_s)
    return q, u, ms


def test_recovers_the_linear_part_and_coulomb_levels_of_the_plant():
    q, u, ms = _simulate({"plant.x.stribeck_enabled": False, "plant.x.dead_zone_enabled": False,
                          "plant.x.offset_mm_s2": 0.0})
    f = fit_axis(q, u, T, FitSettings(latency_s=0.0005, dead_zone_v=0.0))
    p = load_truth(None).plant.x
    assert f.b0 == pytest.approx(p.b0_mm_s2_per_v * p.b0_factor, rel=0.005)
    assert f.a1 == pytest.approx(p.a1_per_s + p.viscous_mm_s2_per_mm_s, rel=0.005)
    assert f.a0 == pytest.approx(p.a0_per_s2, rel=0.01)
    assert f.f_pos == pytest.approx(p.coulomb_pos_mm_s2, rel=0.02)
    assert f.f_neg == pytest.approx(p.coulomb_neg_mm_s2, rel=0.02)
    for name in ("b0", "a1", "a0"):
        lo, hi = f.ci[name]
        assert lo < getattr(f, name) < hi


def test_a_wrong_latency_shows_in_the_fit():
    q, u, _ = _simulate({"plant.x.friction_enabled": False, "plant.x.dead_zone_enabled": False}, 8.0)
    right = fit_axis(q, u, T, FitSettings(latency_s=0.0005, dead_zone_v=0.0))
    wrong = fit_axis(q, u, T, FitSettings(latency_s=0.0, dead_zone_v=0.0))
    assert right.rms_residual_mm_s2 < 0.5 * wrong.rms_residual_mm_s2


def test_validation_explains_the_held_out_segment_and_the_bode_matches():
    q, u, ms = _simulate({})
    r = identify_axis("x", q, u, T, FitSettings(latency_s=0.0005), 0.25,
                      np.asarray(ms.frequencies_hz), ms.period_s)
    assert r.vaf_holdout > 0.99
    mag = np.abs(r.frf_measured) / np.abs(r.frf_model)
    # friction taken out as Coulomb (sticking is not): the lines scatter about the fit
    assert np.median(np.abs(np.log(mag))) < 0.12, mag
    assert np.all(np.abs(np.log(mag)) < 0.35), mag
    # the dead zone lumped into the friction levels: F+ = Coulomb + b0 d - offset
    p = load_truth(None).plant.x
    assert not r.dead_zone_identified
    lumped = p.coulomb_pos_mm_s2 + p.b0_mm_s2_per_v * p.b0_factor * p.dead_zone_v - p.offset_mm_s2
    assert r.fit.f_pos == pytest.approx(lumped, rel=0.03)


def test_a_dead_zone_alone_is_estimated():
    q, u, ms = _simulate({"plant.x.friction_enabled": False}, 10.0)
    f = fit_axis(q, u, T, FitSettings(latency_s=0.0005))
    assert f.dead_zone_v == pytest.approx(load_truth(None).plant.x.dead_zone_v, abs=0.01)
    lo, hi = f.ci["dead_zone_v"]
    assert lo <= f.dead_zone_v <= hi


def test_too_little_motion_is_an_error():
    q = np.zeros(3000)
    with pytest.raises(ValueError, match="too few to fit"):
        fit_axis(q, np.zeros(3000), T, FitSettings())


def test_samples_around_a_gap_are_left_out():
    q, u, ms = _simulate({"plant.x.stribeck_enabled": False}, 16.0)
    bad = u.copy()
    i = 14000  # in the held-out quarter: a command that is not what acted
    bad[i] += 3.0
    gaps = np.zeros(len(q), dtype=bool)
    gaps[i] = True
    args = (T, FitSettings(latency_s=0.0005), 0.25, np.asarray(ms.frequencies_hz), ms.period_s)
    clean = identify_axis("x", q, u, *args)
    hurt = identify_axis("x", q, bad, *args)
    left_out = identify_axis("x", q, bad, *args, gaps=gaps)
    assert hurt.vaf_holdout < clean.vaf_holdout - 1e-4
    assert left_out.vaf_holdout == pytest.approx(clean.vaf_holdout, abs=2e-5)
