"""Bus timing model of the simulated CAN bus (the drive side's own, from docs/protocol-decisions.md).

Nothing here touches a socket: it is arithmetic on bit counts and times, used by the bus (bus
load) and by the stage (when an RPDO's command reaches the motor).

Classic CAN, worst-case bit stuffing, including the 3-bit intermission::

    11-bit id: bits = 47 + 8*DLC + floor((34 + 8*DLC - 1) / 4)
    29-bit id: bits = 67 + 8*DLC + floor((54 + 8*DLC - 1) / 4)

(SYNC DLC 1: 65 bits, heartbeat DLC 1: 65; the bridge's RPDO DLC 4: 95 and TPDO DLC 8: 135, a
CiA 402 TPDO of 6 bytes 115, a CiA 406 TPDO of 4 bytes 95 and a CiA 401 RPDO of 2 bytes 75.)

The PDOs are timed by their own lengths: a node's mapping (its object dictionary, as SDO writes
left it) gives its frames' DLC, so the stage hands the model the frames as they were on the bus.

CAN FD is a *timing model* only (the socketcand transport carries classic frames): the
arbitration phase, CRC delimiter, ACK, EOF and intermission run at the nominal bitrate, the
data phase (ESI, DLC, data, stuff count, CRC with its fixed stuff bits) at the data bitrate.
Dynamic stuffing (SOF to end of data) is counted worst case, floor((L - 1) / 4), and split
between the two phases by where the stuffed bits fall.

Sample-to-actuation latency of node n in one cycle (the decisions doc): the bus time of the
cycle's TPDOs + the host time + the bus time of the RPDOs (id order) up to and including n's.
:class:`CycleModel` computes it on a :class:`BusTimeline`, which serialises frames the way a
CAN bus does: when the bus goes idle, of the frames ready the lowest id goes next, and a frame
on the bus is never pre-empted. With both RPDOs ready at once (the configured host time of the
lockstep clock) that is exactly the formula; with a measured host time per RPDO it is the same
rule applied to the real arrival times.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

__all__ = [
    "FD_LENGTHS",
    "BusLoad",
    "BusTimeline",
    "BusTiming",
    "CycleModel",
    "classic_frame_bits",
    "fd_frame_bits",
    "fd_payload_len",
    "sample_to_actuation_latency_s",
]

#: Payload lengths a CAN FD frame can carry (DLC 0..15).
FD_LENGTHS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def classic_frame_bits(dlc: int, extended: bool = False) -> int:
    """Worst-case stuffed length in bits of a classic CAN data frame, intermission included."""
    if not isinstance(dlc, int) or isinstance(dlc, bool) or not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC must be an int 0..8, got {dlc!r}")
    if extended:
        return 67 + 8 * dlc + (54 + 8 * dlc - 1) // 4
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def fd_payload_len(n_bytes: int) -> int:
    """The smallest CAN FD payload length that holds ``n_bytes`` (a frame is padded to it)."""
    if not isinstance(n_bytes, int) or isinstance(n_bytes, bool) or not 0 <= n_bytes <= 64:
        raise ValueError(f"CAN FD payload must be an int 0..64 bytes, got {n_bytes!r}")
    for n in FD_LENGTHS:
        if n >= n_bytes:
            return n
    raise AssertionError("unreachable")


def fd_frame_bits(n_bytes: int, extended: bool = False) -> tuple[int, int]:
    """Worst-case bits of a CAN FD data frame as ``(nominal_phase_bits, data_phase_bits)``.

    Nominal phase: SOF, identifier, RRS/SRR, IDE, FDF, res, BRS, their stuff bits, then the
    CRC delimiter, ACK slot, ACK delimiter, EOF (7) and intermission (3) -- BRS and the CRC
    delimiter counted at the nominal rate, conservatively (docs/protocol.md 9.2). Data phase:
    ESI, DLC (4), data, stuff bits of that part, stuff count (4), CRC (17 up to 16 bytes, else
    21), fixed stuff bits ceil((4 + crc) / 4). Totals match the Linux kernel's
    ``can_frame_bits()`` worst cases (712 / 736 bits for 64-byte frames).
    """
    n = fd_payload_len(n_bytes)
    arb = 36 if extended else 17
    dyn = arb + 5 + 8 * n  # SOF .. last data bit: the dynamically stuffed region
    stuff_total = (dyn - 1) // 4
    stuff_arb = (arb - 1) // 4
    crc = 17 if n <= 16 else 21
    fixed_stuff = -(-(4 + crc) // 4)
    nominal = arb + stuff_arb + 1 + 1 + 1 + 7 + 3
    data = 5 + 8 * n + (stuff_total - stuff_arb) + 4 + crc + fixed_stuff
    return nominal, data


@dataclass(frozen=True)
class BusTiming:
    """Bit timing of the bus: classic at ``bitrate``, or CAN FD with ``data_bitrate`` (None: no
    bit rate switch, the whole frame at ``bitrate``)."""

    bitrate: int = 1_000_000
    fd: bool = False
    data_bitrate: int | None = None
    _std_s: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _std_bits: tuple[int, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.bitrate, int) or isinstance(self.bitrate, bool) or self.bitrate <= 0:
            raise ValueError(f"bitrate must be a positive int (bit/s), got {self.bitrate!r}")
        if self.data_bitrate is not None:
            if not self.fd:
                raise ValueError("data_bitrate is only meaningful with fd = true")
            if (not isinstance(self.data_bitrate, int) or isinstance(self.data_bitrate, bool)
                    or self.data_bitrate <= 0):
                raise ValueError(f"data_bitrate must be a positive int (bit/s), got "
                                 f"{self.data_bitrate!r}")
        # Precomputed for the hot path: standard-id frames of 0..8 bytes.
        bits = tuple(self.frame_bits(n) for n in range(9))
        secs = tuple(self._time_of(n, False) for n in range(9))
        object.__setattr__(self, "_std_bits", bits)
        object.__setattr__(self, "_std_s", secs)

    def frame_bits(self, n_bytes: int, extended: bool = False) -> int:
        """Total worst-case bits of one frame (both phases for CAN FD)."""
        if self.fd:
            a, d = fd_frame_bits(n_bytes, extended)
            return a + d
        return classic_frame_bits(n_bytes, extended)

    def _time_of(self, n_bytes: int, extended: bool) -> float:
        if self.fd:
            a, d = fd_frame_bits(n_bytes, extended)
            return a / self.bitrate + d / (self.data_bitrate or self.bitrate)
        return classic_frame_bits(n_bytes, extended) / self.bitrate

    def frame_time_s(self, n_bytes: int, extended: bool = False) -> float:
        """Worst-case time one frame occupies the bus, in seconds."""
        if not extended and 0 <= n_bytes <= 8:
            return self._std_s[n_bytes]
        return self._time_of(n_bytes, extended)

    def bits_fast(self, n_bytes: int) -> int:
        """:meth:`frame_bits` for a standard-id frame of 0..8 bytes, from the table."""
        return self._std_bits[n_bytes]


def sample_to_actuation_latency_s(timing: BusTiming, node_ids: Iterable[int],
                                  host_time_s: float, *, tpdo_bytes: int,
                                  rpdo_bytes: int) -> dict[int, float]:
    """The decisions doc's formula, per node: all TPDOs + host time + the RPDOs up to and
    including that node's (id order). Every node sends one TPDO of ``tpdo_bytes`` and gets one
    RPDO of ``rpdo_bytes`` (the bridge: 8 and 4)."""
    ids = sorted(node_ids)
    t_tpdo = len(ids) * timing.frame_time_s(tpdo_bytes)
    t_rpdo = timing.frame_time_s(rpdo_bytes)
    return {n: t_tpdo + host_time_s + (i + 1) * t_rpdo for i, n in enumerate(ids)}


class BusTimeline:
    """A virtual bus: frames offered with ready times, serialised in arbitration order.

    Whenever the bus is idle, of the frames ready the lowest identifier goes next; a frame once
    started is never pre-empted. Offers may come in any order: :meth:`schedule` recomputes the
    whole (short) timeline. Frames started at or before :meth:`freeze` time keep their slot.
    """

    __slots__ = ("timing", "start_s", "_offers", "_fixed", "_sched")

    def __init__(self, timing: BusTiming, start_s: float = -math.inf):
        self.timing = timing
        self.start_s = start_s  # the bus is busy until then (e.g. the end of the cycle's TPDOs)
        self._offers: list[tuple[float, int, float, int]] = []  # ready, can_id, duration, key
        self._fixed: dict[int, tuple[float, float]] = {}
        self._sched: dict[int, tuple[float, float]] = {}

    def offer(self, ready_s: float, can_id: int, n_bytes: int, extended: bool = False) -> int:
        """Add a frame ready at ``ready_s``; returns its key. Call :meth:`schedule` for times."""
        key = len(self._offers)
        self._offers.append((ready_s, can_id, self.timing.frame_time_s(n_bytes, extended), key))
        return key

    def freeze(self, t_s: float) -> None:
        """Frames that have started by ``t_s`` keep their slots from now on (they happened)."""
        for key, (start, end) in self._sched.items():
            if start <= t_s:
                self._fixed[key] = (start, end)

    def schedule(self) -> dict[int, tuple[float, float]]:
        """``{key: (start_s, end_s)}`` for every frame offered."""
        fixed = self._fixed
        busy = sorted(fixed.values())
        todo = sorted((o for o in self._offers if o[3] not in fixed), key=lambda o: (o[0], o[1]))
        out = dict(fixed)
        t = self.start_s
        i = 0
        ready: list[tuple[int, int, float]] = []  # (can_id, key, duration)
        while i < len(todo) or ready:
            if not ready:
                t = max(t, todo[i][0])
            while i < len(todo) and todo[i][0] <= t:
                r, cid, dur, key = todo[i]
                heapq.heappush(ready, (cid, key, dur))
                i += 1
            cid, key, dur = heapq.heappop(ready)
            # Step over fixed frames that overlap [t, t + dur).
            for bs, be in busy:
                if bs < t + dur and be > t:
                    t = be
            out[key] = (t, t + dur)
            t += dur
        self._sched = out
        return out


class CycleModel:
    """One control cycle on the virtual bus: SYNC sample, TPDOs, RPDOs.

    ``begin(t_sample_s, tpdo_bytes)`` opens the cycle. ``add_rpdo(node_id, host_time_s,
    n_bytes)`` offers an RPDO ready at (end of the TPDOs + host time) and returns the modelled
    end of every RPDO of the cycle, ``{key: t_end_s}``: the moment its command acts. Later offers
    can move earlier RPDOs that had not yet started (arbitration), so callers re-read all keys.
    """

    __slots__ = ("timing", "t_sample_s", "tpdo_end_s", "_tl", "_rpdo_node")

    def __init__(self, timing: BusTiming):
        self.timing = timing
        self.t_sample_s = 0.0
        self.tpdo_end_s = 0.0
        self._tl = BusTimeline(timing)
        self._rpdo_node: dict[int, int] = {}

    def begin(self, t_sample_s: float, tpdo_bytes: Sequence[int]) -> None:
        """``tpdo_bytes``: the data bytes of each TPDO the SYNC brought. They are all ready at
        the sample and go back to back, so their order does not move the end of the last."""
        self.t_sample_s = t_sample_s
        self.tpdo_end_s = t_sample_s + sum(self.timing.frame_time_s(n) for n in tpdo_bytes)
        self._tl = BusTimeline(self.timing, start_s=self.tpdo_end_s)
        self._rpdo_node = {}

    def add_rpdo(self, node_id: int, host_time_s: float, n_bytes: int, *,
                 now_s: float | None = None) -> dict[int, float]:
        """Offer node ``node_id``'s RPDO of ``n_bytes``; ``now_s``: frames started by then are
        history."""
        if now_s is not None:
            self._tl.freeze(now_s)
        key = self._tl.offer(self.tpdo_end_s + max(0.0, host_time_s), 0x200 + node_id,
                             n_bytes)
        self._rpdo_node[key] = node_id
        return {k: end for k, (_, end) in self._tl.schedule().items()}

    def node_of(self, key: int) -> int:
        return self._rpdo_node[key]


class BusLoad:
    """Modelled bus load: worst-case bits on the bus over a sliding window, and since start.

    Bits are summed into 10 ms buckets (one comparison per frame on the hot path); the
    window is the last ``window_s`` of whole buckets plus the current one.
    """

    __slots__ = ("bitrate", "window_s", "bucket_s", "_buckets", "_cur", "_cur_bits",
                 "_win_bits", "total_bits", "t0")

    def __init__(self, bitrate: int, window_s: float = 1.0, t0: float = 0.0,
                 bucket_s: float = 0.01):
        self.bitrate = bitrate
        self.window_s = window_s
        self.bucket_s = bucket_s
        self._buckets: deque[tuple[int, int]] = deque()  # (bucket index, bits), closed ones
        self._cur = -1
        self._cur_bits = 0
        self._win_bits = 0
        self.total_bits = 0
        self.t0 = t0

    def add(self, t_s: float, bits: int) -> None:
        self.total_bits += bits
        b = int((t_s - self.t0) / self.bucket_s)
        if b != self._cur:
            self._close(b)
        self._cur_bits += bits

    def _close(self, b: int) -> None:
        if self._cur_bits:
            self._buckets.append((self._cur, self._cur_bits))
            self._win_bits += self._cur_bits
        self._cur = b
        self._cur_bits = 0
        lim = b - int(round(self.window_s / self.bucket_s))
        buckets = self._buckets
        while buckets and buckets[0][0] < lim:
            self._win_bits -= buckets.popleft()[1]

    def load(self, t_s: float) -> float:
        """Fraction of the last ``window_s`` (or of the time since start, if shorter) the bus
        was busy."""
        b = int((t_s - self.t0) / self.bucket_s)
        if b != self._cur:
            self._close(b)
        span = min(self.window_s + (t_s - self.t0) % self.bucket_s, max(t_s - self.t0, 1e-9))
        return (self._win_bits + self._cur_bits) / (self.bitrate * span)

    def mean_load(self, t_s: float) -> float:
        """Fraction of the time since start the bus was busy."""
        return self.total_bits / (self.bitrate * max(t_s - self.t0, 1e-9))
