"""An example pumhil controller plugin: PD with the nominal model's feedforward.

Control law, per axis, in the paper's symbols (host order ``(x, y)``)::

    e   = q - q_d                                                   eq (13)
    u   = T^{-1} (qdd_d + a1 qd_d + a0 q_d  -  k_d de  -  k_p e),   T = diag(b0)

The first three terms invert the nominal model of eq (5), ``qdd + a1 qd + a0 q = b0 u``
(feedforward); with it the nominal error obeys ``edd + (a1 + k_d) ed + (a0 + k_p) e = 0``.
The gains are PID's of eq (30) without the integral: ``k_d = k1 + ks``, ``k_p = k2 + ks k1``
from the stage config's ``controllers.feedback`` (section 4.3), so the loop has the paper's
bandwidth. No integral and no adaptation: friction (eq (12)) leaves a tracking error that
ASMC removes; that is the point of comparing with it.

Registered in pyproject.toml as ``pd_example = "pumhil_pd_plugin:PdController"``; pumhil calls
``PdController(stage, **options)``.
"""

from __future__ import annotations

from pumhil.controllers.base import (
    PAPER_MODELS,
    PAPER_WC_RAD_S,
    AxisModel,
    Controller,
    Reference,
    saturate,
)

__all__ = ["PdController"]


class PdController(Controller):
    """PD + model feedforward; saturated to ``±u_max_v``. Telemetry: the errors ``e`` (mm) and
    the feedforward part of the command (V), per axis."""

    name = "pd_example"

    def __init__(self, stage=None, *, feedforward: bool = True) -> None:
        if stage is None:  # outside a run: the paper's models and gains (section 4.3)
            models: tuple[AxisModel, AxisModel] = PAPER_MODELS
            k1 = k2 = ks = PAPER_WC_RAD_S
            u_max_v = 10.0
        else:
            ax = stage.axes
            models = (AxisModel(ax.x.b0, ax.x.a1, ax.x.a0), AxisModel(ax.y.b0, ax.y.a1, ax.y.a0))
            k1, k2, ks = stage.controllers.feedback.resolved()
            u_max_v = stage.limits.command_v
        self.models = models
        self.kd = (k1[0] + ks[0], k1[1] + ks[1])                  # 1/s
        self.kp = (k2[0] + ks[0] * k1[0], k2[1] + ks[1] * k1[1])  # 1/s^2
        self.u_max_v = float(u_max_v)
        self.feedforward = bool(feedforward)
        self.reset((0.0, 0.0))

    def reset(self, q_mm: tuple[float, float]) -> None:
        self._e = [0.0, 0.0]
        self._u_ff = [0.0, 0.0]

    def update(
        self,
        q_mm: tuple[float, float],
        qd_mm_s: tuple[float, float],
        ref: Reference,
        dt_s: float,
    ) -> tuple[float, float]:
        u = [0.0, 0.0]
        for i in (0, 1):
            m = self.models[i]
            e = q_mm[i] - ref.pos_mm[i]                 # mm
            de = qd_mm_s[i] - ref.vel_mm_s[i]           # mm/s
            ff = 0.0
            if self.feedforward:                        # V: eq (5) solved for u
                ff = (ref.acc_mm_s2[i] + m.a1 * ref.vel_mm_s[i] + m.a0 * ref.pos_mm[i]) / m.b0
            u[i] = saturate(ff - (self.kd[i] * de + self.kp[i] * e) / m.b0, self.u_max_v)
            self._e[i] = e
            self._u_ff[i] = ff
        return (u[0], u[1])

    def telemetry_names(self) -> tuple[str, ...]:
        return ("e_x_mm", "e_y_mm", "u_ff_x_v", "u_ff_y_v")

    def telemetry(self) -> dict[str, float]:
        # the keys of telemetry_names(), in the same order: the loop records the values so
        return {"e_x_mm": self._e[0], "e_y_mm": self._e[1],
                "u_ff_x_v": self._u_ff[0], "u_ff_y_v": self._u_ff[1]}
