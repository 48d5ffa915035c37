"""The simulator's wall-clock figures that its tests no longer assert (tests/firmware_sim
runs on a virtual clock, in lockstep or with bounds from its own measurements, so that no
load can fail it): what the same code does on this machine's real clock.

    python benchmarks/bench_sim_timing.py [--timers 2000] [--beats 30] [--cycles 100]

Each row: the figure, the target the tests used to assert, and the verdict.

* reactor timers: lateness of 0.3 ms timers (``Reactor.call_at``), the sub-ms timed wait
  on epoll; target median < 0.4 ms.
* host-time measurement (in-process real-time stage): a host that busy-waits 300 us after
  the TPDOs' flush before both RPDOs. The host time the stage measured (target 300 us up to
  5 ms), x's latency less the model's 270 + host + 95 us (target within 2 us + the flush's
  own delay after the sample) and y's latency less x's (target 95 +- 1 us: both RPDOs in
  arbitration, not y waiting for its own late arrival).
* listener backlog (in-process socketcand): 300 000 frames to a listener that reads
  nothing, a pass per 1000 frames; target slowest pass < 0.5 s (no pass re-copies the
  backlog), all < 30 s.
* heartbeat period (a real-time ``python -m firmware_sim``): node 1's heartbeats as a
  socketcand client receives them, bus timestamps; target every period 80..120 ms.
* wall-clock watchdog (the same process, 50 periods): the EMCY after the last RPDO, no
  SYNC; target 30..500 ms (it trips at 50 ms).
* YAML alias bomb (10**9 values expanded): the time to refuse it; target < 2 s.
"""

from __future__ import annotations

import argparse
import os
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from firmware_sim.config import from_dict  # noqa: E402
from firmware_sim.hub import Hub  # noqa: E402
from firmware_sim.reactor import Reactor  # noqa: E402

ROWS: list[tuple[str, str, str, bool]] = []


def row(name: str, figure: str, target: str, ok: bool) -> None:
    ROWS.append((name, figure, target, ok))
    print(f"{name:<34} {figure:<44} {target:<26} {'pass' if ok else 'FAIL'}", flush=True)


def pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * len(xs)))]


def bench_timers(n: int) -> None:
    reactor = Reactor()
    late: list[float] = []
    for _ in range(n):
        t = time.perf_counter() + 0.0003

        def fire(t: float = t) -> None:
            late.append(time.perf_counter() - t)

        reactor.call_at(t, fire)
        reactor.run(until=t + 0.002)
    reactor.close()
    med = statistics.median(late) * 1e6
    row("reactor timers: lateness", f"median {med:.0f} us, p99 {pct(late, 0.99) * 1e6:.0f} us, "
        f"max {max(late) * 1e6:.0f} us", "median < 400 us", med < 400)


def bench_host_time(n: int) -> None:
    """The old test_stage_real_time_measures_host_time_and_late_rpdo_acts_late, n times."""
    from firmware_sim.drive import encode_rpdo
    from firmware_sim.stage import SimulatedStage

    cfg = from_dict({"clock": {"mode": "realtime"}, "bus": {"interface": "hub"}}, "bench")
    host, dx, dy = [], [], []
    for _ in range(n):
        r = Reactor()
        hub = Hub(r)
        st = SimulatedStage(cfg, r, hub)
        got: list = []
        tester = hub.attach("tester", got.append)
        st.start()
        tester.send(0x000, bytes([0x01, 0]))
        for cw in (0x06, 0x07, 0x0F):
            tester.send(0x201, encode_rpdo(cw, 0))
            tester.send(0x202, encode_rpdo(cw, 0))
        tester.send(0x080, b"\x01")
        st.hub.flush()                              # the TPDOs are handed out now
        t_put = max(f.t_out for f in got if f.can_id in (0x181, 0x182))
        while time.perf_counter() < t_put + 0.0003:  # a host that takes 300 us
            pass
        tester.send(0x201, encode_rpdo(0x0F, 1000))
        tester.send(0x202, encode_rpdo(0x0F, 1000))
        h = st.host_stats.last
        st.advance_to(st.now_us() + 2000)           # let both commands act
        lat_x, lat_y = st.lat_stats[0].last, st.lat_stats[1].last
        assert st._cycle is not None
        flush_us = st.wall_us(t_put) - st._cycle.t_sample_us
        host.append(h)
        dx.append(abs(lat_x - (270 + h + 95)) - flush_us)
        dy.append(lat_y - lat_x)
        st.stop()
        hub.close()
        r.close()
    row("host time measured (300 us host)", f"median {statistics.median(host):.0f} us, "
        f"max {max(host):.0f} us", "300 .. 5000 us", min(host) >= 290 and max(host) < 5000)
    bad_x = sum(d > 2 for d in dx)
    row("x latency - (270 + host + 95 us)", f"{bad_x} of {n} beyond 2 us + the flush's delay",
        "none", bad_x == 0)
    bad_y = sum(abs(d - 95) > 1 for d in dy)
    row("y latency - x latency", f"median {statistics.median(dy):.0f} us, {bad_y} of {n} "
        f"not 95 +- 1 us", "all 95 +- 1 us", bad_y == 0)


def bench_listener_backlog() -> None:
    from firmware_sim.socketcand import SocketcandServer

    reactor = Reactor()
    hub = Hub(reactor)
    server = SocketcandServer(hub, port=0, rawmode_grace_s=0.0)
    node = hub.attach("node", lambda f: None)
    import socket
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", server.port))
    for cmd in (None, b"< open vcan0 >", b"< rawmode >"):
        if cmd:
            s.sendall(cmd)
        reactor.run(until=time.perf_counter() + 0.02)
        s.recv(256)
    n = 300_000
    t0 = time.perf_counter()
    slowest = 0.0
    for i in range(0, n, 1000):
        for k in range(i, i + 1000):
            node.send(0x181, k.to_bytes(4, "little"))
        t = time.perf_counter()
        reactor.run(until=t + 0.0002)
        slowest = max(slowest, time.perf_counter() - t)
    total = time.perf_counter() - t0
    s.close()
    hub.close()
    reactor.close()
    row("listener backlog: 300k frames", f"slowest pass {slowest * 1e3:.1f} ms, all {total:.1f} s",
        "pass < 500 ms, all < 30 s", slowest < 0.5 and total < 30)


def start_sim(config: str) -> tuple[subprocess.Popen, int]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cfg = tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False)
    cfg.write(config)
    cfg.close()
    try:
        proc = subprocess.Popen([sys.executable, "-m", "firmware_sim", "--interface", "hub",
                                 "--port", "0", "--config", cfg.name], cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        assert proc.stdout is not None
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if line.startswith("python-can:"):
                return proc, int(line.split("port=")[1].split()[0])
            if not line:
                break
        proc.kill()
        raise SystemExit("simulator did not start")
    finally:
        os.unlink(cfg.name)


def bench_process(beats: int) -> None:
    proc, port = start_sim("drives:\n  watchdog_periods: 50\n")
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0",
                  tcp_tune=True)
    try:
        def send(cid: int, data: bytes) -> None:
            bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))

        def recv_until(pred, timeout: float = 10.0) -> can.Message:
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                m = bus.recv(0.5)
                if m is not None and pred(m):
                    return m
            raise SystemExit("frame not received")

        send(0x000, bytes((0x81, 0)))           # reset node: boot-up, then heartbeats
        recv_until(lambda m: m.arbitration_id == 0x701 and m.data == b"\x00")
        ts = [recv_until(lambda m: m.arbitration_id == 0x701).timestamp for _ in range(beats)]
        periods = [(b - a) * 1e3 for a, b in zip(ts, ts[1:])]
        row("heartbeat period (100 ms)", f"min {min(periods):.1f}, mean "
            f"{statistics.mean(periods):.1f}, max {max(periods):.1f} ms", "each 80 .. 120 ms",
            all(80 <= p <= 120 for p in periods))
        send(0x000, bytes((0x01, 0)))
        for cw in (0x0006, 0x0007, 0x000F):
            send(0x201, struct.pack("<Hh", cw, 0))
            send(0x202, struct.pack("<Hh", cw, 0))
        t0 = time.monotonic()                   # the last RPDOs; then nothing
        recv_until(lambda m: m.arbitration_id == 0x081)
        dt = (time.monotonic() - t0) * 1e3
        row("wall-clock watchdog (50 ms)", f"EMCY {dt:.1f} ms after the RPDOs", "30 .. 500 ms",
            30 < dt < 500)
    finally:
        bus.shutdown()
        proc.terminate()
        proc.wait(10)


def bench_yaml_bomb() -> None:
    from firmware_sim.inputs import InputError, load_yaml

    parts = ["l0: &l0 [" + ", ".join(["lol"] * 10) + "]"]
    parts += [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 10) + "]" for i in range(1, 9)]
    text = "a: {" + ", ".join(parts) + "}\n"
    t = time.perf_counter()
    try:
        load_yaml(text)
        refused = False
    except InputError:
        refused = True
    dt = time.perf_counter() - t
    row("YAML alias bomb refused", f"{dt * 1e3:.1f} ms" + ("" if refused else " (NOT refused)"),
        "< 2 s", refused and dt < 2.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--timers", type=int, default=2000)
    ap.add_argument("--beats", type=int, default=30)
    ap.add_argument("--cycles", type=int, default=100)
    args = ap.parse_args()
    print(f"{'figure':<34} {'measured':<44} {'target':<26} verdict")
    bench_timers(args.timers)
    bench_host_time(args.cycles)
    bench_listener_backlog()
    bench_process(args.beats)
    bench_yaml_bomb()
    return 0 if all(ok for *_, ok in ROWS) else 1


if __name__ == "__main__":
    sys.exit(main())
