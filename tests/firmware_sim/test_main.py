"""``python -m firmware_sim``: the ready line, clean exits, exit code 2 with a clear
message for bad settings; and the sim.yaml loader it uses."""

from __future__ import annotations

import math
import signal
import socket

import pytest
from fwsim_support import port_listening

from firmware_sim.config import (
    SimConfig,
    SimConfigError,
    from_dict,
    load_sim_config,
    with_overrides,
)
from firmware_sim.kernel import socketcan_available


def failed_start(sim_factory, *args: str, hub: bool = True) -> tuple[int, str]:
    p = sim_factory(*args, hub=hub, wait_ready=False)
    rc = p.proc.wait(20)
    p.stop()
    return rc, p.stderr_text()


# ========================================================================== the command

@pytest.mark.timeout(30)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_ready_line_and_clean_exit(sim_factory, sig):
    p = sim_factory("--node-x", "5", "--node-y", "9")
    assert p.ready_line == ("python-can: interface=socketcand host=127.0.0.1 "
                            f"port={p.port} channel=vcan0")
    host = p.host_helper(5, 9)
    host.nmt(0x01)
    assert set(host.cycle()) == {5, 9}
    assert p.stop(sig) == 0
    assert p.stats["stage"]["nodes"]["x"]["node_id"] == 5
    assert p.stats["bus"]["frames"] > 0 and p.stats["loop_errors"] == 0
    assert not port_listening(p.host, p.port)


@pytest.mark.timeout(30)
def test_channel_and_port_flags(sim_factory):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = sim_factory("--port", str(port), "--channel", "can3")
    assert p.ready_line.endswith(f"port={port} channel=can3")
    host = p.host_helper()                       # opens channel can3 on that port
    beat = host.wait_for(lambda m: m.arbitration_id == 0x701, what="heartbeat")
    assert beat.channel == "can3"


@pytest.mark.timeout(30)
def test_defaults_without_flags(sim_factory):
    ok, why = socketcan_available("vcan0")
    if not ok and port_listening("127.0.0.1", 29536):
        pytest.skip("port 29536 is busy on this machine (another socketcand?)")
    p = sim_factory(hub=False)
    if ok:
        assert p.ready_line == "python-can: interface=socketcan channel=vcan0"
    else:
        assert p.ready_line == ("python-can: interface=socketcand host=127.0.0.1 "
                                "port=29536 channel=vcan0")


@pytest.mark.timeout(30)
def test_port_in_use_exits_2(sim_factory):
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen(1)
        port = blocker.getsockname()[1]
        rc, err = failed_start(sim_factory, "--interface", "hub", "--port", str(port),
                               hub=False)
    assert rc == 2
    assert f"port {port}" in err and "already in use" in err


@pytest.mark.timeout(30)
@pytest.mark.parametrize("args, key, value", [
    (["--node-x", "0"], "drives.node_ids.x", "0"),
    (["--node-y", "128"], "drives.node_ids.y", "128"),
    (["--node-x", "3", "--node-y", "3"], "drives.node_ids.y", "3"),
])
def test_bad_node_id_exits_2(sim_factory, args, key, value):
    rc, err = failed_start(sim_factory, *args)
    assert rc == 2
    assert key in err and f"= {value}" in err


@pytest.mark.timeout(30)
def test_unknown_interface_exits_2(sim_factory):
    rc, err = failed_start(sim_factory, "--interface", "socketcnd", hub=False)
    assert rc == 2 and "bus.interface" in err and "did you mean 'socketcan'" in err


@pytest.mark.timeout(30)
def test_socketcan_without_kernel_can_exits_2(sim_factory):
    ok, why = socketcan_available("vcan0")
    if ok:
        pytest.skip("this kernel has vcan0")
    rc, err = failed_start(sim_factory, "--interface", "socketcan", hub=False)
    assert rc == 2 and "socketcan" in err and why in err


@pytest.mark.timeout(30)
def test_bad_config_file_and_truth_exit_2(sim_factory, sim_yaml, tmp_path):
    rc, err = failed_start(sim_factory, "--config",
                           sim_yaml({"drives": {"hartbeat_ms": 50}}))
    assert rc == 2 and "hartbeat_ms" in err and "did you mean" in err
    rc, err = failed_start(sim_factory, "--truth", str(tmp_path / "nope.yaml"))
    assert rc == 2 and "nope.yaml" in err
    rc, err = failed_start(sim_factory, "--host", "10.0.0.1", hub=False)
    assert rc == 2 and "loopback" in err


# ============================================================================ sim.yaml

def test_shipped_sim_yaml_is_the_defaults():
    cfg = load_sim_config()
    assert cfg == SimConfig()
    assert cfg.drives.node_ids.x == 1 and cfg.drives.node_ids.y == 2
    assert cfg.bus.port == 29536 and cfg.clock.period_s == 0.001


@pytest.mark.parametrize("data, key", [
    ({"bus": {"prot": 1}}, "bus.prot"),
    ({"clock": {"mode": "lockstop"}}, "clock.mode"),
    ({"drives": {"heartbeat_ms": "100"}}, "drives.heartbeat_ms"),
    ({"drives": {"watchdog_periods": True}}, "drives.watchdog_periods"),
    ({"drives": {"limit_switch_mm": math.nan}}, "drives.limit_switch_mm"),
    ({"clock": {"period_s": math.inf}}, "clock.period_s"),
    ({"clock": {"period_s": 0.0010005}}, "clock.period_s"),
    ({"drives": {"node_ids": {"x": 200}}}, "drives.node_ids.x"),
    ({"drives": {"node_ids": {"x": 2, "y": 2}}}, "drives.node_ids.y"),
    ({"bus": {"data_bitrate": 2000000}}, "bus.data_bitrate"),
    ({"bus": {"bitrate": 2000000}}, "bus.bitrate"),
    ({"bus": "hub"}, "bus"),
    ({"seed": -1}, "seed"),
    ({"clock": {"spin": "yes"}}, "clock.spin"),
])
def test_bad_values_name_file_key_and_value(data, key):
    with pytest.raises(SimConfigError) as ei:
        from_dict(data, "my.yaml")
    msg = str(ei.value)
    assert msg.startswith("my.yaml: ") and key in msg


def test_did_you_mean_for_unknown_keys():
    with pytest.raises(SimConfigError,
                       match=r"did you mean 'drives\.watchdog_periods'\?"):
        from_dict({"drives": {"watchdog_period": 5}}, "x.yaml")


def test_yaml_errors(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("bus: [unclosed\n")
    with pytest.raises(SimConfigError, match=r"s.yaml:\d+: malformed YAML"):
        load_sim_config(p)
    p.write_text("clock:\n  period_s: .nan\n")
    with pytest.raises(SimConfigError, match=r"clock.period_s = nan"):
        load_sim_config(p)
    with pytest.raises(SimConfigError, match="missing.yaml: file not found"):
        load_sim_config(tmp_path / "missing.yaml")


def test_overrides_are_validated_too():
    cfg = with_overrides(SimConfig(), {"bus.port": 0, "drives.node_ids.x": 9})
    assert cfg.bus.port == 0 and cfg.drives.node_ids.x == 9
    with pytest.raises(SimConfigError, match=r"command line: drives.node_ids.x = 0"):
        with_overrides(SimConfig(), {"drives.node_ids.x": 0})


def test_fd_timing_config():
    cfg = from_dict({"bus": {"fd": True, "data_bitrate": 5_000_000}})
    assert cfg.bus.fd and cfg.bus.data_bitrate == 5_000_000


@pytest.mark.parametrize("text, spin", [("off", "off"), ("on", "on"), ("'off'", "off"),
                                        ("auto", "auto")])
def test_bare_yaml_on_off_for_spin(tmp_path, text, spin):
    # YAML 1.1 reads a bare on/off as a boolean; the file's author meant the word
    p = tmp_path / "s.yaml"
    p.write_text(f"clock:\n  spin: {text}\n")
    assert load_sim_config(p).clock.spin == spin


def test_spin_auto_is_on_with_more_than_one_cpu_only(monkeypatch):
    import os

    from firmware_sim.stage import spin_enabled

    assert spin_enabled("on") and not spin_enabled("off")
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    # one CPU: the poll would take the host's time
    assert not spin_enabled("auto")
    assert spin_enabled("on")
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    # even when this process is pinned to one CPU
    assert spin_enabled("auto")
