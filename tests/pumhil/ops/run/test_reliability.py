"""Fault tolerance across real processes: one test per row of docs/reliability.md.

Every test runs ``pumhil run`` (the parent, the loop process and the simulator) with a fault
injected in the simulator (``--sim-fault``, firmware_sim/faults.py) or in the host's bus
(``--host-fault``, pumhil/ops/faultbus.py), a separate socketcand client listening on the bus, and
checks, besides the row's own reaction:

* the stage never passed the hard stroke: the recorded positions, the positions in every TPDO
  the listener saw, and the simulator's own record of the true position;
* after the stop the drives are not driven: the records carry 0 V with the disable controlword
  from the tripping cycle on; on the bus, the last RPDO of each drive is 0 V + disable, or the
  drive showed it is not enabled (a TPDO statusword, a boot-up / pre-operational heartbeat, or
  its command-watchdog EMCY once the host could no longer reach it); the simulator's final
  state of each drive is not operation enabled and its output is 0 V;
* the run folder holds every cycle up to the stop (contiguous, none dropped) and metrics.json
  names the reason; nothing hangs (a timeout on every test, no process left behind).

Measured detection times are recorded per row; with ``PUMHIL_RELIABILITY_JSON=FILE`` they are
written to FILE, and ``python benchmarks/reliability_table.py`` turns them into the table of
docs/reliability.md. Most rows run on the simulator's lockstep clock (exact cycle counts, no
dependence on this machine's scheduling); the rows whose backstop is the drives' wall-clock
watchdog run in real time and are retried (never counted as passed) when the shared machine
stalls the run before the fault.
"""

from __future__ import annotations

import json
import os
import re
import struct
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from procs import REALTIME_TOLERANT_SETS, ROOT, Listener, pumhil

pytestmark = [pytest.mark.timeout(90), pytest.mark.process, pytest.mark.usefixtures("no_leftover_processes")]

HARD_STROKE_MM = 10.0
EXP = "circle-10hz"
FIGURES_ENV = "PUMHIL_RELIABILITY_JSON"
#: real time on a shared 2-CPU machine: a run that the machine stalls before its fault is run
#: again (never counted as passed); the limits a stall trips that are not the row's subject are
#: relaxed (procs.REALTIME_TOLERANT_SETS, but the row's own missing-samples limit). The sample
#: window is 0.75 ms, not 0.9: a cycle without samples must still end within its period, or
#: each takes two and the third missing one comes after the drives' 5 ms watchdog (bus-off
#: stopped on the watchdog's EMCY, exit 3, on an idle machine with 0.9 ms)
_REALTIME_ATTEMPTS = 5
_REALTIME_SETS = ("loop.sample_timeout_s=0.00075",) + tuple(
    s for s in REALTIME_TOLERANT_SETS if not s.startswith(("safety.missing", "loop.sample_timeout")))


# ---------------------------------------------------------------------------- the rows

@dataclass(frozen=True)
class Row:
    fault: str                 # the fault, as the table says it
    args: tuple[str, ...]      # pumhil run flags that inject it
    reaction: str              # what pumhil does (the table's words)
    exit_code: int
    reason: str | tuple[str, ...] | None  # metrics.json stop reason(s) (None: it completes)
    outcome: str               # continue | degrade | safe stop
    lockstep: bool = True
    duration_s: float = 1.6
    sets: tuple[str, ...] = ()


ROWS: dict[str, Row] = {
    "tpdo-lost-once": Row(
        "one TPDO of X lost", ("--sim-fault", "drop:frame=tpdo,axis=x,at=1.0"),
        "holds the last command for that cycle, counts a missing sample", 0, None, "continue"),
    "tpdo-lost-twice": Row(
        "two TPDOs of X lost in a row", ("--sim-fault", "drop:frame=tpdo,axis=x,at=1.0,count=2"),
        "holds the command two cycles, counts both", 0, None, "continue"),
    "tpdo-lost-random": Row(
        "TPDOs of X lost at random, p = 0.5 %", ("--sim-fault", "drop:frame=tpdo,axis=x,p=0.005"),
        "holds and counts each lost sample; tracking slightly worse", 0, None, "degrade"),
    "tpdo-lost-burst": Row(
        "three TPDOs of X lost in a row", ("--sim-fault", "drop:frame=tpdo,axis=x,at=1.0,count=3"),
        "safety stop: missing samples (safety.missing_samples_limit = 3)", 4,
        "missing_samples", "safe stop"),
    "tpdo-delayed": Row(
        "a TPDO of X delayed past its cycle (8 ms)",
        ("--sim-fault", "delay:frame=tpdo,axis=x,at=1.0,ms=8"),
        "counts it missing in its cycle and late when it arrives; not used", 0, None, "continue"),
    "tpdo-pair-late": Row(
        "both TPDOs a cycle late (delayed 1 ms)",
        ("--sim-fault", "delay:frame=tpdo,at=1.0,ms=1,count=2"),
        "counts the cycle missing; in the next, counts the two late ones and takes that "
        "cycle's own samples", 0, None, "continue"),
    "sync-lost": Row(
        "one SYNC lost on the bus", ("--sim-fault", "drop:frame=sync,at=1.0"),
        "counts that cycle's samples missing; the drives' next sample is two periods on", 0,
        None, "continue"),
    "tpdo-reordered": Row(
        "TPDO of X after TPDO of Y (every cycle for 0.5 s)",
        ("--sim-fault", "reorder:frame=tpdo,axis=x,at=0.8,for=0.5"),
        "nothing to do: frames are matched by id, not order", 0, None, "continue"),
    "encoder-stuck": Row(
        "X encoder stuck (repeats its count) while moving",
        ("--sim-fault", "stuck_encoder:axis=x,at=1.0"),
        "safety stop: following error (limits.following_error_mm)", 3, "following_error",
        "safe stop"),
    "encoder-jump": Row(
        "X encoder jumps 1 mm", ("--sim-fault", "encoder_jump:axis=x,at=1.0,mm=1.0"),
        "safety stop: encoder jump (limits.encoder_jump_mm)", 3, "encoder_jump", "safe stop"),
    "node-reset": Row(
        "Y drive resets (boot-up, pre-operational)", ("--sim-fault", "node_reset:axis=y,at=1.0"),
        "stop: the boot-up heartbeat reports the reset (node state); X disabled", 4,
        "node_state", "safe stop"),
    "heartbeat-stops": Row(
        "X heartbeat stops", ("--sim-fault", "heartbeat_stop:axis=x,at=0.5"),
        "stop: heartbeat loss (3 heartbeat periods)", 4, "heartbeat_loss", "safe stop",
        duration_s=3.0),
    "drive-fault": Row(
        "Y drive fault with EMCY 0x5000", ("--sim-fault", "drive_fault:axis=y,at=1.0"),
        "safety stop: the EMCY (and the statusword's fault bit)", 3, "emcy", "safe stop"),
    "bus-off-brief": Row(
        "bus refuses the host's frames for 3 ms (bus-off, recovered)",
        ("--sim-fault", "bus_off:at=1.0,for=0.003"),
        "stop: missing samples; the disable goes out once the bus is back", 4,
        "missing_samples", "safe stop", sets=("loop.lockstep_sample_timeout_s=0.01",)),
    "bus-off-lockstep": Row(
        "bus refuses the host's frames for good (bus-off), on the lockstep clock",
        ("--sim-fault", "bus_off:at=0.3"),
        "stop: missing samples; the drives' command watchdog stops them (5 periods: a refused "
        "SYNC's period still passes)", 4, "missing_samples", "safe stop", duration_s=0.8),
    "host-enobufs-once": Row(
        "one send fails with ENOBUFS (queue full)",
        ("--host-fault", "send_error:after=3000,frame=sync,error=enobufs"),
        "drops that frame (counted), the cycle's sample is missing; continues", 0, None,
        "continue"),
    "connection-closed": Row(
        "the bus closes the host's connection",
        ("--sim-fault", "disconnect:at=0.3"),
        "stop: bus lost; the drives' command watchdog stops them (5 ms)", 4, "bus_lost",
        "safe stop", lockstep=False, duration_s=0.8, sets=_REALTIME_SETS),
    "bus-off": Row(
        "bus refuses the host's frames for good (bus-off)",
        ("--sim-fault", "bus_off:at=0.3"),
        "stop: missing samples; the drives' command watchdog stops them (5 ms)", 4,
        "missing_samples", "safe stop", lockstep=False, duration_s=0.8, sets=_REALTIME_SETS),
    "host-enobufs-persistent": Row(
        "every send fails with ENOBUFS (SocketCAN bus-off)",
        ("--host-fault", "send_error:at=0.35,count=1000000,error=enobufs"),
        "stop at the 4th failed send in a row (bus lost), or after 3 cycles without SYNC "
        "(missing samples) if that comes first; the disable cannot go out, the drives' "
        "watchdog stops them", 4, ("bus_lost", "missing_samples"), "safe stop",
        lockstep=False, duration_s=0.8, sets=_REALTIME_SETS),
}


# ---------------------------------------------------------------------------- helpers

def record_figures(row: str, figures: dict) -> None:
    """Merge one row's measured figures into $PUMHIL_RELIABILITY_JSON (if set)."""
    path = os.environ.get(FIGURES_ENV)
    if not path:
        return
    p = Path(path)
    doc = json.loads(p.read_text()) if p.exists() else {}
    doc[row] = figures
    p.write_text(json.dumps(doc, indent=2, default=float) + "\n")


class Run:
    """One ``pumhil run`` with a listener on its simulator's bus."""

    def __init__(self, out: Path, row: Row):
        self.out = out
        self.row = row
        args = [EXP, "--sim", "--no-dashboard", "--no-report", "--out", str(out),
                "--duration", str(row.duration_s), *row.args]
        if row.lockstep:
            # the window stays the default's 0.5 s: over unixcan the simulator's echo ends the
            # window of a TPDO it did not send, so a lost TPDO costs no wait
            args.append("--lockstep")
        for s in row.sets:
            args += ["--set", s]
        self.p = pumhil("run", *args)
        self.listener = None
        line = ""
        end = time.monotonic() + 30
        while time.monotonic() < end:
            line = self.p.stdout.readline()
            if not line or "python-can:" in line:
                break
        m = re.search(r"port=(\d+)", line)
        if m:
            self.listener = Listener(int(m.group(1)))
        self.stdout, self.stderr = self.p.communicate(timeout=60)
        time.sleep(0.05)
        if self.listener is not None:
            self.listener.close()
        self.code = self.p.returncode
        self.metrics = json.loads((out / "metrics.json").read_text())
        assert (out / "records.csv").exists(), \
            f"the run did not start (exit {self.code}): {self.metrics.get('stop_reason')}"
        from pumhil.ops.recorder import load_records

        cols, self.d = load_records(out / "records.csv")
        self.c = {n: i for i, n in enumerate(cols)}
        stats = self.metrics.get("simulator") or ""
        self.sim = json.loads(stats.split(":", 1)[1]) if stats.startswith("firmware_sim stats:") else {}
        self.events = []
        for ln in (out / "sim.log").read_text().splitlines():
            if ln.startswith("firmware_sim fault: "):
                self.events.append(json.loads(ln.split(": ", 1)[1]))
        self.frames = list(self.listener.frames) if self.listener is not None else []

    # ------------------------------------------------------------------ reading
    def col(self, name: str) -> np.ndarray:
        return self.d[:, self.c[name]]

    def injected_ns(self) -> int | None:
        for e in self.events:
            if e.get("event") not in ("armed", "end") and "mono_ns" in e:
                return int(e["mono_ns"])
        return None

    def cycle_at(self, t_ns: int) -> int:
        """The cycle whose SYNC went out last before ``t_ns`` (a simulator fault fires while
        its cycle's SYNC is delivered)."""
        i = np.nonzero(self.col("t_sync_ns") <= t_ns)[0]
        return int(self.col("cycle")[i[-1]]) if len(i) else 0

    def trip_cycle(self) -> int | None:
        i = np.nonzero(self.col("safety") != 0)[0]
        return int(self.col("cycle")[i[0]]) if len(i) else None

    def rpdos(self, node: int):
        return [(t, *struct.unpack("<Hh", d)) for t, cid, d in self.frames if cid == 0x200 + node]

    def tpdos(self, node: int):
        return [(t, *struct.unpack("<iHH", d)) for t, cid, d in self.frames if cid == 0x180 + node]


# ---------------------------------------------------------------------------- the common checks

def check_nothing_lost(run: Run) -> None:
    m = run.metrics
    cycles = run.col("cycle")
    assert len(run.d) > 0
    assert m["records"]["dropped"] == 0
    assert (np.diff(cycles) == 1).all() and cycles[0] == 0, "a cycle is missing from records.csv"
    # every cycle up to the stop is a row, the stop's own cycle included
    assert len(run.d) == m["timing"]["cycles"] == m["records"]["written"]
    if run.row.reason is None:
        assert m["status"] == "ok" and m["stop_reason"] is None
    else:
        reasons = (run.row.reason,) if isinstance(run.row.reason, str) else run.row.reason
        assert m["stop"]["reason"] in reasons, m["stop_reason"]
        assert m["stop_reason"].startswith(m["stop"]["reason"])


def check_never_past_the_hard_stroke(run: Run) -> float:
    q = np.abs(np.concatenate([run.col("pos_x_mm"), run.col("pos_y_mm")]))
    q = q[np.isfinite(q)]
    assert q.max() < HARD_STROKE_MM
    seen = [abs(c) * 1e-4 for node in (1, 2) for _, c, _, _ in run.tpdos(node)]
    assert not seen or max(seen) < HARD_STROKE_MM
    true = run.sim["stage"]["max_abs_position_mm"]
    assert max(true) < HARD_STROKE_MM
    return max(true)


def check_not_driven_after_the_stop(run: Run) -> dict:
    """The drives are not driven after the stop; returns what showed it per node.

    On the bus this goes by the order of the frames (the listener receives them in bus order;
    its clock is only its own): what came after the last enabling RPDO of the node."""
    out = {}
    trip = run.trip_cycle()
    if trip is not None:
        after = run.d[run.col("cycle") >= trip]
        assert (after[:, run.c["u_x_v"]] == 0).all() and (after[:, run.c["u_y_v"]] == 0).all()
        assert (after[:, run.c["cw_x"]] == 0).all() and (after[:, run.c["cw_y"]] == 0).all()
    t_stop = run.metrics["stop"]["t_ns"] if run.metrics.get("stop") else None
    fr = run.frames
    for axis, node in (("x", 1), ("y", 2)):
        st = run.sim["stage"]["nodes"][axis]
        assert st["state"] != "operation enabled" and st["output_v"] == 0.0, st
        rp = [(i, *struct.unpack("<Hh", d)) for i, (_, cid, d) in enumerate(fr)
              if cid == 0x200 + node]
        assert rp, f"{axis}: the listener saw no RPDO at all"
        last_on = max((i for i, cw, _ in rp if cw != 0), default=-1)
        later = [(i, t, cid, d) for i, (t, cid, d) in enumerate(fr) if i > last_on]
        tp = [struct.unpack("<iHH", d)[1] for _, _, cid, d in later if cid == 0x180 + node]
        emcy = [(t, struct.unpack("<HBBi", d)[0]) for _, t, cid, d in later if cid == 0x080 + node]
        hb = [d[0] for _, _, cid, d in later if cid == 0x700 + node]
        if rp[-1][1:] == (0x0000, 0) and rp[-1][0] > last_on:
            evidence = "last RPDO 0 V + disable"
            if tp:
                assert tp[-1] & 0x6F != 0x27, f"{axis}: still operation enabled: {tp[-3:]}"
                evidence += f", statusword 0x{tp[-1]:04X}"
        elif any(code == 0x8250 for _, code in emcy):
            t_wd = next(t for t, code in emcy if code == 0x8250)
            # lockstep's stop time is on the simulated clock, the listener's on the wall's
            evidence = ("its watchdog: EMCY 0x8250 after its last RPDO" if run.row.lockstep else
                        f"its watchdog: EMCY 0x8250 {(t_wd - t_stop) / 1e6:.1f} ms after the stop")
        elif hb and hb[-1] in (0x00, 0x7F, 0x04):
            evidence = f"NMT {'pre-operational' if hb[-1] == 0x7F else hex(hb[-1])} (0 V)"
        else:
            raise AssertionError(f"{axis}: nothing on the bus shows the drive stopped "
                                 f"(last RPDOs {rp[-2:]}, TPDOs {tp[-2:]}, heartbeats {hb[-2:]})")
        if t_stop is None:
            assert evidence.startswith("last RPDO 0 V + disable"), evidence  # the normal end
        out[axis] = evidence
    return out


def _stalled_first(run: Run) -> bool:
    """A real-time run that this shared machine stopped (a stall: missing samples, the
    drives' command watchdog, heartbeat loss, overruns) before or instead of its fault."""
    stop = run.metrics.get("stop") or {}
    if not stop.get("reason"):
        return False
    if "--sim-fault" in run.row.args:
        inj = run.injected_ns()
        if inj is None or stop.get("t_ns", 0) < inj:
            return True  # it stopped before the fault came: whatever stopped it, not the fault
    if "--host-fault" in run.row.args and not (run.metrics.get("bus") or {}).get("frames_dropped"):
        return True  # the host's send errors never acted: it stopped before them
    text = run.metrics.get("stop_reason") or ""
    stall = (stop.get("reason") in ("missing_samples", "stale_samples", "heartbeat_loss", "overruns")
             or "0x8250" in text)
    reasons = (run.row.reason,) if isinstance(run.row.reason, str) else run.row.reason or ()
    return stall and stop.get("reason") not in reasons


def run_row(tmp_path: Path, key: str) -> Run:
    row = ROWS[key]
    for attempt in range(1 if row.lockstep else _REALTIME_ATTEMPTS):
        run = Run(tmp_path / f"run-{attempt}", row)
        if row.lockstep or not _stalled_first(run):
            break
        print(f"retry {attempt + 1}: the machine stalled the run before its fault "
              f"({run.metrics['stop_reason']})")
    assert run.code == row.exit_code, (run.code, run.metrics.get("stop_reason"), run.stderr[-2000:])
    check_nothing_lost(run)
    true_max = check_never_past_the_hard_stroke(run)
    evidence = check_not_driven_after_the_stop(run)
    run.figures = {"fault": row.fault, "reaction": row.reaction, "outcome": row.outcome,
                   "exit_code": run.code, "clock": "lockstep" if row.lockstep else "real time",
                   "stop_reason": run.metrics.get("stop_reason"),
                   "max_abs_position_mm": round(true_max, 4), "drives": evidence,
                   "missing_sample_cycles": run.metrics["timing"]["missing_sample_cycles"],
                   "cycles": run.metrics["timing"]["cycles"]}
    return run


def detection(run: Run) -> tuple[float, int]:
    """(ms from the injection to the host's stop, the stop's cycle counted from the fault's
    cycle as 1)."""
    inj = run.injected_ns()
    t_stop = run.metrics["stop"]["t_ns"]
    trip = run.trip_cycle()
    return (t_stop - inj) / 1e6, (trip - run.cycle_at(inj) + 1) if trip is not None else -1


# ---------------------------------------------------------------------------- the tests

def test_tpdo_lost_once_continues(tmp_path):
    run = run_row(tmp_path, "tpdo-lost-once")
    miss = run.col("missing")
    assert int((miss == 1).sum()) == 1 and run.metrics["timing"]["missing_sample_cycles"] == 1
    k = int(np.nonzero(miss)[0][0])
    assert run.col("u_x_v")[k] == run.col("u_x_v")[k - 1]  # the command held
    run.figures["detection"] = "counted in its cycle (records.csv missing = 1)"
    run.figures["detection_cycles"] = 1
    record_figures("tpdo-lost-once", run.figures)


def test_tpdo_lost_twice_continues(tmp_path):
    run = run_row(tmp_path, "tpdo-lost-twice")
    miss = np.nonzero(run.col("missing"))[0]
    assert len(miss) == 2 and miss[1] == miss[0] + 1
    # over unixcan the simulator's echo ended both windows: a lost TPDO costs no wait
    assert run.metrics["bus"]["echo_windows"] == 2
    run.figures["detection"] = "both counted, in their cycles (each window ended by the bus's echo)"
    run.figures["detection_cycles"] = 1
    record_figures("tpdo-lost-twice", run.figures)


def test_tpdo_lost_at_random_degrades(tmp_path):
    run = run_row(tmp_path, "tpdo-lost-random")
    n = run.metrics["timing"]["missing_sample_cycles"]
    dropped = sum(1 for e in run.events if e.get("event") == "dropped")
    assert n == dropped > 0
    run.figures["detection"] = f"each counted in its cycle ({n} of {len(run.d)} cycles)"
    run.figures["detection_cycles"] = 1
    run.figures["x_rms_um"] = run.metrics["x"]["rms_um"]
    record_figures("tpdo-lost-random", run.figures)


def test_tpdo_lost_burst_stops_within_3_cycles(tmp_path):
    run = run_row(tmp_path, "tpdo-lost-burst")
    ms, cycles = detection(run)
    assert cycles == 3, cycles
    run.figures.update(detection=f"{cycles} cycles",
                       detection_ms=ms, detection_cycles=cycles)
    record_figures("tpdo-lost-burst", run.figures)


def test_tpdo_delayed_counts_late_and_continues(tmp_path):
    run = run_row(tmp_path, "tpdo-delayed")
    # lockstep: the simulator holds it 8 SYNCs (its fault clock), the loop waits its whole
    # lockstep window for it once: exactly one cycle without it, one late TPDO
    assert run.metrics["timing"]["missing_sample_cycles"] == 1
    assert run.metrics["bus"]["late_tpdos"] == 1
    # the late sample was never used: the samples the controller saw only move forward
    _, st = _used_sample_times(run)
    assert (((np.diff(st) % 65536) - 1) < 0x7FFF).all()
    run.figures["detection"] = ("missing in its cycle, then counted late "
                                f"({run.metrics['bus']['late_tpdos']} late TPDO)")
    run.figures["detection_cycles"] = 1
    record_figures("tpdo-delayed", run.figures)


def _used_sample_times(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """(cycle, X's sample time in us) of every cycle with fresh samples."""
    ok = run.col("missing") == 0
    return run.col("cycle")[ok].astype(int), run.col("sample_time_x_us")[ok].astype(int)


def _each_sample_answers_its_cycle(run: Run) -> None:
    """In lockstep the drives sample one period a SYNC: the sample times the controller used
    keep one offset to the cycle number throughout (none a cycle behind after the fault)."""
    cycle, st = _used_sample_times(run)
    offsets = set(((st - cycle * 1000) % 65536)[1:].tolist())
    assert len(offsets) == 1, offsets


def test_a_late_pair_of_tpdos_is_not_used_in_the_next_cycle(tmp_path):
    run = run_row(tmp_path, "tpdo-pair-late")
    assert run.metrics["timing"]["missing_sample_cycles"] == 1
    assert run.metrics["bus"]["late_tpdos"] == 2
    _each_sample_answers_its_cycle(run)
    run.figures["detection"] = "missing in its cycle; the next cycle counts both late and uses its own"
    run.figures["detection_cycles"] = 1
    record_figures("tpdo-pair-late", run.figures)


def test_a_lost_sync_is_one_missing_sample_and_time_goes_on(tmp_path):
    run = run_row(tmp_path, "sync-lost")
    assert run.metrics["timing"]["missing_sample_cycles"] == 1
    assert run.metrics["bus"]["late_tpdos"] == 0
    _, st = _used_sample_times(run)
    assert sorted(set((np.diff(st) % 65536).tolist())) == [1000, 2000]
    _each_sample_answers_its_cycle(run)
    run.figures["detection"] = "counted in its cycle (records.csv missing = 1)"
    run.figures["detection_cycles"] = 1
    record_figures("sync-lost", run.figures)


def test_tpdo_reordered_changes_nothing(tmp_path):
    run = run_row(tmp_path, "tpdo-reordered")
    assert run.metrics["timing"]["missing_sample_cycles"] == 0
    assert any(e.get("event") == "held" for e in run.events)
    ids = [cid for _, cid, _ in run.frames if cid in (0x181, 0x182)]
    assert any(a == 0x182 and b == 0x181 for a, b in zip(ids, ids[1:]))  # it did happen
    run.figures["detection"] = "none needed (0 missing samples)"
    record_figures("tpdo-reordered", run.figures)


def test_stuck_encoder_stops_on_following_error(tmp_path):
    run = run_row(tmp_path, "encoder-stuck")
    ms, cycles = detection(run)
    assert cycles >= 1 and cycles < 20
    run.figures.update(detection=f"{cycles} cycles, while the 10 Hz circle moves",
                       detection_ms=ms, detection_cycles=cycles)
    record_figures("encoder-stuck", run.figures)


def test_encoder_jump_stops_in_its_cycle(tmp_path):
    run = run_row(tmp_path, "encoder-jump")
    ms, cycles = detection(run)
    assert cycles == 1
    run.figures.update(detection=f"{cycles} cycle (the jumping sample)", detection_ms=ms,
                       detection_cycles=cycles)
    record_figures("encoder-jump", run.figures)


def test_node_reset_is_detected_by_its_boot_up(tmp_path):
    run = run_row(tmp_path, "node-reset")
    ms, cycles = detection(run)
    assert cycles <= 2
    assert any(cid == 0x702 and d == b"\x00" for _, cid, d in run.frames)  # the boot-up
    run.figures.update(detection=f"{cycles} cycle: the boot-up message",
                       detection_ms=ms, detection_cycles=cycles)
    record_figures("node-reset", run.figures)


def test_heartbeat_loss_within_3_periods(tmp_path):
    """On the lockstep clock: the loss is counted in simulated periods (one per SYNC), so
    the bus itself says how long it took - the SYNCs between X's last heartbeat and the
    first disable sent to X - whatever the machine's load."""
    run = run_row(tmp_path, "heartbeat-stops")
    ms = run.metrics["stop"]["value"] * 1e3  # the supervisor's age of the last heartbeat
    period_ms = 100.0
    assert 3 * period_ms < ms <= 3 * period_ms + 1, ms  # 3 periods + at most one cycle
    fr = run.frames
    last_hb = max(i for i, (_, cid, _) in enumerate(fr) if cid == 0x701)
    first_off = next(i for i, (_, cid, d) in enumerate(fr)
                     if i > last_hb and cid == 0x201 and struct.unpack("<Hh", d)[0] == 0)
    syncs = sum(1 for _, cid, _ in fr[last_hb:first_off] if cid == 0x080)
    assert 300 <= syncs <= 302, syncs
    run.figures.update(detection=f"{ms:.0f} ms after the last heartbeat = "
                                 f"{ms / period_ms:.2f} heartbeat periods ({syncs} SYNCs on "
                                 f"the bus)", detection_ms=ms,
                       detection_periods=round(ms / period_ms, 3), detection_syncs=syncs)
    record_figures("heartbeat-stops", run.figures)


def test_drive_fault_stops_in_its_cycle(tmp_path):
    run = run_row(tmp_path, "drive-fault")
    ms, cycles = detection(run)
    assert cycles == 1
    assert any(cid == 0x082 and struct.unpack("<HBBi", d)[0] == 0x5000 for _, cid, d in run.frames)
    run.figures.update(detection=f"{cycles} cycle: the EMCY", detection_ms=ms,
                       detection_cycles=cycles)
    record_figures("drive-fault", run.figures)


def test_brief_bus_off_stops_and_disables_when_the_bus_is_back(tmp_path):
    run = run_row(tmp_path, "bus-off-brief")
    ms, cycles = detection(run)
    assert cycles == 3
    assert run.figures["drives"]["x"].startswith("last RPDO 0 V + disable")
    assert run.figures["drives"]["y"].startswith("last RPDO 0 V + disable")
    run.figures.update(detection=f"{cycles} cycles (missing samples)", detection_ms=ms,
                       detection_cycles=cycles)
    record_figures("bus-off-brief", run.figures)


def test_bus_off_on_the_lockstep_clock_ends_on_the_drives_watchdog(tmp_path):
    # the refused SYNCs' periods pass on the simulated stage: the drives' watchdog counts them
    # and stops them 5 periods after the last RPDO, as the wall-clock one does in real time
    run = run_row(tmp_path, "bus-off-lockstep")
    ms, cycles = detection(run)
    assert cycles == 3, cycles
    for node in (1, 2):
        assert any(cid == 0x080 + node and struct.unpack("<HBBi", d)[0] == 0x8250
                   for _, cid, d in run.frames), f"node {node}: no command-watchdog EMCY"
    run.figures.update(detection=f"{cycles} cycles (missing samples); both drives' watchdog "
                                 f"EMCY", detection_cycles=cycles)
    record_figures("bus-off-lockstep", run.figures)


def test_one_enobufs_drops_one_frame_and_continues(tmp_path):
    run = run_row(tmp_path, "host-enobufs-once")
    assert run.metrics["bus"]["frames_dropped"] == 1 and run.metrics["bus"]["send_errors"] == 1
    assert run.metrics["timing"]["missing_sample_cycles"] == 1  # its SYNC never went out
    run.figures["detection"] = "counted (bus.frames_dropped = 1); that cycle's sample missing"
    run.figures["detection_cycles"] = 1
    record_figures("host-enobufs-once", run.figures)


def _watchdog_backstop(run: Run) -> float:
    """ms from the host's stop to the drives' command-watchdog EMCY (both drives)."""
    t_stop = run.metrics["stop"]["t_ns"]
    times = []
    for node in (1, 2):
        e = [t for t, cid, d in run.frames if cid == 0x080 + node and t > t_stop - 20e6
             and struct.unpack("<HBBi", d)[0] == 0x8250]
        assert e, f"node {node}: no command-watchdog EMCY after the host went silent"
        times.append((e[0] - t_stop) / 1e6)
    return max(times)


def test_closed_connection_is_a_lost_bus_and_the_drives_stop_themselves(tmp_path):
    run = run_row(tmp_path, "connection-closed")
    ms, _ = detection(run)
    assert 0 <= ms < 50
    wd = _watchdog_backstop(run)
    run.figures.update(detection=f"{ms:.1f} ms; drives' watchdog EMCY {wd:.1f} ms after",
                       detection_ms=ms, backstop_ms=wd)
    record_figures("connection-closed", run.figures)


def test_bus_off_stops_within_3_cycles_and_the_drives_stop_themselves(tmp_path):
    run = run_row(tmp_path, "bus-off")
    ms, cycles = detection(run)
    assert cycles == 3, cycles
    wd = _watchdog_backstop(run)
    run.figures.update(detection=f"{cycles} cycles ({ms:.1f} ms); drives' watchdog EMCY "
                                 f"{wd:.1f} ms after", detection_ms=ms, detection_cycles=cycles,
                       backstop_ms=wd)
    record_figures("bus-off", run.figures)


def test_persistent_enobufs_is_a_lost_bus_and_the_drives_stop_themselves(tmp_path):
    run = run_row(tmp_path, "host-enobufs-persistent")
    # missing_samples_limit (3) failed sends are dropped frames; the next failure is a lost
    # bus - unless three cycles without SYNC (no RPDO goes out in a cycle without samples)
    # stopped the run first, when the failures began with a SYNC
    assert run.metrics["bus"]["frames_dropped"] == 3
    assert "No buffer space available" in run.metrics["bus"]["last_error"]
    # the first failed send: its cycle is the first of the final run of missing samples, or
    # the cycle before it (an RPDO failed first)
    miss = np.nonzero(run.col("missing"))[0]
    k = len(miss) - 1
    while k > 0 and miss[k - 1] == miss[k] - 1:
        k -= 1
    first = int(run.col("cycle")[miss[k]])
    t_first = run.col("t_sync_ns")[miss[k]]
    ms = (run.metrics["stop"]["t_ns"] - t_first) / 1e6
    cycles = int(run.col("cycle")[-1]) - first + 1  # the stop's cycle is the last row
    assert cycles >= 1 and cycles <= 3, cycles
    wd = _watchdog_backstop(run)
    run.figures.update(detection=f"{run.metrics['stop']['reason']} in the {cycles}"
                                 f"{'st' if cycles == 1 else 'nd' if cycles == 2 else 'rd'} cycle "
                                 f"without samples ({ms:.1f} ms); drives' watchdog EMCY "
                                 f"{wd:.1f} ms after", detection_ms=ms, detection_cycles=cycles,
                       backstop_ms=wd)
    record_figures("host-enobufs-persistent", run.figures)


def test_every_row_has_a_test_and_the_doc_has_every_row():
    import inspect
    import sys

    src = inspect.getsource(sys.modules[__name__])
    for key in ROWS:
        assert f'run_row(tmp_path, "{key}")' in src, f"no test for row {key}"
    doc = (ROOT / "docs" / "reliability.md").read_text()
    for key in ROWS:
        assert f"`{key}`" in doc, f"docs/reliability.md has no row {key}"


def test_a_faults_file_reaches_the_simulator(tmp_path):
    """``--sim-faults FILE``: the simulator's YAML list, passed through like ``--sim-fault``."""
    f = tmp_path / "faults.yaml"
    f.write_text("faults:\n  - {kind: drive_fault, axis: x, at: 0.3, code: 0x5000}\n")
    out = tmp_path / "run"
    p = pumhil("run", EXP, "--sim", "--lockstep", "--no-dashboard", "--no-report", "--duration",
               "0.6", "--out", str(out), "--sim-faults", str(f))
    _, err = p.communicate(timeout=60)
    assert p.returncode == 3, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["stop"]["reason"] == "emcy" and m["stop"]["axis"] == "x"
    assert '"kind": "drive_fault", "event": "injected"' in (out / "sim.log").read_text()
