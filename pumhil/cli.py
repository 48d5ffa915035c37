"""The ``pumhil`` command line.

Exit codes, for every command (pumhil/exitcodes.py): 0 ok, 2 bad input (nothing moved), 3 safety
stop, 4 bus or node failure, 5 host failure (a full disk, a closed stdout), 130 operator stop.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import Any

from pumhil.exitcodes import (  # noqa: F401
    EXIT_BAD_INPUT,
    EXIT_BUS_FAILURE,
    EXIT_HOST_FAILURE,
    EXIT_OK,
    EXIT_OPERATOR_STOP,
    EXIT_SAFETY_STOP,
)

DESCRIPTION = (
    "Hardware-in-the-loop motion control of a 2-axis piezo stage over CAN: the adaptive "
    "sliding-mode controller (ASMC) of Ming et al., Mechatronics 2021, and the paper's PID and "
    "SMC-ESO baselines at 1 kHz. Run an experiment on the stage or the simulated drives (run), "
    "check a machine and a bus before (check, latency, budget), look at a run folder (report), "
    "accept a stage (accept), and reproduce the paper's experiments offline (compare, "
    "sweep-latency).")
EPILOG = ("exit codes (every command): 0 ok, 2 bad input (nothing was sent), 3 safety stop, "
          "4 bus or node failure, 5 host failure, 130 stopped by the operator. "
          "`pumhil COMMAND --help` for a command's flags.")
LOG_LEVELS = ("debug", "info", "warning", "error")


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


def add_log_flags(p: argparse.ArgumentParser, top: bool = False) -> None:
    """``-v``/``--log-level``: python logging of pumhil and python-can (default warning). On
    the top-level parser with defaults, on each command without (either place works)."""
    g = p.add_argument_group("logging")
    default: dict[str, Any] = {} if top else {"default": argparse.SUPPRESS}
    level_default: dict[str, Any] = {"default": "warning"} if top else default
    if "-v" not in p._option_string_actions:  # noqa: SLF001 - a command's own -v wins
        g.add_argument("-v", "--verbose", action="count", help="log more of pumhil and python-can: "
                       "-v info, -vv debug (on stderr)", **({"default": 0} if top else default))
    if "--log-level" not in p._option_string_actions:  # noqa: SLF001
        g.add_argument("--log-level", type=str.lower, choices=LOG_LEVELS, metavar="LEVEL",
                       help=f"log level of pumhil and python-can: {', '.join(LOG_LEVELS)} "
                            f"(default warning)", **level_default)


def configure_logging(args: argparse.Namespace) -> int:
    """Set pumhil's and python-can's loggers from ``-v``/``--log-level`` (the more verbose
    of the two); returns the level."""
    named = getattr(logging, str(getattr(args, "log_level", "warning")).upper())
    verbose = int(getattr(args, "verbose", 0) or 0)
    level = min(named, logging.DEBUG if verbose >= 2 else logging.INFO) if verbose else named
    logging.basicConfig(format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    for name in ("pumhil", "can"):
        logging.getLogger(name).setLevel(level)
    return level


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pumhil")
    except PackageNotFoundError:  # a checkout that was never installed
        return "unknown (not installed)"


def parse_latency_us(text: str) -> float | tuple[float, float]:
    """``--latency-us``: ``L`` for both axes or ``LX,LY`` per axis, µs."""
    parts = [x.strip() for x in text.split(",")]
    try:
        vals = [float(x) for x in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected US or X_US,Y_US (µs), got {text!r}") from None
    if len(vals) == 1:
        return vals[0]
    if len(vals) == 2:
        return vals[0], vals[1]
    raise argparse.ArgumentTypeError(f"expected one latency or two (X,Y), got {text!r}")


def _add_stage_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--stage", metavar="FILE", help="stage config (default: configs/stage.yaml)")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override a stage config value, e.g. --set controllers.feedback.beta.x=0.002")


def cmd_compare(args) -> int:
    from rich.console import Console

    from pumhil.config.schema import ConfigError
    from pumhil.offline import compare as cmp
    from pumhil.offline.progress import Reporter
    from pumhil.offline.tables import print_tables

    lat_us = args.latency_us
    latency: float | tuple[float, float] | None
    if lat_us is None:
        latency = None
    elif isinstance(lat_us, tuple):
        latency = (lat_us[0] * 1e-6, lat_us[1] * 1e-6)
    else:
        latency = lat_us * 1e-6
    if isinstance(latency, tuple) and latency[0] == latency[1]:
        latency = latency[0]
    if args.figures and (args.bus_model or isinstance(latency, tuple)):
        raise ConfigError("--figures", args.figures, "the figures are simulated at one latency for "
                          "both axes: not with --bus-model or two --latency-us values")
    with Reporter("compare") as progress:
        results = cmp.compare(args.experiment or None, args.stage, args.overrides, latency,
                              jobs=args.jobs, controllers=args.controller or None,
                              bus_model=args.bus_model, progress=progress)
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

        assert not isinstance(latency, tuple)  # refused with --figures above
        with Reporter("figures") as progress:  # the figures re-simulate every run
            made = compare_figures(doc, args.figures, args.stage, args.overrides, latency,
                                   jobs=args.jobs, progress=progress)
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
        warning = duration_warning(plan.experiment, plan.duration_s)
        if warning:
            print(f"pumhil: warning: {warning}", file=sys.stderr, flush=True)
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


def duration_warning(exp, duration_s: float | None) -> str | None:
    """``--duration S`` that ends the experiment before its evaluation window starts: the
    metrics of eq (33) would be empty. One line with the window's start and the fix."""
    start = exp.evaluation.start_s
    if duration_s is None or duration_s > start:
        return None
    return (f"--duration {duration_s:g} s ends {exp.name} before its evaluation window starts "
            f"(evaluation.start_s = {start:g} s): metrics.json will have no tracking errors; "
            f"give --duration more than {start:g} s (the whole experiment is "
            f"{exp.duration_s:g} s) to have them")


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


def cmd_identify(args) -> int:
    from pumhil.ops import identify

    return identify.main(args)


def _add_identify_parser(sub) -> None:
    p = sub.add_parser(
        "identify", help="identify each axis' model (b0, a1, a0, friction, dead zone) through the loop",
        description="Per axis, a low-bandwidth PID hold with a multisine on the command, through the real "
                    "loop with the safety supervisor on (configs/identification/default.yaml; checked "
                    "before anything moves); then the fit of eq (1) with Coulomb friction and dead zone, "
                    "its intervals and its validation on a held-out segment. Writes DIR (model.yaml, "
                    "identification.json, summary.md, Bode, time-domain and residual figures) and prints "
                    "the model in the stage config's format.")
    p.add_argument("--spec", metavar="FILE", help="identification experiment (default "
                   "configs/identification/default.yaml)")
    p.add_argument("--spec-set", metavar="KEY=VALUE", action="append", default=[],
                   help="override a value of the spec, e.g. --spec-set x.peak_v=5")
    p.add_argument("--axes", nargs="+", choices=("x", "y"), default=["x", "y"], help="axes to identify")
    p.add_argument("--out", metavar="DIR", required=True, help="report folder (new)")
    p.add_argument("--write", metavar="FILE", help="also write the stage file with the identified model")
    p.add_argument("--latency-us", type=parse_latency_us, metavar="US[,US]",
                   help="sample-to-actuation latency the fit takes out (default: the bus model of the stage)")
    p.add_argument("--sim", action="store_true", help="against the simulated drives (started per run)")
    p.add_argument("--lockstep", action="store_true", help="--sim: the simulator advances one period per SYNC")
    p.add_argument("--sim-fault", action="append", default=[], metavar="KIND[:KEY=VALUE,...]",
                   help="--sim: inject a fault in each axis' run, as pumhil run's (e.g. "
                        "drop:frame=tpdo,at=8.0,count=2: a lost sample, left out of the fit)")
    add_sim_bus_flag(p)
    _add_stage_args(p)
    add_bus_flags(p)
    p.set_defaults(func=cmd_identify)


def cmd_tune(args) -> int:
    from pumhil.offline import tune

    return tune.main(args)


def _add_tune_parser(sub) -> None:
    from pumhil.controllers import registry

    modelled = tuple(n for n in registry.names() if registry.info(n).family)
    p = sub.add_parser(
        "tune", help="gains for an identified model and the bus's latency (exact check, then compare)",
        description="The largest feedback bandwidth per axis the exact sampled-loop check proves stable on "
                    "MODEL at the bus's latency, then among shares of it (and ASMC's friction rates or "
                    "SMC-ESO's observer bandwidth) the lowest RMS error of the target experiment, simulated "
                    "on the identified stage over the bus model; each experiment's predicted errors; the "
                    "gains in the stage config's format.")
    p.add_argument("model", metavar="MODEL", help="stage file with the identified model (pumhil identify's "
                   "DIR/stage.yaml; its identification.json beside it gives the friction)")
    p.add_argument("--controller", required=True, choices=modelled, metavar="NAME",
                   help=f"controller: {', '.join(modelled)}")
    p.add_argument("--identification", metavar="FILE", help="identification.json (default: beside MODEL)")
    p.add_argument("--target", default="circle-10hz", metavar="EXPERIMENT",
                   help="the experiment whose RMS error picks the gains (default circle-10hz)")
    p.add_argument("--experiment", "-e", action="append", metavar="NAME",
                   help="predict only this experiment (repeatable; default: the paper's)")
    p.add_argument("--latency-us", type=parse_latency_us, metavar="US[,US]",
                   help="the bus's latency, e.g. measured (default: the stage's bus model)")
    p.add_argument("--write", metavar="FILE", help="write MODEL with the chosen gains")
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
                   help="override a value of MODEL")
    p.set_defaults(func=cmd_tune)


def cmd_budget(args) -> int:
    from pumhil.offline import budget

    return budget.main(args)


def build_parser() -> argparse.ArgumentParser:
    from pumhil.controllers import registry
    from pumhil.offline.paper import CONTROLLER_NAMES

    parser = argparse.ArgumentParser(prog="pumhil", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    add_log_flags(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "compare", help="the paper's experiments, every controller, simulated in-process; Tables 1-4",
        description="Simulate the paper's experiments (section 5) with every controller on the "
                    "simulated stage, in-process (no bus), and print tables shaped like the "
                    "paper's Tables 1 to 4, each cell ours (paper) in µm; experiments outside "
                    "them (e.g. -e configs/examples/csv-path.yaml) in a table of ours. The ranking "
                    "ASMC < SMC-ESO < PID is checked on the numbers shown. The latency is the "
                    "stage config's simulation.latency_s (50 µs: the paper's dSPACE rig), or "
                    "--latency-us, or --bus-model for a run over our CAN bus.")
    p.add_argument("--experiment", "-e", action="append", metavar="NAME",
                   help="only this experiment (repeatable; default: all in configs/experiments)")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.add_argument("--markdown", metavar="FILE", help="also write every cell as ours / paper (ratio) in markdown")
    p.add_argument("--latency-us", type=parse_latency_us, metavar="US[,US]",
                   help="sample-to-actuation latency in µs, one for both axes or X,Y per axis, "
                        "e.g. 565,660 (default: simulation.latency_s of the stage config)")
    p.add_argument("--bus-model", action="store_true",
                   help="model a `pumhil run --sim --lockstep` over the CAN bus exactly: the loop's "
                        "control step (enable sequence, lead-in, supervisor, 1 mV commands), each "
                        "axis' command at its own latency from the stage's bit rate and "
                        "loop.host_time_s (compare.BusLockstep)")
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
    p = sub.add_parser(
        "budget", help="bus load and latency of one cycle, and whether the gains survive it",
        description="The worst-case bus time and load of one 1 kHz cycle (SYNC, both TPDOs, both "
                    "RPDOs, heartbeats) on classic CAN or CAN FD, each axis' sample-to-actuation "
                    "latency, and per controller whether the configured gains stay stable with it "
                    "(an exact check of the sampled loop on the host's nominal model).")
    p.add_argument("--controller", choices=modelled, metavar="NAME",
                   help=f"only this controller: {', '.join(modelled)} (default: the paper's three)")
    p.add_argument("--bitrate", type=float, default=1_000_000, help="(arbitration) bit rate, bit/s")
    p.add_argument("--fd", action="store_true", help="CAN FD with bit-rate switch")
    p.add_argument("--data-bitrate", type=float, default=5_000_000, help="CAN FD data bit rate, bit/s")
    p.add_argument("--host-time-us", type=float, default=None,
                   help="host time, last sample in to commands out (default: the stage's loop.host_time_s)")
    p.add_argument("--strict", action="store_true", help="exit 1 if any axis is unstable")
    _add_stage_args(p)
    p.set_defaults(func=cmd_budget)

    p = sub.add_parser(
        "sweep-latency", help="stability and error against sample-to-actuation latency",
        description="Simulate one experiment with each of the paper's controllers at every "
                    "latency from --from-us to --to-us and print a markdown table of the X / Y "
                    "RMS errors, unstable where the loop diverged, and the largest stable latency "
                    "per controller (docs/latency-sweep.md: the 10 Hz circle).")
    p.add_argument("--experiment", "-e", default="circle-10hz", metavar="NAME",
                   help="experiment name or file (default circle-10hz, the fastest reference)")
    p.add_argument("--from-us", type=float, default=50.0, metavar="US",
                   help="first latency, µs (default 50)")
    p.add_argument("--to-us", type=float, default=1000.0, metavar="US",
                   help="last latency, µs, at most one period (default 1000)")
    p.add_argument("--step-us", type=float, default=50.0, metavar="US",
                   help="latency step, µs (default 50)")
    p.add_argument("--delay-compensation", action="store_true",
                   help="also sweep with delay compensation set to the latency")
    p.add_argument("--markdown", metavar="FILE", help="write the table as markdown")
    p.add_argument("--plot", metavar="PNG", help="write the curve as a PNG")
    p.add_argument("--truth-set", metavar="KEY=VALUE", action="append", default=[],
                   help="change the simulated stage, e.g. plant.x.b0_factor=1.0 (the nominal gain)")
    p.add_argument("--jobs", "-j", type=int, default=2, help="parallel simulations (default 2)")
    _add_stage_args(p)
    p.set_defaults(func=cmd_sweep)
    from pumhil.offline.campaign.cli import add_parser as add_campaign_parser

    _add_stage_args(add_campaign_parser(sub))  # pumhil campaign SPEC.yaml (issue 15)

    _add_run_parser(sub)
    _add_identify_parser(sub)
    _add_tune_parser(sub)
    _add_report_check_parsers(sub)
    from pumhil.ops.accept import add_parser as add_accept_parser

    p = add_accept_parser(sub)  # the bus flags are the CLI's: accept never imports the CLI
    add_sim_bus_flag(p)
    add_bus_flags(p)

    p = sub.add_parser("sim", help="the simulated drives on a userspace CAN bus (python -m firmware_sim)",
                       add_help=False, prefix_chars="\0")
    p.add_argument("sim_args", nargs=argparse.REMAINDER, help="flags of python -m firmware_sim")
    p.set_defaults(func=cmd_sim)
    for name, command in sub.choices.items():
        if name != "sim":  # sim passes every flag on to firmware_sim
            add_log_flags(command)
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
        configure_logging(args)
        try:
            return int(args.func(args))
        except ConfigError as exc:
            # a bad input (exit 2), or a bus that does not open (kernelcan.BusUnavailable: 4)
            print(f"pumhil: error: {exc}", file=sys.stderr)
            return int(getattr(exc, "exit_code", EXIT_BAD_INPUT))
    except KeyboardInterrupt:
        return EXIT_OPERATOR_STOP


if __name__ == "__main__":
    sys.exit(main())
