"""pumhil.ops.unixcan: the python-can interface of the simulator's binary transport - its send
and receive and their framing against a scripted server, and against a real simulator: the
drives over it, frames crossing to and from socketcand clients, can.Notifier."""

from __future__ import annotations

import asyncio
import errno
import os
import select
import signal
import socket
import struct
import threading
import time
import tomllib

import can
import pytest
from procs import ROOT, SimServer

from pumhil.ops.unixcan import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG, HELLO, RECORD, REFUSED
from pumhil.protocol.definitions import NmtCommand
from pumhil.rt.drives import BusLost, Drives, open_bus, transient_send_error

pytestmark = pytest.mark.timeout(60)


def rec(can_id: int, data: bytes, flags: int = 0) -> bytes:
    return RECORD.pack(can_id | flags, len(data), data)


def unique() -> str:
    return f"@pumhil-test-{os.getpid()}-{time.monotonic_ns()}"


class Server:
    """A scripted unixcan server: accepts one client, sends what the test says."""

    def __init__(self, hello: bytes | None = rec(0, HELLO, CAN_ERR_FLAG), rcvbuf: int = 0):
        self.path = unique()
        self.lsock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.lsock.bind(b"\0" + self.path[1:].encode())
        self.lsock.listen(1)
        self.hello = hello
        self.rcvbuf = rcvbuf
        self.conn: socket.socket | None = None
        self._t = threading.Thread(target=self._accept, daemon=True)
        self._t.start()

    def _accept(self) -> None:
        conn, _ = self.lsock.accept()
        if self.rcvbuf:
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
        if self.hello is not None:
            conn.sendall(self.hello)
        self.conn = conn

    def client(self, **kw) -> can.BusABC:
        bus = can.Bus(interface="unixcan", channel="vcan0", path=self.path, **kw)
        self._t.join(5)
        assert self.conn is not None
        return bus

    def read(self, n: int, timeout: float = 2.0) -> bytes:
        assert self.conn is not None
        self.conn.settimeout(timeout)
        out = b""
        while len(out) < n:
            try:
                chunk = self.conn.recv(n - len(out))
            except TimeoutError:
                break
            if not chunk:
                break
            out += chunk
        return out

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.lsock.close()


@pytest.fixture
def server():
    s = Server()
    yield s
    s.close()


def test_registered_by_entry_point_in_pyproject():
    eps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]
    assert eps["can.interface"]["unixcan"] == "pumhil.ops.unixcan:UnixCanBus"
    assert "unixcan" in can.VALID_INTERFACES  # python-can found it by the entry point


def test_send_is_one_can_frame_record(server):
    bus = server.client()
    try:
        bus.send(can.Message(arbitration_id=0x201, data=bytearray(b"\x0f\x00\x2c\x01"),
                             is_extended_id=False))
        bus.send(can.Message(arbitration_id=0x1ABCDEF, data=b"", is_extended_id=True))
        bus.send(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=2,
                             is_extended_id=False))
        assert server.read(48) == (rec(0x201, b"\x0f\x00\x2c\x01")
                                   + rec(0x1ABCDEF, b"", CAN_EFF_FLAG)
                                   + RECORD.pack(0x123 | CAN_RTR_FLAG, 2, b""))
        with pytest.raises(can.CanOperationError):
            bus.send(can.Message(arbitration_id=0x1, data=b"x" * 12, is_fd=True))
    finally:
        bus.shutdown()


def test_send_batch_is_the_same_records_in_one_write(server):
    bus = server.client()
    try:
        frames = [can.Message(arbitration_id=0x201, data=bytearray(b"\x0f\x00\x2c\x01"),
                              is_extended_id=False),
                  can.Message(arbitration_id=0x202, data=bytearray(b"\x06\x00\xd4\xfe"),
                              is_extended_id=False)]
        bus.send_batch(frames)
        # the records send() would write, in order
        assert server.read(32, timeout=0.5) == (rec(0x201, b"\x0f\x00\x2c\x01")
                                                + rec(0x202, b"\x06\x00\xd4\xfe"))
        with pytest.raises(can.CanOperationError):  # nothing of a bad batch is sent
            bus.send_batch([frames[0], can.Message(arbitration_id=0x1, data=b"x" * 12,
                                                   is_fd=True)])
        assert server.read(16, timeout=0.2) == b""
    finally:
        bus.shutdown()


def test_records_split_across_reads_and_batched_in_one(server):
    bus = server.client()
    try:
        r = rec(0x181, bytes(range(8)))
        for i in range(16):  # one byte per write, the client reading in between
            server.conn.sendall(r[i:i + 1])
            if i in (3, 9):
                assert bus.recv(0.02) is None  # half a record is not a frame
        m = bus.recv(1)
        assert (m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id) == (0x181, bytes(range(8)), 8, False)
        t0 = time.time()
        batch = b"".join(rec(0x100 + i, bytes([i % 256] * (i % 9))) for i in range(300))
        server.conn.sendall(batch[:1000])     # ends inside a record
        server.conn.sendall(batch[1000:] + rec(0x1FFFF, b"ext", CAN_EFF_FLAG))
        got = []
        while len(got) < 301:
            m = bus.recv(1)
            assert m is not None
            got.append(m)
        assert [(m.arbitration_id, bytes(m.data)) for m in got[:300]] == \
            [(0x100 + i, bytes([i % 256] * (i % 9))) for i in range(300)]
        assert got[-1].is_extended_id and got[-1].arbitration_id == 0x1FFFF
        assert all(m.channel == "vcan0" and m.is_rx and m.timestamp >= t0 - 1 for m in got)
        assert bus.recv(0) is None
    finally:
        bus.shutdown()


def test_control_records_are_never_frames(server):
    bus = server.client()
    try:
        server.conn.sendall(rec(0, b"whatever", CAN_ERR_FLAG) + rec(0x185, b"\x01"))
        m = bus.recv(1)
        assert m.arbitration_id == 0x185
        assert bus.control_records == 1
    finally:
        bus.shutdown()


def test_an_echo_request_and_its_answer(server):
    bus = server.client()
    try:
        token = bus.request_echo()
        assert server.read(16) == rec(0, b"echo" + struct.pack("<I", token), CAN_ERR_FLAG)
        assert bus.echoed == 0
        server.conn.sendall(rec(0x181, b"a") + rec(0, b"echo" + struct.pack("<I", token), CAN_ERR_FLAG))
        assert bus.recv(1).arbitration_id == 0x181          # the frames before it first
        t0 = time.monotonic()
        assert bus.recv(5) is None                          # then the answer ends the wait
        assert time.monotonic() - t0 < 1 and bus.echoed == token
        assert bus.request_echo() == token + 1
    finally:
        bus.shutdown()


def test_recv_0_reads_one_record_so_the_descriptor_stays_ready(server):
    """can.Notifier with an event loop waits on fileno() and calls recv(0) once per wake-up:
    frames must never hide in the client's buffer while the descriptor is quiet."""
    bus = server.client()
    try:
        server.conn.sendall(rec(0x181, b"a") + rec(0x182, b"b") + rec(0x183, b"c"))
        time.sleep(0.05)
        got = []
        for _ in range(3):
            assert select.select([bus.fileno()], [], [], 0.5)[0]
            got.append(bus.recv(0).arbitration_id)
        assert got == [0x181, 0x182, 0x183]
        assert not select.select([bus.fileno()], [], [], 0.05)[0]
    finally:
        bus.shutdown()


def test_the_end_of_the_stream_is_a_lost_bus(server):
    bus = server.client()
    try:
        server.conn.sendall(rec(0x181, b"last") + rec(0x181, b"cut")[:7])
        server.conn.close()
        assert bytes(bus.recv(1).data) == b"last"  # what came before the end still comes
        with pytest.raises(can.CanOperationError, match="closed the connection"):
            bus.recv(1)
        with pytest.raises(can.CanOperationError):
            for _ in range(10):
                bus.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))
                time.sleep(0.01)
        d = Drives(bus, (1, 2))
        with pytest.raises(BusLost):
            d.receive_samples(time.monotonic_ns() + 50_000_000)
    finally:
        bus.shutdown()


def test_a_full_socket_is_enobufs_at_once_as_on_socketcan():
    srv = Server(rcvbuf=4096)  # a simulator that stalled: it reads nothing
    bus = srv.client()
    try:
        bus._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        msg = can.Message(arbitration_id=0x201, data=b"\x0f\x00\x00\x00", is_extended_id=False)
        t0 = time.monotonic()
        with pytest.raises(can.CanOperationError) as exc:
            for _ in range(100_000):
                bus.send(msg)
        assert time.monotonic() - t0 < 5
        assert exc.value.error_code == errno.ENOBUFS and transient_send_error(exc.value)
        with pytest.raises(can.CanTimeoutError):
            bus.send(msg, timeout=0.05)  # with a timeout: waits that long for room
        # the stream stays aligned: the server reads whole records
        data = srv.read(1 << 20, timeout=0.5)
        assert len(data) >= 16 and len(data) % 16 == 0
        assert data[:16] == rec(0x201, b"\x0f\x00\x00\x00")
    finally:
        bus.shutdown()
        srv.close()


def test_connect_errors_say_what_is_wrong():
    with pytest.raises(can.CanInitializationError, match="cannot connect"):
        can.Bus(interface="unixcan", path=unique())
    with pytest.raises(can.CanInitializationError, match="needs path"):
        can.Bus(interface="unixcan", channel="vcan0")
    for hello, text in ((rec(0, REFUSED, CAN_ERR_FLAG), "maximum of clients"),
                        (rec(0x181, b"12345678"), "not a unixcan server"),
                        (rec(0, b"unixcan\x02", CAN_ERR_FLAG), "protocol version 2")):
        srv = Server(hello=hello)
        try:
            with pytest.raises(can.CanInitializationError, match=text):
                can.Bus(interface="unixcan", path=srv.path)
        finally:
            srv.close()


# ---------------------------------------------------------------------------- a real simulator

@pytest.fixture
def sim(no_leftover_processes):
    path = unique()
    s = SimServer("--unixcan", path, "--lockstep", realtime=False)
    s.unixcan = path
    yield s
    s.close()


def test_the_drives_over_unixcan_with_a_socketcand_client_on_the_same_bus(sim):
    uc = open_bus({"interface": "unixcan", "channel": "vcan0", "path": sim.unixcan})
    tcp = open_bus({"interface": "socketcand", "host": "127.0.0.1", "port": sim.port,
                    "channel": "vcan0", "tcp_tune": True})
    try:
        time.sleep(0.05)  # socketcand's rawmode grace
        d = Drives(uc, (1, 2))
        assert d.wait_heartbeats(5.0) == []
        for n in (1, 2):
            d.send_nmt(NmtCommand.START, n)
        for cw in (0x0006, 0x0007, 0x000F):
            d.send_rpdos(cw, 0.0, cw, 0.0)
        for k in range(1, 51):
            d.drain()
            d.send_sync(k)
            assert d.receive_samples(time.monotonic_ns() + 500_000_000), k
            d.send_rpdos(0x000F, 0.1, 0x000F, -0.1)
        assert d.status[0] & 0x6F == 0x27 and d.status[1] & 0x6F == 0x27
        # the socketcand client saw the unixcan client's frames and the drives' answers
        seen: dict[int, int] = {}
        while (m := tcp.recv(1.0)) is not None:
            seen[m.arbitration_id] = seen.get(m.arbitration_id, 0) + 1
        assert seen[0x080] == 50 and seen[0x181] == 50 and seen[0x182] == 50
        assert seen[0x201] == 53 and seen[0x202] == 53
        # and the other way: a socketcand client's frame reaches the unixcan client
        tcp.send(can.Message(arbitration_id=0x3AB, data=b"tcp", is_extended_id=False))
        m = uc.recv(1)
        while m is not None and m.arbitration_id != 0x3AB:
            m = uc.recv(1)
        assert m is not None and bytes(m.data) == b"tcp"
    finally:
        uc.shutdown()
        tcp.shutdown()


def _enable_and_sync(uc: can.BusABC, n: int) -> None:
    def send(cid: int, data: bytes) -> None:
        uc.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

    send(0x000, b"\x01\x00")
    for k in range(1, n + 1):
        send(0x080, bytes([k]))
        time.sleep(0.002)


@pytest.mark.parametrize("mode", ["thread", "asyncio"])
def test_can_notifier_gets_every_frame(sim, mode):
    listener = can.Bus(interface="unixcan", channel="vcan0", path=sim.unixcan)
    uc = can.Bus(interface="unixcan", channel="vcan0", path=sim.unixcan)
    buf = can.BufferedReader()
    try:
        if mode == "thread":
            notifier = can.Notifier(listener, [buf], timeout=0.05)
            _enable_and_sync(uc, 40)
            time.sleep(0.3)
            notifier.stop()
        else:
            async def main() -> None:
                notifier = can.Notifier(listener, [buf], loop=asyncio.get_running_loop())
                await asyncio.to_thread(_enable_and_sync, uc, 40)
                await asyncio.sleep(0.3)
                notifier.stop()

            asyncio.run(main())
        ids: dict[int, int] = {}
        while (m := buf.get_message(0)) is not None:
            ids[m.arbitration_id] = ids.get(m.arbitration_id, 0) + 1
        assert ids[0x080] == 40 and ids[0x181] == 40 and ids[0x182] == 40, ids
    finally:
        listener.shutdown()
        uc.shutdown()


def test_faultbus_wraps_unixcan(sim):
    from pumhil.ops.faultbus import wrap_bus_kwargs

    kw = wrap_bus_kwargs({"interface": "unixcan", "channel": "vcan0", "path": sim.unixcan},
                         ["send_error:after=2,error=enobufs"])
    bus = open_bus(kw)
    try:
        msg = can.Message(arbitration_id=0x080, data=b"\x01", is_extended_id=False)
        bus.send(msg)
        with pytest.raises(can.CanOperationError) as exc:
            bus.send(msg)
        assert transient_send_error(exc.value)
        assert bus.fileno() == bus.inner.fileno()
    finally:
        bus.shutdown()


def test_a_killed_simulator_is_a_lost_bus(sim):
    uc = open_bus({"interface": "unixcan", "channel": "vcan0", "path": sim.unixcan})
    try:
        d = Drives(uc, (1, 2))
        assert d.wait_heartbeats(2.0) == []
        os.kill(sim.proc.pid, signal.SIGKILL)
        sim.proc.wait(5)
        with pytest.raises(BusLost):
            for _ in range(100):
                d.send_sync(1)
                d.receive_samples(time.monotonic_ns() + 20_000_000)
    finally:
        uc.shutdown()


def test_record_format_is_the_simulators():
    import firmware_sim.unixcan as srv
    import pumhil.ops.unixcan as cli

    assert srv.RECORD.format == cli.RECORD.format and srv.RECORD.size == 16
    assert (srv.HELLO, srv.REFUSED) == (cli.HELLO, cli.REFUSED)
    assert (srv.CAN_EFF_FLAG, srv.CAN_RTR_FLAG, srv.CAN_ERR_FLAG) == \
        (cli.CAN_EFF_FLAG, cli.CAN_RTR_FLAG, cli.CAN_ERR_FLAG)
    assert struct.calcsize("=IB3x8s") == 16  # struct can_frame's layout


def test_busy_poll_is_bounded_by_poll_s_and_the_timeout(server):
    bus = server.client(poll_s=0.005)
    try:
        t0 = time.perf_counter()
        assert bus.recv(0.001) is None          # the timeout caps the poll
        assert time.perf_counter() - t0 < 0.004
        t0 = time.perf_counter()
        assert bus.recv(0.02) is None           # polls 5 ms, then sleeps the rest
        assert 0.015 < time.perf_counter() - t0 < 0.2
        threading.Timer(0.002, server.conn.sendall, (rec(0x181, b"p"),)).start()
        m = bus.recv(1.0)                       # comes while polling
        assert m is not None and bytes(m.data) == b"p"
        threading.Timer(0.03, server.conn.sendall, (rec(0x182, b"s"),)).start()
        m = bus.recv(1.0)                       # comes while sleeping
        assert m is not None and bytes(m.data) == b"s"
    finally:
        bus.shutdown()
    for bad in ("fast", -1, 1.0):
        with pytest.raises(can.CanInitializationError, match="poll_s"):
            can.Bus(interface="unixcan", path=unique(), poll_s=bad)
