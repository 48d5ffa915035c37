"""Reference trajectories: position, velocity and acceleration per axis ``(x, y)``.

Each trajectory is evaluated at an arbitrary time with :meth:`Trajectory.at` (the loop passes
the drives' true sample time, not an assumed grid), in closed form where one exists. Units:
mm, mm/s, mm/s^2, s.

The paper's references start with a non-zero velocity (``y_d = A sin(2 pi f t)`` has slope
``2 pi f A`` at t = 0: 63 mm/s for the 10 Hz circle). A real stage cannot follow a velocity
step, and the step would dominate the first period's error, so the periodic references are
multiplied by a C2 envelope that rises from 0 to 1 over ``fade_in_s`` (quintic smootherstep).
The evaluation window of every experiment starts after the fade-in.
"""

from __future__ import annotations

import bisect
import csv
import math
import os
import typing
from abc import ABC, abstractmethod
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pumhil.controllers.base import Reference

TWO_PI = 2.0 * math.pi
MAX_DURATION_S = 3600.0     # the longest experiment, and the longest span of a CSV path
MAX_CSV_ROWS = 1_000_000    # samples of a CSV path: 1000 s at 1 kHz
MAX_CSV_BYTES = 100_000_000  # 1e6 rows of seven columns at full float precision fit


def smootherstep(tau: float) -> tuple[float, float, float]:
    """Quintic 10t^3 - 15t^4 + 6t^5 on [0, 1] and its first two derivatives (per unit tau)."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t2 = tau * tau
    t3 = t2 * tau
    return (t3 * (10.0 - 15.0 * tau + 6.0 * t2),
            30.0 * t2 * (1.0 - 2.0 * tau + t2),
            60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2))


class Trajectory(ABC):
    """A reference for both axes over ``[0, duration_s]``."""

    duration_s: float

    @abstractmethod
    def at(self, t_s: float) -> Reference:
        """Reference at time ``t_s`` (held at its end value after ``duration_s``)."""

    def start_mm(self) -> tuple[float, float]:
        return self.at(0.0).pos_mm

    def table(self, period_s: float = 0.001) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Sampled on a grid: ``t`` (N,), ``pos``, ``vel``, ``acc`` (N, 2) in (x, y) order."""
        n = int(round(self.duration_s / period_s)) + 1
        t = np.arange(n) * period_s
        pos = np.empty((n, 2))
        vel = np.empty((n, 2))
        acc = np.empty((n, 2))
        for i, ti in enumerate(t):
            r = self.at(float(ti))
            pos[i] = r.pos_mm
            vel[i] = r.vel_mm_s
            acc[i] = r.acc_mm_s2
        return t, pos, vel, acc


class _Enveloped(Trajectory):
    """Periodic shape times a fade-in envelope: p = p0 + env(t) * s(t), with exact derivatives."""

    def __init__(self, duration_s: float, fade_in_s: float):
        self.duration_s = duration_s
        self.fade_in_s = fade_in_s

    @abstractmethod
    def _shape(self, t_s: float) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """The un-enveloped shape and its derivatives, (x, y) each."""

    def at(self, t_s: float) -> Reference:
        d = self.duration_s
        t = t_s if 0.0 <= t_s <= d else (0.0 if t_s < 0.0 else d)  # the loop's 1 kHz: no calls
        (sx, sy), (vx, vy), (ax, ay) = self._shape(t)
        if self.fade_in_s > 0.0 and t < self.fade_in_s:
            e, de, dde = smootherstep(t / self.fade_in_s)
            de /= self.fade_in_s
            dde /= self.fade_in_s * self.fade_in_s
        else:
            e, de, dde = 1.0, 0.0, 0.0
        if t_s >= self.duration_s:
            # Held at the end: the reference must not keep moving with nothing to follow it.
            return Reference((e * sx, e * sy), (0.0, 0.0), (0.0, 0.0))
        return Reference(
            (e * sx, e * sy),
            (de * sx + e * vx, de * sy + e * vy),
            (dde * sx + 2.0 * de * vx + e * ax, dde * sy + 2.0 * de * vy + e * ay),
        )


class Circle(_Enveloped):
    """Section 5.2: ``y_d = A sin(2 pi f t)``, ``x_d = A (1 - cos(2 pi f t))``."""

    def __init__(self, amplitude_mm: float, frequency_hz: float, duration_s: float, fade_in_s: float):
        super().__init__(duration_s, fade_in_s)
        self.amplitude_mm = amplitude_mm
        self.w = TWO_PI * frequency_hz

    def _shape(self, t_s):
        a, w = self.amplitude_mm, self.w
        s, c = math.sin(w * t_s), math.cos(w * t_s)
        return ((a * (1.0 - c), a * s), (a * w * s, a * w * c), (a * w * w * c, -a * w * w * s))


class Sine(_Enveloped):
    """One axis ``A sin(2 pi f t)``, the other held at 0 (section 5.1's Y-only motion)."""

    def __init__(self, axis: str, amplitude_mm: float, frequency_hz: float, duration_s: float, fade_in_s: float):
        super().__init__(duration_s, fade_in_s)
        self.index = 0 if axis == "x" else 1
        self.amplitude_mm = amplitude_mm
        self.w = TWO_PI * frequency_hz

    def _shape(self, t_s):
        a, w = self.amplitude_mm, self.w
        p = [0.0, 0.0]
        v = [0.0, 0.0]
        acc = [0.0, 0.0]
        p[self.index] = a * math.sin(w * t_s)
        v[self.index] = a * w * math.cos(w * t_s)
        acc[self.index] = -a * w * w * math.sin(w * t_s)
        return tuple(p), tuple(v), tuple(acc)


class Triangle(Trajectory):
    """Section 5.3: a triangular wave between 0 and ``peak_to_peak_mm`` on one axis.

    The other axis holds 0 (the paper reports X only). A sharp corner needs an infinite
    acceleration, so each corner is a parabolic blend of ``corner_blend_s``: constant
    acceleration ``2 v / b`` for ``b`` seconds centred on the corner, which keeps the position
    within ``v b / 4`` of the sharp wave. The wave starts in its bottom corner, at rest.
    """

    def __init__(self, axis: str, peak_to_peak_mm: float, frequency_hz: float, duration_s: float,
                 corner_blend_s: float):
        self.duration_s = duration_s
        self.index = 0 if axis == "x" else 1
        self.h = 0.5 / frequency_hz
        self.p = 2.0 * self.h
        self.v = peak_to_peak_mm / self.h
        self.b = corner_blend_s
        self.pp = peak_to_peak_mm
        if not 0.0 < corner_blend_s < self.h:
            raise ValueError(f"corner_blend_s must be in (0, half period {self.h:g} s), got {corner_blend_s!r}")

    def _scalar(self, t: float) -> tuple[float, float, float]:
        v, b, h = self.v, self.b, self.h
        tau = math.fmod(t, self.p)
        if tau > self.p - 0.5 * b:
            tau -= self.p
        if abs(tau) < 0.5 * b:
            return v * tau * tau / b + v * b / 4.0, 2.0 * v * tau / b, 2.0 * v / b
        if abs(tau - h) < 0.5 * b:
            d = tau - h
            return self.pp - v * d * d / b - v * b / 4.0, -2.0 * v * d / b, -2.0 * v / b
        if tau < h:
            return v * tau, v, 0.0
        return self.pp - v * (tau - h), -v, 0.0

    def at(self, t_s: float) -> Reference:
        t = min(max(t_s, 0.0), self.duration_s)
        q, qd, qdd = self._scalar(t)
        if t_s >= self.duration_s:
            qd, qdd = 0.0, 0.0
        p = [0.0, 0.0]
        v = [0.0, 0.0]
        a = [0.0, 0.0]
        p[self.index], v[self.index], a[self.index] = q, qd, qdd
        return Reference((p[0], p[1]), (v[0], v[1]), (a[0], a[1]))


def min_jerk(s: float) -> tuple[float, float, float]:
    """Minimum-jerk profile on [0, 1] and its derivatives: the same quintic as smootherstep."""
    return smootherstep(s)


class PointToPoint(Trajectory):
    """Section 5.5's "specified motion": the paper does not give its shape.

    A multi-segment point-to-point path through ``waypoints_mm`` (x, y): each segment is a
    straight line travelled with a minimum-jerk (quintic) profile in ``segment_s``, followed by a
    dwell of ``dwell_s``. Position, velocity and acceleration are continuous; the jerk is bounded.
    """

    def __init__(self, waypoints_mm: list[tuple[float, float]], segment_s: float, dwell_s: float,
                 duration_s: float | None = None):
        if len(waypoints_mm) < 2:
            raise ValueError("needs at least two waypoints")
        self.points = [tuple(map(float, p)) for p in waypoints_mm]
        self.segment_s = segment_s
        self.dwell_s = dwell_s
        self.leg_s = segment_s + dwell_s
        natural = (len(self.points) - 1) * self.leg_s
        self.duration_s = natural if duration_s is None else duration_s
        self.starts = [i * self.leg_s for i in range(len(self.points) - 1)]

    def at(self, t_s: float) -> Reference:
        t = min(max(t_s, 0.0), self.duration_s)
        i = min(int(t // self.leg_s), len(self.points) - 2)
        tau = t - i * self.leg_s
        p0, p1 = self.points[i], self.points[i + 1]
        s, ds, dds = min_jerk(tau / self.segment_s) if tau < self.segment_s else (1.0, 0.0, 0.0)
        ds /= self.segment_s
        dds /= self.segment_s * self.segment_s
        dx, dy = p1[0] - p0[0], p1[1] - p0[1]
        return Reference((p0[0] + s * dx, p0[1] + s * dy), (ds * dx, ds * dy), (dds * dx, dds * dy))


class Tabulated(Trajectory):
    """A trajectory read from a CSV file with columns ``t_s, x_mm, y_mm``.

    Optional columns ``x_mm_s, y_mm_s, x_mm_s2, y_mm_s2`` give the derivatives; without them
    they are computed by central differences on the given samples (``numpy.gradient``, second
    order, non-uniform spacing allowed). Between samples everything is interpolated linearly.
    """

    def __init__(self, path: str | Path):
        self.path = str(path)
        t, cols = _read_csv(Path(path))
        self.t = t
        self.pos = np.stack([cols["x_mm"], cols["y_mm"]], axis=1)
        if "x_mm_s" in cols and "y_mm_s" in cols:
            self.vel = np.stack([cols["x_mm_s"], cols["y_mm_s"]], axis=1)
        else:
            self.vel = np.gradient(self.pos, t, axis=0, edge_order=2) if len(t) > 2 else np.zeros_like(self.pos)
        if "x_mm_s2" in cols and "y_mm_s2" in cols:
            self.acc = np.stack([cols["x_mm_s2"], cols["y_mm_s2"]], axis=1)
        else:
            self.acc = np.gradient(self.vel, t, axis=0, edge_order=2) if len(t) > 2 else np.zeros_like(self.pos)
        self.duration_s = float(t[-1])
        # at() runs in the 1 kHz loop: arrays of C doubles give Python floats quickly (no numpy
        # scalars) at 8 bytes a value (a million rows of tuples would take ~400 MB)
        self._tl = array("d", t.tobytes())
        self._flat = array("d", np.hstack([self.pos, self.vel, self.acc]).tobytes())

    def at(self, t_s: float) -> Reference:
        tl, f = self._tl, self._flat
        if t_s <= tl[0]:
            x, y, vx, vy, ax, ay = f[0:6]
            return Reference((x, y), (vx, vy), (ax, ay))
        if t_s >= tl[-1]:
            return Reference((f[-6], f[-5]), (0.0, 0.0), (0.0, 0.0))
        i = bisect.bisect_right(tl, t_s) - 1
        w = (t_s - tl[i]) / (tl[i + 1] - tl[i])
        x, y, vx, vy, ax, ay, x1, y1, vx1, vy1, ax1, ay1 = f[6 * i:6 * i + 12]
        return Reference((x + w * (x1 - x), y + w * (y1 - y)), (vx + w * (vx1 - vx), vy + w * (vy1 - vy)),
                         (ax + w * (ax1 - ax), ay + w * (ay1 - ay)))

    def table(self, period_s: float = 0.001) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`Trajectory.table`, vectorised (a long CSV path has millions of points)."""
        n = round(self.duration_s / period_s) + 1
        t = np.arange(n) * period_s
        pos, vel, acc = (np.stack([np.interp(t, self.t, a[:, j]) for j in (0, 1)], axis=1)
                         for a in (self.pos, self.vel, self.acc))
        after = t >= self.duration_s  # at(): at rest after the last sample
        vel[after] = 0.0
        acc[after] = 0.0
        return t, pos, vel, acc


class CsvTrajectoryError(ValueError):
    pass


def _read_csv(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The columns of a CSV path, bounded in size, rows and time span while reading."""
    # here, not at the top: pumhil.config (its package imports the stage config, which imports
    # this module for MAX_DURATION_S) would otherwise import a half-initialised trajectories
    from pumhil.config.inputs import InputError, open_regular

    try:
        fh = open_regular(path)
    except InputError as exc:
        raise CsvTrajectoryError(f"{path}: {exc.message}") from None
    with fh:
        size = os.fstat(fh.fileno()).st_size
        if size > MAX_CSV_BYTES:
            raise CsvTrajectoryError(f"{path}: {size} bytes, larger than the limit of "
                                     f"{MAX_CSV_BYTES / 1e6:g} MB for a CSV path")
        where = [0]
        try:
            cols = _parse_csv(path, csv.reader(_data_lines(path, fh, where)), where)
        except csv.Error as exc:
            raise CsvTrajectoryError(f"{path}: line {where[0]}: {exc}") from None
    t = np.frombuffer(cols["t_s"])
    if len(t) < 2:
        raise CsvTrajectoryError(f"{path}: needs at least two samples")
    return t, {h: np.frombuffer(v) for h, v in cols.items()}


def _data_lines(path: Path, fh: typing.BinaryIO, where: list[int]) -> typing.Iterator[str]:
    """Non-blank, non-comment lines as text; ``where[0]`` is the file line of the last one."""
    from pumhil.config.inputs import InputError, decode  # see _read_csv

    for lineno, raw in enumerate(fh, start=1):
        where[0] = lineno
        try:
            line = decode(raw)  # line by line, so that an error names its line
        except InputError as exc:
            raise CsvTrajectoryError(f"{path}: line {lineno}: {exc.message}") from None
        if line.strip() and not line.startswith("#"):
            yield line


def _parse_csv(path: Path, rows: typing.Iterator[list[str]], where: list[int]) -> dict[str, array]:
    header = [h.strip() for h in next(rows, [])]
    if not header:
        raise CsvTrajectoryError(f"{path}: empty file")
    for need in ("t_s", "x_mm", "y_mm"):
        if need not in header:
            raise CsvTrajectoryError(f"{path}: header: missing column '{need}' (have {', '.join(header)})")
    cols = {h: array("d") for h in header}
    t_col = cols["t_s"]
    for row in rows:
        at = f"{path}: line {where[0]}"
        if len(t_col) >= MAX_CSV_ROWS:
            raise CsvTrajectoryError(f"{at}: more than {MAX_CSV_ROWS} samples (the limit of a CSV path)")
        if len(row) != len(header):
            raise CsvTrajectoryError(f"{at}: expected {len(header)} values, got {len(row)}")
        values = [_number(at, h, cell) for h, cell in zip(header, row)]
        _check_time(at, values[header.index("t_s")], t_col[-1] if t_col else None)
        for h, v in zip(header, values):
            cols[h].append(v)
    return cols


def _number(at: str, column: str, cell: str) -> float:
    try:
        v = float(cell)
    except ValueError:
        raise CsvTrajectoryError(f"{at}: {column}: not a number: {cell!r}") from None
    if not math.isfinite(v):
        raise CsvTrajectoryError(f"{at}: {column}: not finite: {cell!r}")
    return v


def _check_time(at: str, t: float, previous: float | None) -> None:
    if previous is None and t != 0.0:
        raise CsvTrajectoryError(f"{at}: t_s must start at 0, got {t!r}")
    if previous is not None and not t > previous:
        raise CsvTrajectoryError(f"{at}: t_s must increase, got {t!r} after {previous!r}")
    if t > MAX_DURATION_S:
        raise CsvTrajectoryError(f"{at}: t_s {t:g} s is beyond the limit of {MAX_DURATION_S:g} s "
                                 f"(the longest run)")


@dataclass(frozen=True)
class LimitViolation:
    axis: str
    t_s: float
    quantity: str
    value: float
    limit: float

    def describe(self) -> str:
        unit = {"position": "mm", "velocity": "mm/s", "acceleration": "mm/s^2"}[self.quantity]
        return (f"axis {self.axis} at t = {self.t_s:.3f} s: {self.quantity} {self.value:.4g} {unit} "
                f"exceeds the limit ±{self.limit:g} {unit}")


def check_limits(traj: Trajectory, stroke_mm: float, velocity_mm_s: float, acceleration_mm_s2: float,
                 period_s: float = 0.001) -> LimitViolation | None:
    """The first place where ``traj`` leaves the soft stroke or exceeds a limit, or None."""
    t, pos, vel, acc = traj.table(period_s)
    for quantity, arr, lim in (("position", pos, stroke_mm), ("velocity", vel, velocity_mm_s),
                               ("acceleration", acc, acceleration_mm_s2)):
        over = np.abs(arr) > lim * (1.0 + 1e-12)
        if over.any():
            i, j = np.argwhere(over)[0]
            return LimitViolation("xy"[j], float(t[i]), quantity, float(arr[i, j]), lim)
    return None
