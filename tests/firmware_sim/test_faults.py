"""Fault injection (firmware_sim/faults.py): parsing, and each kind on an in-process
stage.

The stage runs on the lockstep clock with an in-process "host" attached to the hub, so
every fault lands on an exact SYNC; the process-level behaviour (pumhil's reaction) is
tested in tests/pumhil/test_reliability.py.
"""

from __future__ import annotations

import struct
import time

import pytest

from firmware_sim.config import SimConfigError, from_dict
from firmware_sim.faults import (
    FaultInjector,
    FaultSpecError,
    load_faults_file,
    parse_cli,
    parse_specs,
)
from firmware_sim.hub import Hub
from firmware_sim.reactor import Reactor
from firmware_sim.stage import SimulatedStage

PERIOD = 0.001


# ---------------------------------------------------------------------------- parsing

def test_cli_spec_parses_and_round_trips():
    s = parse_cli("drop:frame=tpdo,axis=x,at=1.0,count=3")
    assert (s.kind, s.frame, s.axis, s.at, s.count) == ("drop", "tpdo", "x", 1.0, 3)
    assert s.as_dict() == {"kind": "drop", "at": 1.0, "count": 3, "frame": "tpdo",
                           "axis": "x"}
    s = parse_cli("drive_fault:axis=y,at=0.5,code=0x5000,persistent=true")
    assert s.code == 0x5000 and s.persistent is True
    assert parse_cli("delay:frame=rpdo,ms=2,p=0.01").p == 0.01


@pytest.mark.parametrize("text, fragment", [
    ("dorp:at=1", "did you mean 'drop'"),
    ("drop:frme=tpdo,at=1", "did you mean 'frame'"),
    ("drop:frame=tpdo", "needs at="),
    ("drop:frame=tpdo,at=-1", "must be >= 0"),
    ("drop:frame=tpdo,at=nan", "finite"),
    ("drop:frame=tpdo,p=1.5", "must be <= 1"),
    ("delay:frame=tpdo,at=1", "needs ms="),
    ("drop:frame=sync,axis=x,at=1", "not a per-node frame"),
    ("drop:id=0x181,axis=x,at=1", "not both"),
    ("drive_fault:axis=z,at=1", "one of x, y"),
    ("drive_fault:at=1,code=0", "no error"),
    ("bus_off:at=1,who=me", "one of host, all"),
    ("drop:at", "key=value"),
])
def test_bad_cli_specs_name_the_key_and_value(text, fragment):
    with pytest.raises(FaultSpecError, match=fragment):
        parse_cli(text)


def test_yaml_specs_in_sim_config_and_file(tmp_path):
    cfg = from_dict({"faults": [{"kind": "node_reset", "axis": "y", "at": 0.2},
                                "heartbeat_stop:axis=x,at=0.1"]}, "sim.yaml")
    assert [f.kind for f in cfg.faults] == ["node_reset", "heartbeat_stop"]
    with pytest.raises(SimConfigError, match=r"sim.yaml: faults\[0\].*unknown key"):
        from_dict({"faults": [{"kind": "drop", "at": 1, "bogus": 2}]}, "sim.yaml")
    p = tmp_path / "f.yaml"
    p.write_text("faults:\n  - {kind: disconnect, at: 2.0}\n")
    assert load_faults_file(p)[0].kind == "disconnect"
    p.write_text("- {kind: bus_off, at: 2.0, for: 0.1}\n")
    assert load_faults_file(p)[0].for_s == 0.1
    p.write_text("fault: []\n")
    with pytest.raises(FaultSpecError, match="unknown key"):
        load_faults_file(p)
    assert parse_specs(None, "x") == ()


# --------------------------------------------------------------------------- in-process

class Rig:
    """A lockstep stage, its hub and an in-process host that records what it
    receives."""

    def __init__(self, faults: list, mode: str = "lockstep"):
        cfg = from_dict({"clock": {"mode": mode}, "faults": faults})
        self.reactor = Reactor()
        self.hub = Hub(self.reactor)
        self.stage = SimulatedStage(cfg, self.reactor, self.hub)
        self.inj = FaultInjector(cfg.faults, hub=self.hub, stage=self.stage,
                                 log=open("/dev/null", "w")).install()
        self.rx: list[tuple[int, bytes]] = []
        self.host = self.hub.attach(
            "host", lambda f: self.rx.append((f.can_id, bytes(f.data))))
        self.stage.start()
        self.counter = 1

    def send(self, cid: int, data: bytes) -> None:
        self.host.send(cid, data)

    def start_and_enable(self) -> None:
        self.send(0x000, bytes((0x01, 0)))
        for cw in (0x0006, 0x0007, 0x000F):
            self.cycle(cw)

    def cycle(self, cw: int = 0x000F, mv: int = 0) -> list[tuple[int, bytes]]:
        n0 = len(self.rx)
        self.send(0x080, bytes((self.counter,)))
        self.counter = self.counter % 240 + 1
        for node in (1, 2):
            self.send(0x200 + node, struct.pack("<Hh", cw, mv))
        return self.rx[n0:]

    def tpdos(self, frames, node: int):
        return [struct.unpack("<iHH", d) for cid, d in frames if cid == 0x180 + node]

    def close(self) -> None:
        self.stage.stop()
        self.hub.close()
        self.reactor.close()


def test_drop_burst_of_tpdos_at_an_exact_sync():
    rig = Rig([{"kind": "drop", "frame": "tpdo", "axis": "x", "at": 0.010, "count": 3}])
    try:
        rig.start_and_enable()           # SYNCs 1..3: fault clock 0, 1, 2 ms
        seen = []
        for _ in range(20):
            f = rig.cycle()
            seen.append((len(rig.tpdos(f, 1)), len(rig.tpdos(f, 2))))
        # SYNC n is at (n - 1) ms; the 11th SYNC (t = 10 ms) is the 8th cycle here
        assert [x for x, _ in seen] == [1] * 7 + [0] * 3 + [1] * 10
        assert all(y == 1 for _, y in seen)
        assert rig.inj.counts["dropped"] == 3
    finally:
        rig.close()


def test_reorder_puts_tpdo_x_after_tpdo_y():
    rig = Rig([{"kind": "reorder", "frame": "tpdo", "axis": "x", "at": 0.005}])
    try:
        rig.start_and_enable()
        orders = []
        for _ in range(6):
            f = rig.cycle()
            orders.append([cid for cid, _ in f if cid in (0x181, 0x182)])
        assert orders[0] == [0x181, 0x182]
        assert [0x182, 0x181] in orders          # once, at 5 ms
        assert orders.count([0x182, 0x181]) == 1
        assert all(sorted(o) == [0x181, 0x182] for o in orders)  # nothing lost
    finally:
        rig.close()


def test_stuck_encoder_and_encoder_jump():
    rig = Rig([{"kind": "stuck_encoder", "axis": "x", "at": 0.004, "for": 0.005},
               {"kind": "encoder_jump", "axis": "y", "at": 0.006, "mm": 0.5}])
    try:
        rig.start_and_enable()
        xs, ys = [], []
        for _ in range(12):
            f = rig.cycle(mv=3000)   # 3 V on both axes: the stage moves
            xs.append(rig.tpdos(f, 1)[0][0])
            ys.append(rig.tpdos(f, 2)[0][0])
        # stuck from the 5th SYNC (t = 4 ms, cycle index 1) for 5 ms
        assert xs[1] == xs[2] == xs[3] == xs[4] == xs[5]
        assert xs[6] != xs[5] and xs[0] != xs[1]
        # the jump: +5000 counts from t = 6 ms (cycle index 3) on
        d = [b - a for a, b in zip(ys, ys[1:], strict=False)]
        assert d[2] > 4900 and all(abs(v) < 500 for i, v in enumerate(d) if i != 2)
    finally:
        rig.close()


def test_drive_fault_and_node_reset():
    rig = Rig([{"kind": "drive_fault", "axis": "y", "at": 0.004},
               {"kind": "node_reset", "axis": "x", "at": 0.008}])
    try:
        rig.start_and_enable()
        frames = []
        for _ in range(10):
            frames += rig.cycle()
        emcy = [struct.unpack("<HBBi", d) for cid, d in frames if cid == 0x082]
        assert emcy and emcy[0][0] == 0x5000
        sw_y = [sw for _, sw, _ in rig.tpdos(frames, 2)]
        assert sw_y[0] == 0x0237 and sw_y[-1] & 0x4F == 0x08         # fault
        assert (0x701, b"\x00") in frames                            # boot-up of X
        # pre-operational: no TPDO
        assert len(rig.tpdos(frames, 1)) < 10
        assert rig.stage.nodes[0].nmt.name == "PRE_OPERATIONAL"
    finally:
        rig.close()


def test_bus_off_refuses_every_frame_in_its_window():
    rig = Rig([{"kind": "bus_off", "at": 0.005, "for": 0.003, "who": "all"}])
    try:
        rig.start_and_enable()
        counts = [len(rig.cycle()) for _ in range(8)]
        assert counts[:2] == [2, 2] and counts[2:5] == [0, 0, 0]
        assert counts[5:] == [2, 2, 2]
        assert rig.inj.counts["refused"] > 0
    finally:
        rig.close()


def test_heartbeat_stop_and_delay_on_the_wall_clock():
    rig = Rig([{"kind": "heartbeat_stop", "axis": "x", "at": 0.0},
               {"kind": "delay", "frame": "tpdo", "axis": "y", "at": 0.0, "for": 10.0,
                "ms": 20}],
              mode="realtime")
    try:
        rig.start_and_enable()
        t0 = time.perf_counter()
        f = rig.cycle()
        assert not rig.tpdos(f, 2)         # delayed, not yet there
        rig.reactor.run(until=time.perf_counter() + 0.35)
        hb = [cid for cid, _ in rig.rx if cid in (0x701, 0x702)]
        late = [i for i, (cid, _) in enumerate(rig.rx) if cid == 0x182]
        assert late, "the delayed TPDO arrives"
        # only X's boot-up before the stop
        assert hb.count(0x702) >= 3 and hb.count(0x701) <= 1
        assert time.perf_counter() - t0 >= 0.35
        assert rig.inj.counts["heartbeats_suppressed"] >= 2
    finally:
        rig.close()


def test_probability_faults_are_seeded():
    def run(seed):
        rig = Rig([{"kind": "drop", "frame": "tpdo", "p": 0.2}])
        rig.inj.rng.seed(seed)
        rig.start_and_enable()
        n = [len(rig.tpdos(rig.cycle(), 1)) for _ in range(200)]
        rig.close()
        return n

    a, b = run(1), run(1)
    assert a == b and 10 < a.count(0) < 70
