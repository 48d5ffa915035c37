"""A node's object dictionary and SDO server, built from its EDS as the firmware's would be.

The EDS is read with the ``canopen`` package's reader (never pumhil's code); the values live in
:class:`NodeDictionary`, which canopen's ``SdoServer`` serves on 0x600 + n / 0x580 + n
(expedited, segmented and block transfers). The node hooks in: ``live`` reads of values it
keeps itself (statusword, position), ``check_write`` refusals with an abort code (PDO
parameters while operational, an injected abort), ``on_write`` to act on a value.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["NodeDictionary", "SdoPort", "DEVICES_DIR", "ABORT_STATE", "ABORT_READ_ONLY",
           "ABORT_NO_OBJECT", "ABORT_NO_SUB", "ABORT_LENGTH", "ABORT_MAPPING", "ABORT_PDO_LENGTH",
           "ABORT_RANGE"]

#: The EDS files of the repository (configs/devices), as the simulator finds them.
DEVICES_DIR = Path(__file__).resolve().parents[1] / "configs" / "devices"

ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_MAPPING = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_LENGTH = 0x06070010
ABORT_NO_SUB = 0x06090011
ABORT_RANGE = 0x06090030
ABORT_STATE = 0x08000022


class NodeDictionary:
    """Values of a node's objects over its EDS's defaults; the node interface canopen's
    ``SdoServer`` expects (``object_dictionary``, ``get_data``, ``set_data``)."""

    def __init__(self, eds: str | Path, node_id: int):
        import canopen

        self.eds = Path(eds)
        self.object_dictionary = canopen.objectdictionary.import_od(str(eds), node_id)
        self._store: dict[tuple[int, int], bytes] = {}
        self.live: dict[tuple[int, int], Callable[[], int]] = {}
        self.check_write: Callable[[int, int, int], int | None] = lambda index, sub, value: None
        self.on_write: Callable[[int, int, int], None] = lambda index, sub, value: None
        #: injected refusals: (index, sub) -> abort code for every write
        self.refuse: dict[tuple[int, int], int] = {}

    def var(self, index: int, sub: int) -> Any:
        from canopen.sdo.exceptions import SdoAbortedError

        od = self.object_dictionary
        if index not in od:
            raise SdoAbortedError(ABORT_NO_OBJECT)
        obj: Any = od[index]
        if hasattr(obj, "subindices"):
            if sub not in obj:
                raise SdoAbortedError(ABORT_NO_SUB)
            return obj[sub]
        if sub != 0:
            raise SdoAbortedError(ABORT_NO_SUB)
        return obj

    def value(self, index: int, sub: int = 0) -> int:
        """The object's value as an integer (its default until written)."""
        v = self.var(index, sub)
        if (index, sub) in self.live:
            return self.live[(index, sub)]()
        raw = self._store.get((index, sub))
        if raw is not None:
            return int(v.decode_raw(raw))
        d = v.default if v.default is not None else v.value
        return int(d or 0)

    def set_value(self, index: int, sub: int, value: int) -> None:
        """Set without the checks (the firmware's own writes, an injected value)."""
        self._store[(index, sub)] = bytes(self.var(index, sub).encode_raw(value))

    # ---- canopen's node interface
    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        from canopen import objectdictionary

        v = self.var(index, subindex)
        if v.data_type not in objectdictionary.NUMBER_TYPES:  # strings, domains: as stored
            raw = self._store.get((index, subindex))
            return raw if raw is not None else bytes(v.encode_raw(v.default if v.default is not None else b""))
        return bytes(v.encode_raw(self.value(index, subindex)))

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        from canopen import objectdictionary
        from canopen.sdo.exceptions import SdoAbortedError

        v = self.var(index, subindex)
        if check_writable and not v.writable:
            raise SdoAbortedError(ABORT_READ_ONLY)
        if v.data_type in objectdictionary.NUMBER_TYPES and 8 * len(data) != len(v):
            raise SdoAbortedError(ABORT_LENGTH)
        code = self.refuse.get((index, subindex))
        value = int(v.decode_raw(data))
        if code is None:
            code = self.check_write(index, subindex, value)
        if code is not None:
            raise SdoAbortedError(code)
        self._store[(index, subindex)] = bytes(data)
        self.on_write(index, subindex, value)


class _Send:
    def __init__(self, send: Callable[[int, bytes], Any]):
        self._send = send

    def send_message(self, can_id: int, data: Any) -> None:
        self._send(can_id, bytes(data))


class SdoPort:
    """canopen's SDO server of ``od`` for node ``node_id``, answering through ``send``."""

    def __init__(self, node_id: int, od: NodeDictionary, send: Callable[[int, bytes], Any]):
        from canopen.sdo import SdoServer

        self.rx_id = 0x600 + node_id
        self.server = SdoServer(self.rx_id, 0x580 + node_id, od)
        self.server.network = _Send(send)  # type: ignore[assignment]

    def on_request(self, data: bytes) -> None:
        if len(data) == 8:
            self.server.on_request(self.rx_id, bytearray(data), 0.0)
