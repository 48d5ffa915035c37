"""The generated tables of ``docs/protocol.md``, rendered from the definitions.

The doc carries each table between ``<!-- generated:NAME -->`` and ``<!-- /generated:NAME -->``;
a test checks every block equals what this module renders, so the spec a firmware engineer
reads is the code's own data.

    python -m pumhil.protocol.doctables                      # print every block
    python -m pumhil.protocol.doctables --write docs/protocol.md
    python -m pumhil.protocol.doctables --check docs/protocol.md
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

from . import definitions as d
from . import timing
from .cobid import cob_id

__all__ = ["BLOCKS", "render", "render_all", "replace_blocks", "extract_blocks", "main"]


def _hex(v: int, width: int = 4) -> str:
    return f"0x{v:0{width}X}"


def _table(head: list[str], rows: list[list[str]], align: list[str] | None = None) -> str:
    align = align or ["---"] * len(head)
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _cob_cell(frame: d.FrameDef) -> str:
    if not frame.function.per_node:
        return _hex(cob_id(frame.function), 3)
    ids = [_hex(cob_id(frame.function, n), 3) for n in d.DEFAULT_NODE_IDS.values()]
    return f"{_hex(frame.function.code, 3)} + node ({' / '.join(ids)})"


def frames() -> str:
    rows = [[f"**{f.name}**", _cob_cell(f), str(f.dlc), f.producer, f.consumers, f.trigger]
            for f in d.FRAMES]
    return _table(["frame", "COB-ID (X / Y)", "DLC", "producer", "consumers", "sent"], rows,
                  ["---", "---", "---:", "---", "---", "---"])


def _scale_cell(f: d.Field) -> str:
    if f.name == "position_counts":
        return f"1 count = {d.POSITION_UM_PER_COUNT:g} um"
    if f.dbc_name:
        return f"1 LSB = {d.COMMAND_V_PER_LSB * 1000:g} mV"
    return f.unit or "-"


def _range_cell(f: d.Field) -> str:
    if f.valid is not None:
        return f.valid
    if f.minimum is not None or f.maximum is not None:
        lo = f.minimum if f.minimum is not None else 0
        return f"{lo}..{f.maximum}"
    return "all"


def layouts() -> str:
    out = []
    for frame in d.FRAMES:
        out.append(f"**{frame.name}** ({_cob_cell(frame)}, DLC {frame.dlc}, "
                   f"struct `{frame.struct_format}`)\n")
        rows = []
        for off, f in frame.layout:
            byte_cell = str(off) if f.size == 1 else f"{off}..{off + f.size - 1}"
            rows.append([byte_cell, f"`{f.name}`", f.type_name, _scale_cell(f), _range_cell(f),
                         f.meaning])
        out.append(_table(["byte", "field", "type", "scaling", "valid", "meaning"], rows))
    return "\n".join(out)


def _bits_table(bits: tuple[d.Bit, ...], word: str) -> str:
    rows = [[str(b.bit), _hex(b.mask), f"`{b.name}`", b.meaning] for b in bits]
    return _table(["bit", "mask", "name", "meaning"], rows, ["---:", "---", "---", "---"])


def statusword() -> str:
    return _bits_table(d.STATUSWORD_BITS, "statusword")


def states() -> str:
    rows = []
    for s in d.State:
        if s is d.State.UNKNOWN:
            continue
        sent = d.STATUSWORD_BASE.get(s)
        rows.append([s.name, _hex(s.mask, 2), _hex(s.pattern, 2),
                     _hex(sent) if sent is not None else "never sent",
                     "yes" if s in d.STATES_USED_BY_THE_DRIVE else "no"])
    return _table(["state", "mask", "(sw & mask) ==", "statusword the drive sends (no flags)",
                   "used by the drive"], rows)


def controlword() -> str:
    bits = _bits_table(d.CONTROLWORD_BITS, "controlword")
    cmds = _table(["command", "value", "host sends it to go"], [
        ["shutdown", _hex(d.Controlword.SHUTDOWN), "SWITCH_ON_DISABLED -> READY_TO_SWITCH_ON "
         "(also SWITCHED_ON / OPERATION_ENABLED -> READY_TO_SWITCH_ON)"],
        ["switch on", _hex(d.Controlword.SWITCH_ON), "READY_TO_SWITCH_ON -> SWITCHED_ON"],
        ["enable operation", _hex(d.Controlword.ENABLE_OPERATION),
         "SWITCHED_ON -> OPERATION_ENABLED; sent every cycle to stay there"],
        ["disable operation", _hex(d.Controlword.DISABLE_OPERATION),
         "OPERATION_ENABLED -> SWITCHED_ON"],
        ["disable voltage", _hex(d.Controlword.DISABLE_VOLTAGE),
         "READY_TO_SWITCH_ON / SWITCHED_ON / OPERATION_ENABLED -> SWITCH_ON_DISABLED"],
        ["fault reset", _hex(d.Controlword.FAULT_RESET),
         "FAULT -> SWITCH_ON_DISABLED, on the 0 -> 1 edge of bit 7"],
    ])
    dec = _table(["drive decodes", "when (cw & mask) == value", "mask", "note"], [
        [c.command, _hex(c.value), _hex(c.mask), c.note] for c in d.CONTROLWORD_DECODING])
    return "\n".join([bits, cmds, dec])


def transitions() -> str:
    rows = [[t.number, t.source, t.target, t.event, t.drive_action]
            for t in d.STATE_TRANSITIONS]
    return _table(["#", "from", "to", "on", "drive action"], rows)


def nmt() -> str:
    cmds = _table(["NMT command (byte 0)", "value"],
                  [[c.name, _hex(c.value, 2)] for c in d.NmtCommand])
    sts = _table(["NMT state (heartbeat byte)", "value"],
                 [[s.name, _hex(s.value, 2)] for s in d.NmtState])
    trans = _table(["from", "command", "to"], [list(t) for t in d.NMT_TRANSITIONS])
    services = _table(["NMT state", "NMT", "heartbeat", "SYNC -> sample + TPDO1", "RPDO1",
                       "EMCY"], [list(s) for s in d.NMT_SERVICES])
    return "\n".join([cmds, sts, trans, services])


def emcy() -> str:
    rows = [[_hex(e.code.value), e.code.name, _hex(e.error_register, 2), e.detail,
             e.raised_when, e.effect] for e in d.EMCY_CODES]
    return _table(["code", "name", "error register", "detail", "sent when", "effect"], rows)


def budget() -> str:
    return timing.render_markdown(timing.default_budgets())


def _paper() -> dict[str, Any]:
    text = resources.files("pumhil.data").joinpath("paper_tables.json").read_text("utf-8")
    paper: dict[str, Any] = json.loads(text)
    return paper


def _two_pi_times(expr: str) -> float:
    m = re.fullmatch(r"\s*2\s*\*\s*pi\s*\*\s*([0-9.]+)\s*", expr)
    if not m:
        raise ValueError(f"cannot read bandwidth {expr!r}")
    return 2.0 * 3.141592653589793 * float(m.group(1))


def delay_margin() -> str:
    paper = _paper()
    models, gains = paper["identified_models"], paper["gains"]
    period = d.CYCLE_PERIOD_S
    zoh = period / 2
    lat = {h: timing.cycle_budget(host_time_s=h * 1e-6).latency_s for h in (100, 200)}
    rows = []
    for k, axis in enumerate(d.AXES):
        m = models[axis]
        wc = _two_pi_times(gains[f"w_c{axis}"])
        for ctrl, label in (("smc", "ASMC / SMC-ESO linear part, (15)/(32)"),
                            ("pid", "PID (30)")):
            w, pm0 = timing.loop_phase_margin_deg(m["a1"], m["a0"], wc, 0.0, ctrl)
            dm = timing.loop_delay_margin_s(m["a1"], m["a0"], wc, ctrl)
            pms = [f"{timing.loop_phase_margin_deg(m['a1'], m['a0'], wc, delay, ctrl)[1]:.0f}"
                   for delay in (zoh, zoh + lat[100][k], zoh + lat[200][k], zoh + period)]
            rows.append([axis.upper(), label, f"{w / 6.283185307179586:.0f}", f"{pm0:.0f}",
                         f"{dm * 1e3:.2f}", *pms])
    return _table(
        ["axis", "controller", "crossover (Hz)", "PM, no delay (deg)",
         "delay margin (ms, total)", "PM, ZOH only", "PM, event-driven, host 100 us",
         "PM, event-driven, host 200 us", "PM, synchronous RPDO (1 ms)"], rows,
        ["---", "---", "---:", "---:", "---:", "---:", "---:", "---:", "---:"])


def delay_discrete() -> str:
    paper = _paper()
    models, gains = paper["identified_models"], paper["gains"]
    period = d.CYCLE_PERIOD_S
    classic = {h: timing.cycle_budget(host_time_s=h * 1e-6).latency_s for h in (100, 200)}
    fd = timing.cycle_budget(host_time_s=100e-6, fd=True,
                             data_bitrate_bps=d.FD_DATA_BITRATE_BPS).latency_s
    rows = []
    for k, axis in enumerate(d.AXES):
        m = models[axis]
        wc = _two_pi_times(gains[f"w_c{axis}"])
        for ctrl, label in (("smc", "ASMC / SMC-ESO"), ("pid", "PID")):
            for vel, vlabel in (("ideal", "lag-free"), ("backward", "backward difference")):
                radii = [timing.loop_spectral_radius(m["a1"], m["a0"], m["b0"], wc, delay,
                                                     period, ctrl, vel)
                         for delay in (0.0, classic[100][k], classic[200][k], fd[k], period)]
                cells = [f"{r:.3f}" if r < 1.0 else f"**{r:.3f} unstable**" for r in radii]
                rows.append([axis.upper(), label, vlabel, *cells])
    return _table(
        ["axis", "controller", "velocity", "no transport delay", "event-driven, host 100 us",
         "event-driven, host 200 us", "CAN FD, host 100 us", "synchronous RPDO (1 ms)"],
        rows, ["---", "---", "---", "---:", "---:", "---:", "---:", "---:"])


BLOCKS: dict[str, Callable[[], str]] = {
    "frames": frames,
    "layouts": layouts,
    "statusword": statusword,
    "states": states,
    "controlword": controlword,
    "transitions": transitions,
    "nmt": nmt,
    "emcy": emcy,
    "budget": budget,
    "delay-margin": delay_margin,
    "delay-discrete": delay_discrete,
}


def render(name: str) -> str:
    return BLOCKS[name]()


def render_all() -> dict[str, str]:
    return {name: fn() for name, fn in BLOCKS.items()}


# A blank line after the opening and before the closing marker keeps the tables separate
# blocks for every Markdown renderer; they are not part of the block's content.
_BLOCK_RE = re.compile(r"<!-- generated:(?P<name>[\w-]+) -->\n\n?(?P<body>.*?)\n?"
                       r"<!-- /generated:(?P=name) -->", re.S)


def extract_blocks(text: str) -> dict[str, str]:
    return {m["name"]: m["body"] for m in _BLOCK_RE.finditer(text)}


def replace_blocks(text: str, blocks: dict[str, str]) -> str:
    def sub(m: re.Match[str]) -> str:
        name = m["name"]
        if name not in blocks:
            raise KeyError(f"doc has an unknown generated block {name!r}")
        return f"<!-- generated:{name} -->\n\n{blocks[name]}\n<!-- /generated:{name} -->"
    return _BLOCK_RE.sub(sub, text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pumhil.protocol.doctables",
                                description="render the generated tables of docs/protocol.md")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--write", type=Path, metavar="DOC", help="rewrite the blocks in DOC")
    g.add_argument("--check", type=Path, metavar="DOC", help="exit 1 if DOC's blocks differ")
    p.add_argument("names", nargs="*", help=f"blocks to print (default all): {', '.join(BLOCKS)}")
    a = p.parse_args(argv)
    blocks = render_all()
    if a.write or a.check:
        path = a.write or a.check
        text = path.read_text("utf-8")
        new = replace_blocks(text, blocks)
        missing = set(blocks) - set(extract_blocks(text))
        if a.check:
            if new != text or missing:
                sys.stderr.write(f"{path}: generated tables are stale or missing "
                                 f"{sorted(missing)}; run --write\n")
                return 1
            return 0
        path.write_text(new, "utf-8")
        if missing:
            sys.stderr.write(f"{path}: no place for blocks {sorted(missing)}\n")
            return 1
        return 0
    for name in a.names or blocks:
        sys.stdout.write(f"<!-- generated:{name} -->\n\n{blocks[name]}\n"
                         f"<!-- /generated:{name} -->\n\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
