"""The safety supervisor, pure: every reason trips with its text, time and exit code."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pumhil.config import Limits, SafetyConfig
from pumhil.rt.safety import Reason, Supervisor

T = 1_000_000  # 1 ms in ns


def sup(**limits) -> Supervisor:
    return Supervisor(Limits(**limits), SafetyConfig(), 0.001)


def armed(**limits) -> Supervisor:
    s = sup(**limits)
    s.arm(0)
    return s


def motion(s, q=(0.0, 0.0), v=(0.0, 0.0), dq=(0.0, 0.0), ref=(None, None), periods=1.0, t=5):
    return s.check_motion(t, q[0], q[1], v[0], v[1], dq[0], dq[1], periods, ref[0], ref[1])


def test_nothing_trips_inside_every_limit():
    s = armed()
    assert motion(s, q=(1.0, -1.0), v=(50.0, -50.0), dq=(0.05, -0.05), ref=(1.0001, -1.0001)) is None
    assert s.check_samples(1, True, True) is None
    assert s.check_status(1, 0, 0x0237, True) is None
    assert s.on_cycle(1, False) is None
    assert s.check_heartbeats(1) is None
    assert s.trip is None and s.limit_command(1, 1.0, -1.0, 0.001) == (1.0, -1.0)


def test_soft_stroke_names_axis_position_and_time():
    s = armed()
    trip = motion(s, q=(0.0, -9.6), t=42)
    assert trip.reason is Reason.SOFT_LIMIT and trip.axis == "y" and trip.t_ns == 42
    assert "-9.6" in trip.text and "9.5" in trip.text
    assert trip.exit_code == 3 and s.tripped


def test_stopping_distance_trips_before_the_soft_limit():
    s = armed()  # braking 2000 mm/s^2: at 80 mm/s the stop takes 1.6 mm
    trip = motion(s, q=(8.0, 0.0), v=(80.0, 0.0))
    assert trip.reason is Reason.STOPPING_DISTANCE and trip.axis == "x"
    assert trip.value == pytest.approx(8.0 + 80.0 ** 2 / 4000.0)
    # the same speed away from the limit is fine
    assert motion(armed(), q=(8.0, 0.0), v=(-80.0, 0.0)) is None


def test_velocity_limit():
    trip = motion(armed(), v=(0.0, 101.0))
    assert trip.reason is Reason.VELOCITY and trip.axis == "y"


def test_following_error_only_with_a_reference():
    s = armed()
    assert motion(s, q=(0.5, 0.0)) is None  # no reference: not tracking (ramp-down)
    trip = motion(s, q=(0.5, 0.0), ref=(0.25, 0.0))
    assert trip.reason is Reason.FOLLOWING_ERROR and "+250.0 um" in trip.text


def test_encoder_jump_scaled_by_the_periods_elapsed():
    s = armed()
    assert motion(s, dq=(0.9, 0.0), periods=2.0) is None   # 0.45 mm per period: plausible
    trip = motion(s, dq=(0.6, 0.0), periods=1.0)
    assert trip.reason is Reason.ENCODER_JUMP and trip.axis == "x"


def test_missing_samples_trip_after_the_limit_and_reset_on_a_fresh_one():
    s = armed()
    assert s.check_samples(1, False, True) is None
    assert s.check_samples(2, False, True) is None
    assert s.check_samples(3, True, True) is None  # fresh again: the count restarts
    assert s.check_samples(4, False, True) is None
    assert s.check_samples(5, False, True) is None
    trip = s.check_samples(6, False, True)
    assert trip.reason is Reason.MISSING_SAMPLES and trip.axis == "x" and trip.exit_code == 4


def test_stale_samples_sample_time_not_advancing():
    s = armed()
    for t in range(2):
        assert s.check_samples(t, True, False, False, True) is None
    trip = s.check_samples(3, True, False, False, True)
    assert trip.reason is Reason.STALE_SAMPLES and trip.axis == "y" and trip.exit_code == 4


@pytest.mark.parametrize("sw, fragment", [
    (0x0208, "fault"),
    (0x0308, "command watchdog"),
    (0x4A08 | 0x0800, "limit switch"),
    (0x0237 | 0x0800 | 0x4000, "limit switch active"),
    (0x0233, "left operation enabled"),
])
def test_drive_status(sw, fragment):
    s = armed()
    trip = s.check_status(7, 1, sw, True)
    assert trip.reason is Reason.DRIVE_FAULT and trip.axis == "y" and fragment in trip.text
    assert f"0x{sw:04X}" in trip.text and trip.exit_code == 3


def test_status_ignored_before_arming():
    assert sup().check_status(1, 0, 0x0208, True) is None


def test_emcy_trips_once_armed_and_error_reset_never_does():
    s = sup()
    assert s.on_emcy(1, 0, 0x8250, 0x11, 5000) is None  # before arming: noted only
    assert s.events and "0x8250" in s.events[0][1]
    s.arm(2)
    assert s.on_emcy(3, 0, 0x0000) is None
    trip = s.on_emcy(4, 1, 0xFF01, 0x81, 99000)
    assert trip.reason is Reason.EMCY and trip.axis == "y"
    assert "positive_limit_switch" in trip.text and trip.exit_code == 3


def test_heartbeat_loss_after_three_periods():
    s = sup()
    s.on_heartbeat(0, 0, 0x05)
    s.on_heartbeat(0, 1, 0x05)
    s.arm(0)
    assert s.check_heartbeats(int(0.29e9)) is None
    s.on_heartbeat(int(0.29e9), 0, 0x05)
    trip = s.check_heartbeats(int(0.31e9))
    assert trip.reason is Reason.HEARTBEAT_LOSS and trip.axis == "y" and trip.exit_code == 4


def test_heartbeat_reporting_a_reset_node():
    s = armed()
    trip = s.on_heartbeat(10, 0, 0x00)
    assert trip.reason is Reason.NODE_STATE and "boot-up" in trip.text and trip.exit_code == 4


def test_overruns_more_than_the_limit_consecutive():
    s = armed()
    for t in range(5):
        assert s.on_cycle(t, True) is None
    assert s.on_cycle(5, False) is None  # an on-time cycle resets the run
    for t in range(5):
        assert s.on_cycle(t, True) is None
    trip = s.on_cycle(9, True)
    assert trip.reason is Reason.OVERRUNS and trip.exit_code == 3


def test_command_saturation_and_slew():
    s = armed(command_v=5.0, slew_v_per_s=1000.0)  # 1 V per ms
    assert s.limit_command(1, 20.0, -20.0, 0.001) == (1.0, -1.0)
    assert s.limit_command(2, 20.0, -20.0, 0.001) == (2.0, -2.0)
    for _ in range(10):
        u = s.limit_command(3, 20.0, -20.0, 0.001)
    assert u == (5.0, -5.0)
    assert s.limit_command(4, 4.5, -4.5, 0.001) == (4.5, -4.5)


def test_non_finite_command_trips_and_zeroes():
    s = armed()
    assert s.limit_command(1, math.nan, 0.0, 0.001) == (0.0, 0.0)
    assert s.trip.reason is Reason.COMMAND and s.trip.exit_code == 3


def test_first_trip_latches_and_commands_are_zero_after():
    s = armed()
    first = motion(s, q=(9.7, 0.0), t=1)
    again = motion(s, v=(500.0, 0.0), t=2)
    assert again is first and s.trip.reason is Reason.SOFT_LIMIT
    assert s.limit_command(3, 3.0, 3.0, 0.001) == (0.0, 0.0)
    assert s.check_samples(4, False, False) is first


@pytest.mark.parametrize("reason, code", [
    (Reason.BUS_LOST, 4), (Reason.NODE_MISSING, 4), (Reason.ENABLE_TIMEOUT, 4),
    (Reason.OPERATOR, 130), (Reason.INTERNAL_ERROR, 3), (Reason.SOFT_LIMIT, 3),
])
def test_loop_reported_stops_and_their_exit_codes(reason, code):
    s = sup()
    trip = s.stop(reason, "because", 123, 1, 2.0)
    assert trip.exit_code == code and trip.as_dict()["reason"] == reason.name.lower()
    assert trip.as_dict() == {"reason": reason.name.lower(), "code": int(reason), "text": "because",
                              "t_ns": 123, "axis": "y", "value": 2.0, "exit_code": code}


def test_a_lost_bus_explains_missing_samples_seen_first_at_their_time():
    s = armed()
    for t in (1, 2, 3):
        s.check_samples(t, False, True)
    first = s.trip
    trip = s.bus_lost("bus lost: closed", 50)
    assert s.trip is trip and trip.reason is Reason.BUS_LOST and trip.exit_code == 4
    assert trip.t_ns == first.t_ns == 3 and trip.axis == "x"
    assert trip.text == f"bus lost: closed (seen first as {first.text})"
    assert trip.as_dict()["first_seen_as"] == "missing_samples"
    assert s.bus_lost("again", 60) is trip  # latched from then on


@pytest.mark.parametrize("reason", [Reason.SOFT_LIMIT, Reason.OPERATOR, Reason.NODE_MISSING])
def test_a_lost_bus_after_another_stop_leaves_that_stop(reason):
    s = sup()
    first = s.stop(reason, "because", 7)
    assert s.bus_lost("bus lost: closed", 9) is first and "first_seen_as" not in first.as_dict()


def test_a_lost_bus_with_no_stop_before_is_the_stop():
    trip = sup().bus_lost("bus lost: closed", 9)
    assert (trip.reason, trip.t_ns, trip.first_seen_as) == (Reason.BUS_LOST, 9, None)


def test_every_reason_has_an_exit_code():
    for r in Reason:
        assert r.exit_code in (0, 3, 4, 5, 130)
    assert Reason.PARENT_LOST.exit_code == Reason.HOST_FAILURE.exit_code == 5
    assert Reason.SECOND_MASTER.exit_code == 3 and Reason.BUS_OVERLOAD.exit_code == 4


def test_a_foreign_frame_on_our_ids_is_a_second_master():
    from pumhil.config import Limits, SafetyConfig

    sup = Supervisor(Limits(), SafetyConfig())
    tr = sup.on_foreign_frame(123, 0x201, "RPDO1 of node 1")
    assert tr is not None and tr.reason is Reason.SECOND_MASTER and tr.value == 0x201
    assert "0x201" in tr.text and tr.t_ns == 123


def test_bus_load_warns_then_stops_after_its_time():
    from pumhil.config import Limits, SafetyConfig

    sup = Supervisor(Limits(), SafetyConfig(bus_load_limit=0.9, bus_load_time_s=0.2))
    ms = 1_000_000
    assert sup.check_bus_load(0, 0.5) is None and not sup.events
    assert sup.check_bus_load(50 * ms, 1.2) is None            # above: a warning only
    assert len(sup.events) == 1 and "warning" in sup.events[0][1]
    assert sup.check_bus_load(100 * ms, 0.8) is None            # back below: the clock resets
    assert sup.check_bus_load(150 * ms, 1.5) is None
    assert sup.check_bus_load(300 * ms, 1.5) is None            # 150 ms above: not yet
    tr = sup.check_bus_load(350 * ms, 1.5)                      # 200 ms above: stop
    assert tr is not None and tr.reason is Reason.BUS_OVERLOAD and tr.exit_code == 4


# The fast paths (one chained comparison for the cycle that passes every check) decide as the
# named checks behind them do, at and around every limit, NaN included.
_around = st.sampled_from([0.0, 0.05, -0.05, 0.2, -0.2, 0.5, -0.5, 0.5000001, 9.5, -9.5,
                           9.6, 99.0, 100.0, -100.0, 100.5, math.nan])
_speeds = st.sampled_from([0.0, 10.0, -10.0, 60.0, 99.9, 100.0, -100.0, 100.1, math.nan])


@settings(max_examples=400, deadline=None)
@given(q=st.tuples(_around, _around), v=st.tuples(_speeds, _speeds),
       dq=st.tuples(_around, _around), e=st.one_of(st.none(), st.tuples(_around, _around)),
       periods=st.sampled_from([1.0, 2.0]))
def test_motion_fast_path_decides_as_the_named_checks(q, v, dq, e, periods):
    ref = (None, None) if e is None else (q[0] - e[0], q[1] - e[1])
    fast = motion(armed(), q=q, v=v, dq=dq, ref=ref, periods=periods)
    s = armed()
    named = s._motion_trip(5, q[0], q[1], v[0], v[1], dq[0], dq[1],
                           s._jump * max(periods, 1.0), ref[0], ref[1])
    assert (fast is None) == (named is None)
    if fast is not None:
        assert (fast.reason, fast.axis) == (named.reason, named.axis)


@given(sw=st.tuples(st.integers(0, 0xFFFF), st.integers(0, 0xFFFF)))
def test_both_statuses_in_one_call_decide_as_each_alone(sw):
    both = armed().check_statuses(3, sw[0], sw[1])
    s = armed()
    each = s.check_status(3, 0, sw[0], True) or s.check_status(3, 1, sw[1], True)
    assert (both is None) == (each is None)
    if both is not None:
        assert (both.reason, both.axis, both.text) == (each.reason, each.axis, each.text)


@given(fresh=st.tuples(st.booleans(), st.booleans()), before=st.integers(0, 1))
def test_samples_fast_path_keeps_the_counts(fresh, before):
    s = armed()
    assert s._missing_limit > before + 1  # no trip: the counts are the subject
    for _ in range(before):
        s.check_samples(1, False, False)
    assert s.check_samples(2, *fresh) is None
    assert s.missing == [0 if fresh[0] else before + 1, 0 if fresh[1] else before + 1]
