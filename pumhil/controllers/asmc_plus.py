"""ASMC+, the paper's ASMC (:mod:`.asmc`, eqs (13)-(20)) with bounded, gain-aware adaptation,
friction at reversals and a delay-aware feedforward (issue 17). Every change is a parameter;
with all of them off (:meth:`AsmcPlusParams.paper_defaults`) the controller *is* the paper's
ASMC, to the last bit (tests/pumhil/controllers/test_asmc_plus.py).

Per axis, host order ``(x, y)``, the paper's symbols; ``b0`` the nominal gain (eqs (28), (29)),
``T`` the control period, ``lam`` the feedforward lead (s)::

    e       = q - q_d                                                          (13)
    sigma   = de + k1 e + k2 int(e)                                            (14)
    de      = qd_hat - (q_d,k - q_d,k-1) / T_k                                 (P7)
    r+      = r(t + lam): q_d + lam qd_d + lam^2/2 qdd_d,  qd_d + lam qdd_d + lam^2/2 j,
              qdd_d + lam j,   j = (qdd_d,k - qdd_d,k-1) / T_k                 (P6)
    w       = qd_d+ (friction feedforward) or qd_hat (the paper)                (P4)
    s(w)    = sign(w) (the paper) or tanh(w / v_c)                             (P4)
    phi     = [m_v, m_q, -s(w), (-s(w_y) on X), -1, -sign(w) exp(-(w/v_b)^2)]  (P4), (P5)
              m_v, m_q = qd_d+, q_d+ (desired regressor, P8) or qd_hat, q (the paper)
    u_a     = qdd_d+ + phi theta_hat                                           (17), (19)
    u       = rho_hat u_a + (1/b0) [ a1 de + a0 e (P8 only, identified a1, a0) - k1 de - k2 e
                                     - ks sigma - beta sign(sigma) ]           (15), (P3), (P8)
    d(theta_hat)/dt = Proj( -Gamma phi^T sigma - l (theta_hat - theta_hat(0)) ) (18), (20), (P1), (P2)
    d(rho_hat)/dt   = Proj( -gamma_rho u_a sigma - l (rho_hat - 1/b0) )        (P3)

with ``rho_hat = 1 / b0_hat`` the estimate of the inverse input gain, ``theta_hat`` extended by
the break-away estimate ``f_s`` (P5) and ``Proj`` the projection onto the configured box (P1).

The changes, each with the parameter that switches it off
---------------------------------------------------------

(P1) **Projection** (``theta_min_* / theta_max_*``, ``fs_min_mm_s2 / fs_max_mm_s2``,
``b0_min_mm_s2_per_v / b0_max_mm_s2_per_v``; ``None`` = off): after every Euler step each
estimate is clipped to its interval, ``Proj(x) = min(max(x, lo), hi)``. For a box that contains
the true parameters, clipping never increases the distance to them (the box is convex), so the
Lyapunov function (21) cannot rise by the projection, and every estimate is bounded in a run of
any length whatever the excitation.

(P2) **sigma-modification** (``leakage_per_s``, 0 = off): ``-l (theta_hat - theta_hat(0))`` pulls
each estimate toward its initial value at the rate ``l`` (1/s). It trades a bias of order
``l / (Gamma phi^2)`` for robustness against unmodelled terms that would make the estimates
wander along directions the regressor does not excite.

(P3) **Input-gain adaptation** (``gamma_b0inv_v_s4_mm3``, 0 = off; it requires the ``b0`` box,
whose lower end keeps ``rho_hat`` away from both zero and a sign change): the feedforward
``u_a`` is divided by the estimated gain ``b0_hat = 1/rho_hat`` instead of the nominal one, so
that it tracks a stage whose gain is not the identified one; the feedback stays on the nominal
``b0``, so its loop gain (and the latency margin ``pumhil check`` verifies for it) does not move
with the estimate. The rate law is the gradient of ``b/2 rho_tilde^2 / gamma_rho`` added to
(21): the term ``b rho_tilde u_a sigma`` that a wrong inverse gain adds to ``dsigma/dt`` is
cancelled in ``dV/dt`` exactly as ``phi theta_tilde sigma`` is by (18)/(20).

(P4) **Friction at reversals, the regressor** (``friction_feedforward``, ``friction_velocity_
scale_mm_s``): the friction and coupling columns take the desired velocity at the time the
command acts (P6) instead of the measured one: known ahead, noise-free (the backward difference
flips its sign on one encoder count at every reversal), and the compensation changes direction
when the reference does, before the error has to build up. ``v_c``: ``tanh(w / v_c)`` instead of
``sign(w)``, a smooth regressor for the measured velocity (with ``v_c`` above the 0.1 mm/s of a
count per period it stops chattering on the count noise).

(P5) **Break-away** (``breakaway_velocity_mm_s``, ``None`` = off; ``gamma_breakaway``): a column
``-sign(w) exp(-(w / v_b)^2)`` with its own estimate ``f_s`` (mm/s^2): the excess of static over
Coulomb friction that a stage at a reversal or after a dwell must overcome (Stribeck), which the
Coulomb column cannot represent, confined to ``|w| < ~2 v_b``.

(P6) **Delay-aware feedforward** (``feedforward_lead_s``, 0 = off): the command computed at
``t_k`` is held from ``t_k + L`` (the sample-to-actuation latency) to ``t_k + L + T``; its
feedforward is that of ``t_k + lam`` with ``lam = L + T/2``, the middle of that interval. The
reference is advanced by its Taylor series; the jerk is the backward difference of the
reference acceleration (0 at the first sample). The feedback keeps the reference of ``t_k``
(or the existing delay compensation, ``delay_compensation_s``, see :mod:`.prediction`).

(P7) **Matched velocity error** (``matched_velocity_error``): the velocity estimate is the
backward difference of the positions, the mean velocity over the last period, i.e. the velocity
half a period ago; the paper compares it with ``qd_d(t_k)``, so that even perfect tracking gives
``de = -qdd_d T/2`` (2 mm/s on the 10 Hz circle: 0.5 V on X, 0.9 V on Y through ``k1 + ks``).
(P7) takes the same backward difference of the reference, so that ``de`` is the difference of
the errors.

(P8) **Desired regressor** (``desired_regressor``): the ``a1, a0`` columns take the desired state
at the time the command acts (``qd_d+, q_d+``) instead of the measured one (the "desired
compensation" of Sadegh & Horowitz and Yao): noise-free, not delayed, adapted ahead of the
motion. The nominal part of the paper's measured-state compensation, ``a1 de + a0 e`` with the
identified ``a1, a0``, stays as feedback, so that at the initial estimates the linear loop is
the paper's.

Discretisation as in :mod:`.asmc`: ``int(e)`` by rectangles including the current sample,
adaptation by explicit Euler with the true period, the step of sample ``k-1`` applied at sample
``k``; projection and leakage in the same step. The command is saturated to ``±u_max_v``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .asmc import THETA_X_NAMES, THETA_Y_NAMES, AsmcController, AsmcParams, _check_bounds
from .base import Reference, check_finite, check_vector, saturate, sign
from .prediction import at_actuation

if TYPE_CHECKING:  # pragma: no cover - the stage config is only read
    from pumhil.config import StageConfig

__all__ = [
    "AsmcPlusController",
    "AsmcPlusParams",
    "EXTRA_NAMES",
    "adapt",
    "breakaway_shape",
    "build",
    "extrapolate_reference",
    "friction_shape",
    "matched_reference_velocity",
    "params_from_stage",
    "project",
    "reference_jerk",
]

#: The estimates ASMC+ adds to ASMC's (telemetry ``theta_<axis>_<name>``).
EXTRA_NAMES = ("fs_mm_s2", "b0_mm_s2_per_v")

_Pair = tuple[float, float]


# --------------------------------------------------------------------------- the math


def project(value: float, lo: float, hi: float) -> float:
    """(P1) ``min(max(value, lo), hi)``: the point of ``[lo, hi]`` nearest to ``value``."""
    return min(max(value, lo), hi)


def adapt(theta: float, grad: float, dt_s: float, leakage_per_s: float, theta0: float,
          lo: float, hi: float) -> float:
    """(P1), (P2): one explicit Euler step of ``theta' = -grad - l (theta - theta0)``, then the
    projection onto ``[lo, hi]`` (``grad`` is ``Gamma phi sigma`` of the previous sample)."""
    return project(theta - dt_s * (grad + leakage_per_s * (theta - theta0)), lo, hi)


def reference_jerk(acc_mm_s2: float, acc_prev_mm_s2: float, dt_s: float) -> float:
    """(P6) The reference's jerk (mm/s^3) as the backward difference of its acceleration."""
    return (acc_mm_s2 - acc_prev_mm_s2) / dt_s


def extrapolate_reference(pos_mm: float, vel_mm_s: float, acc_mm_s2: float, jerk_mm_s3: float,
                          lead_s: float) -> tuple[float, float, float]:
    """(P6) The reference ``lead_s`` ahead: position to second order, velocity and acceleration
    with the jerk: ``(q + L qd + L^2/2 qdd, qd + L qdd + L^2/2 j, qdd + L j)``."""
    return (pos_mm + (vel_mm_s + 0.5 * acc_mm_s2 * lead_s) * lead_s,
            vel_mm_s + (acc_mm_s2 + 0.5 * jerk_mm_s3 * lead_s) * lead_s,
            acc_mm_s2 + jerk_mm_s3 * lead_s)


def friction_shape(w_mm_s: float, scale_mm_s: float | None) -> float:
    """(P4) The Coulomb regressor's shape: ``sign(w)`` (``scale None``, the paper's) or
    ``tanh(w / scale)``."""
    if scale_mm_s is None:
        return sign(w_mm_s)
    return math.tanh(w_mm_s / scale_mm_s)


def breakaway_shape(w_mm_s: float, v_b_mm_s: float) -> float:
    """(P5) ``sign(w) exp(-(w / v_b)^2)``: 1 in magnitude at a reversal, gone above ~2 v_b."""
    r = w_mm_s / v_b_mm_s
    return sign(w_mm_s) * math.exp(-r * r)


def matched_reference_velocity(pos_mm: float, pos_prev_mm: float, dt_s: float) -> float:
    """(P7) The reference velocity as the velocity estimator sees the stage's: the backward
    difference of the positions (mm/s)."""
    return (pos_mm - pos_prev_mm) / dt_s


# --------------------------------------------------------------------------- parameters


def _pair(name: str, value: object, *, positive: bool = False, nonnegative: bool = False) -> _Pair:
    v = check_vector(name, value, 2, positive=positive, nonnegative=nonnegative)
    return (v[0], v[1])


@dataclass(frozen=True)
class AsmcPlusParams(AsmcParams):
    """ASMC's parameters (:class:`.asmc.AsmcParams`, whose ``theta_min_* / theta_max_*`` are the
    box of (P1) for ``theta``) and the changes (P1)-(P8), per axis ``(x, y)``; each default is
    off, so that ``AsmcPlusParams.paper_defaults()`` is the paper's ASMC.

    ``fs_min_mm_s2 / fs_max_mm_s2``: box of the break-away estimates (both or neither).
    ``b0_min_mm_s2_per_v / b0_max_mm_s2_per_v``: box of the gain estimates, ``0 < min <= b0 <=
    max`` (required by ``gamma_b0inv_v_s4_mm3 > 0``). ``leakage_per_s`` >= 0.
    ``gamma_b0inv_v_s4_mm3`` >= 0: rate of (P3). ``friction_feedforward``: (P4).
    ``friction_velocity_scale_mm_s``: ``v_c > 0`` of (P4) or ``None`` (sign).
    ``breakaway_velocity_mm_s``: ``v_b > 0`` of (P5) or ``None`` (off); ``gamma_breakaway`` >= 0.
    ``feedforward_lead_s``: ``lam`` of (P6), 0 to 0.005 s. ``matched_velocity_error``: (P7).
    ``desired_regressor``: (P8).
    """

    fs_min_mm_s2: _Pair | None = None
    fs_max_mm_s2: _Pair | None = None
    b0_min_mm_s2_per_v: _Pair | None = None
    b0_max_mm_s2_per_v: _Pair | None = None
    leakage_per_s: float = 0.0
    gamma_b0inv_v_s4_mm3: _Pair = (0.0, 0.0)
    friction_feedforward: bool = False
    friction_velocity_scale_mm_s: float | None = None
    breakaway_velocity_mm_s: float | None = None
    gamma_breakaway: _Pair = (0.0, 0.0)
    feedforward_lead_s: _Pair = (0.0, 0.0)
    matched_velocity_error: bool = False
    desired_regressor: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        v: dict[str, object] = {}
        for lo_name, hi_name in (("fs_min_mm_s2", "fs_max_mm_s2"),
                                 ("b0_min_mm_s2_per_v", "b0_max_mm_s2_per_v")):
            lo = _check_bounds(lo_name, getattr(self, lo_name), 2)
            hi = _check_bounds(hi_name, getattr(self, hi_name), 2)
            if (lo is None) != (hi is None):
                raise ValueError(f"{lo_name} and {hi_name} go together (projection), got {lo!r} and {hi!r}")
            if lo is None or hi is None:
                continue
            for i, axis in enumerate("xy"):
                if not lo[i] <= hi[i]:
                    raise ValueError(f"{lo_name}[{i}] = {lo[i]!r} > {hi_name}[{i}] = {hi[i]!r}")
                init = 0.0 if lo_name.startswith("fs") else self.models[i].b0
                what = "the initial break-away estimate 0" if lo_name.startswith("fs") else \
                    f"the nominal b0 of {axis} ({init!r})"
                if not lo[i] <= init <= hi[i]:
                    raise ValueError(f"{lo_name}/{hi_name}[{i}]: [{lo[i]!r}, {hi[i]!r}] must contain {what}")
                if lo_name.startswith("b0") and not (lo[i] > 0.0 and math.isfinite(hi[i])):
                    raise ValueError(f"{lo_name}[{i}] must be > 0 and {hi_name}[{i}] finite "
                                     f"(the gain estimate stays away from zero), got [{lo[i]!r}, {hi[i]!r}]")
            v[lo_name], v[hi_name] = (lo[0], lo[1]), (hi[0], hi[1])
        leak = check_finite("leakage_per_s", self.leakage_per_s)
        if not leak >= 0.0:
            raise ValueError(f"leakage_per_s must be >= 0 1/s, got {self.leakage_per_s!r}")
        v["leakage_per_s"] = leak
        g = _pair("gamma_b0inv_v_s4_mm3", self.gamma_b0inv_v_s4_mm3, nonnegative=True)
        if any(gi > 0.0 for gi in g) and self.b0_min_mm_s2_per_v is None:
            raise ValueError("gamma_b0inv_v_s4_mm3 > 0 needs b0_min_mm_s2_per_v and b0_max_mm_s2_per_v: "
                             "input-gain adaptation is projected away from zero")
        v["gamma_b0inv_v_s4_mm3"] = g
        for flag in ("friction_feedforward", "matched_velocity_error", "desired_regressor"):
            if not isinstance(getattr(self, flag), bool):
                raise ValueError(f"{flag} must be a bool, got {getattr(self, flag)!r}")
        for name in ("friction_velocity_scale_mm_s", "breakaway_velocity_mm_s"):
            value = getattr(self, name)
            if value is not None:
                f = check_finite(name, value)
                if not f > 0.0:
                    raise ValueError(f"{name} must be > 0 mm/s or None (off), got {value!r}")
                v[name] = f
        v["gamma_breakaway"] = _pair("gamma_breakaway", self.gamma_breakaway, nonnegative=True)
        lead = _pair("feedforward_lead_s", self.feedforward_lead_s, nonnegative=True)
        for i, li in enumerate(lead):
            if li > 0.005:
                raise ValueError(f"feedforward_lead_s[{i}] must be at most 0.005 s, got {li!r}")
        v["feedforward_lead_s"] = lead
        for name, value in v.items():
            object.__setattr__(self, name, value)

    @classmethod
    def from_asmc(cls, base: AsmcParams, **changes: Any) -> AsmcPlusParams:
        """ASMC's parameters ``base`` with the changes given by keyword (fields of this class)."""
        fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(AsmcParams)}
        fields.update(changes)
        return cls(**fields)


# --------------------------------------------------------------------------- the controller


class AsmcPlusController(AsmcController):
    """ASMC with (P1)-(P8); saturated to ``±u_max_v``. Telemetry: ASMC's names, in ASMC's
    order, then ``theta_x_fs_mm_s2, theta_x_b0_mm_s2_per_v, theta_y_fs_mm_s2,
    theta_y_b0_mm_s2_per_v``."""

    name = "asmc_plus"

    def __init__(self, params: AsmcPlusParams | None = None) -> None:
        p = AsmcPlusParams.paper_defaults() if params is None else params
        if not isinstance(p, AsmcPlusParams):
            raise TypeError(f"params must be AsmcPlusParams, got {type(p).__name__}")
        mx, my = p.models
        self._leak = p.leakage_per_s
        self._a_nom = ((mx.a1, mx.a0), (my.a1, my.a0))
        self._rho0 = (1.0 / mx.b0, 1.0 / my.b0)
        self._g_rho = p.gamma_b0inv_v_s4_mm3
        self._gain_on = p.gamma_b0inv_v_s4_mm3 != (0.0, 0.0)
        bmin, bmax = p.b0_min_mm_s2_per_v, p.b0_max_mm_s2_per_v
        self._rho_box = (None if bmin is None or bmax is None
                         else ((1.0 / bmax[0], 1.0 / bmin[0]), (1.0 / bmax[1], 1.0 / bmin[1])))
        self._bw_v = p.breakaway_velocity_mm_s
        self._g_fs = p.gamma_breakaway
        fmin, fmax = p.fs_min_mm_s2, p.fs_max_mm_s2
        self._fs_box = None if fmin is None or fmax is None else ((fmin[0], fmax[0]), (fmin[1], fmax[1]))
        self._fric_ff = p.friction_feedforward
        self._scale = p.friction_velocity_scale_mm_s
        self._lead_ff = p.feedforward_lead_s
        self._ff_on = p.feedforward_lead_s != (0.0, 0.0)
        self._matched = p.matched_velocity_error
        self._desired = p.desired_regressor
        super().__init__(p)
        self.params: AsmcPlusParams = p

    def reset(self, q_mm: tuple[float, float]) -> None:
        super().reset(q_mm)
        self._fs_x = 0.0  # (P5) break-away estimates, mm/s^2
        self._fs_y = 0.0
        self._rho_x = self._rho0[0]  # (P3) 1/b0_hat, V s^2/mm
        self._rho_y = self._rho0[1]
        self._grad_fs = (0.0, 0.0)
        self._grad_rho = (0.0, 0.0)
        self._have_prev = False  # (P6), (P7): a previous reference to difference against
        self._acc_prev = (0.0, 0.0)
        self._pos_prev = (0.0, 0.0)

    def update(
        self,
        q_mm: tuple[float, float],
        qd_mm_s: tuple[float, float],
        ref: Reference,
        dt_s: float,
    ) -> tuple[float, float]:
        # The math of the functions above, inlined (one call each would double the update's
        # time); tests/pumhil/controllers/test_asmc_plus.py checks both against the same cases.
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0 s, got {dt_s!r}")
        qx, qy = q_mm
        vx, vy = qd_mm_s
        have_prev = self._have_prev

        fpx, fvx, fax, fpy, fvy, fay, fvyx = self._ff_reference(ref, dt_s, have_prev)
        qx, vx, qy, vy, rx, rvx, ry, rvy = self._feedback_state(qx, vx, qy, vy, ref, dt_s,
                                                                have_prev)
        self._have_prev = True
        self._adapt(dt_s)
        tx, ty, bw_v, desired = self._theta_x, self._theta_y, self._bw_v, self._desired

        k1, k2, ks, beta = self._k1, self._k2, self._ks, self._beta
        # (13), (14), (P7)
        ex = qx - rx
        ey = qy - ry
        dex = vx - rvx
        dey = vy - rvy
        iex = self._ie_x + ex * dt_s
        iey = self._ie_y + ey * dt_s
        sx = dex + k1[0] * ex + k2[0] * iex
        sy = dey + k1[1] * ey + k2[1] * iey
        if self._inv_bl is None:
            rob_x = beta[0] * sign(sx)
            rob_y = beta[1] * sign(sy)
        else:
            rob_x = beta[0] * saturate(sx * self._inv_bl[0], 1.0)
            rob_y = beta[1] * saturate(sy * self._inv_bl[1], 1.0)

        mvx, mqx, mvy, mqy, wx, wyx, wy, svx, svyx, svy = self._regressor(
            qx, vx, qy, vy, fpx, fvx, fpy, fvy, fvyx)
        # (19), (17): u_a = qdd_d + phi theta
        uax = fax + mvx * tx[0] + mqx * tx[1] - svx * tx[2] - svyx * tx[3] - tx[4]
        uay = fay + mvy * ty[0] + mqy * ty[1] - svy * ty[2] - ty[3]
        if bw_v is not None:  # (P5): the column -sign(w) exp(-(w/v_b)^2) (breakaway_shape)
            zx = wx / bw_v
            zy = wy / bw_v
            bwx = (1.0 if wx > 0.0 else (-1.0 if wx < 0.0 else 0.0)) * math.exp(-zx * zx)
            bwy = (1.0 if wy > 0.0 else (-1.0 if wy < 0.0 else 0.0)) * math.exp(-zy * zy)
            uax -= bwx * self._fs_x
            uay -= bwy * self._fs_y
        # (15), (P3), (P8)
        if desired:
            (a1x, a0x), (a1y, a0y) = self._a_nom
            nom_x = a1x * dex + a0x * ex
            nom_y = a1y * dey + a0y * ey
        else:
            nom_x = nom_y = 0.0
        inv_b0 = self._inv_b0
        if self._gain_on:
            ux = self._rho_x * uax + (nom_x - k1[0] * dex - k2[0] * ex - ks[0] * sx - rob_x) * inv_b0[0]
            uy = self._rho_y * uay + (nom_y - k1[1] * dey - k2[1] * ey - ks[1] * sy - rob_y) * inv_b0[1]
            g = self._g_rho
            self._grad_rho = (g[0] * uax * sx, g[1] * uay * sy)
        elif desired:
            ux = (uax + nom_x - k1[0] * dex - k2[0] * ex - ks[0] * sx - rob_x) * inv_b0[0]
            uy = (uay + nom_y - k1[1] * dey - k2[1] * ey - ks[1] * sy - rob_y) * inv_b0[1]
        else:  # ASMC's (15), the same operations in the same order
            ux = (uax - k1[0] * dex - k2[0] * ex - ks[0] * sx - rob_x) * inv_b0[0]
            uy = (uay - k1[1] * dey - k2[1] * ey - ks[1] * sy - rob_y) * inv_b0[1]

        gm = self._gamma_x
        self._grad_x = (gm[0] * mvx * sx, gm[1] * mqx * sx, -gm[2] * svx * sx,
                        -gm[3] * svyx * sx, -gm[4] * sx)
        gm = self._gamma_y
        self._grad_y = (gm[0] * mvy * sy, gm[1] * mqy * sy, -gm[2] * svy * sy, -gm[3] * sy)
        if bw_v is not None:
            g = self._g_fs
            self._grad_fs = (-g[0] * bwx * sx, -g[1] * bwy * sy)

        self._ie_x = iex
        self._ie_y = iey
        self._e_x = ex
        self._e_y = ey
        self._sigma_x = sx
        self._sigma_y = sy
        self._u_raw_x = ux
        self._u_raw_y = uy
        u_max = self._u_max
        ux = saturate(ux, u_max)
        uy = saturate(uy, u_max)
        self._u_x = ux
        self._u_y = uy
        return (ux, uy)

    def _ff_reference(self, ref: Reference, dt_s: float,
                      have_prev: bool) -> tuple[float, float, float, float, float, float, float]:
        """(P6) The feedforward's reference at the time the command acts
        (extrapolate_reference): X's position, velocity, acceleration, Y's, and Y's velocity
        at X's actuation time (the coupling column)."""
        rx, ry = ref.pos_mm
        rvx, rvy = ref.vel_mm_s
        rax, ray = ref.acc_mm_s2
        if self._ff_on:
            if have_prev:
                apx, apy = self._acc_prev
                jx = (rax - apx) / dt_s
                jy = (ray - apy) / dt_s
            else:
                jx = jy = 0.0
            lx, ly = self._lead_ff
            fpx = rx + (rvx + 0.5 * rax * lx) * lx
            fvx = rvx + (rax + 0.5 * jx * lx) * lx
            fax = rax + jx * lx
            fpy = ry + (rvy + 0.5 * ray * ly) * ly
            fvy = rvy + (ray + 0.5 * jy * ly) * ly
            fay = ray + jy * ly
            fvyx = rvy + (ray + 0.5 * jy * lx) * lx  # Y at X's actuation time (the coupling column)
            self._acc_prev = (rax, ray)
        else:
            fpx, fvx, fax, fpy, fvy, fay, fvyx = rx, rvx, rax, ry, rvy, ray, rvy

        return fpx, fvx, fax, fpy, fvy, fay, fvyx

    def _feedback_state(self, qx: float, vx: float, qy: float, vy: float, ref: Reference,
                        dt_s: float, have_prev: bool) -> tuple[float, ...]:
        """The state and reference the feedback acts on: ASMC's delay compensation, then
        (P7) the reference velocity as the estimator sees the stage's."""
        rx, ry = ref.pos_mm
        rvx, rvy = ref.vel_mm_s
        rax, ray = ref.acc_mm_s2
        lead = self._lead_s
        if lead > 0.0:  # the delay compensation of the feedback, as ASMC's
            qx, vx, qy, vy, rx, rvx, ry, rvy = at_actuation(
                qx, vx, qy, vy, rx, rvx, rax, ry, rvy, ray, (self._u_x, self._u_y), self._model, lead)
        # (P7): the reference velocity as the estimator sees the stage's (matched_reference_velocity).
        if self._matched:
            if have_prev:
                ppx, ppy = self._pos_prev
                rvx = (rx - ppx) / dt_s
                rvy = (ry - ppy) / dt_s
            self._pos_prev = (rx, ry)

        return qx, vx, qy, vy, rx, rvx, ry, rvy

    def _adapt(self, dt_s: float) -> None:
        """(18), (20), (P1)-(P3), (P5): explicit Euler over the period that just ended, then
        the projections (adapt, project)."""
        tx = self._theta_x
        ty = self._theta_y
        gx = self._grad_x
        gy = self._grad_y
        leak = self._leak
        if leak == 0.0:
            tx[0] -= dt_s * gx[0]
            tx[1] -= dt_s * gx[1]
            tx[2] -= dt_s * gx[2]
            tx[3] -= dt_s * gx[3]
            tx[4] -= dt_s * gx[4]
            ty[0] -= dt_s * gy[0]
            ty[1] -= dt_s * gy[1]
            ty[2] -= dt_s * gy[2]
            ty[3] -= dt_s * gy[3]
        else:
            t0x, t0y = self._theta0_x, self._theta0_y
            for i in range(5):
                tx[i] -= dt_s * (gx[i] + leak * (tx[i] - t0x[i]))
            for i in range(4):
                ty[i] -= dt_s * (gy[i] + leak * (ty[i] - t0y[i]))
        px = self._proj_x
        if px is not None:  # project(), unrolled
            (l0, l1, l2, l3, l4), (h0, h1, h2, h3, h4) = px
            t0, t1, t2, t3, t4 = tx
            tx[0] = l0 if t0 < l0 else (h0 if t0 > h0 else t0)
            tx[1] = l1 if t1 < l1 else (h1 if t1 > h1 else t1)
            tx[2] = l2 if t2 < l2 else (h2 if t2 > h2 else t2)
            tx[3] = l3 if t3 < l3 else (h3 if t3 > h3 else t3)
            tx[4] = l4 if t4 < l4 else (h4 if t4 > h4 else t4)
        py = self._proj_y
        if py is not None:
            (m0, m1, m2, m3), (n0, n1, n2, n3) = py
            t0, t1, t2, t3 = ty
            ty[0] = m0 if t0 < m0 else (n0 if t0 > n0 else t0)
            ty[1] = m1 if t1 < m1 else (n1 if t1 > n1 else t1)
            ty[2] = m2 if t2 < m2 else (n2 if t2 > n2 else t2)
            ty[3] = m3 if t3 < m3 else (n3 if t3 > n3 else t3)
        bw_v = self._bw_v
        if bw_v is not None:  # (P5)
            gfx, gfy = self._grad_fs
            fsx = self._fs_x - dt_s * (gfx + leak * self._fs_x)
            fsy = self._fs_y - dt_s * (gfy + leak * self._fs_y)
            box = self._fs_box
            if box is not None:
                (flo, fhi), (glo, ghi) = box
                fsx = flo if fsx < flo else (fhi if fsx > fhi else fsx)
                fsy = glo if fsy < glo else (ghi if fsy > ghi else fsy)
            self._fs_x = fsx
            self._fs_y = fsy
        if self._gain_on:  # (P3), always with its box (the parameters require it)
            grx, gry = self._grad_rho
            r0x, r0y = self._rho0
            rhx = self._rho_x - dt_s * (grx + leak * (self._rho_x - r0x))
            rhy = self._rho_y - dt_s * (gry + leak * (self._rho_y - r0y))
            (rlo, rhi), (slo, shi) = self._rho_box  # type: ignore[misc]
            self._rho_x = rlo if rhx < rlo else (rhi if rhx > rhi else rhx)
            self._rho_y = slo if rhy < slo else (shi if rhy > shi else rhy)


    def _regressor(self, qx: float, vx: float, qy: float, vy: float, fpx: float, fvx: float,
                   fpy: float, fvy: float, fvyx: float) -> tuple[float, ...]:
        """(P8) the model columns, (P4) the friction and coupling columns (friction_shape):
        the columns' states, the friction velocities and their signs (or tanh)."""
        desired = self._desired
        if desired:
            mvx, mqx, mvy, mqy = fvx, fpx, fvy, fpy
        else:
            mvx, mqx, mvy, mqy = vx, qx, vy, qy
        if self._fric_ff:
            wx, wyx, wy = fvx, fvyx, fvy
        else:
            wx, wyx, wy = vx, vy, vy
        scale = self._scale
        if scale is None:  # sign(), inlined
            svx = 1.0 if wx > 0.0 else (-1.0 if wx < 0.0 else 0.0)
            svyx = 1.0 if wyx > 0.0 else (-1.0 if wyx < 0.0 else 0.0)
            svy = 1.0 if wy > 0.0 else (-1.0 if wy < 0.0 else 0.0)
        else:
            svx = math.tanh(wx / scale)
            svyx = math.tanh(wyx / scale)
            svy = math.tanh(wy / scale)
        return mvx, mqx, mvy, mqy, wx, wyx, wy, svx, svyx, svy

    @property
    def fs_mm_s2(self) -> tuple[float, float]:
        """(P5) The break-away estimates ``(f_s,x, f_s,y)`` used in the last command."""
        return (self._fs_x, self._fs_y)

    @property
    def b0_mm_s2_per_v(self) -> tuple[float, float]:
        """(P3) The gain estimates ``(1/rho_hat_x, 1/rho_hat_y)`` used in the last command."""
        return (1.0 / self._rho_x, 1.0 / self._rho_y)

    def telemetry(self) -> dict[str, float]:
        out = {
            "e_x_mm": self._e_x,
            "e_y_mm": self._e_y,
            "sigma_x_mm_s": self._sigma_x,
            "sigma_y_mm_s": self._sigma_y,
            "u_unsat_x_v": self._u_raw_x,
            "u_unsat_y_v": self._u_raw_y,
        }
        for n, t in zip(THETA_X_NAMES, self._theta_x):
            out["theta_x_" + n] = t
        for n, t in zip(THETA_Y_NAMES, self._theta_y):
            out["theta_y_" + n] = t
        out["theta_x_fs_mm_s2"] = self._fs_x
        out["theta_x_b0_mm_s2_per_v"] = 1.0 / self._rho_x
        out["theta_y_fs_mm_s2"] = self._fs_y
        out["theta_y_b0_mm_s2_per_v"] = 1.0 / self._rho_y
        return out


# --------------------------------------------------------------------------- from the stage


def params_from_stage(stage: StageConfig | None) -> AsmcPlusParams:
    """ASMC's parameters as the registry builds them for ``stage`` (so that with every change
    off this is ``asmc``), with ``controllers.asmc_plus`` applied; ``None``: the paper's ASMC
    with the changes off (the registry's rule for a controller built outside a run)."""
    from .registry import build as build_controller

    asmc = build_controller("asmc", stage)
    assert isinstance(asmc, AsmcController)
    base = asmc.params
    if stage is None:
        return AsmcPlusParams.from_asmc(base)
    o = stage.controllers.asmc_plus
    mx, my = base.models
    ch: dict[str, Any] = {}
    if o.gamma_x is not None:
        ch["gamma_x"] = o.gamma_x
    if o.gamma_y is not None:
        ch["gamma_y"] = o.gamma_y
    if o.projection:
        bx, by = o.box_x, o.box_y
        ch["theta_min_x"] = tuple(getattr(bx, n)[0] for n in THETA_X_NAMES)
        ch["theta_max_x"] = tuple(getattr(bx, n)[1] for n in THETA_X_NAMES)
        ch["theta_min_y"] = tuple(getattr(by, n)[0] for n in THETA_Y_NAMES)
        ch["theta_max_y"] = tuple(getattr(by, n)[1] for n in THETA_Y_NAMES)
        ch["fs_min_mm_s2"] = (bx.fs_mm_s2[0], by.fs_mm_s2[0])
        ch["fs_max_mm_s2"] = (bx.fs_mm_s2[1], by.fs_mm_s2[1])
    ch["leakage_per_s"] = o.leakage_per_s
    if o.gain_adaptation:  # (P3) always with its box: away from zero
        bx, by = o.box_x, o.box_y
        ch["b0_min_mm_s2_per_v"] = (bx.b0_mm_s2_per_v[0], by.b0_mm_s2_per_v[0])
        ch["b0_max_mm_s2_per_v"] = (bx.b0_mm_s2_per_v[1], by.b0_mm_s2_per_v[1])
        ch["gamma_b0inv_v_s4_mm3"] = (o.gamma_b0inv_v_s4_mm3.x, o.gamma_b0inv_v_s4_mm3.y)
    ch["friction_feedforward"] = o.friction_feedforward
    ch["friction_velocity_scale_mm_s"] = o.friction_velocity_scale_mm_s
    if o.breakaway:
        ch["breakaway_velocity_mm_s"] = o.breakaway_velocity_mm_s
        ch["gamma_breakaway"] = (o.gamma_breakaway.x, o.gamma_breakaway.y)
    ch["feedforward_lead_s"] = resolved_lead_s(stage)
    ch["matched_velocity_error"] = o.matched_velocity_error
    ch["desired_regressor"] = o.desired_regressor
    return AsmcPlusParams.from_asmc(base, **ch)


def resolved_lead_s(stage: StageConfig) -> _Pair:
    """(P6) ``controllers.asmc_plus.feedforward_lead_s``, or where it is null the bus latency of
    each axis (:func:`pumhil.protocol.timing.lockstep_latency_s`: the stage's bit rate and
    ``loop.host_time_s``) plus half a period: the middle of the interval the command acts."""
    lead = stage.controllers.asmc_plus.feedforward_lead_s
    if lead is not None:
        return (lead.x, lead.y)
    from pumhil.protocol.timing import lockstep_latency_s

    lat = lockstep_latency_s(stage)
    half = 0.5 * float(stage.loop.period_s)
    return (lat[0] + half, lat[1] + half)


def build(stage: StageConfig | None, params: AsmcPlusParams | None = None,
          **overrides: Any) -> AsmcPlusController:
    """The entry point ``asmc_plus`` (group ``pumhil.controllers``): ``obj(stage, **options)``.
    ``params`` replaces the parameters; options are fields of :class:`AsmcPlusParams`
    (validated again)."""
    if params is None:
        p = params_from_stage(stage)
    elif not isinstance(params, AsmcPlusParams):
        raise TypeError(f"controller 'asmc_plus' takes AsmcPlusParams, got {type(params).__name__}")
    else:
        p = params
    if overrides:
        fields = {f.name for f in dataclasses.fields(AsmcPlusParams)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise TypeError(f"controller 'asmc_plus' has no option {', '.join(map(repr, bad))}; "
                            f"options: {', '.join(sorted(fields))}")
        p = dataclasses.replace(p, **overrides)
    return AsmcPlusController(p)
