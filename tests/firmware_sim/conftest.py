"""Fixtures for the simulator's process tests (helpers in fwsim_support.py).

Every process started here is stopped with SIGTERM at teardown, and the fixture asserts it
exited cleanly (code 0), left no child process behind and no longer listens on its port.
"""

from __future__ import annotations

import pytest
from fwsim_support import SimProcess, _pid_alive, port_listening, use_virtual_clock


@pytest.fixture
def sim_factory():
    """``start(*args, hub=True, wait_ready=True) -> SimProcess``; teardown checks the exit."""
    procs: list[SimProcess] = []

    def start(*args: str, hub: bool = True, wait_ready: bool = True) -> SimProcess:
        p = SimProcess(list(args), hub=hub, wait_ready=wait_ready)
        procs.append(p)
        return p

    yield start
    problems = []
    for p in procs:
        if p.returncode is None and p.proc.poll() is None:
            kids = p.children()
            rc = p.stop()
            if rc != 0:
                problems.append(f"pid {p.pid} exited with {rc}: {p.stderr_text()[-2000:]}")
            left = [k for k in kids if _pid_alive(k)]
            if left:
                problems.append(f"pid {p.pid} left child processes {left}")
        elif p.returncode is None:
            p.stop()
        if p.port is not None and port_listening(p.host, p.port):
            problems.append(f"port {p.port} still listening after pid {p.pid} exited")
        if p.proc.poll() is None:
            p.proc.kill()
            problems.append(f"pid {p.pid} still running")
    assert not problems, "; ".join(problems)


@pytest.fixture
def sim(sim_factory):
    """A real-time simulator with default nodes (x = 1, y = 2)."""
    return sim_factory()


@pytest.fixture
def sim_yaml(tmp_path):
    """Write a sim.yaml from a dict (merged over the defaults by the simulator's own loader)."""
    import yaml

    def write(data: dict, name: str = "sim.yaml") -> str:
        p = tmp_path / name
        p.write_text(yaml.safe_dump(data))
        return str(p)

    return write


@pytest.fixture
def vclock(monkeypatch):
    """The in-process simulator on a virtual clock (fwsim_support.use_virtual_clock)."""
    return use_virtual_clock(monkeypatch)
