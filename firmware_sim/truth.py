"""The simulated stage's "truth": a typed, validated tree of frozen dataclasses.

``firmware_sim`` is the far side of the CAN bus, so it reads and checks its own YAML here and
never imports ``pumhil``. :func:`load_truth` is the only way in:

* every key of every dataclass must be present (no silent defaults: the YAML *is* the truth);
* unknown keys are errors, with a did-you-mean (difflib);
* numbers must be finite, ``bool`` is not a number, integers must be integers;
* ranges (field metadata) and cross-field rules (``_check`` methods) are enforced.

All problems are collected and raised together as one :class:`TruthConfigError` whose every
line names the file, the dotted key and the offending value, e.g.
``truth.yaml: plant.x.coulomb_pos_mm_s2: expected a finite number, got 'abc'``.

The paper's symbols (Ming et al. 2021, eqs (1)-(11), (28), (29)) map onto the keys as
``b0 -> b0_mm_s2_per_v``, ``a1 -> a1_per_s``, ``a0 -> a0_per_s2``,
``f1 -> coulomb_*_mm_s2`` (as a magnitude opposing the motion), ``f2 -> offset_mm_s2``,
``c1, c2 -> coupling_y_to_x.c1_mm_s2, c2_mm_s2``.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .inputs import InputError, load_yaml_file

__all__ = [
    "AxisTruth",
    "CouplingTruth",
    "EncoderTruth",
    "InputDisturbance",
    "PlantTruth",
    "SineDisturbance",
    "TruthConfig",
    "TruthConfigError",
    "DEFAULT_TRUTH_PATH",
    "load_truth",
]

DEFAULT_TRUTH_PATH = Path(__file__).with_name("truth.yaml")


class TruthConfigError(ValueError):
    """A truth file (or override) is invalid. ``errors`` lists every problem, one per line."""

    def __init__(self, errors: list[str]):
        self.errors = list(errors)
        super().__init__("\n".join(self.errors))

    def __reduce__(self):  # across a process pool: rebuilt from the list, not the joined text
        return type(self), (self.errors,)


# --------------------------------------------------------------------------------------------
# Field helpers: ranges live in the dataclass metadata so the schema is in one place.


def _bounds(*, ge: float | None = None, gt: float | None = None, le: float | None = None,
            lt: float | None = None) -> dict[str, float | None]:
    """A number field's range, as its metadata: ``x: float = field(metadata=_bounds(gt=0.0))``
    (``field()`` itself, so that type checkers see a field without a default)."""
    return {"ge": ge, "gt": gt, "le": le, "lt": lt}


# --------------------------------------------------------------------------------------------
# The schema.


@dataclass(frozen=True, slots=True)
class SineDisturbance:
    """One sine of the input disturbance: ``amplitude_v * sin(2*pi*frequency_hz*t + phase_rad)``."""

    amplitude_v: float
    frequency_hz: float = field(metadata=_bounds(ge=0.0))
    phase_rad: float = field(metadata=_bounds())


@dataclass(frozen=True, slots=True)
class InputDisturbance:
    """d_in(t) in volts, added to the drive input after saturation and dead zone."""

    offset_v: float
    sines: tuple[SineDisturbance, ...]


@dataclass(frozen=True, slots=True)
class AxisTruth:
    """One axis: qdd + a1*qd + a0*q = b0*(u_eff + d_in(t)) + f(qd) [+ coupling on X]."""

    # Identified nominal coefficients (paper eqs (28), (29)).
    b0_mm_s2_per_v: float = field(metadata=_bounds(gt=0.0))
    a1_per_s: float = field(metadata=_bounds(ge=0.0))
    a0_per_s2: float = field(metadata=_bounds(ge=0.0))
    # Model mismatch: truth = identified * factor.
    b0_factor: float = field(metadata=_bounds(gt=0.0))
    a1_factor: float = field(metadata=_bounds(gt=0.0))
    a0_factor: float = field(metadata=_bounds(gt=0.0))

    initial_position_mm: float = field(metadata=_bounds())

    # Friction f(qd), in acceleration units (mm/s^2) as in eq (1).
    friction_enabled: bool
    coulomb_pos_mm_s2: float = field(metadata=_bounds(ge=0.0))
    coulomb_neg_mm_s2: float = field(metadata=_bounds(ge=0.0))
    offset_mm_s2: float = field(metadata=_bounds())
    viscous_mm_s2_per_mm_s: float = field(metadata=_bounds(ge=0.0))
    stribeck_enabled: bool
    static_mm_s2: float = field(metadata=_bounds(ge=0.0))
    stribeck_velocity_mm_s: float = field(metadata=_bounds(gt=0.0))

    # Drive dead zone on the input voltage.
    dead_zone_enabled: bool
    dead_zone_v: float = field(metadata=_bounds(ge=0.0))

    disturbance: InputDisturbance

    # Effective ("true") coefficients.
    @property
    def b0(self) -> float:
        return self.b0_mm_s2_per_v * self.b0_factor

    @property
    def a1(self) -> float:
        return self.a1_per_s * self.a1_factor

    @property
    def a0(self) -> float:
        return self.a0_per_s2 * self.a0_factor

    def _check(self) -> list[tuple[str, str, Any]]:
        out = []
        if self.stribeck_enabled:
            top = max(self.coulomb_pos_mm_s2, self.coulomb_neg_mm_s2)
            if self.static_mm_s2 < top:
                out.append(("static_mm_s2",
                            f"must be >= max(coulomb_pos_mm_s2, coulomb_neg_mm_s2) = {top!r}",
                            self.static_mm_s2))
        return out


@dataclass(frozen=True, slots=True)
class CouplingTruth:
    """Unilateral coupling Y -> X, eq (8) plus an optional inertial/viscous part (mm/s^2 on X):
    ``c1*sign(ydot) + c2 + k_acc*yddot + k_vel_per_s*ydot``."""

    c1_mm_s2: float
    c2_mm_s2: float
    k_acc: float
    k_vel_per_s: float


@dataclass(frozen=True, slots=True)
class PlantTruth:
    substeps_per_ms: int = field(metadata=_bounds(ge=10))
    u_max_v: float = field(metadata=_bounds(gt=0.0))
    hard_stop_mm: float = field(metadata=_bounds(gt=0.0))
    zero_velocity_band_mm_s: float = field(metadata=_bounds(gt=0.0))
    x: AxisTruth
    y: AxisTruth
    coupling_y_to_x: CouplingTruth

    @property
    def h_s(self) -> float:
        """The fixed integration sub-step."""
        return 1e-3 / self.substeps_per_ms

    def _check(self) -> list[tuple[str, str, Any]]:
        out = []
        nyquist_hz = 0.5 / self.h_s
        for name in ("x", "y"):
            ax: AxisTruth = getattr(self, name)
            if abs(ax.initial_position_mm) > self.hard_stop_mm:
                out.append((f"{name}.initial_position_mm",
                            f"must lie within the hard stops ±{self.hard_stop_mm!r} mm",
                            ax.initial_position_mm))
            if ax.dead_zone_v >= self.u_max_v:
                out.append((f"{name}.dead_zone_v", f"must be < u_max_v = {self.u_max_v!r}",
                            ax.dead_zone_v))
            for i, s in enumerate(ax.disturbance.sines):
                if s.frequency_hz >= nyquist_hz:
                    out.append((f"{name}.disturbance.sines[{i}].frequency_hz",
                                f"must be below the sub-step Nyquist rate {nyquist_hz!r} Hz",
                                s.frequency_hz))
        return out


@dataclass(frozen=True, slots=True)
class EncoderTruth:
    """Integrated linear encoder, both axes: noise (std) is added before quantisation."""

    resolution_um: float = field(metadata=_bounds(gt=0.0))
    noise_um: float = field(metadata=_bounds(ge=0.0))


@dataclass(frozen=True, slots=True)
class TruthConfig:
    """The whole truth. ``source`` says where it was loaded from (for logs and messages)."""

    plant: PlantTruth
    encoder: EncoderTruth
    source: str = field(default="<code>", compare=False)

    def as_dict(self) -> dict[str, Any]:
        """The YAML-shaped dict (sines as lists of mappings), e.g. to record with results."""
        d = dataclasses.asdict(self)
        d.pop("source", None)
        return d


# --------------------------------------------------------------------------------------------
# The loader.

_HINTS_CACHE: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    h = _HINTS_CACHE.get(cls)
    if h is None:
        h = typing.get_type_hints(cls)
        _HINTS_CACHE[cls] = h
    return h


def _join(path: str, key: Any) -> str:
    return f"{path}.{key}" if path else str(key)


class _Ctx:
    def __init__(self, source: str, override_paths: set[str]):
        self.source = source
        self.override_paths = override_paths
        self.errors: list[str] = []

    def error(self, dotted: str, msg: str, value: Any = dataclasses.MISSING) -> None:
        from_ovr = any(dotted == p or dotted.startswith(p + ".") or dotted.startswith(p + "[")
                       for p in self.override_paths)
        where = f"{self.source} (overrides)" if from_ovr else self.source
        got = "" if value is dataclasses.MISSING else f", got {value!r}"
        self.errors.append(f"{where}: {dotted}: {msg}{got}")


def _describe(tp: Any) -> str:
    if tp is float:
        return "a finite number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    if typing.get_origin(tp) is tuple:
        return "a list"
    return str(tp)


def _float_like_string(value: Any) -> bool:
    if not isinstance(value, str):
        return False
    try:
        float(value)
    except ValueError:
        return False
    return True


_MISSING = object()


def _convert(tp: Any, value: Any, dotted: str, meta: Any, ctx: _Ctx) -> Any:
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            hint = ""
            if _float_like_string(value) and math.isfinite(float(value)):
                hint = " (a number in quotes is text: remove the quotes)"
            ctx.error(dotted, "expected a finite number" + hint, value)
            return _MISSING
        value = float(value)
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            ctx.error(dotted, "expected an integer", value)
            return _MISSING
    elif tp is bool:
        if not isinstance(value, bool):
            ctx.error(dotted, "expected true or false", value)
            return _MISSING
        return value
    elif isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _build(tp, value, dotted, ctx)
    elif typing.get_origin(tp) is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if value is None:
            value = []
        if not isinstance(value, (list, tuple)):
            ctx.error(dotted, "expected a list", value)
            return _MISSING
        items = [_convert(item_tp, v, f"{dotted}[{i}]", {}, ctx) for i, v in enumerate(value)]
        return tuple(items)
    else:  # pragma: no cover - schema error, not a user error
        raise TypeError(f"unsupported schema type {tp!r} at {dotted}")

    # numeric range checks
    if meta:
        for op, bound, ok in (("ge", meta.get("ge"), lambda v, b: v >= b),
                              ("gt", meta.get("gt"), lambda v, b: v > b),
                              ("le", meta.get("le"), lambda v, b: v <= b),
                              ("lt", meta.get("lt"), lambda v, b: v < b)):
            if bound is not None and not ok(value, bound):
                sym = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}[op]
                ctx.error(dotted, f"must be {sym} {bound!r}", value)
                return _MISSING
    return value


def _build(cls: type, data: Any, dotted: str, ctx: _Ctx) -> Any:
    if not isinstance(data, dict):
        ctx.error(dotted or "<top level>", "expected a mapping", data)
        return _MISSING
    fields = [f for f in dataclasses.fields(cls) if f.init and f.name != "source"]
    names = [f.name for f in fields]
    hints = _hints(cls)
    for key in data:
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1, cutoff=0.6)
            dym = f" (did you mean {close[0]!r}?)" if close else f" (expected one of {names})"
            ctx.error(_join(dotted, key), "unknown key" + dym, data[key])
    kwargs: dict[str, Any] = {}
    bad = False
    for f in fields:
        key_path = _join(dotted, f.name)
        if f.name not in data:
            ctx.error(key_path, f"missing key (expected {_describe(hints[f.name])})")
            bad = True
            continue
        v = _convert(hints[f.name], data[f.name], key_path, f.metadata, ctx)
        if v is _MISSING or (isinstance(v, tuple) and any(i is _MISSING for i in v)):
            bad = True
        kwargs[f.name] = v
    if bad:
        return _MISSING
    obj = cls(**kwargs)
    check = getattr(obj, "_check", None)
    if check is not None:
        problems = check()
        for sub, msg, value in problems:
            ctx.error(_join(dotted, sub), msg, value)
        if problems:
            return _MISSING
    return obj


def _apply_overrides(data: dict, overrides: dict) -> set[str]:
    """Deep-merge ``overrides`` into ``data`` in place; dotted keys ("plant.x.noise") allowed.
    Returns the dotted paths that were overridden (to attribute errors to them)."""
    touched: set[str] = set()

    def merge(dst: dict, src: dict, prefix: str) -> None:
        for key, val in src.items():
            parts = str(key).split(".") if isinstance(key, str) else [key]
            d = dst
            for p in parts[:-1]:
                nxt = d.get(p)
                if not isinstance(nxt, dict):
                    nxt = {}
                    d[p] = nxt
                d = nxt
            last = parts[-1]
            path = _join(prefix, ".".join(str(p) for p in parts))
            if isinstance(val, dict) and isinstance(d.get(last), dict):
                merge(d[last], val, path)
            else:
                d[last] = copy.deepcopy(val)
                touched.add(path)

    merge(data, overrides, "")
    return touched


def load_truth(path: str | Path | None = None, overrides: dict | None = None) -> TruthConfig:
    """Load and validate a truth file (default: ``firmware_sim/truth.yaml``).

    ``overrides`` is deep-merged over the file before validation; nested dicts and dotted keys
    both work: ``{"plant": {"x": {"dead_zone_enabled": False}}}`` or
    ``{"plant.x.dead_zone_enabled": False, "encoder.noise_um": 0.0}``.
    Raises :class:`TruthConfigError` (a ``ValueError``) listing every problem.
    """
    if path is None:
        p = DEFAULT_TRUTH_PATH
        source = "truth.yaml"
    else:
        p = Path(path)
        source = str(path)
    try:
        data = load_yaml_file(p)
    except InputError as exc:
        raise TruthConfigError([exc.where(source)]) from None
    if data is None:
        data = {}
    touched: set[str] = set()
    if overrides:
        if not isinstance(data, dict):
            raise TruthConfigError([f"{source}: <top level>: expected a mapping, got {data!r}"])
        touched = _apply_overrides(data, overrides)
    ctx = _Ctx(source, touched)
    cfg = _build(TruthConfig, data, "", ctx)
    if ctx.errors:
        raise TruthConfigError(ctx.errors)
    return dataclasses.replace(cfg, source=str(p.resolve()) if path is None else source)
