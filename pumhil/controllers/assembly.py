"""Build the controllers and the velocity estimator from the validated stage config.

The controllers come from the one registry, :mod:`pumhil.controllers.registry` (built-ins and
plugins, one factory); ``build_controller`` is a thin alias of its ``build`` kept for the
loop, ``compare`` and the report, which call it by this name.
"""

from __future__ import annotations

from pumhil.config import StageConfig
from pumhil.controllers import registry
from pumhil.controllers.base import Controller
from pumhil.controllers.registry import axis_models  # noqa: F401 - re-exported
from pumhil.controllers.velocity import VelocityEstimator


def build_controller(name: str, stage: StageConfig, *, delay_compensation_s: float | None = None,
                     **options: object) -> Controller:
    """A fresh controller ``name`` (any registered one) for ``stage``: ``registry.build``."""
    return registry.build(name, stage, delay_compensation_s=delay_compensation_s, **options)


def build_velocity_estimator(stage: StageConfig) -> VelocityEstimator:
    return VelocityEstimator(cutoff_hz=stage.controllers.velocity_lowpass_hz)


def __getattr__(name: str) -> tuple[str, ...]:
    # CONTROLLER_CHOICES, for callers not yet on registry.names(): computed when asked, so it
    # includes the plugins installed now
    if name == "CONTROLLER_CHOICES":
        return registry.names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
