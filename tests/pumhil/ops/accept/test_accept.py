"""``pumhil accept``: script validation before any motion, the shipped scripts against the
simulator, the report and JUnit XML, the exit codes."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from procs import (
    ROOT,
    STALL_SIGNS,
    Listener,
    RunEndedEarly,
    SimServer,
    pumhil,
    retry_if_the_machine_stalls,
)

pytestmark = [pytest.mark.timeout(120), pytest.mark.usefixtures("no_leftover_processes")]

HOST_IDS = {0x000, 0x080, 0x201, 0x202}


def bus_flags(sim: SimServer) -> list[str]:
    """The bus of a test-owned simulator, as a stage's bus would be given on the command line."""
    return ["-i", "socketcand", "-c", "vcan0", "-b", "1000000", "--bus-kwargs",
            "host=127.0.0.1", f"port={sim.port}", "tcp_tune=True"]


def accept(*args, timeout=300):
    p = pumhil("accept", *args)
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


def junit(path):
    suite = ET.parse(path).getroot().find("testsuite")
    return suite, {tc.get("name"): tc for tc in suite.findall("testcase")}


BAD = """\
description: every kind of mistake
steps:
  - nodes: {}
  - experimnt: {file: circle-10hz}
  - experiment:
      file: circle-10hz
      thresholds:
        x.rms: 10
        y.rms_um: {max: small}
        ae_um: {min: 5, max: 1}
  - experiment: {file: no-such-experiment}
  - compare: {experiment: circle-10hz, metric: x.rms_um, better: asmc, than: [pidd]}
"""


def test_script_errors_name_file_and_line_and_nothing_moves(tmp_path):
    script = tmp_path / "bad.yaml"
    script.write_text(BAD)
    sim = SimServer()
    lis = Listener(sim.port)
    try:
        out = tmp_path / "out"
        code, _, err = accept(str(script), "--out", str(out), *bus_flags(sim))
        import time

        time.sleep(0.2)
        frames = lis.ids()
    finally:
        lis.close()
        sim.close()
    assert code == 2, err
    expect = [
        (4, "unknown step 'experimnt' (did you mean 'experiment'?)"),
        (8, "unknown metric 'x.rms' (did you mean 'x.rms_um'?)"),
        (9, "thresholds.y.rms_um.max: expected a finite number, got 'small'"),
        (10, "min 5 is above max 1"),
        (11, "experiment file not found"),
        (12, "unknown controller 'pidd' (did you mean 'pid'?)"),
    ]
    for line, text in expect:
        assert any(f"{script}:{line}: " in ln and text in ln for ln in err.splitlines()), (line, text, err)
    assert "nothing was run" in err
    assert not out.exists()
    assert not (frames & HOST_IDS)
    # malformed YAML: the line too
    script.write_text("steps:\n  - nodes: {}\n   - move: {}\n")
    code, _, err = accept(str(script), "--sim")
    assert code == 2 and f"{script}:3: malformed YAML" in err


#: commissioning.yaml's checks measured on the wall clock: they measure this shared machine
#: (docs/benchmarks.md has the figures), so a test excuses them, and only them.
WALL_CLOCK_CHECKS = ("timing.lateness_p99_us", "timing.host_p99_us", "stop_latency_ms",
                     "disabled_after_ms", "heartbeat_period_ms")
_STALLS = ("missing_samples", "command_watchdog", "0x8250", "overruns", "stale_samples")


def _commissioning(tmp_path: Path) -> tuple[int, str, str, Path, dict]:
    tmp_path.mkdir(parents=True, exist_ok=True)
    xml = tmp_path / "commissioning.xml"
    code, out, err = accept(str(ROOT / "configs/acceptance/commissioning.yaml"), "--sim",
                            "--out", str(tmp_path / "runs"), "--junit", str(xml))
    return code, out, err, xml, json.loads((tmp_path / "runs" / "accept.json").read_text())


def test_commissioning_runs_green_against_the_simulator(tmp_path):
    """Every check passes but the wall-clock ones; a script whose real-time run this machine
    stalled (missing samples, the drives' watchdog) is run again, up to three times."""
    for attempt in range(3):
        code, out, err, xml, doc = _commissioning(tmp_path / f"attempt-{attempt}")
        failed = [(s["name"], c["name"], str(c["measured"])) for s in doc["steps"]
                  for c in s["checks"] if not c["passed"]]
        real = [f for f in failed if f[1] not in WALL_CLOCK_CHECKS]
        if not (real and any(sign in err for sign in _STALLS)):
            break
    assert not real, (real, out[-3000:], err[-2000:])
    assert code == (1 if failed else 0), out[-4000:] + err[-2000:]
    suite, cases = junit(xml)
    assert suite.get("tests") == "8" and suite.get("errors") == "0"
    assert suite.get("failures") == str(len({f[0] for f in failed}))
    checks = {c["name"]: c for s in doc["steps"] for c in s["checks"]}
    assert checks["stop reason"]["measured"] in ("soft_limit", "stopping_distance", "operator",
                                                 "emcy", "drive_fault")
    for s in doc["steps"]:
        for d in s["run_dirs"]:  # every run left a complete folder
            names = {p.name for p in Path(d).iterdir()}
            assert "sim.log" in names
            if s["kind"] != "nodes":
                assert {"records.csv", "metrics.json", "trace.log"} <= names


def test_paper_replication_subset(tmp_path):
    xml = tmp_path / "paper.xml"
    code, out, err = accept(str(ROOT / "configs/acceptance/paper-replication.yaml"), "--sim",
                            "--steps", "circle-10hz", "--out", str(tmp_path / "runs"),
                            "--junit", str(xml))
    assert code == 0, out[-4000:] + err[-2000:]
    suite, cases = junit(xml)
    names = list(cases)
    assert any("experiment: circle-10hz asmc" in n for n in names)
    assert sum("compare: circle-10hz" in n for n in names) == 3
    assert all("circle-10hz" in n for n in names)
    # the compare steps reused the three runs: one run folder per controller
    assert len(list((tmp_path / "runs").glob("*-experiment-*"))) == 3
    assert not list((tmp_path / "runs").glob("*-compare-*"))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_paper_replication_full(tmp_path):
    code, out, err = accept(str(ROOT / "configs/acceptance/paper-replication.yaml"), "--sim",
                            "--out", str(tmp_path / "runs"), timeout=600)
    assert code == 0, out[-6000:] + err[-2000:]


SCRIPT_ON_A_BUS = """\
steps:
  - nodes: {listen_s: 0.4, samples: 50, thresholds: {noise_um: 0.5}}
  - drive_fault: {axis: y}
  - experiment:
      name: an impossible threshold
      file: circle-10hz
      duration_s: 0.6
      set: [loop.sample_timeout_s=0.0009, safety.missing_samples_limit=4]
      thresholds: {x.rms_um: 0.001}
"""


@retry_if_the_machine_stalls()
def test_on_a_bus_the_drive_fault_is_skipped_and_a_missed_threshold_fails(tmp_path):
    script = tmp_path / "bus.yaml"
    script.write_text(SCRIPT_ON_A_BUS)
    xml = tmp_path / "bus.xml"
    sim = SimServer("--lockstep")
    lis = Listener(sim.port)
    try:
        code, out, err = accept(str(script), "--out", str(tmp_path / "runs"), "--junit", str(xml),
                                *bus_flags(sim))
    finally:
        lis.close()
        sim.close()
    # the experiment runs in real time on this bus: a stall of the machine ends it early
    if code == 4 and any(f"fault: {sign}" in err for sign in STALL_SIGNS):
        raise RunEndedEarly(err[-1000:])
    assert code == 1, out[-3000:] + err[-2000:]
    suite, cases = junit(xml)
    assert (suite.get("tests"), suite.get("failures"), suite.get("skipped")) == ("3", "1", "1")
    nodes, fault, exp = (cases[n] for n in sorted(cases))
    assert nodes.find("failure") is None and nodes.find("skipped") is None
    assert "needs the simulator's fault injection" in fault.find("skipped").get("message")
    msg = exp.find("failure").get("message")
    assert "x.rms_um: measured" in msg and "threshold <= 0.001" in msg
    # the nodes step never enabled a drive: NMT start, SYNCs, NMT pre-operational again, and
    # not one RPDO until the experiment's run
    restore = [t for t, cid, d in lis.frames if cid == 0x000 and d[:1] == b"\x80"]
    rpdo = [t for t, cid, _ in lis.frames if cid in (0x201, 0x202)]
    assert restore and rpdo and min(rpdo) > restore[0]


def test_a_bus_failure_exits_4_and_the_rest_is_not_run(tmp_path):
    script = tmp_path / "fail.yaml"
    script.write_text("set: [axes.y.node_id=5, safety.heartbeat_timeout_s=0.3]\nsteps:\n"
                      "  - experiment: {file: circle-10hz, duration_s: 0.5}\n"
                      "  - experiment: {file: circle-5hz, duration_s: 0.5}\n")
    sim = SimServer()
    try:
        code, out, err = accept(str(script), "--out", str(tmp_path / "runs"), *bus_flags(sim))
    finally:
        sim.close()
    assert code == 4, out + err
    doc = json.loads((tmp_path / "runs" / "accept.json").read_text())
    assert [s["status"] for s in doc["steps"]] == ["error", "not run"]
    assert "node 5" in doc["steps"][0]["reason"]


def test_a_bus_that_does_not_open_exits_4_with_the_error_in_junit(tmp_path):
    """Nothing listens at the socketcand address: no step runs, exit 4 (a bus failure, as
    pumhil check has it), and the JUnit file CI reads says why - a ``00 bus`` testcase in error
    and every step in error as not run. ``--check`` says the same, and writes nothing."""
    xml = tmp_path / "c.xml"
    flags = ["-i", "socketcand", "-c", "vcan0", "--bus-kwargs", "host=127.0.0.1", "port=1"]
    script = str(ROOT / "configs/acceptance/commissioning.yaml")
    code, out, err = accept(script, "--junit", str(xml), "--out", str(tmp_path / "runs"), *flags)
    assert code == 4, out + err
    why = "cannot open the CAN bus (interface=socketcand channel=vcan0 host=127.0.0.1 port=1)"
    assert why in err and "no socketcand server there" in err and "Traceback" not in err
    suite, cases = junit(xml)
    assert (suite.get("tests"), suite.get("errors"), suite.get("failures")) == ("9", "9", "0")
    bus = cases["00 bus"].find("error")
    assert why in bus.get("message") and why in bus.text
    steps = [c for n, c in cases.items() if n != "00 bus"]
    assert len(steps) == 8
    assert all(c.find("error").get("message") == "the bus did not open" for c in steps)
    assert not (tmp_path / "runs").exists()  # no run folder: nothing ran
    xml.unlink()
    code, out, err = accept(script, "--check", "--junit", str(xml), *flags)
    assert code == 4 and why in err and not xml.exists()


EXPECTED_STOPS = """\
sim: {lockstep: true}
steps:
  - soft_limit: {name: caught, axis: x, soft_limit_mm: 0.3, beyond_mm: 0.1, speed_mm_s: 0.5}
  - stop: {name: the operator, after_s: 0.5}
  - drive_fault: {name: reported, axis: x, at_s: 0.3}
  - soft_limit:
      name: not the stop it expects
      axis: y
      soft_limit_mm: -0.3
      beyond_mm: 0.1
      speed_mm_s: 0.5
      expect_reason: drive_fault
"""


def test_a_stop_a_step_causes_on_purpose_is_no_fault_line(tmp_path):
    """The soft limit, the operator's stop and the drive fault that a step is there to cause
    print no ``pumhil: fault:``/``pumhil: stopped:`` line among the verdicts; a stop the step
    did not expect still does (and the step fails)."""
    script = tmp_path / "stops.yaml"
    script.write_text(EXPECTED_STOPS)
    code, out, err = accept(str(script), "--sim", "--out", str(tmp_path / "runs"))
    assert code == 1, out[-3000:] + err[-2000:]
    doc = json.loads((tmp_path / "runs" / "accept.json").read_text())
    assert [s["status"] for s in doc["steps"]] == ["passed", "passed", "passed", "failed"], out
    reasons = [c["measured"] for s in doc["steps"] for c in s["checks"] if c["name"] == "stop reason"]
    assert reasons[:3] in (["soft_limit", "operator", "emcy"], ["stopping_distance", "operator", "emcy"],
                           ["soft_limit", "operator", "drive_fault"],
                           ["stopping_distance", "operator", "drive_fault"]), reasons
    lines = [x for x in err.splitlines() if x.startswith(("pumhil: fault:", "pumhil: stopped:"))]
    # only the last step's stop, which it did not expect: y's soft-stroke guard
    assert len(lines) == 1 and lines[0].startswith("pumhil: fault: ") and " y: " in lines[0], err
    assert "x: " not in lines[0] and "operator" not in err and "EMCY" not in err, err


def test_check_only_validates(tmp_path):
    code, out, _ = accept(str(ROOT / "configs/acceptance/paper-replication.yaml"), "--sim",
                          "--check", "--out", str(tmp_path / "x"))
    assert code == 0 and "step(s) valid" in out and not (tmp_path / "x").exists()
