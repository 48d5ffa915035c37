"""One simulated PI C-185 drive: a CANopen (CiA 301) node with a CiA 402 state machine.

Implemented from docs/protocol-decisions.md, as the firmware would be; it never sees the
host's code. The node talks to the world through a :class:`DriveIO` (the stage: bus,
clock, encoder, output stage) so it can also be driven frame by frame in a unit test.

Frames (node id n; little-endian)::

    NMT       0x000      DLC 2  [command, node (0 = all)]  01 start, 02 stop, 80 pre-op,
                                81 reset node, 82 reset communication
    SYNC      0x080      DLC 1  [counter 1..240]
    EMCY      0x080+n    DLC 8  [code u16, error register u8, source u8, detail i32]
    TPDO1     0x180+n    DLC 8  [position_counts i32, statusword u16,
                                 sample_time_us u16]
    RPDO1     0x200+n    DLC 4  [controlword u16, command_mv i16]
    heartbeat 0x700+n    DLC 1  [NMT state]  00 boot-up, 04 stopped, 05 operational,
                                7F pre-op

Choices the decisions doc left to the firmware, as docs/protocol.md (the authority) has
adopted them (its section numbers in brackets where it adds rules):

* EMCY ``source`` is the node id of the drive that raised it. ``detail``: 0x8250 the
  time since the last valid RPDO in us; 0x8130 the time since the last SYNC in us;
  0xFF01/0xFF02 the position in counts when the switch tripped; 0x5000 what the injector
  passed; 0x0000 zero. Error register: 0x11 (generic + communication) for 0x8250/0x8130,
  0x81 (generic + manufacturer) for the limit switches, 0x01 for 0x5000, 0x00 with
  0x0000.
* Statusword values: switch-on-disabled 0x0240, ready to switch on 0x0231, switched on
  0x0233, operation enabled 0x0237, fault 0x0208 (bit 9 remote always set; bit 4 voltage
  enabled and bit 5 quick stop inactive in the three powered states), plus bit 8 while a
  watchdog fault is latched and bits 11/14/15 while a limit switch is active.
* Controlword: the CiA 402 command masks. ``0x000F`` from ready to switch on goes
  straight to operation enabled (402's "switch on + enable operation"). Quick stop
  (bit 2 = 0) and disable voltage (bit 1 = 0) go to switch-on-disabled with the output
  at 0. A controlword with bit 7 set is only a fault reset (rising edge, in fault); in
  other states it does nothing.
* A limit switch faults the drive when it becomes active in operation enabled. On a
  switch in any other state, or re-enabled while on one, only commands that drive away
  from it act.
* SYNC lost (0x8130): on the real-time clock, an RPDO in operation enabled after SYNCs
  had run and then stopped for ``watchdog_periods`` periods. If RPDOs stop too, the
  command watchdog (0x8250) is what trips.
* Frames not for this node (other nodes' PDOs, heartbeats, EMCYs, SDOs) are ignored
  silently. Counted as *unknown*: extended ids, unimplemented services addressed to this
  node (RPDO2..4, SDO), frames in no CANopen function of the predefined set, unknown NMT
  commands, other producers using this node's TPDO/EMCY/heartbeat ids. Counted as
  *malformed*: a known id with the wrong DLC, a SYNC counter outside 1..240.
* EMCY is not sent in NMT stopped (CiA 301); heartbeats are. Once in FAULT, further
  fault conditions are latched without an EMCY [6.5].
* Heartbeats run on the wall clock; on the lockstep clock they move to the SYNCs' clock
  at the first SYNC (:meth:`DriveNode.on_clock`): a lockstep run is a pure simulation.
* A persisting (injected) hardware fault faults again right after a fault reset (EMCY
  0x0000 then 0x5000) and after RESET_NODE [6.3, 3.1]; other faults are cleared by
  either.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

__all__ = [
    "CanFrame",
    "DriveIO",
    "DriveNode",
    "DriveParams",
    "EMCY_ERROR_RESET",
    "EMCY_HARDWARE",
    "EMCY_LIMIT_NEG",
    "EMCY_LIMIT_POS",
    "EMCY_SYNC_LOST",
    "EMCY_WATCHDOG",
    "Nmt",
    "State",
    "decode_emcy",
    "decode_tpdo",
    "encode_rpdo",
]

# COB-ID bases
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
HEARTBEAT_BASE = 0x700

# NMT commands
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PREOP = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMM = 0x82

# EMCY codes and error register bits
EMCY_ERROR_RESET = 0x0000
EMCY_WATCHDOG = 0x8250
EMCY_SYNC_LOST = 0x8130
EMCY_LIMIT_POS = 0xFF01
EMCY_LIMIT_NEG = 0xFF02
EMCY_HARDWARE = 0x5000
ERR_GENERIC = 0x01
ERR_COMMUNICATION = 0x10
ERR_MANUFACTURER = 0x80

# Statusword bits
SW_READY = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OP_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE = 1 << 4
SW_QUICK_STOP = 1 << 5
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_WATCHDOG = 1 << 8
SW_REMOTE = 1 << 9
SW_LIMIT = 1 << 11
SW_LIMIT_POS = 1 << 14
SW_LIMIT_NEG = 1 << 15

COMMAND_LIMIT_MV = 10000

_TPDO = struct.Struct("<iHH")
_RPDO = struct.Struct("<Hh")
_EMCY = struct.Struct("<HBBi")

#: Lockstep: this many heartbeat periods of wall time without a SYNC (and no NMT stop), and the
#: heartbeat goes back to the wall clock: a host gone. Far longer than any stall of a host's
#: stepping, which must change nothing.
SYNC_QUIET_PERIODS = 20


class Nmt(enum.IntEnum):
    """NMT states as the heartbeat carries them."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class State(enum.Enum):
    """CiA 402 power state machine states (the ones this drive has)."""

    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    FAULT = "fault"


_SW_POWERED = SW_REMOTE | SW_QUICK_STOP | SW_VOLTAGE | SW_READY
_SW_OF_STATE = {
    State.SWITCH_ON_DISABLED: SW_REMOTE | SW_SWITCH_ON_DISABLED,             # 0x0240
    State.READY_TO_SWITCH_ON: _SW_POWERED,                                   # 0x0231
    State.SWITCHED_ON: _SW_POWERED | SW_SWITCHED_ON,                         # 0x0233
    State.OPERATION_ENABLED: _SW_POWERED | SW_SWITCHED_ON | SW_OP_ENABLED,   # 0x0237
    State.FAULT: SW_REMOTE | SW_FAULT,                                       # 0x0208
}
_POWERED = (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED)
_OPERATIONAL = Nmt.OPERATIONAL
_OP_ENABLED = State.OPERATION_ENABLED
_pack_tpdo = _TPDO.pack


def i32(v: int) -> int:
    """Wrap an integer to int32 (the encoder count is free-running)."""
    return ((v + 0x80000000) & 0xFFFFFFFF) - 0x80000000


def decode_tpdo(data: bytes) -> tuple[int, int, int]:
    """``(position_counts, statusword, sample_time_us)`` of a TPDO1 payload."""
    return _TPDO.unpack(data)


def encode_rpdo(controlword: int, command_mv: int) -> bytes:
    return _RPDO.pack(controlword, command_mv)


def decode_emcy(data: bytes) -> tuple[int, int, int, int]:
    """``(code, error_register, source, detail)`` of an EMCY payload."""
    return _EMCY.unpack(data)


#: Set-point units per volt of the command objects this firmware drives its +-10 V output
#: with: the bridge's mV, CiA 402 target torque in per mille of the rated torque (the rated
#: torque is 1 V; clamped to 0x6072 max torque, per mille), target velocity (0.1 mV a unit),
#: CiA 401's 16-bit analog output (0x7FFF = +10 V).
UNITS_PER_V = {(0x2000, 0): 1000.0, (0x6071, 0): 1000.0, (0x60FF, 0): 10000.0, (0x6411, 1): 3276.7}
#: Device types (0x1000, low 16 bits): which profile a dictionary's node implements.
PROFILE_402, PROFILE_401, PROFILE_406 = 0x192, 0x191, 0x196


@dataclass(frozen=True)
class DriveParams:
    heartbeat_ms: int = 100
    watchdog_periods: int = 5
    #: The SYNC period the wall-time watchdog multiplies (1 ms at 1 kHz).
    period_s: float = 0.001
    limit_switch_mm: float = 9.9
    #: Wall-time watchdog and SYNC-lost check (the real-time clock); off in lockstep.
    realtime: bool = True


class CanFrame(Protocol):
    """A frame off the bus: ``t`` its arrival (wall clock), ``seq`` its bus-wide order
    (the node hands it back to its DriveIO as it got it)."""

    can_id: int
    data: bytes
    extended: bool
    t: float
    seq: int


class Cancellable(Protocol):
    def cancel(self) -> None: ...


class DriveIO(Protocol):
    """What a node needs from the stage around it: its only way out.

    The node calls these on every use (it keeps no copies), so a stage may rewire its
    own DriveIO object, e.g. set ``send`` once the node is attached to a bus."""

    #: Puts a frame on the bus; what it returns is handed back in :meth:`tpdo_sent`.
    def send(self, can_id: int, data: bytes) -> Any: ...
    #: The node's world clock (plant time), us.
    def now_us(self) -> int: ...
    #: ``time.perf_counter()``: heartbeats and the wall-clock watchdog.
    def wall(self) -> float: ...
    def call_at(self, t_wall: float, fn: Callable[[], None]) -> Cancellable: ...
    #: Encoder counts latched at this SYNC, and the plant time of that sample in us.
    def sample(self, axis: int, sync: CanFrame) -> tuple[int, int]: ...
    def tpdo_sent(self, axis: int, sync: CanFrame, tpdo: Any) -> None: ...
    #: The output stage. ``rpdo``: the command acts at that frame's modelled arrival;
    #: ``None``: at once (fault reaction, NMT), dropping commands not yet acted on.
    def output(self, axis: int, volts: float, rpdo: CanFrame | None) -> None: ...
    #: The true position, for an EMCY's detail.
    def position_counts(self, axis: int) -> int: ...


class DriveNode:
    """A simulated C-185 on node ``node_id`` driving axis ``axis`` (0 = x, 1 = y)."""

    def __init__(self, node_id: int, axis: int, params: DriveParams, io: DriveIO,
                 od: Any = None):
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id must be 1..127, got {node_id}")
        self.node_id = node_id
        #: ``od``: a :class:`firmware_sim.od.NodeDictionary` (standard CANopen profiles:
        #: an SDO server, PDOs as mapped by SDO); None: the bridge of docs/protocol.md
        self.od = od
        self.axis = axis
        self.p = params
        self.io = io
        n = node_id
        self.emcy_id = EMCY_BASE + n
        self.tpdo_id = TPDO1_BASE + n
        self.rpdo_id = RPDO1_BASE + n
        self.hb_id = HEARTBEAT_BASE + n
        self._pack_tpdo: Callable[[int, int, int], bytes] = _pack_tpdo
        self._rpdo_dlc = 4
        self._unpack_rpdo: Callable[[bytes], tuple[int, int]] = _RPDO.unpack
        self._units_per_v = 1000.0
        self._units_limit = float("inf")
        #: CiA 401/406 modules have no CiA 402 state machine: an RPDO's command acts whenever
        #: the node is operational
        self.state_machine = True
        self._pdo = None if od is None else _OdPdos(self, od)
        self._mine_unknown = {0x300 + n, 0x400 + n, 0x500 + n, 0x600 + n,
                              self.emcy_id, self.tpdo_id, self.hb_id,
                              0x280 + n, 0x380 + n, 0x480 + n, 0x580 + n}
        self._wd_timeout_s = params.watchdog_periods * params.period_s
        self._wd_periods = params.watchdog_periods
        self._hb_period_s = params.heartbeat_ms / 1000.0
        self._hb_period_us = params.heartbeat_ms * 1000
        #: Lockstep: once SYNCs flow, the heartbeat runs on their clock
        #: (:meth:`on_clock`); a property of the world, not of the drive's RAM, so it
        #: outlasts a reset.
        self._hb_on_sync_clock = False
        self._hb_next_us = 0
        self._last_sync_wall = 0.0
        # diagnostics (kept across resets: they belong to the simulator, not the drive's
        # RAM)
        self.counters = {"malformed": 0, "unknown": 0, "foreign": 0, "ignored_state": 0,
                         "sync": 0, "tpdo": 0, "rpdo": 0, "emcy": 0, "heartbeat": 0,
                         "sync_gaps": 0, "boot": 0}
        self.emcy_log: list[tuple[int, int, int, int]] = []
        #: Injected hardware causes that persist: code -> (error register, detail).
        self._persistent: dict[int, tuple[int, int]] = {}
        self._hb_timer: Cancellable | None = None
        self._wd_timer: Cancellable | None = None
        self.nmt = Nmt.BOOT_UP
        self.state = State.SWITCH_ON_DISABLED
        self.limit = 0  # -1 / 0 / +1: which limit switch is active
        self.powered = False

    # ------------------------------------------------------------------ life cycle
    def power_on(self) -> None:
        """Power-up: initialise, send the boot-up message, enter pre-operational."""
        self.powered = True
        self._reset_application()
        self._reset_communication()
        self._refault_persistent()

    def _reset_application(self) -> None:
        self.state = State.SWITCH_ON_DISABLED
        self.faults: dict[int, bool] = {}  # active fault code -> persistent
        self.watchdog_tripped = False
        self.last_cw = 0
        self.command_mv = 0
        self.output_v = 0.0
        self.boot_us = self.io.now_us()
        self._syncs_since_rpdo = 0
        self._module_rpdo_seen = False
        self._last_rpdo_wall = 0.0
        self._last_rpdo_us = 0
        self._last_sync_wall = 0.0
        self._sync_seen_enabled = False
        self._last_sync_counter = 0
        self.io.output(self.axis, 0.0, None)

    def _reset_communication(self) -> None:
        self._cancel_wd_timer()
        if self.state in _POWERED:
            self._fall_back()
        self.nmt = Nmt.BOOT_UP
        self.counters["boot"] += 1
        self.io.send(self.hb_id, b"\x00")  # boot-up
        self.nmt = Nmt.PRE_OPERATIONAL
        self._cancel_hb_timer()
        if self._hb_period_s <= 0:
            return
        if self._hb_on_sync_clock:
            self._hb_next_us = self.io.now_us() + self._hb_period_us
            self._hb_timer = self.io.call_at(self.io.wall() + self._hb_period_s, self._sync_watch)
        else:
            self._hb_next = self.io.wall() + self._hb_period_s
            self._hb_timer = self.io.call_at(self._hb_next, self._heartbeat)

    def _heartbeat(self) -> None:
        """The wall-clock heartbeat timer (real time; lockstep before the first
        SYNC)."""
        now = self.io.wall()
        self._send_heartbeat()
        self._hb_next += self._hb_period_s
        if self._hb_next <= now:  # fell behind (a stall): keep the period from now
            self._hb_next = now + self._hb_period_s
        self._hb_timer = self.io.call_at(self._hb_next, self._heartbeat)

    def on_clock(self, t_us: int) -> None:
        """Lockstep: the SYNC clock has reached ``t_us`` (called after each SYNC, once
        every node has seen it). From the first call the heartbeat runs on this clock,
        one per heartbeat period of plant time, so a slow machine changes nothing;
        before it, the wall-clock heartbeat lets the host find the node."""
        if self._hb_period_us <= 0 or not self.powered:
            return
        self._last_sync_wall = self.io.wall()
        if not self._hb_on_sync_clock:
            self._hb_on_sync_clock = True
            self._cancel_hb_timer()
            self._hb_next_us = t_us + self._hb_period_us
            # SYNCs may stop (the host's run ended, a new one is starting): a watch on the
            # wall clock hands the heartbeat back to it, so the next host finds the node
            self._hb_timer = self.io.call_at(self._last_sync_wall + self._hb_period_s,
                                             self._sync_watch)
        elif t_us >= self._hb_next_us:
            self._hb_next_us += self._hb_period_us
            self._send_heartbeat()

    def _sync_watch(self) -> None:
        """Lockstep: no SYNC for ``SYNC_QUIET_PERIODS`` heartbeat periods of wall time (a
        host gone without its NMT stop) - back to the wall-clock heartbeat."""
        now = self.io.wall()
        if now - self._last_sync_wall < SYNC_QUIET_PERIODS * self._hb_period_s:
            self._hb_timer = self.io.call_at(now + self._hb_period_s, self._sync_watch)
            return
        self._heartbeat_on_wall_clock()

    def _heartbeat_on_wall_clock(self) -> None:
        """Lockstep: the host's run is over (its NMT stop or pre-operational, or SYNCs gone):
        the next host finds this node by its wall-clock heartbeat, at once and then each
        period; the next SYNC puts it on that clock again."""
        if not self._hb_on_sync_clock or self._hb_period_s <= 0:
            return
        self._hb_on_sync_clock = False
        self._cancel_hb_timer()
        self._hb_next = self.io.wall()
        self._heartbeat()

    def _send_heartbeat(self) -> None:
        self.io.send(self.hb_id, bytes((int(self.nmt),)))
        self.counters["heartbeat"] += 1

    def _cancel_hb_timer(self) -> None:
        if self._hb_timer is not None:
            self._hb_timer.cancel()
            self._hb_timer = None

    def shutdown(self) -> None:
        """Stop the node's timers (process exit)."""
        self._cancel_hb_timer()
        self._cancel_wd_timer()
        self.powered = False

    # ------------------------------------------------------------------ status
    @property
    def state(self) -> State:
        return self._state

    @state.setter
    def state(self, st: State) -> None:
        self._state = st
        self._sw_base = _SW_OF_STATE[st]

    @property
    def statusword(self) -> int:
        sw = self._sw_base
        if self.watchdog_tripped:
            sw |= SW_WATCHDOG
        if self.limit > 0:
            sw |= SW_LIMIT | SW_LIMIT_POS
        elif self.limit < 0:
            sw |= SW_LIMIT | SW_LIMIT_NEG
        return sw

    @property
    def rpdo_dlc(self) -> int:
        """The data bytes of the RPDO1 this node takes: its mapping's as compiled at NMT start
        (the bridge's 4); an RPDO of another length is malformed."""
        return self._rpdo_dlc

    @property
    def clock_us(self) -> int:
        """The drive's free-running us clock since its last reset, mod 65536."""
        return (self.io.now_us() - self.boot_us) & 0xFFFF

    def gate(self, volts: float) -> float:
        """The output stage: on a limit switch only commands that drive away from it
        act."""
        if (self.limit > 0 and volts > 0.0) or (self.limit < 0 and volts < 0.0):
            return 0.0
        return volts

    # ------------------------------------------------------------------ frames
    def on_frame(self, f: CanFrame) -> None:
        cid = f.can_id
        if f.extended:
            self.counters["unknown"] += 1
            return
        if cid == SYNC_ID:
            self._on_sync(f)
        elif cid == self.rpdo_id:
            self._on_rpdo(f)
        elif cid == NMT_ID:
            self._on_nmt(f)
        elif self._pdo is not None and cid == 0x600 + self.node_id:
            if self.nmt is not Nmt.STOPPED:
                self._pdo.sdo.on_request(f.data)
        else:
            self._classify_other(cid)

    def _classify_other(self, cid: int) -> None:
        if cid in self._mine_unknown:
            self.counters["unknown"] += 1
            return
        func = cid & 0x780
        node = cid & 0x7F
        if node != 0 and func in (0x080, 0x180, 0x200, 0x280, 0x300, 0x380, 0x400,
                                  0x480, 0x500, 0x580, 0x600, 0x700):
            self.counters["foreign"] += 1
        else:
            self.counters["unknown"] += 1

    def _on_nmt(self, f: CanFrame) -> None:
        d = f.data
        if len(d) != 2:
            self.counters["malformed"] += 1
            return
        cmd, target = d[0], d[1]
        if target not in (0, self.node_id):
            self.counters["foreign"] += 1
            return
        if cmd == NMT_START:
            if self._pdo is not None and self.nmt is not Nmt.OPERATIONAL:
                self._pdo.compile()
            self.nmt = Nmt.OPERATIONAL
        elif cmd == NMT_STOP:
            self._leave_operational()
            self.nmt = Nmt.STOPPED
            self._heartbeat_on_wall_clock()
        elif cmd == NMT_PREOP:
            self._leave_operational()
            self.nmt = Nmt.PRE_OPERATIONAL
            self._heartbeat_on_wall_clock()
        elif cmd == NMT_RESET_NODE:
            # Latched faults are cleared and their conditions re-evaluated: a persisting
            # hardware fault faults again; a switch active at initialisation does not
            # fault.
            self._reset_application()
            self._reset_communication()
            self._refault_persistent()
        elif cmd == NMT_RESET_COMM:
            self._reset_communication()
        else:
            self.counters["unknown"] += 1

    def _leave_operational(self) -> None:
        if not self.state_machine:
            if self.nmt is Nmt.OPERATIONAL:
                self.module_error()
            return
        if self.state in _POWERED:
            self._fall_back()

    def _watchdog_period(self) -> None:
        """One SYNC period on the command watchdog's count (RPDOs reset it)."""
        if self._state is _OP_ENABLED:
            self._syncs_since_rpdo += 1
            if self._syncs_since_rpdo >= self._wd_periods:
                self._trip_watchdog()
        elif not self.state_machine and self._module_rpdo_seen:
            self._syncs_since_rpdo += 1
            if self._syncs_since_rpdo == self._wd_periods:
                self._emcy(EMCY_WATCHDOG, ERR_GENERIC | ERR_COMMUNICATION,
                           self.io.now_us() - self._last_rpdo_us)
                self.module_error()

    def period_without_sync(self) -> None:
        """Lockstep: a period whose SYNC the bus lost. The drive saw no SYNC and samples
        nothing, but its command watchdog, a timer on the real drive, counts the period."""
        if self.nmt is _OPERATIONAL:
            self._watchdog_period()

    def _fall_back(self) -> None:
        """NMT left operational while powered: output 0, back to switch-on-disabled."""
        self.state = State.SWITCH_ON_DISABLED
        self._cancel_wd_timer()
        self._set_output_now(0.0)

    def _on_sync(self, f: CanFrame) -> None:
        # The 1 kHz hot path: kept flat.
        d = f.data
        c = self.counters
        if len(d) != 1 or not 0 < d[0] <= 240:
            c["malformed"] += 1
            return
        if self.nmt is not _OPERATIONAL:
            c["ignored_state"] += 1
            return
        c["sync"] += 1
        counter = d[0]
        last = self._last_sync_counter
        if last and counter != last % 240 + 1:
            c["sync_gaps"] += 1
        self._last_sync_counter = counter
        self._last_sync_wall = f.t
        # Sample first: the encoder is latched on SYNC reception.
        io = self.io
        counts, t_sample_us = io.sample(self.axis, f)
        if self._state is _OP_ENABLED:
            self._sync_seen_enabled = True
        self._watchdog_period()
        if self._pdo is not None and self.tpdo_id == 0:
            return  # TPDO1 disabled by its COB-ID (0x1800:01 bit 31)
        tpdo = io.send(self.tpdo_id, self._pack_tpdo(
            ((counts + 0x80000000) & 0xFFFFFFFF) - 0x80000000, self.statusword,
            (t_sample_us - self.boot_us) & 0xFFFF))
        c["tpdo"] += 1
        io.tpdo_sent(self.axis, f, tpdo)

    def _on_rpdo(self, f: CanFrame) -> None:
        d = f.data
        if len(d) != self._rpdo_dlc:
            self.counters["malformed"] += 1
            return
        if self.nmt != Nmt.OPERATIONAL:
            self.counters["ignored_state"] += 1
            return
        self.counters["rpdo"] += 1
        cw, mv = self._unpack_rpdo(d)
        if not self.state_machine:
            self._module_output(mv, f)
            return
        was_enabled = self.state is State.OPERATION_ENABLED
        if was_enabled and self.p.realtime and self._sync_seen_enabled \
                and f.t - self._last_sync_wall > self._wd_timeout_s:
            self._fault(EMCY_SYNC_LOST, ERR_GENERIC | ERR_COMMUNICATION,
                        int((f.t - self._last_sync_wall) * 1e6))
            return
        self._controlword(cw)
        if self.state is State.OPERATION_ENABLED:
            # a valid RPDO feeds the watchdog
            self._syncs_since_rpdo = 0
            self._last_rpdo_wall = f.t
            self._last_rpdo_us = self.io.now_us()
            if not was_enabled:
                self._sync_seen_enabled = False
                self._arm_wd_timer()
            if self._pdo is None:
                mv = max(-COMMAND_LIMIT_MV, min(COMMAND_LIMIT_MV, mv))
                self.command_mv = mv
                self.output_v = mv / 1000.0
            else:
                self.output_v = self._volts(mv)
                self.command_mv = int(round(self.output_v * 1000.0))
            self.io.output(self.axis, self.output_v, f)
        elif was_enabled or self.output_v != 0.0:
            self.command_mv = 0
            self.output_v = 0.0
            self.io.output(self.axis, 0.0, f)

    def _volts(self, units: int) -> float:
        """A set-point in this node's units as output volts, clamped to +-10 V (and a 402
        torque to its max torque 0x6072)."""
        lim = min(10.0 * self._units_per_v, self._units_limit)
        return max(-lim, min(lim, units)) / self._units_per_v

    def _module_output(self, units: int, f: CanFrame) -> None:
        """CiA 401: the analog output takes the set-point at once (no state machine); the
        RPDO deadline (0x1400:05) is the watchdog, its reaction 0x6443/0x6444."""
        self._syncs_since_rpdo = 0
        self._module_rpdo_seen = True
        self._last_rpdo_wall = f.t
        self._last_rpdo_us = self.io.now_us()
        self.output_v = self._volts(units)
        self.command_mv = int(round(self.output_v * 1000.0))
        self.io.output(self.axis, self.output_v, f)

    def module_error(self) -> None:
        """CiA 401: a communication error (RPDO deadline, NMT left operational): the
        output goes to the error value 0x6444:01 if the error mode 0x6443:01 is on."""
        assert self._pdo is not None
        if self._pdo.error_mode_on():
            self._set_output_now(self._volts(self._pdo.error_value()))

    def _controlword(self, cw: int) -> None:
        rising_reset = bool(cw & 0x80) and not (self.last_cw & 0x80)
        self.last_cw = cw
        st = self.state
        if st is State.FAULT:
            if rising_reset:
                self._fault_reset()
            return
        if cw & 0x80:
            return
        if not cw & 0x02:                      # disable voltage
            new = State.SWITCH_ON_DISABLED
        elif not cw & 0x04:                    # quick stop
            new = State.SWITCH_ON_DISABLED
        elif cw & 0x07 == 0x06:                # shutdown
            new = State.READY_TO_SWITCH_ON
        elif cw & 0x0F == 0x07:                # switch on / disable operation
            new = State.SWITCHED_ON if st in _POWERED else st
        else:                                  # cw & 0x0F == 0x0F: enable operation
            new = State.OPERATION_ENABLED if st in (State.READY_TO_SWITCH_ON,
                                                    State.SWITCHED_ON,
                                                    State.OPERATION_ENABLED) else st
        if new is not State.OPERATION_ENABLED and st is State.OPERATION_ENABLED:
            self._cancel_wd_timer()
        self.state = new

    # ------------------------------------------------------------------ faults
    def _fault(self, code: int, register: int, detail: int, *, persistent: bool = False,
               watchdog: bool = False) -> None:
        # protocol.md 6.5: once in FAULT, further conditions are latched without an
        # EMCY.
        already = self.state is State.FAULT
        self.faults[code] = persistent or self.faults.get(code, False)
        if persistent:
            self._persistent[code] = (register, detail)
        if watchdog:
            self.watchdog_tripped = True
        self.state = State.FAULT
        self._cancel_wd_timer()
        self._set_output_now(0.0)
        if not already:
            self._emcy(code, register, detail)

    def _emcy(self, code: int, register: int, detail: int) -> None:
        rec = (code, register, self.node_id, i32(detail))
        self.emcy_log.append(rec)
        if self.nmt == Nmt.STOPPED:
            return  # CiA 301: no EMCY in stopped
        self.counters["emcy"] += 1
        self.io.send(self.emcy_id, _EMCY.pack(*rec))

    def _fault_reset(self) -> None:
        self.faults = {}
        self.watchdog_tripped = False
        self.state = State.SWITCH_ON_DISABLED
        self._emcy(EMCY_ERROR_RESET, 0, 0)
        self._refault_persistent()

    def _refault_persistent(self) -> None:
        """A hardware fault whose cause persists faults again at once (protocol.md
        6.3)."""
        for code, (register, detail) in list(self._persistent.items()):
            self._fault(code, register, detail, persistent=True)

    def _trip_watchdog(self) -> None:
        dt_us = self.io.now_us() - self._last_rpdo_us
        self._fault(EMCY_WATCHDOG, ERR_GENERIC | ERR_COMMUNICATION, dt_us,
                    watchdog=True)

    def _arm_wd_timer(self) -> None:
        if not self.p.realtime:
            return
        self._cancel_wd_timer()
        self._wd_timer = self.io.call_at(self._last_rpdo_wall + self._wd_timeout_s,
                                         self.check_watchdog)

    def _cancel_wd_timer(self) -> None:
        if self._wd_timer is not None:
            self._wd_timer.cancel()
            self._wd_timer = None

    @property
    def watchdog_due(self) -> float | None:
        """When (wall clock) the command watchdog trips unless an RPDO comes first; None
        while it does not run (not operation enabled, or no RPDO yet)."""
        if self._state is not _OP_ENABLED or self._last_rpdo_wall <= 0.0:
            return None
        return self._last_rpdo_wall + self._wd_timeout_s

    def check_watchdog(self) -> None:
        """The watchdog timer: trip if its deadline has passed on the wall clock, else
        wait for it. A stage that catches up over a stall calls it at the deadline."""
        self._wd_timer = None
        if self.state is not State.OPERATION_ENABLED:
            return
        due = self._last_rpdo_wall + self._wd_timeout_s
        if self.io.wall() >= due:
            self._trip_watchdog()
        else:
            self._wd_timer = self.io.call_at(due, self.check_watchdog)

    def on_limit(self, state: int) -> None:
        """The stage: the limit switch input changed to ``state`` (-1, 0, +1)."""
        prev = self.limit
        self.limit = state
        if state != 0 and state != prev and self.state is State.OPERATION_ENABLED:
            code = EMCY_LIMIT_POS if state > 0 else EMCY_LIMIT_NEG
            self._fault(code, ERR_GENERIC | ERR_MANUFACTURER,
                        self.io.position_counts(self.axis))

    def inject_fault(self, code: int = EMCY_HARDWARE, detail: int = 0, *,
                     register: int = ERR_GENERIC, persistent: bool = False) -> None:
        """Fault injection (firmware_sim/faults.py): a drive fault now. ``persistent``:
        the cause stays, so the drive faults again right after each fault reset or
        RESET_NODE (EMCY 0x0000, then the code again) until :meth:`clear_injected`."""
        self._fault(code, register, detail, persistent=persistent)

    def clear_injected(self, code: int = EMCY_HARDWARE) -> None:
        """The injected cause is gone: the next fault reset clears the fault for
        good."""
        self._persistent.pop(code, None)
        if code in self.faults:
            self.faults[code] = False

    def _set_output_now(self, volts: float) -> None:
        self.command_mv = 0
        self.output_v = volts
        self.io.output(self.axis, volts, None)

    # ------------------------------------------------------------------ info
    def snapshot(self) -> dict[str, Any]:
        return {"node_id": self.node_id, "nmt": self.nmt.name,
                "state": self.state.value,
                "statusword": f"0x{self.statusword:04X}", "output_v": self.output_v,
                "limit": self.limit, "faults": [f"0x{c:04X}" for c in self.faults],
                **self.counters}


# ---------------------------------------------------------------------- object dictionary


class _OdPdos:
    """A node's PDOs as its object dictionary maps them (standard CANopen profiles): the
    mapping is compiled into one struct each at NMT start; PDO parameters cannot be written
    while operational; a mapping entry must name a mappable object of its length and fit
    8 bytes."""

    def __init__(self, node: DriveNode, od: Any):
        from .od import SdoPort

        self.node, self.od = node, od
        self.sdo = SdoPort(node.node_id, od, lambda cid, data: node.io.send(cid, data))
        od.live[(0x6041, 0)] = lambda: node.statusword
        od.live[(0x6064, 0)] = lambda: node.io.position_counts(node.axis)
        od.live[(0x6004, 0)] = lambda: node.io.position_counts(node.axis) & 0xFFFFFFFF
        od.live[(0x6061, 0)] = lambda: od.value(0x6060) if (0x6060 in od.object_dictionary) else 0
        od.check_write = self.check_write
        profile = od.value(0x1000) & 0xFFFF
        node.state_machine = profile == PROFILE_402

    def error_mode_on(self) -> bool:
        od = self.od.object_dictionary
        return 0x6443 in od and self.od.value(0x6443, 1) == 1

    def error_value(self) -> int:
        return self.od.value(0x6444, 1) if 0x6444 in self.od.object_dictionary else 0

    def check_write(self, index: int, sub: int, value: int) -> int | None:
        from .od import ABORT_MAPPING, ABORT_PDO_LENGTH, ABORT_STATE

        if 0x1400 <= index <= 0x1BFF and self.node.nmt is Nmt.OPERATIONAL:
            return ABORT_STATE
        if index in (0x1600, 0x1A00):
            comm = 0x1400 if index == 0x1600 else 0x1800
            if not self.od.value(comm, 1) & 0x80000000:
                return ABORT_STATE  # mapping of a valid PDO: disable it first (CiA 301)
            if sub == 0:
                entries = [self.od.value(index, i) for i in range(1, value + 1)]
                if sum(e & 0xFF for e in entries) > 64:
                    return ABORT_PDO_LENGTH
            elif value and not self._mappable(value):
                return ABORT_MAPPING
        return None

    def _mappable(self, entry: int) -> bool:
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        try:
            var = self.od.var(index, sub)
        except Exception:  # noqa: BLE001 - canopen's abort: no such object
            return False
        return bool(var.pdo_mappable) and len(var) == bits

    def _entries(self, index: int) -> list[tuple[int, int, int]]:
        n = self.od.value(index, 0)
        out = []
        for i in range(1, n + 1):
            e = self.od.value(index, i)
            out.append((e >> 16, (e >> 8) & 0xFF, e & 0xFF))
        return out

    def compile(self) -> None:
        """NMT start: the TPDO1/RPDO1 the dictionary maps now."""
        node, od = self.node, self.od.object_dictionary
        if 0x1800 in od:
            cob = self.od.value(0x1800, 1)
            node.tpdo_id = 0 if cob & 0x80000000 else cob & 0x7FF
            node._pack_tpdo = self._tpdo_packer(self._entries(0x1A00))
        else:
            node.tpdo_id = 0
        if 0x1400 in od:
            cob = self.od.value(0x1400, 1)
            node.rpdo_id = -1 if cob & 0x80000000 else cob & 0x7FF
            entries = self._entries(0x1600)
            node._rpdo_dlc = sum(b for _, _, b in entries) // 8
            node._unpack_rpdo, node._units_per_v = self._rpdo_unpacker(entries)
            torque = any((i, s) == (0x6071, 0) for i, s, _ in entries)
            node._units_limit = float(self.od.value(0x6072)) if torque and 0x6072 in od else float("inf")
            timer_ms = self.od.value(0x1400, 5)
            if timer_ms:
                node._wd_periods = max(1, int(round(timer_ms * 1e-3 / node.p.period_s)))
                node._wd_timeout_s = timer_ms * 1e-3
        else:
            node.rpdo_id = -1

    def _tpdo_packer(self, entries: list[tuple[int, int, int]]) -> Callable[[int, int, int], bytes]:
        codes = {16: "H", 32: "I", 8: "B"}
        fmt = "<" + "".join("i" if (i, s) in ((0x6064, 0), (0x6004, 0)) else codes[b]
                            for i, s, b in entries)
        pack = struct.Struct(fmt).pack
        od = self.od
        roles: list[Any] = []
        for i, s, b in entries:
            if (i, s) in ((0x6064, 0), (0x6004, 0)):
                roles.append(0)
            elif (i, s) == (0x6041, 0):
                roles.append(1)
            elif (i, s) in ((0x2001, 0), (0x1013, 0)):
                roles.append(2)
            else:
                roles.append((i, s, (1 << b) - 1))

        if roles == [0, 1]:
            return lambda counts, sw, st: pack(counts, sw)
        if roles == [0]:
            return lambda counts, sw, st: pack(counts)

        def packer(counts: int, sw: int, st: int) -> bytes:
            vals = (counts, sw, st)
            return pack(*(vals[r] if isinstance(r, int) else od.value(r[0], r[1]) & r[2] for r in roles))

        return packer

    def _rpdo_unpacker(self, entries: list[tuple[int, int, int]]
                       ) -> tuple[Callable[[bytes], tuple[int, int]], float]:
        codes = {8: "b", 16: "h", 32: "i"}
        fmt = "<" + "".join("H" if (i, s) == (0x6040, 0) else codes[b] for i, s, b in entries)
        unpack = struct.Struct(fmt).unpack
        keys = [(i, s) for i, s, _ in entries]
        icw = keys.index((0x6040, 0)) if (0x6040, 0) in keys else -1
        icmd = next((k for k, key in enumerate(keys) if key in UNITS_PER_V), -1)
        upv = UNITS_PER_V[keys[icmd]] if icmd >= 0 else 1000.0

        def unpacker(data: bytes) -> tuple[int, int]:
            v = unpack(data)
            return (v[icw] if icw >= 0 else 0), (v[icmd] if icmd >= 0 else 0)

        return unpacker, upv
