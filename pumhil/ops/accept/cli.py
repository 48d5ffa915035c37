"""``pumhil accept``'s command line: the parser, and main from the script to its reports."""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import sys
import time
from pathlib import Path
from typing import Any

from pumhil.config.schema import ConfigError
from pumhil.exitcodes import EXIT_BAD_INPUT, EXIT_BUS_FAILURE, EXIT_OK
from pumhil.ops.accept.junit import write_junit
from pumhil.ops.accept.model import Script, ScriptError
from pumhil.ops.accept.render import render
from pumhil.ops.accept.runner import run_script
from pumhil.ops.accept.script import load_script

__all__ = ["add_parser", "main"]

#: the flags of the bus (pumhil.cli's bus flags) a run takes over from the command line
BUS_FLAGS = ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "bus_kwargs",
             "sim_bus")


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """``pumhil accept``'s parser; the caller adds the bus flags (pumhil/cli.py has them)."""
    p: argparse.ArgumentParser = sub.add_parser(
        "accept", help="scripted acceptance tests: steps and checks with thresholds",
        description="Run an acceptance script (configs/acceptance/*.yaml): every step's checks, "
                    "measured value against threshold, a table and optionally JUnit XML. The "
                    "script is validated before anything moves. Exit 0 all passed, 1 a step "
                    "failed, 2 bad script, 4 bus failure (a bus that does not open too: "
                    "--junit then has its error), 130 operator stop.")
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
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    """``pumhil accept``: validate, check the bus, run the steps, report (README, "Acceptance
    tests")."""
    script = _load(args)
    if isinstance(script, int):
        return script
    bus_args = argparse.Namespace(**{k: getattr(args, k) for k in BUS_FLAGS if k in vars(args)})
    if not args.sim:
        failure = _bus_failure(script, bus_args)
        if failure is not None:  # nothing was run: said why, and JUnit says so to CI
            code, why = failure
            print(f"pumhil accept: error: {why}", file=sys.stderr)
            if code == EXIT_BUS_FAILURE and args.junit and not args.check:
                for s in script.steps:
                    if s.status != "deselected":
                        s.status, s.reason = "not run", "the bus did not open"
                write_junit(script, args.junit, 0.0, bus_error=why)
                print(f"wrote {args.junit}")
            print(f"pumhil accept: {script.path}: nothing was run (exit {code})", file=sys.stderr)
            return code
    n = sum(s.status != "deselected" for s in script.steps)
    if args.check:
        print(f"pumhil accept: {script.path}: {n} step(s) valid")
        return EXIT_OK
    out = Path(args.out) if args.out else _default_out(script)
    out.mkdir(parents=True, exist_ok=True)
    mode = ("simulator, lockstep" if script.lockstep else "simulator") if args.sim else "bus"
    print(f"pumhil accept: {script.path} ({n} steps, {mode}), folder {out}", flush=True)
    t0 = time.monotonic()
    code = run_script(script, sim=args.sim, bus_args=bus_args, out_dir=out,
                      say=lambda s: print(s, flush=True))
    seconds = time.monotonic() - t0
    _report(script, code, seconds, out, args.junit)
    return code


def _load(args: argparse.Namespace) -> Script | int:
    """The validated script, or (its problems printed) the exit code."""
    select = [s for s in args.steps.split(",") if s.strip()] if args.steps else None
    try:
        return load_script(args.script, sim=args.sim, stage_path=args.stage,
                           overrides=args.overrides, lockstep=args.lockstep, select=select)
    except ScriptError as exc:
        for line, msg in exc.problems:
            where = f"{exc.path}:{line}" if line else exc.path
            print(f"pumhil accept: error: {where}: {msg}", file=sys.stderr)
        print(f"pumhil accept: {len(exc.problems)} problem(s) in the script; nothing was run",
              file=sys.stderr)
        return EXIT_BAD_INPUT


def _bus_failure(script: Script, bus_args: argparse.Namespace) -> tuple[int, str] | None:
    """The bus is checked before anything moves: None when it opens, else the exit code and
    why - a bus setting that does not validate is a bad input (2), a bus that does not open
    (nothing at that address, no such channel, a kernel without CAN and its fix) a bus
    failure (4), as ``pumhil check`` has it."""
    from pumhil.ops.run import bus_source, probe_bus, resolve_bus_kwargs

    st = next((s.prepared.stage for s in script.steps if s.prepared is not None), None)
    if st is None:
        return None
    ns = argparse.Namespace(**vars(bus_args), stage=script.stage_path)
    try:
        kwargs = resolve_bus_kwargs(st, ns)
    except ConfigError as exc:
        return int(getattr(exc, "exit_code", EXIT_BAD_INPUT)), str(exc)
    try:
        probe_bus(kwargs, bus_source(st, ns))
    except ConfigError as exc:
        return EXIT_BUS_FAILURE, str(exc)
    return None


def _default_out(script: Script) -> Path:
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"accept-{stamp}-{Path(script.path).stem}"


def _report(script: Script, code: int, seconds: float, out: Path, junit: str | None) -> None:
    """The table on stdout, accept.json in the folder, and the JUnit XML if asked for."""
    from rich.console import Console

    console = Console(width=max(120, Console().width))
    render(script, console, code)
    doc = {"script": script.path, "exit_code": code, "seconds": round(seconds, 2),
           "steps": [{"index": s.index, "kind": s.kind, "name": s.name, "status": s.status,
                      "reason": s.reason, "seconds": round(s.seconds, 2), "run_dirs": s.run_dirs,
                      "checks": [dataclasses.asdict(c) for c in s.checks]}
                     for s in script.steps]}
    (out / "accept.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    if junit:
        write_junit(script, junit, seconds)
        print(f"wrote {junit}")
