"""A stop signal around a spawn is never lost (pumhil/ops/run/signals.py, rt/osrt.py): the
main thread blocks the stop signals and ignores them while a child process starts; a helper
thread that does not block them would take such a signal and drop it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(60)

_SCRIPT = """
import json, os, signal, sys, threading
from pumhil.ops.run.signals import StopSignals
from pumhil.rt.osrt import start_without_stop_signals
sig = StopSignals().install()
sig.arm()
ev = threading.Event()
helper = threading.Thread(target=ev.wait, daemon=True)
start_without_stop_signals(helper) if sys.argv[1] == "blocked" else helper.start()
with sig.spawning():
    os.kill(os.getpid(), signal.SIGINT)  # to the process: any thread that does not block it
ev.set()
print(json.dumps(sig.received))
"""


def _received(mode: str) -> list[int]:
    r = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True,
                       timeout=30, check=True)
    return json.loads(r.stdout)


def test_a_signal_during_a_spawn_reaches_the_handler_after_it():
    assert _received("blocked") == [2]


def test_a_helper_thread_that_does_not_block_the_signals_would_drop_it():
    """Why the helpers block them: the kernel hands the signal to the one thread that does
    not block it, whose disposition is to ignore."""
    assert _received("plain") == []
