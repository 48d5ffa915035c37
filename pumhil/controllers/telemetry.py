"""What a controller's telemetry means to a reader: labels with the paper's symbols and units,
and which values are adaptive estimates with their initial values. Used by the live dashboard
and the reports alike (neither imports the other)."""

from __future__ import annotations

from typing import Any

__all__ = ["estimate_label", "is_estimate", "initial_estimates"]

_UNITS = {"per_s": "1/s", "per_s2": "1/s²", "mm_s2": "mm/s²", "mm_s": "mm/s", "mm": "mm", "v": "V"}
_PARAM = {"a1": "a₁", "a0": "a₀", "f1": "f₁", "f2": "f₂", "c1": "c₁", "f2c2": "f₂+c₂"}


def estimate_label(name: str) -> str:
    """``theta_x_a1_per_s`` -> ``X a₁ (1/s)``; ``a_hat_y_mm_s2`` -> ``Y ESO lumped disturbance``."""
    if name.startswith("a_hat_"):
        rest = name[len("a_hat_"):]
        axis, _, unit = rest.partition("_")
        return f"{axis.upper()} ESO lumped disturbance (x̂₃) ({_UNITS.get(unit, unit)})"
    if name.startswith("theta_"):
        rest = name[len("theta_"):]
        axis, _, rest = rest.partition("_")
        param, _, unit = rest.partition("_")
        return f"{axis.upper()} {_PARAM.get(param, param)} ({_UNITS.get(unit, unit)})"
    return name


def is_estimate(name: str) -> bool:
    """ASMC's adapted parameters (eqs (18), (20)); SMC-ESO's observer state and PID's integral
    are no adaptive estimates."""
    return name.startswith("theta_")


def initial_estimates(controller: str, stage: Any) -> dict[str, float]:
    """The estimates' initial values: the controller built from ``stage``, reset."""
    from pumhil.controllers.assembly import build_controller

    try:
        ctrl = build_controller(controller, stage)
        ctrl.reset((0.0, 0.0))
        return {k: float(v) for k, v in ctrl.telemetry().items() if is_estimate(k)}
    except Exception:  # noqa: BLE001 - initial values are a nicety, never a failure
        return {}
