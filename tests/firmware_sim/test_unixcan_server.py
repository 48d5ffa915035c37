"""The unixcan server (firmware_sim/unixcan.py) of a real ``python -m firmware_sim``, spoken
to with raw Unix sockets: the wire format, framing across reads, frames crossing to and from
socketcand clients, the client cap, malformed records, the socket file, fault injection."""

from __future__ import annotations

import os
import select
import socket
import struct
import time

import can
import pytest
from fwsim_support import HANG_S

pytestmark = pytest.mark.timeout(60)

RECORD = struct.Struct("<IB3x8s")
EFF, RTR, ERR = 0x80000000, 0x40000000, 0x20000000
HELLO = RECORD.pack(ERR, 8, b"unixcan\x01")
REFUSED = RECORD.pack(ERR, 8, b"toomany\x00")


def rec(can_id: int, data: bytes, extended: bool = False) -> bytes:
    return RECORD.pack(can_id | (EFF if extended else 0), len(data), data)


def address(path: str) -> str | bytes:
    return b"\0" + path[1:].encode() if path.startswith("@") else path


class Raw:
    """A unixcan client on a bare socket: its records, reassembled across reads."""

    def __init__(self, path: str, hello: bool = True):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.connect(address(path))
        self.buf = b""
        self.reads = 0
        if hello:
            assert self.records(1, timeout=HANG_S) == [(ERR, 8, b"unixcan\x01")]

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def records(self, n: int | None = None, timeout: float = 1.0) -> list[tuple[int, int, bytes]]:
        """Up to ``n`` records (None: all that come within ``timeout``)."""
        out: list[tuple[int, int, bytes]] = []
        end = time.monotonic() + timeout
        while n is None or len(out) < n:
            while len(self.buf) >= 16 and (n is None or len(out) < n):
                out.append(RECORD.unpack(self.buf[:16]))
                self.buf = self.buf[16:]
            if n is not None and len(out) >= n:
                break
            left = end - time.monotonic()
            if left <= 0 or not select.select([self.sock], [], [], left)[0]:
                break
            data = self.sock.recv(65536)
            if not data:
                break
            self.reads += 1
            self.buf += data
        return out

    def frames(self, timeout: float = 0.3) -> list[tuple[int, bytes]]:
        return [(raw, data[:dlc]) for raw, dlc, data in self.records(None, timeout)]

    def frames_until(self, done) -> list[tuple[int, bytes]]:
        """Every frame read until ``done(frames)`` (as long as that takes)."""
        out: list[tuple[int, bytes]] = []
        end = time.monotonic() + HANG_S
        while not done(out):
            assert time.monotonic() < end, f"not done after {HANG_S} s: {out[-8:]}"
            out += [(raw, data[:dlc]) for raw, dlc, data in self.records(1, timeout=0.5)]
        return out

    def eof(self, timeout: float = 2.0) -> bool:
        if not select.select([self.sock], [], [], timeout)[0]:
            return False
        try:
            return self.sock.recv(65536) == b""
        except ConnectionResetError:
            return True

    def close(self) -> None:
        self.sock.close()


def recv_until(bus: can.BusABC, pred, timeout: float = HANG_S) -> can.Message:
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        m = bus.recv(left)
        if m is not None and pred(m):
            return m
    raise AssertionError("frame not received")


def test_ready_line_hello_and_the_socket_file(sim_factory, tmp_path):
    path = str(tmp_path / "bus.sock")
    sim = sim_factory("--unixcan", path)
    assert sim.ready_line == (f"python-can: interface=socketcand host=127.0.0.1 port={sim.port} "
                              f"channel=vcan0 unixcan={path}")
    c = Raw(path)  # the hello is the first record
    c.close()
    assert sim.stop() == 0
    assert not os.path.exists(path)  # removed at exit
    assert sim.stats["bus"]["unixcan"]["clients_total"] == 1


def test_frames_cross_between_unixcan_and_socketcand_both_ways(sim_factory):
    path = f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}"
    sim = sim_factory("--unixcan", path)
    tcp = sim.client()
    uc = Raw(path)
    uc.send(rec(0x123, b"\x01\x02\x03"))
    m = recv_until(tcp, lambda m: m.arbitration_id == 0x123)
    assert bytes(m.data) == b"\x01\x02\x03" and not m.is_extended_id
    tcp.send(can.Message(arbitration_id=0x1ABCDE, data=b"xyz", is_extended_id=True))
    tcp.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
    got = uc.frames_until(lambda fs: (0x7FF, b"") in fs)
    assert (EFF | 0x1ABCDE, b"xyz") in got
    # never its own frame back: it would have come before tcp's, which followed it on the bus
    assert all(raw & 0x7FF != 0x123 for raw, _ in got)
    # a second unixcan client sees the first one's frames, and the other way round
    uc2 = Raw(path)
    uc.send(rec(0x100, b"a"))
    uc2.send(rec(0x101, b"b"))
    uc2.frames_until(lambda fs: (0x100, b"a") in fs)
    uc.frames_until(lambda fs: (0x101, b"b") in fs)
    sim.stop()
    st = sim.stats["bus"]["unixcan"]
    assert st["clients_total"] == 2 and st["malformed"] == 0


def test_records_split_across_writes_and_batched_in_one(sim_factory):
    path = f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}"
    sim = sim_factory("--unixcan", path)
    tcp = sim.client()
    uc = Raw(path)
    time.sleep(0.05)
    r = rec(0x321, b"\xAA\xBB")
    uc.send(r[:5])          # a record in three pieces, with the server reading in between
    time.sleep(0.05)
    uc.send(r[5:11])
    time.sleep(0.05)
    uc.send(r[11:] + rec(0x322, b"\x01"))
    batch = b"".join(rec(0x400 + i, bytes([i] * (i % 9))) for i in range(50))
    uc.send(batch)          # fifty records in one write, delivered in order
    seen = []
    end = time.monotonic() + 3
    while len(seen) < 52 and time.monotonic() < end:
        m = tcp.recv(0.5)
        if m is not None and 0x300 <= m.arbitration_id < 0x500:  # not the drives' heartbeats
            seen.append((m.arbitration_id, bytes(m.data)))
    assert seen[:2] == [(0x321, b"\xAA\xBB"), (0x322, b"\x01")]
    assert seen[2:] == [(0x400 + i, bytes([i] * (i % 9))) for i in range(50)]


def test_a_unixcan_host_drives_the_stage_and_gets_both_tpdos_in_one_read(sim_factory):
    path = f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}"
    sim = sim_factory("--unixcan", path, "--lockstep")
    uc = Raw(path)
    uc.send(rec(0x000, b"\x01\x00"))  # NMT start all
    for cw in (0x0006, 0x0007, 0x000F):
        uc.send(rec(0x201, struct.pack("<Hh", cw, 0)) + rec(0x202, struct.pack("<Hh", cw, 0)))
    for k in range(1, 21):
        uc.send(rec(0x080, bytes([k])))
        got, read_of = {}, {}
        while set(got) != {0x181, 0x182}:
            records = uc.records(1, timeout=HANG_S)
            assert records, f"TPDOs missing after SYNC {k}: {got}"
            for raw, dlc, data in records:
                if raw & 0x780 != 0x700:             # not a heartbeat (on the wall clock
                    got[raw] = data[:dlc]            # before the first SYNC)
                    read_of[raw] = uc.reads
        assert set(got) == {0x181, 0x182}, got
        # one write per loop pass: both TPDOs together, in one read
        assert read_of[0x181] == read_of[0x182]
        _, sw, _ = struct.unpack("<iHH", got[0x181])
        if k > 1:
            assert sw & 0x6F == 0x27   # operation enabled
        uc.send(rec(0x201, struct.pack("<Hh", 0x000F, 0)) + rec(0x202, struct.pack("<Hh", 0x000F, 0)))
    sim.stop()
    assert sim.stats["stage"]["syncs"] == 20


def test_malformed_records_are_counted_and_ignored(sim_factory):
    path = f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}"
    sim = sim_factory("--unixcan", path)
    tcp = sim.client()
    uc = Raw(path)
    time.sleep(0.05)
    uc.send(RECORD.pack(0x123 | RTR, 0, b"") + RECORD.pack(0x124, 9, b"12345678")
            + RECORD.pack(ERR, 8, b"unixcan\x01") + rec(0x125, b"ok"))
    m = recv_until(tcp, lambda m: 0x123 <= m.arbitration_id <= 0x125)
    assert (m.arbitration_id, bytes(m.data)) == (0x125, b"ok")
    sim.stop()
    assert sim.stats["bus"]["unixcan"]["malformed"] == 3


def test_clients_beyond_the_cap_are_refused(sim_factory, sim_yaml):
    path = f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}"
    sim = sim_factory("--config", sim_yaml({"bus": {"max_clients": 2}}), "--unixcan", path)
    a, b = Raw(path), Raw(path)
    extra = Raw(path, hello=False)
    assert extra.records(1, timeout=HANG_S) == [RECORD.unpack(REFUSED)]
    assert extra.eof()
    a.send(rec(0x111, b"x"))
    b.frames_until(lambda fs: (0x111, b"x") in fs)  # the bus serves on
    a.close()
    # a place is free again, once the server has read a's end (in its own time)
    refused, end = 0, time.monotonic() + HANG_S
    while True:
        c = Raw(path, hello=False)
        first = c.records(1, timeout=HANG_S)
        c.close()
        if first != [RECORD.unpack(REFUSED)]:
            break
        refused += 1
        assert time.monotonic() < end, f"no place on the bus after {HANG_S} s"
        time.sleep(0.01)
    assert first == [(ERR, 8, b"unixcan\x01")]
    sim.stop()
    assert "refused: this bus serves at most 2 unixcan clients" in sim.stderr_text()
    assert sim.stats["bus"]["unixcan"]["clients_refused"] == 1 + refused


def test_a_listener_gets_every_frame_in_batches(sim_factory):
    path = f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}"
    sim = sim_factory("--unixcan", path)
    tcp = sim.client()
    listener = Raw(path)  # never sends: a listener
    for i in range(200):
        tcp.send(can.Message(arbitration_id=0x300 + i % 16, data=bytes([i]), is_extended_id=False))
    got = [d for raw, d in listener.frames_until(lambda fs: (0x307, bytes([199])) in fs)
           if 0x300 <= raw < 0x310]
    assert got == [bytes([i]) for i in range(200)]
    assert listener.reads < 200  # batched, not one write per frame


def test_a_stale_socket_file_is_replaced_and_anything_else_refused(sim_factory, tmp_path):
    path = str(tmp_path / "stale.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(path)
    s.close()  # the file of a socket nobody listens on: a killed simulator's
    sim = sim_factory("--unixcan", path)
    Raw(path).close()
    other = sim_factory("--unixcan", path, wait_ready=False)  # in use
    assert other.proc.wait(20) == 2
    assert "already in use" in other.stderr_text()
    sim.stop()
    plain = tmp_path / "plain"
    plain.write_text("not a socket")
    third = sim_factory("--unixcan", str(plain), wait_ready=False)
    assert third.proc.wait(20) == 2
    assert "not a socket" in third.stderr_text()
    assert plain.read_text() == "not a socket"


def test_unixcan_serves_the_userspace_hub_only(sim_factory):
    p = sim_factory("--interface", "socketcan", "--unixcan", "@x", hub=False, wait_ready=False)
    assert p.proc.wait(20) == 2
    assert "--unixcan serves the userspace hub" in p.stderr_text()


def test_disconnect_fault_closes_the_unixcan_host_and_keeps_the_listener(sim_factory):
    path = f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}"
    sim = sim_factory("--unixcan", path, "--lockstep", "--fault", "disconnect:at=0.005")
    tcp = sim.client()
    uc = Raw(path)
    time.sleep(0.05)
    uc.send(rec(0x000, b"\x01\x00"))
    closed = False
    for k in range(1, 20):
        try:
            uc.send(rec(0x080, bytes([k])))
        except (BrokenPipeError, ConnectionResetError):
            closed = True
            break
        uc.records(2, timeout=0.5)
        if uc.eof(0.01):
            closed = True
            break
    assert closed
    # the socketcand listener is still on the bus
    assert recv_until(tcp, lambda m: m.arbitration_id == 0x080) is not None
    sim.stop()
    assert sim.stats["faults"]["events"][-1]["clients"] == 1


def test_what_a_client_sent_before_it_left_still_goes_on_the_bus():
    """A host sends its last frames (NMT stop, one per node) and closes at once; a drive's
    answer to the first finds it gone (EPIPE). The second must reach the bus all the same."""
    import selectors

    from firmware_sim.hub import Hub
    from firmware_sim.reactor import Reactor
    from firmware_sim.unixcan import UnixCanServer

    reactor = Reactor()
    hub = Hub(reactor)
    server = UnixCanServer(hub, f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}")
    seen: list[int] = []
    node = hub.attach("node", lambda f: (seen.append(f.can_id),
                                        f.can_id == 0x000 and node.send(0x701, b"\x04")))
    try:
        client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        client.connect(address(server.path))
        reactor.run(until=time.perf_counter() + 0.05)  # accepted, hello sent
        assert client.recv(16) == HELLO
        [c] = server._clients.values()
        client.send(rec(0x000, b"\x02\x01"))
        time.sleep(0.01)
        server._on_client(c, selectors.EVENT_READ)     # read: the node answers, queued
        client.send(rec(0x000, b"\x02\x02"))           # the second, then gone
        client.close()
        hub.flush()                                    # the answer's send fails
        reactor.run(until=time.perf_counter() + 0.05)
        assert seen == [0x000, 0x000]
        assert server.client_log == [{"client": c.name, "frames_in": 2, "frames_out": 1,
                                      "end": "closed"}]
    finally:
        hub.close()
        reactor.close()


def test_an_echo_comes_after_every_frame_queued_for_the_client(sim_factory):
    # lockstep, X's TPDO dropped at the 3rd SYNC: the echo asked right after that SYNC comes
    # after Y's TPDO and tells the host that X's will not come (it never does)
    path = f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}"
    sim = sim_factory("--unixcan", path, "--lockstep", "--fault", "drop:frame=tpdo,axis=x,at=0.002")
    uc = Raw(path)
    uc.send(rec(0x000, b"\x01\x00"))  # NMT start all
    for k in range(1, 5):
        token = struct.pack("<I", 1000 + k)
        uc.send(rec(0x080, bytes([k])) + RECORD.pack(ERR, 8, b"echo" + token))
        seen = []
        while not seen or seen[-1] != (ERR, b"echo" + token):
            records = uc.records(1, timeout=HANG_S)
            assert records, f"no echo after SYNC {k}: {seen}"
            seen += [(raw, data[:dlc]) for raw, dlc, data in records if raw & 0x780 != 0x700]
        ids = [raw for raw, _ in seen[:-1]]
        assert ids == ([0x182] if k == 3 else [0x181, 0x182]), (k, seen)
    sim.stop()
    assert sim.stats["bus"]["unixcan"]["malformed"] == 0
