"""How a run ended, read from what ``pumhil run`` sends at the end (``doc``: metrics.json's
keys, :data:`pumhil.ops.dashboard.handle.FINAL_KEYS`) and the last snapshot: the stop in a
few words, each drive's final state, and a hint when the machine stalled. Pure."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

__all__ = ["DriveEnd", "drive_end", "stop_summary", "stall_hint", "operator_stop_text",
           "STALL_REASONS"]

#: Stop reasons of a real-time run that a stalled host or simulator causes.
STALL_REASONS = frozenset({"missing_samples", "stale_samples", "overruns"})
#: EMCY codes of a drive that stopped hearing the host: SYNC lost, command watchdog.
_STALL_EMCY = frozenset({0x8130, 0x8250})
#: The loop's EMCY events: "node 1 (axis x): EMCY 0x5000 register 0x01 detail 0".
_EMCY_EVENT = re.compile(r"\(axis ([xy])\): EMCY 0x([0-9A-Fa-f]{4})")
_SUMMARY_CHARS = 60


def operator_stop_text(key: str) -> str:
    """The stop's text when the operator pressed ``key`` in the dashboard."""
    return f"operator stop from the dashboard ({key})"


def stop_summary(doc: dict[str, Any]) -> str:
    """The stop in a few words: ``operator (q)``, or the reason and the text's first clause."""
    stop = doc.get("stop") or {}
    reason, text = stop.get("reason"), str(stop.get("text") or "")
    if not reason:
        return str(doc.get("stop_reason") or "")
    if reason == "operator":
        m = re.search(r"\(([^()]*)\)$", text)
        return f"operator ({m.group(1)})" if m else "operator"
    short = f"{reason}: {text.split(', ')[0]}" if text else str(reason)
    return short if len(short) <= _SUMMARY_CHARS else short[:_SUMMARY_CHARS - 1] + "…"


def stall_hint(doc: dict[str, Any]) -> str | None:
    """A one-line hint when a real-time run ended the way a stalled host or simulator ends it."""
    if "lockstep" in str(doc.get("mode", "")) or (doc.get("timing") or {}).get("lockstep"):
        return None   # lockstep has no deadline to miss
    if not _stalled(doc.get("stop") or {}):
        return None
    if str(doc.get("mode", "")).startswith("simulator"):
        return ("the host or the simulator stalled (a loaded machine?): --lockstep runs the "
                "simulator without deadlines; pumhil check tells whether this machine is ready")
    return ("the host stalled (a loaded machine?) or the bus lost frames: pumhil check tells "
            "whether the machine and the bus are ready")


def _stalled(stop: dict[str, Any]) -> bool:
    reason, text = stop.get("reason"), str(stop.get("text") or "")
    if reason in STALL_REASONS:
        return True
    if reason == "emcy":
        return stop.get("value") is not None and int(stop["value"]) in _STALL_EMCY
    return reason == "drive_fault" and "command watchdog" in text


@dataclass(frozen=True)
class DriveEnd:
    """A drive's state after the run: ``state`` (CiA 402), ``sure`` (from the run's end, not
    only from a snapshot), ``detail`` (its fault: EMCY code, flags) and the statusword seen."""

    state: str
    sure: bool
    detail: str = ""
    statusword: int | None = None


def drive_end(doc: dict[str, Any], axis: str, last_sw: float | None) -> DriveEnd:
    """Drive ``axis``'s final state: in fault after its EMCY, a fault statusword or a trip on
    it; else switch on disabled where the loop saw both drives disabled (its disable
    controlword's state); else only its last statusword, unconfirmed."""
    from pumhil.protocol.cia402 import decode_statusword

    sw = None if last_sw is None or last_sw != last_sw else int(last_sw)
    code = _last_emcy(doc.get("events") or [], axis)
    stop = doc.get("stop") or {}
    stop_sw = (int(stop["value"]) if stop.get("reason") == "drive_fault" and stop.get("axis") == axis
               and stop.get("value") is not None else None)
    fault_sw = next((w for w in (stop_sw, sw) if w is not None and decode_statusword(w).fault), None)
    if code is not None or fault_sw is not None:
        return DriveEnd("fault", True, _fault_detail(code, fault_sw), fault_sw)
    if doc.get("drives_disabled_confirmed"):
        return DriveEnd("switch on disabled", True, "none", sw if sw is not None and _sod(sw) else None)
    last = decode_statusword(sw).state.name.lower().replace("_", " ") if sw is not None else "unknown"
    return DriveEnd(last, False, "unknown", sw)


def _sod(sw: int) -> bool:
    from pumhil.protocol.cia402 import decode_statusword
    from pumhil.protocol.definitions import State

    return decode_statusword(sw).state is State.SWITCH_ON_DISABLED


def _last_emcy(events: list[str], axis: str) -> int | None:
    """The axis's latest EMCY error code; None if none, or the latest was an error reset."""
    code = None
    for e in events:
        m = _EMCY_EVENT.search(e)
        if m and m.group(1) == axis:
            code = int(m.group(2), 16) or None
    return code


def _fault_detail(code: int | None, sw: int | None) -> str:
    """``EMCY 0x5000 hardware fault``, and the statusword's flags beyond the fault bit."""
    from pumhil.protocol.cia402 import decode_statusword
    from pumhil.protocol.definitions import EmcyCode

    parts = []
    if code is not None:
        try:
            name = EmcyCode(code).name.lower().replace("_", " ")
        except ValueError:
            name = "unknown code"
        parts.append(f"EMCY 0x{code:04X} {name}")
    if sw is not None:
        d = decode_statusword(sw)
        parts += [f.replace("_", " ") for f in ("watchdog_tripped", "internal_limit", "pos_limit_switch",
                                                "neg_limit_switch") if getattr(d, f)]
    return ", ".join(parts) or "fault"
