"""The ``pumhil`` command line.

Exit codes, for every command (pumhil/exitcodes.py): 0 ok, 2 bad input (nothing moved), 3 safety
stop, 4 bus or node failure, 5 host failure (a full disk, a closed stdout), 130 operator stop.
"""

from __future__ import annotations

import argparse
import signal
import sys

from pumhil.exitcodes import (  # noqa: F401
    EXIT_BAD_INPUT,
    EXIT_BUS_FAILURE,
    EXIT_HOST_FAILURE,
    EXIT_OK,
    EXIT_OPERATOR_STOP,
    EXIT_SAFETY_STOP,
)


def add_bus_flags(p: argparse.ArgumentParser) -> None:
    """python-can's own bus flags (-i, -c, -b, --bus-kwargs, ...), as can.logger has them."""
    try:
        from can.cli import add_bus_arguments
    except ImportError:  # python-can < 4.5: the same flags by hand
        g = p.add_argument_group("bus arguments")
        g.add_argument("-i", "--interface", default=argparse.SUPPRESS)
        g.add_argument("-c", "--channel", default=argparse.SUPPRESS)
        g.add_argument("-b", "--bitrate", type=int, default=argparse.SUPPRESS)
        g.add_argument("--bus-kwargs", nargs="+", default=argparse.SUPPRESS,
                       type=lambda kv: tuple(kv.split("=", 1)))
    else:
        add_bus_arguments(p)


def add_sim_bus_flag(p: argparse.ArgumentParser) -> None:
    """``--sim-bus``: where ``--sim`` puts the simulated drives (pumhil/ops/simproc.py)."""
    p.add_argument("--sim-bus", choices=("hub", "socketcan"), default="hub",
                   help="--sim: the drives on the userspace bus (hub, the default) or on a "
                        "kernel CAN channel, -c (default vcan0), reached with python-can's "
                        "socketcan interface")


def _add_stage_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--stage", metavar="FILE", help="stage config (default: configs/stage.yaml)")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override a stage config value, e.g. --set controllers.feedback.beta.x=0.002")


def cmd_compare(args) -> int:
    from rich.console import Console

    from pumhil.offline import compare as cmp
    from pumhil.offline.tables import print_tables

    latency = None if args.latency_us is None else args.latency_us * 1e-6
    results = cmp.compare(args.experiment or None, args.stage, args.overrides, latency,
                          jobs=args.jobs, controllers=args.controller or None)
    doc = cmp.with_paper(results, args.stage, args.experiment)
    print_tables(doc, Console(width=max(160, Console().width)))
    if args.json:
        cmp.write_json(doc, args.json)
        print(f"wrote {args.json}")
    if args.markdown:
        from pathlib import Path

        from pumhil.offline.tables import markdown_tables

        Path(args.markdown).write_text(markdown_tables(doc))
        print(f"wrote {args.markdown}")
    if args.figures:
        from pumhil.ops.report import compare_figures

        made = compare_figures(doc, args.figures, args.stage, args.overrides, latency, jobs=args.jobs)
        n = sum(len(f) for f in made.values())
        print(f"wrote {n} figures and {args.figures}/summary.md")
    return EXIT_OK


def cmd_sweep(args) -> int:
    from pumhil.offline import sweep

    return sweep.main(args)


def cmd_run(args) -> int:
    from pumhil.ops import run

    # From the first line on: a stop signal while validating ends with exit 130 (nothing was
    # started), one after is a safe stop of the run (pumhil/ops/run/)
    signals = run.StopSignals().install()
    try:
        try:
            plan = run.prepare(args)  # every input validated: ConfigError -> exit 2, nothing sent
        except run.Interrupted as exc:
            print(f"pumhil: stopped ({exc}) before anything was started", file=sys.stderr)
            return EXIT_OPERATOR_STOP
        code = run.execute(plan, signals)
    finally:
        signals.restore()
    if not args.no_report and (plan.out_dir / "records.csv").exists():
        from pumhil.ops.report import report_run

        try:
            made = report_run(plan.out_dir)
            if not args.quiet:
                print(f"report: {made['summary']} ({len(made) - 1} figures)")
        except Exception as exc:  # noqa: BLE001 - the run is done; a report failure must not hide it
            print(f"pumhil: warning: no report ({type(exc).__name__}: {exc}); "
                  f"retry with `pumhil report {plan.out_dir}`", file=sys.stderr)
    return code


def cmd_report(args) -> int:
    from pumhil.ops import report

    return report.main(args)


def cmd_check(args) -> int:
    from pumhil.ops import check

    return check.main(args)


def cmd_latency(args) -> int:
    from pumhil.ops import latency

    return latency.main(args)


def cmd_sim(args) -> int:
    """``pumhil sim [firmware_sim flags]``: exec ``python -m firmware_sim`` (the one place the
    CLI touches the simulator, as a process)."""
    import os

    argv = [sys.executable, "-m", "firmware_sim", *args.sim_args]
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, argv)
    return EXIT_OK  # not reached


def _add_run_parser(sub) -> None:
    from pumhil.controllers import registry

    p = sub.add_parser(
        "run", help="one experiment at 1 kHz over the CAN bus (real stage, or --sim)",
        description="Run an experiment at 1 kHz over CAN and leave a run folder (records.csv, "
                    "metrics.json, trace.log, config.yaml, summary.txt). Without --sim the bus "
                    "comes from these flags, else the stage config's bus: section, else "
                    "python-can's own config (CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE).")
    p.add_argument("experiment", metavar="EXPERIMENT",
                   help="experiment file or name in configs/experiments (e.g. circle-10hz)")
    # no argparse choices: prepare() refuses an unknown name with a did-you-mean, exit 2
    p.add_argument("--controller", default=registry.DEFAULT, metavar="NAME",
                   help=f"controller: {', '.join(registry.names())} (default {registry.DEFAULT}; "
                        f"plugins: docs/controllers.md)")
    p.add_argument("--sim", action="store_true",
                   help="start the simulated drives (python -m firmware_sim) and run against them")
    add_sim_bus_flag(p)
    p.add_argument("--sim-fault", action="append", default=[], metavar="KIND[:KEY=VALUE,...]",
                   help="--sim: inject a fault in the simulator (repeatable), e.g. "
                        "drop:frame=tpdo,axis=x,at=1.0,count=3 or drive_fault:axis=y,at=0.5 "
                        "(firmware_sim/faults.py; times in s after the first SYNC)")
    p.add_argument("--sim-faults", metavar="FILE", help="--sim: a YAML list of simulator faults")
    p.add_argument("--host-fault", action="append", default=[], metavar="KIND[:KEY=VALUE,...]",
                   help="wrap the loop's bus in pumhil.ops.faultbus (repeatable), e.g. "
                        "send_error:after=2000,error=enobufs")
    p.add_argument("--lockstep", action="store_true",
                   help="simulator only: no sleeping, the simulator advances one period per SYNC")
    p.add_argument("--no-dashboard", action="store_true",
                   help="one plain progress line per second instead of the live dashboard "
                        "(the default when stdout is not a terminal)")
    p.add_argument("--out", metavar="DIR",
                   help="run folder (default runs/<UTC timestamp>-<experiment>-<controller>)")
    p.add_argument("--duration", type=float, metavar="S", help="stop the experiment after S s")
    p.add_argument("--no-report", action="store_true",
                   help="do not write the figures and summary.md at the end (pumhil report RUN_DIR later)")
    p.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)
    _add_stage_args(p)
    add_bus_flags(p)
    p.set_defaults(func=cmd_run)


def _add_report_check_parsers(sub) -> None:
    from pumhil.controllers import registry

    p = sub.add_parser("report", help="figures and summary.md of a run folder",
                       description="Figures (position, error, XY path, timing, adaptive estimates) and "
                                   "summary.md of a run folder; pumhil run writes them at the end.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run folder (records.csv, metrics.json, config.yaml)")
    p.add_argument("--out", metavar="DIR", help="write there instead of into RUN_DIR")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("check", help="is the machine, the bus and the stage ready for a run?",
                       description="Check python-can, kernel CAN, real-time privileges, the limits and "
                                   "the latency budget of the stage config, then open the bus, listen to "
                                   "every node's heartbeat and read each encoder once (never enables a "
                                   "drive). Exit 0 when nothing is an error.")
    p.add_argument("--sim", action="store_true", help="check against the simulated drives (started for it)")
    p.add_argument("--controller", default=registry.DEFAULT, choices=registry.names(), metavar="NAME",
                   help=f"controller whose gains the latency verdict is for: {', '.join(registry.names())} "
                        f"(default {registry.DEFAULT}; a plugin's is not modelled)")
    p.add_argument("--listen", type=float, default=1.0, metavar="S",
                   help="listen this long for heartbeats (default 1 s)")
    p.add_argument("--passive", action="store_true",
                   help="only listen: no NMT, no SYNC (skips the encoder reading of nodes not operational)")
    p.add_argument("--no-bus", action="store_true", help="machine and configuration checks only")
    p.add_argument("--json", metavar="FILE", help="also write the findings as JSON")
    _add_stage_args(p)
    add_bus_flags(p)
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("latency", help="can this PC hold 1 kHz? a bare periodic loop at the loop's settings",
                       description="Run a bare periodic loop with the loop's own settings (loop.cpu, "
                                   "scheduler, priority, spin) and report its wake-up lateness, the VM's "
                                   "steal time and the longest stall against the sample window and the "
                                   "drives' watchdog, with a verdict and the fix. Exit 0: ok, 4: not.")
    p.add_argument("--seconds", type=float, default=10.0, metavar="S", help="how long (default 10 s)")
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    _add_stage_args(p)
    p.set_defaults(func=cmd_latency)


def cmd_budget(args) -> int:
    from pumhil.offline import budget

    return budget.main(args)


def build_parser() -> argparse.ArgumentParser:
    from pumhil.controllers import registry
    from pumhil.offline.paper import CONTROLLER_NAMES

    parser = argparse.ArgumentParser(prog="pumhil", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("compare", help="the paper's experiments, every controller, simulated in-process; Tables 1-4")
    p.add_argument("--experiment", "-e", action="append", metavar="NAME",
                   help="only this experiment (repeatable; default: all in configs/experiments)")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.add_argument("--markdown", metavar="FILE", help="also write every cell as ours / paper (ratio) in markdown")
    p.add_argument("--latency-us", type=float, metavar="US",
                   help="sample-to-actuation latency (default: simulation.latency_s of the stage config)")
    p.add_argument("--jobs", "-j", type=int, default=2, help="parallel simulations (default 2)")
    p.add_argument("--figures", metavar="DIR",
                   help="also write figures per experiment (every controller overlaid) and DIR/summary.md")
    # no argparse choices: an unknown name gets a did-you-mean (exit 2), as in pumhil run
    p.add_argument("--controller", action="append", metavar="NAME",
                   help=f"only this controller (repeatable; any registered one: "
                        f"{', '.join(registry.names())}; default: the paper's "
                        f"{', '.join(CONTROLLER_NAMES)} and the experiment's variants)")
    _add_stage_args(p)
    p.set_defaults(func=cmd_compare)

    modelled = tuple(n for n in registry.names() if registry.info(n).family)
    p = sub.add_parser("budget", help="bus load and latency of one cycle, and whether the gains survive it")
    p.add_argument("--controller", choices=modelled, metavar="NAME",
                   help=f"only this controller: {', '.join(modelled)} (default: the paper's three)")
    p.add_argument("--bitrate", type=float, default=1_000_000, help="(arbitration) bit rate, bit/s")
    p.add_argument("--fd", action="store_true", help="CAN FD with bit-rate switch")
    p.add_argument("--data-bitrate", type=float, default=5_000_000, help="CAN FD data bit rate, bit/s")
    p.add_argument("--host-time-us", type=float, default=100.0, help="host time, last sample in to commands out")
    p.add_argument("--strict", action="store_true", help="exit 1 if any axis is unstable")
    _add_stage_args(p)
    p.set_defaults(func=cmd_budget)

    p = sub.add_parser("sweep-latency", help="stability and error against sample-to-actuation latency")
    p.add_argument("--experiment", "-e", default="circle-10hz", metavar="NAME")
    p.add_argument("--from-us", type=float, default=50.0)
    p.add_argument("--to-us", type=float, default=1000.0)
    p.add_argument("--step-us", type=float, default=50.0)
    p.add_argument("--delay-compensation", action="store_true",
                   help="also sweep with delay compensation set to the latency")
    p.add_argument("--markdown", metavar="FILE", help="write the table as markdown")
    p.add_argument("--plot", metavar="PNG", help="write the curve as a PNG")
    p.add_argument("--truth-set", metavar="KEY=VALUE", action="append", default=[],
                   help="change the simulated stage, e.g. plant.x.b0_factor=1.0 (the nominal gain)")
    p.add_argument("--jobs", "-j", type=int, default=2)
    _add_stage_args(p)
    p.set_defaults(func=cmd_sweep)

    _add_run_parser(sub)
    _add_report_check_parsers(sub)
    from pumhil.ops.accept import add_parser as add_accept_parser

    p = add_accept_parser(sub)  # the bus flags are the CLI's: accept never imports the CLI
    add_sim_bus_flag(p)
    add_bus_flags(p)

    p = sub.add_parser("sim", help="the simulated drives on a userspace CAN bus (python -m firmware_sim)",
                       add_help=False, prefix_chars="\0")
    p.add_argument("sim_args", nargs=argparse.REMAINDER, help="flags of python -m firmware_sim")
    p.set_defaults(func=cmd_sim)
    return parser


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: list[str] | None = None) -> int:
    # From the first line on, every stop signal ends a command cleanly (exit 130): until a
    # command installs its own handlers (pumhil run's safe stop), as Ctrl-C does by default.
    # The imports come after, so that a signal while they load is caught too.
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
        signal.signal(sig, _interrupt)
    try:
        from pumhil.config.schema import ConfigError

        args = build_parser().parse_args(argv)
        try:
            return int(args.func(args))
        except ConfigError as exc:
            print(f"pumhil: error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return EXIT_OPERATOR_STOP


if __name__ == "__main__":
    sys.exit(main())
