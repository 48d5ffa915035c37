"""JUnit XML of a script: one testcase per step, for CI dashboards."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from pumhil.ops.accept.model import Script, Step

__all__ = ["write_junit"]


def write_junit(script: Script, path: str | Path, seconds: float, bus_error: str | None = None) -> None:
    """JUnit XML: one testcase per step; a failure's message names measured vs threshold.

    ``bus_error``: the bus did not open, so no step ran - a first testcase ``00 bus`` is an
    error with it (and the fix, where there is one), so that CI shows why."""
    steps = [s for s in script.steps if s.status != "deselected"]
    stem = Path(script.path).stem
    suite = ET.Element("testsuite", name=f"pumhil accept {stem}",
                       tests=str(len(steps) + (bus_error is not None)),
                       failures=str(sum(s.status == "failed" for s in steps)),
                       errors=str(sum(s.status in ("error", "not run") for s in steps)
                                  + (bus_error is not None)),
                       skipped=str(sum(s.status == "skipped" for s in steps)),
                       time=f"{seconds:.3f}")
    if bus_error is not None:
        case = ET.SubElement(suite, "testcase", classname=f"acceptance.{stem}", name="00 bus",
                             time="0.000")
        ET.SubElement(case, "error", message=bus_error, type="bus failure").text = bus_error
    for s in steps:
        _testcase(suite, s, stem)
    root = ET.Element("testsuites")
    root.append(suite)
    ET.indent(root)
    Path(path).write_text('<?xml version="1.0" encoding="utf-8"?>\n'
                          + ET.tostring(root, encoding="unicode") + "\n")


def _testcase(suite: ET.Element, s: Step, stem: str) -> None:
    case = ET.SubElement(suite, "testcase", classname=f"acceptance.{stem}", name=s.title,
                         time=f"{s.seconds:.3f}")
    failed = [c for c in s.checks if not c.passed]
    if s.status == "failed":
        el = ET.SubElement(case, "failure", message="; ".join(c.message() for c in failed))
        el.text = "\n".join(c.message() for c in s.checks)
    elif s.status in ("error", "not run"):
        ET.SubElement(case, "error", message=s.reason or s.status)
    elif s.status == "skipped":
        ET.SubElement(case, "skipped", message=s.reason)
    out = "\n".join(f"{'ok  ' if c.passed else 'FAIL'} {c.message()}" for c in s.checks)
    if s.run_dirs:
        out += "\nrun folders: " + ", ".join(s.run_dirs)
    ET.SubElement(case, "system-out").text = out
