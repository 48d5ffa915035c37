"""The socketcan tests share tests/pumhil's process helpers (procs.py) and its fixture."""

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pumhil"))

from procs import no_leftovers  # noqa: E402 - procs is on the path from the line above


@pytest.fixture
def no_leftover_processes() -> Iterator[None]:
    """As tests/pumhil/conftest.py's: no simulator or loop a test started outlives it."""
    with no_leftovers():
        yield
