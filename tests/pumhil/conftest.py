"""Fixtures shared by the pumhil tests (pytest finds them here: no test module imports one)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from procs import no_leftovers, small_tmpfs


@pytest.fixture
def no_leftover_processes() -> Iterator[None]:
    """Fails the test if a simulator or a spawned loop it started is still running afterwards
    (and kills exactly those): :func:`procs.no_leftovers`."""
    with no_leftovers():
        yield


@pytest.fixture
def small_disk(tmp_path) -> Iterator[object]:
    """A folder on a 200 kB tmpfs (:func:`procs.small_tmpfs`)."""
    with small_tmpfs(tmp_path, "200k") as d:
        yield d
