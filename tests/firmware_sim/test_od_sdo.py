"""Standard CANopen nodes of the simulator (firmware_sim/od.py, DriveNode with a dictionary):
built from configs/devices' EDS files, served by SDO (expedited and segmented), their PDOs as
mapped by SDO, the writes a device refuses, and a CiA 401 module's reaction to a lost master."""

from __future__ import annotations

import struct

import pytest

from firmware_sim.drive import EMCY_WATCHDOG, DriveNode, DriveParams, Nmt
from firmware_sim.hub import Frame
from firmware_sim.od import (
    ABORT_MAPPING,
    ABORT_PDO_LENGTH,
    ABORT_READ_ONLY,
    ABORT_STATE,
    DEVICES_DIR,
    NodeDictionary,
)


class IO:
    """A node's DriveIO: frames sent, outputs, a fixed position."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.outputs: list[float] = []
        self.t_us = 0

    def send(self, can_id: int, data: bytes) -> Frame:
        self.sent.append((can_id, bytes(data)))
        return Frame(can_id, bytes(data), False, 100.0)

    def now_us(self) -> int:
        return self.t_us

    def wall(self) -> float:
        return 100.0

    def call_at(self, t: float, fn):
        class H:
            def cancel(self) -> None:
                pass
        return H()

    def sample(self, axis: int, sync) -> tuple[int, int]:
        return 1234, self.t_us

    def tpdo_sent(self, axis, sync, tpdo) -> None:
        pass

    def output(self, axis: int, volts: float, rpdo) -> None:
        self.outputs.append(volts)

    def position_counts(self, axis: int) -> int:
        return 1234


def _node(eds: str, node_id: int = 3) -> tuple[DriveNode, IO]:
    io = IO()
    node = DriveNode(node_id, 0, DriveParams(realtime=False), io, NodeDictionary(DEVICES_DIR / eds, node_id))
    node.power_on()
    return node, io


def _sdo(node: DriveNode, io: IO, data: bytes) -> bytes:
    io.sent.clear()
    node.on_frame(Frame(0x600 + node.node_id, data, False, 100.0))
    (cid, answer), = io.sent
    assert cid == 0x580 + node.node_id
    return answer


def _write(node: DriveNode, io: IO, index: int, sub: int, value: int, size: int = 4) -> int | None:
    """An expedited download; the abort code, or None if it was taken."""
    n = 4 - size
    req = struct.pack("<BHB", 0x23 | (n << 2), index, sub) + value.to_bytes(4, "little", signed=value < 0)
    answer = _sdo(node, io, req)
    if answer[0] == 0x80:
        return struct.unpack_from("<I", answer, 4)[0]
    assert answer[0] == 0x60
    return None


def _read(node: DriveNode, io: IO, index: int, sub: int) -> int:
    answer = _sdo(node, io, struct.pack("<BHB", 0x40, index, sub) + bytes(4))
    assert answer[0] & 0xE3 == 0x43, answer.hex()
    return int.from_bytes(answer[4:8 - ((answer[0] >> 2) & 3)], "little")


def _frame(cid: int, data: bytes) -> Frame:
    return Frame(cid, data, False, 100.0)


def test_identity_expedited_and_device_name_segmented():
    node, io = _node("cia402-drive.eds")
    assert _read(node, io, 0x1018, 1) == 0xACE and _read(node, io, 0x1018, 2) == 0x402
    answer = _sdo(node, io, struct.pack("<BHB", 0x40, 0x1008, 0) + bytes(4))
    assert answer[0] == 0x41  # segmented, size given
    size = struct.unpack_from("<I", answer, 4)[0]
    text, toggle = b"", 0
    while len(text) < size:
        seg = _sdo(node, io, bytes([0x60 | toggle]) + bytes(7))
        assert seg[0] & 0x10 == toggle
        text += seg[1:8 - ((seg[0] >> 1) & 7)]
        toggle ^= 0x10
    assert text.decode() == "generic CiA 402 drive" and seg[0] & 1  # the last segment


def test_mapping_by_sdo_then_pdos_as_mapped():
    node, io = _node("cia402-drive.eds")
    assert _write(node, io, 0x1800, 1, 0x80000183) is None          # disable TPDO1
    assert _write(node, io, 0x1A00, 0, 0, 1) is None
    assert _write(node, io, 0x1A00, 1, 0x60410010) is None          # statusword first
    assert _write(node, io, 0x1A00, 2, 0x60640020) is None
    assert _write(node, io, 0x1A00, 0, 2, 1) is None
    assert _write(node, io, 0x1800, 1, 0x183) is None
    assert _write(node, io, 0x1400, 1, 0x80000203) is None
    assert _write(node, io, 0x1600, 2, 0x60FF0020) is None          # velocity set-point
    assert _read(node, io, 0x1A00, 1) == 0x60410010
    node.on_frame(_frame(0x000, bytes([0x01, 3])))                  # NMT start
    assert _write(node, io, 0x1400, 1, 0x203) == ABORT_STATE        # operational: refused
    io.sent.clear()
    node.on_frame(_frame(0x080, bytes([1])))
    assert io.sent == [(0x183, struct.pack("<Hi", 0x0240, 1234))]
    node.on_frame(_frame(0x000, bytes([0x80, 3])))                  # pre-operational
    assert _write(node, io, 0x1400, 1, 0x203) is None
    node.on_frame(_frame(0x000, bytes([0x01, 3])))
    for cw in (0x0006, 0x0007, 0x000F):
        node.on_frame(_frame(0x203, struct.pack("<Hi", cw, 25000)))
    assert node.nmt is Nmt.OPERATIONAL and io.outputs[-1] == pytest.approx(2.5)  # 0.1 mV a unit


@pytest.mark.parametrize("index, sub, value, size, code", [
    (0x1A00, 1, 0x60640020, 4, ABORT_STATE),         # the mapping of a valid PDO
    (0x1018, 1, 0x1234, 4, ABORT_READ_ONLY),
])
def test_refused_writes(index, sub, value, size, code):
    node, io = _node("cia402-drive.eds")
    assert _write(node, io, index, sub, value, size) == code


def test_unmappable_and_too_long_mappings_refused():
    node, io = _node("cia402-drive.eds")
    assert _write(node, io, 0x1800, 1, 0x80000183) is None
    assert _write(node, io, 0x1A00, 3, 0x60070010) == ABORT_MAPPING   # 0x6007 cannot be mapped
    assert _write(node, io, 0x1A00, 3, 0x60640010) == ABORT_MAPPING   # wrong length
    for sub, entry in ((3, 0x60FF0020),):
        assert _write(node, io, 0x1A00, sub, entry) is None
    assert _write(node, io, 0x1A00, 0, 3, 1) == ABORT_PDO_LENGTH      # 32 + 16 + 32 bits


def test_injected_abort_and_value():
    io = IO()
    od = NodeDictionary(DEVICES_DIR / "cia402-drive.eds", 3)
    od.refuse[(0x1017, 0)] = 0x06090030
    od.set_value(0x1018, 1, 0x1234)
    node = DriveNode(3, 0, DriveParams(realtime=False), io, od)
    node.power_on()
    assert _write(node, io, 0x1017, 0, 50, 2) == 0x06090030
    assert _read(node, io, 0x1018, 1) == 0x1234


def test_cia401_module_output_and_lost_master():
    node, io = _node("cia401-406-io.eds")
    node.on_frame(_frame(0x000, bytes([0x01, 3])))
    node.on_frame(_frame(0x203, struct.pack("<h", 16384)))          # no state machine: at once
    assert io.outputs[-1] == pytest.approx(16384 / 3276.7)
    io.sent.clear()
    node.on_frame(_frame(0x080, bytes([1])))
    assert io.sent[0] == (0x183, struct.pack("<i", 1234))            # 0x6004 on SYNC
    for c in range(2, 7):                                           # 5 SYNCs without an RPDO
        node.on_frame(_frame(0x080, bytes([c])))
    emcy = [d for cid, d in io.sent if cid == 0x083]
    assert struct.unpack("<HBBi", emcy[0])[0] == EMCY_WATCHDOG and io.outputs[-1] == 0.0
    node.on_frame(_frame(0x203, struct.pack("<h", -8000)))
    assert io.outputs[-1] < 0
    node.on_frame(_frame(0x000, bytes([0x80, 3])))                  # the master leaves it: error value
    assert io.outputs[-1] == 0.0
