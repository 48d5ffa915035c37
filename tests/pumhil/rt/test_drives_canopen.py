"""Drives on standard CANopen layouts (issue 16): the TPDO decoded from the mapping commissioning
configured; a module without a state machine gets the host's (0 V unless enabled, an EMCY is a
fault) and a sample time from the SYNC clock; two nodes per axis both heard before a start."""

from __future__ import annotations

import struct
from dataclasses import fields

import can

from pumhil.protocol.definitions import State
from pumhil.protocol.pdo_layout import AxisLayout, rpdo_layout, tpdo_layout
from pumhil.protocol.profiles import CIA401_RPDO, CIA402_RPDO, CIA402_TPDO, CIA406_TPDO
from pumhil.rt.drives import Drives, _mono, open_bus


def _pair(channel: str, layouts) -> tuple[Drives, can.BusABC]:
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    return Drives(host, (1, 2), layouts=layouts), can.Bus(interface="virtual", channel=channel)


def _module(out: int, enc: int) -> AxisLayout:
    return AxisLayout(tpdo_layout(0x180 + enc, CIA406_TPDO), rpdo_layout(0x200 + out, CIA401_RPDO, 3276.7),
                      tuple(sorted({out, enc})), sync_period_us=500)


def test_cia402_tpdo_from_its_mapping():
    lay = tuple(AxisLayout(tpdo_layout(0x180 + n, CIA402_TPDO), rpdo_layout(0x200 + n, CIA402_RPDO["torque"], 100.0),
                           (n,)) for n in (1, 2))
    d, drive = _pair("canopen-402", lay)
    try:
        for n, counts in ((1, -5), (2, 7)):
            drive.send(can.Message(arbitration_id=0x180 + n, data=struct.pack("<iH", counts, 0x0237),
                                   is_extended_id=False))
        d.send_sync(1)
        assert d.receive_samples(_mono() + 1_000_000_000)
        assert d.counts == [-5, 7] and d.status == [0x0237, 0x0237] and d.sample_us == [1000, 1000]
        d.send_rpdos(0x000F, 0.5, 0x000F, -0.5)
        got = [drive.recv(1.0) for _ in range(3)]  # the SYNC, then the RPDOs
        assert [(m.arbitration_id, bytes(m.data)) for m in got[1:]] == [
            (0x201, struct.pack("<Hh", 0x000F, 50)), (0x202, struct.pack("<Hh", 0x000F, -50))]
    finally:
        drive.shutdown()
        d.bus.shutdown()


def test_module_axis_host_state_machine():
    d, drive = _pair("canopen-401", (_module(1, 3), _module(2, 4)))
    try:
        assert d.node_ids == (1, 3, 2, 4)
        d.send_rpdos(0x000F, 5.0, 0x0006, 5.0)  # X: enable from switch-on-disabled does nothing
        assert d.host_state == [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON]
        for cw in (0x0006, 0x0007, 0x000F):
            d.send_rpdos(cw, 5.0, cw, 5.0)
        assert d.host_state == [State.OPERATION_ENABLED, State.OPERATION_ENABLED]
        sent = [drive.recv(1.0) for _ in range(8)]
        x = [struct.unpack("<h", m.data)[0] for m in sent if m.arbitration_id == 0x201]
        assert x == [0, 0, 0, 16384]  # 5 V at 3276.7 per V, only once enabled
        d.send_sync(1)
        d.send_sync(2)
        drive.send(can.Message(arbitration_id=0x183, data=struct.pack("<I", 0xFFFFFFFE), is_extended_id=False))
        drive.send(can.Message(arbitration_id=0x184, data=struct.pack("<i", 12), is_extended_id=False))
        assert d.receive_samples(_mono() + 1_000_000_000)
        assert d.counts == [-2, 12] and d.sample_us == [1000, 1000] and d.status == [0x0237, 0x0237]
        # the encoder node's EMCY faults its axis
        drive.send(can.Message(arbitration_id=0x084, data=struct.pack("<HBBi", 0x8250, 0x11, 4, 0),
                               is_extended_id=False))
        d.drain()
        assert d.host_state[1] is State.FAULT
        d.send_rpdos(0x000F, 5.0, 0x000F, 5.0)
        last_y = [m for m in (drive.recv(1.0) for _ in range(4)) if m is not None and m.arbitration_id == 0x202]
        assert struct.unpack("<h", last_y[-1].data)[0] == 0
    finally:
        drive.shutdown()
        d.bus.shutdown()


def test_two_nodes_per_axis_are_both_waited_for():
    d, drive = _pair("canopen-hb", (_module(1, 3), _module(2, 4)))
    try:
        for n in (1, 2, 4):
            drive.send(can.Message(arbitration_id=0x700 + n, data=b"\x7f", is_extended_id=False))
        assert d.wait_heartbeats(0.2) == [0]  # node 3, X's encoder, is silent
    finally:
        drive.shutdown()
        d.bus.shutdown()


def test_layouts_reach_the_loops_drives_through_its_spec():
    from pumhil.rt import loop

    assert "layouts" in {f.name for f in fields(loop.LoopSpec)}
    lay = (_module(1, 3), _module(2, 4))
    bus = open_bus({"interface": "virtual", "channel": "canopen-kw"})
    try:
        assert Drives(bus, (1, 2), layouts=lay).layouts == lay
        assert Drives(bus, (1, 2)).layouts[0].nodes == (1,)  # the bridge by default
    finally:
        bus.shutdown()


def _enc_tpdo(node: int, counts: int) -> can.Message:
    return can.Message(arbitration_id=0x180 + node, data=struct.pack("<i", counts), is_extended_id=False)


def test_an_untimed_tpdo_after_its_window_is_late_not_the_next_cycles_sample():
    """A 406 encoder's TPDO has no sample time: one that missed its window (a stall) is taken
    as that late one when it comes, in lockstep's next window (no drain between), so the
    loop does not run a cycle behind from then on."""
    d, drive = _pair("canopen-owed", (_module(1, 3), _module(2, 4)))
    try:
        drive.send(_enc_tpdo(3, 100))                         # cycle k: Y's is late
        assert d.receive_samples(_mono() + 2_000_000) is False
        drive.send(_enc_tpdo(4, 200))                         # Y's of cycle k, late
        drive.send(_enc_tpdo(3, 101))                         # cycle k+1
        drive.send(_enc_tpdo(4, 201))
        assert d.receive_samples(_mono() + 500_000_000) is True
        assert d.counts == [101, 201] and d.late_tpdos == 1
        drive.send(_enc_tpdo(3, 102))                         # in step again
        drive.send(_enc_tpdo(4, 202))
        assert d.receive_samples(_mono() + 500_000_000) is True and d.counts == [102, 202]
    finally:
        drive.shutdown()
        d.bus.shutdown()


def test_an_owed_tpdo_that_never_comes_is_settled_by_the_next_drain():
    d, drive = _pair("canopen-owed-lost", (_module(1, 3), _module(2, 4)))
    try:
        drive.send(_enc_tpdo(3, 100))
        assert d.receive_samples(_mono() + 2_000_000) is False   # Y's TPDO lost for good
        d.drain()                                                # real time: before the SYNC
        drive.send(_enc_tpdo(3, 101))
        drive.send(_enc_tpdo(4, 201))
        assert d.receive_samples(_mono() + 500_000_000) is True and d.counts == [101, 201]
        assert d.late_tpdos == 0
    finally:
        drive.shutdown()
        d.bus.shutdown()
