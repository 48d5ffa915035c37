"""pumhil.offline.budget: the exact latency check's verdict and the one recommendation that
check and budget both print (issue 14)."""

from __future__ import annotations

import math
import re
import subprocess
import sys

import pytest
from procs import ROOT, env

from pumhil.config import load_stage
from pumhil.offline import budget

CLASSIC = dict(bitrate_bps=1_000_000, fd=False, period_s=1e-3)


def _verdicts(stage, host_time_s, fd=False, controller="asmc"):
    return budget.verdict(stage, controller, bitrate_bps=1_000_000, fd=fd,
                          data_bitrate_bps=5_000_000 if fd else None, host_time_s=host_time_s,
                          period_s=1e-3)


def test_the_bandwidth_fix_is_stable_by_the_same_check_and_listed_first():
    stage = load_stage()
    vs = _verdicts(stage, 200e-6)
    assert not all(v.stable for v in vs)          # X at 565 µs (the stage file's gains)
    fixes = budget.fixes(stage, "asmc", vs, host_time_s=200e-6, **CLASSIC)
    assert fixes[0].startswith("lower gains: ")
    sets = re.findall(r"--set (\S+)", fixes[0])
    assert sets and all(s.startswith("controllers.feedback.bandwidth_hz.") for s in sets)
    assert all(v.stable for v in _verdicts(load_stage(None, sets), 200e-6))
    # CAN FD does not bring X under its 309 µs: said, and last
    assert fixes[-1].startswith("CAN FD 1/5 Mbit/s") and fixes[-1].endswith("is not enough")
    assert not all(v.stable for v in _verdicts(stage, 200e-6, fd=True))
    assert "delay_compensation_s=0.00057" in fixes[1] and "not modelled" in fixes[1]


def test_where_can_fd_is_enough_it_comes_first():
    stage = load_stage()
    vs = _verdicts(stage, 100e-6)
    assert all(v.stable for v in _verdicts(stage, 100e-6, fd=True))  # X 262 µs
    fixes = budget.fixes(stage, "asmc", vs, host_time_s=100e-6, **CLASSIC)
    assert fixes[0].startswith("CAN FD 1/5 Mbit/s") and fixes[0].endswith(": stable")
    assert fixes[1].startswith("lower gains: ")


def test_stable_gains_need_no_fix():
    stage = load_stage(None, ["controllers.feedback.bandwidth_hz.x=60",
                              "controllers.feedback.bandwidth_hz.y=60"])
    vs = _verdicts(stage, 200e-6)
    assert all(v.stable for v in vs)
    assert budget.fixes(stage, "asmc", vs, host_time_s=200e-6, **CLASSIC) == []


def test_check_and_budget_give_the_same_first_fix():
    def run(*args):
        return subprocess.run([sys.executable, "-m", "pumhil", *args], cwd=ROOT, env=env(),
                              capture_output=True, text=True, timeout=120).stdout

    b = run("budget", "--controller", "asmc")
    c = run("check", "--controller", "asmc")
    first = re.search(r"fix: (lower gains: [^\n;]*)", b).group(1)
    assert first in " ".join(c.split())  # check wraps its lines


def test_gains_set_one_by_one_are_the_gains_checked():
    # Y at 60 Hz is stable at 660 µs with k1 = k2 = ks = w_c; ks at 2.5 w_c is not
    even = ["controllers.feedback.bandwidth_hz.x=60", "controllers.feedback.bandwidth_hz.y=60"]
    w = 2 * math.pi * 60
    hot = even + [f"controllers.feedback.ks={{x: {w}, y: {2.5 * w}}}"]
    assert all(v.stable for v in _verdicts(load_stage(None, even), 200e-6))
    vs = _verdicts(load_stage(None, hot), 200e-6)
    assert vs[0].stable and not vs[1].stable
    wc, shape = budget.gain_shape(load_stage(None, hot), "y")
    assert wc == w and shape == (1.0, 1.0, 2.5)
    # the fix lowers ks with the bandwidth, keeping its ratio, and the same check passes it
    fix = budget.fixes(load_stage(None, hot), "asmc", vs, host_time_s=200e-6, **CLASSIC)[0]
    sets = re.findall(r"--set (\S+)", fix)
    assert [s.split("=")[0] for s in sets] == ["controllers.feedback.bandwidth_hz.y",
                                               "controllers.feedback.ks.y"]
    fixed = load_stage(None, hot + sets)
    assert budget.gain_shape(fixed, "y")[1] == pytest.approx((1.0, 1.0, 2.5))
    assert all(v.stable for v in _verdicts(fixed, 200e-6))
    lines = budget.describe(load_stage(None, hot), "asmc", vs, "classic CAN", host_time_s=200e-6)
    assert any("UNSTABLE: asmc axis Y" in ln and "k1, k2, ks = 1, 1, 2.5 w_c" in ln for ln in lines)
