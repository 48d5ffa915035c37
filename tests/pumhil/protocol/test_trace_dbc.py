"""The DBC and the host's codecs agree on real frames of a real run.

A short lockstep run against the simulator process leaves a candump trace written by
python-can; every frame is decoded with cantools (configs/pumhil.dbc) and with the host's own
struct codecs, and the positions are checked against the run's records.
"""

import csv
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest

from pumhil.protocol import codec

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    proc = subprocess.run([sys.executable, "-m", "pumhil", "run", "circle-5hz", "--controller", "asmc", "--sim",
                           "--lockstep", "--duration", "0.3", "--no-dashboard", "--no-report", "--out", str(out)],
                          capture_output=True, text=True, timeout=90)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


def test_cantools_and_host_decode_every_frame_alike(run_dir):
    db = cantools.database.load_file(ROOT / "configs" / "pumhil.dbc")
    seen = {"TPDO1": 0, "RPDO1": 0, "SYNC": 0, "HEARTBEAT": 0}
    tpdo_positions = {1: [], 2: []}
    for msg in can.LogReader(run_dir / "trace.log"):
        try:
            m = db.get_message_by_frame_id(msg.arbitration_id)
        except KeyError:
            continue
        sig = m.decode(msg.data, decode_choices=False)
        if m.name.startswith("TPDO1"):
            pos, sw, t_us = codec.decode_tpdo(msg.data)
            assert (sig["position_counts"], sig["sample_time_us"]) == (pos, t_us)
            bits = [s for s in m.signals if s.name.startswith("sw_")]
            assert sum(int(sig[s.name]) << (s.start - 32) for s in bits) == sw
            tpdo_positions[msg.arbitration_id - 0x180].append(pos)
            seen["TPDO1"] += 1
        elif m.name.startswith("RPDO1"):
            cw, mv = codec.decode_rpdo(msg.data)
            assert sig["controlword"] == cw
            assert sig["command_v"] == pytest.approx(mv * 1e-3)
            seen["RPDO1"] += 1
        elif m.name == "SYNC":
            assert sig["counter"] == codec.decode_sync(msg.data)
            seen["SYNC"] += 1
        elif m.name.startswith("HEARTBEAT"):
            assert sig["nmt_state"] == int(codec.decode_heartbeat(msg.data))
            seen["HEARTBEAT"] += 1
    assert all(n > 0 for n in seen.values()), seen
    # The recorded counts are the TPDOs' positions (no wrap in a short run).
    with open(run_dir / "records.csv") as fh:
        rows = list(csv.DictReader(fh))
    rec_x = [int(float(r["counts_x"])) for r in rows if int(float(r["missing"])) == 0]
    assert set(rec_x) <= set(tpdo_positions[1])
    assert len(rec_x) > 200
