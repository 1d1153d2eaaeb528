"""The controller daemon as a real process on a real Zenoh bus (loopback, no router).

The test process plays the other nodes: a scripted plant that follows the commanded
wrench and publishes nav at 1 kHz, a guidance client, and a systemd notify socket.
"""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import time

import msgpack
import pytest

from bench import host
from service import bus

from conftest import ROOT
from sitl import NAV_RATE_WINDOW, Bus, Daemon, ScriptedPlant, daemon_config, free_port, rate_bounds, wait_for


def converge(b, plant, x=None, y=None, psi=None, tol=0.01, timeout=30.0):
    """Wait until the plant is within tol of the given coordinates; say where it is if not."""
    want = [(i, v) for i, v in enumerate((x, y, psi)) if v is not None]
    try:
        wait_for(lambda: all(abs(plant.x[i] - v) < tol for i, v in want), timeout, "convergence")
    except AssertionError as e:
        s = b.last_status() or {}
        raise AssertionError(f"{e}: plant at {plant.x}, status {dict((k, s.get(k)) for k in ('mode', 'reason', 'error', 'tau', 'fraction', 'rejected', 'nav_last_ms', 'setpoint_age_ms', 'source'))}") from None


NAV_TIMEOUT = 0.1


@pytest.fixture
def ports():
    return free_port(), free_port()


@pytest.fixture
def system(tmp_path, ports, request):
    """A running daemon, the test's bus session and a scripted plant; torn down after."""
    name = f"t{abs(hash(request.node.name)) % 10**8}"
    ctl, peer = ports
    # A quicker reference model than the shipped one, so convergence takes seconds, not
    # tens; a nav timeout of 100 ms rather than 20 ms, because the scripted plant in this
    # (busy) test process may stall for tens of ms, and the daemon would rightly fail safe
    # and forget its goal; and nav counted over 1 s, as the SITL tests do (sitl.NAV_RATE_WINDOW).
    overrides = {"reference_model.omega": "1.5", "watchdog.nav_timeout_s": str(NAV_TIMEOUT),
                 "watchdog.nav_rate_window_s": str(NAV_RATE_WINDOW), **getattr(request, "param", {})}
    d = Daemon(daemon_config(tmp_path, name, ctl, peer, **overrides))
    b = Bus(name, ctl, peer, extra=("thrusters", "rc"))
    plant = None
    try:
        wait_for(lambda: b.status or d.proc.poll() is not None, 20, "the daemon's first status")
        assert d.proc.poll() is None, d.output()
        plant = ScriptedPlant(b)
        wait_for(lambda: (b.last_status() or {}).get("nav_last_ms") is not None, 5, "nav at the daemon")
        yield d, b, plant
    finally:
        if plant:
            plant.stop()
        d.stop()
        b.close()


def test_tracks_a_goal_at_its_mean_tick_and_command_rate(system):
    d, b, plant = system
    assert b.control("arm")["ok"]
    b.goal((1.0, -0.5, 0.3))
    # converges: position error below 1 cm and heading error below 0.01 rad
    converge(b, plant, 1.0, -0.5, 0.3)
    # ticks at its rate: 1 kHz within 5 % over a 2 s window, by the daemon's own counter; and the commands arrive at
    # that rate too over the same 2 s here (within 10 %, transport included)
    # (both less what the host stole from its vCPUs meanwhile: sitl.rate_bounds)
    s0, n0, t0, cpu0 = b.last_status(), len(b.wrench), time.monotonic(), host.snapshot()
    time.sleep(2.0)
    s1, n1, t1, stolen = b.last_status(), len(b.wrench), time.monotonic(), host.max_steal(cpu0, host.snapshot())
    rate = (s1["ticks"] - s0["ticks"]) / (s1["uptime_s"] - s0["uptime_s"])
    low_hz, _ = rate_bounds(1000.0, stolen, rate_tol=0.05)
    assert low_hz < rate < 1050.0, (rate, stolen)
    low_cmd, _ = rate_bounds(1000.0, stolen, rate_tol=0.10)
    assert low_cmd <= (n1 - n0) / (t1 - t0) <= 1100, ((n1 - n0) / (t1 - t0), stolen)
    assert all(math.isfinite(x) for w in b.wrench[-500:] for x in w.tau)
    assert all(-1.0 <= u <= 1.0 for t in b.thrusters[-500:] for u in t.u)


def test_nav_loss_failsafe_within_bound_then_recovery(system):
    d, b, plant = system
    assert b.control("arm")["ok"]
    b.goal((0.5, 0.0, 0.0))
    converge(b, plant, x=0.5)
    plant.publishing.clear()
    t_stop = time.monotonic()
    start = len(b.wrench)  # only commands from now: an earlier FAILSAFE (a loaded machine's nav stall) is not this one
    first = wait_for(lambda: next((i for i in range(max(start, 1), len(b.wrench)) if b.wrench[i].mode == "FAILSAFE"
                                   and b.wrench[i - 1].mode != "FAILSAFE" and b.wrench_rx[i] >= t_stop), None),
                     2.0, "a FAILSAFE command")
    latency = b.wrench_rx[first] - t_stop
    # nav timeout + one tick + transport: the safe output is on the bus within 15 ms of the timeout
    assert NAV_TIMEOUT - 0.002 <= latency < NAV_TIMEOUT + 0.015, latency
    assert b.wrench[first].tau == [0.0, 0.0, 0.0] or tuple(b.wrench[first].tau) == (0.0, 0.0, 0.0)
    s = b.wait_mode("FAILSAFE", since=0)
    assert s["reason"] == "navigation stale"
    time.sleep(0.2)
    assert all(tuple(w.tau) == (0.0, 0.0, 0.0) for w in b.wrench[first:])
    # nav back: FAILSAFE is kept for recovery_s (0.5 s), then HOLD
    n = len(b.status)
    t_back = time.time()
    plant.publishing.set()
    s = b.wait_mode("HOLD", timeout=5.0, since=n)
    assert s["reason"].startswith("navigation fresh again")
    # timed by the daemon's own transition (status time - since_s), not by when this test noticed it:
    # recovery_s (0.5 s) of fresh nav, plus the first sample's transport and one status period's rounding
    t_hold = s["t"] - s["since_s"]
    assert 0.5 <= t_hold - t_back < 0.5 + 0.1, t_hold - t_back


def test_bad_input_is_rejected_and_counted(system):
    d, b, plant = system
    assert b.control("arm")["ok"]
    b.goal((0.3, 0.0, 0.0))
    key = b.keys.nav
    good = {"v": 1, "src": "fuzz", "seq": 10, "t": time.time(), "eta": [0.0, 0.0, 0.0], "nu": [0.0, 0.0, 0.0]}
    bad = [
        b"\xc1garbage",  # not msgpack
        msgpack.packb([1, 2, 3]),  # not a map
        msgpack.packb({**good, "eta": [float("nan"), 0.0, 0.0]}),  # NaN
        msgpack.packb({**good, "nu": [float("inf"), 0.0, 0.0]}),  # Inf
        msgpack.packb({**good, "v": 2}),  # wrong schema version
        msgpack.packb({**good, "extra": 1}),  # unexpected field
        msgpack.packb({k: v for k, v in good.items() if k != "nu"}),  # missing field
        msgpack.packb({**good, "eta": [0.0, 0.0]}),  # wrong shape
        msgpack.packb({**good, "pad": "x" * 5000}),  # oversized
        msgpack.packb({**good, "t": time.time() - 60.0}),  # stale
    ]
    for p in bad:
        b.put_raw(key, p)
    # out of order: the plant's own stream, replayed with an old sequence number
    b.put_raw(key, bus.encode_nav(bus.Envelope(b.src, 1, time.time()), (9.0, 9.0, 0.0), (0.0, 0.0, 0.0)))
    sp = {"v": 1, "src": "fuzz", "seq": 10, "t": time.time()}
    b.put_raw(b.keys.setpoint, msgpack.packb({**sp, "kind": "goal", "eta": [1e12, 0, 0]}))  # beyond any local frame
    b.put_raw(b.keys.setpoint, msgpack.packb({**sp, "kind": "teleport", "eta": [0, 0, 0]}))

    def counted():
        r = (b.last_status() or {}).get("rejected", {})
        return sum(r.get("nav", {}).values()) >= 11 and sum(r.get("setpoint", {}).values()) >= 2 and r
    rejected = wait_for(counted, 5.0, "the rejects to be counted")
    nav = rejected["nav"]
    assert nav["malformed"] >= 2 and nav["nonfinite"] >= 2 and nav["version"] >= 1 and nav["fields"] >= 2
    assert nav["type"] >= 1 and nav["oversize"] >= 1 and nav["stale"] >= 1 and nav["out_of_order"] >= 1
    assert rejected["setpoint"]["range"] >= 2
    assert d.proc.poll() is None
    s = b.last_status()
    assert s["mode"] == "ACTIVE"  # nothing changed: still tracking the real goal
    assert all(math.isfinite(x) for w in b.wrench[-200:] for x in w.tau)
    converge(b, plant, x=0.3)  # tracking unaffected


def test_live_gain_change_and_refusal(system):
    d, b, plant = system
    before = b.params()
    assert before["ok"] and before["gains"]["K2"] == [700.0, 700.0, 400.0]
    r = b.params({"K2": [600.0, 600.0, 350.0]})
    assert r["ok"], r
    assert b.params()["gains"]["K2"] == [600.0, 600.0, 350.0]
    bad = b.params({"K2": [600.0, -1.0, 350.0]})
    assert not bad["ok"] and "K2" in bad["reason"] and "(0, inf)" in bad["reason"]
    unstable = b.params({"K2": [3000.0, 3000.0, 3000.0]})  # needs ~1.5 kHz: refused at 1 kHz
    assert not unstable["ok"] and "unstable at 1000 Hz" in unstable["reason"] and "at least" in unstable["reason"]
    unknown = b.params({"K9": [1, 2, 3]})
    assert not unknown["ok"] and "unknown gain" in unknown["reason"]
    assert b.params()["gains"]["K2"] == [600.0, 600.0, 350.0]  # refusals changed nothing


def test_control_refusals(system):
    d, b, plant = system
    r = b.control("hold")
    assert not r["ok"] and "not armed" in r["reason"]
    r = b.query(b.keys.control, msgpack.packb({"v": 1, "src": "x", "seq": 1, "t": time.time(), "cmd": "selfdestruct"}))
    assert not r["ok"] and "rejected" in r["reason"]
    assert b.control("arm")["ok"] and b.control("hold")["ok"]
    n = len(b.status)
    assert b.control("disarm")["ok"]
    s = b.wait_mode("STANDBY", since=n)
    assert s["reason"] == "disarmed"


def test_sigterm_zero_command_then_exit(system):
    d, b, plant = system
    assert b.control("arm")["ok"]
    b.goal((0.5, 0.0, 0.0))
    wait_for(lambda: any(abs(x) > 1.0 for x in b.wrench[-1].tau), 10, "a nonzero command")
    n = len(b.wrench)
    t0 = time.monotonic()
    d.proc.send_signal(signal.SIGTERM)
    assert d.proc.wait(2.0) == 0
    took = time.monotonic() - t0
    assert took < 1.0
    print(f"\nSIGTERM -> exit 0 after {1e3 * took:.0f} ms")  # README's figure (pytest -s)
    wait_for(lambda: any(w.mode == "STOPPING" for w in b.wrench[n:]), 1.0, "STOPPING commands")
    last = b.wrench[-1]
    assert last.mode == "STOPPING" and tuple(last.tau) == (0.0, 0.0, 0.0)
    assert all(u == 0.0 for u in b.thrusters[-1].u)
    assert any(s["mode"] == "STOPPING" for s in b.status)


def test_unstable_rate_is_refused_at_startup(tmp_path, ports):
    cfg = daemon_config(tmp_path, "slow", *ports, **{"controller.rate_hz": "200.0", "controller.nav_rate_hz": "200.0"})
    r = subprocess.run([sys.executable, "-m", "clients.cli", "controller", "--config", str(cfg)], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "unstable at 200 Hz" in r.stderr and "at least 352 Hz" in r.stderr


def test_slow_nav_rate_is_refused_at_startup(tmp_path, ports):
    cfg = daemon_config(tmp_path, "slownav", *ports, **{"controller.nav_rate_hz": "100.0"})
    r = subprocess.run([sys.executable, "-m", "clients.cli", "controller", "--config", str(cfg)], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "unstable at 100 Hz" in r.stderr


def test_bad_config_value_names_file_key_and_range(tmp_path, ports):
    cfg = daemon_config(tmp_path, "bad", *ports, **{"watchdog.nav_timeout_s": "-1.0"})
    r = subprocess.run([sys.executable, "-m", "clients.cli", "controller", "--config", str(cfg)], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert str(cfg) in r.stderr and "[watchdog] nav_timeout_s" in r.stderr and "(0, 10]" in r.stderr


@pytest.mark.parametrize("system", [{"controller.output": '"rc"'}], indirect=True)
def test_rc_output(system):
    d, b, plant = system
    wait_for(lambda: b.rc, 5, "rc commands")
    assert tuple(b.rc[-1].pwm) == (1500,) * 8  # STANDBY: neutral
    assert b.control("arm")["ok"]
    b.goal((2.0, 0.0, 0.5))
    wait_for(lambda: b.rc[-1].pwm[4] != 1500, 5, "a forward channel command")
    for m in b.rc[-300:]:
        assert all(1100 <= p <= 1900 for p in m.pwm)
        assert [m.pwm[i] for i in (0, 1, 2, 6, 7)] == [1500] * 5  # only yaw (4), forward (5), lateral (6) move


def test_systemd_notify_protocol(tmp_path, ports):
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.settimeout(0.2)
    cfg = daemon_config(tmp_path, "sd", *ports)
    d = Daemon(cfg, env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "200000"})
    got: list[tuple[float, str]] = []

    def read_until(pred, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                got.append((time.monotonic(), sock.recv(4096).decode()))
            except socket.timeout:
                pass
            if pred():
                return True
        return False

    try:
        assert read_until(lambda: any("READY=1" in m for _, m in got), 20), d.output()
        ready = next(i for i, (_, m) in enumerate(got) if "READY=1" in m)
        assert "STATUS=ticking at 1000 Hz" in got[ready][1]
        # WATCHDOG=1 from the loop at half of WatchdogSec (0.2 s): five or more in 1.5 s
        t0 = time.monotonic()
        read_until(lambda: time.monotonic() - t0 > 1.5, 2.0)
        pings = [t for t, m in got[ready:] if m == "WATCHDOG=1"]
        assert len(pings) >= 5
        assert any(m.startswith("STATUS=STANDBY") for _, m in got)
        d.proc.send_signal(signal.SIGTERM)
        assert read_until(lambda: any("STOPPING=1" in m for _, m in got), 2.0)
        assert d.proc.wait(2.0) == 0
    finally:
        d.stop()
        sock.close()
