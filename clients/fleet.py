"""`phtrack fleet`: the vehicles alive on the bus, with mode, position and the age of their status (issue 16).

A vehicle is alive while its controller's liveliness token is (phtrack/<v>/alive/controller):
through routers that is what a shore station sees come and go. For each one the command
listens to phtrack/*/status for up to `--listen-s` and prints the newest: its mode, eta
and how old it was when read (from its envelope stamp: across hosts that includes the
clock offset between them). `--watch` does it again every `--interval` seconds (`--count`
frames): a shore operator's view of every vehicle at once.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from pathlib import Path

from service import bus, validate
from service.config import ZenohConfig
from service.transport import ALL_ENDPOINTS, open_session


def survey(session, timeout: float, listen_s: float) -> list[dict]:
    """[{vehicle, mode, reason, eta, error_m, age_s}] for every controller alive, newest status each (None if none came)."""
    from clients.setpoint import alive_vehicles

    newest: dict[str, dict] = {}
    lock = threading.Lock()
    all_seen = threading.Event()
    names: list[str] = []

    def on_status(sample) -> None:
        parts = str(sample.key_expr).split("/")
        try:
            st = bus.decode_map(sample.payload.to_bytes())
        except bus.BusError:
            return  # not ours to judge here; the vehicle's own status is what is listed
        with lock:
            newest[parts[1]] = st
            if names and all(n in newest for n in names):
                all_seen.set()

    sub = session.declare_subscriber(f"{bus.PREFIX}/*/status", on_status)
    try:
        found = alive_vehicles(session, timeout)
        with lock:
            names.extend(found)
            if all(n in newest for n in names):
                all_seen.set()
        if found:
            all_seen.wait(listen_s)
    finally:
        sub.undeclare()
    now = time.time()
    rows = []
    with lock:
        for n in found:
            st = newest.get(n)
            rows.append({"vehicle": n, "mode": st.get("mode") if st else None, "reason": st.get("reason") if st else None,
                         "eta": st.get("eta") if st else None,
                         "error_m": math.hypot(*st["error"][:2]) if st and st.get("error") else None,  # horizontal, to the plan
                         "age_s": (now - st["t"]) if st and isinstance(st.get("t"), (int, float)) else None})
    return rows


def _row_text(r: dict) -> str:
    eta = r["eta"]
    if eta:
        pos = ", ".join(f"{x:.2f}" for x in eta[:-1]) + f", {math.degrees(eta[-1]):.1f} deg"
    else:
        pos = "-"
    age = f"{r['age_s']:.2f} s" if r["age_s"] is not None else "no status"
    err = f"{r['error_m'] * 100:.1f} cm" if r.get("error_m") is not None else "-"
    return f"{r['vehicle']:<16} {r['mode'] or '-':<9} {pos:<32} {err:<9} {age}"


def add_parser(sub) -> None:
    p = sub.add_parser("fleet", help="list the vehicles alive on the bus: mode, position, age of their status",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"Zenoh endpoint(s), e.g. the shore router (default: {', '.join(ALL_ENDPOINTS)})")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="a Zenoh JSON5 config instead (TLS, access control); its endpoints replace --connect")
    p.add_argument("--timeout", type=validate.arg(validate.timeout), default=1.0,
                   help="seconds to wait for liveliness replies (default 1)")
    p.add_argument("--listen-s", type=validate.arg(validate.timeout), default=1.0,
                   help="seconds to wait for each vehicle's status (default 1; status comes at a few Hz)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--watch", action="store_true", help="list again every --interval seconds until Ctrl-C (or --count)")
    p.add_argument("--interval", type=validate.arg(validate.interval), default=1.0, help="--watch: seconds between lists")
    p.add_argument("--count", type=int, default=None, metavar="N", help="--watch: stop after N lists")
    p.set_defaults(func=cmd_fleet)


def cmd_fleet(args: argparse.Namespace) -> int:
    zc = args.zenoh_config.resolve() if args.zenoh_config is not None else None
    if zc is not None and not zc.is_file():
        print(f"error: --zenoh-config: no such file: {zc}", file=sys.stderr)
        return 2
    problem = validate.endpoint_options(args.connect, ())
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    if args.count is not None and args.count < 1:
        print(f"error: --count {args.count}: must be at least 1", file=sys.stderr)
        return 2
    session = open_session(ZenohConfig(listen=(), connect=tuple(args.connect or ALL_ENDPOINTS), config_file=zc))
    frames = 0
    try:
        while True:
            t0 = time.monotonic()
            rows = survey(session, args.timeout, args.listen_s)
            _print(rows, args.json, clear=args.watch and not args.json and sys.stdout.isatty())
            frames += 1
            if not args.watch or (args.count is not None and frames >= args.count):
                break
            time.sleep(max(0.0, args.interval - (time.monotonic() - t0)))
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0


def _print(rows: list[dict], as_json: bool, clear: bool) -> None:
    if as_json:
        print(json.dumps({"t": time.time(), "vehicles": rows}), flush=True)
        return
    lines = [f"{'vehicle':<16} {'mode':<9} {'position (N, E[, D], psi)':<32} {'error':<9} status age"]
    lines += [_row_text(r) for r in rows] or ["(no controller alive)"]
    print(("\x1b[2J\x1b[H" if clear else "") + "\n".join(lines) + ("\n" if clear else ""), flush=True)
