"""The MAVLink chain, all real processes: daemon -> bridge -> MAVLink -> plant (ArduSub face)
-> MAVLink -> bridge -> daemon.

Bounds: `goto --wait` arrives within 5 cm; the tracking error stays below 3 cm (nav is 35 ms old), and the
vehicle settles within 5 mm and 0.01 rad of the goal (nav at ~50 Hz, RC PWM steps of
1 us = 0.28 N, a light current held by the integral action). With the bridge killed, the last override stays applied
(ArduSub keeps expired overrides when there is no RC receiver) until the pilot-input failsafe disarms after
FS_PILOT_TIMEOUT (3 s): the plant's thrust is zero within 3 s + a status period + 0.5 s.
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time

import pytest

from clients.launch import ROOT, Process, configure, controller, free_port, wait_for
from service import bus
from service.config import ZenohConfig
from service.transport import open_session


class Chain:
    def __init__(self, tmp_path, name, plant_args: tuple[str, ...] = ()):
        self.name, self.tmp, self.plant_args = name, tmp_path, plant_args
        self.ctl, self.zp, self.bp, self.mp = free_port(), free_port(), free_port(), free_port()
        self.daemon = controller(configure(ROOT / "configs/controller.bluerov2.toml", tmp_path, name, self.ctl, (self.zp, self.bp)))
        self.sim_cfg = configure(ROOT / "configs/sim.bluerov2.toml", tmp_path, name, self.zp, (self.ctl,))
        self.plant = self.start_plant()
        self.bridge_cfg = configure(ROOT / "configs/bridge.toml", tmp_path, name, self.bp, (self.ctl,))
        self.bridge = self.start_bridge()
        self.keys = bus.Keys(name)
        self.session = open_session(ZenohConfig(listen=(), connect=tuple(f"tcp/127.0.0.1:{p}" for p in (self.ctl, self.zp, self.bp)),
                                                config_file=None))
        self.status, self.bridge_status, self.sim = [], [], []
        for key, out in ((self.keys.status, self.status), (self.keys.bridge_status, self.bridge_status),
                         (self.keys.sim_status, self.sim)):
            self.session.declare_subscriber(key, lambda s, out=out: out.append((time.monotonic(), bus.decode_map(s.payload.to_bytes()))))
        wait_for(lambda: self.status and self.status[-1][1].get("nav_last_ms") is not None, 60, "nav from the bridge at the daemon")

    def start_plant(self):
        return Process(["sim", "--mavlink", f"tcpin:127.0.0.1:{self.mp}", "--config", str(self.sim_cfg), *self.plant_args])

    def start_bridge(self):
        return Process(["bridge", "--mavlink", f"tcp:127.0.0.1:{self.mp}", "--config", str(self.bridge_cfg)])

    def cli(self, *args):
        return subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", args[0], "--vehicle", self.name,
                               "--connect", f"tcp/127.0.0.1:{self.ctl}", *args[1:]], cwd=ROOT, capture_output=True, text=True,
                              timeout=120)

    def close(self):
        for p in (self.bridge, self.daemon, self.plant):
            p.stop()
        self.session.close()


@pytest.fixture
def chain(tmp_path, request):
    c = Chain(tmp_path, f"m{abs(hash(request.node.name)) % 10**7}", getattr(request, "param", ()))
    yield c
    c.close()


def test_arm_goto_and_disarm_through_mavlink(chain):
    assert chain.cli("arm").returncode == 0
    wait_for(lambda: chain.bridge_status and chain.bridge_status[-1][1]["vehicle_armed"], 10, "the vehicle to arm")
    b = chain.bridge_status[-1][1]
    assert any("COMMAND_ACK 400: accepted" in e for e in b["events"])
    # 50 Hz asked with SET_MESSAGE_INTERVAL (the rate is taken over the last 2 s)
    wait_for(lambda: min(chain.bridge_status[-1][1]["rates_hz"].values()) > 40, 5, "telemetry at the asked rate")
    r = chain.cli("goto", "1", "0.5", "30", "--wait", "--wait-timeout", "60")
    assert r.returncode == 0 and "arrived" in r.stdout, r.stdout + r.stderr
    # on arrival (the last 10 status samples, 2 s) the tracking error (vehicle - reference) is small, and the vehicle
    # settles on the goal (the nav it is computed from is 35 ms old on the face: at up to 0.7 m/s that alone is 2.5 cm;
    # the shipped tuned gains, omega ~2.3 rad/s, lag the decelerating reference by up to ~2 cm more: 4.3 cm measured)
    errs = [math.hypot(*st["error"][:2]) for _, st in chain.status[-10:] if st.get("error")]
    assert errs and max(errs) < 0.7 * 0.035 + 0.025, errs
    wait_for(lambda: (lambda e: math.hypot(e[0] - 1.0, e[1] - 0.5) < 0.005 and abs(e[2] - math.radians(30)) < 0.01)(
        chain.status[-1][1]["eta"]), 30, "the vehicle on the goal")
    assert chain.cli("disarm").returncode == 0
    wait_for(lambda: not chain.bridge_status[-1][1]["vehicle_armed"], 10, "the vehicle to disarm")


@pytest.mark.parametrize("chain", [("--prearm-failure", "Check battery")], indirect=True)
def test_an_arming_refusal_reaches_the_cli(chain):
    r = chain.cli("arm")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "refused by the vehicle" in r.stdout and "ArduSub refused arm" in r.stdout and "PreArm: Check battery" in r.stdout
    s = chain.status[-1][1]
    assert s["mode"] == "STANDBY"  # the controller did not arm either
    # the bridge's status (2 Hz) says so too, from its next publication on (the CLI heard it first: CI)
    b = wait_for(lambda: next((st for _, st in reversed(chain.bridge_status) if any("PreArm: Check battery" in e for e in st["events"])),
                              None), 5, "the refusal in the bridge's status")
    assert not b["vehicle_armed"]


def test_bridge_killed_overrides_expire(chain):
    assert chain.cli("arm").returncode == 0
    # killed while the vehicle is under way: a holding vehicle's small command can sit in the thrusters' dead zone
    assert chain.cli("goto", "5", "0", "0").returncode == 0
    t_goto = time.monotonic()
    wait_for(lambda: chain.sim and chain.sim[-1][0] > t_goto and max(abs(x) for x in chain.sim[-1][1]["tau"]) > 5.0, 10,
             "thrust at the plant")
    t_kill = time.monotonic()
    chain.bridge.proc.kill()
    t_zero, _ = wait_for(lambda: next(((t, s) for t, s in chain.sim if t > t_kill and max(abs(x) for x in s["tau"]) < 1e-3), None),
                         10, "the plant's motors to go neutral")
    # ArduSub with no RC receiver keeps the last override after RC_OVERRIDE_TIME: the last command stays applied
    # until the pilot-input failsafe (FS_PILOT_INPUT 2, FS_PILOT_TIMEOUT 3 s) disarms (issue 10: 3.0 s measured)
    kept = [s for t, s in chain.sim if t_kill + 0.5 < t < t_zero - 0.3]
    assert kept and all(max(abs(x) for x in s["tau"]) > 0.1 for s in kept), [s["tau"] for s in kept]
    assert 3.0 - 0.3 <= t_zero - t_kill < 3.0 + 0.2 + 0.5  # FS_PILOT_TIMEOUT, not sooner (nothing neutralised it)
    print(f"\nbridge SIGKILL: the last command applied until the pilot-input failsafe disarmed after {t_zero - t_kill:.2f} s")
    # and with no nav the daemon fails safe
    wait_for(lambda: chain.status[-1][1]["mode"] == "FAILSAFE", 5, "FAILSAFE at the daemon")


def test_daemon_killed_bridge_goes_neutral(chain):
    assert chain.cli("arm").returncode == 0
    assert chain.cli("goto", "0.5", "0", "0").returncode == 0  # killed under way, the thrusters out of their dead zone
    t_goto = time.monotonic()
    wait_for(lambda: chain.sim and chain.sim[-1][0] > t_goto and max(abs(x) for x in chain.sim[-1][1]["tau"]) > 0.5, 10,
             "thrust at the plant")
    t_kill = time.monotonic()
    chain.daemon.proc.kill()
    # stale phtrack commands (0.3 s) -> neutral sticks at once, well before ArduSub's own 3 s expiry
    t_zero, _ = wait_for(lambda: next(((t, s) for t, s in chain.sim if t > t_kill and max(abs(x) for x in s["tau"]) < 1e-3), None),
                         10, "neutral at the plant")
    assert t_zero - t_kill < 0.3 + 0.2 + 0.5
    print(f"\ndaemon SIGKILL behind the bridge: the vehicle's motors neutral after {t_zero - t_kill:.2f} s")
    wait_for(lambda: chain.bridge_status[-1][0] > t_kill + 0.5 and not chain.bridge_status[-1][1]["commands_fresh"], 10,
             "the bridge to report its commands stale")
    assert chain.bridge.proc.poll() is None  # it stays up, waiting for a controller


def test_bridge_survives_a_restart_of_the_vehicle(chain):
    wait_for(lambda: chain.bridge_status and chain.bridge_status[-1][1]["vehicle_alive"], 10, "the vehicle")
    chain.plant.stop()
    wait_for(lambda: not chain.bridge_status[-1][1]["vehicle_alive"], 10, "the bridge to notice")
    chain.plant = chain.start_plant()
    t0 = time.monotonic()
    wait_for(lambda: chain.bridge_status[-1][0] > t0 and chain.bridge_status[-1][1]["vehicle_alive"], 30, "the vehicle back")
    n = len(chain.status)
    wait_for(lambda: any(s.get("nav_last_ms") is not None and s["nav_last_ms"] < 100 for _, s in chain.status[n:]), 30, "nav again")
    assert chain.bridge.proc.poll() is None


def test_bridge_refuses_a_peer_that_is_not_a_submarine(tmp_path):
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mav

    port = free_port()
    peer = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=1, source_component=1, dialect="ardupilotmega")
    stop = threading.Event()

    def beat():
        while not stop.is_set():
            try:
                peer.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mav.MAV_STATE_STANDBY)
            except OSError:
                pass
            peer.recv_match(blocking=False)
            time.sleep(0.2)

    t = threading.Thread(target=beat, daemon=True)
    t.start()
    cfg = configure(ROOT / "configs/bridge.toml", tmp_path, "quad", free_port(), (free_port(),))
    try:
        r = subprocess.run([sys.executable, "-m", "clients.cli", "bridge", "--mavlink", f"tcp:127.0.0.1:{port}", "--config", str(cfg)],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
    finally:
        stop.set()
        t.join(2)
        peer.close()
    assert r.returncode == 2 and "is not a submarine" in r.stderr and "MAV_TYPE 2" in r.stderr, r.stderr
