"""Executing a script's steps: one pumhil run at a time, shared between the steps that need
the same run (an experiment step and the compare steps over the same experiment).

Each run goes through :func:`pumhil.ops.run.prepare` and :func:`pumhil.ops.run.execute`, the
code of ``pumhil run``: the loop in a process of its own (and with ``--sim`` a simulator of
its own), a complete run folder under ``--out``. In-process rather than ``pumhil run`` as a
subprocess because the script is validated into the very plans that are executed (validation
and execution cannot disagree), each run saves an interpreter start and the imports (about
1 s, a third of a short lockstep run), and a step's fault injection and lowered limits are
passed as values instead of command lines. A run's crash cannot take the runner with it:
``execute`` turns whatever ended the loop into an exit code and a metrics.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pumhil.config import Experiment, StageConfig
from pumhil.config.schema import ConfigError
from pumhil.exitcodes import EXIT_BAD_INPUT, EXIT_BUS_FAILURE, EXIT_FAILED, EXIT_OK, EXIT_OPERATOR_STOP
from pumhil.ops.accept.model import Script, Step
from pumhil.rt.osrt import start_without_stop_signals

__all__ = ["Runner", "RunResult", "BusFailure", "OperatorStop", "run_script"]

Say = Callable[[str], None]


class BusFailure(Exception):
    """The bus could not be used: the step is an error and the rest is not run."""


class OperatorStop(Exception):
    """The operator stopped a run (or the runner): the rest is not run."""


@dataclass
class RunResult:
    """One pumhil run: its exit code, folder, metrics.json and wall time."""

    exit_code: int
    out: Path
    metrics: dict[str, Any]
    seconds: float


def _slug(s: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in s)[:60].strip("-")


class Runner:
    """Runs the steps of one script against the simulator or a bus."""

    def __init__(self, script: Script, *, sim: bool, bus_args: argparse.Namespace,
                 out_dir: Path, say: Say = print):
        self.script = script
        self.sim = sim
        self.bus_args = bus_args
        self.out = out_dir
        self.say = say
        self.cache: dict[tuple[Any, ...], RunResult] = {}

    def execute(self, step: Step) -> None:
        """Run one step; passed if every check passed, unless the step said otherwise."""
        assert step.prepared is not None  # a script with problems is never run
        t0 = time.monotonic()
        try:
            step.prepared.run(self, step)
            if step.status == "not run":
                step.status = "passed" if all(c.passed for c in step.checks) else "failed"
        except BusFailure as exc:
            step.status, step.reason = "error", str(exc)
            raise
        finally:
            step.seconds = time.monotonic() - t0

    def run(self, step: Step, stage: StageConfig, experiment: Experiment, controller: str, *,
            duration: float | None = None, sim_faults: tuple[str, ...] = (), cache: bool = False,
            tag: str = "", during: Callable[[], None] | None = None,
            expect_stop: tuple[str, ...] = ()) -> RunResult:
        """One pumhil run of ``experiment`` for ``step`` (``during``: a thread alongside it).
        With ``cache``, a run already made with the same settings is reused. ``expect_stop``:
        the stop reasons the step causes on purpose (not printed as a fault; any other is)."""
        key = (experiment.source, controller, tuple(step.overrides), duration,
               self.script.lockstep) if cache else None
        if key is not None and key in self.cache:
            return self.cache[key]
        out = self._folder(step, tag or f"{experiment.name}-{controller}")
        plan = dataclasses.replace(self._plan(step, stage, experiment, controller, duration,
                                              sim_faults, out), expected_stops=expect_stop)
        t0 = time.monotonic()
        code = self._execute(plan, during)
        res = RunResult(code, out, _metrics(out), time.monotonic() - t0)
        step.run_dirs.append(str(out))
        if code == EXIT_OPERATOR_STOP and step.kind != "stop":
            raise OperatorStop
        if key is not None and code == 0:
            self.cache[key] = res
        return res

    def _folder(self, step: Step, label: str) -> Path:
        out = self.out / f"{step.index:02d}-{step.kind}-{_slug(label)}"
        k = 2
        while out.exists():
            out = self.out / f"{step.index:02d}-{step.kind}-{_slug(label)}-{k}"
            k += 1
        return out

    def _plan(self, step: Step, stage: StageConfig, experiment: Experiment, controller: str,
              duration: float | None, sim_faults: tuple[str, ...], out: Path) -> Any:
        """The run's plan, as ``pumhil run`` would make it from its flags."""
        from pumhil.ops import run as run_mod  # heavy, and `pumhil accept` is in every parser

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
        return dataclasses.replace(plan, stage=stage, experiment=experiment)

    def _execute(self, plan: Any, during: Callable[[], None] | None) -> int:
        from pumhil.ops import run as run_mod

        timer = None
        if during is not None:
            timer = threading.Thread(target=during, daemon=True)
            start_without_stop_signals(timer)
        code = run_mod.execute(plan)
        if timer is not None:
            timer.join(5.0)
        return code


def _metrics(out: Path) -> dict[str, Any]:
    """The run's metrics.json ({} if it wrote none)."""
    try:
        m = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return {}
    return m if isinstance(m, dict) else {}


def run_script(script: Script, *, sim: bool, bus_args: argparse.Namespace, out_dir: Path,
               say: Say = print) -> int:
    """Run every selected step in order; the script's exit code (pumhil/exitcodes.py)."""
    runner = Runner(script, sim=sim, bus_args=bus_args, out_dir=out_dir, say=say)
    code = EXIT_OK
    todo = [s for s in script.steps if s.status != "deselected"]
    for i, step in enumerate(todo):
        say(f"[{step.index:02d}] {step.kind}: {step.name} ...")
        stop = _run_step(runner, step, say)
        if stop is not None:
            code, why = stop
            for rest in todo[i + 1:]:
                rest.status, rest.reason = "not run", why
            break
        if step.status == "failed" and code == EXIT_OK:
            code = EXIT_FAILED
    return code


def _run_step(runner: Runner, step: Step, say: Say) -> tuple[int, str] | None:
    """One step and its verdict line; ``(exit code, why the rest is not run)`` if the script
    ends here."""
    try:
        runner.execute(step)
    except BusFailure:
        say(f"[{step.index:02d}] ERROR {step.reason}")
        return EXIT_BUS_FAILURE, "after a bus failure"
    except (OperatorStop, KeyboardInterrupt):
        step.status, step.reason = "error", "stopped by the operator"
        return EXIT_OPERATOR_STOP, "stopped by the operator"
    except ConfigError as exc:  # the bus settings (never the script: validated)
        step.status, step.reason = "error", str(exc)
        return EXIT_BAD_INPUT, "after an error"
    failed = [c.message() for c in step.checks if not c.passed]
    say(f"[{step.index:02d}] {step.status.upper()} ({step.seconds:.1f} s)"
        + (f": {step.reason}" if step.reason else "")
        + (f": {'; '.join(failed)}" if failed else ""))
    return None
