"""A node's EDS/DCF, read with the ``canopen`` package: its identity and what it can map.

Used by commissioning and ``pumhil check`` (never by the loop): :func:`load_eds` parses the
file into canopen's ``ObjectDictionary``; :func:`eds_identity` is the 0x1018 it declares;
:func:`check_mapping` refuses a mapping of an object the device does not have, cannot map, or
of another length than its data type, naming the node and the object.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .pdo_layout import split_entry

__all__ = ["EdsError", "Identity", "load_eds", "eds_identity", "default_mapping", "check_mapping",
           "object_name"]


class EdsError(ValueError):
    """An EDS that cannot be used: the message names the file (or node) and the object."""


@dataclass(frozen=True)
class Identity:
    """0x1018:01..03; None: not checked."""

    vendor_id: int | None
    product_code: int | None
    revision: int | None = None

    def describe(self) -> str:
        parts = [f"{name} 0x{v:08X}" for name, v in (("vendor", self.vendor_id),
                                                       ("product", self.product_code),
                                                       ("revision", self.revision)) if v is not None]
        return ", ".join(parts) or "(not checked)"


def load_eds(path: str | Path, node_id: int) -> Any:
    """canopen's ObjectDictionary of ``path`` for ``node_id`` ($NODEID resolved)."""
    import canopen

    p = Path(path)
    if not p.is_file():
        raise EdsError(f"{p}: no such EDS/DCF file")
    try:
        return canopen.objectdictionary.import_od(str(p), node_id)
    except Exception as exc:  # noqa: BLE001 - configparser/canopen raise many kinds
        raise EdsError(f"{p}: not a readable EDS/DCF: {type(exc).__name__}: {exc}") from None


def _default(od: Any, index: int, sub: int) -> int | None:
    try:
        obj = od[index]
        var = obj if sub == 0 and not hasattr(obj, "subindices") else obj[sub]
    except (KeyError, TypeError):
        return None
    v = var.default if var.default is not None else var.value
    return int(v) if isinstance(v, int) else None


def eds_identity(od: Any) -> Identity:
    """The identity the EDS declares: 0x1018's defaults, else its [DeviceInfo]."""
    info = od.device_information
    return Identity(_default(od, 0x1018, 1) or info.vendor_number,
                    _default(od, 0x1018, 2) or info.product_number,
                    _default(od, 0x1018, 3) or info.revision_number)


def default_mapping(od: Any, index: int) -> tuple[int, ...]:
    """The mapping entries a mapping object (0x1600.., 0x1A00..) holds by default."""
    n = _default(od, index, 0) or 0
    out = []
    for sub in range(1, n + 1):
        e = _default(od, index, sub)
        if e is None:
            raise EdsError(f"0x{index:04X}:{sub:02X}: no default mapping entry")
        out.append(e)
    return tuple(out)


def object_name(od: Any, index: int, sub: int) -> str:
    try:
        obj = od[index]
        var = obj if not hasattr(obj, "subindices") else obj[sub]
        return f"0x{index:04X}:{sub:02X} {var.name or obj.name}"
    except (KeyError, TypeError):
        return f"0x{index:04X}:{sub:02X}"


def check_mapping(od: Any, entries: tuple[int, ...], what: str) -> None:
    """Every entry names an object of ``od`` that can be mapped, with its data type's length."""
    for e in entries:
        index, sub, bits = split_entry(e)
        try:
            obj = od[index]
            var = obj[sub] if hasattr(obj, "subindices") else obj
        except (KeyError, TypeError):
            raise EdsError(f"{what}: object 0x{index:04X}:{sub:02X} is not in the EDS") from None
        if not var.pdo_mappable:
            raise EdsError(f"{what}: object {object_name(od, index, sub)} cannot be mapped to a PDO "
                           "(PDOMapping=0 in the EDS)")
        if len(var) != bits:
            raise EdsError(f"{what}: object {object_name(od, index, sub)} is {len(var)} bits, "
                           f"mapped with {bits}")
