"""The dashboard's two inputs, read without ever waiting: the tail of the run folder's
``records.csv`` (the parent flushes it every 100 ms) and the loop's snapshot ring."""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

import numpy as np

from pumhil.ops.dashboard.state import TELEMETRY_ROWS, DashState
from pumhil.rt.snapshot import SnapshotReader

__all__ = ["RecordsTail", "SnapshotFeed", "poll_inputs", "take_records"]


class RecordsTail:
    """New complete lines of a growing ``records.csv``, the wanted columns as float rows."""

    WANT = ("phase", "t_s", "ref_x_mm", "ref_y_mm", "pos_x_mm", "pos_y_mm", "lateness_us",
            "host_us", "overrun", "missing")

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._f: BinaryIO | None = None
        self._buf = b""
        self.columns: tuple[str, ...] = ()
        self.index: dict[str, int] = {}
        self.usecols: list[int] = []
        self.names: list[str] = []

    def _open(self) -> BinaryIO | None:
        """The file once its header line is complete (the parent may not have written it yet)."""
        if self._f is not None:
            return self._f
        try:
            f = open(self.path, "rb")
        except OSError:
            return None
        header = f.readline()
        if not header.endswith(b"\n"):
            f.close()
            return None
        self._f = f
        self.columns = tuple(header.decode("ascii").strip().split(","))
        names = [c for c in self.WANT if c in self.columns]
        tel = [c for c in self.columns if c.startswith("tel_")]
        theta = [c for c in tel if c.startswith("tel_theta_")]
        # the adaptive estimates if there are any, else the controller's telemetry (the first
        # TELEMETRY_ROWS + 1: a panel shows no more)
        names += theta or tel[:TELEMETRY_ROWS + 1]
        self.names = names
        self.usecols = [self.columns.index(c) for c in names]
        self.index = {c: i for i, c in enumerate(names)}
        return f

    def read(self, max_bytes: int = 4 << 20) -> np.ndarray:
        """The complete lines written since the last read (a partial last line waits)."""
        f = self._open()
        if f is None:
            return np.empty((0, 0))
        chunk = f.read(max_bytes)
        if not chunk:
            return np.empty((0, len(self.names)))
        data = self._buf + chunk
        cut = data.rfind(b"\n")
        if cut < 0:
            self._buf = data
            return np.empty((0, len(self.names)))
        self._buf = data[cut + 1:]
        return self._parse(data[:cut].split(b"\n"))

    def _parse(self, lines: list[bytes]) -> np.ndarray:
        rows = []
        use = self.usecols
        width = len(self.columns)
        for line in lines:
            parts = line.split(b",")
            if len(parts) != width:
                continue
            try:
                rows.append([float(parts[i]) for i in use])
            except ValueError:
                continue
        return np.array(rows, dtype=float).reshape(-1, len(use))

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


class SnapshotFeed:
    """The loop's latest snapshot; the ring is opened once the loop has created it."""

    def __init__(self, ring_name: str):
        self.ring_name = ring_name
        self.reader: SnapshotReader | None = None

    def poll(self, state: DashState, now: float) -> None:
        """The latest snapshot (if any is new) into ``state``."""
        if self.reader is None:
            try:
                self.reader = SnapshotReader(self.ring_name)
            except (FileNotFoundError, ValueError, OSError):
                return
        try:
            snap = self.reader.latest()
            state.snapshots_dropped = self.reader.dropped
        except (TypeError, ValueError, OSError):
            return
        if snap is not None:
            state.on_snapshot(snap, now)

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()


def poll_inputs(state: DashState, snapshots: SnapshotFeed, tail: RecordsTail, now: float) -> None:
    """One look at both inputs: the latest snapshot, then the records written since the last."""
    snapshots.poll(state, now)
    state.tick(now)
    take_records(state, tail)


def take_records(state: DashState, tail: RecordsTail) -> None:
    """The records written since the last look into ``state``."""
    rows = tail.read()
    if rows.size:
        state.on_records(rows, tail.index)
