"""Issue 16: `phtrack fleet-config` (service/fleet_config.py, clients/fleet_config.py) and the routers'
access control in a fleet (docs/fleet.md).

Pure: the example description parses; bad descriptions are refused naming the file and the key,
and the command then writes nothing; the ACLs hold what they should. Live, on loopback with real
processes: two vehicles on one host (daemon, plant and router each) and the shore router, all from
the generated configs; an operator allowed one vehicle arms it and flies a goto through two
routers and TLS, and gets nothing through to the other; the observer lists both and commands none.
"""

from __future__ import annotations

import json
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import uuid

import pytest
import zenoh

from clients.cli import main as cli_main
from clients.fleet_config import generate
from clients.launch import Process, free_port, wait_for
from service import bus
from service.config import ConfigError
from service.fleet_config import load_fleet, node_acl, parse_fleet, shore_router_acl, vehicle_router_acl

from conftest import ROOT
from sitl import NO_REALTIME

EXAMPLE = ROOT / "configs" / "fleet" / "fleet.toml"


def description(shore_port: int = 7460, bases=(("rov_a", "127.0.0.1", 7447), ("rov_b", "127.0.0.1", 7451)),
                operators=(("alice", '["rov_a"]'),), observers=("survey_log",), shore_host: str = "127.0.0.1",
                controller: str = "configs/controller.toml") -> str:
    text = f'[shore]\nhost = "{shore_host}"\nrouter_port = {shore_port}\nlease_ms = 1000\n'
    for name, host, base in bases:
        text += (f'\n[[vehicles]]\nname = "{name}"\nhost = "{host}"\nport_base = {base}\n'
                 f'controller = "{controller}"\nsim = "configs/sim.toml"\n')
    for name, vehicles in operators:
        text += f'\n[[operators]]\nname = "{name}"\nvehicles = {vehicles}\n'
    for name in observers:
        text += f'\n[[observers]]\nname = "{name}"\n'
    return text


def load_text(tmp_path, text: str):
    p = tmp_path / "fleet.toml"
    p.write_text(text)
    return load_fleet(p)


# ----------------------------------------------------------------------------- pure


def test_the_example_description_parses():
    f = load_fleet(EXAMPLE)
    assert [(v.name, v.host, v.port_base) for v in f.vehicles] == [("rov_a", "10.77.1.1", 7447),
                                                                   ("rov_b", "10.77.1.2", 7447)]
    assert f.vehicles[0].controller == ROOT / "configs" / "controller.toml"
    assert f.vehicles[0].sim == ROOT / "configs" / "sim.toml"
    assert (f.shore.host, f.shore.router_port, f.shore.lease_ms) == ("10.77.0.1", 7450, 1000)
    assert {o.name: o.vehicles for o in f.operators} == {"alice": ("rov_a",), "bob": ("rov_a", "rov_b")}  # "*" = all
    assert [o.cn for o in f.observers] == ["obs-survey_log"]


BAD = {
    "an operator names an unknown vehicle": (
        dict(operators=(("alice", '["rov_a", "rov_z"]'),)), ["[operators #1] vehicles", "'rov_z'", "rov_a, rov_b"]),
    "two vehicles with one name": (
        dict(bases=(("rov_a", "127.0.0.1", 7447), ("rov_a", "127.0.0.1", 7451))),
        ["[vehicles #2] name", "'rov_a'", "unique"]),
    "two operators with one name": (
        dict(operators=(("alice", '["rov_a"]'), ("alice", '["rov_b"]'))), ["[operators #2] name", "'alice'"]),
    "colliding ports on one host": (
        dict(bases=(("rov_a", "127.0.0.1", 7447), ("rov_b", "127.0.0.1", 7449))),
        ["[vehicles #2] port_base", "'rov_b'", "'rov_a'", "7449", "127.0.0.1", "at least 4 apart"]),
    "the shore router on a vehicle's port": (
        dict(shore_port=7450, bases=(("rov_a", "127.0.0.1", 7447),)), ["[shore] router_port", "'rov_a'", "7450"]),
    "a port base out of range": (
        dict(bases=(("rov_a", "127.0.0.1", 65534),)), ["[vehicles #1] port_base", "[1024, 65532]", "65534"]),
    "a bad vehicle name": (
        dict(bases=(("rov/a", "127.0.0.1", 7447),), operators=()), ["[vehicles #1] name", "A-Z a-z 0-9 _ -"]),
}


@pytest.mark.parametrize("what", list(BAD))
def test_bad_descriptions_name_the_file_and_key(tmp_path, what):
    kwargs, wanted = BAD[what]
    with pytest.raises(ConfigError) as e:
        load_text(tmp_path, description(**kwargs))
    msg = str(e.value)
    assert str(tmp_path / "fleet.toml") in msg, msg
    for w in wanted:
        assert w in msg, f"{what}: {w!r} not in {msg!r}"


@pytest.mark.parametrize("cut, key", [('host = "127.0.0.1"\nrouter_port', "[shore] host: missing"),
                                      ("port_base = 7451\n", "[vehicles #2] port_base: missing"),
                                      ('[[observers]]\nname = "survey_log"\n', None)])
def test_a_missing_key_is_named(tmp_path, cut, key):
    text = description()
    assert cut in text
    text = text.replace(cut, "router_port" if cut.startswith("host") else "")
    if key is None:  # observers (and operators) are optional
        assert load_text(tmp_path, text).observers == ()
        return
    with pytest.raises(ConfigError) as e:
        load_text(tmp_path, text)
    assert str(tmp_path / "fleet.toml") in str(e.value) and key in str(e.value), str(e.value)


def test_a_bad_description_exits_2_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "fleet.toml"
    bad.write_text(description(operators=(("alice", '["nobody"]'),)))
    out = tmp_path / "out"
    assert cli_main(["fleet-config", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "[operators #1] vehicles" in err and "'nobody'" in err, err
    assert not out.exists()
    bad.write_text(description())  # a good description, but a --set key the base config does not have
    assert cli_main(["fleet-config", str(bad), "--out", str(out), "--set", "controller.watchdog.no_such_key=1"]) == 2
    assert "watchdog.no_such_key" in capsys.readouterr().err and not out.exists()


def _rules(acl: dict, subject: str) -> list[dict]:
    ids = {r for p in acl["policies"] if subject in p["subjects"] for r in p["rules"]}
    return [r for r in acl["rules"] if r["id"] in ids]


def _keys(acl: dict, subject: str, flow: str = "ingress") -> set[str]:
    return {k for r in _rules(acl, subject) if flow in r["flows"] and r["id"] not in ("read", "send", "relay")
            for k in r["key_exprs"]}


def test_the_acls_grant_what_the_fleet_table_says():
    f = parse_fleet(EXAMPLE, __import__("tomllib").loads(EXAMPLE.read_text()))
    shore = shore_router_acl(f)
    assert shore["default_permission"] == "deny"
    # op-alice (rov_a only): the CLI's grants, every key rov_a's
    assert _keys(shore, "op-alice") == {"phtrack/rov_a/setpoint", "phtrack/rov_a/control", "phtrack/rov_a/params",
                                        "phtrack/rov_a/sim/control"}
    assert {k.split("/")[1] for k in _keys(shore, "op-bob")} == {"rov_a", "rov_b"}
    assert _keys(shore, "obs-survey_log") == set()  # observers only read
    # a vehicle router speaks for its own vehicle only
    a = _keys(shore, "rov_a-router")
    assert all(k.startswith("phtrack/rov_a/") for k in a)
    assert {"phtrack/rov_a/status", "phtrack/rov_a/control", "phtrack/rov_a/alive/controller", "phtrack/rov_a/nav"} <= a
    assert "phtrack/rov_a/setpoint" not in a  # commands come from shore, not from the vehicle
    # everyone authenticated reads phtrack/** (phtrack fleet: phtrack/*/status, phtrack/*/alive/controller)
    read = next(r for r in shore["rules"] if r["id"] == "read")
    assert read["key_exprs"] == ["phtrack/**"] and "put" not in read["messages"]
    auth = next(s for s in shore["subjects"] if s["id"] == "authenticated")["cert_common_names"]
    assert set(auth) == {"rov_a-router", "rov_b-router", "op-alice", "op-bob", "obs-survey_log"}
    # the vehicle router: the shore router gets the CLI's grants, the presence token and heartbeat; nodes their own
    v = vehicle_router_acl(f.vehicle("rov_a"))
    assert _keys(v, "shore-router") == {"phtrack/rov_a/setpoint", "phtrack/rov_a/control", "phtrack/rov_a/params",
                                        "phtrack/rov_a/sim/control", "phtrack/rov_a/alive/shore", "phtrack/rov_a/shore"}
    assert "phtrack/rov_a/cmd/**" in _keys(v, "rov_a-controller") and "phtrack/rov_a/nav" in _keys(v, "rov_a-plant")
    assert next(r for r in v["rules"] if r["id"] == "send")["key_exprs"] == ["phtrack/rov_a/**"]
    # the vehicle's nodes: the router is the CLI (plus the presence token); no other vehicle's names
    n = node_acl(f.vehicle("rov_a"))
    assert _keys(n, "rov_a-router") == _keys(v, "shore-router")
    assert not any("rov_b" in json.dumps(x) for x in (v, n))


# ----------------------------------------------------------------------------- live


def free_base(avoid: set[int]) -> int:
    """A port base whose four ports nobody listens on, not within 4 of the bases in `avoid`."""
    while True:
        base = free_port()
        if base > 65532 or any(abs(base - b) < 4 for b in avoid):
            continue
        try:
            for p in range(base + 1, base + 4):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", p))
        except OSError:
            continue
        avoid.add(base)
        return base


# The vehicles fly the tuned gains of configs/controller.realistic.toml (certified down to 3 Hz of nav, 60 ms
# late): two vehicles (four 1 kHz loops with the shipped files) on 2 cores with five other processes left the
# Appendix gains' nav too slow or stale (FAILSAFE) on a loaded machine. Here the loop runs at 200 Hz on 50 Hz
# nav, the plant steps at 500 Hz, normal scheduling, no current (at rest while disarmed), and the daemon
# watches the shore's presence (60 s: never lost here) so that its status says whether it sees the token.
SETS = {
    **{f"controller.{k}": v for k, v in NO_REALTIME.items()}, **{f"sim.{k}": v for k, v in NO_REALTIME.items()},
    "controller.controller.rate_hz": "200.0", "controller.operator.timeout_s": "60.0",
    "sim.nav.rate_hz": "50.0", "sim.sim.step_hz": "500.0", "sim.sim.command_timeout_s": "0.1",
    "sim.disturbance.current_on_s": "1e6",
}


def params_round_trips_ms(session, vehicle: str, src: str, n: int = 20) -> list[float]:
    """n `params` get round trips (ms) from `session` to the vehicle's daemon: the operator -> vehicle command latency."""
    q = session.declare_querier(bus.Keys(vehicle).params, timeout=2.0)
    wait_for(lambda: q.matching_status.matching, 5, f"the querier to match {vehicle}'s params")
    rtt = []
    for seq in range(1, n + 1):
        t1 = time.perf_counter()
        got = [x for x in q.get(payload=bus.encode_params_request(bus.Envelope(src, seq, time.time()))) if x.ok]
        rtt.append((time.perf_counter() - t1) * 1e3)
        assert got, "no params reply"
    return rtt


def phtrack(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "clients.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_two_vehicles_and_a_shore_from_the_generated_configs(tmp_path, capsys):
    avoid: set[int] = set()
    a, b = f"fa{uuid.uuid4().hex[:5]}", f"fb{uuid.uuid4().hex[:5]}"
    desc = tmp_path / "fleet.toml"
    bases = ((a, "127.0.0.1", free_base(avoid)), (b, "127.0.0.1", free_base(avoid)))
    desc.write_text(description(free_base(avoid), bases=bases, operators=(("alice", f'["{a}"]'),), observers=("log",),
                                controller="configs/controller.realistic.toml"))
    out = tmp_path / "fleet"
    t0 = time.perf_counter()
    sets = [x for k, v in SETS.items() for x in ("--set", f"{k}={v}")]
    assert cli_main(["fleet-config", str(desc), "--out", str(out), *sets]) == 0
    gen_s = time.perf_counter() - t0
    capsys.readouterr()
    for key in out.rglob("*.key"):
        assert key.stat().st_mode & 0o077 == 0, key  # private keys: owner only
    cmds = (out / "COMMANDS.md").read_text()
    assert f"phtrack router --config {out / 'shore' / 'router.json5'} --presence {a} --presence {b}" in cmds
    assert f"phtrack setpoint --zenoh-config {out / 'shore' / 'op-alice.json5'} --vehicle {a} arm" in cmds

    t0 = time.monotonic()
    procs = [Process(["router", "--config", str(out / "shore" / "router.json5"), "--presence", a, "--presence", b])]
    for v in (a, b):
        procs += [Process(["controller", "--config", str(out / v / "controller.toml")]),
                  Process(["sim", "--config", str(out / v / "sim.toml")]),
                  Process(["router", "--config", str(out / v / "router.json5")])]
    alice = obs = None
    try:
        # a client session needs its router up: zenoh.open fails at once otherwise
        wait_for(lambda: any("listening on" in ln for ln in procs[0].lines), 20, "the shore router up")
        obs = zenoh.open(zenoh.Config.from_file(str(out / "shore" / "obs-log.json5")))
        status: dict[str, list[dict]] = {a: [], b: []}
        lock = threading.Lock()

        def on_status(sample):
            v = str(sample.key_expr).split("/")[1]
            with lock:
                status.setdefault(v, []).append(bus.decode_map(sample.payload.to_bytes()))
        obs.declare_subscriber("phtrack/*/status", on_status)  # as phtrack fleet: one wildcard subscriber
        heard = lambda v: status[v] and status[v][-1].get("nav_last_ms") is not None  # noqa: E731
        wait_for(lambda: heard(a) and heard(b), 40, "both daemons, hearing their plants, on shore")
        up_s = time.monotonic() - t0
        # the shore router's presence token reached each daemon through its vehicle router
        wait_for(lambda: all((status[v][-1].get("operator") or {}).get("shore") for v in (a, b)), 10,
                 "each daemon to see the shore's presence token")

        cfg = {who: str(out / "shore" / f"{who}.json5") for who in ("op-alice", "obs-log")}

        def setpoint(who, v, *verb, timeout="2"):
            return phtrack("setpoint", "--zenoh-config", cfg[who], "--vehicle", v, "--timeout", timeout, *verb)

        # alice's arm of the other vehicle runs beside her own commands (it waits out its timeout)
        refused: list[subprocess.CompletedProcess] = []
        other = threading.Thread(target=lambda: refused.append(setpoint("op-alice", b, "arm")))
        other.start()
        r = setpoint("op-alice", a, "arm", timeout="10")
        assert r.returncode == 0 and "ok" in r.stdout, r.stdout + r.stderr
        # the observer's arm of either vehicle gets no answer (the shore router drops its queries)
        for v in (a, b):
            env = bus.Envelope("obs-test", 1, time.time())
            got = [x for x in obs.get(bus.Keys(v).control, payload=bus.encode_control(env, "arm"), timeout=1.0) if x.ok]
            assert got == [], f"the observer's arm of {v} was answered"
        r = setpoint("op-alice", a, "goto", "1", "0", "0", "--wait", "--json", timeout="30")
        assert r.returncode == 0, r.stdout + r.stderr
        other.join(60)
        assert refused and refused[0].returncode == 3 and "did not answer" in refused[0].stderr, refused
        # rov_b stayed disarmed: every status since the start, and two more after the refused commands returned
        with lock:
            k = len(status[b])
        wait_for(lambda: len(status[b]) >= k + 2, 5, "two more statuses of the second vehicle")
        with lock:
            modes_b = {s["mode"] for s in status[b]}
            last_a = status[a][-1]
        assert modes_b == {"STANDBY"}, modes_b
        assert last_a["mode"] == "ACTIVE" and abs(last_a["eta"][0] - 1.0) < 0.1 and abs(last_a["eta"][1]) < 0.1, last_a

        # the observer's phtrack fleet lists both, with their modes
        r = phtrack("fleet", "--zenoh-config", cfg["obs-log"], "--json", "--timeout", "2", "--listen-s", "2")
        assert r.returncode == 0, r.stderr
        rows = {row["vehicle"]: row for row in json.loads(r.stdout)["vehicles"]}
        assert set(rows) == {a, b} and rows[b]["mode"] == "STANDBY", rows
        assert rows[a]["mode"] in bus.MODES and abs(rows[a]["eta"][0] - 1.0) < 0.2, rows  # where alice sent it

        # operator -> vehicle latency through two routers with TLS and the ACLs: params get round trips
        alice = zenoh.open(zenoh.Config.from_file(cfg["op-alice"]))
        rtt = params_round_trips_ms(alice, a, "test")
        print(f"\nfleet-config {gen_s:.2f} s; 2 vehicles + shore up (status with nav on shore) {up_s:.1f} s; "
              f"params round trip operator->daemon via 2 routers p50 {statistics.median(rtt):.2f} ms, max {max(rtt):.2f} ms")
    finally:
        for s in (alice, obs):
            if s is not None:
                s.close()
        for p in procs:
            p.stop()


def test_the_shore_presence_token_goes_with_the_shore_router(tmp_path):
    """A vehicle's node sees phtrack/<v>/alive/shore (the shore router's --presence) through its vehicle
    router; frozen (SIGSTOP: as a cut link) the shore is gone after 1-2x the lease, back on SIGCONT;
    killed, gone at once (the kernel closes its sockets)."""
    avoid: set[int] = set()
    v = f"fp{uuid.uuid4().hex[:5]}"
    desc = tmp_path / "fleet.toml"
    desc.write_text(description(free_base(avoid), bases=((v, "127.0.0.1", free_base(avoid)),), operators=(), observers=()))
    out = tmp_path / "fleet"
    generate(desc, out)
    shore = Process(["router", "--config", str(out / "shore" / "router.json5"), "--presence", v])
    sessions = []
    try:
        sessions.append(zenoh.open(zenoh.Config.from_file(str(out / v / "router.json5"))))
        node = zenoh.open(zenoh.Config.from_file(str(out / v / "controller.json5")))  # the daemon's identity and port
        sessions.append(node)
        events: list[tuple[float, str]] = []

        def on_token(s):
            events.append((time.monotonic(), "PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE"))
        node.liveliness().declare_subscriber(f"phtrack/{v}/alive/shore", on_token, history=True)
        wait_for(lambda: events, 20, "the shore's presence token at the vehicle's node")
        assert events[-1][1] == "PUT", events

        def after(action, kind: str, timeout: float) -> float:
            n, t0 = len(events), time.monotonic()
            action()
            wait_for(lambda: len(events) > n, timeout, f"the token's {kind}")
            assert [k for _, k in events[n:]] == [kind], events[n:]
            return events[n][0] - t0

        frozen = after(lambda: shore.proc.send_signal(signal.SIGSTOP), "DELETE", 5)
        back = after(lambda: shore.proc.send_signal(signal.SIGCONT), "PUT", 5)
        killed = after(shore.proc.kill, "DELETE", 5)
        assert 0.5 <= frozen <= 2.5, frozen  # the lease is 1000 ms: not before half of it, within 2.5x
        assert killed < 0.5, killed
        print(f"\nshore presence at the vehicle: frozen router gone after {frozen:.2f} s, back {back:.2f} s after "
              f"SIGCONT; killed gone after {killed * 1e3:.0f} ms (lease 1000 ms)")
    finally:
        if shore.proc.poll() is None:
            shore.proc.send_signal(signal.SIGCONT)
        shore.stop()
        for s in sessions:
            s.close()
