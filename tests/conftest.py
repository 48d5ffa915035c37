"""The ``socketcan`` marker's rules, for every test directory.

* Where the kernel has no CAN (this machine's kernel, say), ``socketcan`` tests are skipped
  with the command that runs them in a guest kernel that has it (tools/vcan-uml).
* With ``PUMHIL_REQUIRE_SOCKETCAN=1`` (what .ci/run sets inside the guest) nothing may be
  skipped: a skip is a failure, so a guest without vcan0, or a test that quietly skipped,
  fails CI instead of passing it.
"""

from __future__ import annotations

import os
import socket

import pytest

VCAN_UML_HINT = ("no kernel CAN here; run them in a guest kernel: "
                 "tools/vcan-uml --gw python3 -m pytest -m socketcan -p no:cacheprovider")


def _require() -> bool:
    return os.environ.get("PUMHIL_REQUIRE_SOCKETCAN") == "1"


def kernel_can(channel: str = "vcan0") -> str | None:
    """Why ``channel`` cannot be used for SocketCAN here, or None when it can."""
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((channel,))
    except (OSError, AttributeError) as exc:
        return f"{channel}: {getattr(exc, 'strerror', None) or exc}"
    return None


def pytest_collection_modifyitems(config, items):
    why = kernel_can()
    if why is None or _require():
        return  # required: the tests run and fail on their own, with the kernel's reason
    skip = pytest.mark.skip(reason=f"{VCAN_UML_HINT} ({why})")
    for item in items:
        if item.get_closest_marker("socketcan") is not None:
            item.add_marker(skip)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if _require() and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.longrepr = (f"skipped, but PUMHIL_REQUIRE_SOCKETCAN=1 allows no skip: {reason}")
