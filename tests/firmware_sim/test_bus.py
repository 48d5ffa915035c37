"""The userspace bus: the socketcand protocol as python-can's client speaks it, bus
semantics (every member sees the others' frames, never its own), robustness against bad
clients, and the same exchange over kernel SocketCAN where the kernel has it (skipped
otherwise).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time

import can
import pytest

from firmware_sim.hub import Frame, Hub
from firmware_sim.kernel import socketcan_available
from firmware_sim.reactor import Reactor
from firmware_sim.socketcand import SocketcandServer

FRAME_RE = re.compile(
    rb"< frame ([0-9A-F]{3}|[0-9A-F]{8}) (\d+)\.(\d{6}) ([0-9A-F]*) >")


def _served_hub(reactor: Reactor) -> tuple[Hub, SocketcandServer]:
    """A hub with a socketcand server on any free port, frames not held at rawmode."""
    hub = Hub(reactor)
    return hub, SocketcandServer(hub, port=0, rawmode_grace_s=0.0)


class Raw:
    """A hand-made socketcand client on a plain TCP socket."""

    def __init__(self, port: int, handshake: bool = True):
        self.s = socket.create_connection(("127.0.0.1", port), timeout=2)
        self.s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""
        if handshake:
            assert self.s.recv(256) == b"< hi >"
            self.s.sendall(b"< open vcan0 >")
            assert self.s.recv(256) == b"< ok >"
            self.s.sendall(b"< rawmode >")
            assert self.s.recv(256) == b"< ok >"

    def frames(self, duration: float) -> list[tuple[int, bytes]]:
        end = time.monotonic() + duration
        self.s.settimeout(0.05)
        while time.monotonic() < end:
            try:
                d = self.s.recv(65536)
            except TimeoutError:
                continue
            if not d:
                break
            self.buf += d
        out = [(int(m.group(1), 16), bytes.fromhex(m.group(4).decode()))
               for m in FRAME_RE.finditer(self.buf)]
        self.buf = b""
        return out

    def close(self) -> None:
        self.s.close()


def recv_all(bus: can.BusABC, duration: float) -> list[can.Message]:
    out = []
    end = time.monotonic() + duration
    while (left := end - time.monotonic()) > 0:
        m = bus.recv(left)
        if m is not None:
            out.append(m)
    return out


def msg(cid: int, data: bytes | list[int] = b"", ext: bool = False) -> can.Message:
    return can.Message(arbitration_id=cid, data=bytes(data), is_extended_id=ext)


# ========================================================================= the protocol

@pytest.mark.timeout(30)
def test_handshake_replies_alone_and_frame_format(sim):
    # asserts "< hi >", "< ok >", "< ok >" exactly
    raw = Raw(sim.port)
    host = sim.host_helper()
    host.nmt(0x81)                          # boot-ups, then heartbeats
    frames = raw.frames(0.3)
    ids = [cid for cid, _ in frames]
    assert (0x701, b"\x00") in frames and (0x702, b"\x00") in frames
    assert ids.count(0x701) >= 3 and (0x000, bytes([0x81, 0])) in frames
    # the timestamp is wall time (SECS.USECS)
    m = FRAME_RE.search(b"< frame 701 1700000000.123456 7F >")
    assert m is not None
    raw.close()


@pytest.mark.timeout(30)
def test_wrong_channel_refused(sim):
    s = socket.create_connection(("127.0.0.1", sim.port), timeout=2)
    assert s.recv(256) == b"< hi >"
    s.sendall(b"< open can7 >")
    reply = s.recv(256)
    assert reply.startswith(b"< error") and b"vcan0" in reply
    assert s.recv(256) == b""               # and closed
    with pytest.raises(can.CanError):
        can.Bus(interface="socketcand", host="127.0.0.1", port=sim.port, channel="can7")


@pytest.mark.timeout(30)
def test_two_clients_see_each_other_not_themselves(sim):
    a = sim.client()
    b = sim.client()
    time.sleep(0.05)
    a.send(msg(0x123, [1, 2, 3]))
    b.send(msg(0x1ABCDEF0, [9], ext=True))
    a.send(msg(0x080, []))                  # an empty payload (a SYNC without counter)
    def not_heartbeat(m: can.Message) -> bool:
        return m.is_extended_id or m.arbitration_id < 0x700

    got_a = [m for m in recv_all(a, 0.2) if not_heartbeat(m)]
    got_b = [m for m in recv_all(b, 0.2) if not_heartbeat(m)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got_b] == [
        (0x123, b"\x01\x02\x03"), (0x080, b"")]
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got_a] == \
        [(0x1ABCDEF0, True, b"\x09")]


@pytest.mark.timeout(30)
def test_several_messages_per_segment_and_split_messages(sim):
    viewer = sim.client()
    raw = Raw(sim.port)
    time.sleep(0.05)
    raw.s.sendall(b"< send 123 1 1 >< send 124 2 a b >< send 12")
    time.sleep(0.02)
    raw.s.sendall(b"5 1 ff >\n< send 7FF 0  >")
    got = [(m.arbitration_id, bytes(m.data)) for m in recv_all(viewer, 0.2)
           if m.arbitration_id < 0x700 or m.arbitration_id == 0x7FF]
    assert got == [(0x123, b"\x01"), (0x124, b"\x0a\x0b"), (0x125, b"\xff"),
                   (0x7FF, b"")]


@pytest.mark.timeout(30)
def test_malformed_lines_counted_and_ignored(sim):
    viewer = sim.client()
    raw = Raw(sim.port)
    time.sleep(0.05)
    bad = [b"< send 123 2 1 >", b"< send 123 9 1 2 3 4 5 6 7 8 9 >",
           b"< send 800 1 1 >", b"< send xyz 1 1 >", b"< send 123 1 100 >",
           b"< send >", b"< bogus >", b"garbage outside", b"<>"]
    for line in bad:
        raw.s.sendall(line)
    raw.s.sendall(b"< send 321 1 5 >")
    got = [(m.arbitration_id, bytes(m.data)) for m in recv_all(viewer, 0.2)
           if m.arbitration_id < 0x700]
    assert got == [(0x321, b"\x05")]
    raw.close()
    viewer.shutdown()
    sim.clients.remove(viewer)
    sim.stop()
    assert sim.stats["bus"]["malformed"] == len(bad)
    assert sim.stats["bus"]["frames"] >= 1


@pytest.mark.timeout(30)
def test_client_that_disconnects_or_babbles_leaves_the_others_running(sim):
    host = sim.host_helper()
    host.nmt(0x01)
    # a client that dies mid-line, one that never finishes the handshake, one sending
    # junk
    r1 = Raw(sim.port)
    r1.s.sendall(b"< send 12")
    r1.s.close()
    r2 = socket.create_connection(("127.0.0.1", sim.port))
    r2.sendall(b"\x00\xff\xfe not a socketcand client")
    r3 = Raw(sim.port)
    r3.s.sendall(bytes(range(256)) * 4)
    r3.s.shutdown(socket.SHUT_RDWR)
    r3.s.close()
    time.sleep(0.1)
    tp = host.cycle()
    assert set(tp) == {1, 2}
    assert host.wait_for(lambda m: m.arbitration_id == 0x701, 1, "heartbeat")
    r2.close()
    host.drain(0.05)
    tp = host.cycle()
    assert set(tp) == {1, 2}


@pytest.mark.timeout(30)
def test_can_logger_records_the_bus(sim, tmp_path):
    """python-can's own logger, unchanged, on the hub (as a user would run it)."""
    log = tmp_path / "trace.log"
    cmd = [sys.executable, "-m", "can.logger", "-i", "socketcand", "-c", "vcan0",
           "--bus-kwargs", "host=127.0.0.1", f"port={sim.port}", "-f", str(log)]
    logger = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)
    try:
        time.sleep(1.0)
        host = sim.host_helper()
        host.nmt(0x01)
        for _ in range(5):
            host.cycle()
        time.sleep(0.3)
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            _, err = logger.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            logger.kill()
            logger.communicate()
            raise
    text = log.read_text()
    assert re.search(r"vcan0 181#[0-9A-F]{16}", text), (text[:500], err[-500:])
    assert re.search(r"vcan0 080#01", text)
    assert re.search(r"vcan0 701#05", text)


# ======================================================================= in-process hub

def test_hub_members_see_the_others_frames_in_order():
    r = Reactor()
    hub = Hub(r)
    seen: dict[str, list] = {"a": [], "b": [], "c": []}
    a = hub.attach("a", lambda f: seen["a"].append(f.can_id))

    def b_reacts(f: Frame) -> None:
        seen["b"].append(f.can_id)
        if f.can_id == 0x080:
            # sent from inside a delivery: queued, in order
            b.send(0x181, bytes(8))

    b = hub.attach("b", b_reacts)
    hub.attach("c", lambda f: seen["c"].append(f.can_id), accept=frozenset({0x080}))
    a.send(0x080, b"\x01")
    a.send(0x123, b"")
    assert seen == {"a": [0x181], "b": [0x080, 0x123], "c": [0x080]}
    st = hub.stats()
    assert st["frames"] == 3 and st["bytes"] == 9 and st["bits"] == 65 + 135 + 55
    hub.close()
    r.close()


def test_hub_reject_filter_and_errors_isolated():
    r = Reactor()
    hub = Hub(r)
    seen = []

    def broken(f: Frame) -> None:
        raise RuntimeError("node bug")

    hub.attach("broken", broken)
    hub.attach("ok", lambda f: seen.append(f.can_id), reject=frozenset({0x701}))
    src = hub.attach("src", lambda f: None)
    src.send(0x701, b"\x7f")
    src.send(0x702, b"\x7f")
    assert seen == [0x702]
    assert hub.n_delivery_errors == 2
    hub.close()
    r.close()


def test_hub_port_in_use_is_a_clear_error():
    from firmware_sim.socketcand import PortInUseError
    r = Reactor()
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    port = blocker.getsockname()[1]
    with pytest.raises(PortInUseError, match=f"port {port} .* already in use"):
        SocketcandServer(Hub(r), port=port)
    blocker.close()
    r.close()


# ============================================================================ SocketCAN

_CAN_OK, _CAN_WHY = socketcan_available("vcan0")


@pytest.mark.socketcan
@pytest.mark.skipif(not _CAN_OK,
                    reason=f"SocketCAN variant needs kernel CAN: {_CAN_WHY}")
@pytest.mark.timeout(30)
def test_socketcan_variant_nodes_on_vcan0(sim_factory):
    """The same exchange with the nodes on the kernel's vcan0 (python-can socketcan)."""
    from fwsim_support import Host

    sim = sim_factory("--interface", "socketcan", "--channel", "vcan0", hub=False)
    assert sim.ready_line == "python-can: interface=socketcan channel=vcan0"
    bus = can.Bus(interface="socketcan", channel="vcan0")
    try:
        host = Host(bus)
        host.nmt(0x81)
        host.wait_for(lambda m: m.arbitration_id == 0x701 and m.data == b"\x00", 2,
                      "boot-up")
        host.nmt(0x01)
        tp = host.cycle()
        assert set(tp) == {1, 2}
    finally:
        bus.shutdown()


def test_socketcan_probe_gives_a_reason():
    ok, why = socketcan_available("vcan0")
    assert isinstance(ok, bool) and why


def test_link_bridges_nodes_to_a_python_can_bus():
    """The SocketCAN path's bridge, on python-can's virtual bus (runs without kernel
    CAN)."""
    import struct

    from firmware_sim.config import from_dict
    from firmware_sim.kernel import SocketCanLink
    from firmware_sim.stage import SimulatedStage

    r = Reactor()
    hub = Hub(r)
    chan = f"fwsim-test-{time.monotonic_ns()}"
    SocketCanLink(hub, chan, bus=can.Bus(interface="virtual", channel=chan))
    stage = SimulatedStage(from_dict({"clock": {"mode": "lockstep"}}), r, hub)
    host = can.Bus(interface="virtual", channel=chan)
    try:
        stage.start()
        r.run(until=time.perf_counter() + 0.01)
        boot = [recv for recv in iter(lambda: host.recv(0.01), None)]
        assert {(m.arbitration_id, bytes(m.data)) for m in boot} >= {(0x701, b"\0"),
                                                                    (0x702, b"\0")}
        host.send(msg(0x000, [0x01, 0]))
        host.send(msg(0x080, [1]))
        r.run(until=time.perf_counter() + 0.01)
        got = {m.arbitration_id: bytes(m.data)
               for m in iter(lambda: host.recv(0.01), None)}
        assert {0x181, 0x182} <= set(got)
        assert struct.unpack("<iHH", got[0x181])[1] == 0x0240
    finally:
        stage.stop()
        hub.close()
        host.shutdown()
        r.close()


@pytest.mark.timeout(30)
def test_client_gone_while_frames_are_queued_for_it(sim):
    """A reader that vanishes with a full socket: the write fails, it is dropped, the
    others keep getting every frame."""
    host = sim.host_helper()
    host.nmt(0x01)
    for _ in range(5):
        r = Raw(sim.port)
        r.s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
        for _ in range(200):
            host.cycle()
        r.s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER,
                       b"\x01\x00\x00\x00\x00\x00\x00\x00")
        r.s.close()                          # RST: the next write to it fails
        for _ in range(20):
            assert set(host.cycle()) == {1, 2}
    sim.stop()
    assert sim.stats["loop_errors"] == 0


@pytest.mark.timeout(30)
def test_listener_gets_batches_a_sender_gets_each_frame_at_once():
    """A client that never sent a frame gets its frames in batches (one write per
    LISTENER_BATCH_S), complete and in order; one that sends gets each pass's frames in
    that pass's flush."""
    from firmware_sim.socketcand import LISTENER_BATCH_S

    reactor = Reactor()
    hub, server = _served_hub(reactor)
    member = hub.attach("node", lambda f: None)
    listener = Raw.__new__(Raw)
    sender = Raw.__new__(Raw)
    for r in (listener, sender):
        r.s = socket.create_connection(("127.0.0.1", server.port), timeout=2)
        r.buf = b""
        for cmd in (None, b"< open vcan0 >", b"< rawmode >"):
            if cmd:
                r.s.sendall(cmd)
            reactor.run(until=time.perf_counter() + 0.02)
            r.s.recv(256)
    sender.s.sendall(b"< send 123 1 01 >")
    reactor.run(until=time.perf_counter() + 0.02)
    sender.s.setblocking(False)
    listener.s.setblocking(False)
    reads = {"listener": 0, "sender": 0}
    got = {"listener": b"", "sender": b""}

    def read(name: str, r: Raw) -> None:
        try:
            d = r.s.recv(65536)
        except BlockingIOError:
            return
        reads[name] += 1
        got[name] += d

    n = 40
    t_end = time.perf_counter() + 0.2
    # a frame per 1 ms pass, as a 1 kHz node sends
    for i in range(n):
        member.send(0x181, bytes([i]))
        reactor.run(until=time.perf_counter() + 0.001)
        read("sender", sender)
        read("listener", listener)
    while time.perf_counter() < t_end:
        reactor.run(until=time.perf_counter() + 0.005)
        read("listener", listener)
        read("sender", sender)
    for name in got:
        data = [bytes.fromhex(m.group(4).decode()) for m in FRAME_RE.finditer(got[name])
                if m.group(1) == b"181"]
        assert data == [bytes([i]) for i in range(n)], name
    assert reads["sender"] >= n * 0.8          # about one read per frame
    # the listener's n frames over n ms arrive in batches at most LISTENER_BATCH_S apart
    assert reads["listener"] <= n * 0.001 / LISTENER_BATCH_S + 3
    assert hub.stats()["frames"] == n + 1
    # at exit a held batch still goes out
    member.send(0x181, b"\xff")
    reactor.run(until=time.perf_counter() + 0.001)
    read("listener", listener)                 # the batch just written, or nothing yet
    member.send(0x181, b"\xfe")
    hub.flush_all()
    time.sleep(0.05)
    read("listener", listener)
    tail = [bytes.fromhex(m.group(4).decode())
            for m in FRAME_RE.finditer(got["listener"])]
    assert tail[-2:] == [b"\xff", b"\xfe"]
    for r in (listener, sender):
        r.s.close()
    hub.close()
    reactor.close()


# ============================================================================ limits

def _in_process_client(reactor: Reactor, port: int, rcvbuf: int | None = None) -> Raw:
    """A rawmode client of an in-process hub (the reactor runs between the steps)."""
    r = Raw.__new__(Raw)
    r.s = socket.socket()
    if rcvbuf:
        r.s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    r.s.connect(("127.0.0.1", port))
    r.buf = b""
    for cmd in (None, b"< open vcan0 >", b"< rawmode >"):
        if cmd:
            r.s.sendall(cmd)
        reactor.run(until=time.perf_counter() + 0.02)
        r.s.recv(256)
    return r


def _read_until_echo(r: Raw, reactor: Reactor) -> bytes:
    """Ask for an echo and read up to it, letting the reactor serve meanwhile."""
    r.s.sendall(b"< echo >")
    r.s.setblocking(False)
    chunks = [b""]
    end = time.monotonic() + 20
    while not chunks[-1].endswith(b"< echo >") and time.monotonic() < end:
        try:
            chunks.append(r.s.recv(1 << 20))
        except BlockingIOError:
            reactor.run(until=time.perf_counter() + 0.0005)
    assert chunks[-1].endswith(b"< echo >")
    return b"".join(chunks)


@pytest.mark.timeout(60)
def test_a_listener_that_reads_late_is_kept_and_gets_every_frame():
    """A listener reading nothing while 16 MB of frames pass (4 MiB was the old limit)
    stays connected; the bus never waits for it, and the echo comes after its last
    frame."""
    reactor = Reactor()
    hub, server = _served_hub(reactor)
    node = hub.attach("node", lambda f: None)
    lazy = _in_process_client(reactor, server.port, rcvbuf=4096)
    n = 300_000
    t0 = time.perf_counter()
    slowest = 0.0
    # a pass per 1000 frames, the reactor in between
    for i in range(0, n, 1000):
        for k in range(i, i + 1000):
            node.send(0x181, k.to_bytes(4, "little"))
        t = time.perf_counter()
        reactor.run(until=t + 0.0002)
        slowest = max(slowest, time.perf_counter() - t)
    assert time.perf_counter() - t0 < 30
    assert slowest < 0.5                    # no pass re-copies the whole backlog
    assert hub.stats()["clients_dropped"] == 0
    got = _read_until_echo(lazy, reactor)
    seen = [int.from_bytes(bytes.fromhex(m.group(4).decode()), "little")
            for m in FRAME_RE.finditer(got)]
    assert seen == list(range(n))
    lazy.s.close()
    hub.close()
    reactor.close()


@pytest.mark.timeout(30)
def test_a_listener_over_its_limit_is_dropped_with_a_log_line(monkeypatch, caplog):
    from firmware_sim import socketcand

    monkeypatch.setattr(socketcand, "MAX_LISTENER_BACKLOG_BYTES", 1 << 20)
    reactor = Reactor()
    hub, server = _served_hub(reactor)
    node = hub.attach("node", lambda f: None)
    lazy = _in_process_client(reactor, server.port, rcvbuf=4096)
    other = _in_process_client(reactor, server.port)
    got = b""
    other.s.setblocking(False)
    for _ in range(120):                    # 5 MB
        for _ in range(1000):
            node.send(0x181, bytes(8))
        reactor.run(until=time.perf_counter() + 0.006)
        try:
            # a listener that reads keeps getting them all
            got += other.s.recv(1 << 20)
        except BlockingIOError:
            pass
    assert "too slow" in caplog.text and "a listener" in caplog.text
    s = hub.stats()
    assert s["clients_dropped"] == 1 and s["clients"] == 1
    assert [c["end"][:8] for c in s["client_log"]] == ["too slow"]
    got += _read_until_echo(other, reactor)
    assert len(FRAME_RE.findall(got)) == 120 * 1000
    for r in (lazy, other):
        r.s.close()
    hub.close()
    reactor.close()


@pytest.mark.timeout(30)
def test_clients_on_descriptors_beyond_1024_are_served():
    """select() cannot watch a descriptor >= 1024 (it crashed the hub at ~1015
    clients)."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < 1100:
        pytest.skip(f"RLIMIT_NOFILE hard limit {hard}")
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, 1100), hard))
    reactor = Reactor()
    hub, server = _served_hub(reactor)
    node = hub.attach("node", lambda f: None)
    filler = []
    try:
        while not filler or filler[-1] < 1030:
            filler.append(os.open("/dev/null", os.O_RDONLY))
        r = _in_process_client(reactor, server.port)
        assert max(server._clients) > 1024
        node.send(0x181, b"\x01")
        reactor.run(until=time.perf_counter() + 0.02)
        assert r.frames(0.2) == [(0x181, b"\x01")]
        r.s.close()
    finally:
        for fd in filler:
            os.close(fd)
        hub.close()
        reactor.close()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def test_reactor_timers_are_sub_millisecond_on_epoll():
    """epoll rounds its timeout up to whole ms; the stage's timers need better."""
    reactor = Reactor()
    late = []
    for _ in range(30):
        t = time.perf_counter() + 0.0003
        reactor.call_at(t, lambda t=t: late.append(time.perf_counter() - t))
        reactor.run(until=t + 0.002)
    reactor.close()
    late.sort()
    assert late[len(late) // 2] < 0.0004, late


@pytest.mark.timeout(30)
def test_clients_beyond_the_cap_are_refused_and_the_hub_serves_on(sim_factory,
                                                                   sim_yaml):
    sim = sim_factory("--config", sim_yaml({"bus": {"max_clients": 4}}))
    host = sim.host_helper()                     # client 1
    raws = [Raw(sim.port) for _ in range(3)]     # clients 2..4
    extra = socket.create_connection(("127.0.0.1", sim.port), timeout=2)
    line = extra.recv(256)
    assert line == b"< error too many clients: this bus serves at most 4 >"
    assert extra.recv(256) == b""                # then closed
    extra.close()
    host.nmt(0x01)
    assert set(host.cycle()) == {1, 2}           # the bus serves on
    assert {cid for cid, _ in raws[0].frames(0.2)} >= {0x080, 0x181, 0x182}
    raws.pop().close()                           # a place is free again
    time.sleep(0.1)
    raws.append(Raw(sim.port))
    sim.stop()
    assert "refused: this bus serves at most 4 clients" in sim.stderr_text()
    assert sim.stats["bus"]["clients_refused"] == 1
    for r in raws:
        r.close()
