"""The sample window (pumhil/rt/drives.py Drives.receive_samples): a TPDO that arrived while
the host was not running is on time; only a TPDO not there at the window's end is missing."""

from __future__ import annotations

import can
from can.interfaces.virtual import VirtualBus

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


def _recording(d: Drives) -> list[float | None]:
    """Wrap the Drives' receive: the timeout of every call, in order."""
    timeouts: list[float | None] = []
    recv = d._recv

    def recorded(timeout: float | None = None) -> can.Message | None:
        timeouts.append(timeout)
        return recv(timeout)

    d._recv = recorded
    return timeouts


def test_with_a_poll_the_window_reads_without_waiting_then_waits():
    d, drive = _drives("window-poll")
    try:
        timeouts = _recording(d)
        d.poll_ns = 3_000_000                   # polls the whole window: never a wait
        drive.send(_tpdo(1))
        assert d.receive_samples(_mono() + 2_000_000) is False
        assert len(timeouts) >= 2 and set(timeouts) == {0.0}
        timeouts.clear()
        d.poll_ns = 1_000_000                   # polls 1 ms of a 30 ms window, then waits
        drive.send(_tpdo(1))
        assert d.receive_samples(_mono() + 30_000_000) is False
        # reads without waiting, then waits, then the window's end takes what is queued
        first_wait = next(i for i, t in enumerate(timeouts) if t != 0.0)
        last_wait = max(i for i, t in enumerate(timeouts) if t != 0.0)
        assert first_wait >= 1 and all(t and t > 0.0 for t in timeouts[first_wait:last_wait + 1])
        timeouts.clear()
        d.poll_ns = 0                           # no poll: the first read waits
        drive.send(_tpdo(1))
        drive.send(_tpdo(2))
        assert d.receive_samples(_mono() + 2_000_000) is True
        assert timeouts[0] > 0.0 and d.fresh == [True, True]
    finally:
        drive.shutdown()
        d.bus.shutdown()


def test_with_a_poll_both_tpdos_end_the_window_at_once():
    d, drive = _drives("window-poll-both")
    try:
        d.poll_ns = 1_000_000
        drive.send(_tpdo(1))
        drive.send(_tpdo(2))
        t0 = _mono()
        assert d.receive_samples(t0 + 500_000_000) is True and d.fresh == [True, True]
        assert d.t_rx_ns[0] >= t0 and d.t_rx_ns[1] >= d.t_rx_ns[0]
    finally:
        drive.shutdown()
        d.bus.shutdown()


def _timed_tpdo(node: int, sample_us: int) -> can.Message:
    return can.Message(arbitration_id=0x180 + node, data=encode_tpdo(1000, 0x0237, sample_us),
                       is_extended_id=False)


def _late_pair_then_current(lockstep: bool, channel: str) -> Drives:
    """SYNC 1 answered at 1000 µs; SYNC 2's answers come only after SYNC 3 went out, just
    before SYNC 3's own (a simulator stalled past the window, a delay fault)."""
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    drive = can.Bus(interface="virtual", channel=channel)
    d = Drives(host, (1, 2), lockstep=lockstep)
    try:
        d.send_sync(1)
        drive.send(_timed_tpdo(1, 1000))
        drive.send(_timed_tpdo(2, 1000))
        assert d.receive_samples(_mono() + 50_000_000) is True
        d.send_sync(2)
        assert d.receive_samples(_mono() + 1_000_000) is False
        d.send_sync(3)
        for st in (2000, 3000):
            drive.send(_timed_tpdo(1, st))
            drive.send(_timed_tpdo(2, st))
        assert d.receive_samples(_mono() + 50_000_000) is True
        return d
    finally:
        drive.shutdown()
        host.shutdown()


def test_in_lockstep_a_late_answer_to_an_earlier_sync_is_not_this_cycle_s_sample():
    d = _late_pair_then_current(True, "window-lockstep-late")
    assert d.sample_us == [3000, 3000]
    assert d.late_tpdos == 2 and d.duplicate_tpdos == 0


def test_in_real_time_the_same_frames_are_taken_as_they_come():
    # real time has no SYNC count to judge by: the drain before each SYNC removes late ones
    d = _late_pair_then_current(False, "window-realtime-late")
    assert d.sample_us == [2000, 2000]
    assert d.late_tpdos == 0


def test_in_lockstep_the_same_sample_again_is_left_to_the_stale_check():
    host = can.Bus(interface="virtual", channel="window-lockstep-stale", receive_own_messages=False)
    drive = can.Bus(interface="virtual", channel="window-lockstep-stale")
    d = Drives(host, (1, 2), lockstep=True)
    try:
        for _ in range(2):
            d.send_sync(1)
            drive.send(_timed_tpdo(1, 1000))   # a frozen sample time: stale, not late
            drive.send(_timed_tpdo(2, 1000))
            assert d.receive_samples(_mono() + 50_000_000) is True
        assert d.late_tpdos == 0 and d.sample_us == [1000, 1000]
    finally:
        drive.shutdown()
        host.shutdown()


class _EchoingBus(VirtualBus):
    """python-can's virtual bus with unixcan's echo: answered once every frame queued before
    the request has been read (as the simulator's server answers it)."""

    def __init__(self, channel: str):
        super().__init__(channel=channel, receive_own_messages=False)
        self.echoed = 0
        self.asked = 0

    def request_echo(self) -> int:
        self.asked += 1
        return self.asked

    def recv(self, timeout: float | None = None) -> can.Message | None:
        m = super().recv(0)
        if m is not None:
            return m
        if self.asked != self.echoed:
            self.echoed = self.asked
            return None
        return super().recv(timeout)


def test_in_lockstep_the_echo_ends_the_window_of_a_tpdo_that_was_not_sent():
    host = _EchoingBus("window-echo")
    drive = can.Bus(interface="virtual", channel="window-echo")
    d = Drives(host, (1, 2), lockstep=True)
    try:
        d.send_sync(1)
        drive.send(_timed_tpdo(1, 1000))               # Y's TPDO lost
        # a 60 s window: only the echo's answer can end it now
        assert d.receive_samples(_mono() + 60_000_000_000) is False
        assert d.fresh == [True, False] and d.echo_windows == 1 and host.asked == 1
        d.send_sync(2)
        drive.send(_timed_tpdo(1, 2000))
        drive.send(_timed_tpdo(2, 2000))
        assert d.receive_samples(_mono() + 60_000_000_000) is True   # no echo asked
        assert host.asked == 1 and d.sample_us == [2000, 2000]
    finally:
        drive.shutdown()
        host.shutdown()
