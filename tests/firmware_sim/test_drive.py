"""The simulated C-185 drive: DriveNode in-process (fast), the stage on an in-process
bus, and the whole simulator as a process reached through python-can's socketcand
client.

Expected values come from docs/protocol-decisions.md (CiA 301/402 frames, statusword
masks, EMCY codes) and from the choices documented in firmware_sim/drive.py.
"""

from __future__ import annotations

import io
import struct
import time

import pytest
from fwsim_support import HANG_S, BusView

from firmware_sim.bustime import BusTiming, sample_to_actuation_latency_s
from firmware_sim.config import from_dict
from firmware_sim.drive import (
    EMCY_ERROR_RESET,
    EMCY_HARDWARE,
    EMCY_LIMIT_NEG,
    EMCY_LIMIT_POS,
    EMCY_SYNC_LOST,
    EMCY_WATCHDOG,
    DriveNode,
    DriveParams,
    Nmt,
    State,
    decode_emcy,
    decode_tpdo,
    encode_rpdo,
)
from firmware_sim.hub import Frame, Hub
from firmware_sim.reactor import Reactor

# 402 masks from the decisions doc
SOD = (0x4F, 0x40)
READY = (0x6F, 0x21)
SWITCHED_ON = (0x6F, 0x23)
OP_ENABLED = (0x6F, 0x27)
FAULT = (0x4F, 0x08)


def is_state(sw: int, mask_value: tuple[int, int]) -> bool:
    return sw & mask_value[0] == mask_value[1]


# ====================================================================== DriveNode alone

class FakeIO:
    """The DriveIO of a unit test: records frames and outputs, a manual wall clock."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.outputs: list[tuple[float, bool]] = []  # (volts, via rpdo?)
        self.t_us = 0
        self.t_wall = 100.0
        self.timers: list[list] = []
        self.counts = 0
        self.true_counts = 0

    def send(self, can_id: int, data: bytes) -> Frame:
        self.sent.append((can_id, bytes(data)))
        return Frame(can_id, bytes(data), False, self.t_wall)

    def now_us(self) -> int:
        return self.t_us

    def wall(self) -> float:
        return self.t_wall

    def call_at(self, t: float, fn):
        entry = [t, fn, False]
        self.timers.append(entry)

        class H:
            def cancel(self_inner):
                entry[2] = True
        return H()

    def advance_wall(self, dt: float) -> None:
        end = self.t_wall + dt
        while True:
            due = sorted((e for e in self.timers if not e[2] and e[0] <= end),
                         key=lambda e: e[0])
            if not due:
                break
            e = due[0]
            e[2] = True
            self.t_wall = max(self.t_wall, e[0])
            e[1]()
        self.t_wall = end

    def sample(self, axis: int, sync) -> tuple[int, int]:
        return self.counts, self.t_us

    def tpdo_sent(self, axis, sync, tpdo) -> None:
        pass

    def output(self, axis: int, volts: float, rpdo) -> None:
        self.outputs.append((volts, rpdo is not None))

    def position_counts(self, axis: int) -> int:
        return self.true_counts

    # helpers
    def frames(self, cid: int) -> list[bytes]:
        return [d for c, d in self.sent if c == cid]


def make_node(node_id: int = 1, **kw) -> tuple[DriveNode, FakeIO]:
    io = FakeIO()
    node = DriveNode(node_id, 0, DriveParams(**kw), io)
    node.power_on()
    return node, io


def frame(cid: int, data: bytes | list[int], t: float = 100.0,
          ext: bool = False) -> Frame:
    return Frame(cid, bytes(data), ext, t)


def nmt(node: DriveNode, cmd: int, target: int = 0) -> None:
    node.on_frame(frame(0x000, [cmd, target], node.io.t_wall))


def sync(node: DriveNode, counter: int = 1) -> tuple[int, int, int] | None:
    io = node.io
    n = len(io.frames(node.tpdo_id))
    node.on_frame(frame(0x080, [counter], io.t_wall))
    tp = io.frames(node.tpdo_id)
    return decode_tpdo(tp[-1]) if len(tp) > n else None


def rpdo(node: DriveNode, cw: int, mv: int = 0) -> None:
    node.on_frame(frame(0x200 + node.node_id, encode_rpdo(cw, mv), node.io.t_wall))


def enable(node: DriveNode) -> None:
    nmt(node, 0x01)
    for cw in (0x06, 0x07, 0x0F):
        rpdo(node, cw)


def test_boot_up_then_pre_operational_and_heartbeat():
    node, io = make_node(5)
    assert io.sent[0] == (0x705, b"\x00")
    assert node.nmt is Nmt.PRE_OPERATIONAL
    io.advance_wall(0.35)
    assert io.frames(0x705)[1:] == [b"\x7f"] * 3


def test_nmt_states_and_addressing():
    node, io = make_node(3)
    nmt(node, 0x01, 4)  # another node
    assert node.nmt is Nmt.PRE_OPERATIONAL
    nmt(node, 0x01, 3)
    assert node.nmt is Nmt.OPERATIONAL
    nmt(node, 0x02, 0)
    assert node.nmt is Nmt.STOPPED
    io.advance_wall(0.1)
    assert io.frames(0x703)[-1] == b"\x04"
    nmt(node, 0x80)
    assert node.nmt is Nmt.PRE_OPERATIONAL
    nmt(node, 0x01)
    io.advance_wall(0.1)
    assert io.frames(0x703)[-1] == b"\x05"
    n_boot = io.frames(0x703).count(b"\x00")
    nmt(node, 0x82)  # reset communication: boot-up again, pre-operational
    assert io.frames(0x703).count(b"\x00") == n_boot + 1
    assert node.nmt is Nmt.PRE_OPERATIONAL
    nmt(node, 0x81)
    assert io.frames(0x703).count(b"\x00") == n_boot + 2


def test_tpdo_only_in_operational():
    node, io = make_node()
    assert sync(node) is None                  # pre-operational
    nmt(node, 0x01)
    io.counts = 1234
    io.t_us = 70_000
    pos, sw, t_us = sync(node, 2)
    assert pos == 1234 and t_us == 70_000 & 0xFFFF
    assert is_state(sw, SOD) and sw & 0x0200    # remote bit
    nmt(node, 0x02)
    assert sync(node, 3) is None                # stopped


def test_tpdo_position_wraps_int32_and_time_wraps_u16():
    node, io = make_node()
    nmt(node, 0x01)
    io.counts = 2**31 + 5
    io.t_us = 65536 * 3 + 17
    pos, _, t_us = sync(node)
    assert pos == -(2**31) + 5
    assert t_us == 17


def test_402_transitions_statusword_values():
    node, io = make_node()
    nmt(node, 0x01)
    assert sync(node)[1] == 0x0240
    rpdo(node, 0x0006)
    assert sync(node)[1] == 0x0231 and is_state(0x0231, READY)
    rpdo(node, 0x0007)
    assert sync(node)[1] == 0x0233 and is_state(0x0233, SWITCHED_ON)
    rpdo(node, 0x000F)
    assert sync(node)[1] == 0x0237 and is_state(0x0237, OP_ENABLED)
    rpdo(node, 0x0007)                       # disable operation
    assert is_state(sync(node)[1], SWITCHED_ON)
    rpdo(node, 0x000F)
    rpdo(node, 0x0006)                       # shutdown from operation enabled
    assert is_state(sync(node)[1], READY)
    rpdo(node, 0x000F)                       # switch on + enable operation at once
    assert is_state(sync(node)[1], OP_ENABLED)
    rpdo(node, 0x0000)                       # disable voltage
    assert is_state(sync(node)[1], SOD)
    for cw in (0x06, 0x07, 0x0F):
        rpdo(node, cw)
    rpdo(node, 0x0002)                       # quick stop
    assert is_state(sync(node)[1], SOD)
    rpdo(node, 0x0007)                       # switch on is not valid from SOD
    assert is_state(sync(node)[1], SOD)


def test_command_only_in_operation_enabled_and_clamped():
    node, io = make_node()
    nmt(node, 0x01)
    rpdo(node, 0x0006, 5000)
    assert node.output_v == 0.0
    rpdo(node, 0x0007)
    rpdo(node, 0x000F, 12000)
    assert io.outputs[-1] == (10.0, True)
    rpdo(node, 0x000F, -32768)
    assert io.outputs[-1] == (-10.0, True)
    rpdo(node, 0x000F, 2500)
    assert io.outputs[-1] == (2.5, True)
    rpdo(node, 0x0007, 2500)                 # disable operation: 0 V
    assert io.outputs[-1] == (0.0, True)


def test_rpdo_ignored_unless_operational():
    node, io = make_node()
    rpdo(node, 0x0006)
    assert node.state is State.SWITCH_ON_DISABLED
    assert node.counters["ignored_state"] == 1


def test_nmt_stop_while_enabled_falls_back():
    node, io = make_node()
    enable(node)
    rpdo(node, 0x000F, 3000)
    nmt(node, 0x02)
    assert node.state is State.SWITCH_ON_DISABLED
    assert io.outputs[-1] == (0.0, False)    # at once, not at an RPDO's arrival
    nmt(node, 0x01)
    enable(node)
    nmt(node, 0x80)
    assert node.state is State.SWITCH_ON_DISABLED


def test_watchdog_counts_syncs_and_emcy_content():
    node, io = make_node(2, watchdog_periods=5, realtime=False)
    enable(node)
    io.t_us = 1000
    rpdo(node, 0x000F, 1000)
    for k in range(4):
        io.t_us += 1000
        assert is_state(sync(node, k + 1)[1], OP_ENABLED)
    assert io.frames(0x082) == []
    io.t_us += 1000
    sw = sync(node, 5)[1]
    assert is_state(sw, FAULT) and sw & 0x0100      # bit 8: watchdog tripped
    assert io.outputs[-1] == (0.0, False)
    (emcy,) = io.frames(0x082)
    assert decode_emcy(emcy) == (EMCY_WATCHDOG, 0x11, 2, 5000)


def test_watchdog_resets_on_each_rpdo():
    node, io = make_node(realtime=False)
    enable(node)
    for k in range(50):
        sync(node, k % 240 + 1)
        rpdo(node, 0x000F, 100)
    assert node.state is State.OPERATION_ENABLED


def test_wall_clock_watchdog():
    node, io = make_node(realtime=True, watchdog_periods=5, period_s=0.001)
    enable(node)
    io.advance_wall(0.004)
    assert node.state is State.OPERATION_ENABLED
    io.advance_wall(0.0015)
    assert node.state is State.FAULT
    assert decode_emcy(io.frames(0x081)[0])[0] == EMCY_WATCHDOG


def test_fault_latched_until_rising_edge_of_reset():
    node, io = make_node(realtime=False)
    enable(node)
    for k in range(5):
        sync(node, k + 1)
    assert node.state is State.FAULT
    for cw in (0x0006, 0x0007, 0x000F):
        rpdo(node, cw, 3000)
        assert is_state(sync(node)[1], FAULT)
    assert node.output_v == 0.0
    rpdo(node, 0x0080)
    assert is_state(sync(node)[1], SOD)
    assert decode_emcy(io.frames(0x081)[-1]) == (EMCY_ERROR_RESET, 0, 1, 0)
    # a level, not an edge: a second 0x80 after the fault does nothing more
    n = len(io.frames(0x081))
    rpdo(node, 0x0080)
    assert len(io.frames(0x081)) == n
    for cw in (0x0006, 0x0007, 0x000F):
        rpdo(node, cw)
    assert node.state is State.OPERATION_ENABLED


def test_each_emcy_once():
    node, io = make_node(realtime=False)
    enable(node)
    for k in range(12):
        sync(node, k + 1)
    assert len(io.frames(0x081)) == 1


def test_limit_switch_fault_and_direction_gate():
    node, io = make_node(realtime=False)
    enable(node)
    io.true_counts = 99_050
    node.on_limit(+1)
    assert node.state is State.FAULT
    assert decode_emcy(io.frames(0x081)[-1]) == (EMCY_LIMIT_POS, 0x81, 1, 99_050)
    sw = sync(node)[1]
    assert sw & 0x0800 and sw & 0x4000 and not sw & 0x8000
    rpdo(node, 0x0080)
    for cw in (0x06, 0x07, 0x0F):
        rpdo(node, cw)
    assert node.state is State.OPERATION_ENABLED   # still on the switch: no new fault
    assert node.gate(3.0) == 0.0 and node.gate(-3.0) == -3.0
    node.on_limit(0)
    assert node.gate(3.0) == 3.0
    node.on_limit(-1)
    assert decode_emcy(io.frames(0x081)[-1])[0] == EMCY_LIMIT_NEG
    assert sync(node)[1] & 0x8800 == 0x8800


def test_limit_switch_outside_operation_enabled_only_flags():
    node, io = make_node()
    nmt(node, 0x01)
    node.on_limit(+1)
    assert node.state is State.SWITCH_ON_DISABLED
    assert sync(node)[1] & 0x4800 == 0x4800
    assert io.frames(0x081) == []


def test_sync_lost_on_real_time_clock():
    node, io = make_node(realtime=True)
    enable(node)
    sync(node, 1)
    rpdo(node, 0x000F)
    io.t_wall += 0.004
    rpdo(node, 0x000F)                        # RPDOs keep coming, SYNCs stopped...
    assert node.state is State.OPERATION_ENABLED
    io.t_wall += 0.002
    rpdo(node, 0x000F)                        # ... for more than 5 periods
    assert node.state is State.FAULT
    code, reg, src, detail = decode_emcy(io.frames(0x081)[-1])
    assert (code, reg, src) == (EMCY_SYNC_LOST, 0x11, 1) and detail >= 5000


def test_injected_fault_persistent_until_cleared():
    node, io = make_node()
    enable(node)
    node.inject_fault(EMCY_HARDWARE, 42, persistent=True)
    assert decode_emcy(io.frames(0x081)[-1]) == (EMCY_HARDWARE, 0x01, 1, 42)
    rpdo(node, 0x0000)
    # resets, and the cause faults it again at once
    rpdo(node, 0x0080)
    assert node.state is State.FAULT
    assert [decode_emcy(d)[0] for d in io.frames(0x081)[-2:]] == [EMCY_ERROR_RESET,
                                                                  EMCY_HARDWARE]
    nmt(node, 0x81)                          # reset node: re-evaluated, still there
    assert node.state is State.FAULT
    assert decode_emcy(io.frames(0x081)[-1])[0] == EMCY_HARDWARE
    node.clear_injected()
    rpdo(node, 0x0000)
    nmt(node, 0x01)
    rpdo(node, 0x0000)
    rpdo(node, 0x0080)
    assert node.state is State.SWITCH_ON_DISABLED


def test_no_second_emcy_while_faulted():
    node, io = make_node(realtime=False)
    enable(node)
    for k in range(5):
        sync(node, k + 1)                    # watchdog
    node.inject_fault(EMCY_HARDWARE, 7)      # another condition while in FAULT: no EMCY
    assert [decode_emcy(d)[0] for d in io.frames(0x081)] == [EMCY_WATCHDOG]
    rpdo(node, 0x0080)
    assert node.state is State.SWITCH_ON_DISABLED


def test_no_emcy_in_stopped():
    node, io = make_node()
    nmt(node, 0x02)
    node.inject_fault()
    assert io.frames(0x081) == []
    assert node.state is State.FAULT


def test_malformed_and_unknown_counted_and_ignored():
    node, io = make_node(7)
    nmt(node, 0x01)
    node.on_frame(frame(0x080, []))                  # SYNC without counter
    node.on_frame(frame(0x080, [0]))                 # counter out of 1..240
    node.on_frame(frame(0x080, [241]))
    node.on_frame(frame(0x207, [0x0F, 0, 0]))        # RPDO DLC 3
    node.on_frame(frame(0x000, [0x01]))              # NMT DLC 1
    assert node.counters["malformed"] == 5
    # SDO request: not here
    node.on_frame(frame(0x607, [0x40, 0, 0x10, 0, 0, 0, 0, 0]))
    node.on_frame(frame(0x307, [0, 0]))              # RPDO2
    node.on_frame(frame(0x123, [1]))                 # no such function
    node.on_frame(frame(0x207, [0x0F, 0, 0, 0], ext=True))
    node.on_frame(frame(0x000, [0x42, 7]))           # unknown NMT command
    assert node.counters["unknown"] == 5
    node.on_frame(frame(0x181, bytes(8)))            # another node's TPDO
    node.on_frame(frame(0x208, [0x0F, 0, 0, 0]))     # another node's RPDO
    assert node.counters["foreign"] == 2
    assert node.state is State.SWITCH_ON_DISABLED
    assert sync(node, 5) is not None                 # still working


def test_sync_counter_gaps_counted():
    node, io = make_node()
    nmt(node, 0x01)
    for c in (1, 2, 3, 5, 6, 240, 1):
        sync(node, c)
    assert node.counters["sync_gaps"] == 2           # 3 -> 5 and 6 -> 240


# ==================================================================== stage, in-process

def make_stage(lockstep: bool = True, host_time_s: float = 0.0002, plant=None,
               **drives):
    from firmware_sim.stage import SimulatedStage
    data = {"clock": {"mode": "lockstep" if lockstep else "realtime",
                      "host_time_s": host_time_s}, "bus": {"interface": "hub"}}
    if drives:
        data["drives"] = drives
    cfg = from_dict(data, "test")
    r = Reactor()
    hub = Hub(r)
    st = SimulatedStage(cfg, r, hub, plant=plant)
    got: list[Frame] = []
    tester = hub.attach("tester", got.append)
    st.start()
    return st, tester, got, r


def cycle(tester, got, mv=(0, 0), counter=1, cw=0x0F):
    n0 = len(got)
    tester.send(0x080, bytes([counter]))
    tps = {f.can_id: decode_tpdo(f.data) for f in got[n0:]
           if f.can_id in (0x181, 0x182)}
    if mv is not None:
        tester.send(0x201, encode_rpdo(cw, mv[0]))
        tester.send(0x202, encode_rpdo(cw, mv[1]))
    return tps


def enable_stage(tester):
    tester.send(0x000, bytes([0x01, 0]))
    for cw in (0x06, 0x07, 0x0F):
        tester.send(0x201, encode_rpdo(cw, 0))
        tester.send(0x202, encode_rpdo(cw, 0))


def test_stage_lockstep_latency_is_the_formula():
    st, tester, got, r = make_stage(host_time_s=0.0002)
    enable_stage(tester)
    for k in range(5):
        cycle(tester, got, (1000, -1000), k + 1)
    cycle(tester, got, None, 6)
    lat = sample_to_actuation_latency_s(BusTiming(), (1, 2), 0.0002, tpdo_bytes=8, rpdo_bytes=4)
    assert lat == pytest.approx({1: 565e-6, 2: 660e-6})
    assert st.lat_stats[0].last == 565
    assert st.lat_stats[1].last == 660


def _rpdo_402(cw: int, units: int) -> bytes:
    return struct.pack("<Hh", cw, units)          # 0x6040 + 0x6071: 4 bytes


def _rpdo_401(cw: int, units: int) -> bytes:
    return struct.pack("<h", units)               # 0x6411:01 only: 2 bytes, no controlword


@pytest.mark.parametrize("drives, tpdo_ids, tpdo_bytes, rpdo, lat_us", [
    # CiA 402 (its EDS's mapping: 0x6064 + 0x6041, 6 bytes, 115 bits; 0x6040 + 0x6071, 4, 95):
    # 2 x 115 + 200 + 95 = 525 us, y one RPDO later: 620
    ({"profile": "cia402"}, {0x181, 0x182}, 6, _rpdo_402, (525, 620)),
    # two nodes per axis: the encoders' 4-byte TPDOs (95 bits) from 3 and 4, the output modules'
    # 2-byte RPDOs (75 bits) to 1 and 2: 2 x 95 + 200 + 75 = 465 us, 540
    ({"profile": "cia401+cia406", "encoder_node_ids": {"x": 3, "y": 4}}, {0x183, 0x184}, 4,
     _rpdo_401, (465, 540)),
])
def test_stage_lockstep_latency_uses_each_nodes_pdo_lengths(drives, tpdo_ids, tpdo_bytes, rpdo, lat_us):
    """The model times the frames as the nodes' mappings make them, not as the bridge's."""
    st, tester, got, r = make_stage(host_time_s=0.0002, **drives)
    tester.send(0x000, bytes([0x01, 0]))
    for k in range(6):
        n0 = len(got)
        tester.send(0x080, bytes([k + 1]))
        tpdos = [f for f in got[n0:] if 0x181 <= f.can_id <= 0x1FF]
        assert {f.can_id for f in tpdos} == tpdo_ids and [len(f.data) for f in tpdos] == [tpdo_bytes] * 2
        for node in (1, 2):
            tester.send(0x200 + node, rpdo((0x06, 0x07, 0x0F)[min(k, 2)], 300 * (k + 1)))
    tester.send(0x080, b"\x07")
    assert (st.lat_stats[0].last, st.lat_stats[1].last) == lat_us
    lat = sample_to_actuation_latency_s(BusTiming(), (1, 2), 0.0002, tpdo_bytes=tpdo_bytes,
                                        rpdo_bytes=len(rpdo(0x0F, 0)))
    assert lat == pytest.approx({1: lat_us[0] * 1e-6, 2: lat_us[1] * 1e-6})
    assert st.n_late_actions == 0
    st.stop()


def test_stage_lockstep_arbitration_independent_of_arrival_order():
    st, tester, got, r = make_stage()
    enable_stage(tester)
    tester.send(0x080, b"\x01")
    tester.send(0x202, encode_rpdo(0x0F, 500))    # y first ...
    tester.send(0x201, encode_rpdo(0x0F, 500))    # ... x wins arbitration anyway
    tester.send(0x080, b"\x02")                   # the commands act during this period
    assert (st.lat_stats[0].last, st.lat_stats[1].last) == (565, 660)


def test_stage_command_acts_at_modelled_time():
    """Reproduce one cycle with the plant directly: the command starts 565 us after the
    sample (x) and 660 us (y), with the configured 200 us host time."""
    from firmware_sim.plant import StagePlant
    from firmware_sim.truth import load_truth
    truth = load_truth(overrides={"encoder.noise_um": 0.0})
    st, tester, got, r = make_stage(plant=StagePlant(truth, seed=0))
    enable_stage(tester)
    cycle(tester, got, (4000, -3000), 1)          # sample at t = 1 ms
    cycle(tester, got, None, 2)                   # sample at t = 2 ms
    ref = StagePlant(truth, seed=0)   # the same steps on the plant's 100 us grid
    ref.advance(1e-3)
    ref.advance(5e-4)
    ref.advance(65e-6)
    ref.set_command((4.0, 0.0))
    ref.advance(35e-6)
    ref.advance(60e-6)
    ref.set_command((4.0, -3.0))
    ref.advance(40e-6)
    ref.advance(3e-4)
    (qx, qy), _ = ref.true_state()
    (sx, sy), _ = st.plant.true_state()
    assert sx == pytest.approx(qx, abs=1e-9) and sy == pytest.approx(qy, abs=1e-9)
    assert qx > 0 and qy < 0


def test_stage_lockstep_deterministic_in_process():
    def run():
        st, tester, got, r = make_stage()
        enable_stage(tester)
        out = []
        for k in range(100):
            tp = cycle(tester, got, (2000 if k < 50 else -2000, 1500), k % 240 + 1)
            out.append((tp[0x181], tp[0x182]))
        return out
    a, b = run(), run()
    assert a == b
    assert [x[0][2] for x in a[1:4]] == [(a[0][0][2] + 1000 * k) & 0xFFFF
                                         for k in (1, 2, 3)]


def test_stage_limit_switch_stops_at_the_stop():
    from firmware_sim.plant import StagePlant
    from firmware_sim.truth import load_truth
    plant = StagePlant(load_truth(), seed=0)
    plant.reset((9.0, 0.0))
    st, tester, got, r = make_stage(plant=plant)
    enable_stage(tester)
    tps = []
    for k in range(300):
        tps.append(cycle(tester, got, (10000, 0), k % 240 + 1))
    emcy = [decode_emcy(f.data) for f in got if f.can_id == 0x081]
    assert emcy and emcy[0][:3] == (EMCY_LIMIT_POS, 0x81, 1)
    assert 99_000 <= emcy[0][3] <= 100_000
    assert st.max_abs_mm[0] <= 10.0
    assert all(t[0x181][0] <= 100_005 for t in tps)
    assert tps[-1][0x181][1] & 0x4808 == 0x4808
    # reset and re-enable on the switch: + does nothing, - drives away
    tester.send(0x201, encode_rpdo(0x80, 0))
    for cw in (0x06, 0x07, 0x0F):
        tester.send(0x201, encode_rpdo(cw, 0))
    x_on = cycle(tester, got, (5000, 0), 1)[0x181][0]
    for k in range(50):
        tp = cycle(tester, got, (5000, 0), k + 2)
    assert tp[0x181][0] <= x_on + 5 and is_state(tp[0x181][1], OP_ENABLED)
    for k in range(200):
        tp = cycle(tester, got, (-5000, 0), k % 240 + 1)
    assert tp[0x181][0] < 99_000 and not tp[0x181][1] & 0x4800


def test_stage_nmt_stop_cancels_pending_command():
    st, tester, got, r = make_stage(host_time_s=0.0005)
    enable_stage(tester)
    cycle(tester, got, (0, 0), 1)
    tester.send(0x080, b"\x02")
    tester.send(0x201, encode_rpdo(0x0F, 9000))   # would act at sample + 865 us
    tester.send(0x000, bytes([0x02, 1]))          # stop node 1 first
    cycle(tester, got, None, 3)
    assert st.plant.command_v[0] == 0.0


# ========================================================================== the process

pytestmark_process = pytest.mark.timeout(60)


def _hb(m, node):
    return m.arbitration_id == 0x700 + node


@pytest.mark.timeout(30)
def test_process_boot_up_and_heartbeat_period(sim_factory):
    """NMT reset node: both nodes' boot-up messages at once, then pre-operational heartbeats
    on the heartbeat period (100 ms) - before the first SYNC on the wall clock, never early;
    from it on (lockstep) on the SYNCs' clock, exactly one per 100 SYNCs. Read off a
    listener's view of the bus in its one order."""
    sim = sim_factory("--lockstep")
    host = sim.host_helper()
    view = BusView(sim.client())
    t_reset = time.perf_counter()
    host.nmt(0x81)                                       # reset node, all: boot-up again
    i = view.find(lambda m: m.arbitration_id == 0x000 and bytes(m.data) == b"\x81\x00")
    assert view.frames(i + 1, 2) == [(0x701, b"\x00"), (0x702, b"\x00")]  # in answer, at once
    # The wall clock: the period counts from the reset's handling, after t_reset; so the
    # k-th heartbeat since is received k periods after t_reset at the earliest.
    j = i + 2
    for k in (1, 2, 3):
        j = view.find(lambda m: _hb(m, 1), j + 1, "heartbeat of node 1")
        assert time.perf_counter() - t_reset >= k * 0.1
        assert view.log[j].data == b"\x7f"              # pre-operational
    # The SYNCs' clock (lockstep: 1 ms of plant time a SYNC; in pre-operational the drives
    # send no TPDO): from the first SYNC, a heartbeat when 100 ms of plant time have passed.
    for _ in range(401):
        host.sync()
    end = view.find_mark(host.mark(), j + 1)
    first = view.find(lambda m: m.arbitration_id == 0x080, j + 1)
    syncs, beats = 0, {1: [], 2: []}
    for m in view.log[first:end]:
        if m.arbitration_id == 0x080:
            syncs += 1
        elif m.arbitration_id in (0x701, 0x702):
            beats[m.arbitration_id - 0x700].append((syncs, bytes(m.data)))
    assert syncs == 401
    assert beats[1] == beats[2] == [(k, b"\x7f") for k in (101, 201, 301, 401)]


@pytest.mark.timeout(30)
def test_process_nmt_transitions_and_tpdo_only_when_operational(sim_factory, sim_yaml):
    """NMT start, stop, pre-operational and reset communication, for one node or all: a node's
    first heartbeat after the command carries its new state, and only an operational node
    answers a SYNC with its TPDO. Read off a listener's view of the bus in its one order,
    up to a marker the host sends after each command: no wait for a time."""
    sim = sim_factory("--config", sim_yaml({"drives": {"heartbeat_ms": 20}}))
    host = sim.host_helper()
    view = BusView(sim.client())

    def nmt(cmd: int, node: int = 0) -> int:
        """Send an NMT command; the view's index of a marker after it."""
        host.nmt(cmd, node)
        return view.find_mark(host.mark())

    def state(node: int, since: int) -> int:
        """The NMT state in ``node``'s first heartbeat after ``since`` (on the view)."""
        return view.log[view.find(lambda m: _hb(m, node), since + 1, f"heartbeat {node}")].data[0]

    def tpdos_after_sync() -> set[int]:
        """The TPDOs the nodes put on the bus in answer to a SYNC (before the marker after
        it: an answer comes at once)."""
        host.sync()
        end = view.find_mark(host.mark())
        sync = max(k for k in range(end) if view.log[k].arbitration_id == 0x080)
        return {m.arbitration_id for m in view.log[sync + 1:end]} & {0x181, 0x182}

    here = view.find_mark(host.mark())
    assert state(1, here) == state(2, here) == 0x7F and tpdos_after_sync() == set()
    here = nmt(0x01, 1)                                  # start node 1 only
    assert state(1, here) == 0x05 and state(2, here) == 0x7F
    assert tpdos_after_sync() == {0x181}
    here = nmt(0x01)
    assert state(2, here) == 0x05 and tpdos_after_sync() == {0x181, 0x182}
    here = nmt(0x02)
    assert state(1, here) == state(2, here) == 0x04 and tpdos_after_sync() == set()
    here = nmt(0x80)
    assert state(1, here) == state(2, here) == 0x7F and tpdos_after_sync() == set()
    here = nmt(0x82, 2)                                  # reset communication: boot-up at once
    cmd = max(k for k in range(here) if view.log[k].arbitration_id == 0x000)
    assert (view.log[cmd + 1].arbitration_id, bytes(view.log[cmd + 1].data)) == (0x702, b"\x00")
    assert state(2, here) == 0x7F


@pytest.mark.timeout(30)
def test_process_402_statuswords(sim_factory):
    sim = sim_factory("--lockstep")
    host = sim.host_helper()
    host.nmt(0x01)
    seen = []
    for cw in (None, 0x0006, 0x0007, 0x000F, 0x0007, 0x0000, 0x0006, 0x000F, 0x0002):
        if cw is not None:
            host.rpdos(cw)
        seen.append(host.cycle()[1][1])
    assert seen[0] == 0x0240 and is_state(seen[0], SOD)
    expected = (READY, SWITCHED_ON, OP_ENABLED, SWITCHED_ON, SOD, READY, OP_ENABLED,
                SOD)
    assert [is_state(sw, m) for sw, m in zip(seen[1:], expected, strict=False)] \
        == [True] * 8
    assert seen[3] == 0x0237


@pytest.mark.timeout(30)
def test_process_command_moves_the_stage(sim_factory):
    sim = sim_factory("--lockstep")
    host = sim.host_helper()
    host.enable()
    start = host.cycle((0, 0))
    for _ in range(200):
        tp = host.cycle((2000, -2000))
    assert tp[1][0] - start[1][0] > 1000               # x forward by > 0.1 mm
    assert tp[2][0] - start[2][0] < -1000              # y backward
    mid = tp
    for _ in range(300):
        tp = host.cycle((-3000, 3000))
    assert tp[1][0] < mid[1][0] and tp[2][0] > mid[2][0]
    assert is_state(tp[1][1], OP_ENABLED) and is_state(tp[2][1], OP_ENABLED)


@pytest.mark.timeout(60)
def test_process_command_moves_the_stage_real_time(sim_factory, sim_yaml):
    """Real time: the commands move the stage and each acts (the stage's latency statistics
    count it), and the drives' sample clock is the wall clock: from one TPDO to the next the
    sample time moved by the wall time between the two SYNCs' arrivals, which the test
    brackets on its own clock (the simulator's: CLOCK_MONOTONIC)."""
    # A watchdog of 10 s (1000 periods of 10 ms; the period sets nothing else here that
    # this test looks at): it is about motion, not the watchdog, and no stall comes near it.
    sim = sim_factory("--config", sim_yaml({"clock": {"period_s": 0.01},
                                            "drives": {"watchdog_periods": 1000}}))
    host = sim.host_helper()
    host.enable()
    start = host.cycle((0, 0))
    n = 150
    seen = []  # per SYNC: perf_counter before it was sent, x's sample time, after its TPDOs
    for k in range(n):
        t_sync = time.perf_counter()
        # 1.5 V: the springs hold the stage far from the limit switches however long it runs
        tp = host.cycle((1500, 1500))
        seen.append((t_sync, tp[1][2], time.perf_counter()))
        assert is_state(tp[1][1], OP_ENABLED) and is_state(tp[2][1], OP_ENABLED)
        time.sleep(0.003 if k % 3 == 0 else 0.0005)     # cycles of different lengths
    assert tp[1][0] - start[1][0] > 1000 and tp[2][0] - start[2][0] > 1000   # > 0.1 mm
    for (a0, sa, a1), (b0, sb, b1) in zip(seen, seen[1:]):
        # SYNC a arrived in [a0, a1], SYNC b in [b0, b1]: their distance in us, +-2 rounding
        lo, hi = (b0 - a1) * 1e6 - 2, (b1 - a0) * 1e6 + 2
        step = (sb - sa) & 0xFFFF                        # the u16 sample time's step
        assert any(lo <= step + 65536 * w <= hi for w in range(int(hi) // 65536 + 1)), (step, lo, hi)
    sim.stop()
    assert sim.returncode == 0
    # every command acts before the next SYNC but one arrives: all but the last two of the
    # n + 2 (enable, start, the n cycles) have acted, on any machine
    assert sim.stats["stage"]["latency_us"]["x"]["n"] >= n


# The process watchdog tests use 50 periods (of wall time without an RPDO, or 50 SYNCs).
# They bound each time by what the test itself measured on its clock (the simulator's:
# CLOCK_MONOTONIC): a slow machine may let the wall-clock arm trip first, but no load can
# fail them. The exact logic is tested on DriveNode and the in-process stage above.
WD_PERIODS = 50
WD_S = WD_PERIODS * 0.001
WD = {"drives": {"watchdog_periods": WD_PERIODS}}


def _wait_emcys(host, nodes=(1, 2)) -> float:
    """Read until every node in ``nodes`` has sent an EMCY; perf_counter then."""
    end = time.monotonic() + HANG_S
    while {e[2] for e in host.emcys()} < set(nodes):
        assert time.monotonic() < end, f"EMCYs {host.emcys()} after {HANG_S} s"
        host.recv(0.5)
    return time.perf_counter()


@pytest.mark.timeout(30)
def test_process_watchdog_trips_when_commands_stop(sim_factory, sim_yaml):
    """Real time, SYNCs go on, RPDOs stop: each drive trips its watchdog (statusword bit 8,
    EMCY 0x8250 with the time since the last RPDO) at the 50th SYNC at the latest, and not
    before the 50th SYNC or 50 periods of wall time after that RPDO. The period is 100 ms
    here, so that the SYNC count (the host sends them as fast as it can) is what trips."""
    wd_s = WD_PERIODS * 0.1
    sim = sim_factory("--config", sim_yaml({"clock": {"period_s": 0.1}, **WD}))
    host = sim.host_helper()
    t_rpdo = time.perf_counter()       # before the RPDOs: the last, enabling, feeds the watchdog
    host.enable()
    spans, faulted = [], {}  # per SYNC: perf_counter before it, after its TPDOs; node: SYNC
    for k in range(1, WD_PERIODS + 1):                 # SYNCs as fast as the host goes
        t0 = time.perf_counter()
        tp = host.cycle(None)
        spans.append((t0, time.perf_counter()))
        for n in (1, 2):
            if is_state(tp[n][1], FAULT) and n not in faulted:
                faulted[n] = k
                assert tp[n][1] & 0x0100                 # bit 8: watchdog tripped
        if len(faulted) == 2:
            break
    assert set(faulted) == {1, 2}                      # by the 50th SYNC
    t_handled = spans[0][1]  # the RPDOs were handled before SYNC 1, so before its TPDOs
    for n, k in faulted.items():
        t0_k, t1_k = spans[k - 1]
        # not before its time: the 50th SYNC, or the wall clock 50 ms after the RPDO came
        assert k == WD_PERIODS or t1_k - t_rpdo >= wd_s, (n, k, t1_k - t_rpdo)
        (code, reg, src, detail), = host.emcys(n)
        assert (code, reg, src) == (EMCY_WATCHDOG, 0x11, n)
        # the detail, from the RPDO's handling (in [t_rpdo, t_handled]) to the trip: on the
        # wall clock 5 s after the RPDO came (>= t_rpdo), or at SYNC k's arrival (>= t0_k);
        # either way before SYNC k's TPDOs (<= t1_k)
        lo = min(wd_s - (t_handled - t_rpdo), t0_k - t_handled)
        assert lo * 1e6 - 2 <= detail <= (t1_k - t_rpdo) * 1e6 + 2, (n, k, lo, detail)


@pytest.mark.timeout(30)
def test_process_watchdog_trips_on_wall_time_without_syncs(sim_factory, sim_yaml):
    """Real time, the host's RPDOs (enabling the drives), one SYNC, then nothing: both trip their
    watchdogs on the wall clock, 50 ms after the RPDOs came - never earlier -, and each
    EMCY's detail is that time."""
    sim = sim_factory("--config", sim_yaml(WD))
    host = sim.host_helper()
    t_rpdo = time.perf_counter()       # before the RPDOs: the last, enabling, feeds the watchdog
    host.enable()
    host.cycle(None)     # one SYNC (not 50): its TPDOs say the RPDOs have been handled
    t_handled = time.perf_counter()
    t_emcy = _wait_emcys(host)                         # then nothing: no SYNC, no RPDO
    assert t_emcy - t_rpdo >= WD_S
    for n in (1, 2):
        (code, reg, src, detail), = host.emcys(n)
        assert (code, reg, src) == (EMCY_WATCHDOG, 0x11, n)
        # from the RPDO's handling (in [t_rpdo, t_handled]) to 50 ms after it came (>= t_rpdo),
        # before the EMCY arrived
        assert (WD_S - (t_handled - t_rpdo)) * 1e6 - 2 <= detail <= (t_emcy - t_rpdo) * 1e6 + 2


@pytest.mark.timeout(40)
def test_process_limit_switch(sim_factory):
    sim = sim_factory("--lockstep")
    host = sim.host_helper()
    host.enable()
    xs = []
    for _ in range(1500):
        tp = host.cycle((10000, 0))
        xs.append(tp[1][0])
        if host.emcys(1):
            break
    for _ in range(100):                               # let it coast into the stop
        tp = host.cycle((10000, 0))
        xs.append(tp[1][0])
    (code, reg, src, detail), = host.emcys(1)
    assert (code, reg, src) == (EMCY_LIMIT_POS, 0x81, 1) and 99_000 <= detail <= 100_000
    assert max(xs) <= 100_005                          # 10 mm + encoder noise
    sw = tp[1][1]
    assert is_state(sw, FAULT) and sw & 0x0800 and sw & 0x4000
    assert is_state(tp[2][1], OP_ENABLED)              # the other axis runs on
    # fault reset on the switch, re-enable: pushing on does nothing, backing off works
    host.rpdo(1, 0x0080)
    tp = host.cycle((0, 0))
    assert is_state(tp[1][1], SOD) and tp[1][1] & 0x4800 == 0x4800
    assert host.emcys(1)[-1] == (EMCY_ERROR_RESET, 0, 1, 0)
    for cw in (0x06, 0x07, 0x0F):
        host.rpdo(1, cw)
    x_on = host.cycle((10000, 0))[1][0]
    for _ in range(50):
        tp = host.cycle((10000, 0))
    assert tp[1][0] <= x_on + 5 and is_state(tp[1][1], OP_ENABLED)
    for _ in range(300):
        tp = host.cycle((-5000, 0))
    assert tp[1][0] < 99_000 and not tp[1][1] & 0x4800
    sim.stop()
    assert sim.stats["stage"]["max_abs_position_mm"][0] <= 10.0


@pytest.mark.timeout(30)
def test_process_fault_latched_until_reset(sim_factory):
    sim = sim_factory("--lockstep")
    host = sim.host_helper()
    host.enable()
    host.cycle((0, 0))
    for _ in range(6):
        # no RPDOs: watchdog by SYNC count
        tp = host.cycle(None)
    assert is_state(tp[1][1], FAULT)
    for cw in (0x0006, 0x0007, 0x000F, 0x000F):
        tp = host.cycle((3000, 3000), cw=cw)
    tp = host.cycle(None)
    assert is_state(tp[1][1], FAULT) and is_state(tp[2][1], FAULT)
    host.rpdos(0x0080)
    tp = host.cycle(None)
    assert is_state(tp[1][1], SOD) and not tp[1][1] & 0x0100
    host.drain(0.05)
    assert host.emcys(1)[-1][0] == EMCY_ERROR_RESET
    host.rpdos(0x0006)
    host.rpdos(0x000F)
    tp = host.cycle((0, 0))
    assert is_state(tp[1][1], OP_ENABLED)


def _lockstep_run(sim_factory) -> list[tuple[int, int, int, int]]:
    sim = sim_factory("--lockstep", "--seed", "3")
    host = sim.host_helper()
    host.enable()
    out = []
    for k in range(200):
        mv = (int(3000 * (1 if (k // 50) % 2 == 0 else -1)),
              int(1500 * ((k % 40) - 20) / 20))
        tp = host.cycle(mv)
        out.append((tp[1][0], tp[2][0], tp[1][2], tp[2][2]))
    sim.stop()
    return out


@pytest.mark.timeout(40)
def test_process_lockstep_is_deterministic(sim_factory):
    a = _lockstep_run(sim_factory)
    b = _lockstep_run(sim_factory)
    assert a == b
    assert len({x[0] for x in a}) > 50                 # it did move
    dt = [(b2[2] - b1[2]) & 0xFFFF for b1, b2 in zip(a, a[1:], strict=False)]
    assert set(dt) == {1000}                            # one period per SYNC, exactly


@pytest.mark.timeout(30)
def test_process_malformed_and_unknown_frames_ignored(sim_factory):
    sim = sim_factory("--lockstep")
    host = sim.host_helper()
    host.enable()
    host.cycle((0, 0))
    bad = [(0x080, []), (0x080, [0]), (0x080, [1, 2]), (0x201, [0x0F, 0, 0]),
           (0x201, [0x0F, 0, 0, 0, 0]), (0x000, [0x01]), (0x000, [0x01, 0, 0])]
    unknown = [(0x601, [0x40, 0, 0x10, 0, 0, 0, 0, 0]), (0x301, [1, 2]), (0x123, [1]),
               (0x000, [0x55, 1])]
    for cid, data in bad + unknown:
        host.send(cid, data)
    host.send(0x201, [0x0F, 0, 0x10, 0x27], extended=True)
    for _ in range(20):
        tp = host.cycle((1000, 1000))
    assert is_state(tp[1][1], OP_ENABLED)              # still working
    sim.stop()
    x = sim.stats["stage"]["nodes"]["x"]
    y = sim.stats["stage"]["nodes"]["y"]
    # SYNC and NMT reach both nodes; the RPDOs are node 1's
    assert x["malformed"] == 7 and y["malformed"] == 5
    # unknown: 0x601, 0x301 and the NMT command 0x55 are addressed to node 1; 0x123 and
    # the extended frame are nobody's
    assert x["unknown"] == 5 and y["unknown"] == 2
    assert sim.stats["bus"]["errors"] == 0


def test_stage_real_time_measures_host_time_and_late_rpdo_acts_late(vclock):
    """Real-time clock: the command acts at sample + TPDOs + host time + RPDOs (id order), the
    host time measured on the wall clock from the flush of the cycle's TPDOs to the RPDO's
    arrival; so an RPDO that comes late acts late. The wall clock is the simulator's virtual
    one (moved by the test), so every time here is exact."""
    st, tester, got, r = make_stage(lockstep=False)
    enable_stage(tester)

    def sync(counter: int) -> tuple[int, float]:
        vclock.advance(0.002)
        tester.send(0x080, bytes([counter]))       # sampled on arrival
        t_sample_us = st._cycle.t_sample_us
        vclock.advance(40e-6)                      # the rest of the loop pass, then ...
        st.hub.flush()                             # ... the TPDOs are handed out
        tpdos = [f for f in got if f.can_id in (0x181, 0x182)][-2:]
        assert [f.t_out for f in tpdos] == [vclock()] * 2
        return t_sample_us, vclock()

    def rpdo(node: int, t_out: float, host_s: float, mv: int) -> float:
        vclock.advance_to(t_out + host_s)
        tester.send(0x200 + node, encode_rpdo(0x0F, mv))
        return st.host_stats.last                  # the host time the stage measured, us

    # both RPDOs 300 us after the flush: x after the TPDOs (2 x 135 us), the host time and
    # its own 95 us; y after x's (arbitration). From the sample (40 us before the flush) or
    # with the configured host time (200 us) every number here would differ.
    t1, out1 = sync(1)
    assert rpdo(1, out1, 300e-6, 1000) == pytest.approx(300, abs=1e-6)
    assert rpdo(2, out1, 300e-6, 1000) == pytest.approx(300, abs=1e-6)
    st.advance_to(t1 + 1200)
    assert (st.lat_stats[0].last, st.lat_stats[1].last) == (665, 760)
    assert st.plant.command_v == (1.0, 1.0)
    # y's RPDO 500 us after x's: it acts 500 us later than x, at 270 + 800 + 95 us
    t2, out2 = sync(2)
    rpdo(1, out2, 300e-6, 2000)
    assert rpdo(2, out2, 800e-6, 3000) == pytest.approx(800, abs=1e-6)
    st.advance_to(t2 + 1164)
    assert st.plant.command_v == (2.0, 1.0)        # x has acted, y not yet
    st.advance_to(t2 + 1165)
    assert st.plant.command_v == (2.0, 3.0)
    assert (st.lat_stats[0].last, st.lat_stats[1].last) == (665, 1165)
    assert st.n_late_actions == 0
    st.stop()


def test_stage_real_time_watchdog_acts_on_time_through_a_stalled_simulator(vclock):
    """A real drive's watchdog is a hardware timer. When this process stalls (the VM, a
    debugger) and the plant catches up over the gap, the held command acts only until the
    watchdog's deadline, not for the whole gap: the stage ends where a simulator that never
    stalled (its loop running its timers on time) ends, with the same EMCY."""

    def run(stall: bool):
        st, tester, got, r = make_stage(lockstep=False)
        enable_stage(tester)
        vclock.advance(0.001)
        tester.send(0x080, b"\x01")
        tester.send(0x201, encode_rpdo(0x0F, 3000))    # 3 V on X, then nothing
        tester.send(0x202, encode_rpdo(0x0F, 0))
        if stall:
            vclock.advance(0.1)                         # the simulator stalls for 100 ms
        else:
            r.run(until=vclock() + 0.1)                 # its loop runs, on time
        st.advance_to(st.now_us())                      # (and catches up)
        emcys = [(decode_emcy(f.data), st.wall_us(f.t)) for f in got if f.can_id in (0x081, 0x082)]
        out = (st.plant.true_state(), [(n.watchdog_tripped, n.output_v) for n in st.nodes], emcys)
        st.stop()
        return out

    (q_stall, v_stall), nodes_stall, emcy_stall = run(stall=True)
    (q_live, v_live), nodes_live, emcy_live = run(stall=False)
    assert nodes_stall == nodes_live == [(True, 0.0), (True, 0.0)]
    # both EMCYs 0x8250, each after the 5 ms watchdog (its detail); the live loop sends them
    # at the deadline (6 ms), the stalled one when it catches up
    assert sorted(e for e, _ in emcy_stall) == sorted(e for e, _ in emcy_live) == [
        (EMCY_WATCHDOG, 0x11, 1, 5000), (EMCY_WATCHDOG, 0x11, 2, 5000)]
    assert [t for _, t in emcy_live] == [6000, 6000]
    assert q_stall == pytest.approx(q_live, abs=1e-9) and v_stall == pytest.approx(v_live, abs=1e-9)
    # 3 V for 100 ms would move X by several mm; for the watchdog's 5 ms it is a fraction of
    # a millimetre
    assert 0.0 < q_stall[0] < 0.5


# ================================================================== lockstep heartbeats

def _lockstep_heartbeats(st, tester, got, r, n_syncs: int, at_sync=None):
    """Run ``n_syncs`` lockstep cycles; returns the frames after each SYNC (a list per
    SYNC, the SYNC first) and calls ``at_sync(k)`` after SYNC k's cycle."""
    cycles = []
    for k in range(1, n_syncs + 1):
        n0 = len(got)
        tester.send(0x080, bytes([(k - 1) % 240 + 1]))
        cycles.append([0x080] + [f.can_id for f in got[n0:]])
        tester.send(0x201, encode_rpdo(0x0F, 0))
        tester.send(0x202, encode_rpdo(0x0F, 0))
        if at_sync is not None:
            at_sync(k)
    return cycles


def _beats(cycles, node_id: int) -> list[int]:
    return [k for k, ids in enumerate(cycles, 1) if 0x700 + node_id in ids]


def test_stage_lockstep_heartbeats_count_syncs_not_wall_time(vclock):
    """Before the first SYNC the heartbeats run on the wall clock (the simulator's, virtual
    here: exact); from it on they count SYNCs, and wall time passing changes nothing."""
    st, tester, got, r = make_stage()
    r.run(until=vclock() + 0.25)
    assert [(f.data, st.wall_us(f.t)) for f in got if f.can_id == 0x701] == [
        (b"\x00", 0), (b"\x7f", 100_000), (b"\x7f", 200_000)]
    enable_stage(tester)

    def stall(k):
        # 1.5 s of wall time pass (the loop running), no plant time: short of the 2 s
        # without a SYNC that would hand the heartbeat back to the wall clock
        if k == 150:
            r.run(until=vclock() + 1.5)

    n_before = len(got)
    cycles = _lockstep_heartbeats(st, tester, got, r, 450, stall)
    assert _beats(cycles, 1) == _beats(cycles, 2) == [101, 201, 301, 401]
    # the order within a cycle: SYNC, the TPDOs and the heartbeats, each in id order
    assert cycles[100] == [0x080, 0x181, 0x182, 0x701, 0x702]
    assert all(ids == [0x080, 0x181, 0x182] for k, ids in enumerate(cycles, 1)
               if k not in (101, 201, 301, 401))
    assert len(got) - n_before == sum(len(c) - 1 for c in cycles)  # nothing in between
    st.stop()


def test_stage_lockstep_heartbeat_restarts_with_a_node_reset():
    st, tester, got, r = make_stage()
    enable_stage(tester)

    def reset_y(k):
        if k == 150:
            tester.send(0x000, bytes([0x81, 2]))       # boot-up now, pre-operational

    cycles = _lockstep_heartbeats(st, tester, got, r, 400, reset_y)
    assert _beats(cycles, 1) == [101, 201, 301]
    # a period of SYNCs after the reset
    assert _beats(cycles, 2) == [101, 250, 350]
    hb_y = [f.data for f in got if f.can_id == 0x702]
    assert hb_y[-3:] == [b"\x00", b"\x7f", b"\x7f"]    # boot-up, then pre-operational
    st.stop()


def test_stage_lockstep_heartbeat_stop_on_the_fault_clock():
    from firmware_sim.faults import FaultInjector, parse_cli

    st, tester, got, r = make_stage()
    inj = FaultInjector([parse_cli("heartbeat_stop:axis=x,at=0.25,for=0.3")],
                        hub=st.hub, stage=st, log=io.StringIO()).install()
    enable_stage(tester)
    cycles = _lockstep_heartbeats(st, tester, got, r, 700)
    # SYNC n is at (n - 1) ms on the fault clock: the window holds SYNCs 251..550
    assert _beats(cycles, 1) == [101, 201, 601]
    assert _beats(cycles, 2) == [101, 201, 301, 401, 501, 601]
    assert inj.counts["heartbeats_suppressed"] == 3
    st.stop()


def test_stage_lockstep_heartbeat_back_on_the_wall_clock_when_the_host_is_done(vclock):
    """A host's run ends with NMT stop (or pre-operational): the next host, which waits for
    heartbeats before its first SYNC, finds the nodes at once and then every period (of the
    simulator's wall clock, virtual here: exact)."""
    st, tester, got, r = make_stage()
    enable_stage(tester)
    _lockstep_heartbeats(st, tester, got, r, 150)
    n0 = len(got)
    r.run(until=vclock() + 0.25)  # SYNCs stopped, nodes still operational
    assert not [f for f in got[n0:] if f.can_id in (0x701, 0x702)]  # a stall changes nothing
    tester.send(0x000, bytes([0x02, 0]))  # NMT stop, all nodes
    t_stop = vclock()
    assert [f.data for f in got[n0:] if f.can_id == 0x701] == [b"\x04"]  # at once
    r.run(until=t_stop + 0.25)
    beats = [(f.data, round((f.t - t_stop) * 1e3, 6)) for f in got[n0:] if f.can_id == 0x701]
    assert beats == [(b"\x04", 0.0), (b"\x04", 100.0), (b"\x04", 200.0)]  # ms after the stop
    st.stop()
