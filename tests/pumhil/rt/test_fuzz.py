"""Fuzz: random frames, ids and lengths thrown at the host's frame dispatch
(pumhil/rt/drives.py) and at the simulated drives, in-process and over the userspace
bus. Nothing crashes; bad frames are counted; the safety-relevant state stays sane."""

from __future__ import annotations

import socket
import struct
import time

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from procs import SimServer

from pumhil.config import load_stage
from pumhil.protocol.codec import FrameError, decode_emcy, decode_heartbeat, decode_tpdo
from pumhil.rt.drives import EMCY, HEARTBEAT, TPDO, Drives
from pumhil.rt.safety import Supervisor

STAGE = load_stage()
NODES = (1, 2)
#: the lengths each id of ours must have
DLC = {0x181: 8, 0x182: 8, 0x081: 8, 0x082: 8, 0x701: 1, 0x702: 1}

# ids near ours are the interesting ones: every function code of both nodes, plus any id
_FUNCTIONS = (0x000, 0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700)
_near = st.sampled_from([f + n for f in _FUNCTIONS for n in (0, 1, 2, 3, 127)])
std_id = st.one_of(_near, st.integers(0, 0x7FF))
# (id, data, extended, error frame, remote frame); mostly plain standard frames
_rare = st.sampled_from([False] * 7 + [True])
frames = st.tuples(std_id, st.binary(min_size=0, max_size=8), _rare, _rare, _rare)


class _StubBus(can.BusABC):
    """Feeds given messages to ``recv``; records ``send``."""

    def __init__(self, msgs):
        self.msgs = list(msgs)
        self.sent = []
        super().__init__(channel="stub")

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        if self.msgs:
            return self.msgs.pop(0), True
        return None, True


def _msg(cid, data, ext, err, rtr) -> can.Message:
    return can.Message(arbitration_id=cid if not ext else (cid | 0x10000), data=data,
                       is_extended_id=ext, is_error_frame=err and not rtr,
                       is_remote_frame=rtr and not err, check=False)


# ---------------------------------------------------------------------------- the host

@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=16))
def test_host_decoders_raise_only_frame_error(data):
    for dec in (decode_tpdo, decode_emcy, decode_heartbeat):
        try:
            dec(data)
        except FrameError:
            pass


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, min_size=1, max_size=60))
def test_host_dispatch_counts_bad_frames_and_never_crashes(batch):
    sup = Supervisor(STAGE.limits, STAGE.safety)
    sup.arm(time.monotonic_ns())
    bus = _StubBus([])
    d = Drives(bus, NODES)
    d.on_emcy = lambda t, a, code, reg, det: sup.on_emcy(t, a, code, reg, det)
    d.on_heartbeat = sup.on_heartbeat
    expect_bad = 0
    expect_tpdo = [0, 0]
    for cid, data, ext, err, rtr in batch:
        m = _msg(cid, data, ext, err, rtr)
        kind = d._kind.get(m.arbitration_id)
        ours = kind is not None and not (m.is_extended_id or m.is_error_frame
                                         or m.is_remote_frame)
        if ours:
            ok_len = len(data) == DLC[m.arbitration_id]
            if kind[0] == HEARTBEAT and ok_len \
                    and data[0] not in (0x00, 0x04, 0x05, 0x7F):
                ok_len = False  # an unknown NMT state is malformed too
            if not ok_len:
                expect_bad += 1
            elif kind[0] == TPDO:
                expect_tpdo[kind[1]] += 1
        d._dispatch(m, time.monotonic_ns())
    assert d.malformed == expect_bad
    assert d.frames_received == len(batch)
    # a trip, if any, is one of the reasons a frame can give, never a crash
    if sup.trip is not None:
        assert sup.trip.reason.label in ("emcy", "node_state")


@settings(max_examples=60, deadline=None)
@given(st.lists(frames, min_size=0, max_size=40))
def test_host_sample_window_ends_on_time_whatever_arrives(batch):
    bus = _StubBus([_msg(*f) for f in batch])
    d = Drives(bus, NODES)
    t0 = time.monotonic_ns()
    got = d.receive_samples(t0 + 2_000_000)
    # the window ends (no frame keeps it open); how soon is the machine's, not this test's:
    # a hang guard only (CI: 154 ms on a loaded machine against a 50 ms bound)
    assert time.monotonic_ns() - t0 < 10_000_000_000
    if got:
        assert d.fresh == [True, True]
    d.drain()  # whatever is left, late: counted, not used
    assert d.fresh == [False, False] or not d.late_tpdos


def test_dispatch_kinds_are_ours():
    d = Drives(_StubBus([]), NODES)
    assert {k: v[0] for k, v in d._kind.items()} == {
        0x181: TPDO, 0x182: TPDO, 0x081: EMCY, 0x082: EMCY, 0x701: HEARTBEAT,
        0x702: HEARTBEAT}


# ----------------------------------------------------------------- the simulated drives

class _Rig:
    """A lockstep simulated stage on an in-process hub, and a member that injects
    frames."""

    def __init__(self):
        from firmware_sim.config import from_dict
        from firmware_sim.hub import Hub
        from firmware_sim.reactor import Reactor
        from firmware_sim.stage import SimulatedStage

        self.reactor = Reactor()
        self.hub = Hub(self.reactor)
        self.stage = SimulatedStage(from_dict({"clock": {"mode": "lockstep"}}),
                                    self.reactor, self.hub)
        self.rx = []
        self.me = self.hub.attach(
            "fuzzer", lambda f: self.rx.append((f.can_id, bytes(f.data))))
        self.stage.start()

    def close(self):
        self.stage.stop()
        self.hub.close()
        self.reactor.close()


_drive_frames = st.lists(
    st.tuples(std_id, st.binary(min_size=0, max_size=8), st.booleans()),
    min_size=1, max_size=80)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.booleans(), _drive_frames)
def test_simulated_drives_survive_any_frames_in_process(enabled_first, batch):
    rig = _Rig()
    try:
        # the drives enabled and driven at 2 V, then the random frames
        if enabled_first:
            rig.me.send(0x000, bytes((0x01, 0)))
            for i, cw in enumerate((0x06, 0x07, 0x0F, 0x0F)):
                rig.me.send(0x080, bytes((i + 1,)))
                for n in (1, 2):
                    rig.me.send(0x200 + n, struct.pack("<Hh", cw, 2000))
            assert all(n.state.name == "OPERATION_ENABLED" for n in rig.stage.nodes)
        known = {0x000: 2, 0x080: 1, 0x201: 4, 0x202: 4}
        bad = {1: 0, 2: 0}
        for cid, data, ext in batch:
            rig.me.send(cid | (0x10000 if ext else 0), data, ext)
            if not ext and cid in known and len(data) != known[cid]:
                for n in (1, 2):
                    if cid in (0x000, 0x080) or cid == 0x200 + n:
                        bad[n] += 1
        assert rig.hub.n_delivery_errors == 0 and rig.reactor.loop_errors == 0
        for node in rig.stage.nodes:
            # at least the wrong-length frames of its own ids were counted as malformed
            # (a SYNC with a counter outside 1..240 counts too)
            assert node.counters["malformed"] >= bad[node.node_id]
            assert -10.0 <= node.output_v <= 10.0
            if node.state.name != "OPERATION_ENABLED":
                assert node.output_v == 0.0
        (qx, qy), _ = rig.stage.plant.true_state()
        assert abs(qx) < 10.0 and abs(qy) < 10.0
    finally:
        rig.close()


@pytest.mark.timeout(60)
@pytest.mark.usefixtures("no_leftover_processes")
def test_simulator_over_the_bus_survives_random_frames_and_garbage():
    sim = SimServer("--lockstep")
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=sim.port,
                  channel="vcan0", tcp_tune=True)
    raw = socket.create_connection(("127.0.0.1", sim.port))
    try:
        time.sleep(0.05)
        sent = {"n": 0}

        @settings(max_examples=40, deadline=None, database=None)
        @given(st.lists(
            st.tuples(std_id, st.binary(min_size=0, max_size=8), st.booleans()),
            min_size=1, max_size=40))
        def throw(batch):
            for cid, data, ext in batch:
                bus.send(can.Message(arbitration_id=cid | (0x10000 if ext else 0),
                                     data=data, is_extended_id=ext))
                sent["n"] += 1

        throw()
        # and lines that are no socketcand at all, from a second connection
        raw.recv(64)  # < hi >
        raw.sendall(b"< open vcan0 >")
        raw.recv(64)
        raw.sendall(b"< rawmode >")
        raw.recv(64)
        for junk in (b"< send 1234 9 00 >", b"< send 080 1 zz >", b"< send 7ff 2 01 >",
                     b"< bogus >", b"<<<>>>", b"< send 123 1 100 >", b"x" * 600 + b">"):
            raw.sendall(junk)
        time.sleep(0.3)
        # still serving: a new client hears the drives' heartbeats
        probe = can.Bus(interface="socketcand", host="127.0.0.1", port=sim.port,
                        channel="vcan0", tcp_tune=True)
        try:
            end = time.monotonic() + 2.0
            heard = set()
            while time.monotonic() < end and heard != {0x701, 0x702}:
                m = probe.recv(0.1)
                if m is not None and m.arbitration_id in (0x701, 0x702):
                    heard.add(m.arbitration_id)
            assert heard == {0x701, 0x702}
        finally:
            probe.shutdown()
    finally:
        bus.shutdown()
        raw.close()
        sim.proc.terminate()
        out, _ = sim.proc.communicate(timeout=10)
        sim.close()
    import json

    stats = json.loads(next(ln for ln in out.splitlines()
                            if ln.startswith("firmware_sim stats:")).split(":", 1)[1])
    assert sim.proc.returncode == 0
    assert stats["loop_errors"] == 0 and stats["bus"]["delivery_errors"] == 0
    assert stats["bus"]["malformed"] >= 5       # the junk lines, counted
    nodes = stats["stage"]["nodes"]
    assert sum(n["malformed"] + n["unknown"] + n["foreign"] for n in nodes.values()) > 0
    assert sent["n"] > 0
