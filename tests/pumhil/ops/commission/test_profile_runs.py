"""pumhil run on each standard profile in lockstep: the same experiment on the same plant and bus
timing within 5 % of the bridge's metrics (benchmarks/bench_profiles.py runs every paper
experiment against the bridge's own bus); the
commissioning's SDO traffic is in trace.log and decodes with canopen; a device's bad answer ends
the run with exit 4 before anything is enabled."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import can
import pytest
from procs import pumhil

from pumhil.config.stage import REPO_CONFIGS

pytestmark = pytest.mark.process

_RUN = ("circle-10hz", "--sim", "--lockstep", "--duration", "2.5", "--no-dashboard", "--no-report")


def _run(out: Path, profile: str, *extra: str) -> tuple[int, dict, str]:
    p = pumhil("run", *_RUN, "--out", str(out), "--set", f"drives.profile={profile}", *extra)
    stdout, stderr = p.communicate(timeout=300)
    doc = json.loads((out / "metrics.json").read_text())
    return p.returncode, doc, stdout + stderr


def _metrics(doc: dict) -> list[float]:
    m = doc
    return [m["x"]["rms_um"], m["x"]["max_um"], m["y"]["rms_um"], m["y"]["max_um"], m["ae_um"]]


def _bridge_at_the_bus_of(sets: list[str]) -> list[float]:
    """The bridge's metrics on the same plant and on this profile's bus timing: compare's exact
    model of a bridge lockstep run (tests/pumhil/rt/test_loop.py holds the two equal) with the
    profile's latencies. The profile's own frames are shorter than the bridge's (a cia402 TPDO
    6 bytes, not 8), so on the bridge's own bus the bridge is 40-100 us slower and its errors
    5-16 % larger: that is the bus, not the profile."""
    from pumhil.config import load_experiment, load_stage
    from pumhil.offline.compare import BusLockstep, simulate

    bridge = load_stage()
    exp = load_experiment("circle-10hz", bridge.limits)
    bus = BusLockstep(BusLockstep.for_stage(load_stage(None, sets)).latency_us)  # the bridge's 1 mV steps
    return _metrics(simulate(exp, "asmc", bridge, bus=bus, duration_s=2.5).metrics)


@pytest.mark.parametrize("profile, sets", [
    ("cia402", ()), ("cia401+cia406", ()),
    ("cia401+cia406", ("drives.x.encoder_node_id=3", "drives.y.encoder_node_id=4")),  # two nodes per axis
])
def test_profile_within_5_percent_of_the_bridge(tmp_path, profile, sets):
    code, doc, text = _run(tmp_path / "run", profile, *(a for s in sets for a in ("--set", s)))
    assert code == 0, text
    # the run's own frames (6/4 or 4/2 bytes: tests/pumhil/ops/test_recorder.py's hand-worked
    # bits) and a heartbeat per node: 65 bits per 100 ms more for each of nodes 3 and 4
    expected = {"cia402": 0.4863, "cia401+cia406": 0.4063}[profile] + (0.0013 if sets else 0.0)
    assert doc["bus"]["load_estimate"] == pytest.approx(expected, abs=1e-9)
    if sets:
        assert "commissioned node 4 (axis y, encoder): TPDO1 0x184 on SYNC: 0x6004:00 Position value" in text
        sim = (tmp_path / "run" / "sim.log").read_text()
        assert '"encoder_nodes": {"x": {"node_id": 3, "nmt": "STOPPED"' in sim  # started, then stopped
    ratios = [a / b for a, b in zip(_metrics(doc), _bridge_at_the_bus_of([f"drives.profile={profile}", *sets]))]
    assert max(abs(r - 1.0) for r in ratios) <= 0.05, (ratios, text)
    if profile == "cia402":  # the bridge's 1 mV steps: nothing but the transport differs
        assert ratios == pytest.approx([1.0] * 5, rel=1e-9)
    assert "pumhil: commissioned node 1 (axis x" in text
    _check_sdo_trace(tmp_path / "run" / "trace.log", profile, 3 if sets else 1)


def _check_sdo_trace(trace: Path, profile: str, node: int) -> None:
    """Every SDO exchange of ``node`` (X's sample) in the trace, decoded with canopen's SDO
    constants and the EDS's data types: the identity read, the TPDO mapping and transmission
    type written."""
    import canopen
    from canopen.sdo.constants import (
        EXPEDITED,
        REQUEST_DOWNLOAD,
        RESPONSE_UPLOAD,
        SDO_STRUCT,
        SIZE_SPECIFIED,
    )

    eds = ("cia402-drive.eds" if profile == "cia402" else "cia401-406-io.eds" if node == 1
           else "cia406-encoder.eds")
    od = canopen.objectdictionary.import_od(str(REPO_CONFIGS / "devices" / eds), node)
    written: dict[tuple[int, int], int] = {}
    read: dict[tuple[int, int], int] = {}
    for msg in can.LogReader(str(trace)):
        if msg.arbitration_id not in (0x600 + node, 0x580 + node):
            continue
        command, index, sub = SDO_STRUCT.unpack_from(msg.data)
        if command & 0xE0 not in (REQUEST_DOWNLOAD, RESPONSE_UPLOAD):
            continue
        var = od[index] if not hasattr(od[index], "subindices") else od[index][sub]
        size = 4 - ((command >> 2) & 0x3) if command & SIZE_SPECIFIED else len(var) // 8
        value = var.decode_raw(bytes(msg.data[4:4 + size]))
        if msg.arbitration_id == 0x600 + node and command & 0xE0 == REQUEST_DOWNLOAD and command & EXPEDITED:
            written[(index, sub)] = value
        elif msg.arbitration_id == 0x580 + node and command & 0xE0 == RESPONSE_UPLOAD and command & EXPEDITED:
            read[(index, sub)] = value
    assert read[(0x1018, 1)] == 0xACE
    tpdo = [0x60640020, 0x60410010] if profile == "cia402" else [0x60040020]
    assert [written[(0x1A00, i + 1)] for i in range(len(tpdo))] == tpdo
    assert written[(0x1A00, 0)] == len(tpdo) and written[(0x1800, 2)] == 1
    assert written[(0x1800, 1)] == 0x180 + node and read[(0x1A00, 1)] == tpdo[0]  # enabled, read back


def test_an_sdo_abort_stops_the_run_before_anything_moves(tmp_path):
    """The simulated drive refuses a mapping (its injected abort): exit 4 naming node and object;
    the loop never started, so no RPDO was ever sent."""
    out = tmp_path / "run"
    code, doc, text = _run(out, "cia402", "--sim-fault", "sdo_abort:axis=y,index=0x1600,sub=2,abort=0x06040041")
    assert code == 4, text
    assert ("node 2 (axis y, drive): 0x1600:02 Mapped object 2: SDO abort 0x06040041 "
            "(Object cannot be mapped to the PDO)") in text
    assert doc["exit_code"] == 4
    ids = {m.arbitration_id for m in can.LogReader(str(out / "trace.log"))}
    assert not ids & {0x201, 0x202, 0x080}, sorted(hex(i) for i in ids)


def test_a_wrong_eds_is_exit_2_before_anything_starts(tmp_path):
    p = pumhil("run", *_RUN, "--out", str(tmp_path / "run"), "--set", "drives.profile=cia402",
               "--set", "drives.x.eds=cia406-encoder.eds")
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 2, stdout + stderr
    assert "node 1 (axis x, drive)" in stderr and "object 0x6064:00 is not in the EDS" in stderr
    assert not (tmp_path / "run" / "trace.log").exists()


def test_restore_on_exit_writes_back_after_the_run(tmp_path):
    """drives.restore_on_exit: after the loop's NMT stop, the nodes pre-operational, what
    commissioning found written back (last change first), stopped again."""
    out = tmp_path / "run"
    code, doc, text = _run(out, "cia402", "--set", "drives.restore_on_exit=true")
    assert code == 0, text
    assert "pumhil: restored 42 objects on nodes 1, 2" in text
    frames = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(out / "trace.log"))]
    last_rpdo = max(i for i, (cid, _) in enumerate(frames) if cid == 0x201)
    after = frames[last_rpdo:]
    nmt = [d for cid, d in after if cid == 0x000]
    assert nmt[:2] == [bytes([0x02, 1]), bytes([0x02, 2])]           # the loop's stop
    assert bytes([0x80, 1]) in nmt and nmt[-2:] == [bytes([0x02, 1]), bytes([0x02, 2])]
    # the first write back is the last change: 0x6072 (max torque) to its EDS default 1000
    first = next(d for cid, d in after if cid == 0x601 and d[0] & 0xE0 == 0x20)
    assert struct.unpack_from("<HB", first, 1) == (0x6072, 0) and struct.unpack_from("<H", first, 4)[0] == 1000
