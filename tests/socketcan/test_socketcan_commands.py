"""``pumhil check`` and ``pumhil accept`` on the kernel's vcan0, as on a lab PC's can0: the
simulated drives joined to it by ``python -m firmware_sim --interface socketcan`` (check) and
by ``--sim --sim-bus socketcan`` (accept, on the lockstep clock). Inside the guest of
tools/vcan-uml."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest
from procs import env
from socketcan_support import GUEST_SETS, ROOT, pumhil

pytestmark = [pytest.mark.socketcan,
              pytest.mark.usefixtures("no_leftover_processes")]

#: commissioning.yaml's checks that are measured on the wall clock
WALL_CLOCK_CHECKS = ("timing.lateness_p99_us", "timing.host_p99_us", "stop_latency_ms",
                     "disabled_after_ms", "heartbeat_period_ms")
CHECK = ("check", "-i", "socketcan", "-c", "vcan0", "-b", "1000000", "--listen", "1")


def _check(tmp_path, name: str) -> tuple[int, dict[str, dict]]:
    p = pumhil(*CHECK, "--json", str(tmp_path / name))
    p.communicate(timeout=120)
    findings = json.loads((tmp_path / name).read_text())
    return p.returncode, {f["check"]: f for f in findings}


@pytest.mark.timeout(180)
def test_check_finds_the_simulated_drives_on_vcan0(tmp_path):
    """Without drives on vcan0 the bus is fine and the nodes are missing (exit 4); with
    ``python -m firmware_sim --interface socketcan --channel vcan0`` both answer, and each
    encoder is read once, without enabling a drive."""
    code, found = _check(tmp_path, "empty.json")
    assert code == 4
    assert found["kernel CAN"]["level"] == found["channel vcan0"]["level"] == "ok"
    assert found["heartbeat node 1 (axis x)"]["level"] == "error"

    sim = subprocess.Popen([sys.executable, "-m", "firmware_sim", "--interface", "socketcan",
                            "--channel", "vcan0"], cwd=ROOT, env=env(), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        assert sim.stdout.readline().strip() == "python-can: interface=socketcan channel=vcan0"
        code, found = _check(tmp_path, "drives.json")
    finally:
        sim.send_signal(signal.SIGTERM)
        out, err = sim.communicate(timeout=20)
    assert code == 0, found
    for name in ("kernel CAN", "vcan", "channel vcan0", "bus", "heartbeat node 1 (axis x)",
                 "heartbeat node 2 (axis y)", "encoder x", "encoder y"):
        assert found[name]["level"] == "ok", found[name]
    assert sim.returncode == 0, err
    stats = json.loads(out.split("firmware_sim stats:", 1)[1])
    assert all(n["rpdo"] == 0 for n in stats["stage"]["nodes"].values())  # never enabled


@pytest.mark.timeout(600)
def test_accept_commissioning_on_vcan0(tmp_path):
    """The commissioning script, a step of each kind (nodes, move, experiment, soft limit,
    operator stop, drive fault; the other two repeat a kind on the other axis), each with its
    own simulator on vcan0 and the loop on python-can's socketcan interface: every check
    passes but those timed on the wall clock
    (the loop's lateness and host time, the operator stop's way through pumhil run, the
    nodes' heartbeat period, thresholds for a real stage), which here measure the guest
    (docs/benchmarks.md) and pass only where it happens to be fast."""
    out = tmp_path / "accept"
    p = pumhil("accept", "configs/acceptance/commissioning.yaml", "--sim", "--sim-bus",
               "socketcan", "-c", "vcan0", "--steps", "1,2,4,5,7,8", "--out", str(out), "--junit",
               str(tmp_path / "commissioning.xml"), *GUEST_SETS)
    _, stderr = p.communicate(timeout=560)
    doc = json.loads((out / "accept.json").read_text())
    ran = [s for s in doc["steps"] if s["status"] != "deselected"]
    assert [s["index"] for s in ran] == [1, 2, 4, 5, 7, 8] and all(s["checks"] for s in ran), doc
    doc["steps"] = ran
    failed = [(s["name"], c["name"], c["measured"]) for s in doc["steps"] for c in s["checks"]
              if not c["passed"]]
    wall_clock = [f for f in failed if f[1] in WALL_CLOCK_CHECKS]
    assert failed == wall_clock, (failed, stderr[-2000:])
    assert p.returncode == (1 if failed else 0), stderr[-2000:]
    for s in doc["steps"]:
        assert s["status"] == ("failed" if any(f[0] == s["name"] for f in failed) else "passed")
    sims = sorted(out.glob("*/sim.log"))
    assert len(sims) >= 6
    for log in sims:
        assert "python-can: interface=socketcan channel=vcan0" in log.read_text(), log
