"""Whole runs with the simulated drives on the kernel's vcan0 (``--sim --sim-bus socketcan``):
the loop, the simulator and trace.log each on a SocketCAN socket of their own, can-utils'
candump on another.

Inside the guest of tools/vcan-uml (the kernel here has no CAN): lockstep only, behaviour
only."""

from __future__ import annotations

import pytest
from socketcan_support import GUEST, ON_VCAN0, Candump, assert_stop_sequence, metrics, read_log, run

pytestmark = [pytest.mark.socketcan, pytest.mark.timeout(400),
              pytest.mark.usefixtures("no_leftover_processes")]

TRACKING = (("x", "rms_um"), ("x", "max_um"), ("y", "rms_um"), ("y", "max_um"), ("ae_um",))
#: records.csv columns of the wall clock (as tests/pumhil/ops/run/test_lockstep_determinism.py)
WALL_COLUMNS = {"t_deadline_ns", "t_sync_ns", "t_tpdo_x_ns", "t_tpdo_y_ns", "t_ctrl_ns",
                "t_rpdo_ns", "lateness_us", "host_us", "overrun"}


def _records(folder) -> list[dict[str, str]]:
    """records.csv's rows without the wall-clock columns, as written (text)."""
    import csv

    with open(folder / "records.csv", newline="") as f:
        return [{k: v for k, v in row.items() if k not in WALL_COLUMNS}
                for row in csv.DictReader(f)]


def assert_same_records(a: list[dict[str, str]], b: list[dict[str, str]]) -> None:
    """Row for row; the first row that differs is named with its differing columns."""
    for ra, rb in zip(a, b):
        diff = {k: (ra[k], rb[k]) for k in ra if ra[k] != rb.get(k)}
        assert not diff, f"cycle {ra.get('cycle')}: {diff}"
    assert len(a) == len(b)


def _tracking(m: dict) -> dict:
    out = {}
    for path in TRACKING:
        v = m
        for k in path:
            v = v[k]
        out[".".join(path)] = v
    return out


@pytest.mark.parametrize("controller", ["pid", "smc_eso", "asmc"])
def test_a_lockstep_run_on_vcan0_equals_the_userspace_bus(tmp_path, controller):
    """The 10 Hz circle's first 2.5 s (its lead-in, and 0.5 s of its evaluation window) with
    each controller over vcan0, then over the userspace bus: the same records, cycle for cycle
    and digit for digit, and the same eq (33) metrics
    (lockstep: the plant advances one period per SYNC, whatever carries the frames).
    metrics.json sums the errors batch by batch as the CSV writer drains the ring, and the
    batches follow the wall clock: its last bit may differ (relative 1e-16) where the records
    do not."""
    code, err = run(tmp_path / "vcan0", "circle-10hz", "--controller", controller,
                    "--duration", "2.5", *ON_VCAN0, *GUEST)
    assert code == 0, err
    code, err = run(tmp_path / "hub", "circle-10hz", "--controller", controller, "--sim",
                    "--duration", "2.5", *GUEST)
    assert code == 0, err
    on_vcan, on_hub = metrics(tmp_path / "vcan0"), metrics(tmp_path / "hub")
    assert "interface=socketcan channel=vcan0" in (tmp_path / "vcan0" / "sim.log").read_text()
    assert on_vcan["timing"]["cycles"] == on_hub["timing"]["cycles"] > 2500
    assert on_vcan["records"]["dropped"] == 0 and on_vcan["bus"]["errors"] == 0
    assert all(v is not None for v in _tracking(on_vcan).values())
    assert_same_records(_records(tmp_path / "vcan0"), _records(tmp_path / "hub"))
    assert _tracking(on_vcan) == pytest.approx(_tracking(on_hub), rel=1e-12, abs=0)


def test_candump_sees_frame_by_frame_what_trace_log_holds(tmp_path):
    """can-utils' candump -L on vcan0 and pumhil's trace.log (a second SocketCAN socket of
    pumhil run) hold the same frames in the same order with the same kernel time stamps,
    from the trace's first frame to its last; and the run ends on the wire with its stop
    sequence. With --gw the same frames cross can-gw to vcan1."""
    dump = Candump(tmp_path / "candump.log")
    far = Candump(tmp_path / "candump-vcan1.log", "vcan1")
    code, err = run(tmp_path / "run", "circle-10hz", "--duration", "2.5", *ON_VCAN0, *GUEST)
    wire, beyond = dump.stop(), far.stop()
    assert code == 0, err
    trace = read_log(tmp_path / "run" / "trace.log")
    syncs = sum(1 for f in trace if f.can_id == 0x080)
    assert syncs == metrics(tmp_path / "run")["timing"]["cycles"]
    # candump prints the kernel's time stamp in µs; python-can's float rounds it to ±1 µs
    first = next(i for i, f in enumerate(wire) if abs(f.t - trace[0].t) < 2e-6
                 and (f.can_id, f.data) == (trace[0].can_id, trace[0].data))
    seen = wire[first:first + len(trace)]
    assert [(f.can_id, f.data) for f in seen] == [(f.can_id, f.data) for f in trace]
    assert max(abs(a.t - b.t) for a, b in zip(seen, trace)) < 2e-6
    assert_stop_sequence(wire)
    routed = [(f.can_id, f.data) for f in beyond]
    assert routed == [(f.can_id, f.data) for f in wire], "can-gw vcan0 -> vcan1 lost or added frames"
