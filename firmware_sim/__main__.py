"""``python -m firmware_sim``: the simulated 2-axis C-185 stage on a CAN bus.

Starts the bus (the userspace socketcand hub, or a kernel SocketCAN interface) and the
two drive nodes, prints one line with the python-can settings that reach them, and runs
until SIGINT/SIGTERM. On exit it prints one ``firmware_sim stats: {json}`` line. With
``--unixcan PATH`` the hub is also served on a Unix socket in binary records (pumhil's
python-can interface ``unixcan``), and the ready line ends in ``unixcan=PATH``.

Exit codes: 0 clean stop, 2 bad configuration / port in use / interface unavailable.
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
from typing import Any

from .bustime import BusTiming
from .config import PROFILES, SimConfig, SimConfigError, load_sim_config, with_overrides
from .faults import FaultSpec, FaultSpecError, check_for_bus, load_faults_file, parse_cli, static_faults
from .hub import BusError, Hub
from .kernel import SocketCanLink, socketcan_available
from .reactor import Reactor
from .socketcand import SocketcandServer
from .truth import TruthConfigError, load_truth

EXIT_USAGE = 2

#: The options that override a config key (the option's value; lockstep: a mode).
_OVERRIDES = (("interface", "bus.interface"), ("host", "bus.host"),
              ("port", "bus.port"), ("channel", "bus.channel"),
              ("bitrate", "bus.bitrate"), ("lockstep", "clock.mode"), ("seed", "seed"),
              ("node_x", "drives.node_ids.x"), ("node_y", "drives.node_ids.y"),
              ("profile", "drives.profile"), ("eds_x", "drives.eds.x"), ("eds_y", "drives.eds.y"),
              ("encoder_node_x", "drives.encoder_node_ids.x"), ("encoder_node_y", "drives.encoder_node_ids.y"),
              ("eds_encoder_x", "drives.encoder_eds.x"), ("eds_encoder_y", "drives.encoder_eds.y"),
              ("od_value", "drives.od_values"), ("sdo_abort", "drives.sdo_aborts"))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m firmware_sim",
        description="Simulated PI C-185 drives (one CAN node per axis) with the stage "
                    "plant. Serves a socketcand bus on loopback, or joins a kernel CAN "
                    "interface.")
    p.add_argument("--config", metavar="FILE", help="simulator config (default: "
                   "firmware_sim/sim.yaml)")
    p.add_argument("--truth", metavar="FILE", help="plant truth config (default: "
                   "firmware_sim/truth.yaml)")
    p.add_argument("--interface", metavar="NAME",
                   help="hub (userspace socketcand server), socketcan (kernel CAN) or "
                        "auto (socketcan where the kernel has the channel, else hub)")
    p.add_argument("--host",
                   help="hub listen address (loopback only; default 127.0.0.1)")
    p.add_argument("--port", type=int,
                   help="hub TCP port (default 29536; 0 = any free port)")
    p.add_argument("--unixcan", metavar="PATH",
                   help="also serve the bus on this Unix socket in binary records "
                        "(@NAME: an abstract socket, no file), next to socketcand: "
                        "python-can's interface unixcan (pumhil/ops/unixcan.py) "
                        "reaches it; hub only")
    p.add_argument("--channel", help="channel name (default vcan0)")
    p.add_argument("--bitrate", type=int, help="nominal bit rate of the timing model")
    p.add_argument("--lockstep", action="store_true",
                   help="lockstep clock: each SYNC advances the plant one period")
    p.add_argument("--seed", type=int, help="plant noise seed")
    p.add_argument("--node-x", type=int, metavar="N",
                   help="node id of the X drive (1..127)")
    p.add_argument("--node-y", type=int, metavar="N",
                   help="node id of the Y drive (1..127)")
    p.add_argument("--profile", choices=PROFILES,
                   help="the nodes' device profile (default pumhil-bridge: docs/protocol.md; "
                        "cia402, cia401+cia406: standard CANopen nodes built from their EDS)")
    p.add_argument("--eds-x", metavar="FILE", help="the X node's EDS (default: the profile's)")
    p.add_argument("--eds-y", metavar="FILE", help="the Y node's EDS (default: the profile's)")
    p.add_argument("--encoder-node-x", type=int, metavar="N",
                   help="cia401+cia406, two nodes per axis: the X encoder module's node id")
    p.add_argument("--encoder-node-y", type=int, metavar="N",
                   help="cia401+cia406, two nodes per axis: the Y encoder module's node id")
    p.add_argument("--eds-encoder-x", metavar="FILE", help="the X encoder module's EDS")
    p.add_argument("--eds-encoder-y", metavar="FILE", help="the Y encoder module's EDS")
    p.add_argument("--od-value", action="append", default=[], metavar="NODE:INDEX:SUB=VALUE",
                   help="set a value in a node's object dictionary at power-on (repeatable)")
    p.add_argument("--sdo-abort", action="append", default=[], metavar="NODE:INDEX:SUB=CODE",
                   help="a node refuses SDO writes of that object with that abort code")
    p.add_argument("--fault", action="append", default=[],
                   metavar="KIND[:KEY=VALUE,...]",
                   help="inject a fault (repeatable), e.g. "
                        "drop:frame=tpdo,axis=x,at=1.0,count=3 or "
                        "drive_fault:axis=y,at=0.5; kinds and keys: "
                        "firmware_sim/faults.py")
    p.add_argument("--faults", metavar="FILE", help="a YAML file with a list of faults "
                   "(added to the config's faults: list)")
    p.add_argument("--check", action="store_true",
                   help="only validate the configuration, the truth and the faults, "
                        "print them, exit 0")
    return p


def _fail(msg: str) -> int:
    print(f"firmware_sim: {msg}", file=sys.stderr, flush=True)
    return EXIT_USAGE


def _config(args: argparse.Namespace) -> tuple[SimConfig, list[FaultSpec]]:
    """The configuration with the command line's overrides, and the faults."""
    cfg = load_sim_config(args.config)
    ov: dict[str, Any] = {}
    for opt, key in _OVERRIDES:
        v = getattr(args, opt)
        if opt == "lockstep":
            v = "lockstep" if v else None
        elif opt in ("od_value", "sdo_abort"):
            v = tuple(v) or None
        if v is not None:
            ov[key] = v
    if ov:
        cfg = with_overrides(cfg, ov, source="command line" if args.config is None
                             else f"{args.config} + command line")
    faults = list(cfg.faults)
    if args.faults:
        faults += load_faults_file(args.faults)
    faults += [parse_cli(text) for text in args.fault]
    nodes = (cfg.drives.node_ids.x, cfg.drives.node_ids.y)
    faults, values, aborts = static_faults(faults, nodes)
    if values or aborts:
        cfg = with_overrides(cfg, {"drives.od_values": cfg.drives.od_values + values,
                                   "drives.sdo_aborts": cfg.drives.sdo_aborts + aborts}, source=cfg.source)
    b = cfg.bus
    check_for_bus(faults, BusTiming(b.bitrate, b.fd, b.data_bitrate),
                  (cfg.drives.node_ids.x, cfg.drives.node_ids.y))
    return cfg, faults


def _interface(cfg: SimConfig, args: argparse.Namespace) -> str:
    """``bus.interface``, with ``auto`` resolved."""
    if cfg.bus.interface != "auto":
        return cfg.bus.interface
    # An explicit hub address means the hub; otherwise the kernel bus if there is one.
    if args.port is not None or args.host is not None or args.unixcan is not None:
        return "hub"
    return "socketcan" if socketcan_available(cfg.bus.channel)[0] else "hub"


def _open_bus(cfg: SimConfig, interface: str, reactor: Reactor,
              unixcan: str | None = None) -> tuple[Hub, list[Any], str]:
    """The hub with its ways out (socketcand server and, with ``unixcan``, the unixcan
    server next to it; or the kernel link), the servers whose clients fault injection
    may disconnect, and the ready line. Raises BusError (nothing left open)."""
    b = cfg.bus
    hub = Hub(reactor, channel=b.channel, timing=BusTiming(b.bitrate, b.fd,
                                                           b.data_bitrate))
    try:
        if interface == "hub":
            server = SocketcandServer(hub, host=b.host, port=b.port,
                                      max_clients=b.max_clients)
            servers: list[Any] = [server]
            ready = (f"python-can: interface=socketcand host={b.host} "
                     f"port={server.port} channel={b.channel}")
            if unixcan is not None:
                from .unixcan import UnixCanServer

                servers.append(UnixCanServer(hub, unixcan, max_clients=b.max_clients))
                ready += f" unixcan={unixcan}"
            return hub, servers, ready
        if unixcan is not None:
            raise BusError(
                "--unixcan serves the userspace hub: it needs --interface hub")
        SocketCanLink(hub, b.channel)
        return hub, [], f"python-can: interface=socketcan channel={b.channel}"
    except BusError:
        hub.close()
        raise


def install_signal_handlers(reactor: Reactor) -> None:
    """SIGINT/SIGTERM stop ``reactor`` cleanly (its wake-up socket interrupts the
    select)."""
    def handler(signum: int, frame: Any) -> None:
        reactor.stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    signal.set_wakeup_fd(reactor.wakeup_fd(), warn_on_full_buffer=False)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cfg, faults = _config(args)
    except (SimConfigError, FaultSpecError) as exc:
        return _fail(str(exc))
    try:
        truth = load_truth(args.truth)
    except TruthConfigError as exc:
        return _fail(f"truth config: {exc}")
    if args.check:
        listed = json.dumps([f.as_dict() for f in faults]) if faults else "none"
        print(f"firmware_sim: configuration ok ({cfg.source}); "
              f"truth ok ({truth.source}); faults: {listed}", flush=True)
        return 0
    from .stage import SimulatedStage

    reactor = Reactor()
    try:
        hub, servers, ready = _open_bus(cfg, _interface(cfg, args), reactor,
                                        args.unixcan)
    except BusError as exc:
        reactor.close()
        return _fail(str(exc))
    stage = SimulatedStage(cfg, reactor, hub, truth=truth)
    injector = None
    if faults:
        from .faults import FaultInjector

        injector = FaultInjector(faults, hub=hub, stage=stage, server=servers,
                                 seed=cfg.seed).install()
    install_signal_handlers(reactor)
    stage.start()
    # Everything allocated so far lives for the whole run: keep it out of the
    # collector's passes, so a collection in the 1 kHz loop only looks at young objects.
    gc.collect()
    gc.freeze()
    x, y = cfg.drives.node_ids.x, cfg.drives.node_ids.y
    print(ready, flush=True)
    print(f"firmware_sim: nodes x={x} y={y} ({cfg.drives.profile}), clock {cfg.clock.mode}, "
          f"{cfg.bus.bitrate} bit/s{' FD' if cfg.bus.fd else ''}", file=sys.stderr,
          flush=True)
    stats = _serve(reactor, hub, stage, injector)
    print("firmware_sim stats: " + json.dumps(stats, default=str), flush=True)
    return 0


def _serve(reactor: Reactor, hub: Hub, stage: Any, injector: Any) -> dict[str, Any]:
    """Run until a signal; then the backlogs out, everything closed, the statistics."""
    try:
        reactor.run()
    finally:
        stage.stop()
        hub.flush_all()
        stats = {"bus": hub.stats(), "stage": stage.stats(),
                 "loop_errors": reactor.loop_errors}
        if injector is not None:
            stats["faults"] = injector.stats()
        hub.close()
        reactor.close()
    return stats


if __name__ == "__main__":
    sys.exit(main())
