"""The simulated stage: the plant, one :class:`~.drive.DriveNode` per axis, the clock.

Plant time is kept in integer microseconds (``t_us``) so that both clocks are exact and
repeatable.

Real-time clock (``clock.mode: realtime``)
    Plant time is wall time (``time.perf_counter()``) since the stage started. The plant
    is advanced lazily, from event to event: a SYNC advances it to the SYNC's arrival
    and samples the encoders; a fault reaction or NMT change advances it to now; a 5 ms
    tick catches up while the bus is quiet. In between, the command is held. While the
    next SYNC is due the loop busy-polls (``clock.spin``) and steps the plant in whole
    sub-steps up to now, so the SYNC finds less than one sub-step left and a warm CPU
    (with ``clock.spin: off`` a timer at 0.8 of the period catches up instead). Stepping
    only ever goes up to the present, so nothing received later could have acted
    earlier: the result is the same as stepping lazily at the SYNC. An RPDO does not act
    when it arrives over TCP but at its modelled action time: sample time + TPDO bus
    time + host time + RPDO bus time up to this node (each frame timed by its own
    length, which its node's PDO mapping gives), with the host time
    *measured* (wall time from the flush of the cycle's last TPDO to the RPDO's
    arrival). So a late RPDO acts late, a lost one never, and the watchdog trips on the
    wall clock when RPDOs stop.

Lockstep clock (``clock.mode: lockstep``)
    Only SYNCs move time: each valid SYNC advances the plant exactly ``period_s`` and
    samples. RPDOs act at sample time + the modelled latency with the *configured*
    ``host_time_s`` (within one cycle the RPDOs are serialised by arbitration,
    independent of the order they arrived in). The watchdog counts SYNCs only, and from
    the first SYNC on the heartbeats count plant time too (before it they run on the
    wall clock, so that the host finds the nodes): after the drives have seen a SYNC,
    each sends its heartbeat when one is due. So the same frames give identical samples
    and the same frames back, in the same order, on every run: SYNC, the TPDOs in id
    order, then any heartbeats in id order. Look-ahead: once a SYNC's TPDOs are out,
    nothing the host sends in reply can act before the earliest modelled RPDO end (TPDO
    bus time + host time + the shortest RPDO a node takes). The plant is stepped up to the last sub-step grid
    point before that while the host computes, instead of after the next SYNC arrives:
    the same steps, off the critical path of the cycle. A frame that acts at once (NMT,
    a fault) therefore acts at that horizon at the earliest - where a host's reaction to
    the samples could land anyway.

Between events the plant is stepped on its own sub-step grid (partial steps only to
reach a grid point or an event), one sub-step at a time near a limit switch, so that the
switch trips within one sub-step of the crossing.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from .bustime import BusTiming, CycleModel
from .config import SimConfig
from .drive import CanFrame, DriveNode, DriveParams
from .hub import Attachment, Frame, Hub
from .reactor import Reactor, Timer

__all__ = ["SimulatedStage"]

#: Upper bound on any axis' acceleration (mm/s^2) for "the switch cannot be reached in
#: this step" (X at 10 V is ~5e4); at least 4x the truth's b0 * u_max.
_ACC_BOUND_MIN = 2.0e5
#: The idle catch-up tick of the real-time clock (when SYNCs stop).
_TICK_S = 0.005
#: Real time: busy-poll for the next SYNC from this fraction of the period after the
#: last one to :data:`_SPIN_TO_FRACTION` (see Reactor.spin_window), stepping the plant
#: up to now on each idle pass, so the SYNC finds less than one sub-step left to
#: integrate and warm code to run. ``_SPIN_TO_FRACTION = 0`` disables it.
_SPIN_FROM_FRACTION = 0.7
_SPIN_TO_FRACTION = 1.3
#: Real time without the spin: a timer at this fraction of the period after a SYNC
#: catches the plant up to then, so the next SYNC has less to integrate before it can
#: answer.
_CATCH_UP_FRACTION = 0.8
#: Lockstep: after a cycle's TPDOs (and the look-ahead) busy-poll this long for the
#: host's RPDOs (they come some 60 us later): the host's send then finds the simulator
#: awake - no cross-CPU wake-up in its path nor in ours - and a cycle is ~5 % shorter.
#: Bounded, so even under SCHED_FIFO it takes a fraction of the CPU; ``clock.spin``
#: (spin_enabled) governs it too.
_LOCKSTEP_SPIN_S = 2e-4

_perf = time.perf_counter


def spin_enabled(setting: str) -> bool:
    """``clock.spin``: ``on``/``off``, or ``auto``: on where the machine has more than
    one CPU (the simulator itself is usually pinned to the CPUs the loop leaves). The
    poll is bounded (0.7 to 1.3 periods after each SYNC), so even under SCHED_FIFO it
    leaves the CPU's normal tasks 40 % of it; on a single CPU it would take that from
    the host. Measured under SCHED_FIFO on a 2-CPU VM (bench_realtime.py, three 30 s
    pairs): 0-173 missing samples with the poll, 374-499 without, and the host's RPDO
    sends faster too - a wake-up preempts at once, but a halted vCPU wakes slowly."""
    if setting in ("on", "off"):
        return setting == "on"
    import os
    return (os.cpu_count() or 1) > 1


class _Action:
    __slots__ = ("t_us", "volts", "key", "applied", "t_sample_us")

    def __init__(self, t_us: int, volts: float, key: int, t_sample_us: int):
        self.t_us = t_us
        self.volts = volts
        self.key = key
        self.applied = False
        self.t_sample_us = t_sample_us  # the cycle's sample: t_us - this is the latency


class _Cycle:
    """One SYNC's worth of the latency model."""

    __slots__ = ("t_sample_us", "sync_seq", "tpdo_bytes", "tpdos", "model", "begun",
                 "actions", "t_ref_wall", "has_tpdo", "timing", "offers")

    def __init__(self, timing: BusTiming, t_sample_us: int, sync_seq: int,
                 t_ref_wall: float):
        self.t_sample_us = t_sample_us
        self.sync_seq = sync_seq
        #: the data bytes of each TPDO the SYNC brought (its node's mapping): the model's
        self.tpdo_bytes: list[int] = []
        self.tpdos: list[Frame] = []
        self.model: CycleModel | None = None
        self.timing = timing
        self.begun = False
        self.actions: dict[int, tuple[int, _Action]] = {}  # key -> (axis, action)
        self.t_ref_wall = t_ref_wall
        self.has_tpdo = False
        #: Lockstep: the RPDOs so far, (node, host_s, now - sample).
        self.offers: list[tuple[int, float, int, int]] = []


def _not_attached(can_id: int, data: bytes) -> Frame:
    raise RuntimeError("node not attached to a bus")


class _NodeIO:
    """The :class:`~.drive.DriveIO` of one node: the stage's own methods and, once the
    node is attached (:meth:`attach`), its attachment's ``send``.

    Bound methods held as attributes, not methods that forward: the 1 kHz path (sample,
    send, tpdo_sent) then calls straight into the stage and the hub."""

    __slots__ = ("att", "send", "now_us", "wall", "call_at", "sample", "tpdo_sent",
                 "output", "position_counts")

    def __init__(self, stage: SimulatedStage):
        self.att: Attachment | None = None
        self.send: Callable[[int, bytes], Frame] = _not_attached
        self.now_us: Callable[[], int] = stage.now_us
        self.wall: Callable[[], float] = _perf
        self.call_at: Callable[[float, Callable[[], None]], Timer] = \
            stage.reactor.call_at
        self.sample: Callable[[int, CanFrame], tuple[int, int]] = stage._sample
        self.tpdo_sent: Callable[[int, CanFrame, Frame], None] = stage._tpdo_sent
        self.output: Callable[[int, float, CanFrame | None], None] = stage._output
        self.position_counts: Callable[[int], int] = stage.position_counts

    def attach(self, att: Attachment | None) -> None:
        """The node's bus attachment (None: detached)."""
        self.att = att
        self.send = _not_attached if att is None else att.send


class SimulatedStage:
    """Plant + two drives + clock, on a :class:`~.hub.Hub` run by a
    :class:`~.reactor.Reactor`. The drives reach the stage only through their
    :class:`~.drive.DriveIO`; the stage drives them through their public methods.

    ``plant``: anything with the StagePlant API (default: ``StagePlant(truth, seed)``).
    Call :meth:`start` once the hub exists: the nodes attach (in id order, so their
    TPDOs go out in arbitration order) and boot.
    """

    def __init__(self, config: SimConfig, reactor: Reactor, hub: Hub, *,
                 truth: Any = None, plant: Any = None):
        self.config = config
        self.reactor = reactor
        self.hub = hub
        b = config.bus
        self.timing = BusTiming(b.bitrate, b.fd, b.data_bitrate)
        c = config.clock
        self.lockstep = c.mode == "lockstep"
        self.period_us = int(round(c.period_s * 1e6))
        self.host_time_s = c.host_time_s
        self._set_plant(plant, truth)
        self._make_drives()
        # plant-side state
        self._t_us = 0
        self._t0_wall = _perf()
        self._k = 0  # lockstep: SYNCs so far
        self._advancing = False
        self._cmd_v = [0.0, 0.0]      # what each drive's output stage is asked for
        self._eff_v = (0.0, 0.0)      # what reaches the plant (after the switch gate)
        self._pending: list[list[_Action]] = [[], []]
        self._switch = [0, 0]
        self._cycle: _Cycle | None = None
        self._last_sync_seq = -1
        self._ticked_seq = -1
        self._lookahead_seq = -1
        self._ends_memo: dict[tuple, dict[int, int]] = {}
        self._sample_seq = -1
        self._samples: tuple[int, int] = (0, 0)
        self._tick: Timer | None = None
        self._catch_up: Timer | None = None
        self.started = False
        #: Fault injection (firmware_sim/faults.py): maps each SYNC's encoder counts.
        self.sample_filter: Any = None
        self.spin = (not self.lockstep) and spin_enabled(c.spin)
        self._lockstep_spin = self.lockstep and spin_enabled(c.spin)
        # statistics
        self.n_syncs = 0
        self.n_cycles_with_rpdo = 0
        self.n_late_actions = 0
        #: The largest |position| each axis has reached (after every plant step), mm.
        self.max_abs_mm = [0.0, 0.0]
        self.lat_stats = {0: _Stat(), 1: _Stat()}
        self.host_stats = _Stat()

    # ------------------------------------------------------------------ set-up
    def _set_plant(self, plant: Any, truth: Any) -> None:
        if plant is None:
            from .plant import StagePlant
            if truth is None:
                from .truth import load_truth
                truth = load_truth()
            plant = StagePlant(truth, seed=self.config.seed)
        self.plant = plant
        self.truth: Any = truth if truth is not None else getattr(plant, "truth", None)
        h_s = float(getattr(plant, "h_s", 1e-4))
        self._h_s = h_s
        h_us = h_s * 1e6
        exact = abs(h_us - round(h_us)) < 1e-6 and h_us >= 1
        self._h_us = int(round(h_us)) if exact else 0  # 0: no whole-us sub-step grid
        self._counts_per_mm = self._read_counts_per_mm()
        self._acc_bound = self._read_acc_bound()

    def _make_drives(self) -> None:
        d = self.config.drives
        self.limit_mm = d.limit_switch_mm
        params = DriveParams(heartbeat_ms=d.heartbeat_ms,
                             watchdog_periods=d.watchdog_periods,
                             period_s=self.config.clock.period_s,
                             limit_switch_mm=d.limit_switch_mm,
                             realtime=not self.lockstep)
        self._ios = [_NodeIO(self), _NodeIO(self)]
        self.nodes = [DriveNode(d.node_ids.x, 0, params, self._ios[0], self._dictionary(0)),
                      DriveNode(d.node_ids.y, 1, params, self._ios[1], self._dictionary(1))]
        #: cia401+cia406 with two nodes per axis: the encoder modules (the axis's sample)
        self.encoders: list[DriveNode] = []
        for axis in (0, 1):
            enc = getattr(d.encoder_node_ids, "xy"[axis])
            if enc is not None:
                io = _NodeIO(self)
                self._ios.append(io)
                self.encoders.append(DriveNode(enc, axis, params, io, self._dictionary(axis, enc)))
        self._io_of = {id(n): io for n, io in zip(self.nodes + self.encoders, self._ios)}
        self._nodes_by_id = sorted(self.nodes + self.encoders, key=lambda n: n.node_id)

    def _dictionary(self, axis: int, encoder: int | None = None) -> Any:
        """A standard profile's node (``encoder``: the axis's encoder module, that node id):
        its object dictionary from its EDS, with the values and refusals the configuration
        injects; None for the bridge."""
        d = self.config.drives
        if d.profile == "pumhil-bridge":
            return None
        from .config import PROFILE_EDS, parse_od_item
        from .od import DEVICES_DIR, NodeDictionary

        a = "xy"[axis]
        if encoder is not None:
            node_id = encoder
            eds = getattr(d.encoder_eds, a) or DEVICES_DIR / "cia406-encoder.eds"
        else:
            node_id = (d.node_ids.x, d.node_ids.y)[axis]
            two = getattr(d.encoder_node_ids, a) is not None
            eds = getattr(d.eds, a) or DEVICES_DIR / (
                "cia401-analog-output.eds" if two else PROFILE_EDS[d.profile])
        od = NodeDictionary(eds, node_id)
        for item in d.od_values:
            n, index, sub, value = parse_od_item(item)
            if n == node_id:
                od.set_value(index, sub, value)
        for item in d.sdo_aborts:
            n, index, sub, code = parse_od_item(item)
            if n == node_id:
                od.refuse[(index, sub)] = code
        return od

    def _read_counts_per_mm(self) -> float:
        try:
            return 1000.0 / float(self.truth.encoder.resolution_um)
        except (AttributeError, TypeError, ValueError, ZeroDivisionError):
            return 10000.0

    def _read_acc_bound(self) -> float:
        try:
            p = self.truth.plant
            return max(_ACC_BOUND_MIN, 4.0 * max(abs(p.x.b0), abs(p.y.b0)) * p.u_max_v)
        except (AttributeError, TypeError, ValueError):
            return _ACC_BOUND_MIN * 5

    def start(self) -> None:
        """Attach the nodes (id order) and power them up: boot-up messages go out."""
        if self.started:
            return
        self.started = True
        self._t0_wall = _perf()
        self._t_us = 0
        self._check_switches(initial=True)
        # The clock reads SYNCs before the drives do (attached first): it moves plant
        # time to the sample instant once per SYNC, whatever the drives' NMT states.
        self._clock_att = self.hub.attach("stage-clock", self._on_clock_frame,
                                          accept=frozenset((0x080,)))
        for node in self._nodes_by_id:
            io = self._io_of[id(node)]
            # The acceptance filter drops what the sibling drive produces (its TPDO,
            # EMCY and heartbeat) and the host's RPDO to it: nothing for this node, and
            # half the frames at 1 kHz.
            sib = self.nodes[1 - node.axis].node_id
            io.attach(self.hub.attach(f"drive-{'xy'[node.axis]}-{node.node_id}",
                                      node.on_frame,
                                      reject=frozenset((0x180 + sib, 0x080 + sib,
                                                        0x700 + sib, 0x200 + sib))))
        if self.lockstep:
            # Attached after the drives: called once they have answered a SYNC.
            self._clock_tail_att = self.hub.attach("stage-clock-tail", self._after_sync,
                                                   accept=frozenset((0x080,)))
        for node in self._nodes_by_id:
            node.power_on()
        if not self.lockstep:
            self._tick = self.reactor.call_later(_TICK_S, self._on_tick)
            if self.spin:
                self.reactor.on_spin = self._on_spin
        else:
            self.reactor.after_events(self._look_ahead)  # after the hub's flush

    def stop(self) -> None:
        for node in self.nodes + self.encoders:
            node.shutdown()
        for t in (self._tick, self._catch_up):
            if t is not None:
                t.cancel()
        self._tick = self._catch_up = None
        self.reactor.remove_after(self._look_ahead)
        if self.reactor.on_spin == self._on_spin:
            self.reactor.on_spin = None
            self.reactor.spin_window(0.0, 0.0)
        for io in self._ios:
            if io.att is not None:
                io.att.detach()
                io.attach(None)
        for name in ("_clock_att", "_clock_tail_att"):
            att = getattr(self, name, None)
            if att is not None:
                att.detach()
                setattr(self, name, None)

    # ------------------------------------------------------------------ time
    def wall_us(self, t_wall: float) -> int:
        return int(round((t_wall - self._t0_wall) * 1e6))

    def now_us(self) -> int:
        """The world's time now: plant time (lockstep, or while stepping) or wall
        time."""
        if self.lockstep or self._advancing:
            return self._t_us
        w = self.wall_us(_perf())
        return w if w > self._t_us else self._t_us

    @property
    def t_us(self) -> int:
        """Plant time reached so far, in us."""
        return self._t_us

    def _on_tick(self) -> None:
        self._tick = self.reactor.call_later(_TICK_S, self._on_tick)
        now = self.wall_us(_perf())
        if now - self._t_us > 2 * self.period_us:
            self.advance_to(now)

    def _on_catch_up(self) -> None:
        self._catch_up = None
        self._on_spin()

    def _on_spin(self) -> None:
        # Whole sub-steps up to now: cheap, and keeps the plant's code warm for SYNCs.
        now = self.wall_us(_perf())
        h = self._h_us
        target = now - now % h if h else now
        if target > self._t_us:
            self.advance_to(target)

    def _look_ahead(self) -> None:
        """Lockstep: step up to the cycle's causality horizon (see the module doc)."""
        c = self._cycle
        if c is None or c.sync_seq == self._lookahead_seq or not self.started:
            return
        self._lookahead_seq = c.sync_seq
        host_us = self.host_time_s * 1e6 if c.tpdos else 0.0
        horizon = c.t_sample_us + self._earliest_action_us(c, host_us)
        h = self._h_us
        target = int(horizon) - int(horizon) % h if h else int(horizon)
        # floor, and one us of margin for the model's float rounding of the end time
        target = min(target, int(math.floor(horizon)) - 1)
        if target > self._t_us:
            self.advance_to(target)
        # A trace's batch goes out now, while the host computes, not in a pass the host
        # waits for.
        self.hub.flush_listeners(managed=True)
        if self._lockstep_spin:
            now = _perf()
            self.reactor.spin_window(now, now + _LOCKSTEP_SPIN_S)

    def _earliest_action_us(self, c: _Cycle, host_us: float) -> float:
        """From the sample, the earliest an RPDO of this cycle can act: the TPDOs the SYNC
        brought, the host time, then the shortest RPDO a node takes (its mapping's length:
        an RPDO of another length is dropped and never acts)."""
        ft = self.timing.frame_time_s
        tpdos_s = sum(ft(n) for n in c.tpdo_bytes)
        rpdo_s = min(ft(node.rpdo_dlc) for node in self.nodes)
        return (tpdos_s + rpdo_s) * 1e6 + host_us

    # ------------------------------------------------------------------ plant stepping
    def advance_to(self, target_us: int) -> None:
        """Step the plant to ``target_us``, acting on commands and switches on the way.

        Steps end at sub-step grid points, pending command times and ``target_us``; a
        multi-sub-step jump is only taken where no limit switch can be reached within
        it."""
        if self._advancing or target_us <= self._t_us:
            if not self._advancing:
                self._apply_due(self._t_us)
            return
        self._advancing = True
        try:
            t = self._t_us
            self._apply_due(t)
            h = self._h_us
            pend_x, pend_y = self._pending
            advance = self.plant.advance
            h_s = self._h_s
            lim = self.limit_mm
            sw = self._switch
            mx = self.max_abs_mm
            true_state = self.plant.true_state
            watchdog_due = None if self.lockstep else self._watchdog_due_us
            wd = None
            while t < target_us:
                nxt = target_us
                if pend_x and t < pend_x[0].t_us < nxt:
                    nxt = pend_x[0].t_us
                if pend_y and t < pend_y[0].t_us < nxt:
                    nxt = pend_y[0].t_us
                if watchdog_due is not None:
                    wd = watchdog_due()
                    if wd is not None and t < wd < nxt:
                        nxt = wd
                if h:
                    off = t % h
                    if off:                         # partial step up to the grid
                        end = t - off + h
                        if end > nxt:
                            end = nxt
                        advance((end - t) * 1e-6)
                    elif nxt - t < h:               # partial step from the grid
                        end = nxt
                        advance((end - t) * 1e-6)
                    elif nxt - t < 2 * h or self._near_switch((nxt - t) * 1e-6):
                        end = t + h                 # one whole sub-step
                        advance(h_s)
                    else:                           # k whole sub-steps: switch far
                        k = (nxt - t) // h
                        end = t + k * h
                        advance(k * h_s)
                else:
                    step = max(1, int(h_s * 1e6))
                    near = t + step < nxt and self._near_switch((nxt - t) * 1e-6)
                    end = t + step if near else nxt
                    advance((end - t) * 1e-6)
                t = self._t_us = end
                qx, qy = true_state()[0]
                if qx > mx[0] or -qx > mx[0]:
                    mx[0] = abs(qx)
                if qy > mx[1] or -qy > mx[1]:
                    mx[1] = abs(qy)
                if not (-lim < qx < lim and -lim < qy < lim) or sw[0] or sw[1]:
                    self._check_switches()
                if (pend_x and pend_x[0].t_us <= t) or (pend_y and pend_y[0].t_us <= t):
                    self._apply_due(t)
                if wd is not None and wd <= t:
                    self._trip_due_watchdogs(t)
        finally:
            self._advancing = False

    # A real drive's command watchdog is a hardware timer: it trips on time even when
    # the firmware (here: this process, stalled by the VM or a debugger) falls behind.
    # So when the plant catches up over a gap, the command acts only until each drive's
    # watchdog deadline.
    def _watchdog_due_us(self) -> int | None:
        if self.lockstep:
            return None
        due = None
        for node in self.nodes:
            t = node.watchdog_due
            if t is not None:
                d = self.wall_us(t)
                if due is None or d < due:
                    due = d
        return due

    def _trip_due_watchdogs(self, t_us: int) -> None:
        for node in self.nodes:
            t = node.watchdog_due
            if t is not None and self.wall_us(t) <= t_us:
                node.check_watchdog()

    def _near_switch(self, dt_s: float) -> bool:
        (qx, qy), (vx, vy) = self.plant.true_state()
        reach = 0.5 * self._acc_bound * dt_s * dt_s
        lim = self.limit_mm
        return (abs(qx) + abs(vx) * dt_s + reach >= lim
                or abs(qy) + abs(vy) * dt_s + reach >= lim)

    def _check_switches(self, initial: bool = False) -> None:
        q, _ = self.plant.true_state()
        lim = self.limit_mm
        for axis in (0, 1):
            s = 1 if q[axis] >= lim else (-1 if q[axis] <= -lim else 0)
            if s != self._switch[axis] or initial:
                self._switch[axis] = s
                if not initial:
                    self.nodes[axis].on_limit(s)
                else:
                    self.nodes[axis].limit = s
                self._update_plant_command()

    def _apply_due(self, t: int) -> None:
        changed = False
        for axis in (0, 1):
            pend = self._pending[axis]
            while pend and pend[0].t_us <= t:
                a = pend.pop(0)
                a.applied = True
                self._cmd_v[axis] = a.volts
                self.lat_stats[axis].add(a.t_us - a.t_sample_us)
                changed = True
        if changed:
            self._update_plant_command()

    def _update_plant_command(self) -> None:
        eff = (self.nodes[0].gate(self._cmd_v[0]), self.nodes[1].gate(self._cmd_v[1]))
        if eff != self._eff_v:
            self._eff_v = eff
            self.plant.set_command(eff)

    @property
    def counts_per_mm(self) -> float:
        """The encoder's resolution (the truth's), counts per mm."""
        return self._counts_per_mm

    def position_counts(self, axis: int) -> int:
        q, _ = self.plant.true_state()
        return int(math.floor(q[axis] * self._counts_per_mm + 0.5))

    # ------------------------------------------------------------------ bus side
    def _on_clock_frame(self, f: Frame) -> None:
        d = f.data
        if len(d) == 1 and 0 < d[0] <= 240 and f.seq != self._last_sync_seq:
            self._last_sync_seq = f.seq
            self._on_sync(f)

    def _after_sync(self, f: Frame) -> None:
        """Lockstep: the drives have seen the SYNC that set the clock; their heartbeats,
        in id order (after their TPDOs on the bus)."""
        c = self._cycle
        if c is None or c.sync_seq != f.seq or self._ticked_seq == f.seq:
            return
        self._ticked_seq = f.seq
        for node in self._nodes_by_id:
            node.on_clock(c.t_sample_us)

    def sync_lost(self) -> None:
        """Lockstep: the host sent a SYNC that a fault took for good (dropped, refused).
        Its period still passes: the plant moves on under the held commands and each drive's
        watchdog counts it, but nothing is sampled. So the next sample is two periods on, as
        a real drive's timer would show it."""
        if not (self.lockstep and self.started):
            return
        self._k += 1
        self.advance_to(self._k * self.period_us)
        for node in self.nodes:
            node.period_without_sync()

    def _on_sync(self, f: Frame) -> None:
        self.n_syncs += 1
        if self.lockstep:
            self._k += 1
            t = self._k * self.period_us
        else:
            t = max(self.wall_us(f.t), self._t_us)
        self.advance_to(t)
        prev = self._cycle
        if prev is not None:
            for _axis, a in prev.actions.values():
                if not a.applied and a.t_us > t:
                    self.n_late_actions += 1
        self._cycle = _Cycle(self.timing, t, f.seq, f.t)
        if not self.lockstep:
            period_s = self.period_us * 1e-6
            if self.spin:
                self.reactor.spin_window(f.t + _SPIN_FROM_FRACTION * period_s,
                                         f.t + _SPIN_TO_FRACTION * period_s)
            elif _CATCH_UP_FRACTION > 0:
                if self._catch_up is not None:
                    self._catch_up.cancel()
                self._catch_up = self.reactor.call_at(
                    f.t + _CATCH_UP_FRACTION * period_s, self._on_catch_up)

    def _sample(self, axis: int, sync: CanFrame) -> tuple[int, int]:
        if self._sample_seq != sync.seq:
            self._sample_seq = sync.seq
            self._samples = self.plant.sample_counts()
            if self.sample_filter is not None:
                self._samples = self.sample_filter(self._samples)
        return self._samples[axis], self._t_us

    def _tpdo_sent(self, axis: int, sync: CanFrame, tpdo: Frame) -> None:
        c = self._cycle
        if c is not None and c.sync_seq == sync.seq and not c.begun:
            c.tpdo_bytes.append(len(tpdo.data))
            c.tpdos.append(tpdo)
            c.has_tpdo = True

    def _output(self, axis: int, volts: float, rpdo: CanFrame | None) -> None:
        if rpdo is None:
            self._output_now(axis, volts)
        else:
            self._output_rpdo(axis, volts, rpdo)

    def _output_now(self, axis: int, volts: float) -> None:
        if not self._advancing and self.started:
            self.advance_to(self.now_us())
        for a in self._pending[axis]:
            a.applied = True  # superseded: never acts
        self._pending[axis] = []
        self._cmd_v[axis] = volts
        self._update_plant_command()

    def _output_rpdo(self, axis: int, volts: float, f: CanFrame) -> None:
        c = self._cycle
        if c is None:
            # No SYNC yet: the RPDO's own frame time from its arrival.
            c = self._cycle = _Cycle(self.timing, self.now_us(), -1, f.t)
        if not c.begun:
            self._begin_rpdos(c, f)
        node_id = self.nodes[axis].node_id
        if self.lockstep:
            host_s = self.host_time_s if c.has_tpdo else 0.0
            ends = self._lockstep_ends(c, node_id, host_s, len(f.data))
        else:
            model = c.model
            assert model is not None  # made by _begin_rpdos
            host_s = max(0.0, f.t - c.t_ref_wall)
            ends = {k: int(round(e * 1e6)) for k, e in
                    model.add_rpdo(node_id, host_s, len(f.data), now_s=self._t_us * 1e-6).items()}
        self.host_stats.add(host_s * 1e6)
        key = max(ends)  # the newest offer has the highest key
        a = _Action(0, volts, key, c.t_sample_us)
        c.actions[key] = (axis, a)
        if len(c.actions) == 1:
            self.n_cycles_with_rpdo += 1
        self._place(c, ends, axis, a)
        # real time: a command that is already due (slow host path) acts now
        if not self.lockstep and a.t_us <= self._t_us:
            self._apply_due(self._t_us)

    def _begin_rpdos(self, c: _Cycle, f: CanFrame) -> None:
        """The cycle's first RPDO: its bus model (real time) and the reference of the
        measured host time (when the TPDOs went out)."""
        c.begun = True
        if not self.lockstep:
            c.model = CycleModel(c.timing)
            c.model.begin(c.t_sample_us * 1e-6, c.tpdo_bytes)
        if c.tpdos:
            c.t_ref_wall = max(tp.t_out or tp.t for tp in c.tpdos)
        else:
            c.t_ref_wall = f.t

    def _place(self, c: _Cycle, ends: dict[int, int], axis: int, a: _Action) -> None:
        """(Re)place the actions of the cycle not acted on yet, and queue ``a``."""
        touched = set()
        t_now = self._t_us
        for k, t_end in ends.items():
            ax, act = c.actions[k]
            if act.applied:
                continue
            act.t_us = t_end if t_end > t_now else t_now
            touched.add(ax)
        touched.add(axis)
        self._pending[axis].append(a)
        for ax in touched:
            # Commands of one axis act in the order they were received (one COB-ID
            # never overtakes itself on a CAN bus); only a clamp to "now" can break
            # that order.
            p = self._pending[ax]
            for i in range(1, len(p)):
                if p[i].t_us < p[i - 1].t_us:
                    p[i].t_us = p[i - 1].t_us

    def _lockstep_ends(self, c: _Cycle, node_id: int, host_s: float, n_bytes: int) -> dict[int, int]:
        """The action time (us) of every RPDO of a lockstep cycle after this offer. In
        lockstep the host time is a constant, so a cycle's offers repeat from cycle to
        cycle: the bus model runs once per distinct sequence (on times relative to the
        sample) and is looked up after that."""
        c.offers.append((node_id, host_s, n_bytes, self._t_us - c.t_sample_us))
        key = (tuple(c.tpdo_bytes), tuple(c.offers))
        rel = self._ends_memo.get(key)
        if rel is None:
            model = CycleModel(c.timing)
            model.begin(0.0, c.tpdo_bytes)
            for n, hs, nb, now_rel_us in c.offers:
                ends = model.add_rpdo(n, hs, nb, now_s=now_rel_us * 1e-6)
            rel = {k: int(round(e * 1e6)) for k, e in ends.items()}
            if len(self._ends_memo) >= 256:
                self._ends_memo.clear()
            self._ends_memo[key] = rel
        t0 = c.t_sample_us
        return {k: t0 + r for k, r in rel.items()}

    # ------------------------------------------------------------------ info
    def stats(self) -> dict[str, Any]:
        (qx, qy), _ = self.plant.true_state()
        return {
            "clock": "lockstep" if self.lockstep else "realtime",
            "spin": self.spin,
            "t_us": self._t_us,
            "position_mm": [qx, qy],
            "max_abs_position_mm": [round(v, 9) for v in self.max_abs_mm],
            "syncs": self.n_syncs,
            "cycles_with_rpdo": self.n_cycles_with_rpdo,
            "late_actions": self.n_late_actions,
            "latency_us": {"xy"[a]: s.summary() for a, s in self.lat_stats.items()},
            "host_time_us": self.host_stats.summary(),
            "nodes": {"xy"[n.axis]: n.snapshot() for n in self.nodes},
            **({"encoder_nodes": {"xy"[n.axis]: n.snapshot() for n in self.encoders}} if self.encoders else {}),
        }


class _Stat:
    __slots__ = ("n", "total", "lo", "hi", "last")

    def __init__(self) -> None:
        self.n = 0
        self.total = 0.0
        self.lo = math.inf
        self.hi = -math.inf
        self.last = math.nan

    def add(self, v: float) -> None:
        self.n += 1
        self.total += v
        self.last = v
        if v < self.lo:
            self.lo = v
        if v > self.hi:
            self.hi = v

    def summary(self) -> dict[str, float | int | None]:
        if not self.n:
            return {"n": 0}
        return {"n": self.n, "mean": round(self.total / self.n, 1),
                "min": round(self.lo, 1), "max": round(self.hi, 1),
                "last": round(self.last, 1)}
