"""Fault injection (firmware_sim/faults.py): parsing, and each kind on an in-process
stage.

The stage runs on the lockstep clock with an in-process "host" attached to the hub, so
every fault lands on an exact SYNC; the process-level behaviour (pumhil's reaction) is
tested in tests/pumhil/ops/run/test_reliability.py.
"""

from __future__ import annotations

import math
import struct
from fractions import Fraction

import pytest
from fwsim_support import flood_expected

from firmware_sim.bustime import BusTiming, classic_frame_bits
from firmware_sim.config import SimConfigError, from_dict
from firmware_sim.faults import (
    FaultInjector,
    FaultSpecError,
    check_for_bus,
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
    ("flood:at=1", "flood fault needs id="),
    ("flood:id=0x001", r"flood fault needs at= \(s after the first SYNC\)$"),
    ("flood:at=1,id=0x001,hz=0", r"fault hz = 0.0: must be > 0"),
    ("flood:at=1,id=0x001,hz=-5000", r"fault hz = -5000.0: must be > 0"),
    ("flood:at=1,id=0x001,hz=inf", r"fault hz = inf: must be a finite number"),
    ("flood:at=1,id=0x001,hz=fast", r"fault hz = 'fast': expected a number"),
    ("flood:at=1,id=0x001,dlc=9", r"fault dlc = 9: must be 0..8"),
    ("flood:at=1,id=0x001,dlc=-1", r"fault dlc = -1: must be 0..8"),
    ("flood:at=1,id=0x800", r"fault id = 2048: must be 0..2047"),
    ("flood:at=1,id=one", r"fault id = 'one': expected an integer"),
    ("flood:at=1,id=0x080", r"fault id = '0x080': the drives' SYNC id"),
    ("flood:at=1,id=0", r"fault id = '0': the drives' NMT id"),
    ("flood:at=1,id=0x001,p=0.5", r"fault p = '0.5': unknown key for a flood fault; known: "
                                  r"at, for, id, hz, dlc"),
    ("flood:at=1,id=0x001,hzz=5", "unknown key for a flood fault .did you mean 'hz'.?"),
    ("flood:at=1,id=0x001,for=0", r"fault for = 0.0: must be > 0"),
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


def test_flood_spec_parses_with_its_defaults():
    s = parse_cli("flood:at=1,id=0x001,hz=5000")
    assert (s.kind, s.at, s.for_s, s.id, s.hz, s.dlc) == ("flood", 1.0, None, 1, 5000.0, 8)
    assert s.as_dict() == {"kind": "flood", "at": 1.0, "id": "0x0001"}  # hz=5000: the default
    s = parse_cli("flood:at=0.5,for=0.2,id=2047,hz=100.5,dlc=0")
    assert s.as_dict() == {"kind": "flood", "at": 0.5, "for": 0.2, "id": "0x07FF",
                           "hz": 100.5, "dlc": 0}
    cfg = from_dict({"faults": [{"kind": "flood", "at": 0, "id": 0x123, "hz": 100, "dlc": 2}]})
    assert cfg.faults[0] == parse_cli("flood:at=0,id=0x123,hz=100,dlc=2")


@pytest.mark.parametrize("bitrate", [1_000_000, 500_000, 125_000])
@pytest.mark.parametrize("dlc", [0, 1, 8])
def test_flood_rate_at_most_what_the_bus_carries(bitrate, dlc):
    """The limit is bitrate / worst-case bits of one such frame: accepted up to it, refused
    above it with the key and the value named."""
    bits = classic_frame_bits(dlc)
    top = bitrate // bits                      # the most whole frames a second
    timing = BusTiming(bitrate)
    check_for_bus([parse_cli(f"flood:at=0,id=0x001,hz={top},dlc={dlc}")], timing)
    check_for_bus([parse_cli(f"flood:at=0,id=0x001,hz={bitrate / bits},dlc={dlc}")], timing)
    over = parse_cli(f"flood:at=0,id=0x001,hz={top + 1},dlc={dlc}")
    with pytest.raises(FaultSpecError,
                       match=rf"^--fault flood:at=0,id=0x001,hz={top + 1},dlc={dlc}: fault hz = "
                             rf"{top + 1}: more than the bus carries: a frame of {dlc} data "
                             rf"bytes is {bits} bits .* a {bitrate} bit/s bus takes at most "
                             rf"{math.floor(10 * bitrate / bits) / 10:g} of them a second"):
        check_for_bus([over], timing)


def test_flood_rate_and_id_checked_against_the_config_bus_and_nodes():
    with pytest.raises(SimConfigError, match=r"sim.yaml: faults\[0\].*fault hz = 1000: more "
                                             r"than the bus carries.*125000 bit/s"):
        from_dict({"bus": {"bitrate": 125_000}, "faults": ["flood:at=0,id=0x001,hz=1000"]},
                  "sim.yaml")
    assert from_dict({"bus": {"bitrate": 125_000}, "faults": ["flood:at=0,id=0x001,hz=900"]})
    nodes = {"drives": {"node_ids": {"x": 5, "y": 2}}}
    for cid, owner in ((0x185, r"drive x \(node 5: 0x180 \+ 5\)"),
                       (0x702, r"drive y \(node 2: 0x700 \+ 2\)"),
                       (0x605, r"drive x \(node 5: 0x600 \+ 5\)")):
        with pytest.raises(SimConfigError, match=rf"fault id = '0x{cid:03X}': an id of {owner}: "
                                                 "a flood needs an id foreign to the drives"):
            from_dict({**nodes, "faults": [f"flood:at=0,id=0x{cid:03X}"]}, "sim.yaml")
    # node 1's TPDO id is foreign when the drives are nodes 5 and 2
    assert from_dict({**nodes, "faults": ["flood:at=0,id=0x181"]}).faults[0].id == 0x181


def test_flood_file_errors_name_the_file(tmp_path):
    p = tmp_path / "f.yaml"
    p.write_text("- {kind: flood, at: 0.5, id: 0x001, hz: 2000, dlc: 4}\n")
    assert load_faults_file(p)[0].hz == 2000.0
    p.write_text("- {kind: flood, at: 0.5, id: 0x001, hz: 0}\n")
    with pytest.raises(FaultSpecError, match=rf"{p}: faults\[0\]: fault hz = 0: must be > 0"):
        load_faults_file(p)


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


def test_a_delay_in_lockstep_counts_syncs_not_the_wall_clock():
    """An 8 ms delay of X's TPDO at the 6th SYNC: it goes out just before the SYNC 8 periods
    later, whatever the wall clock did meanwhile (here: nothing - no reactor pass)."""
    rig = Rig([{"kind": "delay", "frame": "tpdo", "axis": "x", "at": 0.005, "ms": 8}])
    try:
        rig.start_and_enable()           # SYNCs 1..3
        cycles = [rig.cycle() for _ in range(16)]
        x = [len(rig.tpdos(f, 1)) for f in cycles]
        # SYNC 6 (t = 5 ms) is cycle index 2 here; its TPDO comes with SYNC 14 (index 10)
        assert x == [1, 1, 0] + [1] * 7 + [2] + [1] * 5
        late, own = rig.tpdos(cycles[10], 1)
        assert late != own                 # the delayed sample, then this cycle's
        assert rig.inj.counts["delayed"] == 1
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


def test_heartbeat_stop_and_delay_on_the_wall_clock(vclock):
    """Real time, on the simulator's wall clock (virtual here, so every time is exact): X's
    heartbeat stopped from the first SYNC on, Y's TPDOs held back 20 ms each."""
    rig = Rig([{"kind": "heartbeat_stop", "axis": "x", "at": 0.0},
               {"kind": "delay", "frame": "tpdo", "axis": "y", "at": 0.0, "for": 10.0,
                "ms": 20}],
              mode="realtime")
    times: dict[int, list[float]] = {}
    rig.hub.attach("rec", lambda f: times.setdefault(f.can_id, []).append(f.t))
    try:
        t0 = vclock()                      # the stage started: boot-ups; the first SYNC
        rig.start_and_enable()
        f = rig.cycle()
        assert not rig.tpdos(f, 2)         # delayed, not yet there
        rig.reactor.run(until=t0 + 0.35)
        # the four SYNCs' TPDOs of Y, 20 ms after them
        assert [round(t - t0, 9) for t in times[0x182]] == [0.02] * 4
        assert len(rig.tpdos(rig.rx, 2)) == 4 and len(rig.tpdos(rig.rx, 1)) == 4
        # X: only its boot-up (before the first SYNC); Y: boot-up, then every 100 ms
        hb = [cid for cid, _ in rig.rx if cid in (0x701, 0x702)]
        assert hb.count(0x701) == 1 and 0x701 not in times
        assert hb.count(0x702) == 4 and [round(t - t0, 9) for t in times[0x702]] == [0.1, 0.2, 0.3]
        assert rig.inj.counts["heartbeats_suppressed"] == 3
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


@pytest.mark.parametrize("hz, dlc, at, dur", [
    (5000, 8, 0.010, 0.2),      # 5 a cycle, 1000 in all
    (3333, 3, 0.0105, 0.0505),  # 3 or 4 a cycle; starts at the 12th SYNC; ends mid-cycle
    (7407, 8, 0.0, 0.03),       # the most a 1 Mbit/s bus carries of 8-byte frames
    (250, 0, 0.004, None),      # one every 4th cycle, to the end
])
def test_flood_lockstep_puts_each_cycles_share_on_the_bus(hz, dlc, at, dur):
    spec = {"kind": "flood", "at": at, "id": 0x001, "hz": hz, "dlc": dlc}
    if dur is not None:
        spec["for"] = dur
    rig = Rig([spec])
    try:
        rig.start_and_enable()                      # SYNCs 1..3
        frames = []
        per_cycle = []
        for _ in range(int(round(((dur or 0.2) + at) / PERIOD)) + 20):
            f = rig.cycle()
            frames += f
            per_cycle.append(sum(1 for cid, _ in f if cid == 0x001))
            # the drives answer as always, and before the flood's share of the cycle
            ids = [cid for cid, _ in f]
            assert ids[:2] == [0x181, 0x182], ids
            first = ids.index(0x001) if 0x001 in ids else len(ids)
            assert set(ids[first:]) <= {0x001}, ids
            assert all(sw & 0x6F == 0x27 for _, sw, _ in rig.tpdos(f, 1) + rig.tpdos(f, 2))
        n = rig.inj.n_sync
        want = flood_expected(hz, at, dur, n, PERIOD)
        # SYNCs 1..3 (enabling the drives) had theirs too
        assert sum(1 for cid, _ in rig.rx if cid == 0x001) == sum(want[:3]) + sum(per_cycle)
        assert per_cycle == want[3:], [(i + 4, a, b) for i, (a, b) in
                                       enumerate(zip(per_cycle, want[3:])) if a != b][:5]
        flood = [d for cid, d in rig.rx if cid == 0x001]
        assert len(flood) == sum(want)
        if dur is not None:
            assert len(flood) == math.floor(Fraction(str(hz)) * Fraction(str(dur)))
        assert flood == [k.to_bytes(8, "little")[:dlc] for k in range(len(flood))]
        assert not [cid for cid, _ in frames if cid in (0x081, 0x082)]      # no EMCY
        # bus frames like any other: counted, and their bits in the bus load (the host
        # sent one NMT and a SYNC and two RPDOs a cycle, and heard every other frame)
        hub = rig.hub
        assert rig.host.frames_sent == 1 + 3 * n
        assert hub.n_frames == len(rig.rx) + rig.host.frames_sent
        host_bits = classic_frame_bits(2) + n * (classic_frame_bits(1) + 2 * classic_frame_bits(4))
        assert hub.load.total_bits == sum(classic_frame_bits(len(d)) for _, d in rig.rx) + host_bits
        assert hub.stats()["frames"] == hub.n_frames
        assert rig.inj.counts["flood_frames"] == len(flood)
        ev = [e for e in rig.inj.events if e["kind"] == "flood"]
        start = next(k for k in range(1, n + 1) if (k - 1) * Fraction(str(PERIOD))
                     >= Fraction(str(at)))
        assert ev[0]["event"] == "start" and ev[0]["sync"] == start
        assert ev[0]["t_s"] == pytest.approx((start - 1) * PERIOD)
        if dur is not None:
            assert ev[1]["event"] == "end" and ev[1]["frames"] == len(flood)
        else:
            assert len(ev) == 1
        # the drives heard every flood frame and ignored it (not theirs)
        for node in rig.stage.nodes:
            assert node.counters["unknown"] == len(flood)
    finally:
        rig.close()


def test_flood_frames_go_through_the_other_faults():
    """A bus off for everyone refuses the flood's frames too; they are the flood's
    nonetheless (counted as sent), and the flood goes on after it."""
    rig = Rig([{"kind": "flood", "at": 0.0, "for": 0.02, "id": 0x7FF, "hz": 5000, "dlc": 1},
               {"kind": "bus_off", "at": 0.010, "for": 0.005, "who": "all"}])
    try:
        rig.start_and_enable()
        per_cycle = [sum(1 for cid, _ in rig.cycle() if cid == 0x7FF) for _ in range(25)]
        # SYNCs 4..10 (t = 3..9 ms) flood, 11..15 and their shares are refused (the
        # fault clock runs on), 16..20 flood again
        assert per_cycle[:7] == [5] * 7 and per_cycle[7:12] == [0] * 5
        assert per_cycle[12:17] == [5] * 5 and per_cycle[17:] == [0] * 8
        assert rig.inj.counts["flood_frames"] == 100
        assert sum(1 for cid, _ in rig.rx if cid == 0x7FF) == 75
        assert rig.inj.counts["refused"] >= 5 * 5 + 5    # the flood's, the SYNCs
    finally:
        rig.close()


def test_flood_on_the_wall_clock_in_real_time(vclock):
    """Real time: the flood's frames on the simulator's wall clock (virtual here, so exact):
    never ahead of the rate, at most a tick (1 ms) behind it, a batch each tick. (0.25 s: a
    duration binary floating point holds exactly, so its end on the clock is exact too.)"""
    hz, dur = 2000, 0.25
    rig = Rig([{"kind": "flood", "at": 0.0, "for": dur, "id": 0x7FF, "hz": hz, "dlc": 2}],
              mode="realtime")
    times: list[float] = []
    rig.hub.attach("rec", lambda f: times.append(f.t) if f.can_id == 0x7FF else None)
    try:
        rig.start_and_enable()
        rig.reactor.run(until=vclock() + dur + 0.2)
        flood = [d for cid, d in rig.rx if cid == 0x7FF]
        assert len(flood) == len(times) == math.floor(hz * Fraction(str(dur)))
        assert flood == [k.to_bytes(8, "little")[:2] for k in range(len(flood))]
        t0 = rig.inj._floods[0].t0_wall
        late = [t - t0 - k / hz for k, t in enumerate(times)]
        assert min(late) >= -1e-9 and max(late) <= 1e-3 + 1e-6, (min(late), max(late))
        assert times[-1] - t0 >= dur - 0.002
        batches = 1 + sum(1 for a, b in zip(times, times[1:]) if b - a > 2e-4)
        assert batches >= dur / 1e-3 - 1, batches
        ev = [e for e in rig.inj.events if e["kind"] == "flood"]
        assert [e["event"] for e in ev] == ["start", "end"]
        assert ev[1]["t_s"] - ev[0]["t_s"] >= dur - 1e-3
    finally:
        rig.close()
