"""trace.log records who sent each frame, as python-can's ``is_rx``: the host's own frames
(SYNC, RPDOs, NMT) are transmitted (``T``), the drives' received (``R``), read back through
``can.LogReader`` (issue 14)."""

from __future__ import annotations

import can
from procs import FakeSocketcand

from pumhil.ops.recorder import TraceLogger
from pumhil.protocol.cobid import from_master

#: A cycle of the protocol as socketcand hands it over, and a foreign 29-bit frame.
FRAMES = (b"< frame 000 1702490000.000100 0100 >"                  # NMT start, all nodes
          b"< frame 080 1702490000.001000  >"                      # SYNC
          b"< frame 181 1702490000.001100 0100000037020000 >"      # TPDO1 x
          b"< frame 182 1702490000.001200 0200000037020000 >"      # TPDO1 y
          b"< frame 201 1702490000.001500 0F00E803 >"              # RPDO1 x
          b"< frame 202 1702490000.001600 0F001800 >"              # RPDO1 y
          b"< frame 081 1702490000.002000 1000000000000000 >"      # EMCY x
          b"< frame 701 1702490000.002100 05 >"                    # heartbeat x
          b"< frame 00000201 1702490000.002200 ff >")              # 29-bit: not the protocol's
HOST = {0x000, 0x080, 0x201, 0x202}


def test_the_host_s_frames_read_back_as_sent_and_the_drives_as_received(tmp_path):
    server = FakeSocketcand(FRAMES)
    trace = TraceLogger(server.kwargs(), tmp_path / "trace.log")
    trace.stop()
    msgs = list(can.LogReader(tmp_path / "trace.log"))
    assert len(msgs) == 9
    for m in msgs:
        host = m.arbitration_id in HOST and not m.is_extended_id
        assert m.is_rx is (not host), (hex(m.arbitration_id), m.is_rx)
    assert [m.is_rx for m in msgs] == [False, False, True, True, False, False, True, True, True]
    lines = (tmp_path / "trace.log").read_text().splitlines()
    assert lines[1] == "(1702490000.001000) vcan0 080# T"   # candump -L's direction field
    assert lines[2].endswith(" R")


def test_on_other_buses_the_direction_is_the_same(tmp_path):
    """The python-can path (SocketCAN): its own ``is_rx`` says the trace's socket received
    every frame; the trace writes the host's view, as on socketcand."""
    ch = f"trace-direction-{id(tmp_path)}"
    trace = TraceLogger({"interface": "virtual", "channel": ch}, tmp_path / "t.log")
    with can.Bus(interface="virtual", channel=ch) as other:
        for cid in (0x080, 0x181, 0x201, 0x701):
            other.send(can.Message(arbitration_id=cid, data=[1], is_extended_id=False))
        trace.stop()
    got = [(m.arbitration_id, m.is_rx) for m in can.LogReader(tmp_path / "t.log")]
    assert got == [(0x080, False), (0x181, True), (0x201, False), (0x701, True)]


def test_the_master_s_ids():
    assert all(from_master(i) for i in (0x000, 0x080, 0x201, 0x27F))
    assert not any(from_master(i) for i in (0x081, 0x181, 0x701, 0x280, 0x601, 0x7E5))
    assert not from_master(0x080, extended=True)
