"""The safety supervisor: independent of the controller, pure, one call per check per cycle.

Nothing here reads a clock, touches the bus or imports the simulator: the loop passes the
monotonic time (``t_ns``) and the measurements in, and gets a :class:`Trip` (or ``None``) out.
The first trip latches: :attr:`Supervisor.trip` keeps it, later checks return it unchanged,
and :meth:`Supervisor.limit_command` returns 0 V from then on. The loop reacts to a trip by
sending zero commands with a disable controlword in the same cycle.

Checks (limits from ``limits:``, timing from ``safety:`` of the stage config):

=====================  ====================================================================
soft stroke            ``|q| > soft_stroke_mm``
stopping distance      ``|q + v|v| / (2 braking_mm_s2)| > soft_stroke_mm``: at the current
                       velocity the axis could not stop inside the soft stroke
velocity               ``|v| > velocity_mm_s``
following error        ``|q - q_ref| > following_error_mm`` (while the controller tracks)
encoder jump           ``|dq| > encoder_jump_mm`` per period (scaled by the periods elapsed)
missing samples        ``missing_samples_limit`` consecutive cycles without a fresh TPDO
stale samples          ... counted together with missing: a TPDO whose sample_time_us did not
                       advance is no new sample
drive fault            statusword fault bit, limit-switch bits, or the drive leaving
                       operation enabled while it should be enabled
EMCY                   any EMCY with a non-zero error code while armed
heartbeat loss         no heartbeat for ``heartbeat_loss_periods x heartbeat_period_s``, or a
                       heartbeat reporting a state other than operational (a node reset)
overruns               more than ``max_consecutive_overruns`` consecutive late cycles
bus lost               the connection closed or a send failed (reported by the loop)
operator               SIGINT / SIGTERM / SIGHUP / SIGQUIT, ``q`` (reported by the loop)
parent lost            ``pumhil run`` died or went silent (reported by the loop)
host failure           ``pumhil run`` could not write its files or stdout (its request)
second master          an RPDO on the loop's own ids that the loop did not send
bus overload           traffic above ``safety.bus_load_limit`` for ``bus_load_time_s``
command                saturation ``±command_v`` and slew ``slew_v_per_s``; a non-finite
                       controller output trips
=====================  ====================================================================

Exit codes: :attr:`Reason.exit_code` - 3 safety stop, 4 bus or node failure, 5 host failure,
130 operator (pumhil/exitcodes.py).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from pumhil.config import Limits, SafetyConfig
from pumhil.exitcodes import EXIT_BUS_FAILURE, EXIT_HOST_FAILURE, EXIT_OPERATOR_STOP, EXIT_SAFETY_STOP
from pumhil.protocol.definitions import SW, State

__all__ = ["Reason", "Trip", "Supervisor", "EXIT_SAFETY_STOP", "EXIT_BUS_FAILURE",
           "EXIT_OPERATOR_STOP"]


class Reason(enum.IntEnum):
    """Why the run stopped. The value is what the record's ``safety`` column carries."""

    NONE = 0
    SOFT_LIMIT = 1
    STOPPING_DISTANCE = 2
    VELOCITY = 3
    FOLLOWING_ERROR = 4
    ENCODER_JUMP = 5
    MISSING_SAMPLES = 6
    STALE_SAMPLES = 7
    DRIVE_FAULT = 8
    EMCY = 9
    HEARTBEAT_LOSS = 10
    NODE_STATE = 11
    OVERRUNS = 12
    BUS_LOST = 13
    COMMAND = 14
    NODE_MISSING = 15
    ENABLE_TIMEOUT = 16
    INTERNAL_ERROR = 17
    OPERATOR = 18
    PARENT_LOST = 19
    HOST_FAILURE = 20
    SECOND_MASTER = 21
    BUS_OVERLOAD = 22

    @property
    def exit_code(self) -> int:
        if self is Reason.NONE:
            return 0
        if self is Reason.OPERATOR:
            return EXIT_OPERATOR_STOP
        if self in _BUS_OR_NODE:
            return EXIT_BUS_FAILURE
        if self in (Reason.PARENT_LOST, Reason.HOST_FAILURE):
            return EXIT_HOST_FAILURE
        return EXIT_SAFETY_STOP

    @property
    def label(self) -> str:
        return self.name.lower()


_BUS_OR_NODE = frozenset({Reason.MISSING_SAMPLES, Reason.STALE_SAMPLES, Reason.HEARTBEAT_LOSS,
                          Reason.NODE_STATE, Reason.BUS_LOST, Reason.NODE_MISSING,
                          Reason.ENABLE_TIMEOUT, Reason.BUS_OVERLOAD})
#: What a lost connection looks like before its close is seen: a peer killed on a loaded
#: machine closes its socket only when its kernel gets round to it, some cycles later.
_SIGNS_OF_A_LOST_BUS = frozenset({Reason.MISSING_SAMPLES, Reason.STALE_SAMPLES,
                                  Reason.HEARTBEAT_LOSS})


@dataclass(frozen=True, slots=True)
class Trip:
    """One stop: the reason, a human sentence, when (monotonic ns), which axis, the value."""

    reason: Reason
    text: str
    t_ns: int
    axis: str | None = None
    value: float | None = None
    #: The reason the loop stopped on first, where a later finding explained it (bus_lost).
    first_seen_as: Reason | None = None

    @property
    def exit_code(self) -> int:
        return self.reason.exit_code

    def as_dict(self) -> dict[str, object]:
        d: dict[str, object] = {"reason": self.reason.label, "code": int(self.reason),
                                "text": self.text, "t_ns": self.t_ns, "axis": self.axis,
                                "value": self.value, "exit_code": self.exit_code}
        if self.first_seen_as is not None:
            d["first_seen_as"] = self.first_seen_as.label
        return d


_FAULT = SW["fault"]
_LIMIT_BITS = SW["internal_limit"] | SW["pos_limit_switch"] | SW["neg_limit_switch"]
_WATCHDOG = SW["watchdog_tripped"]
_ENABLED_MASK, _ENABLED_VALUE = State.OPERATION_ENABLED.value


class Supervisor:
    """Per-run state of the checks. Axis index 0 = x, 1 = y."""

    AXES = ("x", "y")

    def __init__(self, limits: Limits, safety: SafetyConfig, period_s: float = 0.001):
        self.limits = limits
        self.cfg = safety
        self.period_s = period_s
        self._soft = limits.soft_stroke_mm
        self._vmax = limits.velocity_mm_s
        self._two_brake = 2.0 * limits.braking_mm_s2
        self._ferr = limits.following_error_mm
        self._jump = limits.encoder_jump_mm
        self._umax = limits.command_v
        self._slew = limits.slew_v_per_s
        self._hb_timeout_ns = int(safety.heartbeat_loss_periods * safety.heartbeat_period_s * 1e9)
        self._load_limit = safety.bus_load_limit
        self._load_time_ns = int(safety.bus_load_time_s * 1e9)
        self._load_since: int | None = None
        self._missing_limit = safety.missing_samples_limit
        self._overrun_limit = safety.max_consecutive_overruns
        self.trip: Trip | None = None
        self.armed = False           # drives enabled: EMCY, status and heartbeat state trip
        self.missing = [0, 0]        # consecutive cycles without a fresh sample, per axis
        self.consecutive_overruns = 0
        self.last_heartbeat_ns = [0, 0]
        self.heartbeat_state = [-1, -1]
        self._u_prev = [0.0, 0.0]
        self.events: list[tuple[int, str]] = []  # non-tripping notes (EMCY before arming, ...)

    # ------------------------------------------------------------------ latch
    def _set(self, reason: Reason, text: str, t_ns: int, axis: int | None = None,
             value: float | None = None) -> Trip:
        if self.trip is None:
            self.trip = Trip(reason, text, t_ns, None if axis is None else self.AXES[axis],
                             value)
        return self.trip

    @property
    def tripped(self) -> bool:
        return self.trip is not None

    def stop(self, reason: Reason, text: str, t_ns: int, axis: int | None = None,
             value: float | None = None) -> Trip:
        """A stop the loop detected itself (bus lost, operator, node missing...)."""
        return self._set(reason, text, t_ns, axis, value)

    def bus_lost(self, text: str, t_ns: int) -> Trip:
        """The connection is gone. A stop on one of its signs (missing samples...) before is
        this loss seen early: the trip becomes bus_lost, at the time of that first sign."""
        trip = self.trip
        if trip is not None and trip.reason in _SIGNS_OF_A_LOST_BUS:
            self.trip = Trip(Reason.BUS_LOST, f"{text} (seen first as {trip.text})", trip.t_ns,
                             trip.axis, trip.value, trip.reason)
            return self.trip
        return self._set(Reason.BUS_LOST, text, t_ns)

    def arm(self, t_ns: int) -> None:
        """The drives are enabled: from now on EMCY, drive state and heartbeat state trip."""
        self.armed = True
        for i in (0, 1):
            if self.last_heartbeat_ns[i] == 0:
                self.last_heartbeat_ns[i] = t_ns

    def reset_command(self, u: tuple[float, float] = (0.0, 0.0)) -> None:
        self._u_prev[0], self._u_prev[1] = float(u[0]), float(u[1])

    # ------------------------------------------------------------------ motion
    def check_motion(self, t_ns: int, qx: float, qy: float, vx: float, vy: float,
                     dqx: float, dqy: float, periods: float,
                     rx: float | None = None, ry: float | None = None) -> Trip | None:
        """Soft stroke, stopping distance, velocity, encoder jump and (given a reference)
        following error, both axes. ``dq*``: position change since the previous sample;
        ``periods``: how many periods that sample interval spans (1 normally). The reference
        is both ``rx`` and ``ry``; ``rx=None`` leaves the following error unchecked."""
        if self.trip is not None:
            return self.trip
        soft = self._soft
        jump = self._jump * (periods if periods > 1.0 else 1.0)
        # Every cycle passes: one chained comparison per limit decides that (the slow path
        # below names what failed). Python spends more on loops and calls than on compares.
        vmax, tb = self._vmax, self._two_brake
        if (-jump <= dqx <= jump and -jump <= dqy <= jump and -soft <= qx <= soft
                and -soft <= qy <= soft and -vmax <= vx <= vmax and -vmax <= vy <= vmax
                and -soft <= qx + vx * abs(vx) / tb <= soft
                and -soft <= qy + vy * abs(vy) / tb <= soft
                and (rx is None or ry is None
                     or (-self._ferr <= qx - rx <= self._ferr
                         and -self._ferr <= qy - ry <= self._ferr))):
            return None
        return self._motion_trip(t_ns, qx, qy, vx, vy, dqx, dqy, jump, rx, ry)

    def _motion_trip(self, t_ns: int, qx: float, qy: float, vx: float, vy: float,
                     dqx: float, dqy: float, jump: float, rx: float | None,
                     ry: float | None) -> Trip | None:
        """The first limit :meth:`check_motion`'s fast path found broken, named. (A NaN
        fails the fast path and breaks no limit here: the command check stops it.)"""
        soft = self._soft
        for i, q, v, dq in ((0, qx, vx, dqx), (1, qy, vy, dqy)):
            ax = self.AXES[i]
            if dq > jump or dq < -jump:
                return self._set(Reason.ENCODER_JUMP,
                                 f"{ax}: encoder jumped {dq * 1000:.1f} um in one sample "
                                 f"(limit {self._jump * 1000:.0f} um)", t_ns, i, dq)
            if q > soft or q < -soft:
                return self._set(Reason.SOFT_LIMIT,
                                 f"{ax}: position {q:+.4f} mm outside the soft stroke "
                                 f"±{soft:g} mm", t_ns, i, q)
            if v > self._vmax or v < -self._vmax:
                return self._set(Reason.VELOCITY,
                                 f"{ax}: velocity {v:+.1f} mm/s over the limit "
                                 f"{self._vmax:g} mm/s", t_ns, i, v)
            stop_at = q + v * abs(v) / self._two_brake
            if stop_at > soft or stop_at < -soft:
                return self._set(Reason.STOPPING_DISTANCE,
                                 f"{ax}: at {v:+.1f} mm/s from {q:+.4f} mm the axis would "
                                 f"stop at {stop_at:+.4f} mm, outside ±{soft:g} mm",
                                 t_ns, i, stop_at)
        if rx is not None and ry is not None:
            for i, e in ((0, qx - rx), (1, qy - ry)):
                if e > self._ferr or e < -self._ferr:
                    return self._set(Reason.FOLLOWING_ERROR,
                                     f"{self.AXES[i]}: following error {e * 1000:+.1f} um "
                                     f"over the limit {self._ferr * 1000:.0f} um",
                                     t_ns, i, e)
        return None

    # ------------------------------------------------------------------ samples
    def check_samples(self, t_ns: int, fresh_x: bool, fresh_y: bool,
                      stale_x: bool = False, stale_y: bool = False) -> Trip | None:
        """Per cycle: whether each drive's TPDO arrived with a new sample time. ``stale``
        marks a TPDO that arrived but whose sample_time_us did not advance."""
        if self.trip is not None:
            return self.trip
        if fresh_x and fresh_y:
            m = self.missing
            m[0] = m[1] = 0
            return None
        for i, fresh, stale in ((0, fresh_x, stale_x), (1, fresh_y, stale_y)):
            if fresh:
                self.missing[i] = 0
                continue
            self.missing[i] += 1
            if self.missing[i] >= self._missing_limit:
                reason = Reason.STALE_SAMPLES if stale else Reason.MISSING_SAMPLES
                what = ("sample_time_us did not advance" if stale else "no TPDO")
                return self._set(reason, f"{self.AXES[i]}: {what} for {self.missing[i]} "
                                         f"consecutive cycles", t_ns, i,
                                 float(self.missing[i]))
        return None

    # ------------------------------------------------------------------ drive status
    def check_statuses(self, t_ns: int, sw_x: int, sw_y: int) -> Trip | None:
        """:meth:`check_status` of both axes, which should be enabled, in one call."""
        if (self.trip is None and not (sw_x | sw_y) & (_FAULT | _LIMIT_BITS)
                and (sw_x & _ENABLED_MASK) == _ENABLED_VALUE
                and (sw_y & _ENABLED_MASK) == _ENABLED_VALUE):
            return None
        return self.check_status(t_ns, 0, sw_x, True) or self.check_status(t_ns, 1, sw_y, True)

    def check_status(self, t_ns: int, axis: int, statusword: int,
                     expect_enabled: bool) -> Trip | None:
        """The statusword of a fresh TPDO. Fault and limit-switch bits always trip once armed;
        leaving operation enabled trips when the drive should be enabled."""
        if self.trip is not None:
            return self.trip
        if not self.armed:
            return None
        ax = self.AXES[axis]
        if statusword & _FAULT:
            extra = " (command watchdog)" if statusword & _WATCHDOG else ""
            if statusword & _LIMIT_BITS:
                extra = " (limit switch)"
            return self._set(Reason.DRIVE_FAULT, f"{ax}: drive reports a fault{extra}, "
                                                 f"statusword 0x{statusword:04X}",
                             t_ns, axis, float(statusword))
        if statusword & _LIMIT_BITS:
            return self._set(Reason.DRIVE_FAULT, f"{ax}: limit switch active, statusword "
                                                 f"0x{statusword:04X}", t_ns, axis,
                             float(statusword))
        if expect_enabled and (statusword & _ENABLED_MASK) != _ENABLED_VALUE:
            return self._set(Reason.DRIVE_FAULT, f"{ax}: drive left operation enabled, "
                                                 f"statusword 0x{statusword:04X}",
                             t_ns, axis, float(statusword))
        return None

    def on_emcy(self, t_ns: int, axis: int, error_code: int, error_register: int = 0,
                detail: int = 0) -> Trip | None:
        """An EMCY of a drive. Error code 0 (error reset) never trips; before arming an EMCY is
        only noted (the start-up's fault reset of a stale fault sends them)."""
        if self.trip is not None:
            return self.trip
        ax = self.AXES[axis]
        text = (f"{ax}: EMCY 0x{error_code:04X} ({_emcy_name(error_code)}), error register "
                f"0x{error_register:02X}, detail {detail}")
        if error_code == 0 or not self.armed:
            self.events.append((t_ns, text))
            return None
        return self._set(Reason.EMCY, text, t_ns, axis, float(error_code))

    # ------------------------------------------------------------------ heartbeat
    def on_heartbeat(self, t_ns: int, axis: int, nmt_state: int) -> Trip | None:
        self.last_heartbeat_ns[axis] = t_ns
        self.heartbeat_state[axis] = nmt_state
        if self.trip is not None:
            return self.trip
        if self.armed and nmt_state != 0x05:
            name = {0x00: "boot-up (the node reset)", 0x04: "stopped",
                    0x7F: "pre-operational"}.get(nmt_state, f"0x{nmt_state:02X}")
            return self._set(Reason.NODE_STATE, f"{self.AXES[axis]}: heartbeat reports "
                                                f"{name} during the run", t_ns, axis,
                             float(nmt_state))
        return None

    def check_heartbeats(self, t_ns: int) -> Trip | None:
        if self.trip is not None:
            return self.trip
        if not self.armed:
            return None
        last, limit = self.last_heartbeat_ns, self._hb_timeout_ns
        if t_ns - last[0] <= limit and t_ns - last[1] <= limit:
            return None
        for i in (0, 1):
            age = t_ns - self.last_heartbeat_ns[i]
            if age > self._hb_timeout_ns:
                return self._set(Reason.HEARTBEAT_LOSS,
                                 f"{self.AXES[i]}: no heartbeat for {age / 1e6:.0f} ms "
                                 f"(limit {self._hb_timeout_ns / 1e6:.0f} ms)", t_ns, i,
                                 age / 1e9)
        return None

    # ------------------------------------------------------------------ the bus
    def on_foreign_frame(self, t_ns: int, can_id: int, what: str) -> Trip | None:
        """A frame on an id only this host sends (SYNC, its RPDOs): another master."""
        if self.trip is not None:
            return self.trip
        return self._set(Reason.SECOND_MASTER, f"second master on the bus: a {what} "
                         f"(id 0x{can_id:03X}) that pumhil did not send", t_ns, None,
                         float(can_id))

    def check_bus_load(self, t_ns: int, load: float) -> Trip | None:
        """``load``: the share of the bit rate the traffic took over the last window. Above
        ``bus_load_limit``: a warning event at once, a stop once it lasted ``bus_load_time_s``."""
        if self.trip is not None:
            return self.trip
        if load <= self._load_limit:
            self._load_since = None
            return None
        if self._load_since is None:
            self._load_since = t_ns
            self.events.append((t_ns, f"warning: bus load {load * 100:.0f} % above "
                                      f"{self._load_limit * 100:.0f} %"))
        elif t_ns - self._load_since >= self._load_time_ns:
            return self._set(Reason.BUS_OVERLOAD, f"bus load {load * 100:.0f} % above "
                             f"{self._load_limit * 100:.0f} % for "
                             f"{(t_ns - self._load_since) / 1e6:.0f} ms", t_ns, None, load)
        return None

    # ------------------------------------------------------------------ timing
    def on_cycle(self, t_ns: int, late: bool) -> Trip | None:
        """One cycle's timing: ``late`` if it overran."""
        if self.trip is not None:
            return self.trip
        if not late:
            self.consecutive_overruns = 0
            return None
        self.consecutive_overruns += 1
        if self.consecutive_overruns > self._overrun_limit:
            return self._set(Reason.OVERRUNS, f"{self.consecutive_overruns} consecutive loop "
                                              f"overruns (limit {self._overrun_limit})", t_ns,
                             None, float(self.consecutive_overruns))
        return None

    # ------------------------------------------------------------------ command
    def limit_command(self, t_ns: int, ux: float, uy: float, dt_s: float
                      ) -> tuple[float, float]:
        """Saturation to ±command_v and the slew limit over ``dt_s``; 0 V once tripped. A
        non-finite command trips (a controller bug must not reach the drives)."""
        if self.trip is not None:
            self._u_prev[0] = self._u_prev[1] = 0.0
            return 0.0, 0.0
        if not (math.isfinite(ux) and math.isfinite(uy)):
            self._set(Reason.COMMAND, f"controller output is not finite: ({ux!r}, {uy!r})",
                      t_ns, 0 if not math.isfinite(ux) else 1)
            self._u_prev[0] = self._u_prev[1] = 0.0
            return 0.0, 0.0
        umax = self._umax
        step = self._slew * dt_s
        prev = self._u_prev
        ux = _clamp(_clamp(ux, -umax, umax), prev[0] - step, prev[0] + step)
        uy = _clamp(_clamp(uy, -umax, umax), prev[1] - step, prev[1] + step)
        prev[0], prev[1] = ux, uy
        return ux, uy


def _clamp(u: float, lo: float, hi: float) -> float:
    return lo if u < lo else hi if u > hi else u


def _emcy_name(code: int) -> str:
    from pumhil.protocol.definitions import EmcyCode

    try:
        return EmcyCode(code).name.lower()
    except ValueError:
        return "unknown code"
