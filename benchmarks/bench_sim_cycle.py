"""The simulator's own cost per lockstep cycle, in one process: no host, no scheduler.

    python benchmarks/bench_sim_cycle.py [--cycles 20000] [--no-monitor] [--transport unixcan]

A lockstep run's cycle is serial: the host waits for the TPDOs, the simulator waits for
the RPDOs and the next SYNC. So the lockstep speed is bounded by (host time + simulator
time + two process wake-ups) per cycle, and the simulator's part is the largest. This
measures that part alone: a real ``Hub`` and its ``SocketcandServer`` on a loopback port
with a plain TCP client (and, with ``--monitor``, a second client that only listens, as
``pumhil run``'s trace connection does), the real ``SimulatedStage`` in lockstep. Each
cycle writes a host's two RPDOs and the next SYNC in socketcand's wire format, lets the
hub handle them exactly as its reactor would (read, parse, deliver, step the plant,
flush) and reads the TPDOs back. ``--transport unixcan``: the host on the hub's unixcan
server instead (16-byte records on a Unix socket, as ``pumhil run --sim`` does by default);
the monitor stays on socketcand.

Prints the per-cycle time split into the RPDO part, the SYNC part up to the TPDOs' flush
(together: the simulator's share of the cycle's critical path) and the work done after
the flush, while a host would be computing (lockstep look-ahead); p50 and p90 in us. And
the bound the critical path puts on the lockstep speed (1 ms / its median).
"""

from __future__ import annotations

import argparse
import socket
import struct
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from firmware_sim.bustime import BusTiming  # noqa: E402
from firmware_sim.config import load_sim_config, with_overrides  # noqa: E402
from firmware_sim.hub import Hub  # noqa: E402
from firmware_sim.reactor import Reactor  # noqa: E402
from firmware_sim.socketcand import SocketcandServer  # noqa: E402
from firmware_sim.stage import SimulatedStage  # noqa: E402
from firmware_sim.unixcan import HELLO, RECORD, UnixCanServer, socket_address  # noqa: E402

NODE_X, NODE_Y = 1, 2


def _send_line(can_id: int, data: bytes) -> bytes:
    return (f"< send {can_id:03X} {len(data):X} " + " ".join(f"{b:02X}" for b in data)
            + " >").encode("ascii")


def _record(can_id: int, data: bytes) -> bytes:
    return RECORD.pack(can_id, len(data), data)


class Harness:
    def __init__(self, monitor: bool, transport: str = "socketcand"):
        cfg = load_sim_config(None)
        cfg = with_overrides(cfg, {"clock.mode": "lockstep", "bus.port": 0,
                                   "drives.node_ids.x": NODE_X,
                                   "drives.node_ids.y": NODE_Y}, source="bench")
        self.reactor = Reactor()
        timing = BusTiming(cfg.bus.bitrate, cfg.bus.fd, cfg.bus.data_bitrate)
        self.hub = Hub(self.reactor, channel=cfg.bus.channel, timing=timing)
        self.server = SocketcandServer(self.hub, host="127.0.0.1", port=0,
                                       rawmode_grace_s=0.0)
        self.stage = SimulatedStage(cfg, self.reactor, self.hub)
        self.stage.start()
        self.encode = _send_line if transport == "socketcand" else _record
        if transport == "socketcand":
            self.host = self._client(cfg.bus.channel)
        else:
            self.unixcan = UnixCanServer(self.hub, f"@bench-sim-cycle-{time.time_ns()}")
            self.host = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            self.host.connect(socket_address(self.unixcan.path))
            self._pump(0.05)
            assert self.host.recv(16)[8:] == HELLO
            self.host.setblocking(False)
        self.monitor = self._client(cfg.bus.channel) if monitor else None
        self.counter = 0

    def _client(self, channel: str) -> socket.socket:
        s = socket.create_connection(("127.0.0.1", self.server.port))
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._pump(0.05)
        s.recv(4096)                        # < hi >
        for cmd in (f"< open {channel} >", "< rawmode >"):
            s.sendall(cmd.encode())
            self._pump(0.05)
            s.recv(4096)
        s.setblocking(False)
        return s

    def _pump(self, seconds: float) -> None:
        self.reactor.run(until=time.perf_counter() + seconds)

    def _handle(self) -> tuple[float, float]:
        """One pass of the reactor over what is readable now, then its after-pass hooks.
        Returns (time until the hub's flush is done, time of the later hooks): the
        stage's lockstep look-ahead runs after the flush, while the host computes."""
        t0 = time.perf_counter()
        for key, mask in self.reactor.sel.select(0.0):
            self.reactor._call(key.data, mask)
        t1 = t0
        for fn in self.reactor._after:
            self.reactor._call(fn)
            if fn == self.hub.flush:
                t1 = time.perf_counter()
        return t1 - t0, time.perf_counter() - t1

    def drain(self) -> bytes:
        out = b""
        for s in (self.host, self.monitor):
            if s is None:
                continue
            while True:
                try:
                    d = s.recv(65536)
                except BlockingIOError:
                    break
                if s is self.host:
                    out += d
        return out

    def sync_line(self) -> bytes:
        self.counter = self.counter % 240 + 1
        return self.encode(0x080, bytes((self.counter,)))

    def _rpdo(self, node: int, cw: int, mv: int) -> bytes:
        return self.encode(0x200 + node, struct.pack("<Hh", cw, mv))

    def cycle(self, cw: int, mv: int) -> tuple[float, float, float]:
        """RPDOs, then SYNC, each handled as the reactor would; returns the RPDO part,
        the SYNC part up to the TPDOs' flush, and the work after the flush (both
        passes)."""
        self.host.sendall(self._rpdo(NODE_X, cw, mv) + self._rpdo(NODE_Y, cw, -mv))
        a, a_after = self._handle()
        self.host.sendall(self.sync_line())
        b, b_after = self._handle()
        self.drain()
        return a + a_after, b, b_after

    def start_drives(self) -> None:
        self.host.setblocking(True)
        self.host.sendall(self.encode(0x000, bytes((0x01, 0))))  # NMT start all
        self.host.setblocking(False)
        self._pump(0.02)
        for cw in (0x06, 0x07, 0x0F):
            for _ in range(3):
                self.cycle(cw, 0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=20000)
    ap.add_argument("--no-monitor", dest="monitor", action="store_false",
                    help="without the listening second client (pumhil run has one: "
                         "trace.log)")
    ap.add_argument("--transport", choices=("socketcand", "unixcan"), default="socketcand",
                    help="the host's way onto the hub (the monitor is on socketcand)")
    args = ap.parse_args()
    h = Harness(args.monitor, args.transport)
    h.start_drives()
    for _ in range(500):                      # warm-up
        h.cycle(0x0F, 100)
    rp = np.empty(args.cycles)
    sy = np.empty(args.cycles)
    la = np.empty(args.cycles)
    for k in range(args.cycles):
        mv = int(3000 * np.sin(2 * np.pi * k / 100.0))
        rp[k], sy[k], la[k] = h.cycle(0x0F, mv)
    enabled = [n.state.name for n in h.stage.nodes]
    tot = (rp + sy) * 1e6
    print(f"simulator per lockstep cycle, {args.cycles} cycles, host on {args.transport}, "
          f"monitor client {'on' if args.monitor else 'off'}, drives {enabled}")
    for name, a in (("RPDOs (2 frames)", rp * 1e6), ("SYNC -> TPDOs out", sy * 1e6),
                    ("critical path", tot), ("after the TPDOs", la * 1e6)):
        print(f"  {name:18s} p50 {np.median(a):7.1f} us   "
              f"p90 {np.percentile(a, 90):7.1f} us")
    print(f"  bound on lockstep speed from the simulator's critical path alone: "
          f"{1000.0 / np.median(tot):.2f}x real time (median)")
    print(f"  plant moved: x {h.stage.max_abs_mm[0] * 1e3:.1f} um, "
          f"y {h.stage.max_abs_mm[1] * 1e3:.1f} um (max |position|)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
