"""tools/vcan-uml itself, run from the host: the guest's exit code and output are the
command's, the host's tree is read-only there but for a scratch directory, vcan0 (and with
--gw vcan1 with can-gw routes) is up, and a missing package is named, not installed."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest
from procs import ROOT

TOOL = ROOT / "tools" / "vcan-uml"

GUEST_SCRIPT = r"""
set -u
touch "$SCRATCH/written-by-the-guest"
touch "$CHECKOUT/written-by-the-guest" 2>/dev/null && echo "checkout writable"
touch /tmp/guest-tmp && echo "guest tmp ok"
ip -br link show vcan0 | grep -q UP && echo "vcan0 up"
ip -br link show vcan1 | grep -q UP && echo "vcan1 up"
cangw -L | grep -c -- "-s vcan" | sed 's/^/routes /'
python3 -c "import can, pumhil; print('python ok')"
echo "to stderr" >&2
exit 7
"""


@pytest.mark.timeout(120)
def test_the_guest_runs_the_command_as_the_host_would(tmp_path):
    if shutil.which("linux.uml") is None:
        pytest.skip("user-mode-linux is not installed (apt-get install user-mode-linux "
                    "can-utils busybox; CI installs them)")
    scratch = tmp_path / "scratch"
    env = dict(os.environ, SCRATCH=str(scratch), CHECKOUT=str(ROOT))
    r = subprocess.run([str(TOOL), "--gw", "--scratch", str(scratch), "bash", "-c",
                        GUEST_SCRIPT], env=env, capture_output=True, text=True, timeout=100)
    assert r.returncode == 7, r.stderr
    assert r.stdout.splitlines() == ["guest tmp ok", "vcan0 up", "vcan1 up", "routes 2",
                                     "python ok"], r.stdout
    assert r.stderr.strip() == "to stderr"
    assert (scratch / "written-by-the-guest").exists()
    assert not (ROOT / "written-by-the-guest").exists()
    assert not os.path.exists("/tmp/guest-tmp")  # the guest's /tmp is its own


def test_a_missing_package_is_named_not_installed(tmp_path):
    """With a PATH of the basic tools only, every package is named, and nothing else happens
    (exit 125, as when the guest fails)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("bash", "readlink", "dirname", "basename", "sed", "head", "mkdir", "cat"):
        (bin_dir / tool).symlink_to(shutil.which(tool))
    r = subprocess.run([str(bin_dir / "bash"), str(TOOL), "true"], env={"PATH": str(bin_dir)},
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 125
    assert "missing Debian package(s): user-mode-linux busybox can-utils iproute2" in r.stderr
    assert "apt-get install -y user-mode-linux busybox can-utils iproute2" in r.stderr
