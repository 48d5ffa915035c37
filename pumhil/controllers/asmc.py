"""The proposed adaptive sliding mode controller (ASMC), section 3, eqs (13)-(20).

Per axis, host order ``(x, y)`` (the paper writes vectors ``[y, x]``)::

    e     = q - q_d                                                            (13)
    sigma = de + k1 e + k2 int(e)                                              (14)
    u     = T^{-1} [ qdd_d + phi theta_hat - k1 de - k2 e - ks sigma - beta sign(sigma) ]
                                                                               (15)-(17), (19)
    d(theta_hat)/dt = -Gamma phi^T sigma                                       (18), (20)

with the regressors and parameters

    Y: phi_y = [dy, y, -sign(dy), -1],              theta_y = [a_y1, a_y0, f_y1, f_y2]
    X: phi_x = [dx, x, -sign(dx), -sign(dy), -1],   theta_x = [a_x1, a_x0, f_x1, c1, f_x2 + c2]

(the X axis carries the unilateral coupling (8) ``f_yx = c1 sign(dy) + c2`` from Y). Units:
``a1`` 1/s, ``a0`` 1/s^2, friction and coupling coefficients mm/s^2 (accelerations, like
``b0 u``), ``sigma`` mm/s, ``beta`` mm/s^2. With the plant (12) the law gives (22)
``dsigma/dt = phi theta_tilde + d - ks sigma - beta sign(sigma)`` and the Lyapunov function (21)
``V = 1/2 sigma^2 + 1/2 theta_tilde^T Gamma^-1 theta_tilde`` decreases as in (23)-(24); see
:meth:`AsmcController.lyapunov`.

Paper configuration (section 4.3, :meth:`AsmcParams.paper_defaults`): ``k1 = k2 = ks =
diag(w_c)`` with ``w_cx = 2 pi 100``, ``w_cy = 2 pi 80`` rad/s, ``beta = 0.001``,
``Gamma_y = diag(10, 10, 1000, 10)``, ``Gamma_x = diag(10, 10, 1000, 10, 1)``, ``theta_hat(0)``
= the identified ``a1, a0`` (eqs (28), (29)) and zero friction/coupling.

Discretisation (the loop passes the true period ``dt_k``):

* ``int(e)_k = int(e)_{k-1} + e_k dt_k`` (rectangle including the current sample; the same in
  PID and SMC-ESO, so the three linear feedbacks are the same number).
* ``de`` = measured velocity estimate minus the reference velocity.
* Adaptation by explicit Euler with the true period: ``theta_k = theta_{k-1} - dt_k Gamma
  phi_{k-1}^T sigma_{k-1}``. The step from sample ``k-1`` is applied when sample ``k`` arrives
  (only then is ``dt_k`` known), so ``u_k`` uses ``theta_k``, which depends on data up to
  ``k-1`` only.

Options, all OFF in the paper configuration:

* ``theta_min_* / theta_max_*``: projection of each estimate onto ``[min, max]`` after every
  step (``None`` = no projection; infinite bounds allowed per element).
* ``boundary_layer_mm_s``: ``beta sat(sigma / phi)`` instead of ``beta sign(sigma)``.
* ``adapt_coupling=False``: the ``c1`` estimate is held at 0 (section 5.1, case 1; ``c2`` stays
  lumped with ``f_x2`` and is still adapted). The paper's main configuration adapts it (True).
* ``delay_compensation_s``: control the predicted state at actuation time, see
  :mod:`pumhil.controllers.prediction`.

The command is saturated to ``±u_max_v``; no anti-windup (the paper has none).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sized
from dataclasses import dataclass

from .base import (
    PAPER_MODELS,
    PAPER_WC_RAD_S,
    AxisModel,
    Controller,
    Reference,
    check_delay,
    check_finite,
    check_models,
    check_vector,
    saturate,
    sign,
)
from .prediction import at_actuation

THETA_X_NAMES = ("a1_per_s", "a0_per_s2", "f1_mm_s2", "c1_mm_s2", "f2c2_mm_s2")
THETA_Y_NAMES = ("a1_per_s", "a0_per_s2", "f1_mm_s2", "f2_mm_s2")


def _check_bounds(name: str, value: object, n: int) -> tuple[float, ...] | None:
    """``None`` or ``n`` non-NaN floats (``±inf`` allowed: an open side)."""
    if value is None:
        return None
    if (isinstance(value, (str, bytes)) or not isinstance(value, Sized)
            or not isinstance(value, Iterable) or len(value) != n):
        raise ValueError(f"{name} must be None or a sequence of {n} numbers, got {value!r}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool):
            raise ValueError(f"{name}[{i}] must be a number, got {v!r}")
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{name}[{i}] must be a number, got {v!r}") from None
        if math.isnan(f):
            raise ValueError(f"{name}[{i}] must be a number, got {v!r}")
        out.append(f)
    return tuple(out)


@dataclass(frozen=True)
class AsmcParams:
    """Parameters of eqs (14)-(20), per axis ``(x, y)`` unless named ``_x``/``_y``.

    ``k1`` 1/s, ``k2`` 1/s^2 (``s^2 + k1 s + k2`` must be Hurwitz: both > 0), ``ks`` 1/s,
    ``beta`` mm/s^2. ``gamma_x`` (5) / ``gamma_y`` (4): adaptation rates, order of
    ``theta_x = [a1, a0, f1, c1, f2 + c2]`` / ``theta_y = [a1, a0, f1, f2]``. ``theta0_*``:
    initial estimates, ``None`` = identified ``a1, a0`` from ``models`` and zeros.
    """

    models: tuple[AxisModel, AxisModel]
    k1: tuple[float, float]
    k2: tuple[float, float]
    ks: tuple[float, float]
    beta: tuple[float, float]
    gamma_x: tuple[float, float, float, float, float]
    gamma_y: tuple[float, float, float, float]
    theta0_x: tuple[float, float, float, float, float] | None = None
    theta0_y: tuple[float, float, float, float] | None = None
    u_max_v: float = 10.0
    adapt_coupling: bool = True
    boundary_layer_mm_s: tuple[float, float] | None = None
    theta_min_x: tuple[float, float, float, float, float] | None = None
    theta_max_x: tuple[float, float, float, float, float] | None = None
    theta_min_y: tuple[float, float, float, float] | None = None
    theta_max_y: tuple[float, float, float, float] | None = None
    delay_compensation_s: float = 0.0

    def __post_init__(self) -> None:
        models = check_models("models", self.models)
        v: dict[str, object] = {"models": models}
        v["k1"] = check_vector("k1", self.k1, 2, positive=True)  # Hurwitz: s^2 + k1 s + k2
        v["k2"] = check_vector("k2", self.k2, 2, positive=True)
        v["ks"] = check_vector("ks", self.ks, 2, nonnegative=True)
        v["beta"] = check_vector("beta", self.beta, 2, nonnegative=True)
        v["gamma_x"] = check_vector("gamma_x", self.gamma_x, 5, nonnegative=True)
        v["gamma_y"] = check_vector("gamma_y", self.gamma_y, 4, nonnegative=True)
        # None stays None (resolved from ``models`` by initial_theta), so that
        # dataclasses.replace(params, models=...) follows the new models.
        theta0_x = None if self.theta0_x is None else check_vector("theta0_x", self.theta0_x, 5)
        theta0_y = None if self.theta0_y is None else check_vector("theta0_y", self.theta0_y, 4)
        if theta0_x is not None:
            v["theta0_x"] = theta0_x
        if theta0_y is not None:
            v["theta0_y"] = theta0_y
        init_x, init_y = self._initial_theta(models, theta0_x, theta0_y)
        init = {"x": init_x, "y": init_y}
        u_max = check_finite("u_max_v", self.u_max_v)
        if not u_max > 0.0:
            raise ValueError(f"u_max_v must be > 0 V, got {self.u_max_v!r}")
        v["u_max_v"] = u_max
        if not isinstance(self.adapt_coupling, bool):
            raise ValueError(f"adapt_coupling must be a bool, got {self.adapt_coupling!r}")
        if self.boundary_layer_mm_s is not None:
            v["boundary_layer_mm_s"] = check_vector(
                "boundary_layer_mm_s", self.boundary_layer_mm_s, 2, positive=True
            )
        for axis, n in (("x", 5), ("y", 4)):
            lo = _check_bounds(f"theta_min_{axis}", getattr(self, f"theta_min_{axis}"), n)
            hi = _check_bounds(f"theta_max_{axis}", getattr(self, f"theta_max_{axis}"), n)
            if (lo is None) != (hi is None):
                raise ValueError(
                    f"theta_min_{axis} and theta_max_{axis} go together (projection), got "
                    f"{lo!r} and {hi!r}"
                )
            if lo is not None and hi is not None:
                t0 = init[axis]
                for i in range(n):
                    if not lo[i] <= hi[i]:
                        raise ValueError(
                            f"theta_min_{axis}[{i}] = {lo[i]!r} > theta_max_{axis}[{i}] = {hi[i]!r}"
                        )
                    if not lo[i] <= t0[i] <= hi[i]:
                        raise ValueError(
                            f"theta0_{axis}[{i}] = {t0[i]!r} outside [{lo[i]!r}, {hi[i]!r}]"
                        )
                v[f"theta_min_{axis}"] = lo
                v[f"theta_max_{axis}"] = hi
        v["delay_compensation_s"] = check_delay("delay_compensation_s", self.delay_compensation_s)
        for name, value in v.items():
            object.__setattr__(self, name, value)

    @staticmethod
    def _initial_theta(
        models: tuple[AxisModel, AxisModel],
        t0x: tuple[float, ...] | None,
        t0y: tuple[float, ...] | None,
    ) -> tuple[tuple[float, ...], tuple[float, ...]]:
        mx, my = models
        x = (mx.a1, mx.a0, 0.0, 0.0, 0.0) if t0x is None else tuple(t0x)
        y = (my.a1, my.a0, 0.0, 0.0) if t0y is None else tuple(t0y)
        return x, y

    def initial_theta(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``(theta_hat_x(0), theta_hat_y(0))``: ``theta0_*``, or identified ``a1, a0`` and zeros."""
        return self._initial_theta(self.models, self.theta0_x, self.theta0_y)

    @classmethod
    def paper_defaults(cls, **kwargs: object) -> AsmcParams:
        """Section 4.3 settings (any field can be overridden by keyword)."""
        wc = PAPER_WC_RAD_S
        base: dict[str, object] = dict(
            models=PAPER_MODELS,
            k1=wc,
            k2=wc,
            ks=wc,
            beta=(0.001, 0.001),
            gamma_x=(10.0, 10.0, 1000.0, 10.0, 1.0),
            gamma_y=(10.0, 10.0, 1000.0, 10.0),
        )
        base.update(kwargs)
        # keywords of any type: __post_init__ checks every field and names a wrong one
        return cls(**base)  # type: ignore[arg-type]


class AsmcController(Controller):
    """Eq (15) with the adaptive laws (18), (20); saturated to ``±u_max_v``."""

    name = "asmc"

    def __init__(self, params: AsmcParams | None = None) -> None:
        p = AsmcParams.paper_defaults() if params is None else params
        if not isinstance(p, AsmcParams):
            raise TypeError(f"params must be AsmcParams, got {type(p).__name__}")
        self.params = p
        mx, my = p.models
        self._model = ((mx.b0, mx.a1, mx.a0), (my.b0, my.a1, my.a0))
        self._inv_b0 = (1.0 / mx.b0, 1.0 / my.b0)
        self._k1, self._k2, self._ks, self._beta = p.k1, p.k2, p.ks, p.beta
        gx = list(p.gamma_x)
        t0x_init, t0y_init = p.initial_theta()
        t0x = list(t0x_init)
        if not p.adapt_coupling:  # section 5.1 case 1: c1 held at 0
            gx[3] = 0.0
            t0x[3] = 0.0
        self._gamma_x = tuple(gx)
        self._gamma_y = p.gamma_y
        self._theta0_x = tuple(t0x)
        self._theta0_y = t0y_init
        bl = p.boundary_layer_mm_s
        self._inv_bl = None if bl is None else (1.0 / bl[0], 1.0 / bl[1])
        # both bounds of an axis or neither (__post_init__ checks that they go together)
        self._proj_x = (None if p.theta_min_x is None or p.theta_max_x is None
                        else (p.theta_min_x, p.theta_max_x))
        self._proj_y = (None if p.theta_min_y is None or p.theta_max_y is None
                        else (p.theta_min_y, p.theta_max_y))
        self._u_max = p.u_max_v
        self._lead_s = p.delay_compensation_s
        self.reset((0.0, 0.0))

    def reset(self, q_mm: tuple[float, float]) -> None:
        self._theta_x = list(self._theta0_x)
        self._theta_y = list(self._theta0_y)
        # Gamma phi^T sigma of the previous sample, applied (times dt) at the next update.
        self._grad_x = (0.0, 0.0, 0.0, 0.0, 0.0)
        self._grad_y = (0.0, 0.0, 0.0, 0.0)
        self._ie_x = 0.0  # int(e), mm s
        self._ie_y = 0.0
        self._e_x = 0.0
        self._e_y = 0.0
        self._sigma_x = 0.0
        self._sigma_y = 0.0
        self._u_raw_x = 0.0
        self._u_raw_y = 0.0
        self._u_x = 0.0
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
        vx, vy = qd_mm_s
        rx, ry = ref.pos_mm
        rvx, rvy = ref.vel_mm_s
        rax, ray = ref.acc_mm_s2
        lead = self._lead_s
        if lead > 0.0:
            qx, vx, qy, vy, rx, rvx, ry, rvy = at_actuation(
                qx, vx, qy, vy, rx, rvx, rax, ry, rvy, ray, (self._u_x, self._u_y), self._model, lead)

        # (18), (20): explicit Euler over the period that just ended.
        tx = self._theta_x
        ty = self._theta_y
        gx = self._grad_x
        tx[0] -= dt_s * gx[0]
        tx[1] -= dt_s * gx[1]
        tx[2] -= dt_s * gx[2]
        tx[3] -= dt_s * gx[3]
        tx[4] -= dt_s * gx[4]
        gy = self._grad_y
        ty[0] -= dt_s * gy[0]
        ty[1] -= dt_s * gy[1]
        ty[2] -= dt_s * gy[2]
        ty[3] -= dt_s * gy[3]
        if self._proj_x is not None:
            lo_x, hi_x = self._proj_x
            for i in range(5):
                tx[i] = min(max(tx[i], lo_x[i]), hi_x[i])
        if self._proj_y is not None:
            lo_y, hi_y = self._proj_y
            for i in range(4):
                ty[i] = min(max(ty[i], lo_y[i]), hi_y[i])

        k1, k2, ks, beta = self._k1, self._k2, self._ks, self._beta
        # (13), (14)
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
        svx = sign(vx)
        svy = sign(vy)
        # (19): u_xa = qdd_d + phi_x theta_x,  phi_x = [dx, x, -sign(dx), -sign(dy), -1]
        uax = rax + vx * tx[0] + qx * tx[1] - svx * tx[2] - svy * tx[3] - tx[4]
        # (17): u_ya = qdd_d + phi_y theta_y,  phi_y = [dy, y, -sign(dy), -1]
        uay = ray + vy * ty[0] + qy * ty[1] - svy * ty[2] - ty[3]
        # (15)
        ux = (uax - k1[0] * dex - k2[0] * ex - ks[0] * sx - rob_x) * self._inv_b0[0]
        uy = (uay - k1[1] * dey - k2[1] * ey - ks[1] * sy - rob_y) * self._inv_b0[1]

        gm = self._gamma_x
        self._grad_x = (gm[0] * vx * sx, gm[1] * qx * sx, -gm[2] * svx * sx,
                        -gm[3] * svy * sx, -gm[4] * sx)
        gm = self._gamma_y
        self._grad_y = (gm[0] * vy * sy, gm[1] * qy * sy, -gm[2] * svy * sy, -gm[3] * sy)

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

    @property
    def theta_x(self) -> tuple[float, ...]:
        """``theta_hat_x = [a1, a0, f1, c1, f2 + c2]`` used in the last command."""
        return tuple(self._theta_x)

    @property
    def theta_y(self) -> tuple[float, ...]:
        """``theta_hat_y = [a1, a0, f1, f2]`` used in the last command."""
        return tuple(self._theta_y)

    @property
    def sigma_mm_s(self) -> tuple[float, float]:
        """``(sigma_x, sigma_y)`` of the last update, eq (14)."""
        return (self._sigma_x, self._sigma_y)

    def lyapunov(self, theta_x_true: tuple[float, ...], theta_y_true: tuple[float, ...]) -> float:
        """Eq (21) at the last update, for given true parameters (analysis/tests only).

        Components with ``Gamma = 0`` are not adapted (their error is constant) and are left
        out, since ``Gamma^-1`` does not exist for them.
        """
        v = 0.5 * (self._sigma_x * self._sigma_x + self._sigma_y * self._sigma_y)
        for th, tt, gm in ((self._theta_x, theta_x_true, self._gamma_x),
                           (self._theta_y, theta_y_true, self._gamma_y)):
            for i, gi in enumerate(gm):
                if gi > 0.0:
                    d = th[i] - tt[i]
                    v += 0.5 * d * d / gi
        return v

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
        return out


__all__ = ["AsmcController", "AsmcParams", "THETA_X_NAMES", "THETA_Y_NAMES"]
