"""Two fake C-185 drives as a python-can bus (``interface="pumhil_fakedrives"``): the protocol
of docs/protocol.md, minimal, answered synchronously inside ``send`` - no thread, no timing.

NMT start; the CiA 402 steps on each RPDO; on every SYNC a TPDO per drive (position 0, sample
clock + 1000 us); heartbeats every 100 ms of wall time. Knobs (per channel, :func:`configure`)
make them misbehave at a given SYNC count, and every RPDO is logged with the SYNC count it
followed. Used by tests/pumhil/rt/test_loop.py to check the loop's policies frame by frame.
"""

from __future__ import annotations

import struct
import time
from collections import deque
from dataclasses import dataclass, field

import can

INTERFACE = "pumhil_fakedrives"
_SW = {"sod": 0x0240, "ready": 0x0231, "on": 0x0233, "enabled": 0x0237, "fault": 0x0208}


@dataclass
class Fakes:
    drop_x: range = range(0)                 # SYNC counts without X's TPDO
    fault_x_at: int | None = None            # X reports FAULT from this SYNC on
    emcy_y_at: int | None = None             # Y sends EMCY 0x5000 at this SYNC
    heartbeats_until: int | None = None      # no heartbeats after this many SYNCs
    state: dict = field(default_factory=lambda: {1: "sod", 2: "sod"})
    nmt: dict = field(default_factory=lambda: {1: 0x7F, 2: 0x7F})
    syncs: int = 0
    clock_us: int = 0
    rpdos: list = field(default_factory=list)  # (sync count, node, cw, mv)


_FAKES: dict[str, Fakes] = {}


def configure(channel: str, **knobs) -> Fakes:
    _FAKES[channel] = f = Fakes(**knobs)
    return f


def register() -> None:
    import can.interfaces as ifaces

    if INTERFACE not in ifaces.BACKENDS:
        ifaces.BACKENDS[INTERFACE] = ("fakedrives", "FakeDriveBus")
        ifaces.VALID_INTERFACES = frozenset(sorted(ifaces.BACKENDS))
        can.VALID_INTERFACES = ifaces.VALID_INTERFACES


def _msg(cid: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cid, data=data, is_extended_id=False)


class FakeDriveBus(can.BusABC):
    def __init__(self, channel: str, **kwargs):
        self.f = _FAKES[channel]
        self.rx: deque[can.Message] = deque()
        self.next_hb = time.monotonic()
        super().__init__(channel=channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        f, cid, d = self.f, msg.arbitration_id, bytes(msg.data)
        if cid == 0x000 and d[0] == 0x01:
            for n in ((1, 2) if d[1] == 0 else (d[1],)):
                f.nmt[n] = 0x05
        elif cid == 0x080:
            f.syncs += 1
            f.clock_us = (f.clock_us + 1000) & 0xFFFF
            if f.fault_x_at is not None and f.syncs >= f.fault_x_at:
                f.state[1] = "fault"
            if f.emcy_y_at is not None and f.syncs == f.emcy_y_at:
                self.rx.append(_msg(0x082, struct.pack("<HBBi", 0x5000, 0x01, 2, 7)))
            for n in (1, 2):
                if f.nmt[n] == 0x05 and not (n == 1 and f.syncs in f.drop_x):
                    self.rx.append(_msg(0x180 + n, struct.pack("<iHH", 0, _SW[f.state[n]],
                                                               f.clock_us)))
        elif cid in (0x201, 0x202):
            n = cid - 0x200
            cw, mv = struct.unpack("<Hh", d)
            f.rpdos.append((f.syncs, n, cw, mv))
            st = f.state[n]
            if st == "fault":
                return
            if not cw & 0x02:
                f.state[n] = "sod"
            elif cw & 0x0F == 0x06:
                f.state[n] = "ready"
            elif cw & 0x0F == 0x07 and st in ("ready", "enabled"):
                f.state[n] = "on"
            elif cw & 0x0F == 0x0F and st in ("on", "ready", "enabled"):
                f.state[n] = "enabled"

    def _heartbeats(self) -> None:
        f = self.f
        now = time.monotonic()
        if now >= self.next_hb and (f.heartbeats_until is None or f.syncs < f.heartbeats_until):
            for n in (1, 2):
                self.rx.append(_msg(0x700 + n, bytes([f.nmt[n]])))
            self.next_hb = now + 0.1

    def _recv_internal(self, timeout: float | None):
        self._heartbeats()
        if not self.rx and timeout:
            time.sleep(min(timeout, max(0.0, self.next_hb - time.monotonic())))
            self._heartbeats()
        if self.rx:
            return self.rx.popleft(), False
        return None, False
