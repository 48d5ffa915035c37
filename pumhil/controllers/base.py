"""The interface every controller follows.

A controller is a small object with pure arithmetic inside: no I/O, no clocks, no allocation
beyond a few floats per update. The loop (or the offline ``compare``) owns time and the plant.

Conventions
-----------
* Axis order is ``(x, y)``.
* Positions in mm, velocities in mm/s, accelerations in mm/s^2, commands in volts, periods in s.
* ``update`` gets the *measured* positions (encoder counts already turned into mm), the
  velocity estimate from :class:`pumhil.controllers.velocity.VelocityEstimator` (shared with
  the safety supervisor so it is computed once per cycle), the reference, and the true period
  since the previous sample. It returns the commands, saturated to ``±u_max_v``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterable, Sized
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class AxisModel:
    """Nominal second-order model of one axis, eqs (1)/(5): qdd + a1*qd + a0*q = b0*u."""

    b0: float  # mm/(s^2 V)
    a1: float  # 1/s
    a0: float  # 1/s^2


@dataclass(slots=True)
class Reference:
    """Desired motion at one instant, per axis ``(x, y)``."""

    pos_mm: tuple[float, float]
    vel_mm_s: tuple[float, float]
    acc_mm_s2: tuple[float, float]


def saturate(u_v: float, u_max_v: float) -> float:
    """Clamp a command to ``±u_max_v``."""
    if u_v > u_max_v:
        return u_max_v
    if u_v < -u_max_v:
        return -u_max_v
    return u_v


def sign(v: float) -> float:
    """The signum function of the paper (sign(0) = 0)."""
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


class Controller(ABC):
    """Common interface: ``reset`` once, then one ``update`` per control period."""

    name: str = ""

    @abstractmethod
    def reset(self, q_mm: tuple[float, float]) -> None:
        """Forget all internal state (integrators, observers, estimates) at position ``q_mm``."""

    @abstractmethod
    def update(
        self,
        q_mm: tuple[float, float],
        qd_mm_s: tuple[float, float],
        ref: Reference,
        dt_s: float,
    ) -> tuple[float, float]:
        """One control period. Returns the saturated commands ``(u_x_v, u_y_v)``."""

    def telemetry(self) -> dict[str, float]:
        """Internal signals for logging, flat and named with units (sigma, estimates)."""
        return {}

    def telemetry_names(self) -> tuple[str, ...]:
        """The keys :meth:`telemetry` returns, fixed for the controller's lifetime."""
        return tuple(self.telemetry().keys())


# ---------------------------------------------------------------------------------------------
# Shared constants and parameter validation (added for the three controllers; pure helpers).
# ---------------------------------------------------------------------------------------------

#: Identified nominal models of section 4.2, in host axis order ``(x, y)``:
#: eq (29) G_x = 4940/(s^2 + 202 s + 248.4), eq (28) G_y = 2299/(s^2 + 182.7 s + 460.8).
PAPER_MODELS: tuple[AxisModel, AxisModel] = (
    AxisModel(b0=4940.0, a1=202.0, a0=248.4),
    AxisModel(b0=2299.0, a1=182.7, a0=460.8),
)

#: Feedback bandwidths of section 4.3 in rad/s, ``(x, y)``: w_cx = 2*pi*100, w_cy = 2*pi*80.
PAPER_WC_RAD_S: tuple[float, float] = (2.0 * math.pi * 100.0, 2.0 * math.pi * 80.0)


def check_finite(name: str, value: object) -> float:
    """``float(value)`` if it is a finite real number, else ``ValueError`` naming ``name``."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    try:
        # float() itself decides what converts (numbers, numeric strings, numpy scalars);
        # whatever it rejects becomes the ValueError below.
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return v


def check_vector(
    name: str,
    value: object,
    n: int,
    *,
    positive: bool = False,
    nonnegative: bool = False,
) -> tuple[float, ...]:
    """A length-``n`` tuple of finite floats (lists from YAML are accepted), else ``ValueError``.

    ``positive`` requires every element ``> 0``; ``nonnegative`` requires ``>= 0``. The message
    names the parameter, the element index and the offending value.
    """
    if isinstance(value, (str, bytes)) or not isinstance(value, Sized) or not isinstance(value, Iterable):
        raise ValueError(f"{name} must be a sequence of {n} numbers, got {value!r}")
    if len(value) != n:
        raise ValueError(f"{name} must have {n} elements, got {len(value)}: {value!r}")
    out = tuple(check_finite(f"{name}[{i}]", v) for i, v in enumerate(value))
    for i, v in enumerate(out):
        if positive and not v > 0.0:
            raise ValueError(f"{name}[{i}] must be > 0, got {v!r}")
        if nonnegative and not v >= 0.0:
            raise ValueError(f"{name}[{i}] must be >= 0, got {v!r}")
    return out


def check_models(name: str, models: object) -> tuple[AxisModel, AxisModel]:
    """Two :class:`AxisModel` ``(x, y)`` with finite coefficients and ``b0 > 0``."""
    if (isinstance(models, AxisModel) or not isinstance(models, Sized)
            or not isinstance(models, Iterable) or len(models) != 2):
        raise ValueError(f"{name} must be a pair (x, y) of AxisModel, got {models!r}")
    out = []
    for axis, m in zip(("x", "y"), models):
        if not isinstance(m, AxisModel):
            raise ValueError(f"{name}[{axis}] must be an AxisModel, got {m!r}")
        b0 = check_finite(f"{name}[{axis}].b0", m.b0)
        check_finite(f"{name}[{axis}].a1", m.a1)
        check_finite(f"{name}[{axis}].a0", m.a0)
        if not b0 > 0.0:
            raise ValueError(f"{name}[{axis}].b0 must be > 0 (mm/(s^2 V)), got {m.b0!r}")
        out.append(m)
    return (out[0], out[1])


def check_period(name: str, value: object) -> float:
    """A finite period ``> 0`` in seconds."""
    v = check_finite(name, value)
    if not v > 0.0:
        raise ValueError(f"{name} must be > 0 s, got {value!r}")
    return v


def check_delay(name: str, value: object) -> float:
    """A finite, non-negative delay in seconds (0 disables delay compensation)."""
    v = check_finite(name, value)
    if not v >= 0.0:
        raise ValueError(f"{name} must be >= 0 s, got {value!r}")
    return v
