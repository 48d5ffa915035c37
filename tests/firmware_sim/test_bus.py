"""The userspace bus: the socketcand protocol as python-can's client speaks it, bus
semantics (every member sees the others' frames, never its own), robustness against bad
clients, and the same exchange over kernel SocketCAN where the kernel has it (skipped
otherwise).
"""

from __future__ import annotations

import fcntl
import os
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import termios
import time

import can
import pytest
from fwsim_support import HANG_S, VirtualClock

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


def _serve_until(reactor: Reactor, done, clock=time.perf_counter, what: str = "it") -> None:
    """Run the in-process hub's loop until ``done()`` (as long as that takes)."""
    end = time.monotonic() + HANG_S
    while not done():
        assert time.monotonic() < end, f"{what}: not after {HANG_S} s"
        reactor.run(until=clock() + 0.001)


def _readable(s: socket.socket) -> bool:
    poll = select.poll()  # not select(): it cannot watch a descriptor >= 1024
    poll.register(s, select.POLLIN)
    return bool(poll.poll(0))


class Raw:
    """A hand-made socketcand client on a plain TCP socket."""

    def __init__(self, port: int, handshake: bool = True):
        self.s = socket.create_connection(("127.0.0.1", port), timeout=HANG_S)
        self.s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""
        if handshake:
            assert self.s.recv(256) == b"< hi >"
            self.s.sendall(b"< open vcan0 >")
            assert self.s.recv(256) == b"< ok >"
            self.s.sendall(b"< rawmode >")
            assert self.s.recv(256) == b"< ok >"

    def frames_until(self, done) -> list[tuple[int, bytes]]:
        """``(id, data)`` of every frame read until ``done(frames)`` says so (reading as long
        as that takes)."""
        out: list[tuple[int, bytes]] = []
        end = time.monotonic() + HANG_S
        self.s.settimeout(0.5)
        while not done(out):
            assert time.monotonic() < end, f"not done after {HANG_S} s: {out[-8:]}"
            try:
                d = self.s.recv(65536)
            except TimeoutError:
                continue
            assert d, f"connection closed; frames so far: {out[-8:]}"
            self.buf += d
            tail = 0
            for m in FRAME_RE.finditer(self.buf):
                out.append((int(m.group(1), 16), bytes.fromhex(m.group(4).decode())))
                tail = m.end()
            self.buf = self.buf[tail:]
        return out

    def close(self) -> None:
        self.s.close()


def recv_through(bus: can.BusABC, pred) -> list[can.Message]:
    """Every message ``bus`` receives up to and including the first that ``pred`` accepts."""
    out = []
    end = time.monotonic() + HANG_S
    while not (out and pred(out[-1])):
        left = end - time.monotonic()
        assert left > 0, f"not received after {HANG_S} s; got {out[-8:]}"
        m = bus.recv(min(left, 0.5))
        if m is not None:
            out.append(m)
    return out


def connect_when_free(port: int) -> tuple[Raw, int]:
    """A client that connects once the bus has a place for it (the server frees a place when
    it reads a client's end, in its own time): the client and the refusals it got first."""
    refused = 0
    end = time.monotonic() + HANG_S
    while True:
        r = Raw(port, handshake=False)
        hello = r.s.recv(256)
        if hello == b"< hi >":
            r.s.sendall(b"< open vcan0 >")
            assert r.s.recv(256) == b"< ok >"
            r.s.sendall(b"< rawmode >")
            assert r.s.recv(256) == b"< ok >"
            return r, refused
        assert hello.startswith(b"< error too many clients"), hello
        r.close()
        refused += 1
        assert time.monotonic() < end, f"no place on the bus after {HANG_S} s"
        time.sleep(0.01)


def _in_process_client(reactor: Reactor, port: int, rcvbuf: int | None = None,
                       clock=time.perf_counter) -> Raw:
    """A rawmode client of an in-process hub (its loop runs until each reply has come)."""
    r = Raw.__new__(Raw)
    r.s = socket.socket()
    if rcvbuf:
        r.s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    r.s.connect(("127.0.0.1", port))
    r.buf = b""
    for cmd, reply in ((None, b"< hi >"), (b"< open vcan0 >", b"< ok >"),
                       (b"< rawmode >", b"< ok >")):
        if cmd:
            r.s.sendall(cmd)
        _serve_until(reactor, lambda: _readable(r.s), clock, f"the reply to {cmd!r}")
        assert r.s.recv(256) == reply
    return r


def _read_until_echo(r: Raw, reactor: Reactor, clock=time.perf_counter) -> bytes:
    """Ask for an echo and read up to it, letting the reactor serve meanwhile."""
    r.s.sendall(b"< echo >")
    r.s.setblocking(False)
    got = bytearray()
    end = time.monotonic() + HANG_S
    while not got.endswith(b"< echo >"):
        assert time.monotonic() < end, f"no echo after {HANG_S} s"
        try:
            got += r.s.recv(1 << 20)
        except BlockingIOError:
            reactor.run(until=clock() + 0.0005)
    return bytes(got)


def msg(cid: int, data: bytes | list[int] = b"", ext: bool = False) -> can.Message:
    return can.Message(arbitration_id=cid, data=bytes(data), is_extended_id=ext)


# ========================================================================= the protocol

@pytest.mark.timeout(30)
def test_handshake_replies_alone_and_frame_format(sim):
    # asserts "< hi >", "< ok >", "< ok >" exactly
    raw = Raw(sim.port)
    host = sim.host_helper()
    host.nmt(0x81)                          # boot-ups, then heartbeats
    nmt = (0x000, bytes([0x81, 0]))

    def after_nmt(fs):
        return fs[fs.index(nmt) + 1:] if nmt in fs else []

    frames = after_nmt(raw.frames_until(lambda fs: [c for c, _ in after_nmt(fs)].count(0x701) >= 3))
    assert frames[:2] == [(0x701, b"\x00"), (0x702, b"\x00")]   # boot-ups, then heartbeats
    # the timestamp is wall time (SECS.USECS)
    m = FRAME_RE.search(b"< frame 701 1700000000.123456 7F >")
    assert m is not None
    raw.close()


@pytest.mark.timeout(30)
def test_wrong_channel_refused(sim):
    s = socket.create_connection(("127.0.0.1", sim.port), timeout=HANG_S)
    assert s.recv(256) == b"< hi >"
    s.sendall(b"< open can7 >")
    reply = s.recv(256)
    assert reply.startswith(b"< error") and b"vcan0" in reply
    assert s.recv(256) == b""               # and closed
    with pytest.raises(can.CanError):
        can.Bus(interface="socketcand", host="127.0.0.1", port=sim.port, channel="can7")


@pytest.mark.timeout(30)
def test_two_clients_see_each_other_not_themselves(sim):
    """Each client gets the other's frames, never its own. Each waits for the other's frame
    before it sends, so the bus's order is fixed: a frame echoed to its own sender would come
    before the other client's next frame."""
    a = sim.client()
    b = sim.client()

    def others(ms: list[can.Message]) -> list[tuple[int, bool, bytes]]:
        return [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in ms
                if m.is_extended_id or m.arbitration_id < 0x700]   # not the heartbeats

    a.send(msg(0x123, [1, 2, 3]))
    got_b = recv_through(b, lambda m: m.arbitration_id == 0x123)
    b.send(msg(0x1ABCDEF0, [9], ext=True))
    got_a = recv_through(a, lambda m: m.is_extended_id)
    a.send(msg(0x080, []))                  # an empty payload (a SYNC without counter)
    got_b += recv_through(b, lambda m: m.arbitration_id == 0x080)
    b.send(msg(0x321, [0xB]))               # b's last: after everything a sent
    got_a += recv_through(a, lambda m: m.arbitration_id == 0x321)
    a.send(msg(0x321, [0xA]))               # a's last: after everything b sent
    got_b += recv_through(b, lambda m: m.arbitration_id == 0x321)
    assert others(got_b) == [(0x123, False, b"\x01\x02\x03"), (0x080, False, b""),
                             (0x321, False, b"\x0a")]
    assert others(got_a) == [(0x1ABCDEF0, True, b"\x09"), (0x321, False, b"\x0b")]


@pytest.mark.timeout(30)
def test_malformed_lines_counted_and_ignored(sim):
    viewer = sim.client()
    raw = Raw(sim.port)
    bad = [b"< send 123 2 1 >", b"< send 123 9 1 2 3 4 5 6 7 8 9 >",
           b"< send 800 1 1 >", b"< send xyz 1 1 >", b"< send 123 1 100 >",
           b"< send >", b"< bogus >", b"garbage outside", b"<>"]
    for line in bad:
        raw.s.sendall(line)
    raw.s.sendall(b"< send 321 1 5 >")     # last: what the bad lines put on the bus is before it
    got = [(m.arbitration_id, bytes(m.data))
           for m in recv_through(viewer, lambda m: m.arbitration_id == 0x321)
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
    assert host.wait_for(lambda m: m.arbitration_id == 0x701, what="heartbeat")
    r2.close()
    host.drain(0.05)
    tp = host.cycle()
    assert set(tp) == {1, 2}


@pytest.mark.timeout(60)
def test_can_logger_records_the_bus(sim, tmp_path):
    """python-can's own logger, unchanged, on the hub (as a user would run it). It says when
    its bus is open; its file is written through a buffer, so the host sends frames after the
    ones looked for until the file shows them: then everything before them is in it."""
    log = tmp_path / "trace.log"
    cmd = [sys.executable, "-m", "can.logger", "-i", "socketcand", "-c", "vcan0",
           "--bus-kwargs", "host=127.0.0.1", f"port={sim.port}", "-f", str(log)]
    # its stderr to a file: a pipe nobody reads would stop it once full (python-can warns
    # of every message a read cuts in two)
    err_file = tmp_path / "logger.err"
    # Stopped with Ctrl-C (SIGINT) as a user stops it: a child inherits an ignored SIGINT (a
    # test run started in the background of a shell without job control), a handler not.
    sigint = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with err_file.open("w") as err_out:
            logger = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err_out, text=True,
                                      env={**os.environ, "PYTHONUNBUFFERED": "1"})
    finally:
        signal.signal(signal.SIGINT, sigint)
    try:
        # printed once the socketcand handshake is done (rawmode): every frame from now on
        line = logger.stdout.readline()
        if not line.startswith("Connected to SocketCanDaemonBus"):
            logger.kill()
            raise AssertionError((line, logger.communicate(), err_file.read_text()))
        host = sim.host_helper()
        host.nmt(0x01)
        for _ in range(5):
            host.cycle()
        host.wait_for(lambda m: m.arbitration_id == 0x701 and m.data == b"\x05", HANG_S,
                      "heartbeat of node 1, operational")
        end = time.monotonic() + HANG_S
        while not (log.exists() and b" 7AB#" in log.read_bytes()):
            assert time.monotonic() < end, f"the logger wrote no 7AB frame in {HANG_S} s"
            for _ in range(200):                 # > 8 kB of lines: the buffer's size
                host.send(0x7AB, bytes(8))
            time.sleep(0.05)
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            logger.communicate(timeout=HANG_S)
        except subprocess.TimeoutExpired:
            logger.kill()
            logger.communicate()
            raise
    err = err_file.read_text()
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


def test_several_messages_per_segment_and_split_messages():
    """The server parses what each read brings: several messages in one segment, and a
    message split across two (its start kept until the rest comes). The loop runs only once
    all of a segment is in the server's socket, so each read takes one whole segment."""
    reactor = Reactor()
    hub, server = _served_hub(reactor)
    got: list[tuple[int, bytes]] = []
    hub.attach("node", lambda f: got.append((f.can_id, f.data)))
    raw = _in_process_client(reactor, server.port)
    [client] = server._clients.values()
    reads: list[bytes] = []
    parse = server._parse
    server._parse = lambda c, buf: (reads.append(bytes(buf)), parse(c, buf))[1]

    def segment(data: bytes) -> None:
        raw.s.sendall(data)
        end = time.monotonic() + HANG_S
        while struct.unpack("i", fcntl.ioctl(client.sock.fileno(), termios.FIONREAD,
                                             b"\0" * 4))[0] < len(data):
            assert time.monotonic() < end, "the segment never arrived whole"
            time.sleep(0.001)
        n = len(reads)
        _serve_until(reactor, lambda: len(reads) > n, what="the segment read")

    segment(b"< send 123 1 1 >< send 124 2 a b >< send 12")
    assert reads == [b"< send 123 1 1 >< send 124 2 a b >< send 12"]
    assert got == [(0x123, b"\x01"), (0x124, b"\x0a\x0b")] and client.rbuf == b"< send 12"
    segment(b"5 1 ff >\n< send 7FF 0  >")
    assert reads[1] == b"< send 125 1 ff >\n< send 7FF 0  >"   # the kept start first
    assert got == [(0x123, b"\x01"), (0x124, b"\x0a\x0b"), (0x125, b"\xff"), (0x7FF, b"")]
    assert client.rbuf == b"" and server.n_malformed == 0
    raw.close()
    hub.close()
    reactor.close()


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
        host.wait_for(lambda m: m.arbitration_id == 0x701 and m.data == b"\x00", HANG_S,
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
    from firmware_sim.config import from_dict
    from firmware_sim.kernel import SocketCanLink
    from firmware_sim.stage import SimulatedStage

    r = Reactor()
    hub = Hub(r)
    chan = f"fwsim-test-{time.monotonic_ns()}"
    SocketCanLink(hub, chan, bus=can.Bus(interface="virtual", channel=chan))
    stage = SimulatedStage(from_dict({"clock": {"mode": "lockstep"}}), r, hub)
    host = can.Bus(interface="virtual", channel=chan)
    got: dict[int, bytes] = {}

    def received(*frames: tuple[int, bytes]):
        def done() -> bool:
            while (m := host.recv(0)) is not None:
                got[m.arbitration_id] = bytes(m.data)
            return set(frames) <= set(got.items())
        return done

    try:
        stage.start()
        _serve_until(r, received((0x701, b"\0"), (0x702, b"\0")), what="both boot-ups")
        host.send(msg(0x000, [0x01, 0]))
        host.send(msg(0x080, [1]))
        _serve_until(r, lambda: received()() and {0x181, 0x182} <= set(got), what="both TPDOs")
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


def _frame_data(data: bytes) -> list[bytes]:
    return [bytes.fromhex(m.group(4).decode()) for m in FRAME_RE.finditer(data)]


def _record_writes(server: SocketcandServer, clock) -> list[tuple[object, float, bytes]]:
    """Every write the server offers a client's socket from now on: (client, when, bytes)."""
    writes: list[tuple[object, float, bytes]] = []
    try_send = server._try_send

    def recording(c, data):
        writes.append((c, clock(), bytes(data)))
        return try_send(c, data)

    server._try_send = recording
    return writes


@pytest.mark.timeout(30)
def test_listener_gets_batches_a_sender_gets_each_frame_at_once(vclock):
    """A client that never sent a frame gets its frames in batches: one write at most every
    LISTENER_BATCH_S, none held longer. One that sends gets each loop pass's frames in that
    pass's write. Complete and in order either way; at exit a held batch still goes out. On
    the simulator's virtual clock, a frame a millisecond put by the loop (as a 1 kHz node
    sends): every write at its exact time."""
    from firmware_sim.socketcand import LISTENER_BATCH_S

    reactor = Reactor()
    hub, server = _served_hub(reactor)
    member = hub.attach("node", lambda f: None)
    listener = _in_process_client(reactor, server.port, clock=vclock)
    sender = _in_process_client(reactor, server.port, clock=vclock)
    by_addr = {c.addr: c for c in server._clients.values()}
    c_listen, c_send = by_addr[listener.s.getsockname()], by_addr[sender.s.getsockname()]
    sender.s.sendall(b"< send 123 1 01 >")
    _serve_until(reactor, lambda: c_send.frames_in == 1, vclock, "the sender's frame")
    writes = _record_writes(server, vclock)
    n = 40
    t0 = vclock() + 0.001
    puts: list[float] = []
    for i in range(n):
        reactor.call_at(t0 + i * 0.001,
                        lambda i=i: (member.send(0x181, bytes([i])), puts.append(vclock())))
    reactor.run(until=t0 + n * 0.001 + 2 * LISTENER_BATCH_S)
    assert len(puts) == n
    to = {c: [(t, _frame_data(d)) for cc, t, d in writes if cc is c] for c in (c_listen, c_send)}
    # the sender: each frame in a write of its own, in the pass that put it
    assert to[c_send] == [(t, [bytes([i])]) for i, t in enumerate(puts)]
    # the listener: every frame, in order, in batches
    batches = to[c_listen]
    assert [d for _, frames in batches for d in frames] == [bytes([i]) for i in range(n)]
    assert all(b - a >= LISTENER_BATCH_S - 1e-9 for (a, _), (b, _) in zip(batches, batches[1:]))
    k = 0
    for t, frames in batches:                           # none held longer than a batch
        for _ in frames:
            assert t - puts[k] <= LISTENER_BATCH_S + 1e-9, (k, t - puts[k])
            k += 1
    assert len(batches) <= n * 0.001 / LISTENER_BATCH_S + 1
    assert hub.stats()["frames"] == n + 1
    # at exit a held batch still goes out
    reactor.call_at(vclock() + 0.001, lambda: member.send(0x181, b"\xff"))
    reactor.run(until=vclock() + 0.0015)                # the hold long over: written at once
    member.send(0x181, b"\xfe")                          # just after a batch: held ...
    assert [_frame_data(d) for c, _, d in writes if c is c_listen][-1] == [b"\xff"]
    hub.flush_all()                                     # ... until the exit
    assert [_frame_data(d) for c, _, d in writes if c is c_listen][-1] == [b"\xfe"]
    def read(r: Raw) -> list[bytes]:  # the node's frames (the listener has the sender's too)
        return [d for c, d in r.frames_until(lambda fs: sum(c == 0x181 for c, _ in fs) >= n + 2)
                if c == 0x181]

    assert read(listener) == read(sender) == [bytes([i]) for i in range(n)] + [b"\xff", b"\xfe"]
    for r in (listener, sender):
        r.s.close()
    hub.close()
    reactor.close()


# ============================================================================ limits

@pytest.mark.timeout(60)
def test_a_listener_that_reads_late_is_kept_and_gets_every_frame(vclock):
    """A listener reading nothing while 12 MB of frames pass (4 MiB was the old limit)
    stays connected; the bus never waits for it, no write re-copies its backlog (each hands
    the socket at most one batch: what did not fit stays as it was queued), and the echo
    comes after its last frame. On the virtual clock: a loop pass every 0.2 ms, exactly.
    (benchmarks/bench_sim_timing.py has the wall-clock figures.)"""
    from firmware_sim.socketcand import LISTENER_BATCH_S, _format_frame

    reactor = Reactor()
    hub, server = _served_hub(reactor)
    node = hub.attach("node", lambda f: None)
    lazy = _in_process_client(reactor, server.port, rcvbuf=4096, clock=vclock)
    writes = _record_writes(server, vclock)
    n, per_pass, pass_s = 300_000, 1000, 0.0002
    for i in range(0, n, per_pass):                     # a pass per 1000 frames
        for k in range(i, i + per_pass):
            node.send(0x181, k.to_bytes(4, "little"))
        reactor.run(until=vclock() + pass_s)
    assert hub.stats()["clients_dropped"] == 0
    line = len(_format_frame(Frame(0x181, bytes(4), wall=time.time())))
    batch_bytes = (LISTENER_BATCH_S / pass_s + 1) * per_pass * line
    offered = [len(d) for _, _, d in writes]
    assert len(offered) > 10 and max(offered) <= batch_bytes < n * line / 10
    got = _read_until_echo(lazy, reactor, vclock)
    seen = [int.from_bytes(bytes.fromhex(m.group(4).decode()), "little")
            for m in FRAME_RE.finditer(got)]
    assert seen == list(range(n))
    lazy.s.close()
    hub.close()
    reactor.close()


@pytest.mark.timeout(30)
def test_a_listener_over_its_limit_is_dropped_with_a_log_line(monkeypatch, caplog):
    from firmware_sim import streamserver

    monkeypatch.setattr(streamserver, "MAX_LISTENER_BACKLOG_BYTES", 1 << 20)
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
        _serve_until(reactor, lambda: _readable(r.s), what="the frame")
        assert r.frames_until(lambda fs: fs) == [(0x181, b"\x01")]
        r.s.close()
    finally:
        for fd in filler:
            os.close(fd)
        hub.close()
        reactor.close()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def test_reactor_timers_are_sub_millisecond_on_epoll(monkeypatch):
    """epoll rounds its timeout up to whole milliseconds; the stage's timers need better, so
    the reactor waits with select() (to the microsecond) and polls epoll without waiting. On
    a virtual clock where each wait takes what the kernel makes of it - select() its timeout,
    epoll its timeout rounded up to a whole ms - every 0.3 ms timer runs at its time, never
    early, never late. (benchmarks/bench_sim_timing.py measures the real lateness.)"""
    import math
    import types

    from firmware_sim import reactor as reactor_mod

    clock = VirtualClock()
    monkeypatch.setattr(reactor_mod, "_now", clock)

    def select_wait(r, w, x, timeout=None):
        assert timeout is not None and timeout > 0
        clock.advance(timeout)                          # nothing becomes readable
        return [], [], []

    monkeypatch.setattr(reactor_mod, "select", types.SimpleNamespace(select=select_wait))
    reactor = Reactor()
    epoll = reactor.sel.select

    def epoll_wait(timeout=None):
        if timeout is None or timeout > 0:
            assert timeout is not None, "no timer, no until: would wait for ever"
            clock.advance(math.ceil(timeout * 1000) / 1000)
        return epoll(0)

    reactor.sel.select = epoll_wait
    late = []
    for _ in range(30):
        t = clock() + 0.0003
        reactor.call_at(t, lambda t=t: late.append(clock() - t))
        reactor.run(until=t + 0.002)
    reactor.close()
    assert len(late) == 30 and all(0 <= d < 1e-9 for d in late), late


@pytest.mark.timeout(30)
def test_clients_beyond_the_cap_are_refused_and_the_hub_serves_on(sim_factory,
                                                                   sim_yaml):
    sim = sim_factory("--config", sim_yaml({"bus": {"max_clients": 4}}))
    host = sim.host_helper()                     # client 1
    raws = [Raw(sim.port) for _ in range(3)]     # clients 2..4
    extra = socket.create_connection(("127.0.0.1", sim.port), timeout=HANG_S)
    line = extra.recv(256)
    assert line == b"< error too many clients: this bus serves at most 4 >"
    assert extra.recv(256) == b""                # then closed
    extra.close()
    host.nmt(0x01)
    assert set(host.cycle()) == {1, 2}           # the bus serves on
    raws[0].frames_until(lambda fs: {0x080, 0x181, 0x182} <= {cid for cid, _ in fs})
    raws.pop().close()                           # a place is free again, once the server
    r, refused = connect_when_free(sim.port)     # has read that client's end
    raws.append(r)
    sim.stop()
    assert "refused: this bus serves at most 4 clients" in sim.stderr_text()
    assert sim.stats["bus"]["clients_refused"] == 1 + refused
    for r in raws:
        r.close()
