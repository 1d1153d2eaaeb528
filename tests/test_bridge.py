"""The bridge and ArduSub's failsafes (issue 10, parts 5-7), all real processes: daemon, bridge,
the plant's ArduSub face (`phtrack sim --mavlink A --mavlink B`), and on the face's second link
a read-only observer or a second GCS (pymavlink), which sees what the vehicle does
(RC_CHANNELS: the channel values ArduSub applies; HEARTBEAT; STATUSTEXT).

"No overrides any more" is shown by the face itself: its pilot-input failsafe (FS_PILOT_INPUT 2,
FS_PILOT_TIMEOUT, ArduSub/failsafe.cpp) only fires after FS_PILOT_TIMEOUT without any
RC_CHANNELS_OVERRIDE or MANUAL_CONTROL from the GCS.

A vehicle without MAV_CMD_SET_MESSAGE_INTERVAL is the face with SIM_MSG_INTERVAL=3 (UNSUPPORTED); a vehicle whose
heartbeat is lost is the face stopped (SIGSTOP: silent, the link up) and killed and started again on the same port
(a power cycle). The two tests at the end share one chain.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
import tomllib

import pytest

from clients.ardusub import (MODES, NEUTRAL8, OverridePolicy, foreign_channel, low_rates, manual_control_channels, manual_control_for,
                             percentiles)
from clients.bridge import load_bridge
from clients.launch import ROOT, Process, configure, controller, free_port, wait_for
from service import bus
from service.config import ConfigError, ZenohConfig
from service.transport import open_session


class Link:
    """A pymavlink peer on one of the face's links: everything it receives, with local times."""

    def __init__(self, port: int, sysid: int):
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import ardupilotmega as mav

        self.mav = mav
        self.conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=sysid, source_component=190,
                                               dialect="ardupilotmega", autoreconnect=True)
        self.msgs: list[tuple[float, object]] = []
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.manual: tuple | None = None  # (x, y, z, r, hz): play a GCS joystick
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def send(self, fn, *args):
        with self.lock:
            try:
                getattr(self.conn.mav, f"{fn}_send")(*args)
            except (OSError, ValueError):
                pass

    def ask(self, msg_id: int, hz: float):
        self.send("command_long", 1, 1, self.mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)

    def command(self, cmd: int, *params: float, timeout: float = 5.0) -> tuple[float, int]:
        """COMMAND_LONG to the vehicle: (time of its COMMAND_ACK, result)."""
        t0 = time.monotonic()
        p = list(params) + [0.0] * (7 - len(params))
        self.send("command_long", 1, 1, cmd, 0, *p)
        t, m = wait_for(lambda: next(((t, m) for t, m in self.of("COMMAND_ACK", t0) if m.command == cmd), None), timeout,
                        f"COMMAND_ACK {cmd}")
        return t, m.result

    def _run(self):
        next_hb = next_manual = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.send("heartbeat", self.mav.MAV_TYPE_GCS, self.mav.MAV_AUTOPILOT_INVALID, 0, 0, self.mav.MAV_STATE_ACTIVE)
                next_hb = now + 1.0
            if self.manual is not None and now >= next_manual:
                x, y, z, r, hz = self.manual
                self.send("manual_control", 1, x, y, z, r, 0)
                next_manual = now + 1.0 / hz
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.005)
            except (OSError, ValueError):
                time.sleep(0.05)
                continue
            if m is not None and m.get_type() != "BAD_DATA":
                self.msgs.append((time.monotonic(), m))

    def of(self, kind: str, since: float = 0.0):
        return [(t, m) for t, m in list(self.msgs) if t >= since and m.get_type() == kind and m.get_srcComponent() == 1]

    def texts(self, since: float = 0.0):
        return [(t, m.text) for t, m in self.of("STATUSTEXT", since)]

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.conn.close()


class Chain:
    """daemon + bridge + face with two links; the second link for an observer or a second GCS."""

    def __init__(self, tmp_path, name, face_params=(), bridge=None):
        self.procs, self.link, self.session = [], None, None
        try:
            self._start(tmp_path, name, face_params, bridge)
        except BaseException:  # no process left running behind a failed start
            self.close()
            raise

    def _start(self, tmp_path, name, face_params, bridge):
        self.name, self.keys = name, bus.Keys(name)
        self.ctl, self.zp, self.bp, self.mp, self.mp2 = (free_port() for _ in range(5))
        self.daemon = controller(configure(ROOT / "configs/controller.bluerov2.toml", tmp_path, name, self.ctl, (self.zp, self.bp)))
        sim_cfg = configure(ROOT / "configs/sim.bluerov2.toml", tmp_path, name, self.zp, (self.ctl,))
        self.plant_args = ["sim", "--mavlink", f"tcpin:127.0.0.1:{self.mp}", "--mavlink", f"tcpin:127.0.0.1:{self.mp2}",
                           "--config", str(sim_cfg), *(a for p in face_params for a in ("--param", p))]
        self.plant = Process(self.plant_args)
        self.procs = [self.daemon, self.plant]
        self.bridge_cfg = configure(ROOT / "configs/bridge.toml", tmp_path, name, self.bp, (self.ctl,), **(bridge or {}))
        self.bridge = Process(["bridge", "--mavlink", f"tcp:127.0.0.1:{self.mp}", "--config", str(self.bridge_cfg)])
        self.procs.append(self.bridge)
        self.session = open_session(ZenohConfig(listen=(), connect=tuple(f"tcp/127.0.0.1:{p}" for p in (self.ctl, self.zp, self.bp)),
                                                config_file=None))
        self.status, self.bridge_status = [], []
        for key, out in ((self.keys.status, self.status), (self.keys.bridge_status, self.bridge_status)):
            self.session.declare_subscriber(key, lambda s, out=out: out.append((time.monotonic(),
                                                                                bus.decode_map(s.payload.to_bytes()))))
        wait_for(lambda: self.status and self.status[-1][1].get("nav_last_ms") is not None, 60, "nav from the bridge at the daemon")
        wait_for(lambda: self.bridge_status, 10, "the bridge's status")
        wait_for(lambda: (self.status[-1][1].get("nav_rate_hz") or 0) > 40, 10, "nav at 50 Hz at the daemon (its rate window full)")

    def open_link(self, sysid: int = 254) -> Link:
        self.link = Link(self.mp2, sysid)
        wait_for(lambda: self.link.of("HEARTBEAT"), 10, "the face's heartbeat on its second link")
        self.link.ask(self.link.mav.MAVLINK_MSG_ID_RC_CHANNELS, 50.0)
        wait_for(lambda: len(self.link.of("RC_CHANNELS", time.monotonic() - 0.2)) > 5, 5, "RC_CHANNELS on the second link")
        return self.link

    def new_plant(self) -> Process:
        """A new vehicle (plant and face) on the same ports, the old one dead: a power cycle."""
        assert self.plant.proc.poll() is not None
        self.plant = Process(self.plant_args)
        self.procs[1] = self.plant
        return self.plant

    def cli(self, *args):
        import subprocess
        import sys
        return subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", args[0], "--vehicle", self.name,
                               "--connect", f"tcp/127.0.0.1:{self.ctl}", *args[1:]], cwd=ROOT, capture_output=True, text=True,
                              timeout=120)

    def b(self) -> dict:
        return self.bridge_status[-1][1]

    def arm_and_drive(self):
        """Armed, the controller driving towards a goal 3 m ahead: channels off neutral."""
        r = self.cli("arm")
        assert r.returncode == 0, r.stdout + r.stderr
        wait_for(lambda: self.b()["vehicle_armed"], 5, "the vehicle armed")
        assert self.cli("goto", "3", "0", "0").returncode == 0
        # off neutral for 0.3 s (the bridge's own neutral of a moment ago would hide another pilot's neutral sticks)
        wait_for(lambda: (lambda c: len(c) > 10 and all(off_neutral(m) for _, m in c))(self.link.of("RC_CHANNELS", time.monotonic() - 0.3)),
                 10, "the controller's commands on the vehicle's channels")

    def close(self):
        if self.link is not None:
            self.link.close()
        for p in reversed(self.procs):
            p.stop()
        if self.session is not None:
            self.session.close()


def channels(m) -> tuple:
    return tuple(getattr(m, f"chan{i}_raw") for i in range(1, 9))


def sticks(m) -> tuple:
    """Channels 1-6 and 8: channel 7 carries the bridge's marker (clients/bridge.py, another pilot)."""
    c = channels(m)
    return c[:6] + c[7:]


NEUTRAL_STICKS = NEUTRAL8[:6] + NEUTRAL8[7:]


def off_neutral(m) -> bool:
    return any(abs(v - 1500) > 5 for v in channels(m)[3:6])


def armed(m) -> bool:
    return bool(m.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED


@pytest.fixture
def make_chain(tmp_path, request):
    made = []

    def make(**kw):
        c = Chain(tmp_path, f"b{abs(hash(request.node.name)) % 10**7}", **kw)  # stops what it started if it fails
        made.append(c)
        return c
    yield make
    for c in made:
        c.close()


# ---------------------------------------------------------------- pure rules


def test_override_policy_neutral_then_action_then_silence():
    p = OverridePolicy(after_s=1.0)
    p, out, act = p.step(0.0, None)
    assert (p.phase, out, act) == ("silent", None, False)  # nothing to say: nothing sent
    cmd = (1500, 1500, 1500, 1600, 1700, 1300, 1500, 1500)
    p, out, act = p.step(0.1, cmd)
    assert (p.phase, out, act) == ("sending", cmd, False)
    p, out, act = p.step(0.2, None)
    assert (p.phase, out, act) == ("neutral", NEUTRAL8, False)  # neutral at once
    p, out, act = p.step(1.1, None)
    assert (out, act) == (NEUTRAL8, False)
    p, out, act = p.step(1.2, None)
    assert (p.phase, out, act) == ("silent", None, True)  # the action, once
    p, out, act = p.step(5.0, None)
    assert (p.phase, out, act) == ("silent", None, False)


def test_foreign_channel_allows_latency_and_flags_what_was_not_sent():
    a = (1500, 1500, 1500, 1550, 1600, 1500, 1500, 1500)
    b = (1500, 1500, 1500, 1560, 1620, 1500, 1500, 1500)
    sent = [(10.0, a), (10.02, b)]
    assert foreign_channel(a, 10.05, sent) is None  # one sent value still on its way
    assert foreign_channel(b, 10.05, sent) is None
    assert foreign_channel(b, 12.0, sent) is None  # ArduSub keeps the last
    assert foreign_channel((1500,) * 8, 10.05, sent) == (4, 1500, 1550)  # another pilot's neutral sticks
    assert foreign_channel((1500, 1500, 1500, 1500, 1700, 1500, 0, 65535), 20.0, []) == (5, 1700, 1500)  # not sending
    assert foreign_channel((1500,) * 6 + (0, 0), 20.0, []) is None
    # a stamp mapped early (a SITL clock behind the wall): the newest value sent, before the sample arrived, is expected
    c = (1500, 1500, 1293, 1500, 1500, 1500, 1500, 1500)
    sent = [(10.0 + 0.02 * k, (1500, 1500, 1319 - k, 1500, 1500, 1500, 1500, 1500)) for k in range(27)]
    assert foreign_channel(c, 10.2, sent, 0.5) == (3, 1293, 1309)
    assert foreign_channel(c, 10.2, sent, 0.5, received=10.55) is None
    # channel 7 (the bridge's marker, checked apart) skipped where the caller masks it
    assert foreign_channel((1500,) * 6 + (65535, 1500), 20.0, [(19.9, (1500,) * 6 + (65535, 1500))], 0.5) is None


def test_manual_control_round_trips_to_the_channels_arduSub_sets():
    pwm = (1500, 1500, 1500, 1580, 1650, 1400, 1500, 1500)
    for gain in (0.5, 1.0):
        x, y, z, r = manual_control_for(pwm, gain)
        assert manual_control_channels(x, y, z, r, gain) == pwm
    assert manual_control_for((1500,) * 3 + (1900,) * 3 + (1500,) * 2, 0.5)[0] == 1000  # JS_GAIN 0.5 reaches 1700 at most


def test_low_rates_and_percentiles():
    times = {"ATTITUDE": [10.0 + i / 50 for i in range(100)], "LOCAL_POSITION_NED": [10.0 + i / 3 for i in range(6)]}
    low = low_rates(times, 12.0, {"ATTITUDE": 50.0, "LOCAL_POSITION_NED": 50.0})
    assert list(low) == ["LOCAL_POSITION_NED"] and low["LOCAL_POSITION_NED"] == pytest.approx(3.0)
    assert percentiles([]) is None
    assert percentiles(range(1, 101)) == {"p50": 50.0, "p99": 99.0}


def test_config_names_file_key_and_range(tmp_path):
    base = (ROOT / "configs/bridge.toml").read_text().replace('vehicle = "vehicles/', f'vehicle = "{ROOT}/configs/vehicles/')
    assert load_bridge(ROOT / "configs/bridge.toml").on_exit == "disarm"
    cases = ((('on_stale = "disarm"', 'on_stale = "FLY"'), "[bridge] on_stale: must be disarm, hold_neutral or an ArduSub mode"),
             (("stale_action_after_s = 1.0", "stale_action_after_s = -1"),
              "[bridge] stale_action_after_s: must be a finite number in [0, 60]"),
             (('mode = "MANUAL"', 'mode = "MANUAL"\nrelease_after_s = 1.0'), "[bridge] release_after_s: no longer used"))
    for edit, want in cases:
        p = tmp_path / "b.toml"
        p.write_text(base.replace(*edit))
        with pytest.raises(ConfigError) as e:
            load_bridge(p)
        assert str(p) in str(e.value) and want in str(e.value), str(e.value)


# ---------------------------------------------------------------- through the face


@pytest.mark.parametrize("command,action", [("rc", "disarm"), ("manual", "SURFACE")])
def test_daemon_killed_neutral_then_action_then_no_pilot_input(make_chain, command, action):
    c = make_chain(face_params=("FS_PILOT_TIMEOUT=1",), bridge={"bridge.command": f'"{command}"', "bridge.on_stale": f'"{action}"',
                                                                "bridge.stale_action_after_s": "1.0"})
    link = c.open_link()
    c.arm_and_drive()
    t_kill = time.monotonic()
    c.daemon.proc.kill()
    # bridge/status: the controller unknown once its status is a few periods old (it said ACTIVE 4.4 s on the real SITL)
    t_unknown = wait_for(lambda: next((t for t, s in c.bridge_status if t > t_kill and s["controller_mode"] is None), None), 3,
                         "controller_mode unknown in bridge/status")
    assert t_unknown - t_kill < 1.2, t_unknown - t_kill
    # neutral sticks at once (commands stale after 0.3 s)
    t_neutral = wait_for(lambda: next((t for t, m in link.of("RC_CHANNELS", t_kill) if sticks(m) == NEUTRAL_STICKS), None), 3,
                         "neutral channels")
    assert t_neutral - t_kill < 0.3 + 0.2
    # then, 1 s later, the action, confirmed by COMMAND_ACK
    if action == "disarm":
        t_act = wait_for(lambda: next((t for t, s in c.bridge_status if t > t_kill and not s["vehicle_armed"]), None), 5, "disarmed")
    else:
        t_act = wait_for(lambda: next((t for t, s in c.bridge_status if t > t_kill and s["vehicle_mode_name"] == action), None), 5,
                         f"mode {action}")
    assert 0.3 + 1.0 - 0.1 < t_act - t_kill < 0.3 + 1.0 + 0.6
    want = "disarm: accepted" if action == "disarm" else f"mode {action}: accepted"
    b = wait_for(lambda: c.b()["failsafe"] and want in c.b()["failsafe"] and c.b(), 3, "the action in status")
    assert "commands stale" in b["failsafe"] and b["pilot_input"] == "silent"
    hb = link.of("HEARTBEAT", t_act + 0.1)
    if action == "disarm":
        assert not any(armed(m) for _, m in hb)
    else:
        assert all(m.custom_mode == 9 for _, m in hb)
    # and no pilot input after that: the face's own pilot-input failsafe fires 1 s (FS_PILOT_TIMEOUT) after the last
    t_fs = wait_for(lambda: next((t for t, x in link.texts(t_kill) if "Lost manual control" in x), None), 4, "Lost manual control")
    assert t_fs - t_act < 1.0 + 0.5
    print(f"\n[{command}, {action}] daemon SIGKILL: controller unknown after {t_unknown - t_kill:.2f} s, "
          f"neutral after {t_neutral - t_kill:.2f} s, {action} (ACK) after "
          f"{t_act - t_kill:.2f} s, face 'Lost manual control' {t_fs - t_act:.2f} s later (no pilot input)")


def test_bridge_sigterm_neutral_then_disarm(make_chain):
    c = make_chain()
    link = c.open_link()
    c.arm_and_drive()
    t_term = time.monotonic()
    c.bridge.proc.terminate()
    t_neutral = wait_for(lambda: next((t for t, m in link.of("RC_CHANNELS", t_term) if sticks(m) == NEUTRAL_STICKS), None), 2,
                         "neutral channels")
    t_disarm = wait_for(lambda: next((t for t, x in link.texts(t_term) if "Disarming motors" in x), None), 4, "the disarm")
    assert t_neutral < t_disarm < t_term + 1.0
    # neutral from the first neutral sample on: the last command is never left applied
    assert all(sticks(m) == NEUTRAL_STICKS for _, m in link.of("RC_CHANNELS", t_neutral))
    assert c.bridge.proc.wait(5) == 0
    assert time.monotonic() - t_term < 3.5
    print(f"\nbridge SIGTERM: neutral after {t_neutral - t_term:.2f} s, disarmed after {t_disarm - t_term:.2f} s")


def test_bridge_sigkill_arduSub_pilot_failsafe_disarms(make_chain):
    c = make_chain(face_params=("FS_PILOT_TIMEOUT=1",))
    link = c.open_link()
    c.arm_and_drive()
    t_kill = time.monotonic()
    c.bridge.proc.kill()
    t_fs = wait_for(lambda: next((t for t, x in link.texts(t_kill) if "Lost manual control" in x), None), 4, "Lost manual control")
    assert 1.0 - 0.1 < t_fs - t_kill < 1.0 + 0.5
    wait_for(lambda: any(not armed(m) for _, m in link.of("HEARTBEAT", t_fs)), 3, "the vehicle disarmed")
    # until then ArduSub kept the last command (RC_OVERRIDE_TIME does not make it neutral)
    kept = [m for t, m in link.of("RC_CHANNELS", t_kill + 0.1) if t < t_fs - 0.05]
    assert kept and all(off_neutral(m) for m in kept)
    print(f"\nbridge SIGKILL: last command kept {t_fs - t_kill:.2f} s, then ArduSub's pilot-input failsafe disarmed")


def test_reboot_telemetry_asked_again(make_chain):
    c = make_chain()
    link = c.open_link()
    wait_for(lambda: min(c.b()["rates_hz"].values()) > 40, 10, "telemetry at 50 Hz")
    time.sleep(1.0)  # the vehicle has been up long enough for time_boot_ms to go back visibly (a fixed pre-condition)
    t0 = time.monotonic()
    link.send("command_long", 1, 1, link.mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0)
    wait_for(lambda: any(t > t0 and any("requested (the vehicle rebooted" in e or "heartbeat back" in e for e in s["events"])
                         for t, s in c.bridge_status), 15, "the bridge to notice the reboot")
    t_back, _ = wait_for(lambda: next(((t, s) for t, s in c.bridge_status if t > t0 + 2.5 and min(s["rates_hz"].values()) > 40), None),
                         15, "telemetry back at the asked rate")
    print(f"\nreboot: telemetry back at 50 Hz {t_back - t0:.1f} s after the reboot command")
    n = len(c.status)
    wait_for(lambda: any(s.get("nav_rate_hz", 0) > 40 for _, s in c.status[n:]), 10, "nav at the daemon at 50 Hz")


def test_companion_heartbeat_is_ignored(make_chain):
    c = make_chain(face_params=("SIM_COMPANION=1",))
    link = c.open_link()
    assert c.cli("arm").returncode == 0
    t0 = time.monotonic()
    wait_for(lambda: len([1 for t, m in link.msgs if t > t0 and m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 100]) >= 3,
             10, "companion heartbeats")
    time.sleep(0.5)  # status samples spanning the companion's heartbeats
    seen = [s for t, s in c.bridge_status if t > t0]
    assert len(seen) >= 4 and all(s["vehicle_armed"] and s["vehicle_mode"] == 19 and s["vehicle_mode_name"] == "MANUAL" for s in seen)


def test_second_gcs_manual_control_is_another_pilot(make_chain):
    c = make_chain()
    c.open_link(sysid=255)  # a second GCS (QGroundControl with a joystick), MAV_GCS_SYSID too
    # while the bridge sends nothing, any stick off neutral is someone else's
    assert c.b()["pilot_input"] == "silent" and c.b()["other_pilot"] is None
    t0 = time.monotonic()
    c.link.manual = (500, 0, 500, 0, 25.0)  # half forward: channel 5 at 1600 (JS_GAIN 0.5)
    t_seen, s = wait_for(lambda: next(((t, s) for t, s in c.bridge_status if t > t0 and s["other_pilot"]), None), 3, "other_pilot")
    assert t_seen - t0 < 0.5 and "channel 5 at 1600 us, this bridge sends nothing" in s["other_pilot"], s["other_pilot"]
    c.link.manual = (0, 0, 500, 0, 25.0)  # centred, then gone: ArduSub keeps neutral
    time.sleep(0.2)
    c.link.manual = None
    wait_for(lambda: c.b()["other_pilot"] is None, 3, "other_pilot cleared")
    c.arm_and_drive()
    assert c.b()["other_pilot"] is None
    t0 = time.monotonic()
    c.link.manual = (0, 0, 500, 0, 25.0)  # sticks centred, at 25 Hz: it would fight the controller's commands
    t_seen, s = wait_for(lambda: next(((t, s) for t, s in c.bridge_status if t > t0 and s["other_pilot"]), None), 3,
                         "other_pilot in bridge/status")
    assert t_seen - t0 < 0.5, t_seen - t0
    assert "another GCS" in s["other_pilot"] and "at 1500 us" in s["other_pilot"], s["other_pilot"]
    assert any("other pilot" in e for e in s["events"])
    print(f"\nsecond GCS MANUAL_CONTROL: other_pilot after {t_seen - t0:.2f} s: {s['other_pilot']}")
    c.link.manual = None
    wait_for(lambda: c.b()["other_pilot"] is None, 3, "other_pilot cleared")


def test_an_arm_by_another_gcs_is_left_alone_while_phtrack_is_idle(make_chain):
    """Issue 22: the controller in STANDBY, another GCS's GUIDED arm was disarmed by the bridge 0.24 s later on the
    real SITL. The bridge disarms only what it armed, and only when its controller asks. FS_PILOT_INPUT 0: nobody sends
    pilot input here, and ArduSub's own pilot-input failsafe must not be what disarms the vehicle."""
    c = make_chain(face_params=("FS_PILOT_INPUT=0",))
    link = c.open_link(sysid=255)  # QGroundControl beside phtrack (MAV_GCS_SYSID, as the bridge)
    mav = link.mav
    assert c.status[-1][1]["mode"] == "STANDBY"

    def armed_by_the_other_gcs(mode: str) -> float:
        assert link.command(mav.MAV_CMD_DO_SET_MODE, 1, MODES[mode])[1] == mav.MAV_RESULT_ACCEPTED
        t_arm, result = link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert result == mav.MAV_RESULT_ACCEPTED
        wait_for(lambda: any(t > t_arm and s["vehicle_armed"] for t, s in c.bridge_status), 3, "the bridge to see it armed")
        time.sleep(3.0)  # an observation window: nothing may disarm it (the bridge did at 0.24 s)
        hb = link.of("HEARTBEAT", t_arm + 0.05)
        assert len(hb) >= 2 and all(armed(m) and m.custom_mode == MODES[mode] for _, m in hb), [(armed(m), m.custom_mode) for _, m in hb]
        assert not any("disarming" in e for t, s in c.bridge_status if t > t_arm for e in s["events"])
        assert c.b()["vehicle_armed"] and c.b()["controller_mode"] == "STANDBY"
        return t_arm

    armed_by_the_other_gcs("GUIDED")
    assert link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)[1] == mav.MAV_RESULT_ACCEPTED
    # the operator's arm makes the vehicle phtrack's (MANUAL), and the controller's disarm disarms it
    r = c.cli("arm")
    assert r.returncode == 0, r.stdout + r.stderr
    assert c.b()["vehicle_armed"] and c.b()["vehicle_mode_name"] == "MANUAL"
    r = c.cli("disarm")
    assert r.returncode == 0, r.stdout + r.stderr
    wait_for(lambda: not c.b()["vehicle_armed"], 5, "the vehicle disarmed at the controller's request")
    # idle again: another GCS's arm (MANUAL this time) is still theirs
    armed_by_the_other_gcs("MANUAL")


def test_a_centred_pilot_is_seen_for_as_long_as_it_sends(make_chain):
    """Issue 22: a centred 25 Hz MANUAL_CONTROL beside the driving controller was seen after 0.21 s on the real SITL and
    forgotten 1.0 s later, while it went on for 10 s (the bridge, silent for the other pilot, then expected neutral:
    what a centred joystick gives)."""
    c = make_chain()
    link = c.open_link(sysid=255)
    c.arm_and_drive()
    t0 = time.monotonic()
    link.manual = (0, 0, 500, 0, 25.0)
    t_seen, s = wait_for(lambda: next(((t, s) for t, s in c.bridge_status if t > t0 and s["other_pilot"]), None), 3, "other_pilot")
    assert t_seen - t0 < 0.3, t_seen - t0
    time.sleep(5.0)  # an observation window: the pilot goes on sending, centred
    t_off = time.monotonic()
    link.manual = None
    during = [s for t, s in c.bridge_status if t_seen <= t <= t_off]
    gaps = [s["t"] for s in during if not s["other_pilot"]]
    assert len(during) >= 10 and not gaps, f"other_pilot cleared while the pilot was there, at {gaps}"
    assert c.status[-1][1]["mode"] == "FAILSAFE" and "another pilot" in c.status[-1][1]["reason"]
    t_gone = wait_for(lambda: next((t for t, s in c.bridge_status if t > t_off and not s["other_pilot"]), None), 3,
                      "other_pilot cleared once the pilot is gone")
    print(f"\ncentred MANUAL_CONTROL at 25 Hz: other_pilot after {t_seen - t0:.2f} s, kept {t_off - t_seen:.1f} s while it "
          f"was sent, cleared {t_gone - t_off:.2f} s after the last one: {s['other_pilot']}")


def test_after_a_forced_reboot_while_holding_an_arm_re_arms_and_the_controller_holds_again(make_chain):
    """Issue 22: a forced reboot while holding (ArduSub refuses an unforced one while armed) left the daemon in FAILSAFE
    for good on the real SITL. The bridge reconnects and asks for telemetry again; once nav is back (the EKF origin 2 s
    after boot here, ~40 s on the SITL) the daemon's FAILSAFE is the vehicle's (disarmed), and `setpoint arm` makes the
    bridge re-arm it in MANUAL and the controller hold again."""
    c = make_chain(face_params=("SIM_EKF_ORIGIN_S=2",))
    link = c.open_link(sysid=254)  # another GCS: ArduPilot takes commands from any
    mav = link.mav
    r = c.cli("arm")
    assert r.returncode == 0, r.stdout + r.stderr
    wait_for(lambda: c.status[-1][1]["mode"] == "HOLD" and c.b()["vehicle_armed"], 5, "holding, armed")
    assert link.command(mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)[1] == mav.MAV_RESULT_FAILED  # refused while armed
    t0 = time.time()
    assert link.command(mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1, 0, 0, 0, 0, 20190226)[1] == mav.MAV_RESULT_ACCEPTED
    fs = wait_for(lambda: first(c.status, lambda s: s["mode"] == "FAILSAFE", t0), 5, "the daemon in FAILSAFE")
    back = wait_for(lambda: first(c.bridge_status, lambda s: s["vehicle_alive"] and not s["vehicle_armed"]
                                  and any("rebooted" in e or "heartbeat back" in e for e in s["events"]), t0), 15,
                    "the bridge reconnected to the rebooted vehicle")
    assert not back["armed_by_phtrack"]
    nav = wait_for(lambda: first(c.status, lambda s: s["nav_rate_hz"] > 40, back["t"] + 2.0), 15, "nav back at 50 Hz")
    ready = wait_for(lambda: first(c.status, lambda s: s["mode"] == "FAILSAFE" and "disarmed" in s["reason"], nav["t"]), 5,
                     "the daemon's FAILSAFE the vehicle's: disarmed")
    t_arm = time.time()
    r = c.cli("arm")
    assert r.returncode == 0 and "-> HOLD" in r.stdout, r.stdout + r.stderr
    hold = wait_for(lambda: first(c.status, lambda s: s["mode"] == "HOLD", t_arm), 5, "the controller holding again")
    b = wait_for(lambda: first(c.bridge_status, lambda s: s["vehicle_armed"] and s["vehicle_mode_name"] == "MANUAL", t_arm), 5,
                 "the vehicle re-armed in MANUAL")
    wait_for(lambda: c.b()["armed_by_phtrack"], 3, "armed by phtrack in bridge/status")
    time.sleep(2.0)  # an observation window: it stays held and armed
    assert c.status[-1][1]["mode"] == "HOLD" and c.b()["vehicle_armed"], (c.status[-1][1]["reason"], c.b()["events"])
    print(f"\nforced reboot while holding: daemon FAILSAFE after {fs['t'] - fs['since_s'] - t0:.2f} s ({fs['reason']}); bridge "
          f"back {back['t'] - t0:.2f} s; nav at 50 Hz {nav['t'] - t0:.2f} s; FAILSAFE '{ready['reason']}' "
          f"{ready['t'] - t0:.2f} s; arm -> HOLD {hold['t'] - t_arm:.2f} s after the arm, vehicle armed in MANUAL "
          f"{b['t'] - t_arm:.2f} s")


class Runaway:
    """Bridge and face (ArduSub SITL's vehicle in 4 DOF, configs/sim.ardusub_sitl_4dof.toml: it floats at the surface;
    started at 5 m depth), and this test as the controller: it publishes the controller's status (phtrack/<v>/status,
    5 Hz) and commands (cmd/rc, 50 Hz, neutral) over Zenoh, and asks bridge/control as the daemon does."""

    def __init__(self, tmp_path, name):
        self.keys = bus.Keys(name)
        self.bp, self.mp, self.mp2 = free_port(), free_port(), free_port()
        sim_cfg = configure(ROOT / "configs/sim.ardusub_sitl_4dof.toml", tmp_path, name, free_port(), (free_port(),),
                            **{"sim.start": "[0.0, 0.0, 5.0, 0.0]", "disturbance.current_on_s": "1e6"})
        self.plant = Process(["sim", "--mavlink", f"tcpin:127.0.0.1:{self.mp}", "--mavlink", f"tcpin:127.0.0.1:{self.mp2}",
                              "--config", str(sim_cfg)])
        bridge_cfg = configure(ROOT / "configs/bridge.bluerov2_4dof.toml", tmp_path, name, self.bp, (free_port(),))
        self.bridge = Process(["bridge", "--mavlink", f"tcp:127.0.0.1:{self.mp}", "--config", str(bridge_cfg)])
        self.session = open_session(ZenohConfig(listen=(), connect=(f"tcp/127.0.0.1:{self.bp}",), config_file=None))
        self.bridge_status: list = []
        self.session.declare_subscriber(self.keys.bridge_status, lambda s: self.bridge_status.append(
            (time.monotonic(), bus.decode_map(s.payload.to_bytes()))))
        self.pub_status = self.session.declare_publisher(self.keys.status)
        self.pub_rc = self.session.declare_publisher(self.keys.cmd_rc)
        self.seq = 0
        self.mode, self.reason, self.safe_action = "HOLD", "armed: holding position", None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        self.link = None
        wait_for(lambda: self.bridge_status and self.bridge_status[-1][1]["vehicle_alive"], 60, "the bridge and the face")
        self.link = Link(self.mp2, 254)
        wait_for(lambda: self.link.of("HEARTBEAT"), 10, "the face's heartbeat on its second link")
        self.link.ask(self.link.mav.MAVLINK_MSG_ID_RC_CHANNELS, 50.0)
        self.link.ask(self.link.mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20.0)

    def _env(self):
        self.seq += 1
        return bus.Envelope("runaway-test", self.seq, time.time())

    def _run(self):
        k = 0
        while not self.stop.is_set():
            mode = self.mode
            self.pub_rc.put(bus.encode_rc(self._env(), (1500,) * 8, mode))
            if k % 10 == 0:
                e = self._env()
                self.pub_status.put(bus.pack({**bus.envelope(e.src, e.seq, e.t), "mode": mode, "reason": self.reason,
                                              "safe_action": self.safe_action if mode == "FAILSAFE" else None}))
            k += 1
            time.sleep(0.02)

    def set(self, mode, reason, safe_action=None):
        self.mode, self.reason, self.safe_action = mode, reason, safe_action

    def arm(self):
        e = self._env()
        replies = list(self.session.get(self.keys.bridge_control, payload=bus.pack({**bus.envelope(e.src, e.seq, e.t), "cmd": "arm"}),
                                        timeout=8.0))
        m = bus.decode_map(replies[0].ok.payload.to_bytes())
        assert m["ok"], m
        return m

    def b(self):
        return self.bridge_status[-1][1]

    def mode_seen(self, name, since):
        """The first bridge status from `since` with the vehicle in mode `name`, by the vehicle's own heartbeat too."""
        _, s = wait_for(lambda: next(((t, s) for t, s in self.bridge_status if t > since and s["vehicle_mode_name"] == name), None),
                        3, f"the vehicle in {name}")
        wait_for(lambda: any(m.custom_mode == MODES[name] for _, m in self.link.of("HEARTBEAT", since)), 3, f"{name} in its heartbeat")
        return s

    def depth(self, since=0.0):
        """[(t, D)] from LOCAL_POSITION_NED on the second link."""
        return [(t, m.z) for t, m in self.link.of("LOCAL_POSITION_NED", since)]

    def events_since(self, since, text):
        return [ln for ln in list(self.bridge.lines) if text in ln and log_time(ln) >= since]

    def close(self):
        self.stop.set()
        self.thread.join(2)
        if self.link is not None:
            self.link.close()
        for p in (self.bridge, self.plant):
            p.stop()
        self.session.close()


@pytest.fixture
def runaway(tmp_path, request):
    r = Runaway(tmp_path, f"r{abs(hash(request.node.name)) % 10**7}")
    yield r
    r.close()


def test_a_runaway_safe_action_hold_surface_or_neutral_through_the_bridge(runaway):
    """The controller's runaway monitor (issue 22) goes FAILSAFE "runaway: ..." with status safe_action: "hold" puts ArduSub
    in ALT_HOLD at once (its depth hold), "surface" in SURFACE (it climbs, and at the surface ArduSub goes on to ALT_HOLD
    itself), each once per runaway and acknowledged; the controller armed again (HOLD) puts it back in MANUAL; "neutral"
    is neutral sticks, then on_stale (disarm) after stale_action_after_s (1 s)."""
    r = runaway
    r.arm()
    r.mode_seen("MANUAL", time.monotonic() - 1.0)
    wait_for(lambda: r.b()["vehicle_armed"] and r.b()["armed_by_phtrack"], 3, "armed by phtrack in bridge/status")
    wait_for(lambda: r.depth(time.monotonic() - 0.3), 5, "depth on the second link")
    figures = []
    for action, mode in (("hold", "ALT_HOLD"), ("surface", "SURFACE")):
        t0, w0 = time.monotonic(), time.time()
        r.set("FAILSAFE", "runaway: saturated for 3 s without a break", action)
        r.mode_seen(mode, t0)
        t_mode = next(t for t, st in r.bridge_status if t > t0 and st["vehicle_mode_name"] == mode)
        assert t_mode - t0 < 0.6, t_mode - t0  # a status period (0.2 s) and the ACK
        want = f"safe action {action}: mode {mode}: accepted (COMMAND_ACK)"
        wait_for(lambda: r.events_since(w0, want), 2, "the action's event")
        assert want in (r.b()["failsafe"] or "")
        d0 = r.depth(t_mode)[0][1]
        if action == "hold":
            time.sleep(2.0)  # FAILSAFE goes on: the action stays taken once, and ALT_HOLD holds the depth
            d = [z for _, z in r.depth(t_mode + 0.5)]
            assert d and max(abs(z - d0) for z in d) < 0.1, (d0, min(d), max(d))
            figures.append(f"hold: ALT_HOLD after {t_mode - t0:.2f} s, depth within {max(abs(z - d0) for z in d) * 100:.1f} cm "
                           f"of {d0:.2f} m over 1.5 s")
        else:  # it climbs, and ArduSub goes on to ALT_HOLD at the surface by itself
            t_top, _ = wait_for(lambda: next(((t, z) for t, z in r.depth(t_mode) if z < 0.1), None), 15, "the vehicle at the surface")
            r.mode_seen("ALT_HOLD", t_top - 0.1)
            figures.append(f"surface: SURFACE after {t_mode - t0:.2f} s, from {d0:.2f} m to the surface in {t_top - t_mode:.1f} s, "
                           "then ALT_HOLD (ArduSub's SURFACE_COMPLETE)")
        assert len(r.events_since(w0, "safe action")) == 1, r.events_since(w0, "safe action")
        assert r.b()["vehicle_armed"]  # neutral sticks keep ArduSub's pilot-input failsafe quiet
        # the controller armed again: by the operator's arm through the bridge (surface) or the controller's HOLD seen (hold)
        t1 = time.monotonic()
        if action == "surface":
            r.arm()
        r.set("HOLD", "armed: holding position")
        r.mode_seen("MANUAL", t1)
        t_back = next(t for t, st in r.bridge_status if t > t1 and st["vehicle_mode_name"] == "MANUAL")
        figures[-1] += f", MANUAL {t_back - t1:.2f} s after HOLD"
    t0 = time.monotonic()
    r.set("FAILSAFE", "runaway: 1.2 m from the goal, 1.0 m farther than its closest for 1 s", "neutral")
    t_neutral = wait_for(lambda: next((t for t, m in r.link.of("RC_CHANNELS", t0) if sticks(m) == NEUTRAL_STICKS), None), 3,
                         "neutral sticks")
    t_off = wait_for(lambda: next((t for t, s in r.bridge_status if t > t0 and not s["vehicle_armed"]), None), 5, "disarmed (on_stale)")
    assert 1.0 - 0.1 < t_off - t0 < 1.0 + 0.8, t_off - t0
    assert "controller runaway: safe action neutral: disarm: accepted" in r.b()["failsafe"], r.b()["failsafe"]
    figures.append(f"neutral: neutral sticks after {t_neutral - t0:.2f} s, disarmed (on_stale) after {t_off - t0:.2f} s")
    print("\nrunaway safe actions through the bridge: " + "; ".join(figures))


def test_telemetry_below_the_asked_rate_is_asked_again(make_chain):
    # no LOCAL_POSITION_NED for the first 3 s after boot (no EKF origin): the rate over 2 s is below 80 % of 50 Hz
    c = make_chain(face_params=("SIM_EKF_ORIGIN_S=3",))
    wait_for(lambda: any("below 80 % of 50 Hz" in ln for ln in c.bridge.lines), 10, "a re-request for the slow stream")
    asks = [ln for ln in c.bridge.lines if "telemetry requested" in ln]
    assert "(connected)" in asks[0] and "LOCAL_POSITION_NED at" in asks[1], asks
    stamps = [time.mktime(time.strptime(ln[:19], "%Y-%m-%d %H:%M:%S")) + float("0." + ln[20:23]) for ln in asks]
    assert all(b - a >= 2.4 for a, b in zip(stamps, stamps[1:])), asks  # rate-limited
    wait_for(lambda: min(c.b()["rates_hz"].values()) > 40, 10, "both streams at the asked rate")


# ---------------------------------------------------------------- a firmware without SET_MESSAGE_INTERVAL; heartbeat lost

HB_TIMEOUT_S = 1.5  # the bridge's heartbeat_timeout_s here (shipped: 3 s); the vehicle's HEARTBEAT is 1 Hz
RC_HZ = 25  # rc_channels_hz below telemetry_hz (50): each stream asked at its own rate, not MAV_DATA_STREAM_ALL at one
NAV_TIMEOUT_S = tomllib.loads((ROOT / "configs/controller.bluerov2.toml").read_text())["watchdog"]["nav_timeout_s"]


def log_time(line: str) -> float:
    """The wall time of a phtrack log line ("2026-12-15 05:37:01,123 ...", local time)."""
    return time.mktime(time.strptime(line[:19], "%Y-%m-%d %H:%M:%S")) + int(line[20:23]) / 1000.0


def logged(proc: Process, text: str, since: float = -math.inf) -> tuple[float, str] | None:
    """(wall time, line) of the first log line of proc with text, at or after since (wall time), or None."""
    return next(((t, ln) for ln in list(proc.lines) if text in ln and ln[:2] == "20" for t in [log_time(ln)] if t >= since - 0.001),
                None)


def first(samples: list, pred, since: float = -math.inf):
    """The first status message (bus time "t" >= since) for which pred holds, or None."""
    return next((s for _, s in list(samples) if s["t"] >= since and pred(s)), None)


@pytest.fixture(scope="module")
def old_firmware(tmp_path_factory):
    """One chain for the two tests below (the processes reused): the face answers MAV_CMD_SET_MESSAGE_INTERVAL with
    MAV_RESULT_UNSUPPORTED, as a firmware without the command does (GCS_Common.cpp handle_command_int_packet's default)."""
    c = Chain(tmp_path_factory.mktemp("old_firmware"), f"bo{os.getpid() % 10**6}", face_params=("SIM_MSG_INTERVAL=3",),
              bridge={"bridge.rc_channels_hz": f"{RC_HZ:.1f}", "bridge.heartbeat_timeout_s": f"{HB_TIMEOUT_S}"})
    yield c
    c.close()


def tracking(c: Chain) -> dict:
    """The daemon ACTIVE on a goto 3 m north (armed first if it is not)."""
    if c.status[-1][1]["mode"] != "ACTIVE":
        if c.status[-1][1]["mode"] == "STANDBY":
            r = c.cli("arm")
            assert r.returncode == 0, r.stdout + r.stderr
        r = c.cli("goto", "3", "0", "0")
        assert r.returncode == 0, r.stdout + r.stderr
    return wait_for(lambda: c.status[-1][1]["mode"] == "ACTIVE" and c.status[-1][1], 5, "the daemon ACTIVE")


def test_set_message_interval_refused_falls_back_to_request_data_stream_at_the_asked_rates(old_firmware):
    c = old_firmware
    t_refused, _ = wait_for(lambda: logged(c.bridge, "SET_MESSAGE_INTERVAL refused (result 3): falling back to REQUEST_DATA_STREAM"),
                               5, "the bridge's fallback event")
    asks = [ln for ln in c.bridge.lines if "telemetry requested" in ln]
    assert "(connected)" in asks[0] and "REQUEST_DATA_STREAM" not in asks[0], asks
    assert ("(SET_MESSAGE_INTERVAL refused, result 3)" in asks[1] and f"(REQUEST_DATA_STREAM, SET_MESSAGE_INTERVAL refused: "
            f"EXTRA1 at 50 Hz, POSITION at 50 Hz, RC_CHANNELS at {RC_HZ} Hz)" in asks[1]), asks
    # the rates REQUEST_DATA_STREAM gives (ArduPilot: every 1000 // rate ms, 20 and 40 ms), as the bridge received them
    # over its 2 s window, in the first status whose window starts after the fallback request (not waited for)
    t_asked = log_time(asks[1])
    b = wait_for(lambda: first(c.bridge_status, lambda s: True, t_asked + 2.05), 10, "a bridge status 2 s after the fallback")
    r = b["rates_hz"]
    assert abs(r["ATTITUDE"] - 50) <= 1.5 and abs(r["LOCAL_POSITION_NED"] - 50) <= 1.5 and abs(r["RC_CHANNELS"] - RC_HZ) <= 1, r
    # the daemon: nav at 50 Hz, and it tracks a goto on it
    st = tracking(c)
    assert st["nav_rate_hz"] > 45, st["nav_rate_hz"]
    n0 = st["eta"][0]
    wait_for(lambda: c.status[-1][1]["eta"][0] > n0 + 0.3, 10, "the vehicle moving north towards the goal")
    errs = [math.hypot(*s["tracking_error"][:2]) for t, s in list(c.status) if s["t"] > st["t"] and s["tracking_error"]]
    assert errs and max(errs) < 0.08, max(errs)
    print(f"\nSET_MESSAGE_INTERVAL refused (UNSUPPORTED): REQUEST_DATA_STREAM {t_asked - t_refused:.3f} s after the refusal; "
          f"received ATTITUDE {r['ATTITUDE']:.1f} Hz, LOCAL_POSITION_NED {r['LOCAL_POSITION_NED']:.1f} Hz, RC_CHANNELS "
          f"{r['RC_CHANNELS']:.1f} Hz; daemon nav {st['nav_rate_hz']:.1f} Hz, tracking error max {max(errs) * 1000:.1f} mm")


def test_vehicle_heartbeat_lost_failsafe_in_nav_timeout_then_reconnected_and_telemetry_asked_again(old_firmware):
    c = old_firmware
    tracking(c)
    bridge_pid = c.bridge.proc.pid
    # 1. the vehicle silent, the link up (a hung autopilot, a stalled link): SIGSTOP the face
    t_stop = time.time()
    os.kill(c.plant.proc.pid, signal.SIGSTOP)
    try:
        fs = wait_for(lambda: first(c.status, lambda s: s["mode"] == "FAILSAFE", t_stop), 3, "the daemon in FAILSAFE")
        lost = wait_for(lambda: first(c.bridge_status, lambda s: not s["vehicle_alive"], t_stop), HB_TIMEOUT_S + 2,
                        "the bridge to say the heartbeat was lost")
    finally:
        os.kill(c.plant.proc.pid, signal.SIGCONT)
    t_cont = time.time()
    fs_after = fs["t"] - fs["since_s"] - t_stop  # the transition's own time, not when this test saw it
    assert fs["reason"] == "navigation stale" and NAV_TIMEOUT_S - 0.05 < fs_after < NAV_TIMEOUT_S + 0.1, (fs["reason"], fs_after)
    assert any("vehicle heartbeat lost" in e for e in lost["events"]), lost["events"]
    assert lost["t"] - t_stop < HB_TIMEOUT_S + 0.3
    # back: telemetry asked again (still through REQUEST_DATA_STREAM), nav fresh at the daemon, and, the vehicle still armed
    # in MANUAL (FS_PILOT_TIMEOUT, 3 s, did not pass), the daemon holds again by itself
    t_ask, ask = wait_for(lambda: logged(c.bridge, "telemetry requested (vehicle heartbeat back after", t_stop), 3, "telemetry asked again")
    assert "(REQUEST_DATA_STREAM, SET_MESSAGE_INTERVAL refused" in ask, ask
    nav = wait_for(lambda: first(c.status, lambda s: s["nav_last_ms"] < 50, t_cont), 3, "nav fresh at the daemon")
    hold = wait_for(lambda: first(c.status, lambda s: s["mode"] == "HOLD", t_cont), 3, "the daemon out of FAILSAFE")
    assert hold["reason"] == "navigation fresh again: holding position", hold["reason"]
    assert nav["t"] - t_cont < 0.5 and hold["t"] - hold["since_s"] - t_cont < 2.0  # 0.02-0.15 s, 0.9-1.0 s measured
    print(f"\nface SIGSTOP: daemon FAILSAFE after {fs_after:.3f} s (nav timeout {NAV_TIMEOUT_S:g} s), bridge: heartbeat lost "
          f"after {lost['t'] - t_stop:.2f} s (timeout {HB_TIMEOUT_S:g} s); SIGCONT: telemetry asked again after "
          f"{t_ask - t_cont:.3f} s, nav fresh at the daemon after {nav['t'] - t_cont:.3f} s, HOLD after "
          f"{hold['t'] - hold['since_s'] - t_cont:.2f} s")

    # 2. the vehicle power-cycled: the face killed, a new one on the same port (a new TCP connection to dial; its stream
    # rates back at ArduSub's defaults, ATTITUDE 10 Hz, LOCAL_POSITION_NED 3 Hz: 50 Hz nav only if the bridge asks again)
    t_kill = time.time()
    c.plant.proc.kill()
    c.plant.proc.wait()
    fs = wait_for(lambda: first(c.status, lambda s: s["mode"] == "FAILSAFE", t_kill), 3, "the daemon in FAILSAFE")
    fs_after_kill = fs["t"] - fs["since_s"] - t_kill
    assert fs["reason"] == "navigation stale" and NAV_TIMEOUT_S - 0.05 < fs_after_kill < NAV_TIMEOUT_S + 0.1, (fs["reason"], fs_after_kill)
    c.new_plant()
    t_up, _ = wait_for(lambda: logged(c.plant, "ArduSub face on"), 20, "the new face listening")
    t_ask, ask = wait_for(lambda: logged(c.bridge, "telemetry requested (", t_kill), 10, "telemetry asked again")
    assert "heartbeat back" in ask or "rebooted" in ask, ask
    assert "(REQUEST_DATA_STREAM, SET_MESSAGE_INTERVAL refused" in ask, ask
    nav = wait_for(lambda: first(c.status, lambda s: s["nav_last_ms"] < 50, t_up), 5, "nav fresh at the daemon")
    fast = wait_for(lambda: first(c.status, lambda s: s["nav_rate_hz"] > 45, t_up), 5, "nav at 50 Hz at the daemon")
    assert c.bridge.proc.poll() is None and c.bridge.proc.pid == bridge_pid  # the same bridge, reconnected by itself
    assert nav["t"] - t_up < 2.5 and fast["t"] - t_up < 4.5  # 1.1-1.3 s, 2.1-2.3 s measured (pymavlink redials 1 s apart)
    said_lost = logged(c.bridge, "vehicle heartbeat lost", t_kill)
    print(f"face SIGKILL: daemon FAILSAFE after {fs_after_kill:.3f} s; new face up {t_up - t_kill:.2f} s after the kill; bridge: "
          f"heartbeat lost {'said' if said_lost else 'not said (back within the timeout)'}, telemetry asked again "
          f"{t_ask - t_up:.2f} s after the face was up, nav fresh at the daemon {nav['t'] - t_up:.2f} s and at 50 Hz "
          f"{fast['t'] - t_up:.2f} s after it")
