"""The ``flood`` fault (firmware_sim/faults.py) of a real ``python -m firmware_sim`` on the
lockstep clock: a unixcan host drives the cycles while a socketcand listener records the
bus. Both count the flood's frames in every cycle, and every count is exact - worked out
from the spec (:func:`fwsim_support.flood_expected`), whatever the machine's speed. The
drives answer every cycle as before, the bus statistics count the frames, the fault log
has the flood's start and end."""

from __future__ import annotations

import json
import math
import os
import select
import socket
import struct
import threading
import time
from fractions import Fraction

import can
import pytest
from fwsim_support import HANG_S, flood_expected

from firmware_sim.bustime import classic_frame_bits
from firmware_sim.config import load_sim_config

pytestmark = pytest.mark.timeout(90)

RECORD = struct.Struct("<IB3x8s")
ERR = 0x20000000
PERIOD = load_sim_config().clock.period_s
NODES = (1, 2)


class UnixHost:
    """The host on the simulator's unixcan socket: every frame it receives, in order."""

    def __init__(self, path: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.connect(b"\0" + path[1:].encode())
        self.buf = b""
        self.frames: list[tuple[int, bytes]] = []
        hello = self._read_until(lambda cid: cid & ERR, timeout=HANG_S)
        assert hello, "no unixcan hello"

    def send(self, cid: int, data: bytes) -> None:
        self.sock.sendall(RECORD.pack(cid, len(data), data))

    def _read_until(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while True:
            while len(self.buf) >= 16:
                raw, dlc, data = RECORD.unpack(self.buf[:16])
                self.buf = self.buf[16:]
                if not raw & ERR:
                    self.frames.append((raw, data[:dlc]))
                if pred(raw):
                    return True
            left = end - time.monotonic()
            if left <= 0 or not select.select([self.sock], [], [], left)[0]:
                return False
            data = self.sock.recv(65536)
            if not data:
                return False
            self.buf += data

    def cycle(self, k: int) -> None:
        """SYNC (counter ``k``), both TPDOs back, both RPDOs (operation enabled, 0 V)."""
        self.send(0x080, bytes((k % 240 + 1,)))
        want = {0x180 + n for n in NODES}
        if not self._read_until(lambda cid: want.discard(cid) or not want, timeout=HANG_S):
            raise AssertionError(f"TPDOs missing after SYNC {k}: {self.frames[-8:]}")
        self.rpdos(0x000F)

    def rpdos(self, cw: int) -> None:
        for n in NODES:
            self.send(0x200 + n, struct.pack("<Hh", cw, 0))

    def drain(self, timeout: float = 0.3) -> None:
        self._read_until(lambda cid: False, timeout)

    def close(self) -> None:
        self.sock.close()


def per_cycle(frames: list[tuple[int, bytes]], opens: int, flood_id: int) -> list[int]:
    """The flood's frames after each ``opens`` frame up to the next (a cycle's frames as
    one client saw them); the frames before the first are not in a cycle."""
    out: list[int] = []
    for cid, _ in frames:
        if cid == opens:
            out.append(0)
        elif cid == flood_id and out:
            out[-1] += 1
    return out


def _listen(bus: can.BusABC, got: list[tuple[int, bytes]], stop: threading.Event) -> None:
    while not stop.is_set():
        m = bus.recv(0.05)
        if m is not None:
            got.append((m.arbitration_id, bytes(m.data)))


@pytest.mark.parametrize("how, hz, dlc, flood_id, at, dur", [
    ("cli", 5000, 8, 0x001, 0.1, 0.2),       # 5 a cycle: 1000 frames
    ("yaml", 3333, 2, 0x7FF, 0.0505, 0.1),   # 3 or 4 a cycle, from the 52nd SYNC: 333
])
def test_a_lockstep_flood_is_exact_per_cycle_on_every_client(sim_factory, tmp_path, how, hz,
                                                              dlc, flood_id, at, dur):
    path = f"@fwsim-test-{os.getpid()}-{time.monotonic_ns()}"
    spec = f"flood:at={at},for={dur},id=0x{flood_id:03X},hz={hz},dlc={dlc}"
    if how == "cli":
        args = ["--fault", spec]
    else:
        f = tmp_path / "faults.yaml"
        f.write_text(f"faults:\n  - {{kind: flood, at: {at}, for: {dur}, id: 0x{flood_id:03X}, "
                     f"hz: {hz}, dlc: {dlc}}}\n")
        args = ["--faults", str(f)]
    sim = sim_factory("--unixcan", path, "--lockstep", *args)
    listener = sim.client()
    heard: list[tuple[int, bytes]] = []
    stop = threading.Event()
    t = threading.Thread(target=_listen, args=(listener, heard, stop), daemon=True)
    t.start()
    host = UnixHost(path)
    n = int(round((at + dur) / PERIOD)) + 20
    try:
        host.send(0x000, b"\x01\x00")                  # NMT start all
        for cw in (0x0006, 0x0007, 0x000F):
            host.rpdos(cw)
        host.drain(0.2)
        for k in range(n):
            host.cycle(k)
        # the listener has the whole run once it has the last cycle's TPDOs (the bus's order)
        end = time.monotonic() + HANG_S
        while sum(1 for cid, _ in heard if cid == 0x182) < n:
            assert time.monotonic() < end, f"the listener has not heard all {n} cycles"
            time.sleep(0.01)
    finally:
        stop.set()
        t.join(5)
        host.close()
    assert sim.stop() == 0

    want = flood_expected(hz, at, dur, n, PERIOD)
    total = math.floor(Fraction(str(hz)) * Fraction(str(dur)))
    assert sum(want) == total
    # each client's count in each cycle: the host's cycles open with the first TPDO (the
    # flood's share follows the drives' answers), the listener's with the host's SYNC
    assert per_cycle(host.frames, 0x181, flood_id) == want
    assert per_cycle(heard, 0x080, flood_id) == want
    for frames in (host.frames, heard):
        flood = [d for cid, d in frames if cid == flood_id]
        assert flood == [k.to_bytes(8, "little")[:dlc] for k in range(total)]
    # the drives' protocol as before: both TPDOs every cycle, operation enabled, no EMCY
    tp = [(cid, struct.unpack("<iHH", d)[1]) for cid, d in heard if cid in (0x181, 0x182)]
    assert len(tp) == 2 * n
    assert all(sw & 0x6F == 0x27 for _, sw in tp[2:])
    assert not [cid for cid, _ in heard if cid in (0x081, 0x082)]
    st = sim.stats
    assert st["stage"]["syncs"] == n
    # bus frames like any other: the bus statistics count them (the listener heard every
    # frame since it joined: the few before are the drives' boot-up and heartbeats)
    bits = sum(classic_frame_bits(len(d)) for _, d in heard)
    assert 0 <= st["bus"]["frames"] - len(heard) < 20, (st["bus"]["frames"], len(heard))
    assert 0 <= st["bus"]["bits"] - bits < 20 * classic_frame_bits(8)
    # the fault log: start at the first SYNC at or after `at`, end with every frame
    f = st["faults"]
    assert f["counts"]["flood_frames"] == total
    ev = [e for e in f["events"] if e["kind"] == "flood"]
    first = next(k for k in range(1, n + 1) if (k - 1) * Fraction(str(PERIOD)) >= Fraction(str(at)))
    assert [e["event"] for e in ev] == ["start", "end"]
    assert ev[0]["sync"] == first and ev[0]["id"] == f"0x{flood_id:03X}"
    assert ev[0]["t_s"] == pytest.approx((first - 1) * PERIOD)
    assert ev[1]["frames"] == total
    logged = [json.loads(line.split("firmware_sim fault: ", 1)[1])
              for line in sim.stderr_lines if line.startswith("firmware_sim fault: ")]
    assert [r["event"] for r in logged if r.get("kind") == "flood"] == ["armed", "start", "end"]


def test_a_flood_over_the_bus_rate_is_refused_at_start(sim_factory):
    """hz above what the configured bit rate carries: exit 2, the key and value named
    (and --check, pumhil's validation of --sim-fault, says the same)."""
    bits = classic_frame_bits(8)
    top = 500_000 // bits
    for extra in ([], ["--check"]):
        p = sim_factory("--bitrate", "500000", "--fault", f"flood:at=0,id=0x001,hz={top + 1}",
                        *extra, wait_ready=False)
        assert p.proc.wait(20) == 2
        assert (f"fault hz = {top + 1}: more than the bus carries: a frame of 8 data bytes is "
                f"{bits} bits") in p.stderr_text()
    ok = sim_factory("--bitrate", "500000", "--check", "--fault",
                     f"flood:at=0,id=0x001,hz={top}", wait_ready=False)
    assert ok.proc.wait(20) == 0
