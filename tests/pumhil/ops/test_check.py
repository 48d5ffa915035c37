"""pumhil check: against the simulator over the userspace bus, against no bus, with a node id
that does not answer; and the checks that need no bus."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from procs import ROOT, Listener, SimServer, env

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("no_leftover_processes")]

# These depend on the machine (kernel modules, privileges, cores), not on pumhil or the bus.
MACHINE = {"kernel CAN", "vcan", "SCHED_FIFO", "memory lock", "CPUs", "kernel", "real time"}
#: measured on the wall clock, so on this shared machine too (the decision is tested in
#: tests/pumhil/ops/test_probe.py on given timestamps)
WALL_CLOCK = {"heartbeat period node 1 (axis x)", "heartbeat period node 2 (axis y)"}
# The classic-CAN latency is beyond the paper's gains on the nominal model (pumhil budget):
# with delay compensation at the latency the check calls it compensated.
COMPENSATED = ["--set", "controllers.delay_compensation_s=0.00066"]


def check(*args: str, timeout: float = 40) -> tuple[int, list[dict], str]:
    out = f"/tmp/pumhil-check-{time.monotonic_ns()}.json"
    r = subprocess.run([sys.executable, "-m", "pumhil", "check", "--json", out, *args], cwd=ROOT,
                       env=env(), capture_output=True, text=True, timeout=timeout)
    try:
        with open(out) as f:
            findings = json.load(f)
    except FileNotFoundError:
        findings = []
    finally:
        import os

        if os.path.exists(out):
            os.unlink(out)
    return r.returncode, findings, r.stdout + r.stderr


def by_check(findings: list[dict]) -> dict[str, dict]:
    return {f["check"]: f for f in findings}


@pytest.fixture
def sim():
    s = SimServer()
    yield s
    s.close()


def test_against_the_simulator_everything_but_the_machine_is_ok(sim):
    listener = Listener(sim.port)
    try:
        code, findings, out = check(*sim.bus_args(), *COMPENSATED)
    finally:
        time.sleep(0.15)
        listener.close()
    assert code == 0, out
    f = by_check(findings)
    not_ok = {k: v["message"] for k, v in f.items()
              if v["level"] != "ok" and k not in MACHINE | WALL_CLOCK}
    assert not not_ok, not_ok
    assert "NMT pre_operational" in f["heartbeat node 1 (axis x)"]["message"]
    assert "heartbeat every" in f["heartbeat node 2 (axis y)"]["message"]
    for ax in "xy":
        assert "position +0.0000 mm" in f[f"encoder {ax}"]["message"]
        assert "switch_on_disabled" in f[f"encoder {ax}"]["message"]
    assert "compensated" in f["latency asmc"]["message"]
    # never a power stage: no RPDO on the bus; the nodes started for the reading are put back
    ids = listener.ids()
    assert not ids & {0x201, 0x202}, sorted(hex(i) for i in ids)
    nmt = [(d[0], d[1]) for _, cid, d in listener.frames if cid == 0x000]
    assert (0x01, 1) in nmt and (0x80, 1) in nmt and (0x01, 2) in nmt and (0x80, 2) in nmt
    last_hb = {cid: d[0] for _, cid, d in listener.frames if cid in (0x701, 0x702)}
    assert last_hb == {0x701: 0x7F, 0x702: 0x7F}  # pre-operational again
    assert "ready: " in out and "0 errors" in out


def test_without_compensation_the_latency_verdict_is_a_warning_with_the_fixes(sim):
    code, findings, out = check(*sim.bus_args(), "--no-bus")
    assert code == 0, out
    lat = by_check(findings)["latency asmc"]
    assert lat["level"] == "warning"
    assert "do not survive" in lat["message"] and "X 565 µs -> ρ 1.096" in lat["message"]
    assert "controllers.delay_compensation_s=" in lat["fix"] and "CAN FD" in lat["fix"]


def test_no_simulator_the_bus_is_unreachable(tmp_path):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # a port nobody listens on
    t = time.monotonic()
    code, findings, out = check("-i", "socketcand", "-c", "vcan0", "--bus-kwargs", "host=127.0.0.1",
                                f"port={port}")
    assert time.monotonic() - t < 15
    assert code == 4, out
    f = by_check(findings)["bus"]
    assert f["level"] == "error" and "unreachable" in f["message"] and f["fix"]
    assert "NOT ready" in out


def test_a_node_id_that_does_not_answer_is_named(sim):
    code, findings, out = check(*sim.bus_args(), "-b", "1000000", *COMPENSATED,
                                "--set", "axes.x.node_id=3")
    assert code == 4, out
    f = by_check(findings)
    hb = f["heartbeat node 3 (axis x)"]
    assert hb["level"] == "error" and "node 3" in hb["message"]
    assert "node 1 answers instead" in hb["message"] and hb["fix"] == "--set axes.x.node_id=1"
    assert f["node 1"]["level"] == "warning"
    assert f["encoder y"]["level"] == "ok"


def test_check_sim_starts_and_stops_its_own_simulator():
    code, findings, out = check("--sim", *COMPENSATED)
    assert code == 0, out
    assert "the simulator, pid" in by_check(findings)["bus"]["message"]


def test_no_interface_is_a_configuration_error():
    code, findings, out = check("--no-bus")
    f = [f for f in findings if f["check"] == "interface"]
    assert len(f) == 1
    if f[0]["level"] == "error":  # python-can's own config may name one on a developer machine
        assert code == 2 and "no CAN interface configured" in f[0]["message"]
        assert "--sim" in f[0]["fix"]


def test_limits_inconsistent_with_the_velocity_are_errors():
    from pumhil.config import load_stage
    from pumhil.ops.check import Checker

    stage = load_stage(None, ["limits.encoder_jump_mm=0.05"])
    c = Checker(stage, {"interface": "socketcand"})
    c.check_limits()
    (f,) = [f for f in c.findings if f.check == "limits"]
    assert f.level == "error" and "encoder-jump" in f.message and "0.2" in f.fix
    assert c.exit_code() == 2


def test_bringup_fix_line():
    from pumhil.ops.check import bringup_fix

    assert bringup_fix("can0", 1000000) == (
        "sudo ip link set can0 down; sudo ip link set can0 type can bitrate 1000000 && "
        "sudo ip link set can0 txqueuelen 1000 && sudo ip link set up can0")


def test_scheduler_other_is_named_as_a_choice_with_the_way_back():
    code, findings, out = check("--no-bus", "--set", "loop.scheduler=other")
    f = by_check(findings)["SCHED_FIFO"]
    assert f["level"] == "warning" and "loop.scheduler is other" in f["message"]
    assert "loop.scheduler=fifo" in out
