"""pumhil.rt.parentlink: the parent's stop request and heartbeat as the loop reads them."""

from __future__ import annotations

import os
import signal
import threading
import time

from pumhil.rt.parentlink import Beater, ParentLink, StopWatch, await_go, encode_request
from pumhil.rt.safety import Reason


def test_nothing_to_stop_while_the_parent_beats():
    link = ParentLink.create(None)
    watch = StopWatch([None], link, timeout_s=0.25)
    assert watch.cause(time.monotonic_ns()) is None


def test_a_request_carries_the_reason_and_the_signal():
    link = ParentLink.create(None)
    link.request_stop(encode_request(Reason.OPERATOR, signal.SIGHUP))
    link.request_stop(encode_request(Reason.HOST_FAILURE))  # latched: the first one stays
    code, text = StopWatch([None], link, 0.25).cause(time.monotonic_ns())
    assert code == Reason.OPERATOR and "SIGHUP" in text


def test_a_silent_parent_stops_the_loop_after_its_timeout():
    link = ParentLink.create(None)
    watch = StopWatch([None], link, timeout_s=0.25)
    now = time.monotonic_ns()
    assert watch.cause(now + 200_000_000) is None
    code, text = watch.cause(now + 300_000_000)
    assert code == Reason.PARENT_LOST and "silent" in text


def test_a_parent_that_is_gone_is_seen_within_a_few_checks():
    link = ParentLink(ParentLink.create(None)._w, parent_pid=os.getpid() + 10_000_000)
    watch = StopWatch([None], link, timeout_s=10.0)
    causes = [watch.cause(time.monotonic_ns()) for _ in range(StopWatch.PPID_EVERY)]
    assert causes[-1] is not None and causes[-1][0] == Reason.PARENT_LOST
    assert "gone" in causes[-1][1]


def test_the_loops_own_signal_comes_first():
    link = ParentLink.create(None)
    link.request_stop(encode_request(Reason.HOST_FAILURE))
    code, text = StopWatch(["SIGTERM"], link, 0.25).cause(time.monotonic_ns())
    assert code == Reason.OPERATOR and "SIGTERM" in text


def test_the_beater_beats_only_while_the_main_thread_progresses():
    link = ParentLink.create(None)
    b = Beater(link, period_s=0.005, stall_s=0.05).start()
    try:
        time.sleep(0.03)
        assert link.beat_age_ns(time.monotonic_ns()) < 20_000_000  # beating
        time.sleep(0.15)  # no progress() for longer than stall_s: it stops beating
        assert link.beat_age_ns(time.monotonic_ns()) > 50_000_000
        b.progress()
        assert link.beat_age_ns(time.monotonic_ns()) < 5_000_000
    finally:
        b.stop()


def test_the_beater_passes_a_signal_on_from_the_wakeup_fd():
    r, w = os.pipe2(os.O_NONBLOCK)
    link = ParentLink.create(None)
    b = Beater(link, period_s=0.05, wakeup_fd=r, stop_code=int(Reason.OPERATOR)).start()
    try:
        os.write(w, bytes([signal.SIGINT]))
        end = time.monotonic() + 2
        while not link.stop_requested and time.monotonic() < end:
            time.sleep(0.001)
        code, text = StopWatch([None], link, 1.0).cause(time.monotonic_ns())
        assert code == Reason.OPERATOR and "SIGINT" in text
    finally:
        b.stop()
        os.close(r)
        os.close(w)


def test_the_loop_waits_for_the_go_and_then_goes_on():
    link = ParentLink.create(None)
    watch = StopWatch([None], link, timeout_s=60.0)
    waited = threading.Event()

    def parent() -> None:
        waited.wait(60)
        link.go()

    t = threading.Thread(target=parent)
    t.start()
    assert not link.go_given
    waited.set()
    assert await_go(watch) is None and link.go_given
    t.join()


def test_a_stop_before_the_go_ends_the_wait_with_its_cause():
    link = ParentLink.create(None)
    link.request_stop(encode_request(Reason.HOST_FAILURE))  # the CSV writer failed to start
    code, _ = await_go(StopWatch([None], link, timeout_s=60.0))
    assert code == Reason.HOST_FAILURE
    assert await_go(StopWatch(["SIGINT"], ParentLink.create(None), 60.0))[0] == Reason.OPERATOR


def test_a_stop_after_the_go_is_still_seen_before_the_bus_opens():
    link = ParentLink.create(None)
    link.go()
    link.request_stop(encode_request(Reason.OPERATOR, signal.SIGINT))
    assert await_go(StopWatch([None], link, timeout_s=60.0))[0] == Reason.OPERATOR


def test_without_a_parent_link_nothing_is_awaited():
    assert await_go(StopWatch([None], None, timeout_s=0.25)) is None


def test_before_the_go_a_silent_parent_is_given_longer_than_its_timeout(monkeypatch):
    from pumhil.rt import parentlink

    link = ParentLink.create(None)
    watch = StopWatch([None], link, timeout_s=0.01)
    link._w[1] -= 1_000_000_000           # the parent's last beat 1 s ago: 100x its timeout
    assert watch.cause(time.monotonic_ns())[0] == Reason.PARENT_LOST   # in the cycles: lost
    link.go()
    assert await_go(watch) is None                                      # before the go: waited
    link._w[2] = 0
    monkeypatch.setattr(parentlink, "GO_SILENCE_S", 0.5)
    code, text = await_go(watch)                                        # silent past the allowance
    assert code == Reason.PARENT_LOST and "silent for 1" in text
