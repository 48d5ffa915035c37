"""firmware_sim's parts keep to their interfaces. The import rules are import-linter
contracts (pyproject.toml); this checks what imports cannot: the stage, the fault
injector and the command use no other object's private attributes, so a drive is reached
through its public methods and its DriveIO only."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "firmware_sim"


def _foreign_private(module: str) -> list[str]:
    tree = ast.parse((SRC / module).read_text())
    # ``stage``: the stage's own per-node DriveIO binds the stage's methods
    return [f"{module}:{n.lineno}: {ast.unparse(n)}" for n in ast.walk(tree)
            if isinstance(n, ast.Attribute) and n.attr.startswith("_")
            and not n.attr.startswith("__")
            and ast.unparse(n.value) not in ("self", "stage")]


@pytest.mark.parametrize("module", ["stage.py", "faults.py", "__main__.py"])
def test_no_private_attributes_of_other_objects(module):
    assert _foreign_private(module) == []
