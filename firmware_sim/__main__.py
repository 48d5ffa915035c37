"""``python -m firmware_sim``: the simulated 2-axis C-185 stage on a CAN bus.

Starts the bus (the userspace socketcand hub, or a kernel SocketCAN interface) and the two
drive nodes, prints one line with the python-can settings that reach them, and runs until
SIGINT/SIGTERM. On exit it prints one ``firmware_sim stats: {json}`` line.

Exit codes: 0 clean stop, 2 bad configuration / port in use / interface unavailable.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
from typing import Any

from .bus import BusError, Hub, Reactor, SocketCanLink, install_signal_handlers, \
    socketcan_available
from .bustime import BusTiming
from .config import SimConfigError, load_sim_config, with_overrides
from .faults import FaultSpecError, load_faults_file, parse_cli
from .truth import TruthConfigError, load_truth

EXIT_USAGE = 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m firmware_sim",
        description="Simulated PI C-185 drives (one CAN node per axis) with the stage plant. "
                    "Serves a socketcand bus on loopback, or joins a kernel CAN interface.")
    p.add_argument("--config", metavar="FILE", help="simulator config (default: "
                   "firmware_sim/sim.yaml)")
    p.add_argument("--truth", metavar="FILE", help="plant truth config (default: "
                   "firmware_sim/truth.yaml)")
    p.add_argument("--interface", metavar="NAME",
                   help="hub (userspace socketcand server), socketcan (kernel CAN) or auto "
                        "(socketcan where the kernel has the channel, else hub)")
    p.add_argument("--host", help="hub listen address (loopback only; default 127.0.0.1)")
    p.add_argument("--port", type=int, help="hub TCP port (default 29536; 0 = any free port)")
    p.add_argument("--channel", help="channel name (default vcan0)")
    p.add_argument("--bitrate", type=int, help="nominal bit rate of the timing model")
    p.add_argument("--lockstep", action="store_true",
                   help="lockstep clock: each SYNC advances the plant one period")
    p.add_argument("--seed", type=int, help="plant noise seed")
    p.add_argument("--node-x", type=int, metavar="N", help="node id of the X drive (1..127)")
    p.add_argument("--node-y", type=int, metavar="N", help="node id of the Y drive (1..127)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND[:KEY=VALUE,...]",
                   help="inject a fault (repeatable), e.g. drop:frame=tpdo,axis=x,at=1.0,count=3 "
                        "or drive_fault:axis=y,at=0.5; kinds and keys: firmware_sim/faults.py")
    p.add_argument("--faults", metavar="FILE", help="a YAML file with a list of faults "
                   "(added to the config's faults: list)")
    p.add_argument("--check", action="store_true",
                   help="only validate the configuration, the truth and the faults, print "
                        "them, exit 0")
    return p


def _fail(msg: str) -> int:
    print(f"firmware_sim: {msg}", file=sys.stderr, flush=True)
    return EXIT_USAGE


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cfg = load_sim_config(args.config)
        ov: dict[str, Any] = {}
        if args.interface is not None:
            ov["bus.interface"] = args.interface
        if args.host is not None:
            ov["bus.host"] = args.host
        if args.port is not None:
            ov["bus.port"] = args.port
        if args.channel is not None:
            ov["bus.channel"] = args.channel
        if args.bitrate is not None:
            ov["bus.bitrate"] = args.bitrate
        if args.lockstep:
            ov["clock.mode"] = "lockstep"
        if args.seed is not None:
            ov["seed"] = args.seed
        if args.node_x is not None:
            ov["drives.node_ids.x"] = args.node_x
        if args.node_y is not None:
            ov["drives.node_ids.y"] = args.node_y
        if ov:
            cfg = with_overrides(cfg, ov, source="command line" if args.config is None
                                 else f"{args.config} + command line")
        faults = list(cfg.faults)
        if args.faults:
            faults += load_faults_file(args.faults)
        faults += [parse_cli(text) for text in args.fault]
    except (SimConfigError, FaultSpecError) as exc:
        return _fail(str(exc))
    try:
        truth = load_truth(args.truth)
    except TruthConfigError as exc:
        return _fail(f"truth config: {exc}")
    if args.check:
        print(f"firmware_sim: configuration ok ({cfg.source}); truth ok ({truth.source}); faults: "
              + (json.dumps([f.as_dict() for f in faults]) if faults else "none"), flush=True)
        return 0

    interface = cfg.bus.interface
    if interface == "auto":
        # An explicit hub address means the hub; otherwise the kernel bus if there is one.
        if args.port is not None or args.host is not None:
            interface = "hub"
        else:
            interface = "socketcan" if socketcan_available(cfg.bus.channel)[0] else "hub"

    from .stage import SimulatedStage

    reactor = Reactor()
    timing = BusTiming(cfg.bus.bitrate, cfg.bus.fd, cfg.bus.data_bitrate)
    hub = None
    try:
        if interface == "hub":
            hub = Hub(reactor, channel=cfg.bus.channel, timing=timing, host=cfg.bus.host,
                      port=cfg.bus.port, max_clients=cfg.bus.max_clients)
            ready = (f"python-can: interface=socketcand host={cfg.bus.host} port={hub.port} "
                     f"channel={cfg.bus.channel}")
        else:
            hub = Hub(reactor, channel=cfg.bus.channel, timing=timing, port=None)
            SocketCanLink(hub, cfg.bus.channel)
            ready = f"python-can: interface=socketcan channel={cfg.bus.channel}"
        stage = SimulatedStage(cfg, reactor, hub, truth=truth)
    except BusError as exc:
        if hub is not None:
            hub.close()
        reactor.close()
        return _fail(str(exc))

    injector = None
    if faults:
        from .faults import FaultInjector

        injector = FaultInjector(faults, hub=hub, stage=stage, seed=cfg.seed).install()
    install_signal_handlers(reactor)
    stage.start()
    # Everything allocated so far lives for the whole run: keep it out of the collector's
    # passes, so a collection in the 1 kHz loop only looks at young objects.
    gc.collect()
    gc.freeze()
    x, y = cfg.drives.node_ids.x, cfg.drives.node_ids.y
    print(ready, flush=True)
    print(f"firmware_sim: nodes x={x} y={y}, clock {cfg.clock.mode}, "
          f"{cfg.bus.bitrate} bit/s{' FD' if cfg.bus.fd else ''}", file=sys.stderr, flush=True)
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
    print("firmware_sim stats: " + json.dumps(stats, default=str), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
