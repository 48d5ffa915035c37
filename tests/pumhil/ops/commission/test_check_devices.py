"""pumhil check with standard devices: the identity and the mappings read by SDO (never
written), an identity the config does not expect is an error naming node and object."""

from __future__ import annotations

import json

import pytest
from procs import pumhil

pytestmark = pytest.mark.process


def _check(tmp_path, *sets: str) -> tuple[int, list[dict]]:
    out = tmp_path / "check.json"
    p = pumhil("check", "--sim", "--json", str(out), *(a for s in sets for a in ("--set", s)))
    stdout, stderr = p.communicate(timeout=120)
    return p.returncode, json.loads(out.read_text())


def test_identity_and_mapping_shown(tmp_path):
    code, findings = _check(tmp_path, "drives.profile=cia401+cia406")
    text = {f["check"]: f["message"] for f in findings}
    assert "vendor id 0x00000ACE, product code 0x00000407" in text["identity node 1 (axis x, output+encoder)"]
    maps = [f["message"] for f in findings if f["check"] == "mapping node 2 (axis y, output+encoder)"]
    assert maps == ["node 2 (axis y, output+encoder): TPDO1 now 0x6004:00 Position value (as pumhil maps it)",
                    "node 2 (axis y, output+encoder): RPDO1 now 0x6411:01 Analog output 1 (as pumhil maps it)"]
    assert code == 0, findings


def test_identity_mismatch_is_an_error(tmp_path):
    code, findings = _check(tmp_path, "drives.profile=cia402", "drives.y.product_code=0x1234")
    errors = [f for f in findings if f["level"] == "error"]
    assert [f["check"] for f in errors] == ["identity node 2 (axis y, drive)"], errors
    assert "0x1018:02 Product code: identity mismatch: the node reports product code 0x00000402" in \
        errors[0]["message"]
    assert code == 4
