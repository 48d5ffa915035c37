"""Drives.send_rpdos on a bus that takes several frames in one write (``send_batch``): the
same frames as two sends, and a failed batch counted as the two frames it held."""

from __future__ import annotations

import errno

import can
import pytest

from pumhil.rt.drives import BusLost, Drives


class BatchBus(can.BusABC):
    """A bus that records what it is given; ``fail``: how many calls raise ENOBUFS."""

    def __init__(self, fail: int = 0):
        self.sent: list[tuple[str, list[tuple[int, bytes]]]] = []
        self.fail = fail
        super().__init__(channel="batch")

    def _take(self, how: str, msgs: list[can.Message]) -> None:
        if self.fail:
            self.fail -= 1
            raise can.CanOperationError("Failed to transmit: No buffer space available",
                                        errno.ENOBUFS)
        self.sent.append((how, [(m.arbitration_id, bytes(m.data)) for m in msgs]))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._take("send", [msg])

    def send_batch(self, msgs, timeout: float | None = None) -> None:
        self._take("batch", list(msgs))

    def _recv_internal(self, timeout):
        return None, False


class PlainBus(BatchBus):
    send_batch = None  # type: ignore[assignment]  # a bus without it: python-can's send


def test_both_rpdos_go_in_one_batch_with_the_bytes_of_two_sends():
    bus, plain = BatchBus(), PlainBus()
    d, p = Drives(bus, (1, 2)), Drives(plain, (1, 2))
    d.send_rpdos(0x0F, 1.5, 0x0F, -2.25)
    p.send_rpdos(0x0F, 1.5, 0x0F, -2.25)
    assert [h for h, _ in bus.sent] == ["batch"] and [h for h, _ in plain.sent] == ["send"] * 2
    assert bus.sent[0][1] == [f for _, fs in plain.sent for f in fs]
    assert bus.sent[0][1][0][0] == 0x201 and bus.sent[0][1][1][0] == 0x202  # X first
    assert d.frames_sent == p.frames_sent == 2 and d.bits_sent == p.bits_sent


def test_a_failed_batch_drops_both_frames_then_the_bus_is_lost():
    bus = BatchBus(fail=3)
    d = Drives(bus, (1, 2), transient_send_errors=2)
    d.send_rpdos(0x0F, 0.0, 0x0F, 0.0)
    d.send_rpdos(0x0F, 0.0, 0x0F, 0.0)
    assert (d.frames_dropped, d.send_errors, d.frames_sent) == (4, 2, 0)
    with pytest.raises(BusLost, match="No buffer space"):
        d.send_rpdos(0x0F, 0.0, 0x0F, 0.0)
