"""Bus timing model: frame bits, latency formula, arbitration, bus load (hand-computed cases)."""

from __future__ import annotations

import pytest

from firmware_sim.bustime import (
    BusLoad,
    BusTimeline,
    BusTiming,
    CycleModel,
    classic_frame_bits,
    fd_frame_bits,
    fd_payload_len,
    sample_to_actuation_latency_s,
)


@pytest.mark.parametrize("dlc, bits", [(1, 65), (4, 95), (8, 135), (0, 55), (2, 75)])
def test_classic_bits_from_the_decisions_doc(dlc, bits):
    assert classic_frame_bits(dlc) == bits


def test_classic_bits_formula_all_dlc():
    for n in range(9):
        assert classic_frame_bits(n) == 47 + 8 * n + (34 + 8 * n - 1) // 4
        assert classic_frame_bits(n, extended=True) == 67 + 8 * n + (54 + 8 * n - 1) // 4
    with pytest.raises(ValueError):
        classic_frame_bits(9)


def test_frame_time_at_bitrates():
    assert BusTiming().frame_time_s(8) == pytest.approx(135e-6)
    assert BusTiming(500_000).frame_time_s(4) == pytest.approx(190e-6)
    assert BusTiming(125_000).frame_time_s(1) == pytest.approx(520e-6)


def test_fd_lengths_and_model():
    assert [fd_payload_len(n) for n in (0, 8, 9, 13, 17, 33, 64)] == [0, 8, 12, 16, 20, 48, 64]
    nom, data = fd_frame_bits(8)
    # protocol.md 9.2: nominal 17 + 4 stuff + 13 (CRC delimiter, ACK, EOF, intermission);
    # data 5 + 8n + (stuff - 4) + 27 (stuff count, CRC17, 6 fixed stuff bits)
    assert (nom, data) == (34, 113)
    assert [sum(fd_frame_bits(n)) - 34 for n in (1, 4)] == [43, 73]
    assert sum(fd_frame_bits(64)) == 712 and sum(fd_frame_bits(64, extended=True)) == 736
    assert fd_frame_bits(20)[1] > fd_frame_bits(16)[1] + 32     # CRC21 beyond 16 bytes
    fd_brs = BusTiming(1_000_000, fd=True, data_bitrate=5_000_000)
    fd_nobrs = BusTiming(1_000_000, fd=True)
    assert fd_brs.frame_time_s(8) == pytest.approx(34e-6 + data / 5e6)      # 56.6 us
    assert fd_nobrs.frame_time_s(8) == pytest.approx((nom + data) * 1e-6)
    assert fd_brs.frame_time_s(64) < BusTiming().frame_time_s(8) * 8
    with pytest.raises(ValueError):
        BusTiming(1_000_000, data_bitrate=2_000_000)               # needs fd


def test_latency_formula_two_nodes():
    lat = sample_to_actuation_latency_s(BusTiming(), (2, 1), 200e-6, tpdo_bytes=8, rpdo_bytes=4)
    assert lat[1] == pytest.approx(270e-6 + 200e-6 + 95e-6)
    assert lat[2] == pytest.approx(270e-6 + 200e-6 + 190e-6)
    lat5 = sample_to_actuation_latency_s(BusTiming(500_000), (1, 2), 0.0, tpdo_bytes=8, rpdo_bytes=4)
    assert lat5[2] == pytest.approx(2 * (270e-6 + 190e-6))


@pytest.mark.parametrize("tpdo, rpdo, bits", [
    (8, 4, (135, 95)),   # the bridge: 47 + 64 + floor(97/4) = 135, 47 + 32 + floor(65/4) = 95
    (6, 4, (115, 95)),   # CiA 402 torque: 47 + 48 + floor(81/4) = 115
    (6, 6, (115, 115)),  # CiA 402 velocity (32-bit set-point)
    (4, 2, (95, 75)),    # CiA 406 position / CiA 401 output: 47 + 16 + floor(49/4) = 75
])
def test_latency_formula_per_pdo_length(tpdo, rpdo, bits):
    """A 6-byte TPDO is 20 bits (16 data, 4 worst-case stuff) shorter than an 8-byte one: 20 us
    at 1 Mbit/s, so the formula must use each profile's own lengths."""
    assert (classic_frame_bits(tpdo), classic_frame_bits(rpdo)) == bits
    lat = sample_to_actuation_latency_s(BusTiming(), (1, 2), 200e-6, tpdo_bytes=tpdo, rpdo_bytes=rpdo)
    t, r = bits[0] * 1e-6, bits[1] * 1e-6
    assert lat == pytest.approx({1: 2 * t + 200e-6 + r, 2: 2 * t + 200e-6 + 2 * r}, abs=1e-12)


def test_timeline_arbitration_lowest_id_first_no_preemption():
    tl = BusTimeline(BusTiming())
    a = tl.offer(0.0, 0x202, 4)
    b = tl.offer(0.0, 0x201, 4)
    c = tl.offer(50e-6, 0x080, 1)        # higher priority, but the bus is busy then
    s = tl.schedule()
    assert s[b] == pytest.approx((0.0, 95e-6))
    assert s[c] == pytest.approx((95e-6, 160e-6))     # won over 0x202 when the bus went idle
    assert s[a] == pytest.approx((160e-6, 255e-6))


def test_timeline_idle_gap_and_start():
    tl = BusTimeline(BusTiming(), start_s=1e-3)
    k1 = tl.offer(0.0, 0x181, 8)          # ready before the bus is free
    k2 = tl.offer(5e-3, 0x182, 8)         # after an idle gap
    s = tl.schedule()
    assert s[k1] == pytest.approx((1e-3, 1.135e-3))
    assert s[k2] == pytest.approx((5e-3, 5.135e-3))


def test_timeline_frozen_frames_keep_their_slot():
    tl = BusTimeline(BusTiming())
    y = tl.offer(0.0, 0x202, 4)
    tl.schedule()
    tl.freeze(1e-6)                       # 0x202 has started
    x = tl.offer(0.0, 0x201, 4)
    s = tl.schedule()
    assert s[y] == pytest.approx((0.0, 95e-6)) and s[x] == pytest.approx((95e-6, 190e-6))


def test_cycle_model_matches_formula_and_measured_host_times():
    m = CycleModel(BusTiming())
    m.begin(1.0, [8, 8])
    assert m.tpdo_end_s == pytest.approx(1.0 + 270e-6)
    ends = m.add_rpdo(2, 200e-6, 4)
    ends = m.add_rpdo(1, 200e-6, 4)       # same ready time, arrived later: still first
    assert sorted(ends.values()) == pytest.approx([1.0 + 565e-6, 1.0 + 660e-6])
    assert m.node_of(max(ends, key=ends.get)) == 2
    # measured host times 30 us apart: y ready later but the bus serialises them anyway
    m.begin(2.0, [8, 8])
    m.add_rpdo(1, 100e-6, 4)
    e = m.add_rpdo(2, 130e-6, 4)
    assert sorted(e.values()) == pytest.approx([2.0 + 465e-6, 2.0 + 560e-6])
    # a late host: ready after the other RPDO finished
    m.begin(3.0, [8, 8])
    m.add_rpdo(1, 0.0, 4)
    e = m.add_rpdo(2, 500e-6, 4)
    assert sorted(e.values()) == pytest.approx([3.0 + 365e-6, 3.0 + 865e-6])


def test_cycle_model_times_each_frame_by_its_own_length():
    """Two nodes per axis (CiA 406 encoders, CiA 401 outputs): four-byte TPDOs of 95 bits,
    two-byte RPDOs of 75; and TPDOs of different lengths add up as they are."""
    m = CycleModel(BusTiming())
    m.begin(0.0, [4, 4])
    assert m.tpdo_end_s == pytest.approx(190e-6)
    m.add_rpdo(2, 200e-6, 2)
    e = m.add_rpdo(1, 200e-6, 2)
    assert {m.node_of(k): t for k, t in e.items()} == pytest.approx({1: 465e-6, 2: 540e-6})
    m.begin(0.0, [8, 6, 4])               # 135 + 115 + 95 bits
    assert m.tpdo_end_s == pytest.approx(345e-6)
    e = m.add_rpdo(1, 0.0, 6)             # 115 bits
    assert list(e.values()) == pytest.approx([460e-6])


def test_bus_load_window_and_mean():
    load = BusLoad(1_000_000, window_s=1.0, t0=0.0)
    for k in range(2000):                 # 2 s of one SYNC + 2 TPDOs + 2 RPDOs per ms
        t = k * 1e-3
        for bits in (65, 135, 135, 95, 95):
            load.add(t, bits)
    assert load.total_bits == 2000 * 525
    assert load.mean_load(2.0) == pytest.approx(0.525, rel=1e-3)
    assert load.load(2.0) == pytest.approx(0.525, rel=0.02)
    assert load.load(5.0) == pytest.approx(0.0, abs=1e-3)   # the window moved on
