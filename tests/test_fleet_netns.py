"""Issue 16: a fleet of three vehicle hosts and a shore host, each host a Linux network
namespace, over real Zenoh routers with TLS and the generated access control.

Made by `phtrack fleet-config` from one description: per vehicle host (a namespace) the
daemon, the plant and the vehicle router, on the namespace's own loopback (all three use
the same ports); the shore (the root namespace) runs the shore router, one recorder per
vehicle, the CLI, and this test's observer session. Each vehicle namespace reaches the shore
by one veth pair on a bridge (10.80.N.0/24); a vehicle's shore link is cut by `ip link set
down` of its end of the pair (the route goes, nothing is reset).

Pass:
- the operator allowed every vehicle arms each one and sends it a goal; the shore sees all
  three track (status through two routers); `phtrack fleet --watch` follows the three;
- the operator allowed only the first vehicle cannot command the second (no answer, and
  the second's goal is unchanged), and does command the first (positive control);
- the first vehicle's shore link cut for CUT_S: on the vehicle (its own recorder, on its
  own host) it stays ACTIVE, its tracking error's p95 during the cut stays within 1.5x
  (+5 mm) of the CUT_S before, and its daemon sees the shore gone ([operator] on_loss =
  continue: nothing else changes); the shore sees the vehicle leave (liveliness) and come
  back; the other two keep sending status to shore through the cut;
- the shore's recorders hold all three vehicles' status.
Printed: the shore -> vehicle command latency (a params query through two routers), the
tracking error before and during the cut, and the leave / return detection times.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import threading
import time
import uuid

import zenoh

from clients.launch import Process, wait_for
from clients.recording import read_recording
from service import bus
from sitl import NO_REALTIME
from test_fleet_config import params_round_trips_ms, phtrack
from test_netcut import _netns_permitted, ip, ns_process

from conftest import ROOT, skip_unless_ci

CUT_S = 15.0
LEASE_MS = 1000  # the fleet's lease: a cut link is seen within ~1-2x this
OPERATOR_TIMEOUT_S = 3.0
PORT_BASE = 7447  # every vehicle host has its ports to itself
SHORE_PORT = 7450
SPEED = 0.3  # m/s: each vehicle is under way through the whole run
SETS = {
    **{f"controller.{k}": v for k, v in NO_REALTIME.items()}, **{f"sim.{k}": v for k, v in NO_REALTIME.items()},
    # three daemons and three plants on two cores: 200 Hz loops (these gains are certified from 3 Hz of nav)
    "controller.controller.rate_hz": "200.0", "sim.sim.step_hz": "200.0",
    "controller.operator.timeout_s": str(OPERATOR_TIMEOUT_S), "controller.operator.on_loss": '"continue"',
}


def _free_octet() -> int:
    used = ip("-4", "-o", "addr").stdout + ip("-4", "route").stdout
    start = os.getpid() % 200
    for i in range(200):
        n = 20 + (start + i) % 200
        if f"10.80.{n}." not in used:
            return n
    raise RuntimeError("no free 10.80.N subnet")


class Hosts:
    """The shore (root namespace, on a bridge) and one namespace per vehicle with a veth onto the bridge."""

    def __init__(self, n_vehicles: int):
        tag = f"{os.getpid() % 10**5}{time.monotonic_ns() % 100:02d}"
        n = _free_octet()
        self.shore_ip = f"10.80.{n}.1"
        self.br = f"pfbr{tag}"
        self.ns = [f"pfv{k}{tag}" for k in range(n_vehicles)]
        self.dev = [f"pfv{k}{tag}" for k in range(n_vehicles)]  # the vehicle's end (in its namespace)
        self.root_dev = [f"pfr{k}{tag}" for k in range(n_vehicles)]
        self.ips = [f"10.80.{n}.{11 + k}" for k in range(n_vehicles)]
        self._made: list[tuple[str, ...]] = []
        try:
            ip("link", "add", self.br, "type", "bridge")
            self._made.append(("link", "del", self.br))
            ip("addr", "add", f"{self.shore_ip}/24", "dev", self.br)
            ip("link", "set", self.br, "up")
            for ns, dev, rdev, addr in zip(self.ns, self.dev, self.root_dev, self.ips):
                ip("netns", "add", ns)
                self._made.append(("netns", "del", ns))
                ip("-n", ns, "link", "set", "lo", "up")
                ip("link", "add", rdev, "type", "veth", "peer", "name", dev, "netns", ns)
                self._made.append(("link", "del", rdev))
                ip("link", "set", rdev, "master", self.br)
                ip("link", "set", rdev, "up")
                ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                ip("-n", ns, "link", "set", dev, "up")
        except BaseException:
            self.close()
            raise

    def cut(self, k: int) -> None:
        ip("-n", self.ns[k], "link", "set", self.dev[k], "down")

    def restore(self, k: int) -> None:
        ip("-n", self.ns[k], "link", "set", self.dev[k], "up")

    def close(self) -> None:
        for cmd in reversed(self._made):
            ip(*cmd, check=False)
        self._made.clear()


def _description(hosts: Hosts, names: list[str]) -> str:
    text = f'[shore]\nhost = "{hosts.shore_ip}"\nrouter_port = {SHORE_PORT}\nlease_ms = {LEASE_MS}\n'
    for name, addr in zip(names, hosts.ips):
        text += (f'\n[[vehicles]]\nname = "{name}"\nhost = "{addr}"\nport_base = {PORT_BASE}\n'
                 f'controller = "{ROOT / "configs" / "controller.realistic.toml"}"\n'
                 f'sim = "{ROOT / "configs" / "sim.realistic.toml"}"\n')
    text += f'\n[[operators]]\nname = "alice"\nvehicles = ["{names[0]}"]\n'
    text += '\n[[operators]]\nname = "bob"\nvehicles = ["*"]\n'
    text += '\n[[observers]]\nname = "log"\n'
    return text


def _p95(xs: list[float]) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(0.95 * len(xs)))]


def test_three_vehicles_and_a_shore_through_routers_with_one_shore_link_cut(tmp_path):
    problem = _netns_permitted()
    if problem is not None:
        skip_unless_ci(problem)
    names = [f"v{k}{uuid.uuid4().hex[:5]}" for k in range(3)]
    a, b, c = names
    hosts = Hosts(3)
    procs: list[Process] = []
    obs = None
    try:
        desc = tmp_path / "fleet.toml"
        desc.write_text(_description(hosts, names))
        out = tmp_path / "fleet"
        sets = [x for k, v in SETS.items() for x in ("--set", f"{k}={v}")]
        r = phtrack("fleet-config", str(desc), "--out", str(out), *sets)
        assert r.returncode == 0, r.stdout + r.stderr
        shore = out / "shore"
        cfg = {who: str(shore / f"{who}.json5") for who in ("op-alice", "op-bob", "obs-log")}

        t_up = time.monotonic()
        shore_router = Process(["router", "--config", str(shore / "router.json5"), *[x for v in names for x in ("--presence", v)]])
        procs.append(shore_router)
        for ns, v in zip(hosts.ns, names):
            procs += [ns_process(ns, ["controller", "--config", str(out / v / "controller.toml")]),
                      ns_process(ns, ["sim", "--config", str(out / v / "sim.toml")]),
                      ns_process(ns, ["router", "--config", str(out / v / "router.json5")])]
        local_rec = tmp_path / f"{a}-onboard.mcap"  # the first vehicle's own log, on its host: it sees the cut from inside
        procs.append(ns_process(hosts.ns[0], ["record", str(local_rec), "--vehicle", a, "--zenoh-config",
                                              str(out / a / "recorder.json5")]))
        wait_for(lambda: any("listening on" in ln for ln in shore_router.lines), 20, "the shore router up")
        recs = {v: tmp_path / f"shore-{v}.mcap" for v in names}
        procs += [Process(["record", str(recs[v]), "--vehicle", v, "--zenoh-config", cfg["obs-log"]]) for v in names]

        # the test's own session on shore: the observer identity, through the shore router only
        obs = zenoh.open(zenoh.Config.from_file(cfg["obs-log"]))
        status: dict[str, list[tuple[float, dict]]] = {v: [] for v in names}
        alive: list[tuple[float, str, bool]] = []  # (time, vehicle, present) of the controllers' tokens
        lock = threading.Lock()

        def on_status(sample):
            v = str(sample.key_expr).split("/")[1]
            with lock:
                status.setdefault(v, []).append((time.monotonic(), bus.decode_map(sample.payload.to_bytes())))

        def on_alive(sample):
            with lock:
                alive.append((time.monotonic(), str(sample.key_expr).split("/")[1], sample.kind == zenoh.SampleKind.PUT))

        obs.declare_subscriber("phtrack/*/status", on_status)
        obs.liveliness().declare_subscriber("phtrack/*/alive/controller", on_alive, history=True)
        heard = lambda v: status[v] and status[v][-1][1].get("nav_last_ms") is not None  # noqa: E731
        wait_for(lambda: all(heard(v) for v in names), 60, "the three daemons, hearing their plants, on shore")
        up_s = time.monotonic() - t_up
        wait_for(lambda: all((status[v][-1][1].get("operator") or {}).get("shore") for v in names), 10,
                 "each daemon to see the shore's presence token")

        def setpoint(who, v, *verb, timeout="5"):
            return phtrack("setpoint", "--zenoh-config", cfg[who], "--vehicle", v, "--timeout", timeout, *verb)

        # bob (every vehicle) arms each and sends it on its way: 20 m, each its own direction
        goals = {a: ("20", "0", "0"), b: ("0", "20", "90"), c: ("-20", "0", "180")}
        for v in names:
            r = setpoint("op-bob", v, "arm")
            assert r.returncode == 0, (v, r.stdout + r.stderr)
            r = setpoint("op-bob", v, "goto", *goals[v], "--speed", str(SPEED))
            assert r.returncode == 0, (v, r.stdout + r.stderr)
        t_go = time.monotonic()
        # the shore's view of all three at once: `phtrack fleet --watch`, two lists
        r = phtrack("fleet", "--zenoh-config", cfg["obs-log"], "--json", "--timeout", "3", "--listen-s", "2",
                    "--watch", "--count", "2", "--interval", "0.5")
        assert r.returncode == 0, r.stderr
        frames = [json.loads(line) for line in r.stdout.splitlines()]
        assert len(frames) == 2 and frames[1]["t"] > frames[0]["t"], r.stdout
        for frame in frames:
            rows = {row["vehicle"]: row for row in frame["vehicles"]}
            assert set(rows) == set(names) and {row["mode"] for row in rows.values()} == {"ACTIVE"}, rows
            assert all(row["error_m"] is not None and row["error_m"] < 0.2 for row in rows.values()), rows

        # alice (the first vehicle only): her arm of the second gets no answer, her goal for it changes nothing
        r = setpoint("op-alice", b, "arm", timeout="2")
        assert r.returncode == 3 and "did not answer" in r.stderr, r.stdout + r.stderr
        r = setpoint("op-alice", b, "goto", "1", "1", "0", timeout="2")
        t_alice = time.monotonic()
        # the command latency shore -> vehicle through two routers: params queries of the first vehicle
        alice_s = zenoh.open(zenoh.Config.from_file(cfg["op-alice"]))
        try:
            rtt = params_round_trips_ms(alice_s, a, "netns")
        finally:
            alice_s.close()
        wait_for(lambda: any(t > t_alice + 0.3 for t, _ in status[b]), 5, "a status of the second vehicle after alice")
        assert tuple(status[b][-1][1]["goal"][:2]) == (0.0, 20.0), status[b][-1][1]["goal"]

        # under way for a while, then the first vehicle's shore link cut for CUT_S
        time.sleep(max(0.0, t_go + 5.0 + CUT_S - time.monotonic()))  # the "before" window: CUT_S after speeding up
        t_cut_w, t_cut = time.time(), time.monotonic()
        hosts.cut(0)
        gone = wait_for(lambda: next((t for t, v, up in list(alive) if v == a and not up and t > t_cut), None),
                        CUT_S, "the shore to see the first vehicle leave")
        time.sleep(max(0.0, t_cut + CUT_S - time.monotonic()))
        t_back_w, t_back = time.time(), time.monotonic()
        hosts.restore(0)
        back = wait_for(lambda: next((t for t, v, up in list(alive) if v == a and up and t > t_back), None),
                        20, "the shore to see the first vehicle back")
        wait_for(lambda: any(t > back for t, _ in status[a]), 10, "the first vehicle's status on shore again")
        # positive control: alice commands the first vehicle (a goal on its way)
        r = setpoint("op-alice", a, "goto", "18", "0", "0", "--speed", str(SPEED))
        assert r.returncode == 0, r.stdout + r.stderr
        wait_for(lambda: status[a][-1][1]["goal"][0] == 18.0, 5, "alice's goal taken by the first vehicle")
        t_end = time.monotonic()
    finally:
        if obs is not None:
            obs.close()
        for p in reversed(procs):
            p.stop()
        hosts.close()

    # the others, through the cut: their status kept reaching shore (no gap longer than 1 s) and they stayed ACTIVE
    for v in (b, c):
        ts = [t for t, _ in status[v] if t_cut <= t <= t_back]
        assert len(ts) >= 0.8 * CUT_S * 5, (v, len(ts))
        gaps = [y - x for x, y in zip([t_cut, *ts], [*ts, t_back])]
        assert max(gaps) < 1.0, (v, max(gaps))
        assert {s["mode"] for t, s in status[v] if t_go < t < t_end} == {"ACTIVE"}, v
    # all three tracked their goals: under way along them, close to their references
    for v in names:
        last = status[v][-1][1]
        goal = [float(x) for x in goals[v][:2]]
        along = (last["eta"][0] * goal[0] + last["eta"][1] * goal[1]) / 20.0
        errors = [math.hypot(*s["error"][:2]) for t, s in status[v] if t_go + 5.0 < t < t_end and s["error"]]
        assert along > 0.25 * SPEED * (t_end - t_go) and _p95(errors) < 0.1, (v, last["eta"], _p95(errors))
    # the first vehicle, from its own log on its host: tracking through the cut as before it, and the shore seen gone
    meta, msgs = read_recording(local_rec, lambda topic: topic in (f"phtrack/{a}/status", "status"))
    onboard = [m for _, _, m in msgs]
    before = [math.hypot(*m["error"][:2]) for m in onboard if m["error"] and t_cut_w - CUT_S <= m["t"] < t_cut_w]
    during = [math.hypot(*m["error"][:2]) for m in onboard if m["error"] and t_cut_w <= m["t"] < t_back_w]
    assert len(before) >= 0.8 * CUT_S * 5 and len(during) >= 0.8 * CUT_S * 5, (len(before), len(during))
    modes = {m["mode"] for m in onboard if t_cut_w - CUT_S <= m["t"] < t_back_w}
    assert modes == {"ACTIVE"}, modes
    p95_before, p95_during = _p95(before), _p95(during)
    assert p95_during <= 1.5 * p95_before + 0.005, (p95_before, p95_during)
    # its daemon saw the shore's presence go ([operator]) and, after timeout_s, applied on_loss (continue)
    op = [(m["t"] - t_cut_w, m["operator"]) for m in onboard if t_cut_w <= m["t"] < t_back_w and m["operator"]]
    t_shore_gone = next((dt for dt, o in op if not o["shore"]), None)
    t_lost = next((dt for dt, o in op if o["lost"]), None)
    assert t_shore_gone is not None and t_lost is not None and t_lost >= t_shore_gone + OPERATOR_TIMEOUT_S - 0.3, op
    # the shore's recorders hold every vehicle's status, the first one's with the cut's gap
    for v in names:
        _, rec = read_recording(recs[v], lambda topic, v=v: topic in (f"phtrack/{v}/status", "status"))
        assert len(rec) >= 5 * (t_end - t_go) * 0.5, (v, len(rec))
    print(f"\nfleet in netns: 3 vehicles + shore up in {up_s:.1f} s; shore -> vehicle params round trip via 2 routers "
          f"(TLS, ACL) p50 {statistics.median(rtt):.2f} ms, max {max(rtt):.2f} ms; the cut vehicle's tracking error p95 "
          f"{p95_before * 1e3:.1f} mm before, {p95_during * 1e3:.1f} mm during the {CUT_S:.0f} s cut (max "
          f"{max(before) * 1e3:.1f} / {max(during) * 1e3:.1f} mm); shore saw it leave {gone - t_cut:.2f} s after the cut "
          f"and return {back - t_back:.2f} s after the restore; the vehicle saw its shore gone after {t_shore_gone:.2f} s "
          f"and applied on_loss after {t_lost:.2f} s")
