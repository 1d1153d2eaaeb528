"""Software in the loop in four DOF: the real daemon (controller.paper_4dof.toml), the real
4-DOF plant (sim.paper_4dof.toml: 20 N buoyant, a slight downwelling) and the real CLI over
loopback Zenoh.

Bounds asserted and why:
- the dive: from just below the surface (0.5 m; the plant has no surface, so a buoyant vehicle
  left at 0 m would fly) to 3 m while the path moves 3 m north and 2 m east and turns 45 deg; once the vehicle is within
  2 cm of the last waypoint the depth error stays under 2 cm (issue 11), and the integral
  action carries the buoyancy and the downwelling: the error falls under 2 mm (a standing
  offset without it would be 15 N / K2 = 21 mm).
- faults: heave follows the fault table in README: nav lost -> FAILSAFE with zero thrust
  (heave included) and the buoyant vehicle rises; the daemon killed -> the plant's command
  timeout zeroes thrust and the vehicle rises.
"""

from __future__ import annotations

import json
import math
import re
import signal
import statistics
import time

import pytest

from clients.launch import wait_for
from service import bus
from sitl import NAV_TIMEOUT, System


@pytest.fixture
def system4(tmp_path, request):
    s = System(tmp_path, f"d{abs(hash(request.node.name)) % 10**7}", {"sim.start": "[0.0, 0.0, 0.5, 0.0]"},
               four_dof=True, daemon_overrides={"reference_model.heave_v_max": "0.5", "reference_model.v_max": "0.5"},
               truth_every=20)
    yield s
    s.close()


def _depth_rise(system, t0: float, metres: float, timeout: float) -> float:
    """Seconds after t0 until the true depth is `metres` shallower than it was at t0."""
    d0 = next(n.eta[2] for t, n in reversed(system.obs.truth) if t <= t0)
    t_up, _ = wait_for(lambda: next(((t, n) for t, n in list(system.obs.truth) if t > t0 and n.eta[2] < d0 - metres), None),
                       timeout, f"the vehicle to rise {metres} m")
    return t_up - t0


def test_dive_to_3_m_while_tracking_a_path_and_hold_depth(system4, tmp_path):
    csv = tmp_path / "dive.csv"
    csv.write_text("t,north,east,depth,yaw_deg\n0,0,0,3,0\n4,2,0,3,0\n8,3,2,3,45\n")
    assert system4.cli("arm").returncode == 0
    t_path = time.monotonic()
    r = system4.cli("path", str(csv))
    assert r.returncode == 0 and "3 waypoints" in r.stdout, r.stdout + r.stderr
    # the reference arrives at 3 m after ~6 s at 0.5 m/s; wait for the vehicle at the last waypoint
    wait_for(lambda: (s := system4.obs.status[-1][1])["eta"] and math.dist(s["eta"][:3], (3.0, 2.0, 3.0)) < 0.02,
             90, "the vehicle at (3, 2, 3)")
    t_there = time.monotonic()
    wait_for(lambda: time.monotonic() - t_there > 5.0 and system4.obs.status[-1][0] > t_there + 5.0, 10, "5 s of hold")
    hold = [s for t, s in system4.obs.status if t >= t_there]
    assert len(hold) >= 20 and all(s["mode"] == "ACTIVE" for s in hold)
    depth_err = [s["eta"][2] - 3.0 for s in hold]
    assert max(abs(e) for e in depth_err) < 0.02
    # no steady-state error: without the integral action 15 N against K2 = 700 N/m would stand 21 mm off
    t_ss, _ = wait_for(lambda: (ts := system4.obs.status[-1]) and abs(ts[1]["eta"][2] - 3.0) < 0.002 and ts, 30,
                       "the depth error under 2 mm")
    # buoyancy (20 N up) and the downwelling (5 N down): the heave force holds 15 N down, from z3. The median over the
    # hold: one status sample's tau can be one of the brief spikes below (31.8 N once)
    s = hold[-1]
    heave = statistics.median(h["tau"][2] for h in hold)
    assert s["dof"] == ["surge", "sway", "heave", "yaw"]
    assert heave == pytest.approx(15.0, abs=3.0) and abs(s["z3"][2]) > 0.0
    # the whole dive: never above the surface; rarely saturated (the paper's stiff gains have a 1.8 ms delay
    # margin at 1 kHz, so a Python plant's scheduling jitter on this box shows in tau_c as brief spikes)
    ticks = [s for _, s in system4.obs.status if s["mode"] == "ACTIVE"]
    saturated = [s["since_s"] for s in ticks if any(s["saturated"])]
    assert min(s["eta"][2] for s in ticks) > 0.0 and len(saturated) <= 0.1 * len(ticks), saturated
    watch = system4.cli("watch", "--count", "1", "--interval", "0.1")
    assert watch.returncode == 0 and "depth   3.00" in watch.stdout and re.search(r"D [+-]0\.00\d\d m", watch.stdout), watch.stdout
    print(f"dive: within 2 cm of (3, 2, 3) {t_there - t_path:.1f} s after the path; over the next 5 s depth error max "
          f"{max(abs(e) for e in depth_err) * 1e3:.1f} mm; under 2 mm {t_ss - t_path:.1f} s after the path; heave {heave:.1f} N; "
          f"saturated in {len(saturated)} of {len(ticks)} status samples")


def test_a_goal_at_the_surface_is_refused_whole(system4):
    assert system4.cli("arm").returncode == 0
    assert system4.cli("goto", "1", "0", "0", "--depth", "3").returncode == 0
    before = json.loads(system4.cli("status", "--json").stdout)
    r = system4.cli("goto", "0", "0", "0", "--depth", "0.2")
    assert r.returncode == 1 and "REFUSED: outside the envelope: depth 0.2 m shallower than the minimum 0.5 m" in r.stdout, r.stdout
    after = json.loads(system4.cli("status", "--json").stdout)
    assert after["goal"] == before["goal"] == [1.0, 0.0, 3.0, 0.0] and after["mode"] == "ACTIVE"
    assert after["rejected"]["setpoint"]["envelope"] >= 1
    # without --depth the goal keeps the depth it holds
    r = system4.cli("goto", "2", "0", "0")
    assert r.returncode == 0 and "depth 3 m" in r.stdout, r.stdout


def test_nav_of_the_wrong_dof_count_is_refused(system4):
    from clients.launch import free_port
    from service.config import ZenohConfig
    from service.transport import open_session

    sess = open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",), connect=(f"tcp/127.0.0.1:{system4.ctl}",),
                                    config_file=None))
    try:
        keys = bus.Keys(system4.name)
        for seq in range(1, 6):
            sess.put(keys.nav, bus.encode_nav(bus.Envelope("three-dof", seq, time.time()), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
            sess.put(keys.setpoint, bus.encode_goal(bus.Envelope("three-dof-sp", seq, time.time()), (1.0, 0.0, 0.0)))
        s = wait_for(lambda: (st := system4.obs.status[-1][1])["rejected"].get("nav", {}).get("dof", 0) >= 5 and st, 5,
                     "5 nav samples refused")
        assert s["rejected"]["setpoint"]["dof"] >= 1
        assert s["setpoint_refused"]["reason"] == "a goal of 3 DOF, the vehicle paper_rov_4dof has 4 (surge, sway, heave, yaw)"
        assert s["nav_last_ms"] < NAV_TIMEOUT * 1e3  # the plant's 4-DOF nav still gets through
    finally:
        sess.close()


def test_heave_on_nav_loss_and_on_a_dead_daemon(system4):
    """README's fault table, heave: zero thrust, and the buoyant vehicle rises."""
    assert system4.cli("arm").returncode == 0
    r = system4.cli("goto", "0", "0", "0", "--depth", "2", "--wait", "--tolerance", "0.05")
    assert r.returncode == 0 and "arrived" in r.stdout, r.stdout + r.stderr
    settled = lambda: (tr := system4.obs.truth) and abs(tr[-1][1].nu[2]) < 0.005  # noqa: E731
    wait_for(settled, 20, "the vehicle at rest in heave")
    # nav lost: the plant's nav is silenced by stopping it
    system4.plant.proc.send_signal(signal.SIGSTOP)
    t_stop = time.monotonic()
    try:
        t_fs, s = system4.obs.mode_after("FAILSAFE", t_stop, 5.0)
        assert s["reason"] == "navigation stale" and s["tau"] == [0.0, 0.0, 0.0, 0.0]
    finally:
        system4.plant.proc.send_signal(signal.SIGCONT)
    # (the stopped plant's physics stop too; zero thrust makes the vehicle rise, as the dead daemon shows below)
    print(f"nav lost: FAILSAFE after {t_fs - t_stop:.3f} s, zero thrust in every DOF")
    # the daemon killed: the plant's command timeout zeroes thrust
    wait_for(lambda: system4.obs.status[-1][1]["mode"] == "HOLD", 5, "HOLD after nav recovers")
    wait_for(settled, 20, "the vehicle at rest in heave again")
    system4.daemon.proc.kill()
    t_kill = time.monotonic()
    wait_for(lambda: next((s for t, s in list(system4.obs.sim) if t > t_kill + 0.1 and not s["command_fresh"]), None), 3,
             "the plant to call the command stale")
    rise = _depth_rise(system4, t_kill, 0.05, 10.0)
    print(f"daemon killed: the vehicle rose 5 cm in {rise:.1f} s")

