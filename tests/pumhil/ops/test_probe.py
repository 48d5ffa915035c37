"""pumhil/ops/probe.py, the bus probe of check and accept, against a fake bus in-process: what
it hears, which NMT commands it sends (and puts back), and that it never sends an RPDO."""

from __future__ import annotations

import time
from collections import deque

import can
import pytest

from pumhil.ops import probe
from pumhil.protocol.codec import encode_tpdo
from pumhil.protocol.definitions import NmtCommand, NmtState


class FakeBus:
    """Queued frames to receive; every sent frame kept. Drives answer a SYNC with their TPDO1
    (``answers``: node -> counts); from the ``fail_after``-th send on, sends fail."""

    def __init__(self, frames=(), answers=None, fail_after=None):
        self.queue = deque(frames)
        self.sent: list[tuple[int, bytes]] = []
        self.answers = answers or {}
        self.fail_after = fail_after

    def send(self, msg: can.Message) -> None:
        if self.fail_after is not None and len(self.sent) >= self.fail_after:
            raise can.CanOperationError("send failed")
        self.sent.append((msg.arbitration_id, bytes(msg.data)))
        if msg.arbitration_id == 0x080:
            for node, counts in self.answers.items():
                self.queue.append(frame(0x180 + node, encode_tpdo(counts, 0x0240, 7)))

    def recv(self, timeout=None):
        if self.queue:
            return self.queue.popleft()
        time.sleep(min(timeout or 0.0, 0.001))
        return None


def frame(arb: int, data: bytes = b"", **kw) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False, **kw)


def heartbeat(node: int, state: int = NmtState.PRE_OPERATIONAL) -> can.Message:
    return frame(0x700 + node, bytes([state]))


def test_a_listen_files_heartbeats_and_counts_the_rest():
    bus = FakeBus([heartbeat(1), heartbeat(2, NmtState.OPERATIONAL), frame(0x080, b"\x01"),
                   frame(0x181, bytes(8)), can.Message(arbitration_id=0x123456, is_extended_id=True),
                   frame(0x000, b"\x01\x00"), frame(0x701, b"\x05\x00"), frame(0x780),
                   can.Message(is_error_frame=True)])
    heard = probe.listen(bus, 0.05)
    assert set(heard.heartbeats) == {1, 2}
    assert [s for _, s in heard.heartbeats[2]] == [NmtState.OPERATIONAL]
    assert heard.error_frames == 1
    # a heartbeat of two bytes is no heartbeat; 0x780 is no protocol id
    assert heard.other_frames == {"SYNC": 1, "TPDO1": 1, "extended": 1, "NMT": 1, "HEARTBEAT": 1,
                                  "0x780": 1}


def test_a_listen_ends_early_once_each_node_sent_enough_for_a_period():
    n = probe.BEATS_FOR_PERIOD
    bus = FakeBus([heartbeat(k) for _ in range(n) for k in (1, 2)] + [heartbeat(3)])
    heard = probe.listen(bus, 5.0, enough=(1, 2))
    assert len(bus.queue) == 1  # node 3's heartbeat: never received, the listen had ended
    assert len(heard.heartbeats[1]) == len(heard.heartbeats[2]) == n and 3 not in heard.heartbeats
    assert probe.listen(FakeBus([heartbeat(1)] * n), 0.05).heartbeats[1]  # no early out: all


def test_the_heartbeat_period_is_the_median_interval():
    assert probe.heartbeat_period_s([(0.0, 5), (0.1, 5), (0.2, 5)]) is None
    # one beat 186 ms late (a stalled machine): the median of three intervals is the period
    assert probe.heartbeat_period_s([(0.0, 5), (0.286, 5), (0.3, 5), (0.4, 5)]) == pytest.approx(0.1)
    assert probe.heartbeat_period_s([(0.0, 5), (0.1, 5), (0.3, 5), (0.4, 5)]) == pytest.approx(0.1)
    assert probe.nmt_name(NmtState.PRE_OPERATIONAL) == "pre_operational"
    assert probe.nmt_name(0x42) == "0x42" and probe.nmt_name(0x42, "?") == "?"


def test_nodes_are_started_for_a_reading_and_put_back_as_they_were():
    bus = FakeBus()
    failed: list = []
    states = {1: NmtState.PRE_OPERATIONAL, 2: NmtState.OPERATIONAL, 3: NmtState.STOPPED}
    with pytest.raises(RuntimeError), probe.operational(bus, states, failed):
        assert bus.sent == [(0x000, bytes([NmtCommand.START, 1])), (0x000, bytes([NmtCommand.START, 3]))]
        raise RuntimeError("whatever happens in between")
    assert bus.sent[2:] == [(0x000, bytes([NmtCommand.ENTER_PRE_OPERATIONAL, 1])),
                            (0x000, bytes([NmtCommand.STOP, 3]))]
    assert failed == []


def test_a_node_that_cannot_be_put_back_is_named():
    bus = FakeBus(fail_after=1)
    failed: list = []
    with probe.operational(bus, {4: NmtState.STOPPED}, failed):
        pass
    assert failed == [(4, NmtCommand.STOP)]


def test_a_sync_round_takes_each_wanted_nodes_tpdo_and_never_sends_an_rpdo():
    bus = FakeBus(answers={1: 100, 2: -5, 3: 7})
    got = probe.sync_round(bus, [1, 2], counter=9, window_s=0.5)
    assert got == {1: (100, 0x0240, 7), 2: (-5, 0x0240, 7)}
    assert bus.sent == [(0x080, b"\x09")]  # one SYNC, nothing else: never an RPDO
    malformed = FakeBus([frame(0x181, b"\x00")], answers={1: 3})
    assert probe.sync_round(malformed, [1], counter=1, window_s=0.5) == {1: (3, 0x0240, 7)}
    assert probe.sync_round(FakeBus(), [1], counter=1, window_s=0.05) == {}
