"""``pumhil accept SCRIPT.yaml``: scripted acceptance tests of a stage (or of the simulator).

A script is an ordered list of steps; each step makes one or more **checks**, each a measured
value against its threshold, and passes when all its checks pass. Everything in the script is
validated before anything moves: an unknown step (with a did-you-mean), a bad threshold, an
unknown metric, a missing experiment file, a stage override that does not validate... each is
reported with the script's file and line, and the exit code is 2.

Exit codes: 0 every step passed (skipped steps do not count against it), 1 a step failed,
2 a bad script (nothing moved), 4 a bus failure (the bus could not be used; the remaining steps
are not run), 130 stopped by the operator.

Script::

    description: one line for the report
    stage: configs/stage.yaml        # optional; --stage overrides it
    set: [loop.ramp_down_s=0.05]     # optional stage overrides for every step
    sim: {lockstep: true}            # with --sim only: the simulator's lockstep clock
    steps:
      - nodes: {}                    # every step is a one-key mapping: kind -> settings
      - move: {to_mm: [0.2, 0.0], thresholds: {settling_time_s: 0.3}}
      - experiment: {file: circle-10hz, controller: asmc, thresholds: {x.rms_um: 10}}
      - compare: {experiment: circle-10hz, metric: x.rms_um, better: asmc, than: [pid, smc_eso]}

A threshold is ``{max: V}``, ``{min: V}``, both, or a bare number (a maximum). Step kinds and
their settings: :data:`STEP_KEYS`; their metrics: :data:`EXPERIMENT_METRICS` and the
``*_METRICS`` tables below. Every step takes ``name:`` (shown in the report and selected with
``--steps``) and ``set:`` (stage overrides for that step only).

How the runs are made: in-process, through :func:`pumhil.ops.run.prepare` and
:func:`pumhil.ops.run.execute` - the same code as ``pumhil run``, so each run still has its loop in
a process of its own (and, with ``--sim``, a simulator of its own) and leaves a complete run
folder under ``--out``. In-process rather than ``pumhil run`` as a subprocess because the
script is validated into the very plans that are executed (validation and execution cannot
disagree), each run saves an interpreter start and the imports (about 1 s, a third of a short
lockstep run), and a step's fault injection and lowered limits are passed as values instead
of command lines. A run's crash cannot take the runner with it: the loop is a process of its
own, and ``execute`` turns whatever ended it into an exit code and a metrics.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from pumhil.config.inputs import InputError, StrictLoader, load_yaml, read_text
from pumhil.config.schema import ConfigError

__all__ = ["ScriptError", "Script", "Step", "Check", "load_script", "run_script", "main",
           "EXPERIMENT_METRICS", "STEP_KEYS", "write_junit"]

EXIT_OK, EXIT_FAILED, EXIT_BAD_SCRIPT, EXIT_BUS, EXIT_OPERATOR = 0, 1, 2, 4, 130
RUN_SAFETY_STOP, RUN_BUS_FAILURE, RUN_OPERATOR = 3, 4, 130

# ---------------------------------------------------------------------------- metrics

#: experiment metrics: name -> (path in metrics.json, unit, what)
EXPERIMENT_METRICS: dict[str, tuple[tuple[str, ...], str, str]] = {
    "x.rms_um": (("x", "rms_um"), "µm", "X RMS error, eq (33)"),
    "x.max_um": (("x", "max_um"), "µm", "X maximum error, eq (33)"),
    "y.rms_um": (("y", "rms_um"), "µm", "Y RMS error, eq (33)"),
    "y.max_um": (("y", "max_um"), "µm", "Y maximum error, eq (33)"),
    "ae_um": (("ae_um",), "µm", "average composite error, eq (33)"),
    "timing.lateness_p50_us": (("timing", "lateness_us", "p50"), "µs", "SYNC lateness, median"),
    "timing.lateness_p99_us": (("timing", "lateness_us", "p99"), "µs", "SYNC lateness, 99th percentile"),
    "timing.lateness_p99_9_us": (("timing", "lateness_us", "p99_9"), "µs", "SYNC lateness, 99.9th percentile"),
    "timing.lateness_max_us": (("timing", "lateness_us", "max"), "µs", "SYNC lateness, maximum"),
    "timing.host_p50_us": (("timing", "host_us", "p50"), "µs", "host time, median"),
    "timing.host_p99_us": (("timing", "host_us", "p99"), "µs", "host time, 99th percentile"),
    "timing.host_max_us": (("timing", "host_us", "max"), "µs", "host time, maximum"),
    "timing.overruns": (("timing", "overruns"), "", "late cycles"),
    "timing.overrun_share": (("timing", "overrun_share"), "", "share of late cycles"),
    "timing.missing_sample_cycles": (("timing", "missing_sample_cycles"), "", "cycles with a missing sample"),
    "bus.errors": (("bus", "errors"), "", "malformed frames + send errors"),
    "bus.late_tpdos": (("bus", "late_tpdos"), "", "TPDOs after their cycle's window"),
    "bus.frames_dropped": (("bus", "frames_dropped"), "", "frames lost to transient send errors"),
    "bus.load_measured": (("bus", "load_measured"), "", "bus load from the frames exchanged"),
    "records.dropped": (("records", "dropped"), "", "records the CSV writer lost"),
}
MOVE_METRICS = {"settling_time_s": ("s", "time after the move until |error| stays inside the band"),
                "noise_um": ("µm", "position noise (RMS about the mean) in the settled dwell, larger axis"),
                "final_error_um": ("µm", "mean |error| in the settled dwell, larger axis"),
                **{k: (v[1], v[2]) for k, v in EXPERIMENT_METRICS.items()}}
NODES_METRICS = {"noise_um": ("µm", "encoder noise at standstill (RMS about the mean), larger axis"),
                 "heartbeat_period_ms": ("ms", "heartbeat period, the two nodes' extremes")}
SOFT_LIMIT_METRICS = {"overshoot_um": ("µm", "how far past the soft limit the axis got"),
                      "max_abs_position_mm": ("mm", "largest |position| of the run")}
FAULT_METRICS = {"detection_ms": ("ms", "from the injected fault to the host's stop"),
                 "detection_cycles": ("", "cycles from the fault to the stop")}
STOP_METRICS = {"stop_latency_ms": ("ms", "from the operator's signal to the first disable frame"),
                "disabled_after_ms": ("ms", "from the signal until both drives reported disabled")}

_COMMON = ("name", "set")
_RUN = ("controller", "duration_s", "thresholds")
STEP_KEYS: dict[str, tuple[str, ...]] = {
    "nodes": (*_COMMON, "listen_s", "samples", "nmt", "state", "thresholds"),
    "move": (*_COMMON, "from_mm", "to_mm", "speed_mm_s", "dwell_s", "band_um", "controller",
             "thresholds"),
    "experiment": (*_COMMON, "file", *_RUN),
    "soft_limit": (*_COMMON, "axis", "soft_limit_mm", "beyond_mm", "speed_mm_s", "from_mm",
                   "controller", "expect_reason", "thresholds"),
    "drive_fault": (*_COMMON, "axis", "at_s", "code", "controller", "expect_reason",
                    "real_stage", "thresholds"),
    "stop": (*_COMMON, "after_s", "file", "controller", "thresholds"),
    "compare": (*_COMMON, "experiment", "metric", "better", "than", "margin", "duration_s"),
}
STEP_METRICS = {"nodes": NODES_METRICS, "move": MOVE_METRICS,
                "experiment": {k: (v[1], v[2]) for k, v in EXPERIMENT_METRICS.items()},
                "soft_limit": SOFT_LIMIT_METRICS, "drive_fault": FAULT_METRICS,
                "stop": STOP_METRICS, "compare": {}}
SCRIPT_KEYS = ("description", "stage", "set", "sim", "steps")
NMT_NAMES = ("pre_operational", "operational", "stopped")
STATE_NAMES = ("switch_on_disabled", "ready_to_switch_on", "switched_on", "operation_enabled",
               "fault", "not_ready_to_switch_on", "quick_stop_active", "fault_reaction_active")
DEFAULT_STATES = ("switch_on_disabled", "ready_to_switch_on", "switched_on", "fault")
FAULT_REASONS = ("emcy", "drive_fault")
SOFT_REASONS = ("soft_limit", "stopping_distance")


# ---------------------------------------------------------------------------- YAML with lines

class LDict(dict):
    """A mapping that remembers the line of each key (1-based)."""

    line = 0
    lines: dict

    def line_of(self, key: Any) -> int:
        return self.lines.get(key, self.line)


class LList(list):
    line = 0
    lines: list


class _Loader(StrictLoader):
    """pumhil's strict YAML (pumhil/config/inputs.py), keeping the line of every key and item."""


def _construct_mapping(loader: _Loader, node: yaml.MappingNode) -> LDict:
    d = LDict(loader.construct_mapping(node, deep=True))  # duplicates refused, merges done
    d.line = node.start_mark.line + 1
    d.lines = {loader.construct_object(k): k.start_mark.line + 1 for k, _ in node.value}
    return d


def _construct_sequence(loader: _Loader, node: yaml.SequenceNode) -> LList:
    out = LList(loader.construct_object(n, deep=True) for n in node.value)
    out.line = node.start_mark.line + 1
    out.lines = [n.start_mark.line + 1 for n in node.value]
    return out


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_SEQUENCE_TAG, _construct_sequence)


# ---------------------------------------------------------------------------- the script model

class ScriptError(Exception):
    """Every problem found in a script (``problems``: ``(line, message)``); exit code 2."""

    def __init__(self, path: str, problems: list[tuple[int, str]]):
        self.path = path
        self.problems = problems
        super().__init__("\n".join(f"{path}:{line}: {msg}" if line else f"{path}: {msg}"
                                   for line, msg in problems))


@dataclass
class Threshold:
    lo: float | None = None
    hi: float | None = None

    def passes(self, v: float | None) -> bool:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return False
        return (self.lo is None or v >= self.lo) and (self.hi is None or v <= self.hi)

    def text(self, unit: str = "") -> str:
        u = f" {unit}" if unit else ""
        if self.lo is not None and self.hi is not None:
            return f"{_num(self.lo)}..{_num(self.hi)}{u}"
        if self.hi is not None:
            return f"<= {_num(self.hi)}{u}"
        return f">= {_num(self.lo)}{u}"


@dataclass
class Check:
    """One measured value against its threshold."""

    name: str
    measured: Any
    threshold: str
    passed: bool
    unit: str = ""
    note: str = ""

    def measured_text(self) -> str:
        v = self.measured
        if isinstance(v, float):
            return f"{_num(v)}{' ' + self.unit if self.unit else ''}"
        if v is None:
            return "n/a"
        return f"{v}{' ' + self.unit if self.unit and not isinstance(v, str) else ''}"

    def message(self) -> str:
        return (f"{self.name}: measured {self.measured_text()}, threshold {self.threshold}"
                + (f" ({self.note})" if self.note else ""))


@dataclass
class Step:
    index: int
    kind: str
    name: str
    line: int
    cfg: dict
    overrides: list[str]
    thresholds: dict[str, Threshold] = field(default_factory=dict)
    prepared: Any = None                 # kind-specific, validated
    # results
    status: str = "not run"              # passed | failed | skipped | error | not run
    checks: list[Check] = field(default_factory=list)
    reason: str = ""
    run_dirs: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def title(self) -> str:
        return f"{self.index:02d} {self.kind}: {self.name}"


@dataclass
class Script:
    path: str
    description: str
    stage_path: str | None
    overrides: list[str]
    lockstep: bool
    steps: list[Step]


def _num(v: float) -> str:
    return f"{v:.4g}"


def _hint(name: str, choices) -> str:
    close = difflib.get_close_matches(str(name), list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


class _V:
    """Collects the problems of one script."""

    def __init__(self, path: str):
        self.path = path
        self.problems: list[tuple[int, str]] = []

    def err(self, line: int, msg: str) -> None:
        self.problems.append((line, msg))

    def number(self, d: LDict, key: str, where: str, *, lo: float | None = None,
               lo_open: bool = False, hi: float | None = None) -> float | None:
        v = d.get(key)
        line = d.line_of(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.err(line, f"{where}.{key}: expected a number, got {v!r}")
            return None
        f = float(v)
        if not math.isfinite(f):
            self.err(line, f"{where}.{key}: expected a finite number, got {v!r}")
            return None
        if lo is not None and (f <= lo if lo_open else f < lo):
            self.err(line, f"{where}.{key}: must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
            return None
        if hi is not None and f > hi:
            self.err(line, f"{where}.{key}: must be <= {hi:g}, got {v!r}")
            return None
        return f

    def point(self, d: LDict, key: str, where: str) -> tuple[float, float] | None:
        v = d.get(key)
        line = d.line_of(key)
        if not isinstance(v, list) or len(v) != 2 or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                for x in v):
            self.err(line, f"{where}.{key}: expected [x_mm, y_mm] (two finite numbers), got {v!r}")
            return None
        return float(v[0]), float(v[1])


def _thresholds(v: _V, d: LDict, where: str, allowed: dict[str, tuple[str, str]]) -> dict[str, Threshold]:
    raw = d.get("thresholds")
    if raw is None:
        return {}
    line = d.line_of("thresholds")
    if not isinstance(raw, dict):
        v.err(line, f"{where}.thresholds: expected a mapping of metric: threshold, got {raw!r}")
        return {}
    out: dict[str, Threshold] = {}
    for metric, t in raw.items():
        ml = raw.line_of(metric) if isinstance(raw, LDict) else line
        if metric not in allowed:
            known = ", ".join(allowed) if allowed else "none"
            v.err(ml, f"{where}.thresholds: unknown metric {metric!r}{_hint(metric, allowed)}; "
                      f"known for this step: {known}")
            continue
        th = Threshold()
        if isinstance(t, (int, float)) and not isinstance(t, bool):
            if not math.isfinite(t):
                v.err(ml, f"{where}.thresholds.{metric}: expected a finite number, got {t!r}")
                continue
            th.hi = float(t)
        elif isinstance(t, dict):
            bad = [k for k in t if k not in ("max", "min")]
            if bad:
                v.err(ml, f"{where}.thresholds.{metric}: unknown bound {bad[0]!r}"
                          f"{_hint(bad[0], ('max', 'min'))} (use max: and/or min:)")
                continue
            if not t:
                v.err(ml, f"{where}.thresholds.{metric}: give max: and/or min:")
                continue
            ok = True
            for bound in ("max", "min"):
                if bound in t:
                    x = t[bound]
                    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                        v.err(ml, f"{where}.thresholds.{metric}.{bound}: expected a finite "
                                  f"number, got {x!r}")
                        ok = False
                    elif bound == "max":
                        th.hi = float(x)
                    else:
                        th.lo = float(x)
            if not ok:
                continue
            if th.lo is not None and th.hi is not None and th.lo > th.hi:
                v.err(ml, f"{where}.thresholds.{metric}: min {th.lo:g} is above max {th.hi:g}")
                continue
        else:
            v.err(ml, f"{where}.thresholds.{metric}: expected a number (a maximum) or "
                      f"{{max: V, min: V}}, got {t!r}")
            continue
        out[metric] = th
    return out


def _overrides(v: _V, d: LDict, where: str) -> list[str]:
    raw = d.get("set")
    if raw is None:
        return []
    line = d.line_of("set")
    if isinstance(raw, dict):  # set: {key: value}
        return [f"{k}={_yaml_scalar(x)}" for k, x in raw.items()]
    if not isinstance(raw, list) or not all(isinstance(x, str) for x in raw):
        v.err(line, f"{where}.set: expected a list of key=value strings or a mapping, got {raw!r}")
        return []
    bad = [x for x in raw if "=" not in x]
    if bad:
        v.err(line, f"{where}.set: expected key=value, got {bad[0]!r}")
        return []
    return list(raw)


def _yaml_scalar(x: Any) -> str:
    return yaml.safe_dump(x, default_flow_style=True).strip().removesuffix("...").strip()


def load_script(path: str | Path, *, sim: bool, stage_path: str | None = None,
                overrides: list[str] | None = None, lockstep: bool | None = None,
                select: list[str] | None = None) -> Script:
    """Read and validate a script: every problem at once, as a :class:`ScriptError`."""
    p = Path(path)
    src = str(p)
    try:
        data = load_yaml(read_text(p), _Loader)
    except InputError as exc:
        raise ScriptError(src, [(exc.line, exc.message)]) from None
    v = _V(src)
    if not isinstance(data, dict):
        raise ScriptError(src, [(0, "expected a mapping with steps: at the top level")])
    for key in data:
        if key not in SCRIPT_KEYS:
            v.err(data.line_of(key), f"unknown key {key!r}{_hint(key, SCRIPT_KEYS)}; known: "
                                     f"{', '.join(SCRIPT_KEYS)}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        v.err(data.line_of("description"), "description: expected a string")
        desc = ""
    spath = data.get("stage")
    if spath is not None and not isinstance(spath, str):
        v.err(data.line_of("stage"), f"stage: expected a file name, got {spath!r}")
        spath = None
    if spath is not None and not Path(spath).is_absolute():
        cand = p.parent / spath
        spath = str(cand if cand.exists() else Path(spath))
    if stage_path:
        spath = stage_path
    glob = _overrides(v, data, "set") + list(overrides or [])
    sim_cfg = data.get("sim") or {}
    ls = False
    if not isinstance(sim_cfg, dict):
        v.err(data.line_of("sim"), f"sim: expected a mapping (lockstep: true|false), got {sim_cfg!r}")
    else:
        for k in sim_cfg:
            if k != "lockstep":
                v.err(sim_cfg.line_of(k), f"sim: unknown key {k!r}{_hint(k, ('lockstep',))}")
        ls = sim_cfg.get("lockstep", False)
        if not isinstance(ls, bool):
            v.err(sim_cfg.line_of("lockstep"), f"sim.lockstep: expected true or false, got {ls!r}")
            ls = False
    if lockstep is not None:
        ls = lockstep
    steps_raw = data.get("steps")
    steps: list[Step] = []
    if not isinstance(steps_raw, list) or not steps_raw:
        v.err(data.line_of("steps") if "steps" in data else data.line,
              "steps: expected a non-empty list of steps")
        steps_raw = []
    for i, item in enumerate(steps_raw, 1):
        line = steps_raw.lines[i - 1] if isinstance(steps_raw, LList) else 0
        where = f"steps[{i}]"
        if not isinstance(item, dict) or len(item) != 1:
            v.err(line, f"{where}: a step is a one-key mapping, kind: {{settings}} (kinds: "
                        f"{', '.join(STEP_KEYS)}), got {item!r}")
            continue
        kind, cfg = next(iter(item.items()))
        if kind not in STEP_KEYS:
            v.err(line, f"{where}: unknown step {kind!r}{_hint(kind, STEP_KEYS)}; known: "
                        f"{', '.join(STEP_KEYS)}")
            continue
        if cfg is None:
            cfg = LDict()
            cfg.line, cfg.lines = line, {}
        if not isinstance(cfg, dict):
            v.err(line, f"{where} ({kind}): expected a mapping of settings, got {cfg!r}")
            continue
        if not isinstance(cfg, LDict):
            c2 = LDict(cfg)
            c2.line, c2.lines = line, {}
            cfg = c2
        where = f"{where} ({kind})"
        for key in cfg:
            if key not in STEP_KEYS[kind]:
                v.err(cfg.line_of(key), f"{where}: unknown key {key!r}"
                                        f"{_hint(key, STEP_KEYS[kind])}; known: "
                                        f"{', '.join(STEP_KEYS[kind])}")
        name = cfg.get("name")
        if name is not None and not isinstance(name, str):
            v.err(cfg.line_of("name"), f"{where}.name: expected a string, got {name!r}")
            name = None
        step = Step(index=i, kind=kind, name=name or "", line=line, cfg=cfg,
                    overrides=glob + _overrides(v, cfg, where))
        step.thresholds = _thresholds(v, cfg, where, STEP_METRICS[kind])
        _PREPARE[kind](v, step, where, sim, spath, ls)
        if not step.name:
            step.name = _default_name(step)
        steps.append(step)
    if v.problems:
        raise ScriptError(src, sorted(v.problems, key=lambda pr: pr[0]))
    if select:
        chosen = [s for s in steps if any(_selected(s, sel) for sel in select)]
        if not chosen:
            raise ScriptError(src, [(0, f"--steps {','.join(select)}: no step matches (names: "
                                        + "; ".join(s.name for s in steps) + ")")])
        for s in steps:
            if s not in chosen:
                s.status, s.reason = "deselected", "not selected by --steps"
    return Script(src, desc, spath, glob, ls, steps)


def _selected(step: Step, sel: str) -> bool:
    sel = sel.strip()
    if sel.isdigit():
        return step.index == int(sel)
    return sel.lower() in step.name.lower() or sel.lower() == step.kind


def _default_name(s: Step) -> str:
    from pumhil.controllers.registry import DEFAULT

    c, pr = s.cfg, s.prepared or {}
    if s.kind == "experiment":
        return f"{pr.get('exp_name', c.get('file'))} {c.get('controller', DEFAULT)}"
    if s.kind == "move":
        return f"move to {c.get('to_mm')} mm"
    if s.kind == "compare":
        than = c.get("than") or []
        return (f"{c.get('experiment')}: {c.get('better', DEFAULT)} better than "
                f"{', '.join(map(str, than))} in {c.get('metric')}")
    if s.kind == "soft_limit":
        return f"soft limit {c.get('axis', 'x')} at {c.get('soft_limit_mm')} mm"
    if s.kind == "drive_fault":
        return f"drive fault on {c.get('axis', 'x')}"
    if s.kind == "stop":
        return f"operator stop after {c.get('after_s', 1.0)} s"
    return "both drives answer"


# ---------------------------------------------------------------------------- step preparation

def _stage(v: _V, step: Step, spath: str | None, extra: list[str] | None = None):
    from pumhil.config import load_stage

    try:
        return load_stage(spath, step.overrides + list(extra or []))
    except ConfigError as exc:
        line = step.cfg.line_of("set") if "set" in step.cfg else step.line
        v.err(line, f"steps[{step.index}] ({step.kind}): {exc}")
        return None


def _controller_problem(name: object) -> str | None:
    """Why ``name`` is no usable controller (the registry's words), or None: registered, and a
    plugin imports and has the controller interface."""
    from pumhil.controllers import registry

    try:
        registry.check(name)  # type: ignore[arg-type]
    except registry.ControllerError as exc:
        return str(exc)
    return None


def _controller(v: _V, step: Step, where: str, key: str = "controller", default: str | None = None):
    from pumhil.controllers import registry

    name = step.cfg.get(key, default or registry.DEFAULT)
    problem = _controller_problem(name)
    if problem:
        v.err(step.cfg.line_of(key), f"{where}.{key}: {problem}")
        return None
    return name


def _experiment(v: _V, step: Step, where: str, key: str, stage, script_dir: Path):
    from pumhil.config import experiment_path, load_experiment

    name = step.cfg.get(key)
    line = step.cfg.line_of(key)
    if not isinstance(name, str) or not name:
        v.err(line, f"{where}.{key}: expected an experiment name or file, got {name!r}")
        return None
    p = experiment_path(name)
    if not p.exists() and not Path(name).is_absolute() and (script_dir / name).exists():
        p = script_dir / name
    if not p.exists():
        from pumhil.config import list_experiments

        v.err(line, f"{where}.{key}: experiment file not found: {p}"
                    f"{_hint(Path(name).stem, list_experiments())}")
        return None
    if stage is None:
        return None
    try:
        return load_experiment(p, stage.limits)
    except ConfigError as exc:
        v.err(line, f"{where}.{key}: {exc}")
        return None


def _duration(v: _V, step: Step, where: str) -> float | None:
    if "duration_s" not in step.cfg:
        return None
    return v.number(step.cfg, "duration_s", where, lo=0.0, lo_open=True)


def _gen_experiment(name: str, data: dict, stage, v: _V, step: Step, where: str,
                    check_limits: bool = True):
    """An experiment generated by a step (move, soft limit...), validated like a file."""
    import tempfile

    from pumhil.config import load_experiment

    d = Path(tempfile.mkdtemp(prefix="pumhil-accept-"))
    f = d / f"{name}.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    try:
        return load_experiment(f, stage.limits if check_limits else None)
    except ConfigError as exc:
        v.err(step.line, f"{where}: the generated move is not possible: {exc.detail}")
        return None


def _prep_experiment(v: _V, step: Step, where: str, sim: bool, spath, ls: bool) -> None:
    stage = _stage(v, step, spath)
    ctrl = _controller(v, step, where)
    exp = _experiment(v, step, where, "file", stage, Path(v.path).parent)
    dur = _duration(v, step, where)
    if "file" not in step.cfg:
        v.err(step.line, f"{where}: file: is required (an experiment name or file)")
    step.prepared = {"stage": stage, "controller": ctrl, "experiment": exp, "duration": dur,
                     "exp_name": exp.name if exp else step.cfg.get("file")}


def _prep_move(v: _V, step: Step, where: str, sim: bool, spath, ls: bool) -> None:
    c = step.cfg
    stage = _stage(v, step, spath)
    ctrl = _controller(v, step, where)
    to = v.point(c, "to_mm", where) if "to_mm" in c else None
    if "to_mm" not in c:
        v.err(step.line, f"{where}: to_mm: is required ([x_mm, y_mm])")
    frm = v.point(c, "from_mm", where) if "from_mm" in c else (0.0, 0.0)
    speed = v.number(c, "speed_mm_s", where, lo=0.0, lo_open=True, hi=50.0) if "speed_mm_s" in c else 1.0
    dwell = v.number(c, "dwell_s", where, lo=0.05, hi=60.0) if "dwell_s" in c else 0.5
    band = v.number(c, "band_um", where, lo=0.0, lo_open=True) if "band_um" in c else 2.0
    exp = None
    if None not in (stage, to, frm, speed, dwell):
        dist = max(abs(to[0] - frm[0]), abs(to[1] - frm[1]))
        seg = max(0.1, dist / speed)
        data = {"description": f"acceptance move {frm} -> {to} mm",
                "duration_s": round(seg + dwell, 6),
                "trajectory": {"kind": "point_to_point", "waypoints_mm": [list(frm), list(to)],
                               "segment_s": round(seg, 6), "dwell_s": round(dwell, 6)},
                "evaluation": {"start_s": round(seg, 6)}}
        exp = _gen_experiment("move", data, stage, v, step, where)
        step.prepared = {"stage": stage, "controller": ctrl, "experiment": exp, "segment_s": seg,
                         "band_um": band}
    else:
        step.prepared = {}


def _prep_soft_limit(v: _V, step: Step, where: str, sim: bool, spath, ls: bool) -> None:
    c = step.cfg
    axis = c.get("axis", "x")
    if axis not in ("x", "y"):
        v.err(c.line_of("axis"), f"{where}.axis: expected x or y, got {axis!r}")
        axis = "x"
    if "soft_limit_mm" not in c:
        v.err(step.line, f"{where}: soft_limit_mm: is required (the lowered soft limit of this "
                         f"test, mm; a negative value approaches the negative limit)")
        step.prepared = {}
        return
    soft = v.number(c, "soft_limit_mm", where)
    beyond = v.number(c, "beyond_mm", where, lo=0.0, lo_open=True, hi=5.0) if "beyond_mm" in c else 0.1
    speed = v.number(c, "speed_mm_s", where, lo=0.0, lo_open=True, hi=10.0) if "speed_mm_s" in c else 0.5
    frm = v.point(c, "from_mm", where) if "from_mm" in c else (0.0, 0.0)
    ctrl = _controller(v, step, where)
    reasons = c.get("expect_reason", list(SOFT_REASONS))
    if isinstance(reasons, str):
        reasons = [reasons]
    stage = _stage(v, step, spath)
    if None in (soft, beyond, speed, frm) or stage is None:
        step.prepared = {}
        return
    if soft == 0 or abs(soft) >= stage.limits.soft_stroke_mm:
        v.err(c.line_of("soft_limit_mm"), f"{where}.soft_limit_mm: must be inside the stage's "
                                          f"soft stroke ±{stage.limits.soft_stroke_mm:g} mm and "
                                          f"not 0, got {soft!r}")
        step.prepared = {}
        return
    i = "xy".index(axis)
    if abs(frm[i]) >= abs(soft) or (frm[i] != 0 and (frm[i] > 0) != (soft > 0)
                                    and abs(frm[i]) >= abs(soft)):
        v.err(c.line_of("from_mm") if "from_mm" in c else step.line,
              f"{where}.from_mm: the start must be inside the lowered soft limit {soft:g} mm")
    target = list(frm)
    target[i] = math.copysign(abs(soft) + beyond, soft)
    seg = max(0.2, abs(target[i] - frm[i]) / speed)
    data = {"description": f"acceptance: approach the soft limit {soft:g} mm on {axis}",
            "duration_s": round(seg + 0.5, 6),
            "trajectory": {"kind": "point_to_point", "waypoints_mm": [list(frm), target],
                           "segment_s": round(seg, 6), "dwell_s": 0.5},
            "evaluation": {"start_s": 0.0}}
    exp = _gen_experiment("soft-limit", data, stage, v, step, where)  # inside the real limits
    lowered = _stage(v, step, spath, [f"limits.soft_stroke_mm={abs(soft)}"])
    for r in reasons:
        if not isinstance(r, str):
            v.err(c.line_of("expect_reason"), f"{where}.expect_reason: expected reason names")
    step.prepared = {"stage": lowered, "controller": ctrl, "experiment": exp, "axis": axis,
                     "soft": abs(soft), "hard": stage.limits.hard_stroke_mm,
                     "reasons": [str(r) for r in reasons]}


def _prep_drive_fault(v: _V, step: Step, where: str, sim: bool, spath, ls: bool) -> None:
    c = step.cfg
    axis = c.get("axis", "x")
    if axis not in ("x", "y"):
        v.err(c.line_of("axis"), f"{where}.axis: expected x or y, got {axis!r}")
        axis = "x"
    at = v.number(c, "at_s", where, lo=0.0, hi=60.0) if "at_s" in c else 0.5
    code = c.get("code", 0x5000)
    if isinstance(code, str):
        try:
            code = int(code, 0)
        except ValueError:
            code = None
    if not isinstance(code, int) or isinstance(code, bool) or not 0 < code <= 0xFFFF:
        v.err(c.line_of("code"), f"{where}.code: expected an EMCY code 0x0001..0xFFFF, got "
                                 f"{c.get('code')!r}")
        code = 0x5000
    ctrl = _controller(v, step, where)
    reasons = c.get("expect_reason", list(FAULT_REASONS))
    if isinstance(reasons, str):
        reasons = [reasons]
    real = c.get("real_stage")
    if real is not None:
        if not isinstance(real, dict) or "operator_action" not in real:
            v.err(c.line_of("real_stage"), f"{where}.real_stage: expected {{operator_action: "
                                           f"'what the operator does', within_s: S}}")
            real = None
        else:
            for k in real:
                if k not in ("operator_action", "within_s"):
                    v.err(real.line_of(k) if isinstance(real, LDict) else step.line,
                          f"{where}.real_stage: unknown key {k!r}"
                          f"{_hint(k, ('operator_action', 'within_s'))}")
    stage = _stage(v, step, spath)
    exp = None
    if stage is not None and at is not None:
        within = float(real.get("within_s", 30.0)) if (real and not sim) else 0.0
        dur = (at + 1.0) if sim or real is None else within
        data = {"description": f"acceptance: a drive fault on {axis} must be reported",
                "duration_s": round(dur, 6),
                "trajectory": {"kind": "sine", "axis": axis, "amplitude_mm": 0.05,
                               "frequency_hz": 0.5, "fade_in_s": 0.5},
                "evaluation": {"start_s": 0.0}}
        exp = _gen_experiment("drive-fault", data, stage, v, step, where)
    fault = f"drive_fault:axis={axis},at={at},code=0x{code:04X}"
    step.prepared = {"stage": stage, "controller": ctrl, "experiment": exp, "axis": axis,
                     "at": at, "code": code, "reasons": [str(r) for r in reasons],
                     "real": real, "fault": fault}
    if sim:
        from pumhil.ops.run import sim_fault_args

        try:
            sim_fault_args(argparse.Namespace(sim=True, sim_fault=[fault], sim_faults=None))
        except ConfigError as exc:
            v.err(step.line, f"{where}: {exc}")


def _prep_stop(v: _V, step: Step, where: str, sim: bool, spath, ls: bool) -> None:
    c = step.cfg
    stage = _stage(v, step, spath)
    ctrl = _controller(v, step, where)
    after = v.number(c, "after_s", where, lo=0.05, hi=600.0) if "after_s" in c else 1.0
    if "file" in c:
        exp = _experiment(v, step, where, "file", stage, Path(v.path).parent)
    elif stage is not None:
        data = {"description": "acceptance: the operator stops the run",
                "duration_s": (after or 1.0) + 5.0,
                "trajectory": {"kind": "sine", "axis": "x", "amplitude_mm": 0.05,
                               "frequency_hz": 0.5, "fade_in_s": 0.5},
                "evaluation": {"start_s": 0.0}}
        exp = _gen_experiment("stop", data, stage, v, step, where)
    else:
        exp = None
    step.prepared = {"stage": stage, "controller": ctrl, "experiment": exp, "after": after}


def _prep_nodes(v: _V, step: Step, where: str, sim: bool, spath, ls: bool) -> None:
    c = step.cfg
    stage = _stage(v, step, spath)
    listen = v.number(c, "listen_s", where, lo=0.1, hi=60.0) if "listen_s" in c else 0.5
    samples = c.get("samples", 100)
    if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= 10000:
        v.err(c.line_of("samples"), f"{where}.samples: expected an integer 1..10000 (SYNCs for "
                                    f"the encoder reading), got {samples!r}")
        samples = 100
    nmt = c.get("nmt", list(NMT_NAMES))
    state = c.get("state", None)
    for key, val, names in (("nmt", nmt, NMT_NAMES), ("state", state, STATE_NAMES)):
        if val is None:
            continue
        vals = [val] if isinstance(val, str) else val
        if not isinstance(vals, list):
            v.err(c.line_of(key), f"{where}.{key}: expected a name or a list of names")
            continue
        for x in vals:
            if x not in names:
                v.err(c.line_of(key), f"{where}.{key}: unknown {key} {x!r}{_hint(x, names)}; "
                                      f"known: {', '.join(names)}")
    step.prepared = {"stage": stage, "listen": listen, "samples": samples,
                     "nmt": [nmt] if isinstance(nmt, str) else list(nmt),
                     "state": None if state is None else ([state] if isinstance(state, str) else list(state))}


def _prep_compare(v: _V, step: Step, where: str, sim: bool, spath, ls: bool) -> None:
    c = step.cfg
    for key in ("experiment", "metric", "than"):
        if key not in c:
            v.err(step.line, f"{where}: {key}: is required")
    stage = _stage(v, step, spath)
    exp = _experiment(v, step, where, "experiment", stage, Path(v.path).parent) if "experiment" in c else None
    metric = c.get("metric")
    if metric is not None and metric not in EXPERIMENT_METRICS:
        v.err(c.line_of("metric"), f"{where}.metric: unknown metric {metric!r}"
                                   f"{_hint(metric, EXPERIMENT_METRICS)}; known: "
                                   f"{', '.join(EXPERIMENT_METRICS)}")
    better = _controller(v, step, where, "better")
    than = c.get("than", [])
    if isinstance(than, str):
        than = [than]
    if not isinstance(than, list) or not than:
        v.err(c.line_of("than"), f"{where}.than: expected a controller or a list of them")
        than = []
    for t in than:
        problem = _controller_problem(t)
        if problem:
            v.err(c.line_of("than"), f"{where}.than: {problem}")
        elif t == better:
            v.err(c.line_of("than"), f"{where}.than: {t!r} is compared with itself")
    margin = v.number(c, "margin", where, lo=0.0, hi=0.99) if "margin" in c else 0.0
    step.prepared = {"stage": stage, "experiment": exp, "metric": metric, "better": better,
                     "than": list(than), "margin": margin or 0.0,
                     "duration": _duration(v, step, where)}


_PREPARE: dict[str, Callable] = {"experiment": _prep_experiment, "move": _prep_move,
                                 "soft_limit": _prep_soft_limit, "drive_fault": _prep_drive_fault,
                                 "stop": _prep_stop, "nodes": _prep_nodes,
                                 "compare": _prep_compare}


# ---------------------------------------------------------------------------- running

class _BusFailure(Exception):
    pass


class _OperatorStop(Exception):
    pass


@dataclass
class RunResult:
    exit_code: int
    out: Path
    metrics: dict
    seconds: float


class Runner:
    """Runs the steps of one script against the simulator or a bus."""

    def __init__(self, script: Script, *, sim: bool, bus_args: argparse.Namespace,
                 out_dir: Path, say: Callable[[str], None] = print):
        self.script = script
        self.sim = sim
        self.bus_args = bus_args
        self.out = out_dir
        self.say = say
        self.cache: dict[tuple, RunResult] = {}
        self._n = 0

    # ------------------------------------------------------------------ one pumhil run
    def run(self, step: Step, stage, experiment, controller: str, *, duration: float | None = None,
            sim_faults: tuple[str, ...] = (), cache: bool = False, tag: str = "",
            during: Callable[[], None] | None = None) -> RunResult:
        from pumhil.ops import run as run_mod

        key = (experiment.source, controller, tuple(step.overrides), duration,
               self.script.lockstep) if cache else None
        if key is not None and key in self.cache:
            return self.cache[key]
        self._n += 1
        label = tag or f"{experiment.name}-{controller}"
        out = self.out / f"{step.index:02d}-{step.kind}-{_slug(label)}"
        k = 2
        while out.exists():
            out = self.out / f"{step.index:02d}-{step.kind}-{_slug(label)}-{k}"
            k += 1
        ns = argparse.Namespace(**vars(self.bus_args))
        ns.stage = self.script.stage_path
        ns.overrides = list(step.overrides)
        ns.experiment = experiment.source
        ns.controller = controller
        ns.sim = self.sim
        ns.lockstep = self.sim and self.script.lockstep
        ns.duration = duration
        ns.out = str(out)
        ns.no_dashboard = True
        ns.quiet = True
        ns.sim_fault = list(sim_faults) if self.sim else []
        ns.sim_faults = None
        ns.host_fault = []
        plan = run_mod.prepare(ns)
        # the step's own stage and experiment (a lowered soft limit, a generated move)
        plan = dataclasses.replace(plan, stage=stage, experiment=experiment)
        t0 = time.monotonic()
        timer = None
        if during is not None:
            timer = threading.Thread(target=during, daemon=True)
            timer.start()
        code = run_mod.execute(plan)
        if timer is not None:
            timer.join(5.0)
        m = {}
        try:
            m = json.loads((out / "metrics.json").read_text())
        except (OSError, ValueError):
            pass
        res = RunResult(code, out, m, time.monotonic() - t0)
        step.run_dirs.append(str(out))
        if code == RUN_OPERATOR and not step.kind == "stop":
            raise _OperatorStop
        if key is not None and code == 0:
            self.cache[key] = res
        return res

    # ------------------------------------------------------------------ steps
    def execute(self, step: Step) -> None:
        t0 = time.monotonic()
        try:
            getattr(self, f"_step_{step.kind}")(step)
            if step.status == "not run":
                step.status = "passed" if all(c.passed for c in step.checks) else "failed"
        except _BusFailure as exc:
            step.status, step.reason = "error", str(exc)
            raise
        finally:
            step.seconds = time.monotonic() - t0

    def _exit_check(self, step: Step, res: RunResult, expect: int = 0) -> None:
        m = res.metrics
        reason = m.get("stop_reason") or ""
        ok = res.exit_code == expect
        step.checks.append(Check("exit code", res.exit_code, f"== {expect}", ok,
                                 note=reason if not ok and reason else ""))
        if not ok and res.exit_code == RUN_BUS_FAILURE and expect != RUN_BUS_FAILURE:
            step.status = "error"
            step.reason = f"bus failure: {reason or 'see ' + str(res.out)}"
            raise _BusFailure(step.reason)

    def _metric_checks(self, step: Step, m: dict, names=None) -> None:
        for metric, th in step.thresholds.items():
            if names is not None and metric not in names:
                continue
            if metric in EXPERIMENT_METRICS:
                path, unit, _ = EXPERIMENT_METRICS[metric]
                val = _dig(m, path)
            else:
                continue
            step.checks.append(Check(metric, _f(val), th.text(unit), th.passes(_f(val)), unit))

    def _step_experiment(self, step: Step) -> None:
        p = step.prepared
        res = self.run(step, p["stage"], p["experiment"], p["controller"],
                       duration=p["duration"], cache=True)
        self._exit_check(step, res)
        self._metric_checks(step, res.metrics)

    def _step_compare(self, step: Step) -> None:
        p = step.prepared
        metric = p["metric"]
        path, unit, _ = EXPERIMENT_METRICS[metric]
        vals = {}
        for ctrl in [p["better"], *p["than"]]:
            res = self.run(step, p["stage"], p["experiment"], ctrl, duration=p["duration"],
                           cache=True)
            if res.exit_code != 0:
                self._exit_check(step, res)
                step.checks[-1].name = f"{ctrl}: exit code"
                vals[ctrl] = None
                continue
            vals[ctrl] = _f(_dig(res.metrics, path))
        b = vals.get(p["better"])
        for other in p["than"]:
            o = vals.get(other)
            limit = None if o is None else o * (1.0 - p["margin"])
            ok = b is not None and limit is not None and b < limit
            margin = f" - {p['margin'] * 100:g} %" if p["margin"] else ""
            step.checks.append(Check(f"{p['better']} {metric} < {other}{margin}", b,
                                     f"< {_num(limit) if limit is not None else 'n/a'} {unit}",
                                     ok, unit))

    def _records(self, out: Path):
        from pumhil.ops.recorder import load_records

        cols, d = load_records(out / "records.csv")
        return {n: i for i, n in enumerate(cols)}, d

    def _step_move(self, step: Step) -> None:
        import numpy as np

        p = step.prepared
        res = self.run(step, p["stage"], p["experiment"], p["controller"], tag="move")
        self._exit_check(step, res)
        c, d = self._records(res.out)
        exp = d[d[:, c["phase"]] == 2]
        t = exp[:, c["t_s"]]
        ex = (exp[:, c["pos_x_mm"]] - exp[:, c["ref_x_mm"]]) * 1000.0
        ey = (exp[:, c["pos_y_mm"]] - exp[:, c["ref_y_mm"]]) * 1000.0
        seg = p["segment_s"]
        dwell = t >= seg - 1e-9
        band = p["band_um"]
        settle = None
        noise = final = None
        if dwell.any():
            td, exd, eyd = t[dwell], ex[dwell], ey[dwell]
            outside = (np.abs(exd) > band) | (np.abs(eyd) > band)
            if not outside[-1]:
                last_out = np.nonzero(outside)[0]
                i0 = (last_out[-1] + 1) if len(last_out) else 0
                settle = float(td[i0] - seg)
                if len(td) - i0 >= 10:
                    # noise: what is left of the position after a quadratic trend (the slow
                    # creep of a settling axis is not noise)
                    ts = td[i0:] - td[i0]
                    resid = []
                    for col in ("pos_x_mm", "pos_y_mm"):
                        q = exp[dwell][i0:, c[col]] * 1000.0
                        fit = np.polyval(np.polyfit(ts, q, 2), ts)
                        resid.append(float(np.std(q - fit)))
                    noise = max(resid)
                    final = float(max(abs(np.mean(exd[i0:])), abs(np.mean(eyd[i0:]))))
        vals = {"settling_time_s": settle, "noise_um": noise, "final_error_um": final}
        for metric, th in step.thresholds.items():
            if metric in vals:
                unit = MOVE_METRICS[metric][0]
                note = "" if vals[metric] is not None else f"never stayed within ±{band:g} µm"
                step.checks.append(Check(metric, vals[metric], th.text(unit),
                                         th.passes(vals[metric]), unit, note))
        self._metric_checks(step, res.metrics)
        if not step.thresholds:
            step.checks.append(Check("settling_time_s", settle, f"settles within ±{band:g} µm",
                                     settle is not None, "s"))

    def _stopped_safely(self, step: Step, res: RunResult) -> None:
        """After a stop: commands 0 V with the disable controlword from the trip on, every
        cycle recorded, the stage inside the hard stroke."""
        import numpy as np

        c, d = self._records(res.out)
        m = res.metrics
        after = d[d[:, c["safety"]] != 0]
        zero = bool(len(after)) and bool((after[:, c["u_x_v"]] == 0).all()
                                         and (after[:, c["u_y_v"]] == 0).all()
                                         and (after[:, c["cw_x"]] == 0).all()
                                         and (after[:, c["cw_y"]] == 0).all())
        step.checks.append(Check("commands after the stop", "0 V, disable" if zero else "not zero",
                                 "0 V, disable", zero))
        cycles = d[:, c["cycle"]]
        complete = (len(d) == m.get("timing", {}).get("cycles") and len(d) > 0
                    and bool((np.diff(cycles) == 1).all()) and m.get("records", {}).get("dropped") == 0)
        step.checks.append(Check("records", f"{len(d)} cycles", "every cycle, none dropped",
                                 complete))

    def _max_abs(self, res: RunResult, axis: str) -> tuple[float, float | None]:
        import numpy as np

        c, d = self._records(res.out)
        q = d[:, c[f"pos_{axis}_mm"]]
        q = q[np.isfinite(q)]
        rec = float(np.max(np.abs(q))) if len(q) else math.nan
        true = None
        sim = res.metrics.get("simulator") or ""
        if sim.startswith("firmware_sim stats:"):
            try:
                st = json.loads(sim.split(":", 1)[1])
                true = float(st["stage"]["max_abs_position_mm"]["xy".index(axis)])
            except (ValueError, KeyError, IndexError, TypeError):
                pass
        return rec, true

    def _step_soft_limit(self, step: Step) -> None:
        p = step.prepared
        res = self.run(step, p["stage"], p["experiment"], p["controller"], tag="soft-limit")
        m = res.metrics
        reason = (m.get("stop") or {}).get("reason")
        self._exit_check(step, res, RUN_SAFETY_STOP)
        step.checks.append(Check("stop reason", reason or "none", " or ".join(p["reasons"]),
                                 reason in p["reasons"], note=m.get("stop_reason") or ""))
        rec, true = self._max_abs(res, p["axis"])
        worst = max(rec, true) if true is not None else rec
        step.checks.append(Check("max |position|", worst, f"< {p['hard']:g} mm (hard stroke)",
                                 worst < p["hard"], "mm",
                                 "true position from the simulator" if true is not None else ""))
        overshoot = (worst - p["soft"]) * 1000.0
        vals = {"overshoot_um": overshoot, "max_abs_position_mm": worst}
        for metric, th in step.thresholds.items():
            unit = SOFT_LIMIT_METRICS[metric][0]
            step.checks.append(Check(metric, vals[metric], th.text(unit), th.passes(vals[metric]), unit))
        self._stopped_safely(step, res)

    def _step_drive_fault(self, step: Step) -> None:
        p = step.prepared
        if not self.sim:
            if p["real"] is None:
                step.status = "skipped"
                step.reason = ("a drive fault needs the simulator's fault injection (--sim); on a "
                               "real stage add real_stage: {operator_action: ..., within_s: ...}")
                return
            self.say(f"  operator: {p['real']['operator_action']} (within "
                     f"{p['real'].get('within_s', 30)} s)")
        res = self.run(step, p["stage"], p["experiment"], p["controller"],
                       sim_faults=(p["fault"],), tag="drive-fault")
        m = res.metrics
        stop = m.get("stop") or {}
        reason = stop.get("reason")
        self._exit_check(step, res, RUN_SAFETY_STOP)
        step.checks.append(Check("stop reason", reason or "none", " or ".join(p["reasons"]),
                                 reason in p["reasons"], note=m.get("stop_reason") or ""))
        step.checks.append(Check("axis named", stop.get("axis") or "none", p["axis"],
                                 stop.get("axis") == p["axis"]))
        det = None
        cycles = None
        if self.sim:
            inj = _sim_fault_events(res.out, "drive_fault")
            if inj and stop.get("t_ns"):
                det = (stop["t_ns"] - inj[0]["mono_ns"]) / 1e6
                c, d = self._records(res.out)
                import numpy as np

                # the fault is injected while its cycle's SYNC is delivered: that cycle is
                # the last one whose SYNC went out before the injection
                at = np.nonzero(d[:, c["t_sync_ns"]] <= inj[0]["mono_ns"])[0]
                tr = np.nonzero(d[:, c["safety"]] != 0)[0]
                if len(at) and len(tr):
                    cycles = int(d[tr[0], c["cycle"]] - d[at[-1], c["cycle"]])
        vals = {"detection_ms": det, "detection_cycles": cycles}
        for metric, th in step.thresholds.items():
            if not self.sim:  # the operator's fault has no injection time to measure from
                step.reason = "detection time not measured on a real stage"
                continue
            unit = FAULT_METRICS[metric][0]
            step.checks.append(Check(metric, _f(vals[metric]), th.text(unit),
                                     th.passes(_f(vals[metric])), unit))
        self._stopped_safely(step, res)

    def _step_stop(self, step: Step) -> None:
        p = step.prepared
        sent: list[int] = []

        def operator() -> None:
            # the run's own SIGINT handler (pumhil.ops.run) stops the loop, as a Ctrl-C would
            end = time.monotonic() + 30.0
            folder = None
            while time.monotonic() < end and folder is None:
                for d in sorted(self.out.glob(f"{step.index:02d}-stop-*")):
                    if (d / "snapshot.json").exists():
                        folder = d
                time.sleep(0.02)
            # wait for the experiment to run for after_s: the records say when it started
            t_start = None
            while time.monotonic() < end:
                if folder is not None and t_start is None:
                    t_start = _experiment_started(folder / "records.csv")
                if t_start is not None and time.monotonic() >= t_start + p["after"]:
                    break
                time.sleep(0.01)
            sent.append(time.monotonic_ns())
            # to the main thread, where Python runs signal handlers: a SIGINT a helper thread
            # took would wait for the main thread's next bytecode (up to its 20 ms poll)
            signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)

        res = self.run(step, p["stage"], p["experiment"], p["controller"], tag="stop",
                       during=operator)
        m = res.metrics
        self._exit_check(step, res, RUN_OPERATOR)
        reason = (m.get("stop") or {}).get("reason")
        step.checks.append(Check("stop reason", reason or "none", "operator",
                                 reason == "operator"))
        step.checks.append(Check("drives reported disabled", m.get("drives_disabled_confirmed"),
                                 "true", m.get("drives_disabled_confirmed") is True))
        lat = dis = None
        if sent:
            c, d = self._records(res.out)
            import numpy as np

            after = np.nonzero((d[:, c["t_rpdo_ns"]] >= sent[0]) & (d[:, c["cw_x"]] == 0))[0]
            if len(after):
                lat = (d[after[0], c["t_rpdo_ns"]] - sent[0]) / 1e6
            off = np.nonzero((d[:, c["t_rpdo_ns"]] >= sent[0])
                             & ((d[:, c["status_x"]].astype(int) & 0x4F) == 0x40)
                             & ((d[:, c["status_y"]].astype(int) & 0x4F) == 0x40))[0]
            if len(off):
                dis = (d[off[0], c["t_rpdo_ns"]] - sent[0]) / 1e6
        vals = {"stop_latency_ms": lat, "disabled_after_ms": dis}
        for metric, th in step.thresholds.items():
            unit = STOP_METRICS[metric][0]
            step.checks.append(Check(metric, _f(vals[metric]), th.text(unit),
                                     th.passes(_f(vals[metric])), unit))
        self._stopped_safely(step, res)

    def _step_nodes(self, step: Step) -> None:
        p = step.prepared
        stage = p["stage"]
        sim = None
        out = self.out / f"{step.index:02d}-nodes"
        out.mkdir(parents=True, exist_ok=True)
        step.run_dirs.append(str(out))
        try:
            if self.sim:
                from pumhil.ops.simproc import Simulator, SimulatorError, sim_socketcan_channel

                channel = sim_socketcan_channel(argparse.Namespace(**vars(self.bus_args),
                                                                   sim=True))
                sim = Simulator(lockstep=False, node_ids=(stage.axes.x.node_id,
                                                          stage.axes.y.node_id),
                                host_time_s=stage.loop.host_time_s, log_path=out / "sim.log",
                                config_dir=out, seed=stage.simulation.seed,
                                socketcan_channel=channel)
                try:
                    bus_kwargs = sim.start()
                except SimulatorError as exc:
                    raise _BusFailure(str(exc)) from None
            else:
                from pumhil.ops.run import resolve_bus_kwargs

                bus_kwargs = resolve_bus_kwargs(stage, self.bus_args)
            found = read_nodes(stage, bus_kwargs, p["listen"], p["samples"])
        finally:
            if sim is not None:
                sim.stop()
        (out / "nodes.json").write_text(json.dumps(found, indent=2) + "\n")
        if found.get("error"):
            step.status, step.reason = "error", f"bus failure: {found['error']}"
            raise _BusFailure(step.reason)
        states = p["state"] or (list(DEFAULT_STATES) if stage.safety.reset_faults_on_start
                                else [s for s in DEFAULT_STATES if s != "fault"])
        noise = []
        periods = []
        for axis in ("x", "y"):
            n = found["nodes"][axis]
            who = f"{axis}: node {n['node_id']}"
            step.checks.append(Check(f"{who} heartbeat", n["heartbeats"], ">= 1",
                                     n["heartbeats"] >= 1))
            step.checks.append(Check(f"{who} NMT", n["nmt"] or "silent", " or ".join(p["nmt"]),
                                     n["nmt"] in p["nmt"]))
            step.checks.append(Check(f"{who} CiA 402 state", n["state"] or "no TPDO",
                                     " or ".join(states), n["state"] in states))
            pos = n.get("position_mm")
            soft = stage.limits.soft_stroke_mm
            step.checks.append(Check(f"{who} position", pos, f"inside ±{soft:g} mm",
                                     pos is not None and abs(pos) < soft, "mm"))
            if n.get("limit_switch"):
                step.checks.append(Check(f"{who} limit switch", "active", "inactive", False))
            if n.get("noise_um") is not None:
                noise.append(n["noise_um"])
            if n.get("heartbeat_period_ms") is not None:
                periods.append(n["heartbeat_period_ms"])
        vals = {"noise_um": max(noise) if len(noise) == 2 else None}
        for metric, th in step.thresholds.items():
            unit = NODES_METRICS[metric][0]
            if metric == "heartbeat_period_ms":
                for pv in periods or [None]:
                    step.checks.append(Check(metric, _f(pv), th.text(unit), th.passes(_f(pv)), unit))
                continue
            step.checks.append(Check(metric, _f(vals[metric]), th.text(unit),
                                     th.passes(_f(vals[metric])), unit))


def _experiment_started(records: Path) -> float | None:
    """monotonic time (s) of the first experiment-phase row in a records.csv being written."""
    try:
        with open(records, encoding="ascii") as f:
            header = f.readline().strip().split(",")
            iphase, it = header.index("phase"), header.index("t_sync_ns")
            for line in f:
                parts = line.split(",")
                if len(parts) > it and parts[iphase] == "2":
                    return int(parts[it]) / 1e9
    except (OSError, ValueError):
        return None
    return None


def _sim_fault_events(out: Path, kind: str) -> list[dict]:
    evs = []
    try:
        for line in (out / "sim.log").read_text().splitlines():
            if line.startswith("firmware_sim fault: "):
                e = json.loads(line.split(": ", 1)[1])
                if e.get("kind") == kind and "mono_ns" in e:
                    evs.append(e)
    except (OSError, ValueError):
        pass
    return evs


def read_nodes(stage, bus_kwargs: dict, listen_s: float, samples: int) -> dict:
    """Listen to the heartbeats, then read the encoders over ``samples`` SYNCs (a node not
    operational is started for it and put back). No RPDO is sent: no drive is enabled."""
    import can

    from pumhil.rt.drives import open_bus
    from pumhil.protocol.cia402 import decode_statusword
    from pumhil.protocol.codec import FrameError, decode_tpdo, encode_nmt, encode_sync
    from pumhil.protocol.cobid import cob_id
    from pumhil.protocol.definitions import Function, NmtCommand, NmtState

    ax = stage.axes
    axes = {"x": ax.x, "y": ax.y}
    out: dict[str, Any] = {"nodes": {a: {"node_id": cfg.node_id, "heartbeats": 0, "nmt": None,
                                         "state": None, "position_mm": None, "noise_um": None,
                                         "heartbeat_period_ms": None, "limit_switch": False}
                                     for a, cfg in axes.items()}}
    try:
        bus = open_bus(bus_kwargs)
    except Exception as exc:  # noqa: BLE001
        out["error"] = f"cannot open the bus: {exc}"
        return out
    names = {int(s): s.name.lower() for s in NmtState}
    hb: dict[int, list[tuple[float, int]]] = {}
    try:
        if bus_kwargs.get("interface") == "socketcand":
            time.sleep(0.05)
        end = time.monotonic() + listen_s
        while time.monotonic() < end:
            msg = bus.recv(0.02)
            if msg is None or msg.is_extended_id or len(msg.data) != 1:
                continue
            node = msg.arbitration_id - 0x700
            if 1 <= node <= 127:
                hb.setdefault(node, []).append((time.monotonic(), msg.data[0]))
        present = [(a, cfg) for a, cfg in axes.items() if hb.get(cfg.node_id)]

        def send(arb: int, data: bytes) -> None:
            bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

        restore = []
        got: dict[int, list[tuple[int, int]]] = {}
        try:
            for a, cfg in present:
                st = hb[cfg.node_id][-1][1]
                if st != NmtState.OPERATIONAL:
                    send(cob_id(Function.NMT), encode_nmt(NmtCommand.START, cfg.node_id))
                    restore.append((cfg.node_id, NmtCommand.STOP if st == NmtState.STOPPED
                                    else NmtCommand.ENTER_PRE_OPERATIONAL))
            if restore:
                time.sleep(0.02)
            want = {cob_id(Function.TPDO1, cfg.node_id): cfg.node_id for _, cfg in present}
            counter = 1
            for _ in range(samples if present else 0):
                send(cob_id(Function.SYNC), encode_sync(counter))
                counter = counter % 240 + 1
                t_end = time.monotonic() + 0.05
                seen = set()
                while time.monotonic() < t_end and len(seen) < len(want):
                    msg = bus.recv(0.01)
                    if msg is None or msg.arbitration_id not in want:
                        continue
                    try:
                        counts, sw, _ = decode_tpdo(msg.data)
                    except FrameError:
                        continue
                    seen.add(msg.arbitration_id)
                    got.setdefault(want[msg.arbitration_id], []).append((counts, sw))
                time.sleep(0.001)
        finally:
            for n, cmd in restore:
                try:
                    send(cob_id(Function.NMT), encode_nmt(cmd, n))
                except Exception:  # noqa: BLE001
                    out.setdefault("warnings", []).append(f"could not put node {n} back ({cmd.name})")
        import numpy as np

        for a, cfg in axes.items():
            rec = out["nodes"][a]
            seen_hb = hb.get(cfg.node_id, [])
            rec["heartbeats"] = len(seen_hb)
            if seen_hb:
                rec["nmt"] = names.get(seen_hb[-1][1], f"0x{seen_hb[-1][1]:02X}")
                if len(seen_hb) >= 3:
                    dts = sorted(b[0] - a_[0] for a_, b in zip(seen_hb, seen_hb[1:]))
                    rec["heartbeat_period_ms"] = round(dts[len(dts) // 2] * 1000, 1)
            s = got.get(cfg.node_id)
            if s:
                counts = np.array([c for c, _ in s], dtype=float)
                mm = cfg.position_mm(counts)
                rec["position_mm"] = float(np.mean(mm))
                rec["noise_um"] = float(np.std(mm) * 1000.0)
                rec["samples"] = len(s)
                dec = decode_statusword(s[-1][1])
                rec["state"] = dec.state.name.lower()
                rec["statusword"] = f"0x{s[-1][1]:04X}"
                rec["limit_switch"] = bool(dec.pos_limit_switch or dec.neg_limit_switch)
        out["other_nodes"] = sorted(n for n in hb if n not in (ax.x.node_id, ax.y.node_id))
    except (can.CanError, OSError) as exc:
        out["error"] = f"bus failure: {exc}"
    finally:
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001
            pass
    return out


def _dig(d: dict, path: tuple[str, ...]) -> Any:
    for k in path:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def _f(v: Any) -> float | None:
    if v is None or isinstance(v, bool):
        return v if v is None else float(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def _slug(s: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in s)[:60].strip("-")


def run_script(script: Script, *, sim: bool, bus_args: argparse.Namespace, out_dir: Path,
               say: Callable[[str], None] = print) -> int:
    runner = Runner(script, sim=sim, bus_args=bus_args, out_dir=out_dir, say=say)
    code = EXIT_OK
    todo = [s for s in script.steps if s.status != "deselected"]
    for i, step in enumerate(todo):
        say(f"[{step.index:02d}] {step.kind}: {step.name} ...")
        try:
            runner.execute(step)
        except _BusFailure:
            code = EXIT_BUS
            for rest in todo[i + 1:]:
                rest.status, rest.reason = "not run", "after a bus failure"
            say(f"[{step.index:02d}] ERROR {step.reason}")
            break
        except (_OperatorStop, KeyboardInterrupt):
            step.status, step.reason = "error", "stopped by the operator"
            for rest in todo[i + 1:]:
                rest.status, rest.reason = "not run", "stopped by the operator"
            code = EXIT_OPERATOR
            break
        except ConfigError as exc:  # the bus settings (never the script: validated)
            step.status, step.reason = "error", str(exc)
            for rest in todo[i + 1:]:
                rest.status, rest.reason = "not run", "after an error"
            code = EXIT_BAD_SCRIPT
            break
        verdict = step.status.upper()
        failed = [c.message() for c in step.checks if not c.passed]
        say(f"[{step.index:02d}] {verdict} ({step.seconds:.1f} s)"
            + (f": {step.reason}" if step.reason else "")
            + (f": {'; '.join(failed)}" if failed else ""))
        if step.status == "failed" and code == EXIT_OK:
            code = EXIT_FAILED
    return code


# ---------------------------------------------------------------------------- reports

def render(script: Script, console, code: int) -> None:
    from rich.table import Table
    from rich.text import Text

    t = Table(title=f"pumhil accept {script.path}" + (f" - {script.description}"
                                                        if script.description else ""),
              show_lines=False, expand=False)
    for col in ("step", "check", "measured", "threshold", "result"):
        t.add_column(col, overflow="fold")
    style = {"passed": "green", "failed": "bold red", "error": "bold red", "skipped": "yellow",
             "not run": "dim", "deselected": "dim"}
    for s in script.steps:
        if s.status == "deselected":
            continue
        title = s.title
        if not s.checks:
            t.add_row(title, s.reason or "-", "", "", Text(s.status, style=style[s.status]))
            continue
        for i, c in enumerate(s.checks):
            res = Text("pass" if c.passed else "FAIL", style="green" if c.passed else "bold red")
            t.add_row(title if i == 0 else "", c.name + (f" ({c.note})" if c.note else ""),
                      c.measured_text(), c.threshold, res)
        if s.reason and s.status != "passed":
            t.add_row("", s.reason, "", "", Text(s.status, style=style[s.status]))
    console.print(t)
    counts = {}
    for s in script.steps:
        if s.status != "deselected":
            counts[s.status] = counts.get(s.status, 0) + 1
    summary = ", ".join(f"{n} {k}" for k, n in counts.items())
    verdict = "PASSED" if code == EXIT_OK else "FAILED"
    console.print(Text(f"{verdict}: {summary} (exit {code})",
                       style="bold green" if code == EXIT_OK else "bold red"))


def write_junit(script: Script, path: str | Path, seconds: float) -> None:
    """JUnit XML: one testcase per step; a failure's message names measured vs threshold."""
    import xml.etree.ElementTree as ET

    steps = [s for s in script.steps if s.status != "deselected"]
    suite = ET.Element("testsuite", name=f"pumhil accept {Path(script.path).stem}",
                       tests=str(len(steps)),
                       failures=str(sum(s.status == "failed" for s in steps)),
                       errors=str(sum(s.status in ("error", "not run") for s in steps)),
                       skipped=str(sum(s.status == "skipped" for s in steps)),
                       time=f"{seconds:.3f}")
    for s in steps:
        case = ET.SubElement(suite, "testcase", classname=f"acceptance.{Path(script.path).stem}",
                             name=s.title, time=f"{s.seconds:.3f}")
        failed = [c for c in s.checks if not c.passed]
        if s.status == "failed":
            el = ET.SubElement(case, "failure", message="; ".join(c.message() for c in failed))
            el.text = "\n".join(c.message() for c in s.checks)
        elif s.status in ("error", "not run"):
            ET.SubElement(case, "error", message=s.reason or s.status)
        elif s.status == "skipped":
            ET.SubElement(case, "skipped", message=s.reason)
        out = "\n".join(f"{'ok  ' if c.passed else 'FAIL'} {c.message()}" for c in s.checks)
        if s.run_dirs:
            out += "\nrun folders: " + ", ".join(s.run_dirs)
        ET.SubElement(case, "system-out").text = out
    root = ET.Element("testsuites")
    root.append(suite)
    ET.indent(root)
    Path(path).write_text('<?xml version="1.0" encoding="utf-8"?>\n'
                          + ET.tostring(root, encoding="unicode") + "\n")


# ---------------------------------------------------------------------------- command line

def add_parser(sub) -> None:
    p = sub.add_parser(
        "accept", help="scripted acceptance tests: steps and checks with thresholds",
        description="Run an acceptance script (configs/acceptance/*.yaml): every step's checks, "
                    "measured value against threshold, a table and optionally JUnit XML. The "
                    "script is validated before anything moves. Exit 0 all passed, 1 a step "
                    "failed, 2 bad script, 4 bus failure, 130 operator stop.")
    p.add_argument("script", metavar="SCRIPT.yaml", help="the acceptance script")
    p.add_argument("--sim", action="store_true", help="against the simulated drives (one "
                   "simulator per run, started for it)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", dest="lockstep", action="store_const", const=True,
                   default=None, help="--sim: the simulator's lockstep clock (the script's "
                   "sim.lockstep by default)")
    g.add_argument("--realtime", dest="lockstep", action="store_const", const=False,
                   help="--sim: real time even if the script says lockstep")
    p.add_argument("--junit", metavar="FILE", help="also write JUnit XML (one testcase per step)")
    p.add_argument("--out", metavar="DIR", help="folder of the run folders (default "
                   "runs/accept-<UTC time>-<script>)")
    p.add_argument("--steps", metavar="SEL", help="only these steps: comma-separated numbers "
                   "or name fragments (e.g. --steps circle-10hz,3)")
    p.add_argument("--check", action="store_true", help="only validate the script, move nothing")
    p.add_argument("--stage", metavar="FILE", help="stage config (default: the script's stage:, "
                   "else configs/stage.yaml)")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override a stage config value for every step")
    from pumhil.cli import add_bus_flags, add_sim_bus_flag

    add_sim_bus_flag(p)
    add_bus_flags(p)
    p.set_defaults(func=main)


def _bus_namespace(args: argparse.Namespace) -> argparse.Namespace:
    ns = argparse.Namespace()
    for k in ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "bus_kwargs",
              "sim_bus"):
        if k in vars(args):
            setattr(ns, k, getattr(args, k))
    return ns


def main(args: argparse.Namespace) -> int:
    import datetime as _dt

    from rich.console import Console

    console = Console(width=max(120, Console().width))
    select = [s for s in args.steps.split(",") if s.strip()] if args.steps else None
    try:
        script = load_script(args.script, sim=args.sim, stage_path=args.stage,
                             overrides=args.overrides, lockstep=args.lockstep, select=select)
    except ScriptError as exc:
        for line, msg in exc.problems:
            where = f"{exc.path}:{line}" if line else exc.path
            print(f"pumhil accept: error: {where}: {msg}", file=sys.stderr)
        print(f"pumhil accept: {len(exc.problems)} problem(s) in the script; nothing was run",
              file=sys.stderr)
        return EXIT_BAD_SCRIPT
    bus_args = _bus_namespace(args)
    if not args.sim:
        # the bus is checked before anything moves, like a bad script
        from pumhil.ops.run import bus_source, probe_bus, resolve_bus_kwargs

        st = next((s.prepared.get("stage") for s in script.steps if s.prepared
                   and s.prepared.get("stage") is not None), None)
        if st is not None:
            ns = argparse.Namespace(**vars(bus_args), stage=script.stage_path)
            try:
                probe_bus(resolve_bus_kwargs(st, ns), bus_source(st, ns))
            except ConfigError as exc:
                print(f"pumhil accept: error: {exc}", file=sys.stderr)
                return EXIT_BAD_SCRIPT
    n = sum(s.status != "deselected" for s in script.steps)
    if args.check:
        print(f"pumhil accept: {script.path}: {n} step(s) valid")
        return EXIT_OK
    if args.out:
        out = Path(args.out)
    else:
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        out = Path("runs") / f"accept-{stamp}-{Path(script.path).stem}"
    out.mkdir(parents=True, exist_ok=True)
    mode = ("simulator, lockstep" if script.lockstep else "simulator") if args.sim else "bus"
    print(f"pumhil accept: {script.path} ({n} steps, {mode}), folder {out}", flush=True)
    t0 = time.monotonic()
    code = run_script(script, sim=args.sim, bus_args=bus_args, out_dir=out,
                      say=lambda s: print(s, flush=True))
    seconds = time.monotonic() - t0
    render(script, console, code)
    doc = {"script": script.path, "exit_code": code, "seconds": round(seconds, 2),
           "steps": [{"index": s.index, "kind": s.kind, "name": s.name, "status": s.status,
                      "reason": s.reason, "seconds": round(s.seconds, 2), "run_dirs": s.run_dirs,
                      "checks": [dataclasses.asdict(c) for c in s.checks]}
                     for s in script.steps]}
    (out / "accept.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    if args.junit:
        write_junit(script, args.junit, seconds)
        print(f"wrote {args.junit}")
    return code
