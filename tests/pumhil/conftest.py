"""Fixtures shared by the pumhil tests (pytest finds them here: no test module imports one)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from procs import no_leftovers


@pytest.fixture
def no_leftover_processes() -> Iterator[None]:
    """Fails the test if a simulator or a spawned loop it started is still running afterwards
    (and kills exactly those): :func:`procs.no_leftovers`."""
    with no_leftovers():
        yield
