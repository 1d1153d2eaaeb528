"""Faults and refusals on the real processes (daemon, plant, CLI over loopback Zenoh), each
with the time to the safe state bounded and the recovery shown.

(The network cut is in test_netcut.py; plant killed/restarted and daemon killed/paused in
test_sitl.py.)

Bounds asserted and why:
- plant paused: FAILSAFE within nav_timeout (0.1 s) + 0.3 s (status period, scheduling);
  HOLD again after SIGCONT within recovery_s (0.5 s) + 1 s.
- nav below the certified minimum rate (352 Hz for these gains) while still fresh: FAILSAFE
  within nav_rate_window_s (0.2 s) + 0.3 s; HOLD again within window + recovery_s + 1 s.
- wall-clock steps of +-1 h: no FAILSAFE at all. Everything that times anything uses the
  monotonic clock; the wall-clock stamps are only compared with each other, so a step loses
  the samples in flight at that instant (counted as stale/future) and nothing else.
"""

from __future__ import annotations

import math
import signal
import time

import pytest

from clients.launch import wait_for
from conftest import skip_unless_ci
from sitl import NAV_TIMEOUT, TUNED_GAINS, Bus, Daemon, ScriptedPlant, System, daemon_config, free_port


@pytest.fixture
def system(tmp_path, request):
    s = System(tmp_path, f"f{abs(hash(request.node.name)) % 10**7}")
    yield s
    s.close()


def test_setpoint_outside_the_envelope_is_refused_and_changes_nothing(system):
    assert system.cli("arm").returncode == 0
    r = system.cli("goto", "1", "0.5", "10")
    assert r.returncode == 0, r.stdout + r.stderr
    before = system.obs.status[-1][1]
    r = system.cli("goto", "150", "0", "0")  # the shipped envelope: 100 m around (0, 0)
    assert r.returncode == 1
    assert "REFUSED: outside the envelope: (150, 0) is 150.0 m from home (0, 0), limit 100 m" in r.stdout, r.stdout
    r = system.cli("goto", "1", "1", "0", "--speed", "3.0")
    assert r.returncode == 1 and "speed 3 m/s above 1 m/s" in r.stdout, r.stdout
    t = time.monotonic()
    s = wait_for(lambda: next((s for tt, s in system.obs.status if tt > t), None), 2.0, "a status after the refusals")
    assert s["rejected"]["setpoint"] == {"envelope": 2}
    assert s["mode"] == "ACTIVE" and s["goal"] == before["goal"] and s["setpoint_id"] == before["setpoint_id"]
    # the same CLI, a goal inside: taken
    r = system.cli("goto", "-2", "1", "0", "--wait", "--tolerance", "0.05")
    assert r.returncode == 0 and "arrived" in r.stdout, r.stdout + r.stderr


def test_plant_paused_fails_safe_and_recovers(system):
    assert system.cli("arm").returncode == 0
    assert system.cli("goto", "1", "0", "0", "--wait").returncode == 0
    t_stop = time.monotonic()
    system.plant.proc.send_signal(signal.SIGSTOP)
    try:
        t_fs, s = system.obs.mode_after("FAILSAFE", t_stop, 5.0)
        assert s["reason"] == "navigation stale" and t_fs - t_stop < NAV_TIMEOUT + 0.3
        assert max(abs(x) for x in s["tau"]) == 0.0
    finally:
        system.plant.proc.send_signal(signal.SIGCONT)
    t_cont = time.monotonic()
    t_hold, s = system.obs.mode_after("HOLD", t_cont, 5.0)
    assert s["reason"].startswith("navigation fresh again") and t_hold - t_cont < 0.5 + 1.0
    print(f"plant paused: FAILSAFE after {t_fs - t_stop:.3f} s; HOLD {t_hold - t_cont:.3f} s after SIGCONT")


def test_nav_below_the_certified_rate_fails_safe_and_recovers(tmp_path):
    ctl, peer = free_port(), free_port()
    cfg = daemon_config(tmp_path, "navslow", ctl, peer, **{"watchdog.nav_timeout_s": str(NAV_TIMEOUT)})
    b = Bus("navslow", ctl, peer)
    plant = ScriptedPlant(b)
    d = Daemon(cfg)
    try:
        wait_for(lambda: (s := b.last_status()) and (s.get("nav_rate_hz") or 0) > 700, 30, "the daemon to count nav")
        assert b.last_status()["nav_rate_min_hz"] == 352
        assert b.control("arm")["ok"]
        b.wait_mode("HOLD")
        n = len(b.status)
        t_slow = time.monotonic()
        plant.nav_period = 1 / 200  # fresh by the timeout (5 ms << 100 ms), too slow for the certificate
        s = b.wait_mode("FAILSAFE", 5.0, since=n)
        t_fs = time.monotonic()
        assert s["reason"] == "navigation rate below the certified minimum" and t_fs - t_slow < 0.2 + 0.3
        assert s["nav_last_ms"] < NAV_TIMEOUT * 1e3  # nav is still arriving
        r = b.control("arm")
        assert not r["ok"] and "refused: in FAILSAFE (navigation rate below the certified minimum)" in r["reason"]
        n = len(b.status)
        t_fast = time.monotonic()
        plant.nav_period = 1 / 1000
        s = b.wait_mode("HOLD", 5.0, since=n)
        t_hold = time.monotonic()
        assert s["reason"].startswith("navigation fresh again") and 0.5 <= t_hold - t_fast < 0.2 + 0.5 + 1.0
        assert d.proc.poll() is None
        print(f"nav 1000 -> 200 Hz: FAILSAFE after {t_fs - t_slow:.3f} s; back to 1000 Hz: HOLD after {t_hold - t_fast:.3f} s")
    finally:
        plant.stop()
        d.stop()
        b.close()


def _step_wall_clock(seconds: float) -> None:
    time.clock_settime(time.CLOCK_REALTIME, time.time() + seconds)


def test_wall_clock_steps_do_not_disturb_the_loop(tmp_path):
    try:
        _step_wall_clock(0.0)
    except PermissionError:
        skip_unless_ci("setting CLOCK_REALTIME needs CAP_SYS_TIME")
    # the tuned gains (as test_fuzz_live): with the Appendix gains a few-ms stall of a busy host saturates and
    # takes the vehicle several cm off (CI: 6.5 cm), which a clock step would not be told from
    system = System(tmp_path, f"wc{int(time.monotonic() * 1000) % 10**6}", daemon_overrides=TUNED_GAINS)
    stepped = 0.0
    try:
        assert system.cli("arm").returncode == 0
        assert system.cli("goto", "1", "0", "0", "--wait", "--tolerance", "0.05").returncode == 0
        t0 = time.monotonic()
        try:
            for step in (3600.0, -3600.0):
                _step_wall_clock(step)
                stepped += step
                t_step = time.monotonic()
                # status keeps coming (its stamps are on the new wall clock) and the vehicle is held
                wait_for(lambda: sum(1 for t, _ in system.obs.status if t > t_step) >= 5, 5.0, "status after the clock step")
                # a setpoint after the step is taken: the CLI, the bus stamps and the gate all agree
                r = system.cli("goto", "1", "0.5" if step > 0 else "0", "0", "--wait", "--tolerance", "0.05")
                assert r.returncode == 0 and "arrived" in r.stdout, r.stdout + r.stderr
        finally:
            _step_wall_clock(-stepped)
        t_end = time.monotonic()
    finally:
        system.close()
    modes = sorted({(s["mode"], s["reason"]) for t, s in system.obs.status if t0 < t < t_end})
    assert modes and {m for m, _ in modes} <= {"ACTIVE", "HOLD"}, modes
    last = system.obs.status[-1][1]
    lost = sum(last["rejected"].get("nav", {}).values())
    assert lost < 50, last["rejected"]  # only what was in flight at each step
    err = max(math.hypot(*s["error"][:2]) for t, s in system.obs.status if t0 < t < t_end and s["error"])
    print(f"wall clock +-1 h: nav samples lost {lost}, modes {modes}, tracking error max {err * 1e3:.1f} mm")
    assert err < 0.05, err
