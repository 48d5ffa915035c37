"""A single-producer / single-consumer ring of fixed-width float64 rows in shared memory.

The loop process writes, a process of its own reads; the writer never blocks and never waits:
if the ring is full the row is dropped and a drop counter (in shared memory, so the reader
sees it) is incremented. Used for the per-cycle records (loop -> CSV writer) and for the
~15 Hz snapshots (loop -> progress lines / dashboard).

Layout of the ``multiprocessing.shared_memory`` block::

    offset 0   int64 write index  (rows ever written; only the writer stores it)
    offset 8   int64 read index   (rows ever consumed; only the reader stores it)
    offset 16  int64 dropped      (rows the writer could not store; only the writer)
    offset 24  int64 width        (float64 per row)
    offset 32  int64 capacity     (rows)
    offset 40  int64 closed       (the writer is done)
    offset 64  capacity x width float64

Names and clean-up: a block is ``pumhil-<pid>-<purpose>-<random>`` (in /dev/shm), with the
pid of the process that created it, its owner. The owner unlinks it on :meth:`ShmRing.close`
and, failing that, when it exits; a block whose owner was killed (SIGKILL, a crash: no exit
handler runs) is removed by the next :meth:`ShmRing.create`, which unlinks every
``pumhil-<pid>-*`` whose pid is no longer running.

Ordering: the writer stores the row, then the write index; the reader loads the write index,
then the rows. On x86-64 (TSO) stores are not reordered with older stores and loads not with
older loads, and an aligned 8-byte store is a single instruction, so the reader never sees a
write index ahead of its row. (On a weakly ordered CPU this would need a fence.)
"""

from __future__ import annotations

import atexit
import mmap
import os
import re
import secrets
import struct
from collections.abc import Sequence
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import numpy.typing as npt

__all__ = ["ShmRing"]

_HEADER = 64
_I64 = struct.Struct("<q")
_W, _R, _DROP, _WIDTH, _CAP, _CLOSED = 0, 8, 16, 24, 32, 40
#: Where POSIX shared memory lives on Linux (one file per block).
SHM_DIR = Path("/dev/shm")
_PREFIX = "pumhil"
_NAME = re.compile(rf"{_PREFIX}-(\d+)-[a-z0-9]+-[0-9a-f]+")
#: Blocks this process created and has not unlinked yet (unlinked at exit).
_owned: set[str] = set()


class ShmRing:
    """Create with :meth:`create` (the owner, who also unlinks), attach with :meth:`attach`."""

    def __init__(self, shm: shared_memory.SharedMemory | _Attached, owner: bool):
        self.shm = shm
        self.owner = owner
        buf = _buffer(shm)
        self._buf: memoryview = buf
        self.width: int = _I64.unpack_from(buf, _WIDTH)[0]
        self.capacity: int = _I64.unpack_from(buf, _CAP)[0]
        self._row = struct.Struct(f"<{self.width}d")
        self._row_bytes = 8 * self.width
        self.rows: npt.NDArray[np.float64] = np.ndarray(
            (self.capacity, self.width), dtype=np.float64, buffer=buf, offset=_HEADER)
        # writer-side caches (only the writer uses them)
        self._w: int = _I64.unpack_from(buf, _W)[0]
        self._dropped: int = _I64.unpack_from(buf, _DROP)[0]
        self._r_seen: int = _I64.unpack_from(buf, _R)[0]

    # ------------------------------------------------------------------ set-up
    @classmethod
    def create(cls, width: int, capacity: int, purpose: str = "ring") -> ShmRing:
        """A new ring owned by this process; first removes dead runs' blocks."""
        if width < 1 or capacity < 2:
            raise ValueError(f"width >= 1 and capacity >= 2 needed, got {width}, {capacity}")
        if not re.fullmatch(r"[a-z0-9]+", purpose):
            raise ValueError(f"purpose must be lower-case letters and digits, got {purpose!r}")
        remove_dead_blocks()
        name = f"{_PREFIX}-{os.getpid()}-{purpose}-{secrets.token_hex(4)}"
        shm = shared_memory.SharedMemory(create=True, size=_HEADER + 8 * width * capacity,
                                         name=name)
        _untrack(shm)  # the owner unlinks in close(); see _untrack
        _owned.add(shm.name)
        buf = _buffer(shm)
        buf[:_HEADER] = bytes(_HEADER)
        _I64.pack_into(buf, _WIDTH, width)
        _I64.pack_into(buf, _CAP, capacity)
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> ShmRing:
        return cls(_Attached(name), owner=False)

    @property
    def name(self) -> str:
        return self.shm.name

    def close(self) -> None:
        # release the numpy view and the memoryview before the block (using the ring after
        # close() is an AttributeError)
        vars(self).pop("rows", None)
        vars(self).pop("_buf", None)
        try:
            self.shm.close()
        except BufferError:
            pass
        if self.owner:
            _unlink("/" + self.shm.name)  # the POSIX name, as shm_unlink wants it
            _owned.discard(self.shm.name)

    # ------------------------------------------------------------------ writer
    def push(self, values: Sequence[float]) -> bool:
        """Store one row (a sequence of ``width`` floats); False (and counted) if full."""
        w = self._w
        if w - self._r_seen >= self.capacity:
            self._r_seen = _I64.unpack_from(self._buf, _R)[0]
            if w - self._r_seen >= self.capacity:
                self._dropped += 1
                _I64.pack_into(self._buf, _DROP, self._dropped)
                return False
        self._row.pack_into(self._buf, _HEADER + (w % self.capacity) * self._row_bytes,
                            *values)
        self._w = w + 1
        _I64.pack_into(self._buf, _W, w + 1)
        return True

    def mark_closed(self) -> None:
        _I64.pack_into(self._buf, _CLOSED, 1)

    @property
    def written(self) -> int:
        w: int = _I64.unpack_from(self._buf, _W)[0]
        return w

    @property
    def dropped(self) -> int:
        d: int = _I64.unpack_from(self._buf, _DROP)[0]
        return d

    @property
    def closed(self) -> bool:
        return bool(_I64.unpack_from(self._buf, _CLOSED)[0])

    # ------------------------------------------------------------------ reader
    def pending(self) -> int:
        w: int = _I64.unpack_from(self._buf, _W)[0]
        r: int = _I64.unpack_from(self._buf, _R)[0]
        return w - r

    def pop_all(self, limit: int | None = None) -> npt.NDArray[np.float64]:
        """Every row written and not yet read (a copy, oldest first), then frees them."""
        w: int = _I64.unpack_from(self._buf, _W)[0]
        r: int = _I64.unpack_from(self._buf, _R)[0]
        n = w - r
        if limit is not None and n > limit:
            n = limit
        if n <= 0:
            return np.empty((0, self.width))
        cap = self.capacity
        i0 = r % cap
        if i0 + n <= cap:
            out = self.rows[i0:i0 + n].copy()
        else:
            k = cap - i0
            out = np.concatenate((self.rows[i0:], self.rows[:n - k]))
        _I64.pack_into(self._buf, _R, r + n)
        return out

    def latest(self) -> npt.NDArray[np.float64] | None:
        """The newest row (a copy) and drop everything older: for snapshot readers."""
        w: int = _I64.unpack_from(self._buf, _W)[0]
        r: int = _I64.unpack_from(self._buf, _R)[0]
        if w <= r:
            return None
        row: npt.NDArray[np.float64] = self.rows[(w - 1) % self.capacity].copy()
        _I64.pack_into(self._buf, _R, w)
        return row


class _Attached:
    """A block opened as its file in /dev/shm. ``SharedMemory(name=...)`` would register it
    with multiprocessing's resource tracker (Python < 3.13), whose record is a set: two
    processes attaching at once (the loop and the CSV writer) unregister it twice, and the
    tracker prints a KeyError traceback."""

    def __init__(self, name: str):
        fd = os.open(SHM_DIR / name, os.O_RDWR)
        try:
            self._mmap = mmap.mmap(fd, os.fstat(fd).st_size)
        finally:
            os.close(fd)
        self.name = name
        self.buf: memoryview | None = memoryview(self._mmap)

    def close(self) -> None:
        if self.buf is not None:
            self.buf.release()
            self.buf = None
        self._mmap.close()


def _buffer(shm: shared_memory.SharedMemory | _Attached) -> memoryview:
    buf = shm.buf
    if buf is None:  # only after shm.close()
        raise ValueError(f"shared memory block {shm.name} is closed")
    return buf


def _untrack(shm: shared_memory.SharedMemory) -> None:
    """Take a created block out of multiprocessing's resource tracker, which would unlink it
    when this process ends (Python < 3.13 registers every SharedMemory): the owner unlinks
    explicitly (:func:`_unlink`); attaching processes never register (:class:`_Attached`)."""
    try:
        from multiprocessing import resource_tracker

        # registered under _name (with the leading "/"), which the stubs do not have
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    except Exception:  # noqa: BLE001 - best effort, only a warning at exit otherwise
        pass


def _unlink(name: str) -> None:
    """shm_unlink (not SharedMemory.unlink: that would ask the resource tracker too)."""
    import _posixshmem

    try:
        _posixshmem.shm_unlink(name)
    except FileNotFoundError:
        pass


def remove_dead_blocks() -> list[str]:
    """Unlink every ``pumhil-<pid>-*`` block whose creator is no longer running (killed
    before it could clean up); returns their names. Other users' blocks are left alone."""
    try:
        names = [p.name for p in SHM_DIR.iterdir()]
    except OSError:  # no /dev/shm (not Linux)
        return []
    removed = []
    for name in names:
        m = _NAME.fullmatch(name)
        if m is None or _running(int(m.group(1))):
            continue
        try:
            _unlink("/" + name)
        except PermissionError:
            continue
        removed.append(name)
    return removed


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


@atexit.register
def _unlink_owned() -> None:
    """At exit, the blocks this process created and did not close. (A forked child inherits
    the set but not the ownership: the pid in the name tells.)"""
    mine = f"{_PREFIX}-{os.getpid()}-"
    for name in list(_owned):
        if name.startswith(mine):
            _unlink("/" + name)
    _owned.clear()
