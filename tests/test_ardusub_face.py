"""The ArduSub face (plant_sim/ardusub_face.py): pure models, and a real `phtrack sim --mavlink`
subprocess driven by pymavlink clients playing GCSs. One test per behaviour; short parameter
values keep them fast. What each behaviour follows in ArduPilot: docs/ardusub_face.md.
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from clients.ardusub import MODES
from clients.launch import ROOT, Process, configure, free_port, wait_for
from plant_sim import ardusub_face as face
from service.config import load_vehicle

THRUSTERS = load_vehicle(ROOT / "configs/vehicles/bluerov2_heavy.toml").thrusters
SIGNS = face.output_signs(THRUSTERS)


def wrench(forces):
    fx = sum(f * math.cos(t.angle) for f, t in zip(forces, THRUSTERS))
    fy = sum(f * math.sin(t.angle) for f, t in zip(forces, THRUSTERS))
    mz = sum(f * (t.x * math.sin(t.angle) - t.y * math.cos(t.angle)) for f, t in zip(forces, THRUSTERS))
    return fx, fy, mz


def forces_for(yaw, fwd, lat):
    return face.thruster_forces([face.motor_pwm(o) for o in face.motor_outputs(yaw, fwd, lat)], THRUSTERS, SIGNS)


# ---------------------------------------------------------------- pure models

def test_full_forward_stick_gives_the_four_thrusters_surge():
    fx, fy, mz = wrench(forces_for(0.0, 1.0, 0.0))
    k = (51.5 + 51.5 + 40.2 + 40.2) / 4  # two pushing along their TOML direction, two against it
    assert fx == pytest.approx(4 * math.sqrt(0.5) * k, rel=1e-9) and abs(fy) < 1e-9 and abs(mz) < 1e-9
    assert wrench(forces_for(0.0, 0.5, 0.0))[0] == pytest.approx(fx / 4, rel=1e-9)  # quadratic: half stick, quarter thrust


def test_axes_and_signs_follow_the_frame_factors():
    assert wrench(forces_for(0.0, 0.0, 1.0))[1] > 100 and abs(wrench(forces_for(0.0, 0.0, 1.0))[0]) < 1e-9  # lateral: starboard
    fx, fy, mz = wrench(forces_for(1.0, 0.0, 0.0))
    assert mz == pytest.approx(0.18885 * 183.4, rel=1e-3) and abs(fx) < 1e-9 and abs(fy) < 1e-9  # yaw: clockwise seen from above
    assert face.motor_outputs(1.0, 0.5, 0.0) == (0.5, -1.0, -0.5, 1.0)  # vectored: clamped per motor
    assert face.motor_outputs(1.0, 0.5, 0.0, "vectored_6dof") == pytest.approx((1 / 3, -1.0, -1 / 3, 1.0))  # scaled


def test_dead_zone_and_quadratic_curve():
    # SIM_Submarine thrusts only for pwm < 1475 or pwm > 1525: both ends of the dead zone give nothing
    assert face.thrust(1510, 50.0) == 0.0 and face.thrust(1475, 50.0) == 0.0 and face.thrust(1525, 50.0) == 0.0
    assert face.thrust(1526, 50.0) > 0.0 and face.thrust(1474, 50.0) < 0.0
    assert face.thrust(1700, 40.0) == pytest.approx(40.0 * 0.25) and face.thrust(1100, 40.0) == pytest.approx(-40.0)
    # sticks 1510 us: the motors move 10 us, inside the dead zone: no force
    pwm = [face.motor_pwm(o) for o in face.motor_outputs(0.0, face.norm_input(1510), 0.0)]
    assert pwm == [1490, 1490, 1510, 1510] and face.thruster_forces(pwm, THRUSTERS, SIGNS) == (0.0,) * 4


def test_manual_control_to_channels_and_arming_check():
    ch = face.manual_control_channels(1000, -1000, 500, 250, gain=0.5)
    assert (ch[face.CH_FORWARD], ch[face.CH_LATERAL], ch[face.CH_THROTTLE], ch[face.CH_YAW]) == (1700, 1300, 1500, 1550)
    assert face.manual_control_channels(1000, 0, 1000, 0, gain=1.0)[face.CH_FORWARD] == 1900
    radio = [1500] * 16
    assert face.arming_check(radio) is None
    radio[face.CH_YAW] = 1541
    assert face.arming_check(radio) == "Arm: Yaw (RC4) is not neutral"
    radio[face.CH_YAW], radio[face.CH_FORWARD] = 1500, 1900  # forward and lateral are not checked
    assert face.arming_check(radio) is None


def test_nav_delay_picks_the_sample_that_old():
    hist = [(t / 100, (t,)) for t in range(100)]
    assert face.delayed(hist, 0.99, 0.035) == (95,) and face.delayed(hist, 0.99, 0.0) == (99,)
    assert face.delayed(hist, 0.01, 0.5) == (0,) and face.delayed([], 1.0, 0.1) is None


def test_params_parse_and_refuse():
    p = face.parse_params(["FS_PILOT_TIMEOUT=1", "JS_GAIN=0.7", "sim_companion=1"])
    assert p["FS_PILOT_TIMEOUT"] == 1.0 and p["JS_GAIN_DEFAULT"] == 0.7 and p["SIM_COMPANION"] == 1 and p["FS_GCS_ENABLE"] == 2
    for bad, why in (("FOO=1", "unknown parameter FOO"), ("FS_PILOT_INPUT=3", "one of"), ("FS_GCS_TIMEOUT=x", "number"),
                     ("FS_PILOT_INPUT=1.5", "integer"), ("RC_OVERRIDE_TIME", "NAME=VALUE")):
        with pytest.raises(ValueError, match=why):
            face.parse_params([bad])


def test_cli_bad_param_is_one_line_exit_2(tmp_path):
    cfg = configure(ROOT / "configs/sim.bluerov2.toml", tmp_path, "fb", free_port(), (free_port(),))
    r = subprocess.run([sys.executable, "-m", "clients.cli", "sim", "--mavlink", f"tcpin:127.0.0.1:{free_port()}", "--config",
                        str(cfg), "--param", "FS_PILOT_TIMEOUT=-1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "FS_PILOT_TIMEOUT" in r.stderr, r.stderr


# ---------------------------------------------------------------- the face as a process

class Gcs:
    """A pymavlink GCS on one link: heartbeats, optional overrides / MANUAL_CONTROL at 20 Hz, all messages kept."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190):
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=sysid, source_component=compid,
                                               dialect="ardupilotmega")
        self.msgs: list = []  # (local time, message)
        self.beat, self.override, self.manual = True, None, None
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._rx, self._tx)]
        for t in self.threads:
            t.start()

    def send(self, fn, *args):
        with self.lock:
            try:
                fn(*args)
            except OSError:
                pass

    def _rx(self):
        while not self.stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError):
                time.sleep(0.02)
                continue
            if m is not None:
                self.msgs.append((time.monotonic(), m))

    def _tx(self):
        k = 0
        while not self.stop.is_set():
            if self.beat and k % 10 == 0:
                self.last_beat = time.monotonic()
                self.send(self.conn.mav.heartbeat_send, mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
            if self.override is not None:
                self.send(self.conn.mav.rc_channels_override_send, 1, 1, *self.override)
            if self.manual is not None:
                self.send(self.conn.mav.manual_control_send, 1, *self.manual, 0)
            k += 1
            time.sleep(0.05)

    def sticks(self, yaw=1500, fwd=1500, lat=1500):
        self.override = (1500, 1500, 1500, yaw, fwd, lat, 1500, 1500)

    def since(self, t0, kind, pred=lambda m: True):
        return [(t, m) for t, m in list(self.msgs) if t >= t0 and m.get_type() == kind and pred(m)]

    def wait(self, kind, pred=lambda m: True, timeout=10.0, t0=None):
        t0 = time.monotonic() if t0 is None else t0
        return wait_for(lambda: (self.since(t0, kind, pred) or [None])[0], timeout, kind)

    def command(self, cmd, *params, timeout=5.0):
        t0 = time.monotonic()
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.conn.mav.command_long_send, 1, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout, t0)[1].result

    def interval(self, msg_id, hz):
        assert self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz) == mav.MAV_RESULT_ACCEPTED

    def heartbeat(self, t0=None):
        return self.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1, 5.0, t0)[1]

    def close(self):
        self.stop.set()
        for t in self.threads:
            t.join(1.0)
        self.conn.close()


class Face:
    def __init__(self, tmp_path, *params: str, links: int = 1):
        self.ports = [free_port() for _ in range(links)]
        cfg = configure(ROOT / "configs/sim.bluerov2.toml", tmp_path, f"f{free_port()}", free_port(), (free_port(),),
                        **{"disturbance.current_on_s": "1e6"})
        args = ["sim", "--config", str(cfg)]
        for p in self.ports:
            args += ["--mavlink", f"tcpin:127.0.0.1:{p}"]
        for p in params:
            args += ["--param", p]
        self.proc = Process(args)
        wait_for(lambda: any("ArduSub face on" in ln for ln in self.proc.lines), 30, "the ArduSub face")
        self.gcs: list[Gcs] = []

    def connect(self, link=0, sysid=255) -> Gcs:
        g = Gcs(self.ports[link], sysid)
        self.gcs.append(g)
        g.heartbeat()
        return g

    def close(self):
        for g in self.gcs:
            g.close()
        self.proc.stop()


@pytest.fixture
def make_face(tmp_path):
    made = []

    def make(*params, links=1):
        f = Face(tmp_path, *params, links=links)
        made.append(f)
        return f

    yield make
    for f in made:
        f.close()


def armed(hb) -> bool:
    return bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def texts(g, t0):
    return [m.text for _, m in g.since(t0, "STATUSTEXT")]


def arm(g):
    return g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)


def test_expired_override_is_kept_until_the_pilot_input_failsafe_disarms(make_face):
    f = make_face("RC_OVERRIDE_TIME=0.5", "FS_PILOT_TIMEOUT=1.5")
    g = f.connect()
    g.interval(mav.MAVLINK_MSG_ID_RC_CHANNELS, 20)
    g.interval(mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 20)
    g.sticks()
    assert arm(g) == mav.MAV_RESULT_ACCEPTED
    g.sticks(fwd=1600)
    g.wait("SERVO_OUTPUT_RAW", lambda m: m.servo1_raw == 1400)
    t_stop = time.monotonic()
    g.override = None  # the pilot goes silent (heartbeats go on)
    fs = g.wait("STATUSTEXT", lambda m: m.text == "Lost manual control", 5.0, t_stop)[0]
    assert 1.5 - 0.1 <= fs - t_stop <= 1.5 + 0.3, fs - t_stop
    # between RC_OVERRIDE_TIME and the failsafe the last command stays applied (no receiver)
    kept = g.since(t_stop + 0.6, "SERVO_OUTPUT_RAW", lambda m: True)
    kept = [m for t, m in kept if t < fs - 0.05]
    assert kept and all(m.servo1_raw == 1400 and m.servo3_raw == 1600 for m in kept), [m.servo1_raw for m in kept]
    assert all(m.chan5_raw == 1600 for t, m in g.since(t_stop + 0.6, "RC_CHANNELS") if t < fs - 0.05)
    assert "Disarming motors" in wait_for(lambda: texts(g, t_stop)[1:] and texts(g, t_stop), 2, "disarm text")
    assert not armed(g.heartbeat(fs + 0.05))
    g.wait("RC_CHANNELS", lambda m: m.chan5_raw == 1500, 2.0, fs)  # set_neutral_controls
    g.wait("SERVO_OUTPUT_RAW", lambda m: m.servo1_raw == 1500, 2.0, fs)


def test_pilot_input_failsafe_warn_only_neutralises_and_stays_armed(make_face):
    f = make_face("FS_PILOT_INPUT=1", "FS_PILOT_TIMEOUT=0.5")
    g = f.connect()
    g.interval(mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 20)
    g.sticks()
    assert arm(g) == mav.MAV_RESULT_ACCEPTED
    g.sticks(lat=1700)
    g.wait("SERVO_OUTPUT_RAW", lambda m: m.servo1_raw == 1700)
    t_stop = time.monotonic()
    g.override = None
    fs = g.wait("STATUSTEXT", lambda m: m.text == "Lost manual control", 3.0, t_stop)[0]
    g.wait("SERVO_OUTPUT_RAW", lambda m: m.servo1_raw == 1500, 1.0, fs)
    hb = g.heartbeat(fs + 0.05)
    assert armed(hb) and hb.system_status == mav.MAV_STATE_CRITICAL and "Disarming motors" not in texts(g, t_stop)


def test_gcs_failsafe_disarms_when_the_gcs_goes_silent(make_face):
    f = make_face("FS_PILOT_INPUT=0", "FS_GCS_TIMEOUT=1")
    g = f.connect()
    g.interval(mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 20)
    g.sticks()
    assert arm(g) == mav.MAV_RESULT_ACCEPTED
    g.sticks(fwd=1600)
    g.wait("SERVO_OUTPUT_RAW", lambda m: m.servo1_raw == 1400)
    t0 = time.monotonic()
    g.override = None  # heartbeats alone keep the GCS failsafe quiet, and the last sticks stay applied
    time.sleep(1.6)
    assert armed(g.heartbeat(time.monotonic())) and g.since(t0 + 1.4, "SERVO_OUTPUT_RAW")[-1][1].servo1_raw == 1400
    t_silent = time.monotonic()
    g.beat = False
    lost = g.wait("STATUSTEXT", lambda m: m.text == "MYGCS: 255, heartbeat lost", 3.0, t_silent)[0]
    assert 1.0 - 0.1 <= lost - g.last_beat <= 1.0 + 0.3, lost - g.last_beat  # FS_GCS_TIMEOUT after the last heartbeat
    g.wait("STATUSTEXT", lambda m: m.text == "Disarming motors", 1.0, t_silent)
    assert not armed(g.heartbeat(lost + 0.05))


def test_arming_refused_while_the_sticks_are_not_neutral(make_face):
    f = make_face()
    g = f.connect()
    g.sticks(yaw=1600)
    time.sleep(0.2)
    t0 = time.monotonic()
    assert arm(g) == mav.MAV_RESULT_FAILED
    assert "Arm: Yaw (RC4) is not neutral" in texts(g, t0)
    assert not armed(g.heartbeat(time.monotonic()))
    g.sticks(yaw=1530, fwd=1700)  # inside RC4's 40 us dead zone; forward is not checked
    time.sleep(0.2)
    assert arm(g) == mav.MAV_RESULT_ACCEPTED


def test_a_second_gcs_overwrites_the_channels_and_changes_the_mode(make_face):
    f = make_face("JS_GAIN=0.5", links=2)
    ours, qgc = f.connect(0), f.connect(1)
    ours.interval(mav.MAVLINK_MSG_ID_RC_CHANNELS, 100)  # both GCSs write at 20 Hz: the newest writer wins
    ours.interval(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)
    ours.sticks()
    assert arm(ours) == mav.MAV_RESULT_ACCEPTED
    qgc.manual = (1000, 0, 500, 0)  # QGroundControl's joystick, full forward, JS_GAIN 0.5 -> 1700 us
    t0 = time.monotonic()
    ours.wait("RC_CHANNELS", lambda m: m.chan5_raw == 1700, 3.0, t0)  # seen on OUR link
    qgc.manual = None
    time.sleep(0.3)
    assert ours.since(time.monotonic() - 0.15, "RC_CHANNELS")[-1][1].chan5_raw == 1500  # our overrides again
    # a GCS with another system id changes the mode with SET_MODE; GUIDED holds position against the sticks
    qgc.close()  # tcpin serves one client at a time: the link takes the next one after it
    f.gcs.remove(qgc)
    other = wait_for(lambda: _try_connect(f.ports[1], sysid=254), 10, "a GCS with system id 254 on link 2")
    f.gcs.append(other)
    ours.sticks(fwd=1800)
    t1 = time.monotonic()
    other.send(other.conn.mav.set_mode_send, 1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODES["GUIDED"])
    assert other.wait("COMMAND_ACK", lambda m: m.command == mav.MAVLINK_MSG_ID_SET_MODE, 3.0, t1)[1].result == 0
    hb = ours.wait("HEARTBEAT", lambda m: m.custom_mode == MODES["GUIDED"], 3.0, t1)
    x0 = ours.wait("LOCAL_POSITION_NED", timeout=2.0, t0=hb[0])[1].x
    time.sleep(2.0)
    x1 = ours.since(time.monotonic() - 0.2, "LOCAL_POSITION_NED")[-1][1].x
    assert abs(x1 - x0) < 0.05, (x0, x1)  # MANUAL at 1800 us would have gone > 1 m
    assert other.command(mav.MAV_CMD_DO_SET_MODE, 1, MODES["MANUAL"]) == mav.MAV_RESULT_ACCEPTED
    time.sleep(1.0)
    x2 = ours.since(time.monotonic() - 0.2, "LOCAL_POSITION_NED")[-1][1].x
    assert x2 - x1 > 0.3, (x1, x2)
    assert other.command(mav.MAV_CMD_DO_SET_MODE, 1, 77) == mav.MAV_RESULT_FAILED


def test_reboot_drops_the_links_and_resets_rates_arming_and_the_ekf_origin(make_face):
    f = make_face("SIM_EKF_ORIGIN_S=1.5")
    g = f.connect()
    g.wait("LOCAL_POSITION_NED", timeout=5.0)
    g.interval(mav.MAVLINK_MSG_ID_ATTITUDE, 50)
    g.sticks()
    assert arm(g) == mav.MAV_RESULT_ACCEPTED
    assert g.command(mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == mav.MAV_RESULT_FAILED  # refused while armed
    assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
    t0 = time.monotonic()
    assert g.command(mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == mav.MAV_RESULT_ACCEPTED
    g.close()
    f.gcs.remove(g)
    time.sleep(0.5)
    h = wait_for(lambda: _try_connect(f.ports[0]), 10, "the link back")
    f.gcs.append(h)
    t1 = time.monotonic()
    assert t1 - t0 >= 1.0
    hb = h.heartbeat()
    assert not armed(hb) and hb.custom_mode == MODES["MANUAL"]
    time.sleep(1.0)
    att = h.since(t1, "ATTITUDE")
    assert att[0][1].time_boot_ms < 3000  # time since boot restarted
    rate = (len(att) - 1) / (att[-1][0] - att[0][0])
    assert 7 < rate < 13, rate  # back to the default 10 Hz
    first = h.wait("LOCAL_POSITION_NED", timeout=5.0, t0=t1)[1]
    assert first.time_boot_ms >= 1500  # the EKF origin delay again


def _try_connect(port, sysid=255):
    try:
        g = Gcs(port, sysid)
    except (OSError, ConnectionError):
        return None
    try:
        g.heartbeat()
    except AssertionError:
        g.close()
        return None
    return g


def test_companion_heartbeat_on_the_vehicles_sysid(make_face):
    f = make_face("SIM_COMPANION=1")
    g = f.connect()
    t0 = time.monotonic()
    time.sleep(2.2)
    comp = g.since(t0, "HEARTBEAT", lambda m: m.get_srcSystem() == 1 and m.get_srcComponent() == 100)
    auto = g.since(t0, "HEARTBEAT", lambda m: m.get_srcSystem() == 1 and m.get_srcComponent() == 1)
    assert 2 <= len(comp) <= 3 and 2 <= len(auto) <= 3
    m = comp[0][1]
    assert (m.type, m.autopilot, m.base_mode) == (mav.MAV_TYPE_CAMERA, mav.MAV_AUTOPILOT_INVALID, 0)
    assert auto[0][1].type == mav.MAV_TYPE_SUBMARINE
