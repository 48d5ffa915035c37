"""Commissioning over the bus against firmware_sim's standard nodes (its own object
dictionaries and SDO servers, built from the same EDS files): the mappings written and read
back, the layouts the loop gets; and each bad answer - an abort, a wrong device, a wrong EDS,
a mapping that does not fit - named by node and object, with its exit code."""

from __future__ import annotations

import time

import can
import pytest
from procs import SimServer

from pumhil.config import load_stage
from pumhil.exitcodes import EXIT_BAD_INPUT, EXIT_BUS_FAILURE
from pumhil.ops.commission import CommissionError, build_plan, commission
from pumhil.protocol.pdo_codec import ABSENT, rpdo_encoder, tpdo_decoder

pytestmark = pytest.mark.process


def _bus(sim: SimServer) -> can.BusABC:
    return can.Bus(interface="socketcand", host="127.0.0.1", port=sim.port, channel="vcan0",
                   ignore_config=True)


def _run(profile: str, *sim_args: str, overrides: tuple[str, ...] = ()):
    stage = load_stage(overrides=[f"drives.profile={profile}", *overrides])
    plan = build_plan(stage)
    assert plan is not None
    sim = SimServer("--profile", profile, *sim_args, realtime=False)
    bus = _bus(sim)
    try:
        return commission(plan, bus)
    finally:
        bus.shutdown()
        sim.close()


def test_cia402_commissioned_and_read_back():
    done = _run("cia402", overrides=("drives.setpoint=velocity",))
    x, y = done.layouts
    assert (x.tpdo.cob_id, x.rpdo.cob_id, y.tpdo.cob_id, y.rpdo.cob_id) == (0x181, 0x201, 0x182, 0x202)
    assert x.tpdo.struct_format == "<iH" and x.rpdo.struct_format == "<Hi"
    assert tpdo_decoder(x.tpdo)(bytes([1, 0, 0, 0, 0x37, 0x02])) == (1, 0x0237, ABSENT)
    assert rpdo_encoder(x.rpdo)(0x000F, 1.0) == bytes([0x0F, 0, 0x10, 0x27, 0, 0])
    assert any("identity vendor id 0x00000ACE, product code 0x00000402" in line for line in done.lines)
    assert any("0x60FF:00 Target velocity" in line for line in done.lines)


def test_cia401_cia406_one_node_per_axis():
    done = _run("cia401+cia406")
    x, _ = done.layouts
    assert x.host_state_machine and x.rpdo.struct_format == "<h" and x.tpdo.struct_format == "<i"


def test_identity_mismatch_names_node_and_object():
    with pytest.raises(CommissionError) as e:
        _run("cia402", "--od-value", "2:0x1018:2=0x1234")
    assert e.value.exit_code == EXIT_BUS_FAILURE
    assert "node 2 (axis y, drive): 0x1018:02 Product code: identity mismatch" in str(e.value)
    assert "0x00001234" in str(e.value)


def test_sdo_abort_decoded():
    with pytest.raises(CommissionError) as e:
        _run("cia402", "--sdo-abort", "1:0x1A00:2=0x06040042")
    assert e.value.exit_code == EXIT_BUS_FAILURE
    assert str(e.value) == ("node 1 (axis x, drive): 0x1A00:02 Mapped object 2: SDO abort 0x06040042 "
                            "(PDO length exceeded)")


def test_mapping_refused_by_the_device_while_operational():
    """A node that is operational refuses PDO parameters (CiA 301): the device's own abort."""
    stage = load_stage(overrides=["drives.profile=cia402"])
    plan = build_plan(stage)
    sim = SimServer("--profile", "cia402", realtime=False)
    bus = _bus(sim)
    try:
        bus.send(can.Message(arbitration_id=0, data=[0x01, 1], is_extended_id=False))
        with pytest.raises(CommissionError, match=r"node 1 .*0x1800:01 .*0x08000022"):
            commission(plan, bus)
    finally:
        bus.shutdown()
        sim.close()


def test_wrong_eds_is_bad_input(tmp_path):
    stage = load_stage(overrides=["drives.profile=cia402", "drives.x.eds=cia406-encoder.eds"])
    with pytest.raises(CommissionError) as e:
        build_plan(stage)
    assert e.value.exit_code == EXIT_BAD_INPUT
    assert str(e.value).startswith("node 1 (axis x, drive): ")
    assert str(e.value).endswith("cia406-encoder.eds: TPDO1 0x1A00: object 0x6064:00 is not in the EDS")
    missing = load_stage(overrides=["drives.profile=cia402", f"drives.y.eds={tmp_path / 'no.eds'}"])
    with pytest.raises(CommissionError, match="node 2 .*no such EDS"):
        build_plan(missing)



def test_two_nodes_per_axis_the_output_modules_own_tpdo_is_switched_off():
    """The 401+406 I/O module's EDS enables TPDO1 (its encoder); used as an axis' output module
    beside an encoder node, commissioning disables it, and the node sends nothing on SYNC."""
    io = "configs/devices/cia401-406-io.eds"
    overrides = ("drives.x.encoder_node_id=3", "drives.y.encoder_node_id=4",
                 f"drives.x.eds={io}", f"drives.y.eds={io}")
    stage = load_stage(overrides=["drives.profile=cia401+cia406", *overrides])
    plan = build_plan(stage)
    assert plan is not None
    out_x = next(n for n in plan.nodes if n.node_id == 1)
    assert (0x1800, 1, 0x181 | 0x8000_0000) in [(w.index, w.sub, w.value) for w in out_x.writes]
    enc_x = next(n for n in plan.nodes if n.node_id == 3)
    # the encoder module: an RPDO only where its EDS has one, and then switched off
    assert [(w.sub, w.value) for w in enc_x.writes if w.index == 0x1400] == (
        [(1, 0x203 | 0x8000_0000)] if 0x1400 in enc_x.od else [])
    sim = SimServer("--profile", "cia401+cia406", "--eds-x", io, "--eds-y", io, "--encoder-node-x", "3",
                    "--encoder-node-y", "4", realtime=False)
    bus = _bus(sim)
    try:
        commission(plan, bus)
        for n in (1, 2, 3, 4):
            bus.send(can.Message(arbitration_id=0, data=[0x01, n], is_extended_id=False))  # NMT start
        seen: set[int] = set()
        for c in range(1, 6):
            bus.send(can.Message(arbitration_id=0x80, data=[c], is_extended_id=False))       # SYNC
            end = time.monotonic() + 1.0
            while time.monotonic() < end and not {0x183, 0x184} <= seen:
                m = bus.recv(0.2)
                if m is not None:
                    seen.add(m.arbitration_id)
        assert {0x183, 0x184} <= seen            # the encoder nodes' TPDOs
        assert not seen & {0x181, 0x182}         # none from the output modules
    finally:
        bus.shutdown()
        sim.close()
