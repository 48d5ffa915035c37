"""Delay compensation shared by the three controllers: control the state at actuation time.

Between sampling the encoders and the drive applying the new command there is a delay ``L``
(bus transfer, drive processing). Every controller in this package can optionally
(``delay_compensation_s = L > 0``; default 0, as in the paper) replace the measured state by a
prediction of the state at ``t + L``, a second-order Taylor step of the nominal model
(eqs (1)/(5)/(31) without the unknown terms):

    qdd_hat  = b0 * u_prev - a1 * qd - a0 * q          (nominal model, previous command)
    q(t+L)  ~= q + qd * L + 1/2 * qdd_hat * L^2
    qd(t+L) ~= qd + qdd_hat * L

``u_prev`` is the previous (saturated) command: it is the one the drive still holds during
``[t, t+L]``. The neglected terms are friction/disturbance/model error times ``L^2/2`` in
position, ``L`` in velocity, and the third derivative times ``L^3/6``.

The reference is advanced by the same step, with its own known derivatives
(``q_d + qd_d L + 1/2 qdd_d L^2``, ``qd_d + qdd_d L``), so that the error compares the predicted
state with the reference *at the same instant*; advancing only the state would leave a tracking
offset of about ``qd * L``. The reference acceleration (feedforward) is used as given.

With ``L = 0`` the controllers skip this step entirely (one branch), so they are exactly the
plain controllers, bit for bit.
"""

from __future__ import annotations


def predict_state(
    q_mm: float, qd_mm_s: float, u_prev_v: float, b0: float, a1: float, a0: float, lead_s: float
) -> tuple[float, float]:
    """Position (mm) and velocity (mm/s) ``lead_s`` ahead on the nominal model.

    ``qdd = b0 u_prev - a1 qd - a0 q``; ``(q + qd L + qdd L^2 / 2, qd + qdd L)``.
    """
    qdd = b0 * u_prev_v - a1 * qd_mm_s - a0 * q_mm
    return q_mm + (qd_mm_s + 0.5 * qdd * lead_s) * lead_s, qd_mm_s + qdd * lead_s


def advance_reference(
    pos_mm: float, vel_mm_s: float, acc_mm_s2: float, lead_s: float
) -> tuple[float, float]:
    """Reference position (mm) and velocity (mm/s) ``lead_s`` ahead, second order."""
    return pos_mm + (vel_mm_s + 0.5 * acc_mm_s2 * lead_s) * lead_s, vel_mm_s + acc_mm_s2 * lead_s


Model2 = tuple[tuple[float, float, float], tuple[float, float, float]]


def at_actuation(qx: float, vx: float, qy: float, vy: float, rx: float, rvx: float, rax: float,
                 ry: float, rvy: float, ray: float, u_prev_v: tuple[float, float], model: Model2,
                 lead_s: float) -> tuple[float, float, float, float, float, float, float, float]:
    """Both axes ``lead_s`` ahead: the state (:func:`predict_state`, each axis on its model
    ``(b0, a1, a0)`` and previous command) and the reference (:func:`advance_reference`), as
    ``(qx, vx, qy, vy, rx, rvx, ry, rvy)``."""
    (bx, a1x, a0x), (by, a1y, a0y) = model
    qx, vx = predict_state(qx, vx, u_prev_v[0], bx, a1x, a0x, lead_s)
    qy, vy = predict_state(qy, vy, u_prev_v[1], by, a1y, a0y, lead_s)
    rx, rvx = advance_reference(rx, rvx, rax, lead_s)
    ry, rvy = advance_reference(ry, rvy, ray, lead_s)
    return qx, vx, qy, vy, rx, rvx, ry, rvy
