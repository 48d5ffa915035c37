"""The command line says what it is and what it does (issue 14): --version, the descriptions
and every flag's help through ``--help``, -v/--log-level, compare's latency flags, the warning
of a --duration without metrics, experiment names' did-you-mean, a kernel without CAN in the
same words and exit code from run and check, and README commands that write no tracked file."""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
from importlib.metadata import version

import pytest
from procs import ROOT, env

from pumhil.cli import EPILOG, build_parser, configure_logging, duration_warning, parse_latency_us
from pumhil.ops.kernelcan import kernel_can_problem

NO_KERNEL_CAN = kernel_can_problem()


def pumhil(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pumhil", *args], cwd=ROOT, env=env(),
                          capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def commands() -> dict[str, argparse.ArgumentParser]:
    return dict(build_parser()._subparsers._group_actions[0].choices)  # noqa: SLF001


def test_version_is_the_package_s():
    r = pumhil("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"pumhil {version('pumhil')}"


def test_the_top_level_help_says_what_pumhil_is():
    r = pumhil("--help")
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    assert "The ``pumhil`` command line" not in text
    assert "Hardware-in-the-loop motion control of a 2-axis piezo stage over CAN" in text
    assert " ".join(EPILOG.split()) in text and "--version" in text and "--log-level" in text


@pytest.mark.parametrize("name", ["compare", "budget", "sweep-latency"])
def test_these_commands_have_a_description(name):
    r = pumhil(name, "--help")
    assert r.returncode == 0
    usage_end = r.stdout.index("\n\n")
    description = r.stdout[usage_end:].split("options:")[0].strip()
    assert len(description) > 80, r.stdout


def test_every_flag_of_every_command_has_help():
    missing = [f"{name} {a.option_strings or a.dest}" for name, p in commands().items()
               for a in p._actions if a.help is None]  # noqa: SLF001
    assert not missing
    r = pumhil("sweep-latency", "--help")
    for flag, words in (("--from-us", "first latency"), ("--to-us", "last latency"),
                        ("--step-us", "latency step"), ("--jobs", "parallel simulations"),
                        ("--experiment", "experiment name or file")):
        assert flag in r.stdout and words in r.stdout, flag


def test_log_flags_on_top_and_on_each_command():
    parser = build_parser()
    for argv, level in ((["compare"], logging.WARNING), (["-v", "compare"], logging.INFO),
                        (["compare", "-vv"], logging.DEBUG), (["--log-level", "error", "check"], logging.ERROR),
                        (["run", "circle-10hz", "--log-level", "DEBUG"], logging.DEBUG)):
        assert configure_logging(parser.parse_args(argv)) == level, argv
        assert logging.getLogger("can").level == logging.getLogger("pumhil").level == level
    for name, p in commands().items():
        if name != "sim":  # every flag goes on to firmware_sim
            assert {"-v", "--log-level"} <= set(p._option_string_actions), name  # noqa: SLF001
    logging.getLogger("can").setLevel(logging.NOTSET)
    logging.getLogger("pumhil").setLevel(logging.NOTSET)


def test_latency_us_takes_one_or_one_per_axis():
    assert parse_latency_us("50") == 50.0
    assert parse_latency_us("565, 660") == (565.0, 660.0)
    for bad in ("x", "1,2,3"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_latency_us(bad)
    r = pumhil("compare", "-e", "circle-1hz", "--latency-us", "500,1200")
    assert r.returncode == 2 and "--latency-us: 1200" in r.stderr and "1000 µs" in r.stderr
    r = pumhil("compare", "-e", "circle-1hz", "--bus-model", "--latency-us", "50")
    assert r.returncode == 2 and "not both" in r.stderr


@pytest.mark.timeout(180)
def test_compare_per_axis_latency_and_the_bus_model_are_what_simulate_gives(tmp_path):
    from pumhil.config import load_experiment, load_stage
    from pumhil.offline.compare import BusLockstep, simulate
    from pumhil.protocol.timing import lockstep_latency_s

    stage = load_stage()
    exp = load_experiment("circle-1hz", stage.limits)
    lat = lockstep_latency_s(stage)
    assert BusLockstep.for_stage(stage).latency_us == (round(lat[0] * 1e6), round(lat[1] * 1e6))
    for flags, kwargs in ((["--bus-model"], {"bus": BusLockstep.for_stage(stage)}),
                          (["--latency-us", "565,660"], {"latency_s": (565e-6, 660e-6)})):
        out = tmp_path / "cmp.json"
        r = pumhil("compare", "-e", "circle-1hz", "--controller", "asmc", *flags, "--json", str(out), "-j", "1")
        assert r.returncode == 0, r.stderr
        got = json.loads(out.read_text())["circle-1hz"]["asmc"]
        ref = simulate(exp, "asmc", stage, **kwargs).metrics
        assert got["x"]["rms_um"] == pytest.approx(ref["x"]["rms_um"], rel=1e-12), flags
        assert got["ae_um"] == pytest.approx(ref["ae_um"], rel=1e-12), flags
        # progress on stderr, one line per simulation off a terminal; stdout keeps the tables
        assert "compare: 1 to do" in r.stderr and "compare: 1/1 circle-1hz asmc" in r.stderr
        assert "compare:" not in r.stdout and "Table 1" in r.stdout


def test_a_duration_before_the_evaluation_window_is_warned_of():
    from pumhil.config import load_experiment

    exp = load_experiment("circle-10hz")
    text = duration_warning(exp, 2.0)
    assert text is not None and "\n" not in text
    assert "evaluation.start_s = 2 s" in text and "--duration more than 2 s" in text
    assert duration_warning(exp, 3.0) is None and duration_warning(exp, None) is None


@pytest.mark.timeout(120)
def test_run_warns_before_it_starts(tmp_path):
    r = pumhil("run", "circle-10hz", "--sim", "--lockstep", "--duration", "0.3", "--no-dashboard",
               "--no-report", "--out", str(tmp_path / "run"))
    assert r.returncode == 0, r.stderr
    first = r.stderr.splitlines()[0]
    assert first.startswith("pumhil: warning: --duration 0.3 s ends circle-10hz before its "
                            "evaluation window starts"), r.stderr
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["x"]["rms_um"] is None


def test_an_unknown_experiment_gets_a_did_you_mean():
    for args in (("run", "circle-10hzz", "--sim"), ("compare", "-e", "Circle-10Hz"),
                 ("sweep-latency", "-e", "circle-10hzz")):
        r = pumhil(*args)
        assert r.returncode == 2, args
        assert "did you mean 'circle-10hz'?" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = pumhil("compare", "-e", "configs/experiments/triangle-2hzz.yaml")
    assert r.returncode == 2 and "did you mean 'configs/experiments/triangle-2hz.yaml'?" in r.stderr


def test_a_kernel_without_can_is_one_message_and_exit_4_for_run_and_check(monkeypatch):
    from pumhil.ops import check, kernelcan
    from pumhil.ops.run import probe_bus

    why = "this kernel has no CAN: a PF_CAN raw socket does not open (Address family not supported)"
    monkeypatch.setattr(kernelcan, "kernel_can_problem", lambda: why)
    monkeypatch.setattr(check, "kernel_can_problem", lambda: why)
    with pytest.raises(kernelcan.BusUnavailable) as exc:
        probe_bus({"interface": "socketcan", "channel": "pumhil-no-such-can0"}, "command line")
    assert exc.value.exit_code == 4 and why in str(exc.value)
    assert exc.value.fix == kernelcan.KERNEL_CAN_FIX and "tools/vcan-uml" in kernelcan.KERNEL_CAN_FIX
    from pumhil.config import load_stage

    c = check.Checker(load_stage(), {"interface": "socketcan", "channel": "pumhil-no-such-can0"})
    c.check_kernel()
    c.check_bus()
    found = {f.check: f for f in c.findings}
    assert found["kernel CAN"].message == why and found["kernel CAN"].fix == kernelcan.KERNEL_CAN_FIX
    assert why in found["bus"].message and found["bus"].fix == kernelcan.KERNEL_CAN_FIX
    assert c.exit_code() == 4


@pytest.mark.skipif(NO_KERNEL_CAN is None, reason="this kernel has CAN")
def test_on_this_kernel_without_can_run_check_and_accept_agree(tmp_path):
    import xml.etree.ElementTree as ET

    from pumhil.ops.kernelcan import KERNEL_CAN_FIX

    run = pumhil("run", "circle-10hz", "-i", "socketcan", "-c", "can0", "--no-dashboard",
                 "--out", str(tmp_path / "run"))
    # the simulated drives on the kernel's vcan0: the same bus failure, the same fix
    sim = pumhil("run", "circle-10hz", "--sim", "--sim-bus", "socketcan", "-i", "socketcan",
                 "-c", "vcan0", "--lockstep", "--no-dashboard", "--out", str(tmp_path / "sim"))
    assert sim.returncode == 4 and NO_KERNEL_CAN in sim.stderr and KERNEL_CAN_FIX in sim.stderr, sim.stderr
    assert not (tmp_path / "sim").exists()
    chk = pumhil("check", "-i", "socketcan", "-c", "can0", "--listen", "0.1")
    acc = pumhil("accept", "configs/acceptance/commissioning.yaml", "-i", "socketcan", "-c", "can0",
                 "--junit", str(tmp_path / "c.xml"), "--out", str(tmp_path / "acc"))
    assert run.returncode == chk.returncode == acc.returncode == 4, run.stderr + chk.stdout + acc.stderr
    for r in (run, acc):
        assert NO_KERNEL_CAN in r.stderr and KERNEL_CAN_FIX in r.stderr and "Traceback" not in r.stderr
    text = " ".join(chk.stdout.split())
    assert f"{NO_KERNEL_CAN}" in text and " ".join(KERNEL_CAN_FIX.split()) in text
    assert not (tmp_path / "run").exists() and not (tmp_path / "acc").exists()
    bus = ET.parse(tmp_path / "c.xml").getroot().find("testsuite/testcase[@name='00 bus']/error")
    assert NO_KERNEL_CAN in bus.get("message") and KERNEL_CAN_FIX in bus.get("message")


def test_no_readme_command_writes_into_a_tracked_file():
    from test_readme_commands import COMMANDS, OUTPUT_FLAGS

    tracked = set(subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                                 check=True).stdout.split())
    written = [(" ".join(a), a[i + 1]) for a in COMMANDS for i, x in enumerate(a[:-1]) if x in OUTPUT_FLAGS]
    assert written
    assert [w for w in written if w[1] in tracked] == []


@pytest.mark.timeout(240)
def test_compare_figures_reports_progress_off_a_terminal(tmp_path):
    r = pumhil("compare", "-e", "circle-1hz", "--controller", "asmc", "--figures", str(tmp_path / "f"),
               "-j", "1", timeout=220)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert "compare: 1/1 circle-1hz asmc" in r.stderr
    # the figures' phase: a line per item - each re-simulated run, then each experiment drawn
    figures = [x for x in lines if x.startswith("figures")]
    assert figures[0] == "figures: 2 to do", lines
    assert figures[1].startswith("figures: 1/2 circle-1hz asmc (")
    assert figures[2].startswith("figures: 2/2 circle-1hz drawn (") and len(figures) == 3, lines
    assert "figures:" not in r.stdout and "wrote 4 figures" in r.stdout
    assert (tmp_path / "f" / "summary.md").exists()


def on_a_terminal(*args: str, timeout: float = 200) -> tuple[int, str, str]:
    """``pumhil ARGS`` with stderr on a pseudo-terminal (stdout a pipe): (exit code, stdout,
    what the terminal got)."""
    import os
    import pty
    import select

    master, slave = pty.openpty()
    p = subprocess.Popen([sys.executable, "-m", "pumhil", *args], cwd=ROOT,
                         env={**env(), "TERM": "xterm", "COLUMNS": "120"}, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=slave, text=True)
    os.close(slave)
    got = b""
    while True:
        ready, _, _ = select.select([master], [], [], timeout)
        if not ready:
            p.kill()
            raise AssertionError(f"no output for {timeout} s: {got[-2000:]!r}")
        try:
            chunk = os.read(master, 65536)
        except OSError:  # EIO: the process closed its end
            break
        if not chunk:
            break
        got += chunk
    os.close(master)
    out = p.stdout.read() if p.stdout else ""
    return p.wait(timeout=30), out, got.decode(errors="replace")


@pytest.mark.timeout(240)
def test_on_a_terminal_the_long_commands_draw_a_progress_bar(tmp_path):
    code, out, tty = on_a_terminal("sweep-latency", "--from-us", "50", "--to-us", "100", "-j", "1")
    assert code == 0, tty
    assert "━" in tty and "sweep-latency" in tty and "6/6" in tty, tty[-2000:]
    assert "sweep-latency: 1/6" not in tty  # the bar, not the plain lines
    assert "| latency (µs) |" in out and "━" not in out  # stdout keeps only the table
    code, out, tty = on_a_terminal("compare", "-e", "circle-1hz", "--controller", "asmc",
                                   "--figures", str(tmp_path / "f"), "-j", "1")
    assert code == 0, tty
    assert "━" in tty and "compare" in tty and "figures" in tty and "2/2" in tty, tty[-2000:]
    assert "figures: 1/2" not in tty and "eta" not in out
