"""pumhil.ops.faultbus: python-can's errors on cue, and how pumhil.rt.drives takes them."""

from __future__ import annotations

import errno
import time

import can
import pytest

from pumhil.ops.faultbus import HostFaultError, parse_host_faults, wrap_bus_kwargs
from pumhil.rt.drives import BusLost, Drives, open_bus, transient_send_error


def fault_bus(faults: str, channel: str = "fb-test"):
    return open_bus(wrap_bus_kwargs({"interface": "virtual", "channel": channel}, [faults]))


def msg(cid: int = 0x080) -> can.Message:
    return can.Message(arbitration_id=cid, data=b"\x01", is_extended_id=False)


def test_registered_as_a_python_can_interface():
    open_bus({"interface": "virtual", "channel": "x"}).shutdown()  # registers if needed
    assert "faultbus" in can.VALID_INTERFACES
    b = can.Bus(interface="faultbus", inner_interface="virtual", channel="fb-reg",
                faults="send_error:after=1")
    try:
        with pytest.raises(can.CanOperationError):
            b.send(msg())
    finally:
        b.shutdown()


def test_enobufs_is_what_socketcan_raises():
    b = fault_bus("send_error:after=3,count=2")
    peer = can.Bus(interface="virtual", channel="fb-test")
    try:
        b.send(msg())
        b.send(msg())
        for _ in range(2):
            with pytest.raises(can.CanOperationError) as exc:
                b.send(msg())
            assert exc.value.error_code == errno.ENOBUFS
            assert "No buffer space available" in str(exc.value)
            assert transient_send_error(exc.value)
        b.send(msg())
        got = [peer.recv(0.1) for _ in range(3)]
        assert all(m is not None for m in got)
        assert b.injected == 2
    finally:
        b.shutdown()
        peer.shutdown()


@pytest.mark.parametrize("error, cls, transient", [
    ("enetdown", can.CanOperationError, False),
    ("timeout", can.CanTimeoutError, True),
    ("error", can.CanError, False),
    ("oserror", ConnectionResetError, False),
])
def test_other_errors(error, cls, transient):
    b = fault_bus(f"send_error:after=1,error={error}")
    try:
        with pytest.raises(cls) as exc:
            b.send(msg())
        assert transient_send_error(exc.value) is transient
    finally:
        b.shutdown()


def test_frame_selection_and_recv_errors():
    b = fault_bus("send_error:after=1,frame=rpdo;recv_error:after=2")
    try:
        b.send(msg(0x080))                   # SYNC: not selected
        with pytest.raises(can.CanOperationError):
            b.send(msg(0x201))
        assert b.recv(0.0) is None
        with pytest.raises(can.CanOperationError):
            b.recv(0.0)
    finally:
        b.shutdown()


def test_probability_is_seeded():
    def run():
        b = fault_bus("send_error:p=0.1")
        n = 0
        for _ in range(500):
            try:
                b.send(msg())
            except can.CanOperationError:
                n += 1
        b.shutdown()
        return n

    a = run()
    assert a == run() and 20 < a < 90


@pytest.mark.parametrize("text, fragment", [
    ("send_eror:after=1", "did you mean 'send_error'"),
    ("send_error:aftr=1", "did you mean 'after'"),
    ("send_error:count=2", "needs at="),
    ("send_error:after=0", "integer >= 1"),
    ("send_error:p=2", "probability"),
    ("send_error:after=1,error=boom", "one of enobufs"),
    ("recv_error:after=1,frame=rpdo", "sends only"),
    ("stall:after=1", "ms= is required"),
    ("stall:after=1,ms=0", "milliseconds > 0"),
    ("send_error:after=1,ms=5", "for stall only"),
])
def test_bad_specs(text, fragment):
    with pytest.raises(HostFaultError, match=fragment):
        parse_host_faults(text)


def test_drives_drop_a_frame_on_a_transient_error_and_give_up_after_the_limit():
    b = fault_bus("send_error:after=4,count=3")
    d = Drives(b, (1, 2), transient_send_errors=3)
    try:
        d.send_sync(1)
        d.send_rpdos(0x0F, 0.0, 0x0F, 0.0)
        d.send_sync(2)                      # 4th send: dropped
        d.send_rpdos(0x0F, 0.0, 0x0F, 0.0)  # 5th, 6th: dropped
        d.send_sync(3)                      # sent: the run of errors ends
        assert (d.frames_dropped, d.send_errors, d.frames_sent) == (3, 3, 4)
    finally:
        b.shutdown()
    b = fault_bus("send_error:after=1,count=10", channel="fb-2")
    d = Drives(b, (1, 2), transient_send_errors=3)
    try:
        for _ in range(3):
            d.send_sync(1)
        with pytest.raises(BusLost, match="No buffer space"):
            d.send_sync(1)
    finally:
        b.shutdown()
    b = fault_bus("send_error:after=1,error=enetdown", channel="fb-3")
    d = Drives(b, (1, 2), transient_send_errors=3)
    try:
        with pytest.raises(BusLost):   # not transient: lost at once
            d.send_sync(1)
    finally:
        b.shutdown()


def test_a_stall_blocks_the_matching_send_then_sends_it():
    b = fault_bus("stall:after=2,ms=30,frame=sync", channel="fb-stall")
    peer = can.Bus(interface="virtual", channel="fb-stall")
    try:
        took = []
        # after=2: the first SYNC from the 2nd send on (the 2nd is an RPDO, not selected)
        for cid in (0x080, 0x201, 0x080, 0x080):
            t0 = time.monotonic()
            b.send(msg(cid))
            took.append(time.monotonic() - t0)
        assert took[2] >= 0.030
        assert [peer.recv(0.1).arbitration_id for _ in range(4)] == [0x080, 0x201, 0x080, 0x080]
        assert b.injected == 1
    finally:
        b.shutdown()
        peer.shutdown()
