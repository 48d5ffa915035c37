"""The host's configuration: ``configs/stage.yaml`` and ``configs/experiments/*.yaml``.

The stage file holds what the host knows: the nominal model of each axis (the paper's
identified transfer functions, eqs (28)-(29)), encoder scaling, limits, controller gains, the bus
and the loop. The simulator's "truth" is a different file of the simulator's own
(``firmware_sim/truth.yaml``): the host never sees it.

An experiment file holds one of the paper's experiments: its trajectory, duration, evaluation
window, an optional input disturbance the host adds to the command (as the paper did on its rig
for section 5.4), and which cell of the paper's tables it reproduces. The file name without
``.yaml`` is the experiment's name everywhere.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pumhil.config.schema import (
    ConfigError,
    FieldError,
    build,
    build_with_overrides,
    read_yaml,
    spec,
)
from pumhil.motion import trajectories as tr

PACKAGE_ROOT = Path(__file__).resolve().parents[1]
REPO_CONFIGS = PACKAGE_ROOT.parent / "configs"


# --------------------------------------------------------------------------- stage


@dataclass(frozen=True, kw_only=True)
class AxisConfig:
    node_id: int = spec(doc="CAN node id of this axis' drive", min=1, max=127)
    b0: float = spec(doc="nominal input gain b0 of eq (1)/(5), mm/(s^2 V)", min=0, exclusive_min=True)
    a1: float = spec(doc="nominal damping a1, 1/s", min=0)
    a0: float = spec(doc="nominal stiffness a0, 1/s^2", min=0)
    resolution_um: float = spec(0.1, doc="encoder resolution, µm per count", min=0, exclusive_min=True)
    direction: int = spec(1, doc="+1 or -1: sign from encoder counts to the stage's axis")
    offset_mm: float = spec(0.0, doc="stage position at encoder count 0, mm")

    def validate(self):
        if self.direction not in (1, -1):
            raise FieldError("direction", f"must be 1 or -1, got {self.direction!r}")

    @property
    def mm_per_count(self) -> float:
        """Signed: direction x resolution, mm per encoder count."""
        return self.resolution_um * 1e-3 * self.direction

    def position_mm(self, counts: Any) -> Any:
        """Encoder counts (an int, or an array) to the stage's position, mm. The one place
        counts become millimetres: the loop, compare, check and accept all call it."""
        return counts * self.mm_per_count + self.offset_mm


@dataclass(frozen=True, kw_only=True)
class Axes:
    x: AxisConfig = spec(doc="the X axis (base axis)")
    y: AxisConfig = spec(doc="the Y axis (rides on the X mover)")

    def validate(self):
        if self.x.node_id == self.y.node_id:
            raise FieldError("y.node_id", f"node id {self.y.node_id} is used twice (x and y)")


@dataclass(frozen=True, kw_only=True)
class Limits:
    hard_stroke_mm: float = spec(10.0, doc="mechanical stroke of each axis, ±mm", min=0, exclusive_min=True)
    soft_stroke_mm: float = spec(9.5, min=0, exclusive_min=True,
                                 doc="soft stroke limit, ±mm; trajectories and the supervisor stay inside")
    velocity_mm_s: float = spec(100.0, doc="velocity limit, mm/s", min=0, exclusive_min=True)
    acceleration_mm_s2: float = spec(5000.0, doc="reference acceleration limit, mm/s^2", min=0, exclusive_min=True)
    command_v: float = spec(10.0, doc="command saturation, ±V", min=0, exclusive_min=True, max=10.0)
    slew_v_per_s: float = spec(20000.0, doc="command slew-rate limit, V/s", min=0, exclusive_min=True)
    following_error_mm: float = spec(0.2, doc="following-error limit, mm", min=0, exclusive_min=True)
    encoder_jump_mm: float = spec(0.5, min=0, exclusive_min=True,
                                  doc="an encoder step larger than this in one period is a fault, mm")
    braking_mm_s2: float = spec(2000.0, min=0, exclusive_min=True,
                                doc="deceleration assumed in the stopping-distance check, mm/s^2")

    def validate(self):
        if self.soft_stroke_mm >= self.hard_stroke_mm:
            raise FieldError("soft_stroke_mm", f"must be inside the hard stroke ±{self.hard_stroke_mm:g} mm, "
                                               f"got {self.soft_stroke_mm!r}")


@dataclass(frozen=True, kw_only=True)
class PerAxis:
    x: float = spec(doc="X axis value")
    y: float = spec(doc="Y axis value")


@dataclass(frozen=True, kw_only=True)
class FeedbackGains:
    bandwidth_hz: PerAxis = spec(default_factory=lambda: PerAxis(x=100.0, y=80.0),
                                 doc="w_c/(2 pi) per axis: k1 = k2 = ks = w_c as in section 4.3")
    k1: PerAxis | None = spec(None, doc="override k1 of eq (14), rad/s")
    k2: PerAxis | None = spec(None, doc="override k2 of eq (14), rad/s^2")
    ks: PerAxis | None = spec(None, doc="override ks of eq (15), 1/s")
    beta: PerAxis = spec(default_factory=lambda: PerAxis(x=0.001, y=0.001), doc="switching gain beta of eq (15)")

    def resolved(self) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """(k1, k2, ks) as (x, y) tuples."""
        wc = (2 * math.pi * self.bandwidth_hz.x, 2 * math.pi * self.bandwidth_hz.y)

        def pick(o):
            return wc if o is None else (o.x, o.y)

        return pick(self.k1), pick(self.k2), pick(self.ks)

    def validate(self):
        for name, (vx, vy) in zip(("k1", "k2", "ks"), self.resolved()):
            for ax, v in (("x", vx), ("y", vy)):
                if not v > 0:
                    raise FieldError(f"{name}.{ax}", f"must be > 0 so that s^2 + k1 s + k2 is Hurwitz, got {v!r}")
        for ax, v in (("x", self.beta.x), ("y", self.beta.y)):
            if v < 0:
                raise FieldError(f"beta.{ax}", f"must be >= 0, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class AsmcOptions:
    gamma_x: tuple[float, float, float, float, float] = spec(
        (10.0, 10.0, 1000.0, 10.0, 1.0), doc="Gamma_x of eq (20) for [a_x1, a_x0, f_x1, c1, f_x2+c2]", min=0)
    gamma_y: tuple[float, float, float, float] = spec(
        (10.0, 10.0, 1000.0, 10.0), doc="Gamma_y of eq (18) for [a_y1, a_y0, f_y1, f_y2]", min=0)
    coupling_adaptation: bool = spec(True, doc="adapt the coupling coefficient c1 (section 5.1 case 2)")
    projection: bool = spec(False, doc="project the estimates onto [theta_min, theta_max] (off in the paper)")
    projection_width: float = spec(0.5, min=0,
                                   doc="projection bounds: identified value ±width*|value|, friction within "
                                       "±projection_friction_mm_s2")
    projection_friction_mm_s2: float = spec(5000.0, doc="bound on friction/coupling/offset estimates, mm/s^2", min=0)
    boundary_layer: float | None = spec(None, min=0, exclusive_min=True,
                                        doc="replace sign(sigma) by sat(sigma/phi) with this phi (off in the paper)")


def _interval(key: str, value: tuple[float, float]) -> None:
    if not value[0] <= value[1]:
        raise FieldError(key, f"must be [min, max] with min <= max, got {list(value)!r}")


@dataclass(frozen=True, kw_only=True)
class AsmcPlusBoxX:
    """(P1) The X axis' box, [min, max] per estimate (theta_x = [a1, a0, f1, c1, f2+c2], the
    break-away f_s and the input gain b0_hat), physical units: with the gain adapted, the
    estimates are accelerations of the stage, not of its nominal model."""

    a1_per_s: tuple[float, float] = spec((0.0, 1000.0), doc="a_x1: damping, 1/s (>= 0: passive)")
    a0_per_s2: tuple[float, float] = spec((0.0, 2000.0), doc="a_x0: stiffness, 1/s^2 (>= 0)")
    f1_mm_s2: tuple[float, float] = spec((-10000.0, 0.0), doc="f_x1: Coulomb friction, mm/s^2 (<= 0: it opposes "
                                                                "the motion)")
    c1_mm_s2: tuple[float, float] = spec((-2000.0, 2000.0), doc="c1: coupling from Y, mm/s^2")
    f2c2_mm_s2: tuple[float, float] = spec((-2000.0, 2000.0), doc="f_x2 + c2: constant and asymmetric part, mm/s^2")
    fs_mm_s2: tuple[float, float] = spec((-5000.0, 0.0), doc="f_s: break-away excess (P5), mm/s^2 (<= 0)")
    b0_mm_s2_per_v: tuple[float, float] = spec((1000.0, 20000.0),
                                               doc="b0_hat (P3), mm/(s^2 V): min > 0, away from zero; applied "
                                                   "whenever gain_adaptation is on")

    def validate(self):
        for f in dataclasses.fields(self):
            _interval(f.name, getattr(self, f.name))
        if not self.b0_mm_s2_per_v[0] > 0:
            raise FieldError("b0_mm_s2_per_v", f"min must be > 0 (the gain estimate stays away from zero), got "
                                               f"{list(self.b0_mm_s2_per_v)!r}")


@dataclass(frozen=True, kw_only=True)
class AsmcPlusBoxY:
    """(P1) The Y axis' box (theta_y = [a1, a0, f1, f2], f_s, b0_hat)."""

    a1_per_s: tuple[float, float] = spec((0.0, 1000.0), doc="a_y1: damping, 1/s (>= 0: passive)")
    a0_per_s2: tuple[float, float] = spec((0.0, 2000.0), doc="a_y0: stiffness, 1/s^2 (>= 0)")
    f1_mm_s2: tuple[float, float] = spec((-5000.0, 0.0), doc="f_y1: Coulomb friction, mm/s^2 (<= 0)")
    f2_mm_s2: tuple[float, float] = spec((-2000.0, 2000.0), doc="f_y2: constant and asymmetric part, mm/s^2")
    fs_mm_s2: tuple[float, float] = spec((-3000.0, 0.0), doc="f_s: break-away excess (P5), mm/s^2 (<= 0)")
    b0_mm_s2_per_v: tuple[float, float] = spec((500.0, 10000.0),
                                               doc="b0_hat (P3), mm/(s^2 V): min > 0; applied whenever "
                                                   "gain_adaptation is on")

    validate = AsmcPlusBoxX.validate


@dataclass(frozen=True, kw_only=True)
class AsmcPlusOptions:
    """ASMC+ (pumhil/controllers/asmc_plus.py, docs/controllers.md): ASMC's settings
    (controllers.asmc, controllers.feedback) with the changes (P1)-(P8), each one switched off
    by its key; all off, ASMC+ is ASMC."""

    gamma_x: tuple[float, float, float, float, float] | None = spec(
        (10.0, 10.0, 10000.0, 10.0, 1.0), min=0,
        doc="Gamma_x of eq (20) for [a_x1, a_x0, f_x1, c1, f_x2+c2]; null: controllers.asmc.gamma_x")
    gamma_y: tuple[float, float, float, float] | None = spec(
        (10.0, 10.0, 3000.0, 10.0), min=0, doc="Gamma_y of eq (18) for [a_y1, a_y0, f_y1, f_y2]; null: "
                                               "controllers.asmc.gamma_y")
    projection: bool = spec(True, doc="(P1) project theta and f_s onto box_x/box_y after every step")
    box_x: AsmcPlusBoxX = spec(default_factory=AsmcPlusBoxX, doc="(P1) the X axis' box")
    box_y: AsmcPlusBoxY = spec(default_factory=AsmcPlusBoxY, doc="(P1) the Y axis' box")
    leakage_per_s: float = spec(0.0, min=0, max=10.0,
                                doc="(P2) sigma-modification: every estimate leaks toward its initial value at "
                                    "this rate, 1/s (0: off)")
    gain_adaptation: bool = spec(True, doc="(P3) adapt 1/b0 of the feedforward, projected onto box_*.b0_mm_s2_per_v")
    gamma_b0inv_v_s4_mm3: PerAxis = spec(default_factory=lambda: PerAxis(x=3e-8, y=3e-8),
                                         doc="(P3) rate gamma_rho of the inverse gain, V s^4/mm^3")
    friction_feedforward: bool = spec(True, doc="(P4) friction and coupling columns on the desired velocity at "
                                                "actuation time (off: the measured velocity, the paper)")
    friction_velocity_scale_mm_s: float | None = spec(None, min=0, exclusive_min=True,
                                                      doc="(P4) tanh(w/scale) instead of sign(w), mm/s (null: sign)")
    breakaway: bool = spec(True, doc="(P5) the break-away column -sign(w) exp(-(w/v_b)^2) and its estimate f_s")
    breakaway_velocity_mm_s: float = spec(1.0, min=0, exclusive_min=True, max=100.0,
                                          doc="(P5) v_b, the velocity below which static friction shows, mm/s")
    gamma_breakaway: PerAxis = spec(default_factory=lambda: PerAxis(x=1000.0, y=1000.0),
                                    doc="(P5) adaptation rate of f_s")
    feedforward_lead_s: PerAxis | None = spec(None, doc="(P6) the feedforward is that of this long after the sample, s "
                                                        "(0 to 0.005; {x: 0, y: 0}: off); null: each axis' bus "
                                                        "latency (pumhil.protocol.timing) plus half a period")
    matched_velocity_error: bool = spec(True, doc="(P7) the velocity error against the reference's backward difference "
                                                  "(off: against its velocity, the paper)")
    desired_regressor: bool = spec(True, doc="(P8) the a1, a0 columns on the desired state at actuation time, the "
                                             "nominal a1 de + a0 e kept as feedback (off: the measured state)")

    def validate(self):
        for name in ("gamma_b0inv_v_s4_mm3", "gamma_breakaway"):
            for ax in ("x", "y"):
                v = getattr(getattr(self, name), ax)
                if v < 0:
                    raise FieldError(f"{name}.{ax}", f"must be >= 0, got {v!r}")
        if self.feedforward_lead_s is not None:
            for ax in ("x", "y"):
                v = getattr(self.feedforward_lead_s, ax)
                if not 0 <= v <= 0.005:
                    raise FieldError(f"feedforward_lead_s.{ax}", f"must be in [0, 0.005] s, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class SmcEsoOptions:
    observer_bandwidth_hz: float = spec(150.0, doc="ESO bandwidth w0/(2 pi), section 4.3", min=0, exclusive_min=True)


@dataclass(frozen=True, kw_only=True)
class ControllersConfig:
    feedback: FeedbackGains = spec(default_factory=FeedbackGains, doc="gains shared by all three controllers")
    asmc: AsmcOptions = spec(default_factory=AsmcOptions, doc="ASMC adaptation")
    asmc_plus: AsmcPlusOptions = spec(default_factory=AsmcPlusOptions,
                                      doc="ASMC+: ASMC with bounded, gain-aware adaptation, friction at reversals and "
                                          "a delay-aware feedforward (issue 17)")
    smc_eso: SmcEsoOptions = spec(default_factory=SmcEsoOptions, doc="SMC-ESO observer")
    velocity_lowpass_hz: float | None = spec(None, min=0, exclusive_min=True,
                                             doc="first-order low-pass on the velocity estimate (off: plain backward "
                                                 "difference)")
    delay_compensation_s: float = spec(0.0, min=0, max=0.005,
                                       doc="predict the state this far ahead (the sample-to-actuation latency), s")


@dataclass(frozen=True, kw_only=True)
class SimulationConfig:
    latency_s: float = spec(5e-5, min=0, max=0.001,
                            doc="offline sample-to-actuation latency; 50 µs models the paper's dSPACE DS1104 (analog "
                                "I/O, compute well inside the period)")
    seed: int = spec(0, doc="seed of the simulated stage's noise", min=0)
    truth: str | None = spec(None, doc="simulator truth file (default: firmware_sim's own truth.yaml)")


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """The CAN bus of ``pumhil run`` without ``--sim``. Unset keys fall back to python-can's own
    configuration (``~/.canrc``, ``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``); the
    command line (``-i``, ``-c``, ``-b``, ``--bus-kwargs``) overrides both."""

    interface: str | None = spec(None,
                                 doc="python-can interface (socketcan, socketcand, pcan, kvaser, ...); null: "
                                     "python-can's config/env")
    channel: str | None = spec(None,
                               doc="channel, e.g. can0 (socketcan) or vcan0 (socketcand); null: python-can's "
                                   "config/env")
    bitrate: int | None = spec(None, min=1, max=8_000_000,
                               doc="bit/s given to the interface and used for the bus-load estimate (null: "
                                   "python-can's config, else 1 Mbit/s assumed)")
    host: str | None = spec(None, doc="socketcand server address")
    port: int | None = spec(None, doc="socketcand server port", min=1, max=65535)
    kwargs: dict[str, Any] = spec(default_factory=dict,
                                  doc="further keyword arguments of can.Bus (e.g. tcp_tune: true)")

    def validate(self):
        if self.interface is not None:
            import can  # deferred: compare and the config tests do not need python-can loaded

            if self.interface not in can.VALID_INTERFACES:
                import difflib

                close = difflib.get_close_matches(self.interface, sorted(can.VALID_INTERFACES), n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                raise FieldError("interface", f"unknown python-can interface {self.interface!r}{hint}")
        reserved = {"interface", "channel", "bitrate", "host", "port"} & set(self.kwargs)
        if reserved:
            k = sorted(reserved)[0]
            raise FieldError(f"kwargs.{k}", f"set bus.{k} instead of passing it in kwargs")


@dataclass(frozen=True, kw_only=True)
class LoopConfig:
    """The 1 kHz loop of ``pumhil run`` (pumhil/rt/loop.py)."""

    period_s: float = spec(0.001, doc="SYNC period, s (the drives' 1 kHz)", min=0.0002, max=0.01)
    spin_s: float = spec(200e-6, min=0, max=0.002,
                         doc="busy-wait this long before each deadline instead of sleeping, s")
    sample_timeout_s: float = spec(600e-6, min=50e-6, max=0.01,
                                   doc="wait this long after SYNC for both TPDOs, s (a later one counts as missing)")
    lockstep_sample_timeout_s: float = spec(0.5, min=0.001, max=10.0,
                                            doc="--lockstep: wait this long for the simulator's TPDOs (over "
                                                "unixcan: for its echo, asked after 2 ms), s")
    host_time_s: float = spec(200e-6, min=0, max=0.001,
                              doc="--sim --lockstep: the host time of the simulator's latency model, s")
    realtime: bool = spec(True,
                          doc="ask for SCHED_FIFO, CPU affinity and mlockall (a one-line warning where not permitted)")
    priority: int = spec(80, doc="SCHED_FIFO priority of the loop process", min=1, max=99)
    scheduler: Literal["fifo", "other"] = spec("fifo",
                                               doc="fifo: SCHED_FIFO at priority where permitted; other: the normal "
                                                   "scheduler, still pinned, locked and without timer slack (where "
                                                   "real-time priority is not wanted or not granted)")
    cpu: int | None = spec(None, doc="CPU the loop is pinned to (null: the last CPU)", min=0)
    sim_realtime: bool = spec(True,
                              doc="--sim: run the simulator SCHED_FIFO at priority-1 on another CPU, where permitted "
                                  "(also with scheduler other: the simulated drives stand for hardware, which answers "
                                  "on time whatever the host's scheduling)")
    sim_transport: Literal["unixcan", "socketcand"] = spec(
        "unixcan", doc="--sim: the loop's way onto the simulator's bus: unixcan (binary records over a Unix "
                       "socket, as cheap as a kernel CAN socket) or socketcand (python-can's TCP text client); "
                       "the trace and any other tool stay on socketcand, on the same bus")
    sample_poll: Literal["auto", "always", "never"] = spec(
        "auto", doc="busy-poll the bus for the drives' TPDOs (at most 1 ms after the SYNC) instead of "
                    "sleeping: a loop woken from sleep starts its step with cold caches (on this "
                    "project's VM a 13 us step took 27); auto: in lockstep, where the loop runs "
                    "SCHED_FIFO (loop.realtime) on a CPU of its own and two more are left for the "
                    "simulator and the CSV writer; not in real time (docs/benchmarks.md)")
    enable_timeout_s: float = spec(0.5, doc="CiA 402 enable sequence must finish within this, s", min=0.01, max=10.0)
    lead_in_speed_mm_s: float = spec(2.0, min=0, exclusive_min=True, max=50.0,
                                     doc="mean speed of the minimum-jerk move to the trajectory's start, mm/s")
    lead_in_min_s: float = spec(0.1, doc="shortest move to the start, s", min=0, max=10.0)
    lead_in_tolerance_mm: float = spec(0.001, doc="closer than this to the start: no move", min=0, max=0.1)
    ramp_down_s: float = spec(0.05, doc="commands ramp to zero over this after the experiment, s", min=0, max=5.0)
    disable_wait_s: float = spec(0.02, min=0, max=1.0,
                                 doc="after a stop, wait this long for the drives to report disabled, s")
    snapshot_hz: float = spec(15.0, doc="rate of the snapshots published for a dashboard", min=0.5, max=100.0)
    record_ring_rows: int = spec(16384, min=16, max=10_000_000,
                                 doc="capacity of the loop-to-recorder ring, cycles (full: records dropped and "
                                     "counted)")
    flush_interval_s: float = spec(0.1, doc="the recorder flushes the CSV at least this often, s", min=0.005, max=0.1)

    def validate(self):
        if self.spin_s >= self.period_s:
            raise FieldError("spin_s", f"must be shorter than the period {self.period_s:g} s, got {self.spin_s!r}")
        if self.sample_timeout_s >= self.period_s:
            raise FieldError("sample_timeout_s", f"must be shorter than the period {self.period_s:g} s, "
                                                 f"got {self.sample_timeout_s!r}")


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """Timing-related limits of the safety supervisor (pumhil/rt/safety.py); the motion limits are
    under ``limits:``."""

    heartbeat_timeout_s: float = spec(1.0, min=0.05, max=60.0,
                                      doc="at start-up, every configured node must send a heartbeat within this, s")
    heartbeat_period_s: float = spec(0.1, doc="the drives' heartbeat producer period, s", min=0.001, max=10.0)
    heartbeat_loss_periods: float = spec(3.0, doc="no heartbeat for this many periods: node lost", min=1.0, max=100.0)
    missing_samples_limit: int = spec(3, min=1, max=1000,
                                      doc="this many consecutive cycles without a (fresh) TPDO of a drive: bus or node"
                                          " lost")
    max_consecutive_overruns: int = spec(5, min=0, max=100000,
                                         doc="more consecutive late cycles than this: safety stop")
    late_threshold_s: float = spec(500e-6, min=0, max=0.01,
                                   doc="a cycle whose SYNC goes out later than this after its deadline is late (an "
                                       "overrun)")
    reset_faults_on_start: bool = spec(True,
                                       doc="at start-up, reset a latched drive fault (e.g. the watchdog of an aborted "
                                           "run) once, with a warning")
    bus_load_limit: float = spec(0.9, min=0.05, max=10.0,
                                 doc="bus load (from the traffic seen, every id) above this share of the bit rate: a "
                                     "warning, and a stop if it lasts bus_load_time_s")
    bus_load_time_s: float = spec(0.2, min=0.01, max=60.0,
                                  doc="bus load above bus_load_limit for this long: safety stop, s")
    parent_timeout_s: float = spec(0.25, min=0.01, max=10.0,
                                   doc="the loop stops the drives when pumhil run's heartbeat is older than this, s (a"
                                       " stopped or hung parent; a dead one is seen within a period; before the bus is"
                                       " opened, nothing driven yet, it may be silent 5 s)")


@dataclass(frozen=True, kw_only=True)
class DriveAxisConfig:
    """One axis's CAN node(s) beyond the node id (axes.<axis>.node_id): EDS, scaling, identity."""

    eds: str | None = spec(None, doc="EDS/DCF of the axis' node (its analog output module with cia401+cia406); "
                                     "a bare name is looked up in configs/devices (null: the profile's file there)")
    encoder_node_id: int | None = spec(None, min=1, max=127,
                                       doc="cia401+cia406: the encoder module's node id (null: one node per axis, "
                                           "axes.<axis>.node_id has both)")
    encoder_eds: str | None = spec(None, doc="cia401+cia406: the encoder module's EDS (null: cia406-encoder.eds)")
    command_per_v: float | None = spec(None, doc="set-point units per volt of command; a negative value reverses "
                                                 "the command (null: the profile's: bridge 1000 mV, cia402 torque "
                                                 "1000 per mille (rated torque 1 V), velocity 10000, cia401 3276.7 = "
                                                 "0x7FFF/10 V)")
    vendor_id: int | None = spec(None, min=0, max=0xFFFFFFFF, doc="0x1018:01 the node must report (null: the EDS's)")
    product_code: int | None = spec(None, min=0, max=0xFFFFFFFF,
                                    doc="0x1018:02 the node must report (null: the EDS's)")
    revision: int | None = spec(None, min=0, max=0xFFFFFFFF,
                                doc="0x1018:03 the node must report (null: not checked)")

    def validate(self):
        if self.command_per_v is not None and not (math.isfinite(self.command_per_v) and self.command_per_v != 0):
            raise FieldError("command_per_v", f"must be a non-zero number, got {self.command_per_v!r}")


@dataclass(frozen=True, kw_only=True)
class DrivesConfig:
    """What the nodes on the bus are (docs/hardware.md): the bridge firmware of docs/protocol.md, or
    standard CANopen devices commissioned from their EDS by SDO before the loop starts."""

    profile: Literal["pumhil-bridge", "cia402", "cia401+cia406"] = spec(
        "pumhil-bridge", doc="pumhil-bridge: docs/protocol.md's firmware (no SDO); cia402: a CiA 402 drive in a "
                             "cyclic synchronous mode; cia401+cia406: an analog output module and an encoder module")
    setpoint: Literal["torque", "velocity"] = spec(
        "torque", doc="cia402: cyclic synchronous torque (0x6060 = 10, 0x6071) or velocity (9, 0x60FF)")
    rpdo_timeout_ms: int = spec(5, min=0, max=65535,
                                doc="standard devices: RPDO deadline 0x1400:05, ms (the bridge's 5-period "
                                    "watchdog); 0: off")
    restore_on_exit: bool = spec(False, doc="standard devices: write back, after the run, every object "
                                            "commissioning changed")
    x: DriveAxisConfig = spec(default_factory=DriveAxisConfig, doc="the X axis' node(s)")
    y: DriveAxisConfig = spec(default_factory=DriveAxisConfig, doc="the Y axis' node(s)")

    def validate(self):
        for axis in ("x", "y"):
            a = getattr(self, axis)
            if self.profile != "cia401+cia406" and (a.encoder_node_id is not None or a.encoder_eds is not None):
                raise FieldError(f"{axis}.encoder_node_id", f"only with profile cia401+cia406 (profile is "
                                                            f"{self.profile})")
            if self.profile == "pumhil-bridge" and a.command_per_v not in (None, 1000.0):
                raise FieldError(f"{axis}.command_per_v", f"the bridge takes mV: 1000 or null, got {a.command_per_v!r}")


@dataclass(frozen=True, kw_only=True)
class StageConfig:
    axes: Axes = spec(doc="per-axis nominal model, encoder and CAN node")
    limits: Limits = spec(default_factory=Limits, doc="stroke, velocity and safety limits")
    controllers: ControllersConfig = spec(default_factory=ControllersConfig, doc="controller gains and options")
    simulation: SimulationConfig = spec(default_factory=SimulationConfig, doc="offline simulation (pumhil compare)")
    bus: BusConfig = spec(default_factory=BusConfig, doc="CAN bus of pumhil run without --sim")
    loop: LoopConfig = spec(default_factory=LoopConfig, doc="the 1 kHz loop of pumhil run")
    safety: SafetyConfig = spec(default_factory=SafetyConfig, doc="timing limits of the safety supervisor")
    drives: DrivesConfig = spec(default_factory=DrivesConfig, doc="the nodes on the bus: their profile, EDS and "
                                                                  "scaling (docs/hardware.md)")

    def validate(self):
        ids = [self.axes.x.node_id, self.axes.y.node_id] + [
            n for n in (self.drives.x.encoder_node_id, self.drives.y.encoder_node_id) if n is not None]
        for key, n in (("drives.x.encoder_node_id", self.drives.x.encoder_node_id),
                       ("drives.y.encoder_node_id", self.drives.y.encoder_node_id)):
            if n is not None and ids.count(n) > 1:
                raise FieldError(key, f"node id {n} is used twice")
        # ASMC+'s boxes must hold its initial estimates: the identified a1, a0 and b0 of
        # axes.x/axes.y, and 0 for friction, coupling, offsets and break-away.
        p = self.controllers.asmc_plus
        for axis, box in (("x", p.box_x), ("y", p.box_y)):
            ax = getattr(self.axes, axis)
            checks = []
            if p.projection:
                checks += [(f.name, getattr(box, f.name), 0.0, "0") for f in dataclasses.fields(box)
                           if f.name not in ("a1_per_s", "a0_per_s2", "b0_mm_s2_per_v")]
                checks += [("a1_per_s", box.a1_per_s, ax.a1, f"axes.{axis}.a1 = {ax.a1:g}"),
                           ("a0_per_s2", box.a0_per_s2, ax.a0, f"axes.{axis}.a0 = {ax.a0:g}")]
            if p.gain_adaptation:
                checks.append(("b0_mm_s2_per_v", box.b0_mm_s2_per_v, ax.b0, f"axes.{axis}.b0 = {ax.b0:g}"))
            for name, (lo, hi), init, what in checks:
                if not lo <= init <= hi:
                    raise FieldError(f"controllers.asmc_plus.box_{axis}.{name}",
                                     f"must contain the initial estimate {what}, got {[lo, hi]!r}")


DEFAULT_STAGE = REPO_CONFIGS / "stage.yaml"


def load_stage(path: str | Path | None = None, overrides: list[str] | None = None) -> StageConfig:
    """Load and validate the stage config; ``overrides`` are ``key=value`` strings."""
    p = Path(path) if path is not None else DEFAULT_STAGE
    return build_with_overrides(StageConfig, read_yaml(p), overrides, str(p))


# --------------------------------------------------------------------------- experiments


@dataclass(frozen=True, kw_only=True)
class CircleSpec:
    kind: Literal["circle"] = spec(doc="section 5.2: y = A sin(2 pi f t), x = A (1 - cos(2 pi f t))")
    amplitude_mm: float = spec(doc="A, mm", min=0, exclusive_min=True)
    frequency_hz: float = spec(doc="f, Hz", min=0, exclusive_min=True)
    fade_in_s: float = spec(0.5, doc="envelope rise time", min=0)


@dataclass(frozen=True, kw_only=True)
class SineSpec:
    kind: Literal["sine"] = spec(doc="one axis A sin(2 pi f t), the other at 0")
    axis: Literal["x", "y"] = spec(doc="the moving axis")
    amplitude_mm: float = spec(doc="A, mm", min=0, exclusive_min=True)
    frequency_hz: float = spec(doc="f, Hz", min=0, exclusive_min=True)
    fade_in_s: float = spec(0.5, doc="envelope rise time", min=0)


@dataclass(frozen=True, kw_only=True)
class TriangleSpec:
    kind: Literal["triangle"] = spec(doc="section 5.3: triangular wave from 0 to peak_to_peak_mm")
    axis: Literal["x", "y"] = spec("x", doc="the moving axis (the paper: X)")
    peak_to_peak_mm: float = spec(2.0, doc="wave height, mm", min=0, exclusive_min=True)
    frequency_hz: float = spec(doc="f, Hz", min=0, exclusive_min=True)
    corner_blend_s: float = spec(0.02, doc="parabolic corner blend duration", min=0, exclusive_min=True)


@dataclass(frozen=True, kw_only=True)
class PointToPointSpec:
    kind: Literal["point_to_point"] = spec(doc="minimum-jerk segments through waypoints")
    waypoints_mm: tuple[tuple[float, float], ...] = spec(doc="(x, y) points, mm")
    segment_s: float = spec(doc="time of each move", min=0, exclusive_min=True)
    dwell_s: float = spec(0.0, doc="dwell after each move", min=0)


@dataclass(frozen=True, kw_only=True)
class CsvSpec:
    kind: Literal["csv"] = spec(doc="a trajectory read from CSV (t_s, x_mm, y_mm[, derivatives])")
    path: str = spec(doc="CSV file, relative to the experiment file")


TRAJECTORY_KINDS = {"circle": CircleSpec, "sine": SineSpec, "triangle": TriangleSpec,
                    "point_to_point": PointToPointSpec, "csv": CsvSpec}


@dataclass(frozen=True, kw_only=True)
class DisturbanceSine:
    amplitude_v: float = spec(doc="amplitude, V")
    frequency_hz: float = spec(doc="frequency, Hz", min=0)
    phase_rad: float = spec(0.0, doc="phase, rad")


@dataclass(frozen=True, kw_only=True)
class InputDisturbance:
    offset_v: float = spec(0.0, doc="constant part, V")
    sines: tuple[DisturbanceSine, ...] = spec((), doc="sum of sines, V")

    def at(self, t_s: float) -> float:
        d = self.offset_v
        for s in self.sines:
            d += s.amplitude_v * math.sin(2 * math.pi * s.frequency_hz * t_s + s.phase_rad)
        return d


@dataclass(frozen=True, kw_only=True)
class Disturbances:
    x: InputDisturbance | None = spec(None, doc="added to the X command, V")
    y: InputDisturbance | None = spec(None, doc="added to the Y command, V")


@dataclass(frozen=True, kw_only=True)
class Evaluation:
    start_s: float = spec(doc="evaluation window start (after fade-in and transient)", min=0)
    end_s: float | None = spec(None, doc="evaluation window end (default: end of run)", min=0)


@dataclass(frozen=True, kw_only=True)
class PaperRef:
    table: Literal["table1_circle", "table2_triangle", "table3_robustness", "table4_specified_motion",
                   "section51_coupling"] = spec(doc="the paper's table this experiment reproduces")
    key: str | None = spec(None, doc="the row of that table (frequency in Hz)")


@dataclass(frozen=True, kw_only=True)
class Experiment:
    name: str
    source: str
    description: str
    duration_s: float
    trajectory: Any  # one of TRAJECTORY_KINDS' specs
    evaluation: Evaluation
    disturbance: Disturbances
    paper: PaperRef | None
    variants: tuple[str, ...]

    def make_trajectory(self) -> tr.Trajectory:
        s = self.trajectory
        if isinstance(s, CircleSpec):
            return tr.Circle(s.amplitude_mm, s.frequency_hz, self.duration_s, s.fade_in_s)
        if isinstance(s, SineSpec):
            return tr.Sine(s.axis, s.amplitude_mm, s.frequency_hz, self.duration_s, s.fade_in_s)
        if isinstance(s, TriangleSpec):
            return tr.Triangle(s.axis, s.peak_to_peak_mm, s.frequency_hz, self.duration_s, s.corner_blend_s)
        if isinstance(s, PointToPointSpec):
            return tr.PointToPoint(list(s.waypoints_mm), s.segment_s, s.dwell_s, self.duration_s)
        if isinstance(s, CsvSpec):
            p = Path(s.path)
            if not p.is_absolute():
                p = Path(self.source).parent / p
            try:
                return tr.Tabulated(p)
            except tr.CsvTrajectoryError as exc:
                raise ConfigError(self.source, "trajectory.path", str(exc)) from None
        raise TypeError(s)


@dataclass(frozen=True, kw_only=True)
class _ExperimentFile:
    description: str = spec("", doc="one line shown in reports")
    duration_s: float = spec(doc="run time, s", min=0, exclusive_min=True, max=tr.MAX_DURATION_S)
    trajectory: dict[str, Any] = spec(doc="the reference; `kind` selects circle, sine, triangle, point_to_point or csv")
    evaluation: Evaluation = spec(doc="window of eq (33)")
    disturbance: Disturbances = spec(default_factory=Disturbances, doc="input disturbance added by the host, V")
    paper: PaperRef | None = spec(None, doc="the paper's numbers to compare with")
    variants: tuple[Literal["asmc_no_coupling"], ...] = spec((),
                                                             doc="extra controller variants to compare (section 5.1)")


EXPERIMENTS_DIR = REPO_CONFIGS / "experiments"


def experiment_path(name_or_path: str | Path) -> Path:
    """A path as given, or a bare name looked up in ``configs/experiments``."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    return EXPERIMENTS_DIR / f"{name_or_path}.yaml"


def _missing_experiment(given: str | Path, p: Path) -> ConfigError:
    """An experiment that is not there, with a did-you-mean: among the names in
    ``configs/experiments`` for a bare name, among the files next to it for a path."""
    import difflib

    g = Path(given)
    if g.suffix not in (".yaml", ".yml") and g.parent == Path("."):
        names = list_experiments()
        close = (difflib.get_close_matches(str(given), names, n=1, cutoff=0.6)
                 or difflib.get_close_matches(str(given).lower(), names, n=1, cutoff=0.6))
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        return ConfigError(str(p), "", f"file not found: no experiment {str(given)!r} in "
                           f"configs/experiments{hint}; there: {', '.join(names)} (or give a file)")
    folder = p.parent
    files = sorted(q.name for q in folder.glob("*.y*ml")) if folder.is_dir() else []
    close = difflib.get_close_matches(p.name, files, n=1, cutoff=0.6)
    return ConfigError(str(p), "", "file not found" + (f" (did you mean '{folder / close[0]}'?)"
                                                       if close else ""))


def load_experiment(path: str | Path, limits: Limits | None = None, overrides: list[str] | None = None) -> Experiment:
    """Load an experiment and, given ``limits``, refuse a trajectory that leaves them; an
    experiment that is not there gets a did-you-mean."""
    p = experiment_path(path)
    source = str(p)
    if not p.exists():
        raise _missing_experiment(path, p)
    f = build_with_overrides(_ExperimentFile, read_yaml(p), overrides, source)
    kind = f.trajectory.get("kind")
    if kind not in TRAJECTORY_KINDS:
        import difflib
        close = difflib.get_close_matches(str(kind), TRAJECTORY_KINDS, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ConfigError(source, "trajectory.kind",
                          f"expected one of {', '.join(TRAJECTORY_KINDS)}, got {kind!r}{hint}")
    tspec = build(TRAJECTORY_KINDS[kind], f.trajectory, source, "trajectory")
    if f.evaluation.start_s >= f.duration_s:
        raise ConfigError(source, "evaluation.start_s",
                          f"must be before the end of the run ({f.duration_s:g} s), got {f.evaluation.start_s!r}")
    exp = Experiment(name=p.stem, source=source, description=f.description, duration_s=f.duration_s,
                     trajectory=tspec, evaluation=f.evaluation, disturbance=f.disturbance, paper=f.paper,
                     variants=f.variants)
    try:
        traj = exp.make_trajectory()
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(source, "trajectory", str(exc)) from None
    if limits is not None:
        v = tr.check_limits(traj, limits.soft_stroke_mm, limits.velocity_mm_s, limits.acceleration_mm_s2)
        if v is not None:
            raise ConfigError(source, "trajectory", v.describe() + " (limits from the stage config)")
    return exp


def list_experiments() -> list[str]:
    return sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.yaml"))
