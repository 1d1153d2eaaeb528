"""Opening Zenoh sessions the phtrack way: peer mode on explicit endpoints, no multicast.

Zenoh's default listens on every interface and scouts by multicast; phtrack instead lists
its endpoints. The embedded default (no router, no configuration, one machine) is a small
loopback mesh: each long-running node listens on its own port and connects to the others'
(controller 7447, plant 7448, bridge 7449), so whichever starts or restarts later makes
the link. Clients listen on nothing and connect to all three. A `[zenoh] config_file`
(Zenoh JSON5) replaces all of this for multi-host deployments with routers.
"""

from __future__ import annotations

import json
import re

import zenoh

from service.config import ConfigError, ZenohConfig
from service.validate import endpoint

CONTROLLER_ENDPOINT = "tcp/127.0.0.1:7447"
PLANT_ENDPOINT = "tcp/127.0.0.1:7448"
BRIDGE_ENDPOINT = "tcp/127.0.0.1:7449"
ALL_ENDPOINTS = (CONTROLLER_ENDPOINT, PLANT_ENDPOINT, BRIDGE_ENDPOINT)
# The longest zenoh.open waits for peers to answer (Zenoh's scouting/delay, 500 ms by default).
# On the loopback mesh, with 20 ms, a liveliness query right after the open found every token
# in 10 of 10 opens; 100 ms leaves room for a loaded machine. A JSON5 config_file sets its own.
OPEN_WAIT_MS = 100


class TransportError(ConfigError):
    """A session that cannot open as configured: one line naming the endpoint or file and what to change."""


def zenoh_error_text(e: Exception) -> str:
    """Zenoh's message on one line, without its Rust source locations."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(e))
    return " ".join(text.split())


def zenoh_config(zc: ZenohConfig, where: str = "") -> zenoh.Config:
    """The Zenoh configuration of `zc`; TransportError (prefixed with `where`, e.g. the TOML
    file and section) for an endpoint or a JSON5 file Zenoh does not accept."""
    pre = f"{where} " if where else ""
    if zc.config_file is not None:
        try:
            return zenoh.Config.from_file(str(zc.config_file))
        except zenoh.ZError as e:
            key = "config_file " if where else ""  # where: a TOML file's [zenoh] section, whose config_file it is
            raise TransportError(f"{pre}{key}{zc.config_file}: not a valid Zenoh JSON5 config (fix the file or "
                                 f"point to another): {zenoh_error_text(e)}") from None
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    # zenoh.open waits up to scouting/delay for the peers it hears of (the ones that listen on
    # nothing, CLI and recorder sessions, never answer): 500 ms by default, on ~2 opens in 3 here,
    # where the links and declarations are there in ~10 ms. Every CLI command paid it.
    c.insert_json5("scouting/delay", str(OPEN_WAIT_MS))
    for key, eps in (("listen", zc.listen), ("connect", zc.connect)):
        for ep in eps:
            problem = endpoint(ep)
            if problem is None:
                try:
                    c.insert_json5(f"{key}/endpoints", json.dumps([ep]))
                except zenoh.ZError as e:
                    problem = f"is refused by Zenoh ({zenoh_error_text(e)})"
            if problem is not None:
                raise TransportError(f"{pre}{key} endpoint {ep!r} {problem}")
        c.insert_json5(f"{key}/endpoints", json.dumps(list(eps)))
    return c


def open_session(zc: ZenohConfig, where: str = "") -> zenoh.Session:
    """A Zenoh session; TransportError naming the endpoint when one cannot be listened on
    (e.g. the port is taken by another process) or the configuration is refused."""
    cfg = zenoh_config(zc, where)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as e:
        pre = f"{where} " if where else ""
        text = zenoh_error_text(e)
        m = re.search(r"listener bound to (\S+?):? \[", text)
        if m is not None or "listener" in text:
            ep = m.group(1) if m else ", ".join(zc.listen)
            cause = "already in use by another process" if "in use" in text else text
            raise TransportError(f"{pre}listen endpoint {ep}: {cause}: stop that process or listen on another port") from None
        src = zc.config_file if zc.config_file is not None else f"listen {list(zc.listen)}, connect {list(zc.connect)}"
        raise TransportError(f"{pre}Zenoh could not open a session with {src}: {text}") from None


def client_config(connect: tuple[str, ...] = ALL_ENDPOINTS) -> ZenohConfig:
    """A client's (CLI, recorder, test) configuration: listen on nothing, connect to all."""
    return ZenohConfig(listen=(), connect=tuple(connect), config_file=None)
