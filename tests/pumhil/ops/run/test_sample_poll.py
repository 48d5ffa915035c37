"""loop.sample_poll resolved (pumhil/ops/run/execute.py): by default the loop busy-polls for
its TPDOs in lockstep only, where it has a CPU of its own and two more are left."""

from __future__ import annotations

import os

import pytest

from pumhil.config import load_stage
from pumhil.ops.run.execute import sample_poll


@pytest.mark.parametrize("cpus, sets, lockstep, expected", [
    ({0, 1, 2, 3}, [], False, False),                        # real time: never by default
    ({0, 1}, [], True, False),                               # lockstep on 2 CPUs: the writer's
    ({0, 1, 2}, [], True, True),                             # lockstep with two CPUs left
    ({0}, [], True, False),                                  # no CPU of its own
    ({0, 1, 2}, ["loop.realtime=false"], True, False),       # not SCHED_FIFO
    ({0}, ["loop.sample_poll=always"], True, True),
    ({0, 1, 2, 3}, ["loop.sample_poll=never"], False, False),
    ({0, 1, 2}, ["loop.cpu=0"], True, True),
    ({0, 1}, ["loop.sample_poll=always"], False, True),
])
def test_sample_poll_auto_on_off(monkeypatch, cpus, sets, lockstep, expected):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: cpus)
    assert sample_poll(load_stage(None, sets).loop, lockstep) is expected


def test_a_bad_sample_poll_names_key_and_value():
    with pytest.raises(Exception) as e:
        load_stage(None, ["loop.sample_poll=sometimes"])
    assert "loop.sample_poll" in str(e.value) and "sometimes" in str(e.value)
