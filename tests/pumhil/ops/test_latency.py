"""``pumhil latency``: the figures and the verdict (pure), and one short real run."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from pumhil.config import load_stage
from pumhil.ops.latency import LatencyResult, steal_ticks, summarise, verdict


def result(late_us, steal=0.0, warnings=()):
    return LatencyResult(1.0, 0.001, np.asarray(late_us, dtype=float), steal, list(warnings), "t")


def test_summary_percentiles_and_max():
    late = np.concatenate([np.full(998, 2.0), [300.0, 900.0]])
    s = summarise(late)
    assert s["p50"] == 2.0 and s["max"] == 900.0
    assert 2.0 < s["p99_9"] < 900.0


def test_a_quiet_pc_passes():
    ok, lines = verdict(result(np.full(1000, 5.0)), load_stage())
    assert ok and not any(ln.startswith("fix:") for ln in lines)


def test_a_stall_as_long_as_the_watchdog_fails_with_its_fix():
    ok, lines = verdict(result(np.r_[np.full(999, 5.0), 5200.0]), load_stage())
    assert not ok
    assert any("watchdog" in ln and ln.startswith("fix:") for ln in lines)
    assert any("longest stall 5200 us" in ln for ln in lines)


def test_late_wakeups_fail_below_the_watchdog_and_steal_time_is_named():
    late = np.r_[np.full(990, 5.0), np.full(10, 800.0)]  # 1 % later than the 500 us threshold
    ok, lines = verdict(result(late, steal=0.05), load_stage())
    assert not ok
    assert any("stolen" in ln for ln in lines) and any("10 of 1000" in ln for ln in lines)


def test_steal_ticks_reads_proc_stat():
    steal, total = steal_ticks()
    assert total > 0 and 0 <= steal <= total


def test_a_short_real_run_reports_and_writes_json(tmp_path):
    out = tmp_path / "lat.json"
    r = subprocess.run([sys.executable, "-m", "pumhil", "latency", "--seconds", "0.3",
                        "--json", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode in (0, 4), r.stderr  # the verdict depends on the machine
    assert "wake-up lateness p50" in r.stdout and "steal time" in r.stdout
    doc = json.loads(out.read_text())
    assert set(doc["lateness_us"]) == {"p50", "p99", "p99_9", "max"}
    assert doc["ok"] == (r.returncode == 0)


def test_a_bad_duration_is_exit_2():
    r = subprocess.run([sys.executable, "-m", "pumhil", "latency", "--seconds", "-1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--seconds" in r.stderr
