"""SMC on the PID-type sliding mode with an extended state observer (SMC-ESO), eqs (31), (32).

Model and law, per axis ``(x, y)``, paper symbols::

    xdd + a1 xd + a0 x = b0 u + a(t)                                           (31)
    u   = u1 + ua + us                                                         (32)
    u1  = -a_hat / b0
    ua  = (xdd_d + a1 xd + a0 x) / b0
    us  = (-ks sigma - k1 de - k2 e - beta sign(sigma)) / b0
    e = x - x_d,  sigma = de + k1 e + k2 int(e)                                (14)

``a(t)`` lumps everything outside the nominal model (friction, coupling, disturbance, model
error); the ESO estimates it and ``u1`` cancels it.

The 1/b0 on ``us``
    (32) as printed omits ``1/b0`` on ``us``. The text says the SMC is "implemented same as the
    proposed controller" (15), which has ``T^{-1}`` on every term, and "all gains of the
    feedback control term are chosen the same as those of PID and ASMC" for a fair comparison:
    both only hold if ``us`` is divided by ``b0`` (without it the X feedback would be 4940
    times stronger, in volts per mm/s). So ``us`` is divided by ``b0``; with ``a_hat = 0`` this
    controller's feedback is exactly ASMC's with ``Gamma = 0`` and PID's.

Feedback signals
    ``sigma``, ``de`` and ``ua`` use the *measured* position and the shared velocity estimate
    (:class:`~pumhil.controllers.velocity.VelocityEstimator`), as PID and ASMC do, so the three
    controllers see identical feedback signals; the ESO supplies only ``a_hat``. ``int(e)`` is
    the rectangle sum including the current sample (as in ``pid.py`` / ``asmc.py``).

The observer
------------
Linear ESO on (31) with state ``z = [x, xd, a]``::

    dz/dt = A z + B u,   A = [[0, 1, 0], [-a0, -a1, 1], [0, 0, 0]],  B = [0, b0, 0]^T,
    y = C z,  C = [1, 0, 0]

bandwidth-parameterised (Gao): continuous gains ``[3 w0, 3 w0^2, w0^3]``, i.e. all three error
poles at ``s = -w0``, with the paper's ``w0 = 2 pi 150`` rad/s. At 1 kHz ``w0 T = 0.94``: that
is not a small step. Forward Euler maps the poles to ``z = 1 - w0 T = 0.06``, almost deadbeat,
which multiplies the 0.1 um encoder quantisation by large gains (the ``a`` gain is
``w0^3 T = 0.83 / T^2``) and keeps a one-step model error of the Euler-discretised plant.

Implemented instead (default, ``eso_method="zoh_current"``): the zero-order-hold discretised
*current estimator* of Miklosovic, Radke & Gao (2006), "Discrete implementation and
generalization of the extended state observer"::

    predict:  z_bar_k = Phi z_{k-1} + Gamma u_{k-1}        Phi = expm(A T),
                                                         Gamma = int_0^T expm(A tau) B dtau
    correct:  z_k = z_bar_k + L (y_k - C z_bar_k)

``Phi``/``Gamma`` are the exact ZOH discretisation of the nominal model *including* ``-a1``,
``-a0`` (the plant is linear between samples under a held command, so prediction has no
discretisation error), and the correction uses the *current* measurement ``y_k``, so ``a_hat_k``
used in ``u_k`` has no extra sample of lag. The estimation error obeys
``e_k = (I - L C) Phi e_{k-1}``; ``L`` places its three eigenvalues at ``z = exp(-w0 T)`` (the
exact image of ``s = -w0``; 0.39 at 1 kHz), found at construction by Ackermann's formula for
the pair ``(Phi, C Phi)``::

    L = p(Phi) O^{-1} [0, 0, 1]^T,  O = [C Phi; C Phi^2; C Phi^3],  p(z) = (z - exp(-w0 T))^3

(numpy, once per period; tests check the characteristic polynomial of ``(I - L C) Phi``). For
``a0 = a1 = 0`` this reduces to the closed form of the paper cited,
``L = [1 - b^3, 3 (1 - b)^2 (1 + b) / (2 T), (1 - b)^3 / T^2]`` with ``b = exp(-w0 T)``; its
``a`` gain is ``0.23 / T^2`` against Euler's ``0.83 / T^2``, hence the lower noise.

The design is for the period ``dt_s`` of :class:`SmcEsoParams`; the true period of every update
is checked and, if it differs from the active design by more than 5 %, the nearest design within
5 % is taken from a per-period cache, or one is computed for that period once (about 100 us of
numpy, so only on the first occurrence of a new period, e.g. a dropped frame at 2 ms).
``eso_method="euler"`` keeps the forward-Euler ESO for comparison:
``z_k = z_{k-1} + T [A z_{k-1} + B u_{k-1} + L_c (y_k - z1_{k-1})]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .base import (
    PAPER_MODELS,
    PAPER_WC_RAD_S,
    AxisModel,
    Controller,
    Reference,
    check_delay,
    check_finite,
    check_models,
    check_period,
    check_vector,
    saturate,
    sign,
)
from .prediction import at_actuation

ESO_METHODS = ("zoh_current", "euler")

_REDESIGN_TOL = 0.05  # relative period change that triggers another ZOH design
_CACHE_MAX = 64  # off-nominal designs kept; cleared (nominal kept) when full


def expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small dense matrices).

    Accurate to a few ulps for the ESO's ``[[A, B], [0, 0]] T`` (norm ~ 1); numpy only, so the
    package does not need scipy.
    """
    m = np.asarray(m, dtype=float)
    norm = float(np.max(np.sum(np.abs(m), axis=1))) if m.size else 0.0
    s = max(0, int(math.ceil(math.log2(norm / 0.25)))) if norm > 0.25 else 0
    x = m / (2.0**s)
    n = m.shape[0]
    out = np.eye(n)
    term = np.eye(n)
    for k in range(1, 30):
        term = term @ x / k
        out = out + term
        if np.max(np.abs(term)) < 1e-18 * max(1.0, float(np.max(np.abs(out)))):
            break
    for _ in range(s):
        out = out @ out
    return out


def eso_zoh_design(
    model: AxisModel, w0_rad_s: float, dt_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Phi, Gamma, L)`` of the ZOH current-estimator ESO for one axis and period.

    ``Phi`` 3x3, ``Gamma`` 3, ``L`` 3, such that ``(I - L C) Phi`` has the characteristic
    polynomial ``(z - exp(-w0 dt))^3``.
    """
    a = np.array([[0.0, 1.0, 0.0], [-model.a0, -model.a1, 1.0], [0.0, 0.0, 0.0]])
    b = np.array([0.0, model.b0, 0.0])
    aug = np.zeros((4, 4))
    aug[:3, :3] = a * dt_s
    aug[:3, 3] = b * dt_s
    e = expm(aug)
    phi = e[:3, :3]
    gam = e[:3, 3]
    c = np.array([1.0, 0.0, 0.0])
    h = c @ phi  # output matrix of the current-estimator error recursion
    obs = np.vstack([h, h @ phi, h @ phi @ phi])
    lam = math.exp(-w0_rad_s * dt_s)
    coeffs = np.poly([lam, lam, lam])  # z^3 + c1 z^2 + c2 z + c3
    p_phi = (
        phi @ phi @ phi + coeffs[1] * (phi @ phi) + coeffs[2] * phi + coeffs[3] * np.eye(3)
    )
    gain = p_phi @ np.linalg.solve(obs, np.array([0.0, 0.0, 1.0]))
    return phi, gam, gain


class ExtendedStateObserver:
    """One axis of the ESO on (31): estimates ``[x, xd, a]`` from position and command.

    ``update(y_mm, u_prev_v, dt_s)`` takes the current measurement and the command that was
    held during the period that just ended; it returns ``a_hat`` in mm/s^2.
    """

    def __init__(
        self, model: AxisModel, w0_rad_s: float, dt_s: float = 1e-3, method: str = "zoh_current"
    ) -> None:
        if method not in ESO_METHODS:
            raise ValueError(f"method must be one of {ESO_METHODS}, got {method!r}")
        self.model = check_models("model", (model, model))[0]
        self.w0_rad_s = check_vector("w0_rad_s", (w0_rad_s,), 1, positive=True)[0]
        self.method = method
        self.dt_design_s = check_period("dt_s", dt_s)
        self._cache: list[tuple[float, ...]] = []  # designs for off-nominal periods
        self._nominal = self._design(self.dt_design_s)
        self._use(self._nominal)
        # continuous bandwidth-parameterised gains, for the Euler variant
        w = self.w0_rad_s
        self._lc = (3.0 * w, 3.0 * w * w, w * w * w)
        self.reset(0.0)

    def _design(self, dt_s: float) -> tuple[float, ...]:
        phi, gam, gain = eso_zoh_design(self.model, self.w0_rad_s, dt_s)
        return (
            dt_s,
            float(phi[0, 0]), float(phi[0, 1]), float(phi[0, 2]),
            float(phi[1, 0]), float(phi[1, 1]), float(phi[1, 2]),
            float(gam[0]), float(gam[1]),
            float(gain[0]), float(gain[1]), float(gain[2]),
        )  # fmt: skip

    def _use(self, d: tuple[float, ...]) -> None:
        (self._dt_active, self._p11, self._p12, self._p13, self._p21, self._p22, self._p23,
         self._g1, self._g2, self._l1, self._l2, self._l3) = d  # fmt: skip

    def _switch(self, dt_s: float) -> None:
        """Select the nearest design within 5 % of ``dt_s``, or compute one and cache it."""
        best = self._nominal
        best_err = abs(dt_s - best[0])
        for d in self._cache:
            err = abs(dt_s - d[0])
            if err < best_err:
                best, best_err = d, err
        if best_err > _REDESIGN_TOL * best[0]:
            if len(self._cache) >= _CACHE_MAX:
                self._cache.clear()
            best = self._design(dt_s)
            self._cache.append(best)
        self._use(best)

    @property
    def gain(self) -> tuple[float, float, float]:
        """Observer gain ``L`` of the active ZOH design."""
        return (self._l1, self._l2, self._l3)

    @property
    def state(self) -> tuple[float, float, float]:
        """``(x_hat mm, xd_hat mm/s, a_hat mm/s^2)``."""
        return (self.z1, self.z2, self.z3)

    def reset(self, y_mm: float) -> None:
        self.z1 = float(y_mm)
        self.z2 = 0.0
        self.z3 = 0.0

    def update(self, y_mm: float, u_prev_v: float, dt_s: float) -> float:
        z1, z2, z3 = self.z1, self.z2, self.z3
        if self.method == "zoh_current":
            dta = self._dt_active
            if dt_s != dta and abs(dt_s - dta) > _REDESIGN_TOL * dta:
                self._switch(dt_s)
            p1 = self._p11 * z1 + self._p12 * z2 + self._p13 * z3 + self._g1 * u_prev_v
            p2 = self._p21 * z1 + self._p22 * z2 + self._p23 * z3 + self._g2 * u_prev_v
            eps = y_mm - p1
            self.z1 = p1 + self._l1 * eps
            self.z2 = p2 + self._l2 * eps
            self.z3 = z3 + self._l3 * eps
        else:
            m = self.model
            l1, l2, l3 = self._lc
            eps = y_mm - z1
            self.z1 = z1 + dt_s * (z2 + l1 * eps)
            self.z2 = z2 + dt_s * (-m.a0 * z1 - m.a1 * z2 + z3 + m.b0 * u_prev_v + l2 * eps)
            self.z3 = z3 + dt_s * (l3 * eps)
        return self.z3


@dataclass(frozen=True)
class SmcEsoParams:
    """Parameters of (31)-(32), per axis ``(x, y)``.

    ``k1`` 1/s, ``k2`` 1/s^2 (Hurwitz ``s^2 + k1 s + k2``: both > 0), ``ks`` 1/s, ``beta``
    mm/s^2, ``w0_rad_s`` observer bandwidth, ``dt_s`` the period the observer is designed for.
    """

    models: tuple[AxisModel, AxisModel]
    k1: tuple[float, float]
    k2: tuple[float, float]
    ks: tuple[float, float]
    beta: tuple[float, float]
    w0_rad_s: tuple[float, float] = (2.0 * math.pi * 150.0, 2.0 * math.pi * 150.0)
    dt_s: float = 1e-3
    eso_method: str = "zoh_current"
    u_max_v: float = 10.0
    boundary_layer_mm_s: tuple[float, float] | None = None
    delay_compensation_s: float = 0.0

    def __post_init__(self) -> None:
        v: dict[str, object] = {"models": check_models("models", self.models)}
        v["k1"] = check_vector("k1", self.k1, 2, positive=True)
        v["k2"] = check_vector("k2", self.k2, 2, positive=True)
        v["ks"] = check_vector("ks", self.ks, 2, nonnegative=True)
        v["beta"] = check_vector("beta", self.beta, 2, nonnegative=True)
        v["w0_rad_s"] = check_vector("w0_rad_s", self.w0_rad_s, 2, positive=True)
        v["dt_s"] = check_period("dt_s", self.dt_s)
        if self.eso_method not in ESO_METHODS:
            raise ValueError(f"eso_method must be one of {ESO_METHODS}, got {self.eso_method!r}")
        u_max = check_finite("u_max_v", self.u_max_v)
        if not u_max > 0.0:
            raise ValueError(f"u_max_v must be > 0 V, got {self.u_max_v!r}")
        v["u_max_v"] = u_max
        if self.boundary_layer_mm_s is not None:
            v["boundary_layer_mm_s"] = check_vector(
                "boundary_layer_mm_s", self.boundary_layer_mm_s, 2, positive=True
            )
        v["delay_compensation_s"] = check_delay("delay_compensation_s", self.delay_compensation_s)
        for name, value in v.items():
            object.__setattr__(self, name, value)

    @classmethod
    def paper_defaults(cls, **kwargs: object) -> SmcEsoParams:
        """Section 4.3: ``k1 = k2 = ks = w_c``, ``beta = 0.001``, ``w0 = 2 pi 150`` rad/s."""
        wc = PAPER_WC_RAD_S
        base: dict[str, object] = dict(models=PAPER_MODELS, k1=wc, k2=wc, ks=wc, beta=(0.001, 0.001))
        base.update(kwargs)
        # keywords of any type: __post_init__ checks every field and names a wrong one
        return cls(**base)  # type: ignore[arg-type]


class SmcEsoController(Controller):
    """Eq (32) with the ESO of (31); saturated to ``±u_max_v``."""

    name = "smc_eso"

    def __init__(self, params: SmcEsoParams | None = None) -> None:
        p = SmcEsoParams.paper_defaults() if params is None else params
        if not isinstance(p, SmcEsoParams):
            raise TypeError(f"params must be SmcEsoParams, got {type(p).__name__}")
        self.params = p
        mx, my = p.models
        self._model = ((mx.b0, mx.a1, mx.a0), (my.b0, my.a1, my.a0))
        self._inv_b0 = (1.0 / mx.b0, 1.0 / my.b0)
        self._k1, self._k2, self._ks, self._beta = p.k1, p.k2, p.ks, p.beta
        bl = p.boundary_layer_mm_s
        self._inv_bl = None if bl is None else (1.0 / bl[0], 1.0 / bl[1])
        self.eso = (
            ExtendedStateObserver(mx, p.w0_rad_s[0], p.dt_s, p.eso_method),
            ExtendedStateObserver(my, p.w0_rad_s[1], p.dt_s, p.eso_method),
        )
        self._u_max = p.u_max_v
        self._lead_s = p.delay_compensation_s
        self.reset((0.0, 0.0))

    def reset(self, q_mm: tuple[float, float]) -> None:
        self.eso[0].reset(q_mm[0])
        self.eso[1].reset(q_mm[1])
        self._ie_x = 0.0
        self._ie_y = 0.0
        self._e_x = 0.0
        self._e_y = 0.0
        self._sigma_x = 0.0
        self._sigma_y = 0.0
        self._ahat_x = 0.0
        self._ahat_y = 0.0
        self._u_raw_x = 0.0
        self._u_raw_y = 0.0
        self._u_x = 0.0  # previous saturated commands: ESO input and delay compensation
        self._u_y = 0.0

    def update(
        self,
        q_mm: tuple[float, float],
        qd_mm_s: tuple[float, float],
        ref: Reference,
        dt_s: float,
    ) -> tuple[float, float]:
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0 s, got {dt_s!r}")
        qx, qy = q_mm
        # The ESO runs on the measurement and the command held over the last period.
        ahx = self.eso[0].update(qx, self._u_x, dt_s)
        ahy = self.eso[1].update(qy, self._u_y, dt_s)
        vx, vy = qd_mm_s
        rx, ry = ref.pos_mm
        rvx, rvy = ref.vel_mm_s
        rax, ray = ref.acc_mm_s2
        (bx, a1x, a0x), (by, a1y, a0y) = self._model
        lead = self._lead_s
        if lead > 0.0:
            qx, vx, qy, vy, rx, rvx, ry, rvy = at_actuation(
                qx, vx, qy, vy, rx, rvx, rax, ry, rvy, ray, (self._u_x, self._u_y), self._model, lead)
        k1, k2, ks, beta = self._k1, self._k2, self._ks, self._beta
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
        # (32): u1 + ua + us, every term over b0
        ux = (-ahx + (rax + a1x * vx + a0x * qx)
              - ks[0] * sx - k1[0] * dex - k2[0] * ex - rob_x) * self._inv_b0[0]  # fmt: skip
        uy = (-ahy + (ray + a1y * vy + a0y * qy)
              - ks[1] * sy - k1[1] * dey - k2[1] * ey - rob_y) * self._inv_b0[1]  # fmt: skip
        self._ie_x = iex
        self._ie_y = iey
        self._e_x = ex
        self._e_y = ey
        self._sigma_x = sx
        self._sigma_y = sy
        self._ahat_x = ahx
        self._ahat_y = ahy
        self._u_raw_x = ux
        self._u_raw_y = uy
        u_max = self._u_max
        ux = saturate(ux, u_max)
        uy = saturate(uy, u_max)
        self._u_x = ux
        self._u_y = uy
        return (ux, uy)

    def telemetry(self) -> dict[str, float]:
        ex, ey = self.eso
        return {
            "e_x_mm": self._e_x,
            "e_y_mm": self._e_y,
            "sigma_x_mm_s": self._sigma_x,
            "sigma_y_mm_s": self._sigma_y,
            "a_hat_x_mm_s2": self._ahat_x,
            "a_hat_y_mm_s2": self._ahat_y,
            "eso_pos_x_mm": ex.z1,
            "eso_pos_y_mm": ey.z1,
            "eso_vel_x_mm_s": ex.z2,
            "eso_vel_y_mm_s": ey.z2,
            "u_unsat_x_v": self._u_raw_x,
            "u_unsat_y_v": self._u_raw_y,
        }


__all__ = [
    "ESO_METHODS",
    "ExtendedStateObserver",
    "SmcEsoController",
    "SmcEsoParams",
    "eso_zoh_design",
    "expm",
]
