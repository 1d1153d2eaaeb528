"""Every config of a fleet from one short description (issue 16; docs/fleet.md): the pure part.

A fleet description (TOML, configs/fleet/fleet.toml) names a shore station, N vehicles
(their host, port base and base daemon/plant configs), the operators (who may command which
vehicles) and the observers (who read everything). From it this module derives, without
touching a disk:

- the validated `Fleet` (`parse_fleet`: every error names the file, the key and what is allowed);
- the TLS identities to certify (`identities`: CN, directory, subject alternative names);
- the text of every other file (`render`: {path relative to the output directory: text}):
  per vehicle its controller.toml / sim.toml (the base configs with the vehicle's name and
  its Zenoh JSON5), the JSON5 of its controller, plant and router; on shore the router's and
  one per operator and observer; COMMANDS.md, the command line of every process.

Topology (docs/fleet.md): on a vehicle host the controller and the plant are a TLS peer mesh
on loopback (nav and commands never go through a router); the vehicle router listens on the
vehicle host's address (port base + 3) and connects to both nodes; the shore router connects
to every vehicle router; operators and observers are clients of the shore router only.
Access control (default deny, from the far end's certificate CN) is in every node and
router: `node_acl`, `vehicle_router_acl`, `shore_router_acl`.

clients/fleet_config.py is the shell: it reads the description and the base configs, runs
openssl and writes the files.
"""

from __future__ import annotations

import ipaddress
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service import security
from service.config import CONFIG_DIR, ConfigError, Section, read_toml, set_keys

REPO = CONFIG_DIR.parent  # relative base-config paths of a description are taken from here
# a node's or router's reconnect period: a link comes back within ~1 s of its far end (clients/router.py)
RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}
PORT_RANGE = (1024, 65532)  # a vehicle's port base: its four ports base..base+3 must be unprivileged ports
LEASE_RANGE = (100, 60000)  # ms, as `phtrack router --lease-ms`
ROLES = ("controller", "plant", "bridge")  # a vehicle's nodes (the bridge: port reserved, no config made yet)
_LABEL = r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_DNS = rf"(?=.{{1,253}}$){_LABEL}(\.{_LABEL})*"  # a DNS host name
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # bus vehicle names (service/bus.py), identity names
SHORE = "shore"  # the shore's directory (so no vehicle may be called so), the token phtrack/<v>/alive/shore
SHORE_ROUTER = "shore-router"  # the shore router's CN
ALL = "phtrack/**"  # every vehicle's keys


@dataclass(frozen=True)
class Shore:
    host: str  # the address the vehicle routers reach the shore router at
    router_port: int
    lease_ms: int  # every router's and node's Zenoh lease


@dataclass(frozen=True)
class Vehicle:
    name: str
    host: str  # this vehicle host's address on the shore network (its router listens there)
    port_base: int
    controller: Path  # base daemon config (absolute)
    sim: Path  # base plant config (absolute)

    @property
    def controller_port(self) -> int:
        return self.port_base

    @property
    def plant_port(self) -> int:
        return self.port_base + 1

    @property
    def bridge_port(self) -> int:
        return self.port_base + 2

    @property
    def router_port(self) -> int:
        return self.port_base + 3

    def cn(self, role: str) -> str:
        """The CN of one of this vehicle's identities: controller, plant, bridge, router."""
        return f"{self.name}-{role}"


@dataclass(frozen=True)
class Operator:
    name: str
    vehicles: tuple[str, ...]  # the vehicles it may command ("*" resolved to all)

    @property
    def cn(self) -> str:
        return f"op-{self.name}"


@dataclass(frozen=True)
class Observer:
    name: str

    @property
    def cn(self) -> str:
        return f"obs-{self.name}"


@dataclass(frozen=True)
class Fleet:
    path: Path  # the description file
    shore: Shore
    vehicles: tuple[Vehicle, ...]
    operators: tuple[Operator, ...]
    observers: tuple[Observer, ...]

    def vehicle(self, name: str) -> Vehicle:
        return next(v for v in self.vehicles if v.name == name)


@dataclass(frozen=True)
class Identity:
    cn: str  # the certificate's common name: who the far end of a link is, for the ACLs
    directory: str  # relative to the output directory: <vehicle> or shore
    san: tuple[str, ...]  # subjectAltName entries, e.g. ("DNS:localhost", "IP:127.0.0.1")


# ----------------------------------------------------------------------------- the description


def load_fleet(path: str | Path) -> Fleet:
    """Read and validate a fleet description (ConfigError naming the file and the key)."""
    path = Path(path)
    return parse_fleet(path, read_toml(path))


def _integer(sec: Section, key: str, lo: int, hi: int) -> int:
    value = sec.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise sec.error(key, f"must be a whole number in [{lo}, {hi}], got {value!r}")
    return value


def _host(sec: Section, key: str) -> str:
    value = sec.string(key)
    try:
        ipaddress.ip_address(value)
        return value
    except ValueError:
        pass
    if not re.fullmatch(_DNS, value):
        raise sec.error(key, f"must be an IP address or a DNS name, got {value!r}")
    return value


def _name(sec: Section, key: str) -> str:
    value = sec.get(key)
    if not isinstance(value, str) or not _NAME.match(value):
        raise sec.error(key, f"must be 1-64 of A-Z a-z 0-9 _ -, got {value!r}")
    return value


def _config_path(sec: Section, key: str) -> Path:
    p = Path(sec.string(key))
    return p if p.is_absolute() else (REPO / p).resolve()


def _entries(doc: Section, key: str, required: bool) -> list[Section]:
    raw = doc.table.get(key, None)
    if raw is None:
        if required:
            raise doc.error(key, f"missing: at least one [[{key}]]")
        return []
    if not isinstance(raw, list) or not raw or not all(isinstance(t, dict) for t in raw):
        raise doc.error(key, f"must be an array of tables [[{key}]] (at least one)")
    return [Section(doc.path, f"{key} #{i + 1}", t) for i, t in enumerate(raw)]


def parse_fleet(path: Path, doc_table: Any) -> Fleet:
    """The validated Fleet of a parsed description; ConfigError naming `path`, the table and the key."""
    doc = Section(path, "", doc_table)
    doc.check_keys({"shore", "vehicles", "operators", "observers"})
    s = doc.sub("shore")
    s.check_keys({"host", "router_port", "lease_ms"})
    shore = Shore(host=_host(s, "host"), router_port=_integer(s, "router_port", PORT_RANGE[0], 65535),
                  lease_ms=_integer(s, "lease_ms", *LEASE_RANGE))

    vehicles = []
    for sec in _unique(doc, "vehicles", required=True):
        sec.check_keys({"name", "host", "port_base", "controller", "sim"})
        name = _name(sec, "name")
        if name == SHORE:
            raise sec.error("name", f"{SHORE!r} is the shore's directory: name the vehicle otherwise")
        vehicles.append(Vehicle(name=name, host=_host(sec, "host"), port_base=_integer(sec, "port_base", *PORT_RANGE),
                                controller=_config_path(sec, "controller"), sim=_config_path(sec, "sim")))
    _check_ports(path, shore, vehicles)
    names = tuple(v.name for v in vehicles)
    operators = tuple(_operator(sec, names) for sec in _unique(doc, "operators"))
    observers = []
    for sec in _unique(doc, "observers"):
        sec.check_keys({"name"})
        observers.append(Observer(_name(sec, "name")))
    fleet = Fleet(path=path, shore=shore, vehicles=tuple(vehicles), operators=operators, observers=tuple(observers))
    cns: dict[str, str] = {}
    for ident in identities(fleet):
        if ident.cn in cns:
            raise ConfigError(f"{path}: two identities would have the certificate name {ident.cn!r} "
                              f"({cns[ident.cn]} and {ident.directory}): rename a vehicle, operator or observer")
        cns[ident.cn] = ident.directory
    return fleet


def _unique(doc: Section, key: str, required: bool = False) -> list[Section]:
    """The [[key]] entries (none: [] unless required), refused if two have one name."""
    entries, seen = _entries(doc, key, required), {}
    for sec in entries:
        name = _name(sec, "name")
        if name in seen:
            raise sec.error("name", f"{name!r} is already the name of [{seen[name]}]: {key} names must be unique")
        seen[name] = sec.name
    return entries


def _operator(sec: Section, names: tuple[str, ...]) -> Operator:
    """An [[operators]] entry: its name and the vehicles it may command (of `names`, or "*": all)."""
    sec.check_keys({"name", "vehicles"})
    which = sec.get("vehicles")
    if not isinstance(which, list) or not which or not all(isinstance(w, str) for w in which):
        raise sec.error("vehicles", f"must be a non-empty list of vehicle names (or [\"*\"] for all), got {which!r}")
    for w in which:
        if w != "*" and w not in names:
            raise sec.error("vehicles", f"{w!r} is no vehicle of this fleet (its vehicles: {', '.join(names)}; \"*\" = all)")
    return Operator(_name(sec, "name"), names if "*" in which else tuple(dict.fromkeys(which)))


def _check_ports(path: Path, shore: Shore, vehicles: list[Vehicle]) -> None:
    """No two listeners on one host and port: a vehicle's four ports (base..base+3: its nodes' on loopback,
    its router's on the host's address) and the shore router's port on a host that is also a vehicle's."""
    used: dict[tuple[str, int], str] = {}
    for i, v in enumerate(vehicles):
        ports = range(v.port_base, v.port_base + 4)
        for port in ports:
            other = used.get((v.host, port))
            if other is not None:
                raise ConfigError(f"{path}: [vehicles #{i + 1}] port_base: vehicle {v.name!r} (ports {ports[0]}-"
                                  f"{ports[-1]}) and {other} both use port {port} on host {v.host}: vehicles on one host "
                                  "need port bases at least 4 apart (each uses base..base+3)")
        for port in ports:
            used[(v.host, port)] = f"vehicle {v.name!r} (ports {ports[0]}-{ports[-1]})"
    other = used.get((shore.host, shore.router_port))
    if other is not None:
        raise ConfigError(f"{path}: [shore] router_port: the shore router and {other} both use port {shore.router_port} "
                          f"on host {shore.host}: move one of them")


# ----------------------------------------------------------------------------- identities


def _san(*hosts: str) -> tuple[str, ...]:
    out = ["DNS:localhost", "IP:127.0.0.1"]
    for h in hosts:
        try:
            entry = f"IP:{ipaddress.ip_address(h)}"
        except ValueError:
            entry = f"DNS:{h}"
        if entry not in out:
            out.append(entry)
    return tuple(out)


def identities(fleet: Fleet) -> tuple[Identity, ...]:
    """Every key and certificate of the fleet: per vehicle its controller, plant and router (SAN:
    loopback and the vehicle host); on shore the router (SAN: the shore host), each operator and observer."""
    out = []
    for v in fleet.vehicles:
        out += [Identity(v.cn(role), v.name, _san(v.host)) for role in ("controller", "plant", "router", "recorder")]
    out.append(Identity(SHORE_ROUTER, SHORE, _san(fleet.shore.host)))
    out += [Identity(o.cn, SHORE, _san()) for o in (*fleet.operators, *fleet.observers)]
    return tuple(out)


# ----------------------------------------------------------------------------- access control


def node_acl(v: Vehicle) -> dict:
    """A vehicle node's ACL: its vehicle's nodes (<v>-controller, <v>-plant, <v>-bridge) their roles'
    grants; the vehicle router (<v>-router: the whole shore reaches the node through it) the CLI's grants
    and the shore's presence token phtrack/<v>/alive/shore; egress open on phtrack/<v>/**. Reading
    (declaring a subscriber, a liveliness subscriber or query) on phtrack/**: the router passes on the
    shore's declarations as they are, and a wider one than the rule (`phtrack fleet`'s phtrack/*/status)
    would be denied as a whole; the node still sends only phtrack/<v>/**."""
    p = f"phtrack/{v.name}"
    g = security.grants(v.name)
    by_cn = {v.cn(role): g[role] for role in ROLES}
    by_cn[v.cn("router")] = {**g["cli"], "put": [*g["cli"]["put"], f"{p}/{SHORE}"], "token": [f"{p}/alive/{SHORE}"]}
    by_cn[v.cn("recorder")] = {"put": [], "query": [], "serve": [], "token": []}  # the vehicle's own log: reads only
    return security.access_control(by_cn, [ALL], [f"{p}/**"])


def vehicle_router_acl(v: Vehicle) -> dict:
    """The vehicle router's ACL: its own nodes their grants; the shore router the CLI's grants and the
    presence token phtrack/<v>/alive/shore; egress open on phtrack/<v>/**. Reading on phtrack/**, and
    passing reads on to the nodes over phtrack/** (egress), for the shore's wide declarations (node_acl)."""
    p = f"phtrack/{v.name}"
    g = security.grants(v.name)
    by_cn = {v.cn(role): g[role] for role in ROLES}
    by_cn[SHORE_ROUTER] = {**g["cli"], "put": [*g["cli"]["put"], f"{p}/{SHORE}"], "token": [f"{p}/alive/{SHORE}"]}
    return security.access_control(by_cn, [ALL], [f"{p}/**"], relay=[ALL])


def vehicle_grants(name: str) -> dict[str, list[str]]:
    """All a vehicle's nodes may send, as one identity: what the shore router takes from its router."""
    out: dict[str, list[str]] = {"put": [], "query": [], "serve": [], "token": []}
    for role in ROLES:
        for kind, kexprs in security.grants(name)[role].items():
            out[kind] += [k for k in kexprs if k not in out[kind]]
    return out


def shore_router_acl(fleet: Fleet) -> dict:
    """The shore router's ACL: each vehicle router its vehicle's node grants (phtrack/<v>/** only: one
    vehicle cannot speak for another); each operator the CLI's grants on its vehicles only; observers
    (and everyone) read phtrack/**; egress open on phtrack/**."""
    by_cn: dict[str, dict[str, list[str]]] = {}
    for v in fleet.vehicles:
        by_cn[v.cn("router")] = vehicle_grants(v.name)
    for o in fleet.operators:
        cli = [security.grants(name)["cli"] for name in o.vehicles]
        by_cn[o.cn] = {kind: [k for g in cli for k in g[kind]] for kind in ("put", "query", "serve", "token")}
    for o in fleet.observers:
        by_cn[o.cn] = {"put": [], "query": [], "serve": [], "token": []}
    return security.access_control(by_cn, [ALL], [ALL])


# ----------------------------------------------------------------------------- Zenoh configs


def endpoint(host: str, port: int) -> str:
    try:
        if ipaddress.ip_address(host).version == 6:
            return f"tls/[{host}]:{port}"
    except ValueError:
        pass
    return f"tls/{host}:{port}"


def loopback(port: int) -> str:
    return endpoint("127.0.0.1", port)


def zenoh_config(mode: str, certs: Path, cn: str, listen: list[str], connect: list[str], lease_ms: int, acl: dict) -> dict:
    """One identity's Zenoh config: `mode`, explicit endpoints, TLS both ways with its own key and cert
    (absolute paths: `certs`/<cn>.key and .pem) and the fleet's CA (`certs`/../ca.pem), the fleet's
    lease, reconnecting as a router does, and its ACL."""
    key, cert = str(certs / f"{cn}.key"), str(certs / f"{cn}.pem")
    tls = {"root_ca_certificate": str(certs.parent / "ca.pem"),
           "enable_mtls": True, "verify_name_on_connect": True, "connect_private_key": key, "connect_certificate": cert}
    if listen:
        tls.update(listen_private_key=key, listen_certificate=cert)
    return {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect, "retry": dict(RETRY)},
        # no gossip either: a node must not learn the shore router's address and link to it past its vehicle router
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}, "delay": security.OPEN_WAIT_MS},
        "transport": {"link": {"protocols": ["tls"], "tls": tls, "tx": {"lease": lease_ms}}},
        "access_control": acl,
    }


def vehicle_configs(fleet: Fleet, v: Vehicle, out: Path) -> dict[str, dict]:
    """The Zenoh configs of a vehicle host: {file name: config} of its controller, plant and router."""
    d, lease = out / v.name, fleet.shore.lease_ms
    acl = node_acl(v)
    return {
        "controller.json5": zenoh_config("peer", d, v.cn("controller"), [loopback(v.controller_port)],
                                         [loopback(v.plant_port)], lease, acl),
        "plant.json5": zenoh_config("peer", d, v.cn("plant"), [loopback(v.plant_port)], [loopback(v.controller_port)],
                                    lease, acl),
        "router.json5": zenoh_config("router", d, v.cn("router"), [endpoint(v.host, v.router_port)],
                                     [loopback(v.controller_port), loopback(v.plant_port)], lease, vehicle_router_acl(v)),
        # the vehicle's own recorder (a black box that logs through a cut shore link): a peer of the mesh, reads only
        "recorder.json5": zenoh_config("peer", d, v.cn("recorder"), [], [loopback(v.controller_port), loopback(v.plant_port)],
                                       lease, recorder_acl(v)),
    }


def recorder_acl(v: Vehicle) -> dict:
    """The vehicle recorder's ACL: it takes what its vehicle's nodes send them (data, replies, tokens)."""
    by_cn = {v.cn(role): vehicle_grants(v.name) for role in ROLES}
    return security.access_control(by_cn, [ALL], [f"phtrack/{v.name}/**"])


# what an operator's or observer's session takes from the shore router, its only link: the vehicles'
# data, replies and liveliness tokens (the routers checked who sent them); it serves nobody queries
SHORE_TO_CLIENTS = {"put": [ALL], "query": [], "serve": [ALL], "token": [ALL]}


def shore_configs(fleet: Fleet, out: Path) -> dict[str, dict]:
    """The Zenoh configs on shore: {file name: config} of the router, each operator and observer."""
    d, s = out / SHORE, fleet.shore
    ep = endpoint(s.host, s.router_port)
    out_ = {"router.json5": zenoh_config("router", d, SHORE_ROUTER, [ep],
                                         [endpoint(v.host, v.router_port) for v in fleet.vehicles], s.lease_ms,
                                         shore_router_acl(fleet))}
    client_acl = security.access_control({SHORE_ROUTER: SHORE_TO_CLIENTS}, [ALL], [ALL])
    for o in (*fleet.operators, *fleet.observers):
        out_[f"{o.cn}.json5"] = zenoh_config("client", d, o.cn, [], [ep], s.lease_ms, client_acl)
    return out_


def json5_text(cn: str, config: dict) -> str:
    head = (f"// phtrack fleet: Zenoh config of identity {cn!r} (TLS with client certificates + access control).\n"
            "// Written by `phtrack fleet-config` (service/fleet_config.py); see docs/fleet.md.\n")
    return head + json.dumps(config, indent=2) + "\n"


# ----------------------------------------------------------------------------- daemon and plant TOML


def derive_toml(text: str, base: Path, name: str, config_file: str, listen: int, connect: tuple[int, ...],
                overrides: dict[str, str]) -> str:
    """A copy of a base daemon or plant config (its text) for a fleet vehicle: its `name`, the vehicle
    path made absolute, `[zenoh] config_file` (relative to the new file), listen/connect on loopback (used
    only if config_file is cleared), and `overrides` {"section.key": "toml value"} (as clients.launch.configure)."""
    text = re.sub(r'^name = "[^"]*".*$', f'name = "{name}"  # bus prefix: phtrack/{name}/...', text, flags=re.M)
    text = re.sub(r'^vehicle = "([^"]*)".*$',
                  lambda m: f'vehicle = "{(base.parent / m.group(1)).resolve()}"  # the base\'s, absolute', text, flags=re.M)
    text = re.sub(r'^listen = \[[^\]]*\].*$', f'listen = ["tcp/127.0.0.1:{listen}"]  # (used only without config_file)',
                  text, flags=re.M)
    text = re.sub(r'^connect = \[[^\]]*\].*$', "connect = [" + ", ".join(f'"tcp/127.0.0.1:{p}"' for p in connect) + "]",
                  text, flags=re.M)
    text = f"# {name}: made by `phtrack fleet-config` from {base} (docs/fleet.md)\n" + text
    overrides = {"zenoh.config_file": f"{json.dumps(config_file)}  # TLS + access control of the fleet, next to this file",
                 **overrides}
    text, missing = set_keys(text, overrides)
    if missing:
        raise ConfigError(f"{base}: no such keys to set: {', '.join(sorted(missing))}")
    return text


# ----------------------------------------------------------------------------- everything


def commands(fleet: Fleet, out: Path) -> str:
    """COMMANDS.md: the command line of every process on every host."""
    s = fleet.shore
    lines = [f"# The processes of the fleet `{fleet.path}`", "",
             "Generated by `phtrack fleet-config` (docs/fleet.md). Copy to each host only its own directory and",
             "`ca.pem` (never `ca.key`), at the same absolute path (the JSON5 files name their keys by it).", ""]
    for v in fleet.vehicles:
        d = out / v.name
        lines += [f"## Vehicle host `{v.name}` ({v.host})", "", "```",
                  f"phtrack controller --config {d / 'controller.toml'}",
                  f"phtrack sim --config {d / 'sim.toml'}",
                  f"phtrack router --config {d / 'router.json5'}",
                  f"phtrack record {v.name}.mcap --vehicle {v.name} --zenoh-config {d / 'recorder.json5'}   # optional: the vehicle's own log",
                  "```", ""]
    d = out / SHORE
    presence = " ".join(f"--presence {v.name}" for v in fleet.vehicles)
    lines += [f"## Shore ({s.host})", "", "```", f"phtrack router --config {d / 'router.json5'} {presence}", "```", ""]
    for o in fleet.operators:
        lines += [f"Operator `{o.name}` (may command {', '.join(o.vehicles)}):", "", "```"]
        lines += [f"phtrack setpoint --zenoh-config {d / (o.cn + '.json5')} --vehicle {name} arm" for name in o.vehicles]
        lines += [f"phtrack setpoint --zenoh-config {d / (o.cn + '.json5')} --vehicle {o.vehicles[0]} goto 1 0 0 --wait",
                  f"phtrack fleet --zenoh-config {d / (o.cn + '.json5')}", "```", ""]
    for o in fleet.observers:
        lines += [f"Observer `{o.name}` (reads every vehicle, commands none):", "", "```",
                  f"phtrack fleet --zenoh-config {d / (o.cn + '.json5')}",
                  *(f"phtrack record {o.name}-{v.name}.mcap --vehicle {v.name} --zenoh-config {d / (o.cn + '.json5')}"
                    for v in fleet.vehicles), "```", ""]
    return "\n".join(lines)


def render(fleet: Fleet, out: Path, bases: dict[Path, str],
           overrides: dict[str, dict[str, str]] | None = None) -> dict[str, str]:
    """Every file but the keys and certificates: {path relative to `out`: text}. `bases`: the text of each
    base config the vehicles name; `overrides`: {"controller" | "sim": {"section.key": "toml value"}}."""
    out = Path(out).resolve()
    overrides = overrides or {}
    files: dict[str, str] = {}
    for v in fleet.vehicles:
        for fname, cfg in vehicle_configs(fleet, v, out).items():
            files[f"{v.name}/{fname}"] = json5_text(v.cn(fname.split(".")[0]), cfg)
        files[f"{v.name}/controller.toml"] = derive_toml(bases[v.controller], v.controller, v.name, "controller.json5",
                                                         v.controller_port, (v.plant_port,), overrides.get("controller", {}))
        files[f"{v.name}/sim.toml"] = derive_toml(bases[v.sim], v.sim, v.name, "plant.json5", v.plant_port,
                                                  (v.controller_port,), overrides.get("sim", {}))
    for fname, cfg in shore_configs(fleet, out).items():
        files[f"{SHORE}/{fname}"] = json5_text(SHORE_ROUTER if fname == "router.json5" else fname[:-6], cfg)
    files["COMMANDS.md"] = commands(fleet, out)
    return files
