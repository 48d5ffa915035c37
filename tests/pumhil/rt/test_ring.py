"""The shared-memory rings' names and clean-up across real processes: a ring is named after
the process that created it, removed by it (close, or at exit), and one left behind by a
SIGKILLed process is removed by the next ring created anywhere."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from procs import ROOT, env, pumhil, wait_for_line

from pumhil.rt.ring import SHM_DIR, ShmRing

pytestmark = [pytest.mark.skipif(not SHM_DIR.is_dir(), reason="no /dev/shm"),
              pytest.mark.usefixtures("no_leftover_processes")]

#: A process that creates a ring, prints its name, then exits or waits to be killed.
CREATOR = """
import sys, time
from pumhil.rt.ring import ShmRing
r = ShmRing.create(4, 1000, purpose="test")
r.push((1.0, 2.0, 3.0, 4.0))
print(r.name, flush=True)
if sys.argv[1] == "wait":
    time.sleep(60)
"""


def creator(mode: str) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen([sys.executable, "-c", CREATOR, mode], cwd=ROOT, env=env(),
                         stdout=subprocess.PIPE, text=True)
    return p, p.stdout.readline().strip()


def test_the_name_tells_the_run_and_close_removes_it():
    r = ShmRing.create(3, 8, purpose="records")
    pid, purpose, rand = r.name.split("-")[1:]
    assert r.name.startswith("pumhil-") and (int(pid), purpose) == (os.getpid(), "records")
    assert len(rand) == 8 and (SHM_DIR / r.name).exists()
    other = ShmRing.attach(r.name)
    other.close()                           # a reader's close leaves it
    assert (SHM_DIR / r.name).exists()
    r.close()
    assert not (SHM_DIR / r.name).exists()
    with pytest.raises(ValueError, match="purpose"):
        ShmRing.create(3, 8, purpose="no/slashes")


def test_a_creator_that_exits_without_closing_removes_it():
    p, name = creator("exit")
    assert p.wait(20) == 0
    p.stdout.close()
    assert name.startswith(f"pumhil-{p.pid}-test-")
    assert not (SHM_DIR / name).exists()


def test_a_sigkilled_creator_s_ring_is_removed_by_the_next_create():
    p, name = creator("wait")
    try:
        live = ShmRing.attach(name)
        assert live.pop_all().tolist() == [[1.0, 2.0, 3.0, 4.0]]
        ShmRing.create(2, 4).close()        # the creator is alive: its ring stays
        assert (SHM_DIR / name).exists()
        live.close()
    finally:
        p.kill()
        p.wait(10)
        p.stdout.close()
    assert (SHM_DIR / name).exists()        # SIGKILL: nothing ran in the creator
    ShmRing.create(2, 4).close()
    assert not (SHM_DIR / name).exists()


@pytest.mark.timeout(90)
def test_a_sigkilled_pumhil_run_leaves_no_shared_memory_behind(tmp_path):
    # 30 s of lockstep: the run cannot end on its own before the kill
    text = (ROOT / "configs" / "experiments" / "circle-10hz.yaml").read_text()
    experiment = tmp_path / "circle-30s.yaml"
    experiment.write_text(text.replace("duration_s: 4.0", "duration_s: 30.0"))
    out = tmp_path / "run"
    p = pumhil("run", str(experiment), "--sim", "--lockstep", "--no-dashboard", "--out",
               str(out))
    try:
        wait_for_line(p, "experiment t=")
        mine = sorted(n.name for n in SHM_DIR.glob(f"pumhil-{p.pid}-*"))
        snapshot = json.loads((out / "snapshot.json").read_text())["shm"]
        assert snapshot in mine
        assert sorted(n.split("-")[2] for n in mine) == ["records", "snapshot"]
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
        p.stdout.close()
        p.stderr.close()
    time.sleep(0.5)                         # the loop and the simulator follow their parent
    assert all((SHM_DIR / n).exists() for n in mine)
    ShmRing.create(2, 4).close()            # the next run's first ring
    assert not any((SHM_DIR / n).exists() for n in mine)
