"""A real-time run that lateness stops names the kind in metrics.json, summary.txt and on
stderr (pumhil/ops/run/stopkind.py): the simulator's drives answering late (firmware_sim's
``delay`` fault on X's TPDO) and the loop stalled (faultbus' ``stall`` on a SYNC). Real time
on a shared machine: a run that a stall of the VM stops before the injected fault is run again
(never counted as passed)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from procs import REALTIME_TOLERANT_SETS, RunEndedEarly, pumhil, retry_if_the_machine_stalls

pytestmark = [pytest.mark.timeout(240), pytest.mark.process,
              pytest.mark.usefixtures("no_leftover_processes")]

#: the tolerant settings but the missing-samples limit and the sample window, which the
#: faults here are to trip (the window as test_reliability's real-time rows have it)
_SETS = ("loop.sample_timeout_s=0.00075",) + tuple(
    s for s in REALTIME_TOLERANT_SETS if not s.startswith(("safety.missing", "loop.sample_timeout")))
FAULT_AT_S = 0.6


def run(out: Path, *fault: str) -> tuple[int, dict, str, str]:
    args = ["circle-10hz", "--sim", "--no-dashboard", "--no-report", "--out", str(out),
            "--duration", "1.4", *fault]
    for s in _SETS:
        args += ["--set", s]
    p = pumhil("run", *args)
    stdout, stderr = p.communicate(timeout=120)
    doc = json.loads((out / "metrics.json").read_text())
    kind = (doc.get("stop") or {}).get("kind") or {}
    # a run the machine stopped before the fault came (its kind's cycle, or none at all)
    if p.returncode != 0 and kind.get("cycle", 0) < (FAULT_AT_S - 0.05) * 1000 * 0.5:
        raise RunEndedEarly(f"stopped at cycle {kind.get('cycle')}: {doc.get('stop_reason')}")
    return p.returncode, doc, stdout, stderr


@retry_if_the_machine_stalls(attempts=5)
def test_tpdos_the_drives_send_late_are_the_simulator_late(tmp_path):
    code, doc, stdout, stderr = run(tmp_path, "--sim-fault",
                                    f"delay:frame=tpdo,axis=x,at={FAULT_AT_S},count=8,ms=3")
    kind = doc["stop"]["kind"]
    if doc["stop"]["reason"] != "missing_samples" or kind["kind"] == "loop late":
        raise RunEndedEarly(f"{doc['stop_reason']}: {kind}")  # a stall of the VM came first
    assert code == 4 and kind["kind"] == "simulator late", (kind, stderr[-1500:])
    assert kind["missing_x"] >= 3 and kind["missing_y"] == 0
    # X's TPDO went on the bus 3 ms after its SYNC: not within its cycle at all
    assert kind["bus_tpdo_x_ms"] is None and kind["bus_tpdo_y_ms"] < 0.75
    assert "timing: the simulator late: cycle" in stderr
    assert f"timing: {doc['stop_kind']}" in (tmp_path / "summary.txt").read_text()


@retry_if_the_machine_stalls(attempts=5)
def test_a_loop_that_stalls_before_a_sync_is_the_loop_late(tmp_path):
    code, doc, stdout, stderr = run(tmp_path, "--host-fault",
                                    f"stall:at={FAULT_AT_S + 0.3},ms=15,frame=sync")
    kind = doc["stop"].get("kind") or {}
    if kind.get("kind") != "loop late" and kind.get("cycle", 0) < (FAULT_AT_S + 0.3) * 1000:
        raise RunEndedEarly(f"{doc['stop_reason']}: {kind}")  # the machine stopped it first
    assert code != 0, "a 15 ms stall of the loop must stop the run (the drives' 5 ms watchdog)"
    assert kind.get("kind") == "loop late", (doc["stop_reason"], kind, stderr[-1500:])
    assert kind["stall_ms"] >= 14.0 and kind["sync_gap_ms"] >= 15.0
    assert "timing: the loop late: cycle" in stderr
