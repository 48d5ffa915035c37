"""ASMC, eqs (14)-(20): hand-worked updates, adaptation, Lyapunov function (21), options."""

from __future__ import annotations

import dataclasses
import math

import pytest

from pumhil.controllers import PAPER_MODELS, AxisModel, Reference, sign
from pumhil.controllers.asmc import AsmcController, AsmcParams

WX = 2 * math.pi * 100  # 628.3185307179587
MX, MY = PAPER_MODELS
REST = Reference((0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
STILL = lambda t: REST  # noqa: E731


def test_paper_defaults() -> None:
    p = AsmcParams.paper_defaults()
    assert p.k1 == p.k2 == p.ks == pytest.approx((WX, 2 * math.pi * 80), rel=1e-15)
    assert p.beta == (0.001, 0.001)
    assert p.gamma_y == (10.0, 10.0, 1000.0, 10.0)
    assert p.gamma_x == (10.0, 10.0, 1000.0, 10.0, 1.0)
    assert p.initial_theta() == ((202.0, 248.4, 0.0, 0.0, 0.0), (182.7, 460.8, 0.0, 0.0))
    assert p.adapt_coupling and p.boundary_layer_mm_s is None and p.theta_min_x is None
    assert p.delay_compensation_s == 0.0


def test_first_two_updates_from_rest_by_hand() -> None:
    """Stage at rest at 0; reference x_d = 1e-3 mm, qdd_d,y = 100 mm/s^2; dt = 1 ms; w = WX.

    Update 1, X: e = -1e-3, de = 0, int e = -1e-6
        sigma = de + k1 e + k2 int e = -w * 1.001e-3 = -0.6289468492486766 mm/s
        u_xa  = qdd_d + phi theta0 = 0 (q = qd = 0; friction estimates 0)
        u     = (u_xa - k1 de - k2 e - ks sigma - beta sign(sigma)) / b0
              = (0 - 0 + 0.6283185307179586 + 395.1789602196179 + 0.001) / 4940
              = 0.08012313335027041 V
    Update 1, Y: e = 0, sigma = 0, sign(0) = 0 -> only the feedforward: 100 / 2299
              = 0.04349717268377556 V
    Adaptation (20): theta' = -Gamma phi^T sigma with phi_x = [0, 0, -0, -0, -1]: only the last
    component moves, at the next update: theta_x[4] = 0 - 1e-3 * (1 * -1 * -sigma) = +sigma*1e-3
        = -6.289468492486766e-4 mm/s^2
    Update 2 (same measurement), X: int e = -2e-6, sigma = -w * 1.002e-3 = -0.6295751677793946
        u = (+6.289468492486766e-4 + 0.6283185307179586 + 395.57374439566155 + 0.001) / 4940
          = 0.08020317649255641 V
    """
    c = AsmcController()
    c.reset((0.0, 0.0))
    ref = Reference((1e-3, 0.0), (0.0, 0.0), (0.0, 100.0))
    ux, uy = c.update((0.0, 0.0), (0.0, 0.0), ref, 1e-3)
    assert c.sigma_mm_s[0] == pytest.approx(-0.6289468492486766, rel=1e-12)
    assert c.sigma_mm_s[1] == 0.0
    assert ux == pytest.approx(0.08012313335027041, rel=1e-12)
    assert uy == pytest.approx(0.04349717268377556, rel=1e-12)
    assert c.theta_x == (202.0, 248.4, 0.0, 0.0, 0.0)  # explicit Euler: not yet moved

    ux, uy = c.update((0.0, 0.0), (0.0, 0.0), ref, 1e-3)
    assert c.theta_x[:4] == (202.0, 248.4, 0.0, 0.0)
    assert c.theta_x[4] == pytest.approx(-6.289468492486766e-4, rel=1e-12)
    assert c.theta_y == (182.7, 460.8, 0.0, 0.0)  # sigma_y = 0
    assert c.sigma_mm_s[0] == pytest.approx(-0.6295751677793946, rel=1e-12)
    assert ux == pytest.approx(0.08020317649255641, rel=1e-12)
    assert uy == pytest.approx(0.04349717268377556, rel=1e-12)
    t = c.telemetry()
    assert t["theta_x_f2c2_mm_s2"] == c.theta_x[4]
    assert t["sigma_x_mm_s"] == c.sigma_mm_s[0]


def test_regressor_signs_and_coupling_term() -> None:
    """phi_x = [dx, x, -sign(dx), -sign(dy), -1]: with theta_x = [0, 0, f1, c1, d] the model
    term is -f1 sign(dx) - c1 sign(dy) - d; phi_y = [dy, y, -sign(dy), -1] likewise."""
    p = AsmcParams.paper_defaults(
        k1=(1.0, 1.0), k2=(1.0, 1.0), ks=(0.0, 0.0), beta=(0.0, 0.0),
        gamma_x=(0.0,) * 5, gamma_y=(0.0,) * 4,
        theta0_x=(2.0, 3.0, 50.0, 7.0, 11.0), theta0_y=(5.0, 13.0, 17.0, 19.0),
    )  # fmt: skip
    c = AsmcController(p)
    q, qd = (0.5, -0.25), (4.0, -8.0)
    ref = Reference(q, qd, (0.0, 0.0))  # e = de = 0 -> feedback 0, sigma 0
    ux, uy = c.update(q, qd, ref, 1e-3)
    assert sign(0.0) == 0.0
    # X: 2*4 + 3*0.5 - 50*sign(4) - 7*sign(-8) - 11 = 8 + 1.5 - 50 + 7 - 11 = -44.5
    assert ux == pytest.approx(-44.5 / MX.b0, rel=1e-12)
    # Y: 5*-8 + 13*-0.25 - 17*sign(-8) - 19 = -40 - 3.25 + 17 - 19 = -45.25
    assert uy == pytest.approx(-45.25 / MY.b0, rel=1e-12)


def test_saturation() -> None:
    c = AsmcController()
    assert c.update((1.0, -1.0), (0.0, 0.0), REST, 1e-3) == (-10.0, 10.0)
    assert c.telemetry()["u_unsat_x_v"] < -10.0


def test_adaptation_converges_on_a_known_plant(stage_sim, circle, run_loop) -> None:
    """True a1 20 % above the identified value and Coulomb friction f1 = -300 mm/s^2 (opposing
    motion) on both axes; 1 mm, 2 Hz circle; Gamma x10 for test speed. The estimates move toward
    the truth and the tracking error falls."""
    true = (AxisModel(MX.b0, 1.2 * MX.a1, MX.a0), AxisModel(MY.b0, 1.2 * MY.a1, MY.a0))
    plant = stage_sim(true, substeps=10, f1_mm_s2=(-300.0, -300.0))
    p = AsmcParams.paper_defaults(
        gamma_x=(100.0, 100.0, 10000.0, 100.0, 10.0), gamma_y=(100.0, 100.0, 10000.0, 100.0)
    )
    c = AsmcController(p)
    errs = run_loop(c, plant, lambda t: circle(t, 1.0, 2.0), 3000)
    tx, ty = c.theta_x, c.theta_y
    # a1: start error 20 % (40.4 and 36.5 1/s); f1: start error 300 mm/s^2
    assert abs(tx[0] - true[0].a1) < 0.1 * abs(MX.a1 - true[0].a1)
    assert abs(ty[0] - true[1].a1) < 0.1 * abs(MY.a1 - true[1].a1)
    assert abs(tx[2] - -300.0) < 0.1 * 300.0
    assert abs(ty[2] - -300.0) < 0.15 * 300.0

    def rms(seg: list) -> float:
        return math.sqrt(sum(ex * ex + ey * ey for ex, ey in seg) / len(seg))

    first, last = rms(errs[:500]), rms(errs[-500:])
    assert last < 0.3 * first


@pytest.mark.parametrize(
    ("label", "reference", "f2"),
    [
        ("regulation, nominal plant", "still", (0.0, 0.0)),
        ("circle, nominal plant", "circle", (0.0, 0.0)),
        ("circle, unknown offsets d_n", "circle", (80.0, -60.0)),
    ],
)
def test_lyapunov_function_is_non_increasing(stage_sim, circle, run_loop, label, reference, f2) -> None:
    """Plant (12) with d = 0 (and F = 0), simulated exactly, true velocity, start e(0) != 0.
    V of (21) never rises by more than 1e-5 V(0) per step (sampled-data tolerance); on the
    nominal plant sigma ends below 1e-3 of its initial value (26)."""
    plant = stage_sim(PAPER_MODELS, f2_mm_s2=f2, q0_mm=(0.02, -0.015))
    ref = STILL if reference == "still" else (lambda t: circle(t, 0.5, 2.0))
    c = AsmcController()
    theta_x = (MX.a1, MX.a0, 0.0, 0.0, f2[0])
    theta_y = (MY.a1, MY.a0, 0.0, f2[1])
    v: list[float] = []
    sig: list[tuple[float, float]] = []

    def log(k: int, ctl: AsmcController) -> None:
        v.append(ctl.lyapunov(theta_x, theta_y))
        sig.append(ctl.sigma_mm_s)

    n = 3000 if reference == "still" else 4000
    run_loop(c, plant, ref, n, on_step=log)
    rises = max(b - a for a, b in zip(v, v[1:]))
    assert rises <= 1e-5 * v[0], label
    assert v[-1] < v[0]
    if f2 == (0.0, 0.0):
        for i in range(2):
            assert max(abs(s[i]) for s in sig[-50:]) < 1e-3 * abs(sig[0][i]), label


def test_boundary_layer_replaces_sign() -> None:
    p = AsmcParams.paper_defaults(beta=(10.0, 10.0), boundary_layer_mm_s=(1.0, 1.0),
                                  gamma_x=(0.0,) * 5, gamma_y=(0.0,) * 4)  # fmt: skip
    c = AsmcController(p)
    c_sign = AsmcController(dataclasses.replace(p, boundary_layer_mm_s=None))
    # e = 1e-5 mm: sigma = k1 e + k2 e dt ~ 6.29e-3 mm/s, inside the layer
    ux, _ = c.update((1e-5, 0.0), (0.0, 0.0), REST, 1e-3)
    ux_s, _ = c_sign.update((1e-5, 0.0), (0.0, 0.0), REST, 1e-3)
    s = c.sigma_mm_s[0]
    assert 0 < s < 1.0
    # the robust terms differ by beta (sign(s) - s / 1) / b0
    assert ux - ux_s == pytest.approx(10.0 * (1.0 - s) / MX.b0, rel=1e-9)


def test_projection_keeps_estimates_in_bounds(stage_sim, circle, run_loop) -> None:
    lo_x, hi_x = (-math.inf, -math.inf, -50.0, -math.inf, -5.0), (math.inf, math.inf, 0.0, math.inf, 5.0)
    p = AsmcParams.paper_defaults(
        theta_min_x=lo_x, theta_max_x=hi_x,
        theta_min_y=(150.0, 400.0, -50.0, -5.0), theta_max_y=(250.0, 500.0, 0.0, 5.0),
    )  # fmt: skip
    c = AsmcController(p)
    plant = stage_sim(PAPER_MODELS, substeps=5, f1_mm_s2=(-300.0, -300.0), f2_mm_s2=(100.0, 100.0))
    seen: list[tuple] = []
    run_loop(c, plant, lambda t: circle(t, 0.5, 2.0), 800,
             on_step=lambda k, ctl: seen.append(ctl.theta_x + ctl.theta_y))
    assert all(-50.0 <= s[2] <= 0.0 and -5.0 <= s[4] <= 5.0 for s in seen)
    assert all(-50.0 <= s[7] <= 0.0 and -5.0 <= s[8] <= 5.0 for s in seen)
    assert any(s[2] == -50.0 for s in seen)  # the true friction lies outside: clipped


def test_coupling_adaptation_off_holds_c1_at_zero(stage_sim, circle, run_loop) -> None:
    """Section 5.1 case 1: Y moves, X holds 0; with coupling c1 = 40 mm/s^2 the estimate moves
    only when adaptation of c1 is on."""
    ref = lambda t: Reference((0.0, circle(t, 0.5, 5.0).pos_mm[1]), (0.0, circle(t, 0.5, 5.0).vel_mm_s[1]),
                              (0.0, circle(t, 0.5, 5.0).acc_mm_s2[1]))  # noqa: E731  # fmt: skip
    out = {}
    for on in (True, False):
        c = AsmcController(AsmcParams.paper_defaults(adapt_coupling=on, theta0_x=(202.0, 248.4, 0.0, 3.0, 0.0)))
        plant = stage_sim(PAPER_MODELS, substeps=5, c1_mm_s2=40.0)
        run_loop(c, plant, ref, 1000)
        out[on] = c.theta_x[3]
    assert out[False] == 0.0
    assert out[True] > 3.0  # moving toward c1 = 40


def test_telemetry_names_are_stable() -> None:
    c = AsmcController()
    names = c.telemetry_names()
    c.update((0.1, 0.2), (1.0, 2.0), REST, 1e-3)
    assert tuple(c.telemetry()) == names
    assert "sigma_x_mm_s" in names and "theta_x_a1_per_s" in names and "theta_y_f2_mm_s2" in names


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("k1", (0.0, 1.0), r"k1\[0\]"),
        ("k2", (1.0, -2.0), r"k2\[1\]"),
        ("ks", (-1.0, 1.0), r"ks\[0\]"),
        ("beta", (0.001, -0.001), r"beta\[1\]"),
        ("gamma_x", (10.0, 10.0, -1.0, 10.0, 1.0), r"gamma_x\[2\]"),
        ("gamma_y", (10.0, 10.0, 1000.0), "gamma_y"),
        ("gamma_y", (10.0, math.nan, 1000.0, 1.0), r"gamma_y\[1\]"),
        ("theta0_x", (1.0, 2.0), "theta0_x"),
        ("u_max_v", -1.0, "u_max_v"),
        ("boundary_layer_mm_s", (0.0, 1.0), "boundary_layer_mm_s"),
        ("theta_min_y", (0.0, 0.0, 0.0, 0.0), "theta_min_y"),
        ("delay_compensation_s", math.nan, "delay_compensation_s"),
        ("adapt_coupling", "yes", "adapt_coupling"),
    ],
)
def test_invalid_params_name_the_parameter(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(AsmcParams.paper_defaults(), **{field: value})


def test_projection_bounds_must_contain_the_initial_estimate() -> None:
    with pytest.raises(ValueError, match=r"theta0_y\[0\]"):
        AsmcParams.paper_defaults(theta_min_y=(0.0, 0.0, -1.0, -1.0), theta_max_y=(100.0, 500.0, 1.0, 1.0))
