"""Zenoh configs for phtrack's secured bus: TLS with client certificates, and access control.

Who may command the vehicle (docs/security.md). Every process has an identity, the common
name (CN) of its certificate; every link is TLS with both ends authenticated by one CA.
Each node enforces the same table on the links it has, from the remote end's CN:

    ingress from  may put (and delete)          may query      may serve (queryable)   may hold token
    controller    cmd/**, status, reference     bridge/control control, params         alive/controller
    plant         nav, truth, sim/status        -              sim/control             alive/sim
    bridge        nav, bridge/status            -              bridge/control          alive/bridge
    cli           setpoint                      control,       -                       -
                                                params,
                                                sim/control
    observer      -                             -              -                       -

Anyone authenticated may subscribe and look up liveliness under phtrack/<vehicle>/**, and
every node sends anything under it to anyone (egress is open: a message is checked where
it arrives). Everything else is denied, from anyone.

`configs/security/make_certs.sh` makes the certificates and calls `main` to write one
`<identity>.json5` per identity next to them; a process uses its file through
`[zenoh] config_file` (daemon, plant, bridge) or `--zenoh-config` (the CLI).

The table is per role; `acl` maps roles to CNs (here each role's own name) and
`access_control` builds any such section from {CN: grants}: service/fleet_config.py uses
both for a fleet, where the CNs carry the vehicle's name (`<v>-controller`, ...) and the
vehicle's router holds the CLI's role on its nodes (docs/fleet.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# zenoh.open's wait for peers, as service.transport.OPEN_WAIT_MS (not imported: make_certs.sh runs this
# module with the system's python3, which has no zenoh)
OPEN_WAIT_MS = 100

IDENTITIES = ("controller", "plant", "bridge", "cli", "observer")
NODES = ("controller", "plant", "bridge")  # long-running: each listens on its own port, in this order
DEFAULT_PORTS = (7447, 7448, 7449)


def grants(vehicle: str) -> dict[str, dict[str, list[str]]]:
    """What each role may send a node, as key expressions per kind (see the module's table)."""
    p = f"phtrack/{vehicle}"
    return {
        "controller": {"put": [f"{p}/cmd/**", f"{p}/status", f"{p}/reference"], "query": [f"{p}/bridge/control"],
                       "serve": [f"{p}/control", f"{p}/params"], "token": [f"{p}/alive/controller"]},
        "plant": {"put": [f"{p}/nav", f"{p}/truth", f"{p}/sim/status"], "query": [],
                  "serve": [f"{p}/sim/control"], "token": [f"{p}/alive/sim"]},
        "bridge": {"put": [f"{p}/nav", f"{p}/bridge/status"], "query": [],
                   "serve": [f"{p}/bridge/control"], "token": [f"{p}/alive/bridge"]},
        "cli": {"put": [f"{p}/setpoint"], "query": [f"{p}/control", f"{p}/params", f"{p}/sim/control"],
                "serve": [], "token": []},
        "observer": {"put": [], "query": [], "serve": [], "token": []},
    }


# Zenoh message types per kind of grant, all on ingress (from the identity to this node)
MESSAGES = {"put": ["put", "delete"], "query": ["query"], "serve": ["declare_queryable", "reply"],
            "token": ["liveliness_token"]}
READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
SEND = ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable", "liveliness_token",
        "declare_liveliness_subscriber", "liveliness_query"]


def access_control(by_cn: dict[str, dict[str, list[str]]], read: list[str], send: list[str],
                   relay: list[str] | tuple[str, ...] = ()) -> dict:
    """An `access_control` section: default deny; every CN of `by_cn` may read (declare subscribers,
    liveliness subscribers and queries: READ) on the key expressions `read`; this end sends anything on
    `send` (egress) and passes READ declarations on over `relay` (a router: what the far side reads);
    and each CN's grants (kind -> key expressions, kinds of MESSAGES) are allowed on ingress from it."""
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "key_exprs": list(read), "messages": list(READ)},
        {"id": "send", "permission": "allow", "flows": ["egress"], "key_exprs": list(send), "messages": list(SEND)},
    ]
    if relay:
        rules.append({"id": "relay", "permission": "allow", "flows": ["egress"], "key_exprs": list(relay),
                      "messages": list(READ)})
    policies = [{"rules": [r["id"] for r in rules], "subjects": ["authenticated"]}]
    for cn, kinds in by_cn.items():
        ids = []
        for kind, kexprs in kinds.items():
            if kexprs:
                ids.append(f"{cn} {kind}")
                rules.append({"id": ids[-1], "permission": "allow", "flows": ["ingress"],
                              "messages": MESSAGES[kind], "key_exprs": list(kexprs)})
        if ids:
            policies.append({"rules": ids, "subjects": [cn]})
    subjects = [{"id": "authenticated", "cert_common_names": list(by_cn)}]
    subjects += [{"id": cn, "cert_common_names": [cn]} for cn in by_cn]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def acl(vehicle: str, cns: dict[str, str] | None = None) -> dict:
    """The `access_control` section a vehicle's nodes carry: default deny, each role's grants allowed
    from its certificate's CN (`cns`: role -> CN; default: the role's own name, as make_certs.sh names them)."""
    p = f"phtrack/{vehicle}"
    cns = cns or {role: role for role in IDENTITIES}
    by_role = grants(vehicle)
    return access_control({cns[role]: by_role[role] for role in IDENTITIES if role in cns}, [f"{p}/**"], [f"{p}/**"])


def endpoint(port: int, host: str = "localhost") -> str:
    return f"tls/{host}:{port}"


def zenoh_config(identity: str, certs: Path, vehicle: str = "paper_rov", ports=DEFAULT_PORTS) -> dict:
    """One identity's Zenoh config: peer mode, no multicast, TLS both ways with its own key and cert.

    A node listens on its port and connects to the other nodes'; a client connects to all.
    """
    if identity not in IDENTITIES:
        raise ValueError(f"unknown identity {identity!r} (one of {', '.join(IDENTITIES)})")
    certs = Path(certs).resolve()
    key, cert = str(certs / f"{identity}.key"), str(certs / f"{identity}.pem")
    by_node = dict(zip(NODES, ports))
    listen = [endpoint(by_node[identity])] if identity in by_node else []
    connect = [endpoint(port) for node, port in by_node.items() if node != identity]
    tls = {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True, "verify_name_on_connect": True,
           "connect_private_key": key, "connect_certificate": cert}
    if listen:
        tls.update(listen_private_key=key, listen_certificate=cert)
    return {
        "mode": "peer",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "delay": OPEN_WAIT_MS},  # as the TOML-built sessions (transport.py)
        "transport": {"link": {"protocols": ["tls"], "tls": tls}},
        "access_control": acl(vehicle),
    }


def json5_text(identity: str, config: dict) -> str:
    head = (f"// phtrack Zenoh config of identity {identity!r}: TLS with client certificates + access control.\n"
            "// Written by configs/security/make_certs.sh (service/security.py); see docs/security.md.\n")
    return head + json.dumps(config, indent=2) + "\n"


def write_configs(out: Path, vehicle: str = "paper_rov", ports=DEFAULT_PORTS) -> list[Path]:
    paths = []
    for ident in IDENTITIES:
        p = Path(out) / f"{ident}.json5"
        p.write_text(json5_text(ident, zenoh_config(ident, Path(out), vehicle, ports)))
        paths.append(p)
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m service.security", description="write the per-identity Zenoh configs")
    ap.add_argument("certs", type=Path, help="directory of ca.pem and <identity>.pem/.key; the configs go here too")
    ap.add_argument("--vehicle", default="paper_rov")
    ap.add_argument("--ports", type=int, nargs=3, default=list(DEFAULT_PORTS), metavar=("CTL", "PLANT", "BRIDGE"))
    a = ap.parse_args(argv)
    for p in write_configs(a.certs, a.vehicle, tuple(a.ports)):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
