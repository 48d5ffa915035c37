"""Timing budget of one 1 kHz cycle: frame bits, bus load, sample-to-actuation latency.

Pure functions; ``python -m pumhil.protocol.timing --markdown`` prints the tables that
``docs/protocol.md`` carries (a test checks the doc against this output).

Bit counts are worst case (maximum stuffing) and include the 3-bit intermission, so that the
times of consecutive frames add up to the SOF-to-SOF spacing of back-to-back frames.

Classic CAN (Tindell, Burns & Wellings 1994; Davis et al. 2007, "Controller Area Network (CAN)
schedulability analysis: refuted, revisited and revised", eq. (1)-(2)):
    bits = g + 8n + 13 + floor((g + 8n - 1) / 4),  g = 34 (11-bit id) or 54 (29-bit id)
i.e. 47 + 8n + floor((34 + 8n - 1)/4) for 11-bit ids: the g + 8n bits from SOF to the end of
the CRC sequence are stuffed (worst case one stuff bit per 4 bits after the first), the 13
bits of CRC delimiter, ACK, EOF and intermission are not.

CAN FD (ISO 11898-1:2015 frame format; same field counts as the Linux kernel's
``include/linux/can/length.h``, ``can_frame_bits()``): dynamic stuffing covers SOF..data,
h + 8n bits with h = 22 (11-bit id) or 41 (29-bit id); the CRC field has a 4-bit stuff count
(3-bit Gray code + parity) and 17 (n <= 16) or 21 (n > 16) CRC bits, with fixed stuff bits
before the stuff count and after every 4 bits: 6 for CRC17, 7 for CRC21:
    bits = h + 8n + floor((h + 8n - 1) / 4) + (4 + 17 + 6 | 4 + 21 + 7) + 1 + 2 + 7 + 3
With bit-rate switching the data phase runs from ESI to the end of the CRC sequence (the
switch happens at the sample points of BRS and of the CRC delimiter; both bits are counted
at the nominal rate, which is conservative). Of the dynamic stuff bits, up to
floor((h - 5 - 1) / 4) can fall in the nominal-rate part (SOF..BRS); they are all counted
there, the rest in the data phase: the split that maximises the frame time.
"""

from __future__ import annotations

import argparse
import cmath
import math
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from . import definitions as d
from .cobid import cob_id
from .pdo_layout import rpdo_layout, tpdo_layout
from .profiles import default_command_per_v, rpdo_entries, tpdo_entries

if TYPE_CHECKING:  # numpy is imported where it is used: the codecs do not need it
    import numpy as np
    import numpy.typing as npt

    Matrix = npt.NDArray[np.float64]

__all__ = [
    "INTERMISSION_BITS", "FD_LENGTHS", "FrameBits", "frame_bits", "frame_time_s",
    "FrameTiming", "Budget", "cycle_budget", "profile_pdo_dlcs", "stage_pdo_dlcs", "stage_heartbeats",
    "stage_cycle_budget",
    "lockstep_latency_s", "render_markdown", "loop_phase_margin_deg",
    "loop_delay_margin_s", "loop_spectral_radius", "main",
]

INTERMISSION_BITS = 3
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

_CLASSIC_STUFFED = {False: 34, True: 54}   # SOF .. end of CRC sequence, without data
_FD_STUFFED = {False: 22, True: 41}        # SOF .. DLC, without data
_FD_DATA_PHASE_HEADER = 5                  # ESI + DLC
_TAIL_BITS = 1 + 2 + 7 + INTERMISSION_BITS  # CRC delimiter, ACK slot + delimiter, EOF, IFS


def _worst_stuff(stuffed_len: int) -> int:
    """Worst-case stuff bits in a stuffed region: one per 4 bits after the first 5."""
    return (stuffed_len - 1) // 4


class FrameBits(int):
    """Worst-case bits of one frame incl. intermission (an ``int``), with the split between
    the nominal-rate and the data-rate (CAN FD with bit-rate switch) parts."""

    nominal_bits: int
    data_bits: int

    def __new__(cls, nominal_bits: int, data_bits: int = 0) -> FrameBits:
        obj = super().__new__(cls, nominal_bits + data_bits)
        obj.nominal_bits = nominal_bits
        obj.data_bits = data_bits
        return obj

    def time_s(self, bitrate_bps: float, data_bitrate_bps: float | None = None) -> float:
        if not self.data_bits:
            return self.nominal_bits / bitrate_bps
        if not data_bitrate_bps:
            raise ValueError("a frame with data-phase bits needs data_bitrate_bps")
        return self.nominal_bits / bitrate_bps + self.data_bits / data_bitrate_bps

    def __repr__(self) -> str:
        if self.data_bits:
            return f"FrameBits({self.nominal_bits} nominal + {self.data_bits} data)"
        return f"FrameBits({int(self)})"


def frame_bits(dlc: int, fd: bool = False, data_bitrate: float | None = None,
               extended: bool = False) -> FrameBits:
    """Worst-case bits of a data frame with ``dlc`` data bytes, incl. the 3-bit intermission.

    ``fd``: CAN FD frame format. ``data_bitrate``: the FD data-phase bit rate; None means no
    bit-rate switch (the whole FD frame at the nominal rate), otherwise the data-phase bits are
    reported separately in ``.data_bits``. The count does not depend on the rate itself.
    ``dlc`` is the number of data bytes: 0..8, or for FD one of :data:`FD_LENGTHS`.

    >>> [int(frame_bits(n)) for n in (1, 4, 8)]
    [65, 95, 135]
    """
    if isinstance(dlc, bool) or not isinstance(dlc, int):
        raise ValueError(f"dlc must be an int, got {dlc!r}")
    if not fd:
        if data_bitrate is not None:
            raise ValueError("data_bitrate applies to CAN FD frames only")
        if not 0 <= dlc <= 8:
            raise ValueError(f"classic CAN carries 0..8 data bytes, got {dlc}")
        stuffed = _CLASSIC_STUFFED[extended] + 8 * dlc
        return FrameBits(stuffed + _worst_stuff(stuffed) + _TAIL_BITS)
    if dlc not in FD_LENGTHS:
        raise ValueError(f"CAN FD carries one of {FD_LENGTHS} data bytes, got {dlc}")
    if data_bitrate is not None and data_bitrate <= 0:
        raise ValueError(f"data_bitrate must be > 0, got {data_bitrate}")
    header = _FD_STUFFED[extended]
    stuffed = header + 8 * dlc
    stuff = _worst_stuff(stuffed)
    crc_field = 4 + 17 + 6 if dlc <= 16 else 4 + 21 + 7  # stuff count + CRC + fixed stuff
    if data_bitrate is None:
        return FrameBits(stuffed + stuff + crc_field + _TAIL_BITS)
    nominal_header = header - _FD_DATA_PHASE_HEADER
    nominal_stuff = _worst_stuff(nominal_header)
    nominal = nominal_header + nominal_stuff + _TAIL_BITS
    data = _FD_DATA_PHASE_HEADER + 8 * dlc + (stuff - nominal_stuff) + crc_field
    return FrameBits(nominal, data)


def frame_time_s(dlc: int, bitrate_bps: float = d.BITRATE_BPS, fd: bool = False,
                 data_bitrate_bps: float | None = None, extended: bool = False) -> float:
    """Worst-case duration of one frame incl. intermission."""
    return frame_bits(dlc, fd, data_bitrate_bps, extended).time_s(bitrate_bps, data_bitrate_bps)


@dataclass(frozen=True, slots=True)
class FrameTiming:
    name: str
    cob_id: int
    dlc: int
    bits: int
    nominal_bits: int
    data_bits: int
    time_s: float

    @property
    def time_us(self) -> float:
        return self.time_s * 1e6


@dataclass(frozen=True, slots=True)
class Budget:
    """One cycle: SYNC, TPDO1 of every axis (id order), host time, RPDO1 of every axis."""

    bitrate_bps: float
    data_bitrate_bps: float | None
    fd: bool
    n_axes: int
    axes: tuple[str, ...]
    heartbeats: int
    """Heartbeat producers: the nodes (one per axis, or two with a separate encoder module)."""
    host_time_s: float
    period_s: float
    frames: tuple[FrameTiming, ...]
    cycle_bits: int
    cycle_time_s: float
    bus_load: float
    """Bus time of the cycle's frames / period (the 1 kHz traffic)."""
    heartbeat_time_s: float
    heartbeat_load: float
    """All drives' heartbeats averaged over their period (background traffic)."""
    total_load: float
    tpdo_chain_s: float
    rpdo_chain_s: tuple[float, ...]
    """Per axis: bus time of the RPDOs up to and including that axis's."""
    latency_s: tuple[float, ...]
    """Per axis: sample (SYNC reception) to actuation (RPDO reception)."""
    blocking_s: float
    """At most one lower-priority frame (a heartbeat) already on the bus when the host queues
    its RPDOs can delay them by up to its length (CAN is not pre-emptive)."""
    latency_worst_s: tuple[float, ...]
    schedule_s: float
    """SYNC + TPDOs + host + RPDOs (+ blocking): must fit in one period."""


def _axis_name(i: int) -> str:
    return d.AXES[i] if i < len(d.AXES) else f"axis{i + 1}"


def cycle_budget(bitrate: float = d.BITRATE_BPS, n_axes: int = 2,
                 host_time_s: float = 100e-6, fd: bool = False,
                 data_bitrate_bps: float | None = None, *,
                 period_s: float = d.CYCLE_PERIOD_S,
                 heartbeat_period_s: float = d.HEARTBEAT_PERIOD_MS / 1000.0,
                 tpdo_dlc: int = d.TPDO1_FRAME.dlc, rpdo_dlc: int = d.RPDO1_FRAME.dlc,
                 heartbeats: int | None = None) -> Budget:
    """The worst-case budget of one cycle with ``n_axes`` drives (node ids 1..n_axes).
    ``heartbeats``: the nodes producing one (``n_axes`` by default; :func:`stage_heartbeats`).

    ``tpdo_dlc``/``rpdo_dlc``: the data bytes of each axis' TPDO1 and RPDO1, the bridge's 8 and 4
    by default; a standard profile's are its mapping's (:func:`stage_cycle_budget`).

    Latency of axis k (the ids give the bus order: X's frames win arbitration over Y's) =
    all TPDOs + host time + RPDOs of axes 0..k. Counting each frame with its intermission is
    exact for the TPDO chain (the SYNC's intermission precedes the first TPDO) and 3 bits
    conservative for the last RPDO.
    """
    if not 1 <= n_axes <= d.NODE_ID_MAX:
        raise ValueError(f"n_axes must be in 1..{d.NODE_ID_MAX}, got {n_axes}")
    if bitrate <= 0 or host_time_s < 0 or period_s <= 0:
        raise ValueError("bitrate and period must be > 0, host_time_s >= 0")
    if not fd and data_bitrate_bps is not None:
        raise ValueError("data_bitrate_bps applies to CAN FD only")

    def timing(frame: d.FrameDef, node: int | None, label: str, dlc: int | None = None) -> FrameTiming:
        n = frame.dlc if dlc is None else dlc
        b = frame_bits(n, fd, data_bitrate_bps)
        return FrameTiming(label, cob_id(frame.function, node), n, int(b),
                           b.nominal_bits, b.data_bits, b.time_s(bitrate, data_bitrate_bps))

    axes = tuple(_axis_name(i) for i in range(n_axes))
    sync = timing(d.SYNC_FRAME, None, "SYNC")
    tpdos = [timing(d.TPDO1_FRAME, i + 1, f"TPDO1_{a.upper()}", tpdo_dlc) for i, a in enumerate(axes)]
    rpdos = [timing(d.RPDO1_FRAME, i + 1, f"RPDO1_{a.upper()}", rpdo_dlc) for i, a in enumerate(axes)]
    frames = (sync, *tpdos, *rpdos)
    cycle_time = sum(f.time_s for f in frames)
    hb = timing(d.HEARTBEAT_FRAME, 1, "HEARTBEAT")
    n_hb = n_axes if heartbeats is None else heartbeats
    if n_hb < 0:
        raise ValueError(f"heartbeats must be >= 0, got {heartbeats}")
    heartbeat_load = n_hb * hb.time_s / heartbeat_period_s
    tpdo_chain = sum(f.time_s for f in tpdos)
    rpdo_chain = tuple(sum(f.time_s for f in rpdos[: k + 1]) for k in range(n_axes))
    latency = tuple(tpdo_chain + host_time_s + r for r in rpdo_chain)
    blocking = hb.time_s
    return Budget(
        bitrate_bps=bitrate, data_bitrate_bps=data_bitrate_bps, fd=fd, n_axes=n_axes,
        axes=axes, heartbeats=n_hb, host_time_s=host_time_s, period_s=period_s, frames=frames,
        cycle_bits=sum(f.bits for f in frames), cycle_time_s=cycle_time,
        bus_load=cycle_time / period_s, heartbeat_time_s=hb.time_s,
        heartbeat_load=heartbeat_load, total_load=cycle_time / period_s + heartbeat_load,
        tpdo_chain_s=tpdo_chain, rpdo_chain_s=rpdo_chain, latency_s=latency,
        blocking_s=blocking, latency_worst_s=tuple(lat + blocking for lat in latency),
        schedule_s=cycle_time + host_time_s + blocking,
    )


def profile_pdo_dlcs(profile: str, setpoint: str = "torque") -> tuple[int, int]:
    """Data bytes of (TPDO1, RPDO1) with the mappings commissioning gives ``profile``
    (pumhil.protocol.profiles): the bridge 8 and 4, cia402 6 and 4 (torque) or 6 (velocity),
    cia401+cia406 4 and 2 (the encoder's TPDO, the output module's RPDO, whether on one node or
    two). A standard device's EDS only has to hold these objects: the mapping is pumhil's."""
    k = default_command_per_v(profile, setpoint)  # the scaling does not change the length
    tpdo = tpdo_layout(0x180, tpdo_entries(profile), f"{profile} TPDO1")
    rpdo = rpdo_layout(0x200, rpdo_entries(profile, setpoint), k, f"{profile} RPDO1")
    return tpdo.dlc, rpdo.dlc


def stage_pdo_dlcs(stage: Any) -> tuple[int, int]:
    """:func:`profile_pdo_dlcs` of a ``pumhil.config.StageConfig``'s ``drives.profile`` and
    ``drives.setpoint`` (not imported: the protocol imports no other layer)."""
    return profile_pdo_dlcs(stage.drives.profile, stage.drives.setpoint)


def stage_heartbeats(stage: Any) -> int:
    """The stage's heartbeat producers: each axis' node, and its encoder module where
    ``drives.<axis>.encoder_node_id`` makes it a node of its own."""
    return 2 + sum(getattr(stage.drives, a).encoder_node_id is not None for a in ("x", "y"))


def stage_cycle_budget(stage: Any, bitrate: float | None = None, host_time_s: float | None = None,
                       fd: bool = False, data_bitrate_bps: float | None = None) -> Budget:
    """:func:`cycle_budget` of the stage config's bus: its frame lengths (the profile's PDO
    mappings), bit rate (``bus.bitrate``, default 1 Mbit/s), host time and period unless given,
    and one heartbeat per node."""
    tpdo_dlc, rpdo_dlc = stage_pdo_dlcs(stage)
    rate = float(bitrate or stage.bus.bitrate or d.BITRATE_BPS)
    host = float(stage.loop.host_time_s if host_time_s is None else host_time_s)
    return cycle_budget(rate, 2, host, fd, data_bitrate_bps, period_s=float(stage.loop.period_s),
                        tpdo_dlc=tpdo_dlc, rpdo_dlc=rpdo_dlc, heartbeats=stage_heartbeats(stage))


def lockstep_latency_s(stage: Any) -> tuple[float, float]:
    """Sample-to-actuation latency per axis (x, y) of a lockstep run over the bus: the bus
    time of the cycle's frames (both TPDOs, then the RPDOs up to the axis') plus the configured
    host time, each frame as long as the profile's mapping makes it (:func:`stage_cycle_budget`;
    with two nodes per axis still one TPDO per axis, the encoder's). The RPDOs go in the order
    of their COB-IDs, the command nodes' (``axes.<axis>.node_id``): x first unless y's id is
    lower. The one model of ``pumhil run --sim --lockstep`` (re-exported by ``pumhil.ops.run``)
    and of ``pumhil compare --bus-model`` (``offline.compare.BusLockstep``)."""
    first, second = stage_cycle_budget(stage).latency_s[:2]
    if stage.axes.y.node_id < stage.axes.x.node_id:
        return second, first
    return first, second


# ------------------------------------------------------------------------------------------
# Why the RPDO must act on receipt: delay margin of the paper's loop
# ------------------------------------------------------------------------------------------


def _loop_gain(s: complex, a1: float, a0: float, wc: float, controller: str) -> complex:
    """Open loop (cut at the plant input) of the linear part of the paper's controllers on the
    nominal model qdd + a1 qd + a0 q = b0 u, with k1 = k2 = ks = wc (b0 cancels).

    ``"smc"``: eq. (15)/(32) without the sign term: u = (1/b0)[qdd_d + a1 qd + a0 q - k1 ed
    - k2 e - ks sigma], sigma = ed + k1 e + k2 int e; the a1, a0 model terms are feedback too.
    ``"pid"``: eq. (30) with the gains pumhil derives (the printed line is garbled):
    kd = k1 + ks = 2 wc, kp = k2 + ks k1 = wc + wc^2, ki = ks k2 = wc^2.
    """
    plant = 1.0 / (s * s + a1 * s + a0)
    if controller == "smc":
        k1 = k2 = ks = wc
        c = (k1 + ks - a1) * s + (k2 + ks * k1 - a0) + ks * k2 / s
    elif controller == "pid":
        # kd = k1 + ks, kp = k2 + ks k1, ki = ks k2 with k1 = k2 = ks = wc (pumhil.controllers.pid)
        c = 2.0 * wc * s + (wc * wc + wc) + wc * wc / s
    else:
        raise ValueError(f"controller must be 'smc' or 'pid', got {controller!r}")
    return c * plant


def _crossover(a1: float, a0: float, wc: float, controller: str) -> float:
    lo, hi = 1.0, 1e6
    # the highest gain crossover (|L| falls through 1 once above the plant's corner)
    w_prev, m_prev, cross = lo, abs(_loop_gain(1j * lo, a1, a0, wc, controller)), None
    n = 4000
    for i in range(1, n + 1):
        w = lo * (hi / lo) ** (i / n)
        m = abs(_loop_gain(1j * w, a1, a0, wc, controller))
        if m_prev >= 1.0 > m:
            cross = (w_prev, w)
        w_prev, m_prev = w, m
    if cross is None:
        raise ValueError("no gain crossover in 1..1e6 rad/s")
    a, b = cross
    for _ in range(80):
        mid = math.sqrt(a * b)
        if abs(_loop_gain(1j * mid, a1, a0, wc, controller)) >= 1.0:
            a = mid
        else:
            b = mid
    return math.sqrt(a * b)


def loop_phase_margin_deg(a1: float, a0: float, wc_rad_s: float, delay_s: float,
                          controller: str = "smc") -> tuple[float, float]:
    """``(crossover rad/s, phase margin deg)`` of the loop with a pure delay ``delay_s``.

    A continuous-time estimate: sampling enters as delay (a zero-order hold ~ T/2), so
    ``delay_s`` is the total effective loop delay. A negative margin means unstable.
    """
    w = _crossover(a1, a0, wc_rad_s, controller)
    L = _loop_gain(1j * w, a1, a0, wc_rad_s, controller) * cmath.exp(-1j * w * delay_s)
    pm = math.degrees(cmath.phase(L)) + 180.0
    pm = (pm + 180.0) % 360.0 - 180.0
    return w, pm


def loop_delay_margin_s(a1: float, a0: float, wc_rad_s: float,
                        controller: str = "smc") -> float:
    """The total loop delay at which the phase margin reaches 0."""
    w, pm = loop_phase_margin_deg(a1, a0, wc_rad_s, 0.0, controller)
    return math.radians(pm) / w


def _expm(m: Matrix) -> Matrix:
    """Matrix exponential (scaling and squaring with a Taylor series; small matrices only)."""
    import numpy as np

    norm = float(np.abs(m).sum(axis=1).max())
    j = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    a = m / (2.0 ** j)
    term = np.eye(len(m))
    out = term.copy()
    for k in range(1, 20):
        term = term @ a / k
        out = out + term
    for _ in range(j):
        out = out @ out
    return out


def loop_spectral_radius(a1: float, a0: float, b0: float, wc_rad_s: float, delay_s: float,
                         period_s: float = d.CYCLE_PERIOD_S, controller: str = "smc",
                         velocity: str = "backward",
                         gains: tuple[float, float, float] | None = None) -> float:
    """Spectral radius of the sampled loop, exactly: < 1 is stable.

    The nominal plant ``qdd + a1 qd + a0 q = b0 u`` is discretised exactly (zero-order hold)
    with the command of sample k acting ``delay_s`` after the sample (any delay: the period is
    split where the input switches). The controller is the linear part of :func:`_loop_gain`'s
    (regulation to 0, rectangle-rule integral); ``velocity`` is ``"backward"``
    (``(q_k - q_(k-1)) / T``) or ``"ideal"`` (the true velocity at the sample, i.e. a
    lag-free estimator). ``gains``: ``(k1, k2, ks)`` of eqs (14), (15) where they are not all
    ``wc_rad_s`` (section 4.3's choice); PID has the same linear part without the model's terms.
    """
    import numpy as np

    T = period_s
    if delay_s < 0:
        raise ValueError("delay_s must be >= 0")
    if velocity not in ("backward", "ideal"):
        raise ValueError(f"velocity must be 'backward' or 'ideal', got {velocity!r}")
    k1, k2, ks = (wc_rad_s,) * 3 if gains is None else gains
    if controller == "smc":
        cq, cv, ci = (a0 - k2 - ks * k1) / b0, (a1 - k1 - ks) / b0, -ks * k2 / b0
    elif controller == "pid":   # kp = k2 + ks k1, kd = k1 + ks, ki = ks k2 (PidParams)
        cq, cv, ci = -(k2 + ks * k1) / b0, -(k1 + ks) / b0, -ks * k2 / b0
    else:
        raise ValueError(f"controller must be 'smc' or 'pid', got {controller!r}")
    A = np.array([[0.0, 1.0], [-a0, -a1]])
    B = np.array([0.0, b0])

    def zoh(tau: float) -> tuple[Matrix, Matrix]:
        m = np.zeros((3, 3))
        m[:2, :2], m[:2, 2] = A * tau, B * tau
        e = _expm(m)
        return e[:2, :2], e[:2, 2]

    m_whole = int(math.floor(delay_s / T + 1e-12))
    frac = delay_s - m_whole * T
    phi_T, _ = zoh(T)
    phi_rest, gam_rest = zoh(T - frac)
    _, gam_frac = zoh(frac)
    g_old = phi_rest @ gam_frac   # input u_(k-m-1), active on [kT, kT + frac)
    g_new = gam_rest              # input u_(k-m),   active on [kT + frac, (k+1)T)
    # z = [q, v, I_(k-1), q_(k-1), u_(k-1), ..., u_(k-m-1)]
    nh = m_whole + 1
    n = 4 + nh
    u_row = np.zeros(n)           # u_k as a function of z_k
    u_row[0] = cq + ci * T
    u_row[2] = ci
    if velocity == "ideal":
        u_row[1] = cv
    else:
        u_row[0] += cv / T
        u_row[3] = -cv / T

    def u_hist(j: int) -> Matrix:           # row giving u_(k-j) from z_k, j >= 0
        if j == 0:
            return u_row
        r = np.zeros(n)
        r[4 + j - 1] = 1.0
        return r

    M = np.zeros((n, n))
    M[0:2, 0:2] = phi_T
    M[0:2, :] += np.outer(g_new, u_hist(m_whole)) + np.outer(g_old, u_hist(m_whole + 1))
    M[2, 0], M[2, 2] = T, 1.0     # I_k = I_(k-1) + T q_k
    M[3, 0] = 1.0                 # q_(k-1) <- q_k
    M[4, :] = u_row               # u_(k-1) <- u_k
    for j in range(1, nh):
        M[4 + j, 4 + j - 1] = 1.0
    return float(max(abs(np.linalg.eigvals(M))))


# ------------------------------------------------------------------------------------------
# Markdown
# ------------------------------------------------------------------------------------------


def _us(t: float) -> str:
    return f"{t * 1e6:.1f}"


def _rate(bps: float) -> str:
    return f"{bps / 1e6:g} Mbit/s"


def _title(b: Budget) -> str:
    if not b.fd:
        return f"Classic CAN, {_rate(b.bitrate_bps)}"
    if b.data_bitrate_bps is None:
        return f"CAN FD without bit-rate switch, {_rate(b.bitrate_bps)}"
    return (f"CAN FD, {_rate(b.bitrate_bps)} arbitration, "
            f"{_rate(b.data_bitrate_bps)} data")


def _bits_cell(f: FrameTiming) -> str:
    return f"{f.nominal_bits} + {f.data_bits}" if f.data_bits else f"{f.bits}"


def render_markdown(budgets: list[Budget]) -> str:
    """The frame table of each bus configuration, then one latency table per configuration
    with a row per (host time, axis). Budgets of one configuration must be adjacent."""
    out: list[str] = []
    groups: list[list[Budget]] = []
    for b in budgets:
        key = (b.fd, b.bitrate_bps, b.data_bitrate_bps, b.n_axes, b.period_s)
        if groups and (groups[-1][0].fd, groups[-1][0].bitrate_bps,
                       groups[-1][0].data_bitrate_bps, groups[-1][0].n_axes,
                       groups[-1][0].period_s) == key:
            groups[-1].append(b)
        else:
            groups.append([b])
    for group in groups:
        b0 = group[0]
        split = b0.fd and b0.data_bitrate_bps is not None
        bits_head = "bits (nominal + data)" if split else "bits"
        out.append(f"#### {_title(b0)}")
        out.append("")
        out.append(f"| frame | COB-ID | DLC | {bits_head} | time (us) |")
        out.append("|---|---|---:|---:|---:|")
        for f in b0.frames:
            out.append(f"| {f.name} | 0x{f.cob_id:03X} | {f.dlc} | {_bits_cell(f)} "
                       f"| {_us(f.time_s)} |")
        nominal = sum(f.nominal_bits for f in b0.frames)
        data = sum(f.data_bits for f in b0.frames)
        total_cell = f"{nominal} + {data}" if split else f"{b0.cycle_bits}"
        out.append(f"| **cycle** | | | **{total_cell}** | **{_us(b0.cycle_time_s)}** |")
        out.append("")
        out.append(
            f"Bus load at {1 / b0.period_s:g} Hz: **{b0.bus_load * 100:.2f} %** (cycle frames) "
            f"+ {b0.heartbeat_load * 100:.2f} % ({b0.heartbeats} heartbeats of "
            f"{_us(b0.heartbeat_time_s)} us per {d.HEARTBEAT_PERIOD_MS} ms) = "
            f"**{b0.total_load * 100:.2f} %**.")
        out.append("")
        out.append("| host time (us) | axis | TPDOs (us) | RPDOs up to the axis (us) "
                   "| sample-to-actuation (us) | + one heartbeat blocking (us) "
                   "| SYNC-to-last-RPDO span (us) |")
        out.append("|---:|---|---:|---:|---:|---:|---:|")
        for b in group:
            for k, axis in enumerate(b.axes):
                out.append(
                    f"| {_us(b.host_time_s)} | {axis.upper()} | {_us(b.tpdo_chain_s)} "
                    f"| {_us(b.rpdo_chain_s[k])} | **{_us(b.latency_s[k])}** "
                    f"| {_us(b.latency_worst_s[k])} | {_us(b.schedule_s)} |")
        out.append("")
    return "\n".join(out).rstrip("\n") + "\n"


def default_budgets(host_times_us: tuple[float, ...] = (100.0, 200.0),
                    bitrate: float = d.BITRATE_BPS,
                    data_bitrate: float = d.FD_DATA_BITRATE_BPS,
                    modes: tuple[str, ...] = ("classic", "fd"), n_axes: int = 2) -> list[Budget]:
    out = []
    for mode in modes:
        for h in host_times_us:
            if mode == "classic":
                out.append(cycle_budget(bitrate, n_axes, h * 1e-6))
            else:
                out.append(cycle_budget(bitrate, n_axes, h * 1e-6, fd=True,
                                        data_bitrate_bps=data_bitrate))
    return out


def _text(budgets: list[Budget]) -> str:
    lines = []
    for b in budgets:
        lines.append(f"{_title(b)}, {b.n_axes} axes, host time {_us(b.host_time_s)} us")
        for f in b.frames:
            lines.append(f"  {f.name:10s} 0x{f.cob_id:03X} DLC {f.dlc}  {_bits_cell(f):>9s} bits"
                         f"  {_us(f.time_s):>6s} us")
        lines.append(f"  cycle {b.cycle_bits} bits, {_us(b.cycle_time_s)} us, bus load "
                     f"{b.bus_load * 100:.2f} % (+{b.heartbeat_load * 100:.2f} % heartbeats)")
        for k, axis in enumerate(b.axes):
            lines.append(f"  latency {axis.upper()}: {_us(b.latency_s[k])} us "
                         f"(worst with blocking {_us(b.latency_worst_s[k])} us)")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pumhil.protocol.timing",
                                description=__doc__.split("\n")[0])
    p.add_argument("--bitrate", type=float, default=d.BITRATE_BPS,
                   help="nominal (arbitration) bit rate, bit/s")
    p.add_argument("--data-bitrate", type=float, default=None,
                   help=f"CAN FD data bit rate, bit/s (default {d.FD_DATA_BITRATE_BPS:g})")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--fd", action="store_true", help="CAN FD only")
    mode.add_argument("--classic", action="store_true", help="classic CAN only")
    p.add_argument("--host-time-us", type=float, nargs="+", default=[100.0, 200.0],
                   help="host time(s) between the last TPDO and the first RPDO, us")
    p.add_argument("--axes", type=int, default=2, help="number of axes (drives)")
    p.add_argument("--markdown", action="store_true", help="print the docs/protocol.md tables")
    a = p.parse_args(argv)
    if a.classic and a.data_bitrate is not None:
        p.error("--data-bitrate applies to CAN FD")
    modes: tuple[str, ...] = ("fd",) if a.fd else ("classic",) if a.classic else ("classic", "fd")
    budgets = default_budgets(tuple(a.host_time_us), a.bitrate,
                              a.data_bitrate or d.FD_DATA_BITRATE_BPS, modes, a.axes)
    sys.stdout.write(render_markdown(budgets) if a.markdown else _text(budgets))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
