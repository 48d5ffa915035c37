"""The sample window (pumhil/rt/drives.py Drives.receive_samples): a TPDO that arrived while
the host was not running is on time; only a TPDO not there at the window's end is missing."""

from __future__ import annotations

import can

from pumhil.protocol.codec import encode_tpdo
from pumhil.rt.drives import Drives, _mono


def _tpdo(node: int) -> can.Message:
    return can.Message(arbitration_id=0x180 + node, data=encode_tpdo(1000, 0x0237, 1),
                       is_extended_id=False)


def _drives(channel: str) -> tuple[Drives, can.BusABC]:
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    return Drives(host, (1, 2)), can.Bus(interface="virtual", channel=channel)


def test_tpdos_queued_before_a_window_that_has_already_ended_are_fresh():
    d, drive = _drives("window-late-host")
    try:
        drive.send(_tpdo(1))
        drive.send(_tpdo(2))
        # the host was preempted after its SYNC: the window ended before it looked
        assert d.receive_samples(_mono() - 1_000_000) is True
        assert d.fresh == [True, True]
    finally:
        drive.shutdown()
        d.bus.shutdown()


def test_a_tpdo_not_there_at_the_window_s_end_is_missing():
    d, drive = _drives("window-missing")
    try:
        drive.send(_tpdo(1))  # axis y never answers
        assert d.receive_samples(_mono() + 2_000_000) is False
        assert d.fresh == [True, False]
    finally:
        drive.shutdown()
        d.bus.shutdown()
