"""One registry of controllers, by name: the built-ins, and any installed plugin.

Every controller name in pumhil comes from here: ``pumhil run --controller``, ``pumhil compare
--controller``, an acceptance script's ``controller:``, ``pumhil check --controller``, the
labels of tables and figures. One factory builds them all::

    from pumhil.controllers import registry

    registry.names()                          # ('pid', 'smc_eso', 'asmc', 'asmc_no_coupling', <plugins>)
    ctrl = registry.build("asmc", stage)      # from the validated stage config
    ctrl = registry.build("asmc")             # the paper's settings (section 4.3)
    ctrl = registry.build("smc_eso", stage, delay_compensation_s=0.5e-3)

**Built-ins** (``pid``, ``smc_eso``, ``asmc`` and the variant ``asmc_no_coupling``) are
registered in code, below, not by entry points: they must work in a source checkout that was
never installed and in an editable install made before the registry existed (entry points are
read from install metadata, which ``pip install -e`` writes once), and no installed
distribution can shadow them. Their options are fields of their parameter dataclass (validated
again); ``params=`` replaces the parameters outright.

**Plugins** are found as python-can finds its interfaces (entry point group ``can.interface``):
by the entry point group :data:`GROUP`, ``pumhil.controllers``, of any installed distribution::

    [project.entry-points."pumhil.controllers"]
    pd_example = "pumhil_pd_plugin:PdController"

The entry point names a class or a factory; either is called as ``obj(stage, **options)`` and
returns a :class:`pumhil.controllers.base.Controller` (or an object with the same methods).
``stage`` is the run's validated :class:`pumhil.config.StageConfig` (``None`` outside a run:
then the plugin picks its own defaults). Discovery reads metadata only; a plugin is imported
the first time its name is built or checked, and a plugin that fails to import, or whose
controller does not satisfy the interface, is a :class:`ControllerPluginError` naming the
distribution, the entry point and what is wrong - an input error (exit 2) before anything
moves, never a crash of the loop. A broken plugin never hides the other controllers.

An option given as ``None`` means "as configured" and is not passed on (``compare`` and the
acceptance runner pass ``delay_compensation_s=None``).
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.metadata as _md
import inspect
import math
import re
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar, cast

from .asmc import AsmcController, AsmcParams
from .base import AxisModel, Controller, Reference
from .pid import PidController, PidParams
from .smc_eso import SmcEsoController, SmcEsoParams

if TYPE_CHECKING:  # pragma: no cover - the stage config is only passed through
    from _typeshed import DataclassInstance

    from pumhil.config import StageConfig
    from pumhil.config.stage import ControllersConfig

_P = TypeVar("_P", bound="DataclassInstance")
_Pair = tuple[float, float]

__all__ = [
    "DEFAULT",
    "GROUP",
    "INTERFACE",
    "ControllerError",
    "ControllerInfo",
    "ControllerPluginError",
    "UnknownControllerError",
    "axis_models",
    "build",
    "builtin_names",
    "check",
    "classes",
    "colour",
    "info",
    "label",
    "names",
    "param_types",
    "plugin_names",
    "problems",
    "refresh",
]

#: The entry point group of controller plugins.
GROUP = "pumhil.controllers"
#: The controller of a run that names none.
DEFAULT = "asmc"
#: The methods of the interface (pumhil/controllers/base.py), checked on every plugin.
INTERFACE = ("reset", "update", "telemetry_names", "telemetry")

#: A controller name: it becomes part of a run folder's name, so no separators or spaces.
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
#: A telemetry name: it becomes a records.csv column ``tel_<name>``.
_TEL_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class ControllerError(ValueError):
    """A controller that cannot be had; a bad input (exit 2), raised before anything moves."""


class UnknownControllerError(ControllerError):
    """No controller of that name: the message has the closest name and every known one."""


class ControllerPluginError(ControllerError):
    """A plugin that fails to import, to build, or does not satisfy the interface."""


@dataclass(frozen=True)
class ControllerInfo:
    """What the registry knows of a controller without building it."""

    name: str
    label: str                 # in tables, figures and the dashboard
    origin: str                # "built-in" or "plugin <dist> <version> (<module:attr>)"
    builtin: bool
    family: str | None = None  # linear part for the latency check (pumhil.offline.budget): pid, smc
    colour: str | None = None  # in figures (None: matplotlib's cycle)
    summary: str = ""
    variant_of: str | None = None  # a built-in's variant: the same class, other settings


# ---------------------------------------------------------------------------- built-ins


def axis_models(stage: StageConfig) -> tuple[AxisModel, AxisModel]:
    """The nominal models (eqs (28), (29)) of the stage config's axes."""
    ax = stage.axes
    return (AxisModel(ax.x.b0, ax.x.a1, ax.x.a0), AxisModel(ax.y.b0, ax.y.a1, ax.y.a0))


def _projection_bounds(nominal: tuple[float, ...], n_model: int, width: float,
                       friction: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    lo: list[float] = []
    hi: list[float] = []
    for i, v in enumerate(nominal):
        if i < n_model:
            lo.append(v - width * abs(v))
            hi.append(v + width * abs(v))
        else:
            lo.append(-friction)
            hi.append(friction)
    return tuple(lo), tuple(hi)


def _params(name: str, ptype: type[_P], given: object, overrides: dict[str, Any],
            default: Callable[[], _P]) -> _P:
    """The parameters of a built-in: given, or ``default()``, with ``overrides`` applied (the
    dataclass validates them again)."""
    if given is None:
        params = default()
    elif not isinstance(given, ptype):
        raise TypeError(f"controller {name!r} takes {ptype.__name__}, got {type(given).__name__}")
    else:
        params = given
    if overrides:
        fields = {f.name for f in dataclasses.fields(ptype)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise TypeError(f"controller {name!r} has no option {', '.join(map(repr, bad))}; "
                            f"options: {', '.join(sorted(fields))}")
        params = dataclasses.replace(params, **overrides)
    return params


def _shared(stage: StageConfig) -> tuple[ControllersConfig, tuple[AxisModel, AxisModel], _Pair, _Pair,
                                         _Pair, _Pair, float, float]:
    c = stage.controllers
    k1, k2, ks = c.feedback.resolved()
    beta = (c.feedback.beta.x, c.feedback.beta.y)
    return c, axis_models(stage), k1, k2, ks, beta, c.delay_compensation_s, stage.limits.command_v


def _build_pid(stage: StageConfig | None, params: PidParams | None = None, **overrides: Any) -> PidController:
    def from_stage() -> PidParams:
        if stage is None:
            return PidParams.paper_defaults()
        _, models, k1, k2, ks, _, delay, u_max = _shared(stage)
        return PidParams.from_sliding_gains(models, k1, k2, ks, u_max_v=u_max, delay_compensation_s=delay)

    return PidController(_params("pid", PidParams, params, overrides, from_stage))


def _build_smc_eso(stage: StageConfig | None, params: SmcEsoParams | None = None,
                   **overrides: Any) -> SmcEsoController:
    def from_stage() -> SmcEsoParams:
        if stage is None:
            return SmcEsoParams.paper_defaults()
        c, models, k1, k2, ks, beta, delay, u_max = _shared(stage)
        w0 = 2.0 * math.pi * c.smc_eso.observer_bandwidth_hz
        bl = None if c.asmc.boundary_layer is None else (c.asmc.boundary_layer,) * 2
        return SmcEsoParams(models=models, k1=k1, k2=k2, ks=ks, beta=beta, w0_rad_s=(w0, w0),
                            u_max_v=u_max, boundary_layer_mm_s=bl, delay_compensation_s=delay)

    return SmcEsoController(_params("smc_eso", SmcEsoParams, params, overrides, from_stage))


def _asmc_factory(name: str, coupling: bool) -> Callable[..., AsmcController]:
    def build_asmc(stage: StageConfig | None, params: AsmcParams | None = None,
                   **overrides: Any) -> AsmcController:
        def from_stage() -> AsmcParams:
            if stage is None:
                return AsmcParams.paper_defaults(adapt_coupling=coupling)
            c, models, k1, k2, ks, beta, delay, u_max = _shared(stage)
            a = c.asmc
            kwargs: dict[str, Any] = {}
            if a.projection:
                mx, my = models
                kwargs["theta_min_x"], kwargs["theta_max_x"] = _projection_bounds(
                    (mx.a1, mx.a0, 0, 0, 0), 2, a.projection_width, a.projection_friction_mm_s2)
                kwargs["theta_min_y"], kwargs["theta_max_y"] = _projection_bounds(
                    (my.a1, my.a0, 0, 0), 2, a.projection_width, a.projection_friction_mm_s2)
            bl = None if a.boundary_layer is None else (a.boundary_layer,) * 2
            return AsmcParams(models=models, k1=k1, k2=k2, ks=ks, beta=beta, gamma_x=a.gamma_x,
                              gamma_y=a.gamma_y, u_max_v=u_max,
                              adapt_coupling=a.coupling_adaptation and coupling,
                              boundary_layer_mm_s=bl, delay_compensation_s=delay, **kwargs)

        return AsmcController(_params(name, AsmcParams, params, overrides, from_stage))

    build_asmc.__name__ = f"build_{name}"
    return build_asmc


_B = "built-in"
#: name -> (info, factory, class). The paper's three are pumhil.offline.paper.CONTROLLER_NAMES.
_BUILTINS: dict[str, tuple[ControllerInfo, Callable[..., Controller], type[Controller]]] = {
    "pid": (ControllerInfo("pid", "PID", _B, True, "pid", "tab:green",
                           "PID, gains matched to ASMC's linear feedback, eq (30)"),
            _build_pid, PidController),
    "smc_eso": (ControllerInfo("smc_eso", "SMC-ESO", _B, True, "smc", "tab:purple",
                               "PID-type sliding mode with a linear ESO, eqs (31), (32)"),
                _build_smc_eso, SmcEsoController),
    "asmc": (ControllerInfo("asmc", "ASMC", _B, True, "smc", "tab:blue",
                            "adaptive PID-type sliding mode, eqs (14)-(20)"),
             _asmc_factory("asmc", True), AsmcController),
    "asmc_no_coupling": (ControllerInfo("asmc_no_coupling", "ASMC w/o coupling", _B, True, "smc",
                                        "tab:cyan", "ASMC without coupling adaptation (section 5.1 case 1)",
                                        variant_of="asmc"),
                         _asmc_factory("asmc_no_coupling", False), AsmcController),
}
_PARAM_TYPES: dict[type[Controller], type] = {PidController: PidParams, SmcEsoController: SmcEsoParams,
                                              AsmcController: AsmcParams}


def classes() -> dict[str, type[Controller]]:
    """The built-in controller classes by name (variants left out: they share a class)."""
    return {n: cls for n, (i, _, cls) in _BUILTINS.items() if i.variant_of is None}


def param_types() -> dict[str, type]:
    """The parameter dataclass of each built-in class, by name (as :func:`classes`)."""
    return {n: _PARAM_TYPES[cls] for n, cls in classes().items()}


# ---------------------------------------------------------------------------- plugins


@dataclass
class _Plugin:
    info: ControllerInfo
    entry_point: _md.EntryPoint
    loaded: Callable[..., Any] | None = None
    checked: bool = False                   # a built instance passed the interface check
    clash: tuple[str, ...] = ()             # other distributions registering the same name


_lock = threading.RLock()
_plugins: dict[str, _Plugin] | None = None
_problems: list[str] = []


def _dist_of(ep: Any) -> str:
    d = getattr(ep, "dist", None)
    if d is None:
        return "an unknown distribution"
    try:
        return f"{d.metadata['Name']} {d.version}"
    except Exception:  # noqa: BLE001 - metadata is a nicety in a message
        return "an unknown distribution"


def _entry_points() -> list[_md.EntryPoint]:
    """The installed distributions' entry points of :data:`GROUP` (metadata only)."""
    return list(_md.entry_points(group=GROUP))


def _discover() -> dict[str, _Plugin]:
    global _plugins
    with _lock:
        if _plugins is not None:
            return _plugins
        found: dict[str, _Plugin] = {}
        problems: list[str] = []
        try:
            eps = _entry_points()
        except Exception as exc:  # noqa: BLE001 - broken metadata must not hide the built-ins
            eps = []
            problems.append(f"reading the {GROUP!r} entry points failed: {type(exc).__name__}: {exc}")
        for ep in eps:
            where = f"plugin {_dist_of(ep)} ({ep.value})"
            if ep.name in _BUILTINS:
                problems.append(f"{where} registers {ep.name!r}, a built-in controller's name: ignored")
                continue
            if not _NAME.match(ep.name):
                problems.append(f"{where} registers {ep.name!r}: not a usable controller name "
                                f"(letters, digits, '_', '.', '-'): ignored")
                continue
            if ep.name in found:
                if found[ep.name].entry_point.value != ep.value:
                    found[ep.name].clash += (where,)
                continue
            found[ep.name] = _Plugin(ControllerInfo(ep.name, ep.name, where, False), ep)
        for p in problems:
            warnings.warn(f"pumhil controllers: {p}", RuntimeWarning, stacklevel=3)
        _problems[:] = problems
        _plugins = found
        return found


def refresh() -> None:
    """Forget what was discovered and loaded (after installing or removing a plugin in this
    process; the tests use it)."""
    global _plugins
    with _lock:
        _plugins = None
        _problems.clear()


def problems() -> tuple[str, ...]:
    """What discovery ignored (a plugin reusing a built-in's name, an unusable name)."""
    _discover()
    return tuple(_problems)


# ---------------------------------------------------------------------------- listing


def builtin_names() -> tuple[str, ...]:
    """The built-ins, in the paper's order, then the variant."""
    return tuple(_BUILTINS)


def plugin_names() -> tuple[str, ...]:
    """The installed plugins' names, sorted (metadata only: nothing is imported)."""
    return tuple(sorted(_discover()))


def names() -> tuple[str, ...]:
    """Every registered controller: the built-ins, then the plugins."""
    return builtin_names() + plugin_names()


def _unknown(name: object) -> UnknownControllerError:
    known = names()
    close = difflib.get_close_matches(str(name), known, n=1, cutoff=0.6)
    if not close:
        close = difflib.get_close_matches(str(name).lower().replace("-", "_"), known, n=1, cutoff=0.6)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    plugins = plugin_names()
    tail = "" if plugins else f"; plugins register more by the entry point group {GROUP!r}"
    return UnknownControllerError(f"unknown controller {name!r}{hint}; known: {', '.join(known)}{tail}")


def info(name: str) -> ControllerInfo:
    """The registry's entry for ``name``; :class:`UnknownControllerError` if there is none."""
    if isinstance(name, str):
        if name in _BUILTINS:
            return _BUILTINS[name][0]
        p = _discover().get(name)
        if p is not None:
            return p.info
    raise _unknown(name)


def label(name: str) -> str:
    """How tables and figures call ``name`` (the name itself when it is not registered)."""
    try:
        return info(name).label
    except ControllerError:
        return str(name)


def colour(name: str) -> str | None:
    try:
        return info(name).colour
    except ControllerError:
        return None


# ---------------------------------------------------------------------------- the interface


def _missing_methods(obj: Any) -> list[str]:
    return [m for m in INTERFACE if not callable(getattr(obj, m, None))]


def _check_class(where: str, cls: type) -> None:
    missing = _missing_methods(cls)
    abstract = sorted(getattr(cls, "__abstractmethods__", ()) or ())
    if missing or abstract:
        what = []
        if missing:
            what.append(f"has no {', '.join(missing)}")
        if abstract:
            what.append(f"leaves {', '.join(abstract)} abstract")
        raise ControllerPluginError(
            f"{where}: {cls.__module__}.{cls.__qualname__} does not satisfy the controller "
            f"interface: it {' and '.join(what)} (pumhil/controllers/base.py: "
            f"{', '.join(INTERFACE)})")


def _load(name: str, p: _Plugin) -> Callable[..., Any]:
    if p.clash:
        raise ControllerPluginError(
            f"controller {name!r} is registered by more than one plugin: {p.info.origin}; "
            f"{'; '.join(p.clash)}: uninstall one")
    if p.loaded is not None:
        return p.loaded
    where = f"controller {name!r} ({p.info.origin})"
    try:
        obj: object = p.entry_point.load()
    except Exception as exc:  # any failure of someone else's import
        raise ControllerPluginError(f"{where} failed to import: {type(exc).__name__}: {exc}") from exc
    if inspect.isclass(obj):
        _check_class(where, obj)
    elif not callable(obj):
        raise ControllerPluginError(f"{where}: {p.entry_point.value} is a {type(obj).__name__}, "
                                    f"neither a controller class nor a factory")
    p.loaded = obj
    return obj


def check(name: str) -> ControllerInfo:
    """``name`` is registered, and (a plugin) imports and its class has the interface.
    Builds nothing: an acceptance script checks its controllers with it before anything runs."""
    i = info(name)
    if not i.builtin:
        with _lock:
            _load(name, _discover()[name])
    return i


def _finite(v: Any) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def _check_instance(where: str, ctrl: Any) -> None:
    """The interface, as the loop relies on it (pumhil/rt/loop.py, pumhil/rt/records.py)."""
    missing = _missing_methods(ctrl)
    if missing:
        raise ControllerPluginError(f"{where}: the controller it built ({type(ctrl).__name__}) has no "
                                    f"{', '.join(missing)} (the interface: {', '.join(INTERFACE)})")
    try:
        tel = tuple(ctrl.telemetry_names())
    except Exception as exc:
        raise ControllerPluginError(f"{where}: telemetry_names() failed: {type(exc).__name__}: {exc}") from exc
    bad = [n for n in tel if not isinstance(n, str) or not _TEL_NAME.match(n)]
    if bad:
        raise ControllerPluginError(f"{where}: telemetry_names() has {bad!r}: each name becomes a "
                                    f"records.csv column tel_<name> (letters, digits, '_')")
    if len(set(tel)) != len(tel):
        raise ControllerPluginError(f"{where}: telemetry_names() repeats a name: {tel!r}")
    step = "reset((0.0, 0.0))"
    try:
        ctrl.reset((0.0, 0.0))
        step = "update() at rest"
        u = ctrl.update((0.0, 0.0), (0.0, 0.0), Reference((0.0, 0.0), (0.0, 0.0), (0.0, 0.0)), 1e-3)
        step = "telemetry()"
        values = ctrl.telemetry()
        ctrl.reset((0.0, 0.0))
    except Exception as exc:
        raise ControllerPluginError(f"{where}: {step} failed: {type(exc).__name__}: {exc}") from exc
    try:
        ok = len(u) == 2 and all(_finite(v) for v in u)
    except TypeError:
        ok = False
    if not ok:
        raise ControllerPluginError(f"{where}: update() must return two finite commands (u_x_v, "
                                    f"u_y_v) in volts, got {u!r}")
    if not isinstance(values, dict) or tuple(values) != tel:
        got = tuple(values) if isinstance(values, dict) else type(values).__name__
        raise ControllerPluginError(f"{where}: telemetry() must return a dict with the keys of "
                                    f"telemetry_names() in the same order (the loop records the "
                                    f"values in that order): names {tel!r}, telemetry {got!r}")
    nonnum = [k for k, v in values.items() if not isinstance(v, (int, float)) and not _finite(v)]
    if nonnum:
        raise ControllerPluginError(f"{where}: telemetry() values must be numbers: {nonnum!r}")


# ---------------------------------------------------------------------------- the factory


def build(name: str, stage: StageConfig | None = None, /, **options: Any) -> Controller:
    """A fresh controller ``name`` for ``stage`` (None: the paper's settings for a built-in,
    the plugin's own defaults for a plugin). Options given as None are dropped ("as
    configured"). Raises :class:`UnknownControllerError`, :class:`ControllerPluginError` (both
    ``ValueError``), or a built-in's own ``ValueError``/``TypeError`` for a bad option."""
    opts = {k: v for k, v in options.items() if v is not None}
    i = info(name)
    if i.builtin:
        return _BUILTINS[name][1](stage, **opts)
    with _lock:
        p = _discover()[name]
        factory = _load(name, p)
        checked = p.checked
    where = f"controller {name!r} ({p.info.origin})"
    ctrl = _call(where, factory, stage, opts)
    if not checked:
        # on an instance of its own: the caller's is untouched by the check
        _check_instance(where, _call(where, factory, stage, opts))
        with _lock:
            p.checked = True
    elif _missing_methods(ctrl):
        _check_instance(where, ctrl)
    if not getattr(ctrl, "name", ""):
        try:
            ctrl.name = name
        except AttributeError:
            pass
    # a plugin's object: it need not subclass Controller, it has the interface (checked above)
    return cast(Controller, ctrl)


def _call(where: str, factory: Callable[..., Any], stage: Any, opts: dict[str, Any]) -> Any:
    try:
        return factory(stage, **opts)
    except ControllerError:
        raise
    except Exception as exc:  # someone else's code: say whose
        raise ControllerPluginError(f"{where}: building it failed: {type(exc).__name__}: {exc}") from exc
