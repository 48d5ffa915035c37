"""The controllers: the paper's three, and any plugin, by name (:mod:`.registry`).

``registry.build(name, stage)`` builds one from the validated stage config,
``registry.build(name)`` with the paper's settings (section 4.3); keyword options of a
built-in are fields of its parameter dataclass (validated again), ``params=`` replaces them::

    registry.build("smc_eso", delay_compensation_s=0.5e-3)

``CONTROLLERS`` maps each built-in name to its class, ``PARAMS`` to its parameter dataclass
(both from the registry); :func:`make_controller` is the registry's factory without a stage.
"""

from __future__ import annotations

from . import registry
from .asmc import AsmcController, AsmcParams
from .base import PAPER_MODELS, AxisModel, Controller, Reference, saturate, sign
from .pid import PidController, PidParams
from .registry import build
from .smc_eso import SmcEsoController, SmcEsoParams
from .velocity import VelocityEstimator

CONTROLLERS: dict[str, type[Controller]] = registry.classes()
PARAMS: dict[str, type] = registry.param_types()


def make_controller(name: str, params: object | None = None, /, **overrides: object) -> Controller:
    """``registry.build(name, None, params=params, **overrides)``: a controller by registry
    name; ``params=None`` means the paper's settings.

    Raises ``ValueError`` for an unknown name (with the closest known name, if any),
    ``TypeError`` if ``params`` is not the parameter class of that controller.
    """
    return registry.build(name, None, params=params, **overrides)


__all__ = [
    "CONTROLLERS",
    "PARAMS",
    "PAPER_MODELS",
    "AsmcController",
    "AsmcParams",
    "AxisModel",
    "Controller",
    "PidController",
    "PidParams",
    "Reference",
    "SmcEsoController",
    "SmcEsoParams",
    "VelocityEstimator",
    "build",
    "make_controller",
    "registry",
    "saturate",
    "sign",
]
