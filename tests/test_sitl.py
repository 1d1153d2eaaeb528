"""Software in the loop: the real daemon, the real plant and the real CLI as processes on
loopback Zenoh (no router), in real time.

Bounds asserted and why:
- arrival: the CLI's `goto --wait` reports the vehicle within 5 cm and 1 deg of the goal;
  then, under a constant current, the integral action holds it within 2 mm: the
  steady-state error of this law is zero, the 2 mm allow for the real-time loop's jitter.
- nav loss: FAILSAFE within nav_timeout (100 ms here) + 300 ms (status periods and the
  time the kernel takes to reap the plant); the plant's thrust falls below 1 % within
  command_timeout (100 ms) + 4.6 thruster time constants + one status period + 100 ms.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import pytest

from clients.launch import ROOT, free_port, sim, wait_for
from sitl import NAV_TIMEOUT, System


@pytest.fixture
def system(tmp_path, request):
    s = System(tmp_path, f"s{abs(hash(request.node.name)) % 10**7}", getattr(request, "param", None))
    yield s
    s.close()


def test_one_goto_arrives_and_the_integral_holds_it_against_the_current(system):
    r = system.cli("arm")
    assert r.returncode == 0 and "ok" in r.stdout, r.stdout + r.stderr
    r = system.cli("goto", "2", "-1", "30", "--wait", "--tolerance", "0.05")
    assert r.returncode == 0 and "arrived" in r.stdout, r.stdout + r.stderr
    # the current (40 N, -30 N, 10 N m) is on from the start: the integral action brings the pose within 2 mm
    on_goal = lambda e: math.hypot(e[0] - 2.0, e[1] + 1.0) < 0.002 and abs(e[2] - math.radians(30)) < 0.002  # noqa: E731
    wait_for(lambda: on_goal(system.obs.status[-1][1]["eta"]), 10.0, "the pose within 2 mm")
    s = json.loads(system.cli("status", "--json").stdout)
    assert s["mode"] == "ACTIVE" and on_goal(s["eta"])
    assert max(abs(x) for x in s["tau"]) > 5.0  # and it pushes against the current to do so
    watch = system.cli("watch", "--count", "2", "--interval", "0.1")
    assert watch.returncode == 0 and watch.stdout.count("mode ACTIVE") == 2 and watch.stdout.count("saturated: none") == 2


@pytest.mark.parametrize("system", [{"sim.command": '"thrusters"'}], indirect=True)
def test_plant_driven_by_thruster_commands(system):
    assert system.cli("arm").returncode == 0
    r = system.cli("goto", "1", "1", "-20", "--wait")
    assert r.returncode == 0 and "arrived" in r.stdout, r.stdout + r.stderr
    s = system.obs.sim[-1][1]
    assert s["command_fresh"] and not s["rejected"]


def test_plant_killed_failsafe_then_restart_recovers(system):
    assert system.cli("arm").returncode == 0
    assert system.cli("goto", "1", "0", "0").returncode == 0  # killed while tracking: ACTIVE, under way
    t_kill = time.monotonic()
    system.plant.proc.kill()
    t_fs, s = system.obs.mode_after("FAILSAFE", t_kill, 5.0)
    assert s["reason"] == "navigation stale" and t_fs - t_kill < NAV_TIMEOUT + 0.3
    system.plant.proc.wait()
    system.plant = sim(system.sim_cfg)  # a new plant, at the start pose again
    t_start = time.monotonic()
    t_hold, s = system.obs.mode_after("HOLD", t_start, 30.0)
    assert s["reason"].startswith("navigation fresh again")
    assert system.daemon.proc.poll() is None
    print(f"\nplant SIGKILL: FAILSAFE after {t_fs - t_kill:.3f} s; new plant started: HOLD after {t_hold - t_start:.2f} s")


def test_daemon_killed_plant_thrust_decays_to_zero(system):
    assert system.cli("arm").returncode == 0  # holding, against the current that is on from the start
    wait_for(lambda: system.obs.sim and max(abs(x) for x in system.obs.sim[-1][1]["tau"]) > 5.0, 5.0, "thrust against the current")
    before = max(abs(x) for x in system.obs.sim[-1][1]["tau"])
    t_kill = time.monotonic()
    system.daemon.proc.kill()
    # below 1 % of the thrust it had: command timeout (0.1 s) + 4.6 thruster time constants
    # (0.02 s each) + one status period (0.2 s) + 0.1 s for scheduling
    t_low, s = wait_for(lambda: next(((t, s) for t, s in system.obs.sim if t > t_kill and max(abs(x) for x in s["tau"]) < 0.01 * before),
                                     None), 5.0, "the plant's thrust to decay")
    assert not s["command_fresh"]
    assert t_low - t_kill < 0.1 + 4.6 * 0.02 + 0.2 + 0.1
    print(f"\ndaemon SIGKILL: plant thrust {before:.1f} N -> < 1 % after {t_low - t_kill:.3f} s")
    # and on to zero
    wait_for(lambda: max(abs(x) for x in system.obs.sim[-1][1]["tau"]) < 1e-6, 5.0, "zero thrust")


def test_daemon_paused_and_resumed(system):
    assert system.cli("arm").returncode == 0
    assert system.cli("goto", "1", "0", "0").returncode == 0  # frozen while tracking: ACTIVE, under way
    system.daemon.proc.send_signal(signal.SIGSTOP)
    t_stop = time.monotonic()
    try:
        # the plant fails safe on its own while the daemon is frozen: command_timeout_s (0.1 s) + one
        # sim status period (0.2 s) + 0.2 s of scheduling
        t_out, _ = wait_for(lambda: next(((t, s) for t, s in list(system.obs.sim) if t > t_stop and not s["command_fresh"]),
                                         None), 3.0, "the plant to time the commands out")
        assert t_out - t_stop < 0.1 + 0.2 + 0.2
        wait_for(lambda: time.monotonic() - t_out > 0.5, 1.0, "half a second of a frozen daemon")
    finally:
        system.daemon.proc.send_signal(signal.SIGCONT)
    t_cont = time.monotonic()
    # the daemon lives on: status flows again, armed (ACTIVE, or HOLD after a FAILSAFE on the stale nav it woke to),
    # with the nav it counted over its window back above the certified minimum: the freeze left a gap in that
    # window, and a status sent as it woke may predate the FAILSAFE the gap brings (a clean-clone run here: the goto below aborted)
    _, s = wait_for(lambda: next(((t, s) for t, s in list(system.obs.status) if t > t_cont and s["mode"] in ("ACTIVE", "HOLD")
                                  and (s.get("nav_rate_hz") or 0.0) >= s["nav_rate_min_hz"]), None),
                    5.0, "ACTIVE or HOLD after SIGCONT, its nav rate counted above the certified minimum")
    # and it tracks a goal again, without being re-armed
    r = system.cli("goto", "1", "0", "0", "--wait", "--tolerance", "0.05", "--wait-timeout", "60")
    assert r.returncode == 0 and "arrived" in r.stdout, r.stdout + r.stderr
    assert system.daemon.proc.poll() is None


def test_cli_refuses_a_goal_while_disarmed_and_bad_values(system):
    r = system.cli("goto", "1", "2", "0")
    assert r.returncode == 1 and "REFUSED" in r.stdout and "arm it first" in r.stdout
    r = system.cli("params", "set", "K2=600,-1,400")
    assert r.returncode == 1 and "REFUSED" in r.stdout and "(0, inf)" in r.stdout
    r = system.cli("params", "set", "K2=600,600,400")
    assert r.returncode == 0 and "K2 = [600.0, 600.0, 400.0]" in r.stdout
    r = system.cli("hold")
    assert r.returncode == 1 and "not armed" in r.stdout


def test_cli_without_a_daemon_times_out_clearly(tmp_path):
    dead = free_port()
    for verb in ("arm", "status", "goto"):
        args = [verb] + (["1", "2", "3"] if verb == "goto" else [])
        r = subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", *args, "--vehicle", "nobody",
                            "--connect", f"tcp/127.0.0.1:{dead}", "--timeout", "1"], cwd=ROOT, capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 3, (verb, r.stdout, r.stderr)
        assert "nobody" in r.stderr and "within 1 s" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("args, fragment", [
    (["goto", "1", "2", "nan"], "finite"),
    (["goto", "1", "2", "3", "--speed", "-1"], "speed"),
    (["params", "set", "K2=a,b,c"], "not numbers"),
    (["params", "set", "Q=1,2,3"], "expected NAME"),
    (["goto", "1"], "the following arguments are required"),
    (["fly"], "invalid choice"),
])
def test_cli_bad_arguments(args, fragment):
    r = subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", *args, "--timeout", "1"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and fragment in r.stderr, r.stderr
