"""Looking at the drives without enabling one: heartbeats, then encoder readings by SYNC.

Shared by ``pumhil check`` (one reading per axis) and the acceptance script's ``nodes`` step
(the noise over many SYNCs). Only NMT and SYNC frames are ever sent, never an RPDO: a drive
stays in whatever CiA 402 state it is in, its power stage off. A node that is not operational
is started for the reading and put back into its NMT state afterwards.
"""

from __future__ import annotations

import time
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import can

from pumhil.protocol.cobid import cob_id, parse_cob_id
from pumhil.protocol.codec import FrameError, decode_tpdo, encode_nmt, encode_sync
from pumhil.protocol.definitions import Function, NmtCommand, NmtState

__all__ = ["Heard", "listen", "heartbeat_period_s", "nmt_name", "operational", "sync_round",
           "Tpdo", "SOCKETCAND_GRACE_S"]

#: (position counts, statusword, sample time µs): one decoded TPDO1.
Tpdo = tuple[int, int, int]
#: A socketcand server passes frames only once the client's rawmode is set up.
SOCKETCAND_GRACE_S = 0.05
#: Heartbeats per node that measure a period: three intervals, their median. A heartbeat is
#: only ever late, never early: one late beat makes one interval long and the next short, and
#: the median of three is still the period (of two it was the long one).
BEATS_FOR_PERIOD = 4

_NMT_NAMES = {int(s): s.name.lower() for s in NmtState}


@dataclass
class Heard:
    """What a listen heard: each node's heartbeats ``(monotonic s, NMT state)`` and the rest."""

    heartbeats: dict[int, list[tuple[float, int]]] = field(default_factory=dict)
    error_frames: int = 0
    #: frames that are not heartbeats, by function name (``extended``, or the id if unknown)
    other_frames: dict[str, int] = field(default_factory=dict)

    def _other(self, key: str) -> None:
        self.other_frames[key] = self.other_frames.get(key, 0) + 1

    def take(self, msg: can.Message) -> bool:
        """File one frame; True if it was a heartbeat."""
        if msg.is_error_frame:
            self.error_frames += 1
            return False
        if msg.is_extended_id:
            self._other("extended")
            return False
        p = parse_cob_id(msg.arbitration_id)
        if p is None:
            self._other(f"0x{msg.arbitration_id:03X}")
            return False
        fn, node = p
        if fn is Function.HEARTBEAT and node is not None and len(msg.data) == 1:
            self.heartbeats.setdefault(node, []).append((time.monotonic(), msg.data[0]))
            return True
        self._other(fn.name)
        return False


def listen(bus: can.BusABC, seconds: float, *, enough: Collection[int] = ()) -> Heard:
    """Every frame for ``seconds``; with ``enough``, stop early once each of those nodes has
    sent :data:`BEATS_FOR_PERIOD` heartbeats (enough for their state and period)."""
    heard = Heard()
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(min(left, 0.05))
        if msg is None or not heard.take(msg) or not enough:
            continue
        if all(len(heard.heartbeats.get(n, ())) >= BEATS_FOR_PERIOD for n in enough):
            break
    return heard


def heartbeat_period_s(beats: list[tuple[float, int]]) -> float | None:
    """The median interval of a node's heartbeats; None with fewer than
    :data:`BEATS_FOR_PERIOD`."""
    if len(beats) < BEATS_FOR_PERIOD:
        return None
    dts = sorted(b[0] - a[0] for a, b in zip(beats, beats[1:]))
    return dts[len(dts) // 2]


def nmt_name(state: int, unknown: str | None = None) -> str:
    """``operational``, ``pre_operational``...; an unknown state as ``unknown`` or its hex."""
    return _NMT_NAMES.get(state, f"0x{state:02X}" if unknown is None else unknown)


def _send(bus: can.BusABC, function: Function, data: bytes) -> None:
    bus.send(can.Message(arbitration_id=cob_id(function), data=data, is_extended_id=False))


@contextmanager
def operational(bus: can.BusABC, states: dict[int, int],
                failed: list[tuple[int, NmtCommand]]) -> Iterator[None]:
    """Start each node of ``states`` (node id -> its last NMT state) that is not operational
    (NMT START to that node only) and put it back afterwards, whatever happens in between. A
    node that could not be put back is appended to ``failed`` with the command it needed."""
    restore: list[tuple[int, NmtCommand]] = []
    try:
        for node, state in states.items():
            if state == NmtState.OPERATIONAL:
                continue
            _send(bus, Function.NMT, encode_nmt(NmtCommand.START, node))
            restore.append((node, NmtCommand.STOP if state == NmtState.STOPPED
                            else NmtCommand.ENTER_PRE_OPERATIONAL))
        if restore:
            time.sleep(0.02)  # the NMT state change before the first SYNC
        yield
    finally:
        for node, cmd in restore:
            try:
                _send(bus, Function.NMT, encode_nmt(cmd, node))
            except Exception:  # noqa: BLE001 - the caller reports it; never leave it running
                failed.append((node, cmd))


def sync_round(bus: can.BusABC, want: Collection[int], counter: int, window_s: float) -> dict[int, Tpdo]:
    """One SYNC (``counter`` 1..240), then the TPDO1 of each node in ``want`` until all have
    answered or ``window_s`` is over."""
    ids = {cob_id(Function.TPDO1, n): n for n in want}
    _send(bus, Function.SYNC, encode_sync(counter))
    got: dict[int, Tpdo] = {}
    end = time.monotonic() + window_s
    while time.monotonic() < end and len(got) < len(ids):
        msg = bus.recv(0.01)
        if msg is None or msg.arbitration_id not in ids:
            continue
        try:
            got[ids[msg.arbitration_id]] = decode_tpdo(msg.data)
        except FrameError:
            continue
    return got
