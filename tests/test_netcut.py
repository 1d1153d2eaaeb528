"""Fault injection: a real network cut between the daemon and the plant, then the link restored.

The daemon and the plant run in two Linux network namespaces, A and B, joined by one veth
pair (10.77.N.0/24) that carries all daemon <-> plant traffic. Each namespace has a second
veth pair to the root namespace (A: 10.78.N.0/24, B: 10.79.N.0/24) for the test's
observer and the CLI only. A and B have no routes beyond their own links and the root
namespace does not forward, so the only path between them is the A <-> B pair. The cut is
`ip link set down` of A's end of that pair: the route goes away, TCP segments go nowhere,
nothing is reset; the restore is `ip link set up`.

Bounds asserted and why:
- nav loss: FAILSAFE ("navigation stale") within nav_timeout (100 ms here) + 300 ms, as
  in test_sitl.py: the daemon's own watchdog sees the nav age, whatever TCP thinks.
- plant side: commands time out (`command_fresh` false) and the thrust falls below 1 %
  within command_timeout (100 ms) + 4.6 thruster time constants (20 ms) + one status
  period (200 ms) + 100 ms.
- during the cut nothing leaks through: the daemon stays in FAILSAFE and the plant's
  commands stay stale until the restore.
- recovery: HOLD ("navigation fresh again...") within 30 s of the restore. It is made of
  the time the transport takes to carry data again plus the daemon's recovery_s (0.5 s).
  A short cut (1 s, inside Zenoh's 10 s lease) keeps the TCP session: data flows at the
  next TCP retransmission (exponential back-off, so up to a few seconds). A long cut
  (12 s, beyond the lease) ends the Zenoh session on both sides; the link comes back
  because each node both listens and dials the other, and Zenoh retries its connect
  endpoints (every 1 s at first, backing off to 4 s). 30 s covers either with margin.
  `ss` in namespace A tells which happened: the same TCP connections after a short cut,
  new ones after a long cut. The daemon and the plant never exit.

Printed under `pytest -s` (README's fault table quotes them): the FAILSAFE and thrust-decay
times, the recovery times, how far the current pushed the vehicle while its thrust was zero,
and how many nav samples and commands queued by TCP were rejected as stale when they arrived.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from clients.launch import DAEMON_CONFIG, ROOT, SIM_CONFIG, Process, configure, wait_for
from conftest import skip_unless_ci
from sitl import NAV_RATE_WINDOW, Observer

NAV_TIMEOUT = 0.1
COMMAND_TIMEOUT = 0.1
RECOVERY_BOUND = 30.0
ZENOH_LEASE = 10.0  # Zenoh's default transport lease, s: the embedded peer config keeps it
PORT = 7447  # every node has its namespace's ports to itself


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


def _netns_permitted() -> str | None:
    """None if this process may create network namespaces, else why not."""
    if shutil.which("ip") is None:
        return "no `ip` (iproute2) here"
    probe = f"ptprobe{os.getpid() % 10**6}"
    r = ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"`ip netns add` not permitted (needs root / CAP_NET_ADMIN): {r.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


def _free_octet() -> int:
    """N such that 10.78.N.0/24 and 10.79.N.0/24 are not in use in the root namespace."""
    used = ip("-4", "-o", "addr").stdout + ip("-4", "route").stdout
    start = os.getpid() % 200
    for i in range(200):
        n = 20 + (start + i) % 200
        if f"10.78.{n}." not in used and f"10.79.{n}." not in used:
            return n
    raise RuntimeError("no free 10.78.N / 10.79.N subnet")


class Net:
    """Namespaces A (daemon) and B (plant), the A <-> B pair to cut, and a pair from each to root."""

    def __init__(self):
        tag = f"{os.getpid() % 10**5}{time.monotonic_ns() % 100:02d}"  # names <= 15 chars
        n = _free_octet()
        self.a, self.b = f"ptA{tag}", f"ptB{tag}"
        self.ab, self.ba = f"ptab{tag}", f"ptba{tag}"  # the daemon <-> plant link
        self.ra, self.ar = f"ptra{tag}", f"ptar{tag}"  # root <-> A
        self.rb, self.br = f"ptrb{tag}", f"ptbr{tag}"  # root <-> B
        self.daemon_ip, self.plant_ip = f"10.77.{n}.1", f"10.77.{n}.2"
        self.daemon_obs_ip, self.plant_obs_ip = f"10.78.{n}.2", f"10.79.{n}.2"
        self._made: list[tuple[str, ...]] = []
        try:
            for ns in (self.a, self.b):
                ip("netns", "add", ns)
                self._made.append(("netns", "del", ns))
                ip("-n", ns, "link", "set", "lo", "up")
            ip("link", "add", self.ab, "netns", self.a, "type", "veth", "peer", "name", self.ba, "netns", self.b)
            ip("link", "add", self.ra, "type", "veth", "peer", "name", self.ar, "netns", self.a)
            self._made.append(("link", "del", self.ra))
            ip("link", "add", self.rb, "type", "veth", "peer", "name", self.br, "netns", self.b)
            self._made.append(("link", "del", self.rb))
            for ns, dev, addr in ((self.a, self.ab, f"{self.daemon_ip}/24"), (self.b, self.ba, f"{self.plant_ip}/24"),
                                  (self.a, self.ar, f"{self.daemon_obs_ip}/24"), (self.b, self.br, f"{self.plant_obs_ip}/24"),
                                  (None, self.ra, f"10.78.{n}.1/24"), (None, self.rb, f"10.79.{n}.1/24")):
                pre = ("-n", ns) if ns else ()
                ip(*pre, "addr", "add", addr, "dev", dev)
                ip(*pre, "link", "set", dev, "up")
        except BaseException:
            self.close()
            raise

    def cut(self):
        ip("-n", self.a, "link", "set", self.ab, "down")

    def restore(self):
        ip("-n", self.a, "link", "set", self.ab, "up")

    def ab_connections(self) -> set[tuple[str, str]] | None:
        """The established TCP connections (local, peer) of namespace A over the A <-> B link (None: no `ss`)."""
        if shutil.which("ss") is None:
            return None
        out = subprocess.run(["ip", "netns", "exec", self.a, "ss", "-Htn", "state", "established"],
                             capture_output=True, text=True, check=True, timeout=10).stdout
        return {(f[-2], f[-1]) for f in (line.split() for line in out.splitlines())
                if len(f) >= 2 and f[-2].startswith(self.daemon_ip + ":") and f[-1].startswith(self.plant_ip + ":")}

    def close(self):
        for cmd in reversed(self._made):  # deleting a namespace deletes the veths in it
            ip(*cmd, check=False)
        self._made.clear()


def ns_process(ns: str, args: list[str]) -> Process:
    """A phtrack subcommand run inside a network namespace (`ip netns exec` execs it: the pid is python's)."""
    return Process(args, prefix=("ip", "netns", "exec", ns))


def node_config(base: Path, out_dir: Path, name: str, listen: tuple[str, ...], connect: tuple[str, ...],
                **overrides) -> Path:
    """A config from `base` (via clients.launch.configure) with its [zenoh] endpoints on the namespace IPs."""
    p = configure(base, out_dir, name, PORT, (PORT,), **overrides)
    text = p.read_text()
    for key, ips in (("listen", listen), ("connect", connect)):
        endpoints = ", ".join(f'"tcp/{a}:{PORT}"' for a in ips)
        text = re.sub(rf"^{key} = \[.*\]", f"{key} = [{endpoints}]", text, flags=re.M)
    p.write_text(text)
    return p


def thrust(s: dict) -> float:
    return max(abs(x) for x in s["tau"])


def nav_rates(obs) -> str:
    """The nav rate the daemon counted, as its statuses reported it (for a failure's message)."""
    hz = [s["nav_rate_hz"] for _, s in list(obs.status) if s.get("nav_rate_hz") is not None]
    return f" (nav rate at the daemon over {len(hz)} statuses: min {min(hz):.0f} Hz, last {hz[-1]:.0f} Hz)" if hz else ""


def rejected_nav(status: dict) -> dict[str, int]:
    """The daemon's count of rejected nav samples by reason."""
    return dict((status.get("rejected") or {}).get("nav", {}))


def delta(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    """The counts by reason added between two snapshots (reasons with none left out)."""
    return {k: n - before.get(k, 0) for k, n in sorted(after.items()) if n - before.get(k, 0)}


class System:
    def __init__(self, tmp_path: Path, name: str):
        self.name = name
        self.net = Net()
        self.daemon = self.plant = self.obs = None
        try:
            n = self.net
            # the nav rate counted over sitl.NAV_RATE_WINDOW (1 s), as in the other SITL tests: over the shipped 0.2 s,
            # CI saw this test's 1 kHz nav dip below the certified 352 Hz in the goto, before any cut (FAILSAFE, as it
            # should be). The cut itself is caught by the nav timeout.
            self.daemon_cfg = node_config(DAEMON_CONFIG, tmp_path, name, (n.daemon_ip, n.daemon_obs_ip), (n.plant_ip,), **{
                "reference_model.omega": "1.5", "watchdog.nav_timeout_s": str(NAV_TIMEOUT),
                "watchdog.nav_rate_window_s": str(NAV_RATE_WINDOW)})
            self.sim_cfg = node_config(SIM_CONFIG, tmp_path, name, (n.plant_ip, n.plant_obs_ip), (n.daemon_ip,), **{
                "disturbance.current_on_s": "0.0", "sim.command_timeout_s": str(COMMAND_TIMEOUT)})
            self.daemon = ns_process(n.a, ["controller", "--config", str(self.daemon_cfg)])
            self.plant = ns_process(n.b, ["sim", "--config", str(self.sim_cfg)])
            self.obs = Observer(name, (f"tcp/{n.daemon_obs_ip}:{PORT}", f"tcp/{n.plant_obs_ip}:{PORT}"))
            wait_for(lambda: self.obs.status and self.obs.status[-1][1].get("nav_last_ms") is not None, 30,
                     "the daemon to hear the plant")
        except BaseException:
            self.close()
            raise

    def cli(self, *args, timeout=60):
        return subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", args[0], "--vehicle", self.name,
                               "--connect", f"tcp/{self.net.daemon_obs_ip}:{PORT}", *args[1:]],
                              cwd=ROOT, capture_output=True, text=True, timeout=timeout)

    def close(self):
        try:
            for p in (self.plant, self.daemon):
                if p is not None:
                    p.stop()
            if self.obs is not None:
                self.obs.close()
        finally:
            self.net.close()


@pytest.fixture
def system(tmp_path, request):
    why = _netns_permitted()
    if why:
        skip_unless_ci(why)
    s = System(tmp_path, f"n{abs(hash(request.node.name)) % 10**7}")
    yield s
    s.close()


@pytest.mark.parametrize("cut_s", [1.0, ZENOH_LEASE + 2.0], ids=["inside-lease", "beyond-lease"])
def test_network_cut_fails_safe_then_recovers(system, cut_s):
    obs = system.obs
    r = system.cli("arm")
    assert r.returncode == 0, r.stdout + r.stderr
    r = system.cli("goto", "1", "0", "0", "--wait")
    assert r.returncode == 0 and "arrived" in r.stdout, r.stdout + r.stderr + nav_rates(obs)
    wait_for(lambda: obs.sim and thrust(obs.sim[-1][1]) > 5.0, 5.0, "thrust against the current")
    before = thrust(obs.sim[-1][1])
    conns_before = system.net.ab_connections()
    assert conns_before != set(), "no TCP connection between the daemon and the plant"
    nav_rejected_before, cmd_rejected_before = rejected_nav(obs.status[-1][1]), obs.sim[-1][1]["rejected"]
    x_before = obs.sim[-1][1]["x"]

    t_cut = time.monotonic()
    system.net.cut()
    try:
        t_fs, s = obs.mode_after("FAILSAFE", t_cut, 5.0)
        assert s["reason"] == "navigation stale"
        # the plant, its commands cut off, times them out and its thrust decays
        t_low, s_low = wait_for(lambda: next(((t, s) for t, s in list(obs.sim) if t > t_cut and thrust(s) < 0.01 * before),
                                             None), 5.0, "the plant's thrust to decay")
        assert not s_low["command_fresh"]
        print(f"\ncut ({cut_s:g} s): FAILSAFE after {t_fs - t_cut:.3f} s, plant thrust {before:.1f} N -> "
              f"< 1 % after {t_low - t_cut:.3f} s")
        assert t_fs - t_cut < NAV_TIMEOUT + 0.3
        assert t_low - t_cut < COMMAND_TIMEOUT + 4.6 * 0.02 + 0.2 + 0.1
        # hold the cut; both sides stay observable from the root namespace all along
        wait_for(lambda: time.monotonic() - t_cut >= cut_s, cut_s + 1, "the cut's end", interval=0.05)
        t_restore = time.monotonic()
    finally:
        system.net.restore()
    during = [s for t, s in list(obs.status) if t_fs <= t < t_restore]
    assert during and all(s["mode"] == "FAILSAFE" for s in during), {s["mode"] for s in during}
    plant_during = [s for t, s in list(obs.sim) if t_low <= t < t_restore]
    assert plant_during and not any(s["command_fresh"] for s in plant_during)
    assert any(t > t_restore - 0.5 for t, _ in list(obs.status)), "the daemon's status stopped during the cut"
    assert any(t > t_restore - 0.5 for t, _ in list(obs.sim)), "the plant's status stopped during the cut"

    # the link comes back: nav reaches the daemon, which leaves FAILSAFE for HOLD
    t_hold, s = obs.mode_after("HOLD", t_restore, RECOVERY_BOUND)
    assert s["reason"].startswith("navigation fresh again"), s["reason"]
    # and its commands reach the plant again
    t_cmd, _ = wait_for(lambda: next(((t, s) for t, s in list(obs.sim) if t > t_restore and s["command_fresh"]), None),
                        RECOVERY_BOUND, "the plant to hear commands again")
    conns_after = system.net.ab_connections()
    print(f"restored: HOLD after {t_hold - t_restore:.3f} s, plant commands fresh after {t_cmd - t_restore:.3f} s; "
          f"TCP (daemon side, peer) {conns_before} -> {conns_after}")
    # README's figures: the drift while thrust was zero, and what TCP delivered late, as counted by the receivers
    # in statuses published once fresh samples got through (HOLD, fresh commands): TCP delivers in order
    x_restore = [s for t, s in list(obs.sim) if t < t_restore][-1]["x"]
    t_fresh = max(t_hold, t_cmd) + 0.05
    daemon_after = wait_for(lambda: next((s for t, s in list(obs.status) if t > t_fresh), None), 5, "a later status")
    plant_after = wait_for(lambda: next((s for t, s in list(obs.sim) if t > t_fresh), None), 5, "a later plant status")
    nav_late, cmd_late = delta(nav_rejected_before, rejected_nav(daemon_after)), delta(cmd_rejected_before, plant_after["rejected"])
    print(f"during the cut ({t_restore - t_cut:.1f} s) the vehicle drifted {math.dist(x_before[:2], x_restore[:2]):.2f} m "
          f"with zero thrust; after it {nav_late.get('stale', 0)} nav and {cmd_late.get('stale', 0)} commands were "
          f"rejected as stale on arrival (every reason: nav at the daemon {nav_late}, commands at the plant {cmd_late})")
    if conns_before is None:
        pass
    elif cut_s < ZENOH_LEASE:  # inside Zenoh's lease the same TCP connection carries on
        assert conns_after == conns_before
    else:  # beyond it both sides ended the session, and a new connection was dialled
        assert conns_after and not conns_after & conns_before
    assert system.daemon.proc.poll() is None, system.daemon.output()
    assert system.plant.proc.poll() is None, system.plant.output()
