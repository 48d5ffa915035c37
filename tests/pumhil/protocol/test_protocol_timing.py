"""Timing budget: hand-computed bit counts, bus load, latency, CAN FD, CLI."""

from __future__ import annotations

import math

import pytest

from pumhil.protocol import timing
from pumhil.protocol.timing import cycle_budget, frame_bits


def test_classic_bit_counts_by_hand():
    # 47 + 8n + floor((34 + 8n - 1) / 4), incl. 3-bit intermission
    assert frame_bits(1) == 65    # 47 + 8 + floor(41/4) = 55 + 10
    assert frame_bits(4) == 95    # 47 + 32 + floor(65/4) = 79 + 16
    assert frame_bits(8) == 135   # 47 + 64 + floor(97/4) = 111 + 24
    assert frame_bits(0) == 55    # 47 + floor(33/4)
    for n in range(9):
        assert frame_bits(n) == 47 + 8 * n + (34 + 8 * n - 1) // 4
        assert frame_bits(n, extended=True) == 67 + 8 * n + (54 + 8 * n - 1) // 4
        assert frame_bits(n).data_bits == 0


def test_classic_maxima_match_linux_can_length_h():
    # include/linux/can/length.h: 135 (SFF) and 160 (EFF) bits with stuffing + intermission
    assert frame_bits(8) == 135 and frame_bits(8, extended=True) == 160


def test_fd_bit_counts():
    # SFF, n <= 16: nominal SOF..BRS 17 + 4 stuff + CRC delimiter, ACK, EOF, IFS 13 = 34;
    # data: ESI + DLC 5 + 8n + remaining stuff + stuff count 4 + CRC17 + 6 fixed stuff bits
    b = frame_bits(8, fd=True, data_bitrate=5e6)
    assert (b.nominal_bits, b.data_bits) == (34, 5 + 64 + (21 - 4) + 4 + 17 + 6)
    assert b == 147
    assert frame_bits(8, fd=True) == 147  # no bit-rate switch: same count, all nominal
    assert frame_bits(8, fd=True).data_bits == 0
    assert frame_bits(1, fd=True, data_bitrate=5e6).data_bits == 43
    assert frame_bits(4, fd=True, data_bitrate=5e6).data_bits == 73
    # the kernel's worst-case maxima for 64 data bytes (CRC21, 7 fixed stuff bits)
    assert frame_bits(64, fd=True) == 712
    assert frame_bits(64, fd=True, extended=True) == 736
    assert frame_bits(20, fd=True) - frame_bits(16, fd=True) == 32 + 8 + 5  # 4 bytes, CRC21


def test_frame_bits_rejects_bad_arguments():
    for bad in (-1, 9, 1.0):
        with pytest.raises(ValueError):
            frame_bits(bad)
    with pytest.raises(ValueError):
        frame_bits(10, fd=True)
    with pytest.raises(ValueError):
        frame_bits(8, data_bitrate=5e6)


def test_frame_time():
    assert timing.frame_time_s(8) == pytest.approx(135e-6)
    assert timing.frame_time_s(8, 1e6, True, 5e6) == pytest.approx(34e-6 + 113 / 5e6)
    with pytest.raises(ValueError):
        frame_bits(8, fd=True, data_bitrate=5e6).time_s(1e6)


def test_classic_cycle_budget():
    b = cycle_budget(1_000_000, 2, host_time_s=100e-6)
    assert [f.name for f in b.frames] == ["SYNC", "TPDO1_X", "TPDO1_Y", "RPDO1_X", "RPDO1_Y"]
    assert [f.cob_id for f in b.frames] == [0x080, 0x181, 0x182, 0x201, 0x202]
    assert [f.bits for f in b.frames] == [65, 135, 135, 95, 95]
    assert [f.time_us for f in b.frames] == pytest.approx([65, 135, 135, 95, 95])
    assert b.cycle_bits == 525
    assert b.bus_load == pytest.approx(0.525)
    assert b.total_load == pytest.approx(0.525 + 2 * 65e-6 / 0.1)
    assert b.total_load < 0.60
    # X: both TPDOs + host + its RPDO; Y: + Y's RPDO
    assert b.latency_s == pytest.approx((270e-6 + 100e-6 + 95e-6, 270e-6 + 100e-6 + 190e-6))
    assert b.latency_worst_s == pytest.approx((465e-6 + 65e-6, 560e-6 + 65e-6))
    b2 = cycle_budget(1_000_000, 2, host_time_s=200e-6)
    assert b2.latency_s == pytest.approx((565e-6, 660e-6))
    assert b2.schedule_s < 1e-3


@pytest.mark.parametrize("profile, setpoint, dlcs, bits", [
    # the mappings commissioning writes (pumhil.protocol.profiles); bits 47 + 8n + floor((33 + 8n) / 4)
    ("pumhil-bridge", "torque", (8, 4), (135, 95)),   # <iHH>, <Hh>
    ("cia402", "torque", (6, 4), (115, 95)),          # 0x6064 + 0x6041; 0x6040 + 0x6071
    ("cia402", "velocity", (6, 6), (115, 115)),       # 0x6040 + 0x60FF (32 bit)
    ("cia401+cia406", "torque", (4, 2), (95, 75)),    # 0x6004; 0x6411:01
])
def test_pdo_lengths_per_profile_by_hand(profile, setpoint, dlcs, bits):
    assert timing.profile_pdo_dlcs(profile, setpoint) == dlcs
    assert (frame_bits(dlcs[0]), frame_bits(dlcs[1])) == bits
    b = cycle_budget(1_000_000, 2, 0.0, tpdo_dlc=dlcs[0], rpdo_dlc=dlcs[1])
    assert [(f.dlc, f.bits) for f in b.frames[1:]] == [(dlcs[0], bits[0])] * 2 + [(dlcs[1], bits[1])] * 2
    assert b.cycle_bits == 65 + 2 * bits[0] + 2 * bits[1]


def test_a_six_byte_tpdo_is_20_us_shorter_than_an_eight_byte_one():
    # 16 data bits and 4 worst-case stuff bits (floor(97/4) = 24 against floor(81/4) = 20)
    assert frame_bits(8) - frame_bits(6) == 16 + 4
    assert timing.frame_time_s(8) - timing.frame_time_s(6) == pytest.approx(20e-6)


@pytest.mark.parametrize("sets, lat_us", [
    ([], (565, 660)),                                 # 2 x 135 + 200 + 95, + 95
    (["drives.profile=cia402"], (525, 620)),          # 2 x 115 + 200 + 95, + 95
    (["drives.profile=cia402", "drives.setpoint=velocity"], (545, 660)),  # 2 x 115 + 200 + 115, + 115
    (["drives.profile=cia401+cia406"], (465, 540)),   # 2 x 95 + 200 + 75, + 75
    # two nodes per axis: still one TPDO per axis (the encoder's), the RPDOs to the outputs
    (["drives.profile=cia401+cia406", "drives.x.encoder_node_id=3", "drives.y.encoder_node_id=4"], (465, 540)),
    (["axes.x.node_id=2", "axes.y.node_id=1"], (660, 565)),  # Y's RPDO wins arbitration
])
def test_lockstep_latency_from_the_stages_profile(sets, lat_us):
    from pumhil.config import load_stage

    stage = load_stage(None, sets)
    assert stage.loop.host_time_s == 200e-6 and (stage.bus.bitrate or 1_000_000) == 1_000_000
    assert timing.lockstep_latency_s(stage) == pytest.approx((lat_us[0] * 1e-6, lat_us[1] * 1e-6), abs=1e-12)


def test_stage_cycle_budget_takes_the_given_bus():
    from pumhil.config import load_stage

    stage = load_stage(None, ["drives.profile=cia402"])
    b = timing.stage_cycle_budget(stage, 500_000, 100e-6)
    assert b.latency_s == pytest.approx((2 * 230e-6 + 100e-6 + 190e-6, 2 * 230e-6 + 100e-6 + 380e-6))
    fd = timing.stage_cycle_budget(stage, fd=True, data_bitrate_bps=5_000_000)
    assert [f.dlc for f in fd.frames] == [1, 6, 6, 4, 4]
    assert fd.latency_s[0] < b.latency_s[0] / 2


def test_fd_cycle_budget():
    b = cycle_budget(1_000_000, 2, 100e-6, fd=True, data_bitrate_bps=5_000_000)
    t_sync, t_tpdo, t_rpdo = 34e-6 + 43 / 5e6, 34e-6 + 113 / 5e6, 34e-6 + 73 / 5e6
    assert b.cycle_time_s == pytest.approx(t_sync + 2 * t_tpdo + 2 * t_rpdo)
    assert b.latency_s == pytest.approx((2 * t_tpdo + 100e-6 + t_rpdo,
                                         2 * t_tpdo + 100e-6 + 2 * t_rpdo))
    assert b.bus_load < cycle_budget().bus_load / 2 + 0.01


def test_more_axes_and_bad_arguments():
    b = cycle_budget(1_000_000, 3, 100e-6)
    assert b.axes == ("x", "y", "axis3") and b.cycle_bits == 65 + 3 * 135 + 3 * 95
    assert b.bus_load > 0.60  # a third axis at 1 kHz does not fit the 60 % budget
    with pytest.raises(ValueError):
        cycle_budget(1_000_000, 0)
    with pytest.raises(ValueError):
        cycle_budget(1_000_000, 2, 100e-6, fd=False, data_bitrate_bps=5e6)


def test_cli_markdown_is_the_doc_budget(capsys):
    assert timing.main(["--markdown"]) == 0
    out = capsys.readouterr().out
    assert out == timing.render_markdown(timing.default_budgets())
    assert "| **cycle** | | | **525** | **525.0** |" in out
    assert "**52.50 %**" in out


def test_cli_variants(capsys):
    assert timing.main(["--fd", "--data-bitrate", "5000000", "--host-time-us", "100"]) == 0
    out = capsys.readouterr().out
    assert "CAN FD" in out and "Classic" not in out and "261.8" in out
    assert timing.main(["--classic", "--bitrate", "500000", "--markdown"]) == 0
    assert "1050.0" in capsys.readouterr().out  # 525 bits at 500 kbit/s


def test_delay_margin_shows_why_rpdo_acts_on_receipt():
    # X axis of the paper: a1 = 202, a0 = 248.4, w_c = 2 pi 100
    a1, a0, wc = 202.0, 248.4, 2 * 3.141592653589793 * 100
    dm = timing.loop_delay_margin_s(a1, a0, wc)
    assert dm > 1.0e-3 and dm < 1.6e-3
    event = timing.loop_phase_margin_deg(a1, a0, wc, 0.5e-3 + 465e-6)[1]
    synchronous = timing.loop_phase_margin_deg(a1, a0, wc, 0.5e-3 + 1e-3)[1]
    assert event > 10.0 and synchronous < 0.0


def test_discrete_loop_stability_matches_the_doc_claims():
    a1, a0, b0, wc = 202.0, 248.4, 4940.0, 2 * 3.141592653589793 * 100
    r = timing.loop_spectral_radius
    assert r(a1, a0, b0, wc, 0.0) < 1.0
    assert r(a1, a0, b0, wc, 465e-6, velocity="ideal") < 1.0
    assert r(a1, a0, b0, wc, 1e-3, velocity="ideal") > 1.0          # synchronous RPDO
    assert r(a1, a0, b0, wc, 465e-6, velocity="backward") > 1.0     # the host-side risk
    # the delay split is continuous across whole periods
    assert r(a1, a0, b0, wc, 1e-3 - 1e-9) == pytest.approx(r(a1, a0, b0, wc, 1e-3), abs=1e-4)
    with pytest.raises(ValueError):
        r(a1, a0, b0, wc, -1e-6)


def test_the_loop_check_takes_the_gains_one_by_one():
    r = timing.loop_spectral_radius
    a1, a0, b0, w = 184.2, 460.8, 1839.0, 2 * math.pi * 60
    # section 4.3's gains are the default, in both families
    for fam in ("smc", "pid"):
        assert r(a1, a0, b0, w, 660e-6, controller=fam, gains=(w, w, w)) == r(a1, a0, b0, w, 660e-6,
                                                                               controller=fam)
    # on a double integrator the model's terms are zero: ASMC's linear part is PID's
    g = (0.8 * w, 3.0 * w, 1.4 * w)
    assert r(0.0, 0.0, b0, w, 500e-6, gains=g) == pytest.approx(r(0.0, 0.0, b0, w, 500e-6,
                                                                   controller="pid", gains=g))
    # a larger sliding gain ks raises the loop gain: stable at 1.0 w_c, not at 2.5 w_c
    assert r(a1, a0, b0, w, 660e-6, gains=(w, w, w)) < 1.0 < r(a1, a0, b0, w, 660e-6,
                                                               gains=(w, w, 2.5 * w))
    # no delay, ideal velocity: the continuous loop s^3 + (k1+ks) s^2 + (k2+ks k1) s + ks k2 is
    # Hurwitz for any positive gains, and its samples at 1 kHz from these gains still are
    assert r(a1, a0, b0, w, 0.0, velocity="ideal", gains=(0.5 * w, 2.0 * w, 1.5 * w)) < 1.0
