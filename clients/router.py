"""`phtrack router`: a Zenoh router in a zenoh-python session (issue 16; docs/fleet.md).

zenohd is not on PyPI; the eclipse-zenoh wheel has the router's routing and its access
control in its core, so a session opened with mode "router" routes as zenohd does (without
plugins or the admin space). A vehicle host runs one beside its peer mesh (nav and commands
stay on that mesh), the shore host one that connects to every vehicle's router.

The router listens on `--listen` and keeps trying `--connect` (another router, or the
vehicle's peers) until they answer; `--config FILE.json5` replaces both with a whole Zenoh
configuration (TLS, access control; `phtrack fleet-config` writes them), whose mode must be
"router". `--presence VEHICLE` (repeatable) declares the liveliness token
phtrack/<VEHICLE>/alive/shore while it runs and puts a heartbeat on phtrack/<VEHICLE>/shore
every HEARTBEAT_S: the shore router tells each vehicle its shore is there (the heartbeat
because a cut link is data that stops at once, while Zenoh's session can outlive it). It runs until SIGINT or SIGTERM and prints one line when it is up.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from service import bus, validate
from service.config import ZenohConfig
from service.fleet_config import RETRY
from service.transport import TransportError, zenoh_config, zenoh_error_text


HEARTBEAT_S = 0.2  # --presence: the heartbeat's period (the daemons' [operator] shore_timeout_s is 1 s)


def router_config(listen: tuple[str, ...], connect: tuple[str, ...], lease_ms: int) -> zenoh.Config:
    """A router's Zenoh configuration on explicit endpoints: no multicast scouting, a short
    reconnect period, and `lease_ms` as its lease (how long it takes others to notice it gone)."""
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("connect/retry", json.dumps(RETRY))
    c.insert_json5("transport/link/tx/lease", str(lease_ms))
    return c


def _endpoints(cfg: zenoh.Config, key: str) -> list[str]:
    """listen/connect endpoints of a router config (a list, or Zenoh's per-mode map)."""
    eps = json.loads(cfg.get_json(f"{key}/endpoints"))
    return list(eps.get("router", [])) if isinstance(eps, dict) else list(eps)


def add_router(sub) -> None:
    p = sub.add_parser("router", help="a Zenoh router (a vehicle host's or the shore's)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7450 (repeat for more)")
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="endpoint to keep connected to: another router or this vehicle's nodes (repeat)")
    p.add_argument("--lease-ms", type=int, default=1000, metavar="MS",
                   help="the router's lease: others notice it gone within ~1-2x this (default 1000; Zenoh's is 10000)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE.json5",
                   help="a whole Zenoh configuration instead (TLS, access control); its mode must be router")
    p.add_argument("--presence", action="append", default=[], metavar="VEHICLE",
                   help="declare the liveliness token phtrack/VEHICLE/alive/shore while running (repeat; the shore's)")
    p.set_defaults(func=cmd_router)


def _config(args) -> zenoh.Config | str:
    """The router's Zenoh configuration from the arguments, or what is wrong with them (one line)."""
    if args.config is not None:
        if args.listen or args.connect:
            return "--config replaces --listen and --connect: give one or the other"
        try:
            cfg = zenoh_config(ZenohConfig(listen=(), connect=(), config_file=args.config))
        except TransportError as e:  # the file is missing or Zenoh refuses it
            return str(e)
        mode = json.loads(cfg.get_json("mode"))
        if mode != "router":
            return f"{args.config}: mode is {mode!r}, must be \"router\""
        return cfg
    problem = validate.endpoint_options(args.connect, args.listen)
    if problem is not None:
        return problem
    if not args.listen:
        return "give at least one --listen endpoint (or --config)"
    if not 100 <= args.lease_ms <= 60000:
        return f"--lease-ms {args.lease_ms}: must be 100-60000"
    return router_config(tuple(args.listen), tuple(args.connect), args.lease_ms)


def cmd_router(args) -> int:
    try:
        presence = [bus.Keys(v).alive("shore") for v in args.presence]
    except ValueError as e:
        print(f"phtrack router: error: --presence: {e}", file=sys.stderr)
        return 2
    cfg = _config(args)
    if isinstance(cfg, str):
        print(f"phtrack router: error: {cfg}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as e:
        print(f"phtrack router: error: {args.config or ', '.join(args.listen)}: the router cannot open: {zenoh_error_text(e)}",
              file=sys.stderr)
        return 2
    try:
        tokens = [session.liveliness().declare_token(k) for k in presence]
        beats = [session.declare_publisher(bus.Keys(v).shore) for v in args.presence]
        src, seq = f"router-{session.info.zid()}"[:40], 0
        print(f"router {session.info.zid()} listening on {', '.join(_endpoints(cfg, 'listen'))}; "
              f"connecting to {', '.join(_endpoints(cfg, 'connect')) or 'nothing'}"
              + (f"; presence {', '.join(presence)}" if presence else ""), flush=True)
        last, t_check = None, 0.0
        while not stop.wait(HEARTBEAT_S if beats else 1.0):
            seq += 1
            for pub in beats:
                pub.put(bus.pack(bus.envelope(src, seq, time.time())))
            if time.monotonic() - t_check >= 1.0:
                t_check = time.monotonic()
                routers = sorted(str(z) for z in session.info.routers_zid())
                if routers != last:
                    print(f"{time.strftime('%H:%M:%S')} routers linked: {len(routers)} {' '.join(routers)}", flush=True)
                    last = routers
        for t in tokens:
            t.undeclare()
    finally:
        session.close()
    return 0
