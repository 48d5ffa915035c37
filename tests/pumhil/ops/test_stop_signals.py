"""A stop signal around a spawn is never lost (pumhil/ops/run/signals.py StopSignals.spawning):
the main thread blocks the stop signals while a child process starts, and the child inherits
them blocked; nothing ever sets them to be ignored, so a signal that another thread takes
(numpy's OpenBLAS threads, a helper without the block) still reaches the run's handler."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(60)

_SCRIPT = """
import json, os, signal, subprocess, sys, threading, time
import numpy  # its threads, which do not block the stop signals
from pumhil.ops.run.signals import StopSignals
from pumhil.rt.osrt import start_without_stop_signals
sig = StopSignals().install()
sig.arm()
ev = threading.Event()
helpers = [threading.Thread(target=ev.wait, daemon=True) for _ in range(4)]
for t in helpers:
    start_without_stop_signals(t) if sys.argv[1] == "blocked" else t.start()
with sig.spawning():
    child = subprocess.run(["grep", "SigBlk", "/proc/self/status"], capture_output=True,
                           text=True).stdout.split()[1]
    os.kill(os.getpid(), signal.SIGINT)  # to the process: any thread that does not block it
# another thread takes it when the kernel next runs that thread (on a loaded machine, later
# than this one gets here): wait for the handler, long enough for any load, not for ever
end = time.monotonic() + 10.0
while not sig.received and time.monotonic() < end:
    time.sleep(0.001)
ev.set()
print(json.dumps({"received": sig.received, "child_blocked": int(child, 16)}))
"""


def _run(mode: str) -> dict:
    r = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True,
                       timeout=30, check=True)
    return json.loads(r.stdout)


@pytest.mark.parametrize("mode", ["blocked", "plain"])
def test_a_signal_during_a_spawn_reaches_the_handler_whichever_thread_takes_it(mode):
    for _ in range(12):  # which thread the kernel picks varies: every try must get it (a
        # disposition set to ignore lost 10-30 % of them, numpy's threads taking them)
        assert _run(mode)["received"] == [2]


def test_a_child_started_in_the_spawn_window_inherits_the_stop_signals_blocked():
    import signal

    mask = _run("blocked")["child_blocked"]
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
        assert mask >> (sig - 1) & 1, (sig, hex(mask))
