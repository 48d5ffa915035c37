"""The loop's two ways onto the simulator's bus, in the same run: python-can's socketcand client
(TCP, text) and pumhil's unixcan interface (a Unix socket, 16-byte binary records).

    python benchmarks/bench_transport.py [--syncs 3000] [--blocks 3] [--runs 3] [--set KEY=VALUE ...]
                                         [--experiment circle-10hz] [--controller asmc]

1. Round trip on one real-time simulator serving both (``--unixcan``): SYNC sent -> both
   drives' TPDOs received, then both RPDOs, at ~1 kHz, measured with ``perf_counter`` as in
   bench_bus_roundtrip.py; the two clients take turns in ``--blocks`` blocks of ``--syncs``
   SYNCs each (only one connected at a time), so the VM's drift hits both alike.
2. ``pumhil run EXPERIMENT --sim --lockstep`` with ``loop.sim_transport`` socketcand and
   unixcan, alternated, ``--runs`` times each: metrics.json's host time p50/p99 (last TPDO
   received to both RPDOs sent) and ``timing.lockstep_speed_x``, and the cycle's stages from
   records.csv (medians; the loop's own time stamps).
3. The same experiment offline (``pumhil.offline.compare.simulate``, as bench_compare.py):
   its speed, median of 5.

Prints every figure and the issue-13 targets: lockstep host time p50 <= 30 us and p99 <= 60 us
on unixcan, at most 0.35 x socketcand's p50; lockstep speed at least 2.5 x socketcand's and at
least 0.4 x the offline compare's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pumhil.rt.drives import quiet_python_can  # noqa: E402

ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
TRANSPORTS = ("socketcand", "unixcan")


# ---------------------------------------------------------------------------- 0. one send

_SINK = r"""
import socket, struct, sys, threading
tcp = socket.socket(); tcp.bind(("127.0.0.1", 0)); tcp.listen(1)
uds = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM); uds.bind(b"\0" + sys.argv[1].encode())
uds.listen(1)
print(tcp.getsockname()[1], flush=True)
def tcp_peer():
    c, _ = tcp.accept()
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    c.sendall(b"< hi >")
    for _ in range(2):
        c.recv(4096); c.sendall(b"< ok >")
    while c.recv(65536): pass
def uds_peer():
    c, _ = uds.accept()
    c.sendall(struct.pack("<IB3x8s", 0x20000000, 8, b"unixcan\x01"))
    while c.recv(65536): pass
ts = [threading.Thread(target=f) for f in (tcp_peer, uds_peer)]
[t.start() for t in ts]; [t.join() for t in ts]
"""


def bench_send(n: int = 3000) -> None:
    """One frame's send, client vs a raw write of its bytes, against a trivial sink in another
    process that reads in a blocking loop (as the issue measured python-can's socketcand
    client): the sink wakes for every frame, as the simulator does when it is not polling."""
    name = f"bench-transport-sink-{os.getpid()}"
    sink = subprocess.Popen([sys.executable, "-c", _SINK, name], stdout=subprocess.PIPE,
                            text=True)
    assert sink.stdout is not None
    port = int(sink.stdout.readline())
    tcp = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0",
                  tcp_tune=True)
    uds = can.Bus(interface="unixcan", path="@" + name, channel="vcan0")
    msg = can.Message(arbitration_id=0x201, data=bytearray(b"\x0f\x00\x2c\x01"),
                      is_extended_id=False)
    line = b"< send 201 4 0F 00 2C 01 >"
    rec = struct.pack("<IB3x8s", 0x201, 4, bytes(msg.data))
    raw_tcp = tcp._SocketCanDaemonBus__socket
    raw_uds = uds._sock
    cases = (("socketcand client send()", lambda: tcp.send(msg)),
             ("  its bytes, one raw sendall", lambda: raw_tcp.sendall(line)),
             ("unixcan send()", lambda: uds.send(msg)),
             ("  its record, one raw send", lambda: raw_uds.send(rec)))
    res = {}
    try:
        for _ in range(3):  # interleaved rounds, the best of each (the VM's noise is one-sided)
            for what, fn in cases:
                tot = 0.0
                for _ in range(n // 3):
                    t0 = time.perf_counter()
                    fn()
                    tot += time.perf_counter() - t0
                    t1 = time.perf_counter()
                    while time.perf_counter() - t1 < 100e-6:  # the sink reads it
                        pass
                res[what] = min(res.get(what, math.inf), tot / (n // 3) * 1e6)
    finally:
        tcp.shutdown()
        uds.shutdown()
        sink.wait(10)
    print(f"0. one frame's send against a trivial sink in another process (blocking reads; "
          f"mean of {n // 3}, best of 3 rounds):")
    for what, _ in cases:
        print(f"   {what:30s} {res[what]:6.2f} us")


def bench_wakeup(n: int = 5000) -> float:
    """The bare cost of a lockstep cycle's two hand-overs: a 16-byte record to a process
    blocked in ``recv`` on a Unix socket and one back, Python on both ends; median, us."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    pid = os.fork()
    if pid == 0:  # the peer: echo every record, as fast as a simulator with no work
        a.close()
        try:
            while d := b.recv(16):
                b.send(d)
        finally:
            os._exit(0)
    b.close()
    rec = bytes(16)
    ts = []
    for _ in range(n + 200):
        t0 = time.perf_counter_ns()
        a.send(rec)
        a.recv(16)
        ts.append(time.perf_counter_ns() - t0)
    a.close()
    os.waitpid(pid, 0)
    w = statistics.median(ts[200:]) / 1e3
    print(f"0b. a record to a process blocked in recv and one back (Unix socket, Python both "
          f"ends), median of {n}: {w:.1f} us")
    return w


# ---------------------------------------------------------------------------- 1. round trip

def start_sim(unixcan: str) -> tuple[subprocess.Popen, dict[str, str]]:
    cfg = tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False)
    # a generous command watchdog (1 s): the clients reconnect between blocks
    cfg.write("drives:\n  watchdog_periods: 1000\n")
    cfg.close()
    try:
        proc = subprocess.Popen([sys.executable, "-m", "firmware_sim", "--interface", "hub",
                                 "--port", "0", "--unixcan", unixcan, "--config", cfg.name],
                                cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True)
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if not line.startswith("python-can:"):
            proc.kill()
            raise SystemExit(f"simulator did not start: {line!r}")
        return proc, dict(kv.split("=", 1) for kv in line.split(":", 1)[1].split())
    finally:
        os.unlink(cfg.name)


def open_client(transport: str, ready: dict[str, str]) -> can.BusABC:
    if transport == "socketcand":
        bus = can.Bus(interface="socketcand", host=ready["host"], port=int(ready["port"]),
                      channel=ready["channel"], tcp_tune=True)
        time.sleep(0.05)  # the server's rawmode grace
        return bus
    return can.Bus(interface="unixcan", path=ready["unixcan"], channel=ready["channel"])


def round_trips(bus: can.BusABC, n: int, k0: int) -> tuple[list[float], int]:
    """``n`` SYNCs at ~1 kHz: the SYNC -> both TPDOs times (us) and the SYNCs that missed."""
    tpdo_ids = {0x181, 0x182}
    sync = can.Message(arbitration_id=0x080, data=bytearray(1), is_extended_id=False)
    rx = can.Message(arbitration_id=0x201, data=bytearray(4), is_extended_id=False)
    ry = can.Message(arbitration_id=0x202, data=bytearray(4), is_extended_id=False)

    def rpdos(cw: int, mv: int) -> None:
        rx.data[0:4] = struct.pack("<Hh", cw, mv)
        ry.data[0:4] = struct.pack("<Hh", cw, -mv)
        bus.send(rx)
        bus.send(ry)

    bus.send(can.Message(arbitration_id=0x000, data=b"\x01\x00", is_extended_id=False))
    for cw in (0x0080, 0x0006, 0x0007, 0x000F):  # fault reset, then the enable sequence
        rpdos(cw, 0)
    out: list[float] = []
    missing = 0
    t_next = time.perf_counter()
    last_t: dict[int, int] = {}
    for k in range(n + 200):
        while bus.recv(0) is not None:  # an earlier SYNC's stragglers
            pass
        sync.data[0] = (k0 + k) % 240 + 1
        t0 = time.perf_counter()
        bus.send(sync)
        got: set[int] = set()
        while len(got) < 2:
            m = bus.recv(0.05)
            if m is None:
                missing += k >= 200
                break
            if m.arbitration_id in tpdo_ids and m.arbitration_id not in got:
                t_us = struct.unpack_from("<H", m.data, 6)[0]
                if last_t.get(m.arbitration_id) == t_us:
                    continue  # the previous sample again
                last_t[m.arbitration_id] = t_us
                got.add(m.arbitration_id)
        t1 = time.perf_counter()
        if len(got) == 2 and k >= 200:
            out.append((t1 - t0) * 1e6)
        rpdos(0x000F, int(300 * math.sin(2 * math.pi * 2.0 * k * 1e-3)))
        t_next += 1e-3
        while (dt := t_next - time.perf_counter()) > 0:
            if dt > 0.0003:
                time.sleep(dt - 0.0002)
    return out, missing


def q(v: list[float] | np.ndarray, p: float) -> float:
    return float(np.percentile(np.asarray(v), p)) if len(v) else math.nan


def bench_round_trip(syncs: int, blocks: int) -> dict[str, list[float]]:
    proc, ready = start_sim(f"@bench-transport-{os.getpid()}")
    rtt: dict[str, list[float]] = {t: [] for t in TRANSPORTS}
    missing = dict.fromkeys(TRANSPORTS, 0)
    try:
        k0 = 0
        for _ in range(blocks):
            for t in TRANSPORTS:
                bus = open_client(t, ready)
                try:
                    r, m = round_trips(bus, syncs, k0)
                finally:
                    bus.shutdown()
                k0 += syncs + 200
                rtt[t] += r
                missing[t] += m
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
    print(f"1. round trip SYNC -> both TPDOs, one real-time simulator, {blocks} blocks of "
          f"{syncs} SYNCs per client, taking turns:")
    for t in TRANSPORTS:
        v = rtt[t]
        print(f"   {t:10s} median {q(v, 50):6.1f} us  p99 {q(v, 99):6.1f} us  p99.9 "
              f"{q(v, 99.9):7.1f} us  ({len(v)} SYNCs, {missing[t]} missing)")
    print(f"   unixcan / socketcand median: {q(rtt['unixcan'], 50) / q(rtt['socketcand'], 50):.2f}")
    return rtt


# ---------------------------------------------------------------------------- 2. lockstep runs

def stages(folder: Path) -> dict[str, float]:
    """Medians (us) of the cycle's stages from the loop's own time stamps."""
    from pumhil.ops.recorder import load_records

    cols, d = load_records(folder / "records.csv")
    c = {n: d[:, i] for i, n in enumerate(cols)}
    ok = (c["missing"] == 0) & (c["t_rpdo_ns"] > 0)
    sync, tx, ty = c["t_sync_ns"][ok], c["t_tpdo_x_ns"][ok], c["t_tpdo_y_ns"][ok]
    first, last = np.minimum(tx, ty), np.maximum(tx, ty)
    ctrl, rpdo = c["t_ctrl_ns"][ok], c["t_rpdo_ns"][ok]
    nxt = c["t_sync_ns"][1:][ok[:-1]] - c["t_rpdo_ns"][:-1][ok[:-1]]
    return {"SYNC sent -> 1st TPDO in": float(np.median(first - sync)) / 1e3,
            "1st -> 2nd TPDO in": float(np.median(last - first)) / 1e3,
            "2nd TPDO in -> step done": float(np.median(ctrl - last)) / 1e3,
            "step done -> RPDOs sent": float(np.median(rpdo - ctrl)) / 1e3,
            "RPDOs sent -> next SYNC": float(np.median(nxt)) / 1e3,
            "cycle": float(np.median(np.diff(c["t_sync_ns"]))) / 1e3}


def lockstep_run(experiment: str, controller: str, transport: str, out: Path,
                 sets: tuple[str, ...] = ()) -> dict:
    extra = [a for kv in sets for a in ("--set", kv)]
    p = subprocess.run([sys.executable, "-m", "pumhil", "run", experiment, "--controller",
                        controller, "--sim", "--lockstep", "--no-dashboard", "--no-report",
                        "--quiet", "--set", f"loop.sim_transport={transport}", *extra,
                        "--out", str(out)],
                       cwd=ROOT, env=ENV, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"lockstep run ({transport}) failed, exit {p.returncode}: "
                         f"{p.stderr.strip()[-500:]}")
    m = json.loads((out / "metrics.json").read_text())
    t = m["timing"]
    return {"host_p50": t["host_us"]["p50"], "host_p99": t["host_us"]["p99"],
            "speed": t["lockstep_speed_x"], "stages": stages(out),
            "rms": (m["x"]["rms_um"], m["y"]["rms_um"])}


def bench_lockstep(experiment: str, controller: str, runs: int,
                   sets: tuple[str, ...] = ()) -> dict[str, list[dict]]:
    res: dict[str, list[dict]] = {t: [] for t in TRANSPORTS}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(runs):
            for t in TRANSPORTS:
                res[t].append(lockstep_run(experiment, controller, t, Path(tmp) / f"{t}-{i}", sets))
    print(f"2. pumhil run {experiment} --controller {controller} --sim --lockstep, {runs} runs "
          f"per transport, alternated (metrics.json):")
    for t in TRANSPORTS:
        rs = res[t]
        print(f"   {t:10s} host time p50 "
              + " ".join(f"{r['host_p50']:6.1f}" for r in rs) + " us, p99 "
              + " ".join(f"{r['host_p99']:6.1f}" for r in rs) + " us; lockstep speed "
              + " ".join(f"{r['speed']:5.2f}x" for r in rs))
    print("   the cycle's stages, medians over each run's cycles (us; the loop's time stamps), "
          "median of the runs:")
    keys = list(res["unixcan"][0]["stages"])
    print(f"   {'':26s}" + "".join(f"{t:>12s}" for t in TRANSPORTS))
    for k in keys:
        print(f"   {k:26s}" + "".join(
            f"{statistics.median(r['stages'][k] for r in res[t]):12.1f}" for t in TRANSPORTS))
    ref = res["unixcan"][0]["rms"]
    same = all(math.isclose(a, b, rel_tol=1e-12) for t in TRANSPORTS for r in res[t]
               for a, b in zip(r["rms"], ref))
    print(f"   x/y RMS the same in every run (to 1e-12: metrics.json's running sums): {same}")
    return res


# ---------------------------------------------------------------------------- 3. offline

def bench_offline(experiment: str, controller: str) -> float:
    from firmware_sim.truth import load_truth
    from pumhil.config import load_experiment, load_stage
    from pumhil.offline.compare import simulate

    stage = load_stage()
    exp = load_experiment(experiment, stage.limits)
    truth = load_truth()
    factors = []
    for _ in range(5):
        t0 = time.perf_counter()
        simulate(exp, controller, stage, truth=truth)
        factors.append(exp.duration_s / (time.perf_counter() - t0))
    f = statistics.median(factors)
    print(f"3. offline compare.simulate({experiment}, {controller}): {f:.1f}x real time "
          f"(median of 5)")
    return f


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--syncs", type=int, default=3000)
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--experiment", default="circle-10hz")
    ap.add_argument("--controller", default="asmc")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="stage config override for the lockstep runs (both clients), e.g. "
                         "loop.sample_poll=always")
    args = ap.parse_args()
    quiet_python_can()
    print(f"bench_transport on {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f} at the start")
    bench_send()
    wake_us = bench_wakeup()
    bench_round_trip(args.syncs, args.blocks)
    if args.sets:
        print("lockstep runs with --set " + " --set ".join(args.sets))
    res = bench_lockstep(args.experiment, args.controller, args.runs, tuple(args.sets))
    offline = bench_offline(args.experiment, args.controller)

    def med(t: str, k: str) -> float:
        return statistics.median(r[k] for r in res[t])

    uc50, uc99, tcp50 = med("unixcan", "host_p50"), med("unixcan", "host_p99"), \
        med("socketcand", "host_p50")
    ucs, tcps = med("unixcan", "speed"), med("socketcand", "speed")
    checks = [
        ("lockstep host time p50 on unixcan", f"{uc50:.1f} us", "<= 30 us", uc50 <= 30),
        ("lockstep host time p99 on unixcan", f"{uc99:.1f} us", "<= 60 us", uc99 <= 60),
        ("host time p50, unixcan / socketcand", f"{uc50 / tcp50:.2f}", "<= 0.35",
         uc50 / tcp50 <= 0.35),
        ("lockstep speed, unixcan / socketcand", f"{ucs / tcps:.2f} ({ucs:.2f}x / {tcps:.2f}x)",
         ">= 2.5", ucs / tcps >= 2.5),
        ("lockstep speed, unixcan / offline compare",
         f"{ucs / offline:.2f} ({ucs:.2f}x / {offline:.1f}x)", ">= 0.4", ucs / offline >= 0.4),
    ]
    print("targets (medians of the runs):")
    for what, got, target, ok in checks:
        print(f"   {what:42s} {got:28s} target {target:9s} {'PASS' if ok else 'FAIL'}")
    bounds(res, offline, wake_us)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


def bounds(res: dict[str, list[dict]], offline: float, wake_us: float) -> None:
    """What the lockstep-speed targets ask of the simulator, from this run's medians: the host's
    part of a cycle is all but "SYNC sent -> 1st TPDO in", which holds the simulator's work S,
    the two hand-overs W (0b) and each transport's own cost on the simulator's side."""
    def stage(t: str, k: str) -> float:
        return statistics.median(r["stages"][k] for r in res[t])

    first = "SYNC sent -> 1st TPDO in"
    host = {t: stage(t, "cycle") - stage(t, first) for t in TRANSPORTS}
    extra = stage("socketcand", first) - stage("unixcan", first)
    best = (wake_us + extra + host["socketcand"]) / (wake_us + host["unixcan"])
    need_s = (extra + host["socketcand"] - 2.5 * host["unixcan"]) / 1.5 - wake_us
    cycle_max = 1e6 / (0.4 * offline * 1e3)
    print(f"what the speed targets ask of the simulator (S: its work per cycle; W = {wake_us:.1f} us "
          f"hand-overs; host per cycle {host['unixcan']:.1f} us on unixcan, "
          f"{host['socketcand']:.1f} on socketcand; socketcand's text {extra:.1f} us more):")
    print(f"   unixcan / socketcand speed, even at S = 0: {best:.2f} (target 2.5: S <= {need_s:.1f} us)")
    print(f"   unixcan / offline >= 0.4: a cycle of {cycle_max:.1f} us or less, S <= "
          f"{cycle_max - wake_us - host['unixcan']:.1f} us; now S + W = {stage('unixcan', first):.1f} us")


if __name__ == "__main__":
    sys.exit(main())
