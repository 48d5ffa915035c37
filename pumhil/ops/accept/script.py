"""Reading a script: its YAML (with lines), validated into typed steps before anything moves.

Every problem is collected with its line (an unknown step or key with a did-you-mean, a bad
threshold, an unknown metric, a missing experiment file, a stage override that does not
validate...) and raised at once as a :class:`ScriptError` (exit 2).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pumhil.config.inputs import InputError, load_yaml, read_text
from pumhil.ops.accept.kinds import KINDS, STEP_KEYS, STEP_METRICS, Context
from pumhil.ops.accept.lines import LDict, LList, ScriptLoader, line_dict
from pumhil.ops.accept.model import Script, ScriptError, Step, hint
from pumhil.ops.accept.problems import Problems, overrides, thresholds

__all__ = ["load_script", "SCRIPT_KEYS"]

SCRIPT_KEYS = ("description", "stage", "set", "sim", "steps")


def load_script(path: str | Path, *, sim: bool, stage_path: str | None = None,
                overrides: list[str] | None = None, lockstep: bool | None = None,
                select: list[str] | None = None) -> Script:
    """Read and validate a script: every problem at once, as a :class:`ScriptError`."""
    p = Path(path)
    src = str(p)
    try:
        data = load_yaml(read_text(p), ScriptLoader)
    except InputError as exc:
        raise ScriptError(src, [(exc.line, exc.message)]) from None
    if not isinstance(data, dict):
        raise ScriptError(src, [(0, "expected a mapping with steps: at the top level")])
    v = Problems(src)
    top = line_dict(data, 0)  # the loader's mappings all have lines
    script = _top_level(v, top, p, stage_path, list(overrides or []), lockstep)
    ctx = Context(v, sim, script.stage_path, p.parent)
    script.steps = _steps(ctx, top, script.overrides)
    if v.problems:
        raise ScriptError(src, sorted(v.problems, key=lambda pr: pr[0]))
    if select:
        _select(script, select)
    return script


def _top_level(v: Problems, data: LDict, p: Path, stage_path: str | None, extra: list[str],
               lockstep: bool | None) -> Script:
    """Everything but the steps: description, stage, set, sim; the command line's win."""
    for key in data:
        if key not in SCRIPT_KEYS:
            v.err(data.line_of(key), f"unknown key {key!r}{hint(key, SCRIPT_KEYS)}; known: "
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
        cand = p.parent / spath  # next to the script, else as given (from the working directory)
        spath = str(cand if cand.exists() else Path(spath))
    glob = overrides(v, data, "set") + extra
    ls = _lockstep(v, data)
    return Script(str(p), desc, stage_path or spath, glob, ls if lockstep is None else lockstep, [])


def _lockstep(v: Problems, data: LDict) -> bool:
    """``sim: {lockstep: true|false}`` (false if not given)."""
    sim_cfg = data.get("sim") or {}
    if not isinstance(sim_cfg, dict):
        v.err(data.line_of("sim"), f"sim: expected a mapping (lockstep: true|false), got {sim_cfg!r}")
        return False
    sim_cfg = line_dict(sim_cfg, data.line_of("sim"))
    for k in sim_cfg:
        if k != "lockstep":
            v.err(sim_cfg.line_of(k), f"sim: unknown key {k!r}{hint(k, ('lockstep',))}")
    ls = sim_cfg.get("lockstep", False)
    if not isinstance(ls, bool):
        v.err(sim_cfg.line_of("lockstep"), f"sim.lockstep: expected true or false, got {ls!r}")
        return False
    return ls


def _steps(ctx: Context, data: LDict, glob: list[str]) -> list[Step]:
    """``steps:``, each validated by its kind."""
    steps_raw = data.get("steps")
    if not isinstance(steps_raw, list) or not steps_raw:
        ctx.v.err(data.line_of("steps") if "steps" in data else data.line,
                  "steps: expected a non-empty list of steps")
        return []
    steps = []
    for i, item in enumerate(steps_raw, 1):
        line = steps_raw.lines[i - 1] if isinstance(steps_raw, LList) else 0
        step = _step(ctx, i, line, item, glob)
        if step is not None:
            steps.append(step)
    return steps


def _step(ctx: Context, i: int, line: int, item: Any, glob: list[str]) -> Step | None:
    """One ``kind: {settings}`` item (None if it is not one)."""
    v, where = ctx.v, f"steps[{i}]"
    if not isinstance(item, dict) or len(item) != 1:
        v.err(line, f"{where}: a step is a one-key mapping, kind: {{settings}} (kinds: "
                    f"{', '.join(STEP_KEYS)}), got {item!r}")
        return None
    kind, cfg = next(iter(item.items()))
    if kind not in KINDS:
        v.err(line, f"{where}: unknown step {kind!r}{hint(kind, STEP_KEYS)}; known: "
                    f"{', '.join(STEP_KEYS)}")
        return None
    if cfg is None:
        cfg = {}
    if not isinstance(cfg, dict):
        v.err(line, f"{where} ({kind}): expected a mapping of settings, got {cfg!r}")
        return None
    cfg = line_dict(cfg, line)
    where = f"{where} ({kind})"
    for key in cfg:
        if key not in STEP_KEYS[kind]:
            v.err(cfg.line_of(key), f"{where}: unknown key {key!r}{hint(key, STEP_KEYS[kind])}; "
                                    f"known: {', '.join(STEP_KEYS[kind])}")
    name = cfg.get("name")
    if name is not None and not isinstance(name, str):
        v.err(cfg.line_of("name"), f"{where}.name: expected a string, got {name!r}")
        name = None
    step = Step(index=i, kind=kind, name=name or "", line=line, cfg=cfg,
                overrides=glob + overrides(v, cfg, where))
    step.thresholds = thresholds(v, cfg, where, STEP_METRICS[kind])
    step.prepared = KINDS[kind].prepare(step, ctx, where)
    if not step.name and step.prepared is not None:
        step.name = step.prepared.default_name(step)
    return step


def _select(script: Script, select: list[str]) -> None:
    """``--steps``: the other steps are deselected; none matching is a problem."""
    chosen = [s for s in script.steps if any(_selected(s, sel) for sel in select)]
    if not chosen:
        raise ScriptError(script.path, [(0, f"--steps {','.join(select)}: no step matches (names: "
                                            + "; ".join(s.name for s in script.steps) + ")")])
    for s in script.steps:
        if s not in chosen:
            s.status, s.reason = "deselected", "not selected by --steps"


def _selected(step: Step, sel: str) -> bool:
    sel = sel.strip()
    if sel.isdigit():
        return step.index == int(sel)
    return sel.lower() in step.name.lower() or sel.lower() == step.kind
