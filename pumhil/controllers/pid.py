"""Conventional PID of section 4.3, eq (30), with gains equal to ASMC's linear feedback.

Control law, per axis (paper symbols, host order ``(x, y)``)::

    e = q - q_d                                              (13)
    u = -T^{-1} (k_p e + k_i int(e) + k_d de/dt)             (30),   T = diag(b0)

No feedforward: the paper's PID has none.

Gains
-----
The paper's gain line for (30) is garbled: the two axes' entries run together, and read
per axis it gives ``k_p = w_c^2``, ``k_i = w_c^2 + w_c``, ``k_d = 2 w_c``, i.e. ``k_p`` and
``k_i`` swapped with respect to the derivation below. Its stated intent is "the feedback gains
are identical with the proposed controller", so derive them from (15): with the
adaptation off (``Gamma = 0``), ``beta = 0`` and the model terms removed, (15) is
``u = -T^{-1} (k1 de + k2 e + ks sigma)``; substitute the sliding function (14)
``sigma = de + k1 e + k2 int(e)``::

    k1 de + k2 e + ks (de + k1 e + k2 int(e))
        = (k1 + ks) de + (k2 + ks k1) e + (ks k2) int(e)

so ``k_d = k1 + ks``, ``k_p = k2 + ks k1``, ``k_i = ks k2``. With the paper's
``k1 = k2 = ks = w_c``: ``k_d = 2 w_c``, ``k_p = w_c + w_c^2``, ``k_i = w_c^2``. The closed loop
of the nominal plant is then ``s^3 + (a1 + k_d) s^2 + (a0 + k_p) s + k_i``.

Discretisation (shared with SMC-ESO and ASMC so the linear feedback is the same number):
``int(e)_k = int(e)_{k-1} + e_k dt_k`` (the current sample is included), ``de/dt`` is the
measured velocity estimate minus the reference velocity. The command is saturated to
``±u_max_v``; there is no anti-windup (the paper has none).
"""

from __future__ import annotations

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
)
from .prediction import at_actuation


@dataclass(frozen=True)
class PidParams:
    """Parameters of eq (30), per axis ``(x, y)``.

    ``kp`` in 1/s^2, ``ki`` in 1/s^3, ``kd`` in 1/s (acceleration per unit error; divided by
    ``b0`` in the law). ``delay_compensation_s``: see :mod:`pumhil.controllers.prediction`.
    """

    models: tuple[AxisModel, AxisModel]
    kp: tuple[float, float]
    ki: tuple[float, float]
    kd: tuple[float, float]
    u_max_v: float = 10.0
    delay_compensation_s: float = 0.0

    def __post_init__(self) -> None:
        models = check_models("models", self.models)
        kp = check_vector("kp", self.kp, 2, positive=True)
        ki = check_vector("ki", self.ki, 2, nonnegative=True)
        kd = check_vector("kd", self.kd, 2, positive=True)
        u_max = check_finite("u_max_v", self.u_max_v)
        if not u_max > 0.0:
            raise ValueError(f"u_max_v must be > 0 V, got {self.u_max_v!r}")
        delay = check_delay("delay_compensation_s", self.delay_compensation_s)
        for i, axis in enumerate(("x", "y")):
            m = models[i]
            # Routh-Hurwitz of s^3 + (a1 + kd) s^2 + (a0 + kp) s + ki (nominal closed loop).
            c2, c1, c0 = m.a1 + kd[i], m.a0 + kp[i], ki[i]
            if not (c2 > 0.0 and c1 > 0.0 and c2 * c1 > c0):
                raise ValueError(
                    f"kp/ki/kd[{axis}] = {kp[i]!r}/{ki[i]!r}/{kd[i]!r}: the nominal closed loop "
                    f"s^3 + {c2:g} s^2 + {c1:g} s + {c0:g} is not Hurwitz"
                )
        for name, value in (("models", models), ("kp", kp), ("ki", ki), ("kd", kd),
                            ("u_max_v", u_max), ("delay_compensation_s", delay)):
            object.__setattr__(self, name, value)

    @classmethod
    def from_sliding_gains(
        cls,
        models: tuple[AxisModel, AxisModel],
        k1: tuple[float, float],
        k2: tuple[float, float],
        ks: tuple[float, float],
        **kwargs: float,
    ) -> PidParams:
        """PID equal to ASMC's linear feedback: ``kd = k1 + ks, kp = k2 + ks k1, ki = ks k2``."""
        k1_ = check_vector("k1", k1, 2, positive=True)
        k2_ = check_vector("k2", k2, 2, positive=True)
        ks_ = check_vector("ks", ks, 2, nonnegative=True)
        return cls(
            models=models,
            kp=(k2_[0] + ks_[0] * k1_[0], k2_[1] + ks_[1] * k1_[1]),
            ki=(ks_[0] * k2_[0], ks_[1] * k2_[1]),
            kd=(k1_[0] + ks_[0], k1_[1] + ks_[1]),
            **kwargs,
        )

    @classmethod
    def paper_defaults(cls, **kwargs: float) -> PidParams:
        """Section 4.3: ``k1 = k2 = ks = w_c``, ``w_cx = 2 pi 100``, ``w_cy = 2 pi 80`` rad/s."""
        wc = PAPER_WC_RAD_S
        return cls.from_sliding_gains(PAPER_MODELS, wc, wc, wc, **kwargs)


class PidController(Controller):
    """Eq (30): ``u = -T^{-1}(k_p e + k_i int e + k_d de)``, saturated to ``±u_max_v``."""

    name = "pid"

    def __init__(self, params: PidParams | None = None) -> None:
        p = PidParams.paper_defaults() if params is None else params
        if not isinstance(p, PidParams):
            raise TypeError(f"params must be PidParams, got {type(p).__name__}")
        self.params = p
        mx, my = p.models
        self._inv_b0 = (1.0 / mx.b0, 1.0 / my.b0)
        self._model = ((mx.b0, mx.a1, mx.a0), (my.b0, my.a1, my.a0))
        self._kp = p.kp
        self._ki = p.ki
        self._kd = p.kd
        self._u_max = p.u_max_v
        self._lead_s = p.delay_compensation_s
        self.reset((0.0, 0.0))

    def reset(self, q_mm: tuple[float, float]) -> None:
        self._ie_x = 0.0  # int(e) in mm s
        self._ie_y = 0.0
        self._e_x = 0.0
        self._e_y = 0.0
        self._u_raw_x = 0.0
        self._u_raw_y = 0.0
        self._u_x = 0.0  # previous saturated commands (delay compensation)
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
        lead = self._lead_s
        if lead > 0.0:
            rax, ray = ref.acc_mm_s2
            qx, vx, qy, vy, rx, rvx, ry, rvy = at_actuation(
                qx, vx, qy, vy, rx, rvx, rax, ry, rvy, ray, (self._u_x, self._u_y), self._model, lead)
        kp, ki, kd = self._kp, self._ki, self._kd
        ex = qx - rx
        ey = qy - ry
        self._ie_x += ex * dt_s
        self._ie_y += ey * dt_s
        ux = -(kp[0] * ex + ki[0] * self._ie_x + kd[0] * (vx - rvx)) * self._inv_b0[0]
        uy = -(kp[1] * ey + ki[1] * self._ie_y + kd[1] * (vy - rvy)) * self._inv_b0[1]
        self._e_x = ex
        self._e_y = ey
        self._u_raw_x = ux
        self._u_raw_y = uy
        u_max = self._u_max
        ux = saturate(ux, u_max)
        uy = saturate(uy, u_max)
        self._u_x = ux
        self._u_y = uy
        return (ux, uy)

    def telemetry(self) -> dict[str, float]:
        return {
            "e_x_mm": self._e_x,
            "e_y_mm": self._e_y,
            "int_e_x_mm_s": self._ie_x,
            "int_e_y_mm_s": self._ie_y,
            "u_unsat_x_v": self._u_raw_x,
            "u_unsat_y_v": self._u_raw_y,
        }


__all__ = ["PidController", "PidParams"]
