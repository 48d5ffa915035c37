"""CiA 301 SDO abort transfers: the frame decoded to object, sub-index, code and text.

An abort is ``[0x80, index u16, sub u8, code u32]`` on 0x580 + node (server) or 0x600 + node
(client). The texts are CiA 301's, as the ``canopen`` package lists them.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

__all__ = ["SdoAbort", "decode_sdo_abort", "abort_text", "ABORT_CCS"]

ABORT_CCS = 0x80
_ABORT = struct.Struct("<BHBI")


class SdoAbort(NamedTuple):
    object_index: int
    sub: int
    code: int

    def text(self) -> str:
        return abort_text(self.code)

    def describe(self) -> str:
        return f"0x{self.object_index:04X}:{self.sub:02X}: SDO abort 0x{self.code:08X} ({self.text()})"


def abort_text(code: int) -> str:
    """CiA 301's text of an abort code ("unknown abort code" for others)."""
    from canopen.sdo.exceptions import SdoAbortedError

    return str(SdoAbortedError.CODES.get(code, "unknown abort code"))


def decode_sdo_abort(data: bytes | bytearray | memoryview) -> SdoAbort | None:
    """The abort in an SDO frame's data, None if the frame is no abort.

    >>> decode_sdo_abort(bytes([0x80, 0x00, 0x1A, 0x01, 0x42, 0x00, 0x04, 0x06])).describe()
    '0x1A00:01: SDO abort 0x06040042 (PDO length exceeded)'
    """
    if len(data) != 8 or data[0] != ABORT_CCS:
        return None
    _, index, sub, code = _ABORT.unpack(data)
    return SdoAbort(index, sub, code)
