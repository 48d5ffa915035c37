"""PDO layouts from mappings: the bridge's EDS gives today's codec exactly; other mappings
decode and encode as hand-worked; mappings the loop cannot use are refused by name."""

from __future__ import annotations

import struct

import pytest

from pumhil.config.stage import REPO_CONFIGS
from pumhil.protocol import codec
from pumhil.protocol.eds import EdsError, check_mapping, default_mapping, eds_identity, load_eds
from pumhil.protocol.pdo_codec import ABSENT, rpdo_encoder, tpdo_decoder
from pumhil.protocol.pdo_layout import MappingError, mapping_entry, rpdo_layout, split_entry, tpdo_layout
from pumhil.protocol.profiles import CIA402_RPDO, CIA402_TPDO, bridge_axis_layout
from pumhil.protocol.sdo_abort import decode_sdo_abort

DEVICES = REPO_CONFIGS / "devices"


def test_entry_round_trip():
    assert mapping_entry(0x6411, 1, 16) == 0x64110110
    assert split_entry(0x60FF0020) == (0x60FF, 0, 32)


def test_bridge_eds_mapping_is_the_protocol_codec():
    od = load_eds(DEVICES / "pumhil-bridge.eds", 1)
    t = tpdo_layout(0x181, default_mapping(od, 0x1A00))
    r = rpdo_layout(0x201, default_mapping(od, 0x1600), 1000.0)
    assert (t, r) == (bridge_axis_layout(1).tpdo, bridge_axis_layout(1).rpdo)
    assert tpdo_decoder(t) is codec.decode_tpdo and rpdo_encoder(r) is codec.encode_rpdo
    assert t.struct_format == "<iHH" and r.struct_format == "<Hh"


def test_cia402_torque_layout_decodes_and_encodes():
    t = tpdo_layout(0x181, CIA402_TPDO)
    dec = tpdo_decoder(t)
    assert dec(struct.pack("<iH", -123456, 0x0237)) == (-123456, 0x0237, ABSENT)
    with pytest.raises(codec.FrameError):
        dec(b"\x00" * 8)
    enc = rpdo_encoder(rpdo_layout(0x201, CIA402_RPDO["torque"], 100.0))
    # 1.234 V at 100 per mille per volt (a drive rated at 10 V): 123.4 -> 123; +-10 V is +-1000
    assert enc(0x000F, 1.234) == struct.pack("<Hh", 0x000F, 123)
    assert enc(0x000F, 25.0) == struct.pack("<Hh", 0x000F, 1000)
    assert enc(0x000F, float("-inf")) == struct.pack("<Hh", 0x000F, -1000)
    with pytest.raises(ValueError):
        enc(0x000F, float("nan"))


def test_negative_scaling_reverses_and_velocity_is_32_bit():
    enc = rpdo_encoder(rpdo_layout(0x201, CIA402_RPDO["velocity"], -10000.0))
    assert enc(0x0006, 0.5) == struct.pack("<Hi", 0x0006, -5000)
    assert enc(0x0006, 11.0) == struct.pack("<Hi", 0x0006, -100000)


def test_module_layouts_without_controlword_or_statusword():
    out = rpdo_layout(0x203, (mapping_entry(0x6411, 1, 16),), 3276.7)
    assert out.command_limit == 32767
    assert rpdo_encoder(out)(0x000F, 10.0) == struct.pack("<h", 32767)
    enc = tpdo_layout(0x183, (mapping_entry(0x6004, 0, 32),))
    # an unsigned 32-bit position reads as int32: the same wrap
    assert tpdo_decoder(enc)(struct.pack("<I", 0xFFFFFFFF)) == (-1, ABSENT, ABSENT)
    assert bridge_axis_layout(1).host_state_machine is False


@pytest.mark.parametrize("entries, text", [
    ((0x60640020, 0x60410010, 0x20010010, 0x60FF0020), "at most 64"),
    ((0x60410010,), "no position object"),
    ((0x60640020, 0x60640020), "mapped twice"),
    ((0x60640010,), "cannot read"),
])
def test_unusable_tpdo_mappings(entries, text):
    with pytest.raises(MappingError, match=text):
        tpdo_layout(0x181, entries, "node 1 TPDO1")


def test_eds_identity_and_mapping_checks():
    od = load_eds(DEVICES / "cia402-drive.eds", 5)
    ident = eds_identity(od)
    assert (ident.vendor_id, ident.product_code) == (0xACE, 0x402)
    assert od[0x1800][1].default == 0x185  # $NODEID resolved
    check_mapping(od, CIA402_RPDO["velocity"], "node 5")
    with pytest.raises(EdsError, match="0x6007:00 .*cannot be mapped"):
        check_mapping(od, (mapping_entry(0x6007, 0, 16),), "node 5")
    with pytest.raises(EdsError, match="0x6004:00 is not in the EDS"):
        check_mapping(od, (mapping_entry(0x6004, 0, 32),), "node 5")
    with pytest.raises(EdsError, match="32 bits, mapped with 16"):
        check_mapping(od, (mapping_entry(0x6064, 0, 16),), "node 5")


def test_eds_file_errors(tmp_path):
    with pytest.raises(EdsError, match="no such"):
        load_eds(tmp_path / "none.eds", 1)
    bad = tmp_path / "bad.eds"
    bad.write_text("[1000\nParameterName=x\n")
    with pytest.raises(EdsError, match="not a readable EDS"):
        load_eds(bad, 1)


def test_abort_decoding():
    a = decode_sdo_abort(bytes([0x80, 0x18, 0x10, 0x01, 0x00, 0x00, 0x02, 0x06]))
    assert a is not None and (a.object_index, a.sub, a.code) == (0x1018, 1, 0x06020000)
    assert a.text() == "Object does not exist"
    assert decode_sdo_abort(bytes([0x43, 0x18, 0x10, 0x01, 0, 0, 0, 0])) is None
