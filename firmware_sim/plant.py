"""The simulated 2-axis PUM stage: the "truth" the drives' firmware talks to.

Per axis (q in mm, u in V; paper eqs (1)-(11)):

    qdd + a1*qd + a0*q = b0*(u_eff + d_in(t)) + f(qd)        [+ coupling Y -> X on X]
    u_eff   = dead_zone(clamp(u, ±u_max_v))
    f(qd)   = offset - sign(qd)*F(qd) - viscous*qd
    F(qd)   = Fc_dir + (Fs - Fc_dir)*exp(-(qd/vs)^2)         (Fc_dir = coulomb_pos / _neg)
    coupling on X = c1*sign(yd) + c2 + k_acc*ydd + k_vel*yd  (eq (8) plus a small extra)

Integration
-----------
Fixed sub-step h = 1 ms / substeps_per_ms. The *linear* part (spring a0, damping a1 + viscous)
is discretised exactly (zero-order hold on the forcing over one sub-step): with
A = [[0, 1], [-a0, -a1]],

    [q', v'] = Phi [q, v] + Gamma * F,    Phi = e^{A h},  Gamma = (int_0^h e^{A s} ds) [0, 1]^T

where F holds b0*(u_eff + d_in), the friction, the offset and the coupling, evaluated once per
sub-step (the disturbance sines at the sub-step midpoint). Why exact rather than semi-implicit
Euler: it costs the same few multiplies per sub-step, the linear response is exact for any h
(so the hand-checkable step-response tests hold to round-off) and the remaining h-dependence is
only that of holding friction/coupling for 100 us, which the tests bound (< 1 % at h/2).

Friction: Karnopp-style stick-slip. Inside the zero-velocity band |qd| <= band the axis sticks
(qd := 0, q held) while the net driving acceleration (everything but friction, including the
spring) is within the static friction; otherwise it breaks away with friction at the static
level opposing the drive. Outside the band friction opposes the velocity. If a sub-step would
reverse the sign of the velocity while friction is active, the velocity is clamped to 0 instead
(friction can stop a motion, never reverse it); the next sub-step then decides stick or slip.
Nothing is stiff and nothing chatters: a stuck axis has exactly qd = 0.

End stops at ±hard_stop_mm are inelastic: position clamped, velocity into the stop zeroed.

Speed: the sub-step loop uses only local floats (no numpy, no attribute lookups, no
allocation); see benchmarks/bench_plant.py.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from .truth import AxisTruth, SineDisturbance, TruthConfig

__all__ = ["StagePlant", "discretise"]

_NOISE_BLOCK = 4096  # normal draws per refill (pairs: x, y)
_TWO_PI = 2.0 * math.pi
_STRIBECK_CUTOFF = 6.0  # beyond |v| > 6*vs, exp(-(v/vs)^2) < 3e-16: skip the exp


def discretise(a0: float, a1: float, h: float) -> tuple[float, float, float, float, float, float]:
    """Exact ZOH discretisation of ``qdd + a1*qd + a0*q = F`` over ``h`` seconds.

    Returns ``(p11, p12, p21, p22, g1, g2)`` with ``q' = p11 q + p12 v + g1 F`` and
    ``v' = p21 q + p22 v + g2 F``. Computed as the exponential of the augmented 3x3 matrix
    ``[[0, 1, 0], [-a0, -a1, 1], [0, 0, 0]] * h`` by scaling and squaring a Taylor series, in
    plain floats (robust for real, complex or repeated eigenvalues, and for a0 = 0).
    """
    m = [[0.0, h, 0.0], [-a0 * h, -a1 * h, h], [0.0, 0.0, 0.0]]
    norm = max(sum(abs(v) for v in row) for row in m)
    s = 0
    while norm > 0.25:
        norm *= 0.5
        s += 1
    scale = 0.5 ** s
    m = [[v * scale for v in row] for row in m]

    def mul(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
        return [[a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3)]
                for i in range(3)]

    e = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    term = [row[:] for row in e]
    for k in range(1, 30):
        term = mul(term, m)
        term = [[v / k for v in row] for row in term]
        e = [[e[i][j] + term[i][j] for j in range(3)] for i in range(3)]
        if max(abs(v) for row in term for v in row) < 1e-18:
            break
    for _ in range(s):
        e = mul(e, e)
    return (e[0][0], e[0][1], e[1][0], e[1][1], e[0][2], e[1][2])


class _AxisConsts:
    """Per-axis constants, unpacked into locals by the sub-step loop."""

    __slots__ = ("b0", "a0", "a1", "fr", "fcp", "fcn", "fsp", "fsn", "dsp", "dsn", "ivs2",
                 "vcut", "offset", "dz_on", "dz")

    def __init__(self, ax: AxisTruth):
        self.b0 = ax.b0
        self.a0 = ax.a0
        self.fr = bool(ax.friction_enabled)
        # Viscous friction is linear: fold it into the exactly discretised damping.
        self.a1 = ax.a1 + (ax.viscous_mm_s2_per_mm_s if self.fr else 0.0)
        self.fcp = ax.coulomb_pos_mm_s2 if self.fr else 0.0
        self.fcn = ax.coulomb_neg_mm_s2 if self.fr else 0.0
        strib = self.fr and ax.stribeck_enabled
        # Break-away (stick) thresholds per direction of the drive.
        self.fsp = ax.static_mm_s2 if strib else self.fcp
        self.fsn = ax.static_mm_s2 if strib else self.fcn
        self.dsp = self.fsp - self.fcp
        self.dsn = self.fsn - self.fcn
        vs = ax.stribeck_velocity_mm_s
        self.ivs2 = 1.0 / (vs * vs)
        # No Stribeck hump: never evaluate the exp.
        self.vcut = _STRIBECK_CUTOFF * vs if strib else 0.0
        self.offset = ax.offset_mm_s2 if self.fr else 0.0
        self.dz_on = bool(ax.dead_zone_enabled)
        self.dz = ax.dead_zone_v if self.dz_on else 0.0


def _check_finite(name: str, v: object) -> float:
    try:
        f = float(v)  # type: ignore[arg-type]  # float() decides; what it rejects is the ValueError below
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a finite number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name}: expected a finite number, got {v!r}")
    return f


class StagePlant:
    """The simulated stage. Axis order is ``(x, y)``; X is the base axis, Y rides on it.

    Deterministic: the same truth, seed and sequence of calls give identical results. The
    encoder noise generator is ``numpy.random.Generator(PCG64(seed))``, restarted by
    :meth:`reset` so that every run after a reset sees the same noise sequence.
    """

    def __init__(self, truth: TruthConfig, seed: int = 0):
        self.truth = truth
        self.seed = int(seed)
        p = truth.plant
        self.h_s: float = p.h_s
        self._cx = _AxisConsts(p.x)
        self._cy = _AxisConsts(p.y)
        self._u_max = p.u_max_v
        self._stop = p.hard_stop_mm
        self._band = p.zero_velocity_band_mm_s
        self._nyquist_hz = 0.5 / self.h_s
        c = p.coupling_y_to_x
        self._c1 = c.c1_mm_s2
        self._c2 = c.c2_mm_s2
        self._kacc = c.k_acc
        self._kvel = c.k_vel_per_s
        enc = truth.encoder
        self._counts_per_mm = 1000.0 / enc.resolution_um
        self._noise_counts = enc.noise_um / enc.resolution_um
        self._disc_main = (discretise(self._cx.a0, self._cx.a1, self.h_s),
                           discretise(self._cy.a0, self._cy.a1, self.h_s))
        self._disc_cache: dict[float, tuple[tuple[float, ...], tuple[float, ...]]] = {}
        # Input disturbance: offsets (V) and sines (b0*amp_v, omega, phase), per axis.
        self._dist_off = {"x": p.x.disturbance.offset_v, "y": p.y.disturbance.offset_v}
        self._dist_sines: dict[str, tuple[tuple[float, float, float], ...]] = {}
        for name, ax in (("x", p.x), ("y", p.y)):
            self._dist_sines[name] = self._sines_tuple(
                name, ax.b0, [(s.amplitude_v, s.frequency_hz, s.phase_rad) for s in ax.disturbance.sines])
        self.reset((p.x.initial_position_mm, p.y.initial_position_mm))

    # ------------------------------------------------------------------ set-up / state

    def reset(self, q_mm: tuple[float, float] | None = None) -> None:
        """Stop the mover at ``q_mm`` (default: the truth's initial position), t_s = 0, command
        0 V, noise generator restarted. Runtime input disturbances set with
        :meth:`set_input_disturbance` are kept (they are configuration, not state)."""
        if q_mm is None:
            q_mm = (self.truth.plant.x.initial_position_mm, self.truth.plant.y.initial_position_mm)
        qx = _check_finite("q_mm[0]", q_mm[0])
        qy = _check_finite("q_mm[1]", q_mm[1])
        for name, q in (("x", qx), ("y", qy)):
            if abs(q) > self._stop:
                raise ValueError(f"reset: {name} = {q!r} mm lies beyond the hard stops "
                                 f"±{self._stop!r} mm")
        self._qx, self._vx, self._qy, self._vy = qx, 0.0, qy, 0.0
        self.t_s: float = 0.0
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._noise: list[float] = []
        self._ni = 0
        self._u_cmd = (0.0, 0.0)
        self._ux_eff = 0.0
        self._uy_eff = 0.0
        self._update_forcing()

    def _sines_tuple(self, axis: str, b0: float, sines: Iterable) -> tuple[tuple[float, float, float], ...]:
        out = []
        for i, s in enumerate(sines):
            if isinstance(s, SineDisturbance):
                s = (s.amplitude_v, s.frequency_hz, s.phase_rad)
            try:
                amp, freq, ph = s
            except (TypeError, ValueError):
                raise ValueError(f"{axis} sines[{i}]: expected (amplitude_v, frequency_hz, "
                                 f"phase_rad), got {s!r}") from None
            amp = _check_finite(f"{axis} sines[{i}].amplitude_v", amp)
            freq = _check_finite(f"{axis} sines[{i}].frequency_hz", freq)
            ph = _check_finite(f"{axis} sines[{i}].phase_rad", ph)
            if not 0.0 <= freq < self._nyquist_hz:
                raise ValueError(f"{axis} sines[{i}].frequency_hz: must be in [0, "
                                 f"{self._nyquist_hz!r}) Hz, got {freq!r}")
            if amp != 0.0:
                out.append((b0 * amp, _TWO_PI * freq, ph))
        return tuple(out)

    def set_input_disturbance(self, axis: str, offset_v: float,
                              sines: Sequence[tuple[float, float, float]]) -> None:
        """Replace d_in(t) on ``axis`` ('x' or 'y'): ``offset_v + sum amp*sin(2 pi f t + phase)``
        volts, t = :attr:`t_s`. ``sines`` is a list of ``(amp_v, freq_hz, phase_rad)``."""
        if axis not in ("x", "y"):
            raise ValueError(f"axis: expected 'x' or 'y', got {axis!r}")
        off = _check_finite(f"{axis} offset_v", offset_v)
        b0 = self._cx.b0 if axis == "x" else self._cy.b0
        tup = self._sines_tuple(axis, b0, sines)
        self._dist_off[axis] = off
        self._dist_sines[axis] = tup
        self._update_forcing()

    def _effective_input(self, u: float, c: _AxisConsts) -> float:
        um = self._u_max
        if u > um:
            u = um
        elif u < -um:
            u = -um
        if c.dz_on:
            dz = c.dz
            if u > dz:
                u -= dz
            elif u < -dz:
                u += dz
            else:
                u = 0.0
        return u

    def _update_forcing(self) -> None:
        cx, cy = self._cx, self._cy
        # The constant part of the forcing on each axis over a held command.
        self._Fx0 = cx.b0 * (self._ux_eff + self._dist_off["x"]) + cx.offset + self._c2
        self._Fy0 = cy.b0 * (self._uy_eff + self._dist_off["y"]) + cy.offset

    # ------------------------------------------------------------------ hot path

    def set_command(self, u_v: tuple[float, float]) -> None:
        """Drive input voltages ``(x, y)``, held (ZOH) until the next call. Saturated to
        ±u_max_v and passed through the dead zone here."""
        ux = float(u_v[0])
        uy = float(u_v[1])
        if ux - ux != 0.0 or uy - uy != 0.0:  # NaN or inf
            raise ValueError(f"set_command: expected finite volts, got {u_v!r}")
        self._u_cmd = (ux, uy)
        cx = self._cx
        cy = self._cy
        self._ux_eff = self._effective_input(ux, cx)
        self._uy_eff = self._effective_input(uy, cy)
        self._Fx0 = cx.b0 * (self._ux_eff + self._dist_off["x"]) + cx.offset + self._c2
        self._Fy0 = cy.b0 * (self._uy_eff + self._dist_off["y"]) + cy.offset

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s`` seconds: whole sub-steps of h, then one shorter final step for
        any remainder (a remainder below 1e-9 h is dropped)."""
        if not dt_s >= 0.0 or dt_s == math.inf:
            raise ValueError(f"advance: dt_s must be finite and >= 0, got {dt_s!r}")
        h = self.h_s
        n = int(dt_s / h + 1e-9)
        rem = dt_s - n * h
        t0 = self.t_s
        if n:
            dx, dy = self._disc_main
            self._run(n, h, t0, dx, dy)
        if rem > 1e-9 * h:
            d = self._disc_cache.get(rem)
            if d is None:
                if len(self._disc_cache) > 256:
                    self._disc_cache.clear()
                d = (discretise(self._cx.a0, self._cx.a1, rem),
                     discretise(self._cy.a0, self._cy.a1, rem))
                self._disc_cache[rem] = d
            self._run(1, rem, t0 + n * h, d[0], d[1])
        self.t_s = t0 + dt_s

    def _run(self, n: int, h: float, t0: float, dx: tuple, dy: tuple) -> None:
        """``n`` sub-steps of ``h`` from ``t0``: Y first over all of them (nothing of X acts
        on Y), then X with Y's coupling forces of each sub-step."""
        self._qy, self._vy, ay, vy = _integrate_axis(
            self._cy, dy, self._qy, self._vy, n, h, t0, self._dist_sines["y"], self._Fy0,
            self._band, self._stop, None)
        self._qx, self._vx, _, _ = _integrate_axis(
            self._cx, dx, self._qx, self._vx, n, h, t0, self._dist_sines["x"], self._Fx0,
            self._band, self._stop, (ay, vy, self._kacc, self._kvel, self._c1))

    def sample_counts(self) -> tuple[int, int]:
        """Encoder reading now, ``(x, y)`` integer counts: true position plus gaussian noise,
        rounded to the nearest count (not wrapped)."""
        cpm = self._counts_per_mm
        sig = self._noise_counts
        if sig:
            i = self._ni
            buf = self._noise
            if i >= len(buf):
                buf = self._noise = self._rng.standard_normal(_NOISE_BLOCK).tolist()
                i = 0
            self._ni = i + 2
            return (math.floor(self._qx * cpm + sig * buf[i] + 0.5),
                    math.floor(self._qy * cpm + sig * buf[i + 1] + 0.5))
        return (math.floor(self._qx * cpm + 0.5), math.floor(self._qy * cpm + 0.5))

    # ------------------------------------------------------------------ inspection

    def true_state(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """``((x_mm, y_mm), (xd_mm_s, yd_mm_s))``, noiseless."""
        return ((self._qx, self._qy), (self._vx, self._vy))

    def at_hard_stop(self) -> tuple[int, int]:
        """Per axis: +1 resting on the + stop, -1 on the - stop, 0 in between."""
        s = self._stop
        return (1 if self._qx >= s else (-1 if self._qx <= -s else 0),
                1 if self._qy >= s else (-1 if self._qy <= -s else 0))

    @property
    def command_v(self) -> tuple[float, float]:
        """The last commanded voltages ``(x, y)`` as given to :meth:`set_command`."""
        return self._u_cmd

    @property
    def effective_input_v(self) -> tuple[float, float]:
        """``(x, y)`` drive inputs after saturation and dead zone (disturbance excluded)."""
        return (self._ux_eff, self._uy_eff)


def _integrate_axis(c: _AxisConsts, disc: tuple, q: float, v: float, n: int, h: float,
                    t0: float, sines: tuple, F0: float, band: float, stop: float,
                    coupling: tuple | None) -> tuple[float, float, list[float], list[float]]:
    """``n`` sub-steps of one axis: the exact discretisation ``disc`` of its linear part, the
    input-disturbance sines, Stribeck friction with stiction inside ``±band``, the hard stops
    at ``±stop``. ``coupling`` = (Y's accelerations, Y's velocities per sub-step, k_acc,
    k_vel, c1) adds Y's forces on X. Returns the end state and the axis' acceleration and
    velocity after each sub-step (what X's coupling needs of Y)."""
    # Everything the loop touches is a local: see the module docstring.
    m11, m12, m21, m22, g1, g2 = disc
    fr, a0, a1, fcp, fcn, fsp, fsn = c.fr, c.a0, c.a1, c.fcp, c.fcn, c.fsp, c.fsn
    dsp, dsn, ivs2, vcut = c.dsp, c.dsn, c.ivs2, c.vcut
    nvcut, nband, nstop, inv_h = -vcut, -band, -stop, 1.0 / h
    exp, sin = math.exp, math.sin
    acc, vel = [0.0] * n, [0.0] * n
    coupled = coupling is not None
    if coupling is not None:
        ay_s, vy_s, kacc, kvel, c1 = coupling
    for k in range(n):
        if not coupled:
            F = F0
        else:
            vy = vy_s[k]
            F = F0 + kacc * ay_s[k] + kvel * vy
            if vy > 0.0:
                F += c1
            elif vy < 0.0:
                F -= c1
        if sines:
            t = t0 + (k + 0.5) * h
            for a, w, ph in sines:
                F += a * sin(w * t + ph)
        moving = True
        if fr:
            if nband <= v <= band:
                drive = F - a0 * q - a1 * v
                if drive > fsp:
                    F -= fsp
                elif drive < -fsn:
                    F += fsn
                else:
                    moving = False
            elif v > 0.0:
                if v < vcut:
                    F -= fcp + dsp * exp(-v * v * ivs2)
                else:
                    F -= fcp
            elif v < nvcut:
                F += fcn
            else:
                F += fcn + dsn * exp(-v * v * ivs2)
        if moving:
            qn = m11 * q + m12 * v + g1 * F
            vn = m21 * q + m22 * v + g2 * F
            if fr and ((v > 0.0 and vn < 0.0) or (v < 0.0 and vn > 0.0)):
                vn = 0.0
            if qn >= stop:
                qn = stop
                if vn > 0.0:
                    vn = 0.0
            elif qn <= nstop:
                qn = nstop
                if vn < 0.0:
                    vn = 0.0
            acc[k] = (vn - v) * inv_h
            q = qn
            v = vn
        else:
            acc[k] = -v * inv_h
            v = 0.0
        vel[k] = v
    return q, v, acc, vel
