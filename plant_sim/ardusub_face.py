"""The plant's ArduSub face: MAVLink as an ArduSub vehicle speaks it, for tests without ArduSub.

Every behaviour follows an ArduPilot source file (read at the commits named in
docs/ardusub_face.md) or, where the issue measured the real firmware (ArduSub 4.7.0-dev,
issue 10), what the firmware did. Every behaviour has a parameter named as ArduSub names
it (SIM_* for what only the simulation adds), set with `phtrack sim --param NAME=VALUE`.

Pure helpers (unit-tested): `parse_params`, `norm_input`, `throttle_bidirectional` (MANUAL's
heave input from RC3), `motor_outputs` / `vertical_outputs` (vectored and vectored_6dof mixing of
the horizontal and vertical motors, libraries/AP_Motors/AP_Motors6DOF.cpp), `frame_for`,
`state_parts` (the plant's 3- or 4-DOF state by name), `motor_pwm`, `thrust` (quadratic with the
1475-1525 us dead zone, libraries/SITL/SIM_Submarine.cpp as the issue reports it),
`thruster_forces`, `manual_control_channels` (ArduSub/joystick.cpp
transform_manual_control_to_rc_override), `arming_check` (libraries/AP_Arming/AP_Arming.cpp
arm_checks). The shell (`ArduSubFace`) holds the vehicle's state, one pymavlink connection
per link, a 400 Hz scheduler thread (RC update, failsafes, motors, telemetry) and one
receive thread per link.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from clients.ardusub import MODES
from service.rc_channels import (CH_FORWARD, CH_LATERAL, CH_PITCH, CH_ROLL, CH_THROTTLE, CH_YAW, NEUTRAL, PWM_MAX, PWM_MIN,
                                 STICK_US, clamp_pwm)

log = logging.getLogger("phtrack.sim.face")

SYSID = 1  # SYSID_THISMAV
COMPID = 1
COMPANION_COMPID = 100
LOOP_HZ = 400.0  # ArduSub's main loop rate (SCHED_LOOP_RATE)
FIFTY_HZ_EVERY = 8  # rc_loop and fifty_hz_loop (the pilot-input failsafe) run every 8th loop (ArduSub/Sub.cpp scheduler table)
SURFACE_DEPTH_M = 0.10  # SURFACE_DEPTH -10 cm (ArduSub/config.h): shallower than this is at the surface
FORCE_REBOOT = 20190226  # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN param6 that reboots an armed vehicle (GCS_Common.cpp)
CH_CAM_PAN, CH_CAM_TILT = 6, 7  # 0-based: RC7 (MOUNT1_YAW), RC8 (MOUNT1_PITCH), ArduSub/radio.cpp init_rc_in
REBOOT_DOWN_S = 1.5  # links closed this long during a reboot
MODE_NAMES = {v: k for k, v in MODES.items()}
POSITION_MODES = (MODES["GUIDED"], MODES["POSHOLD"])  # Mode::requires_GPS(): refused before the EKF has an origin

# ---------------------------------------------------------------- parameters

# name -> (default, kind, (low, high) or allowed set, what it is)
PARAMS: dict[str, tuple] = {
    "FS_PILOT_INPUT": (2, int, {0, 1, 2}, "pilot input failsafe: 0 off, 1 warn (sticks neutral), 2 disarm"),
    "FS_PILOT_TIMEOUT": (3.0, float, (0.05, 60.0), "s without pilot input before the pilot input failsafe"),
    "FS_GCS_ENABLE": (2, int, {0, 1, 2, 3, 4}, "GCS failsafe: 0 off, 1 warn, 2 disarm, 3 depth hold, 4 surface"),
    "FS_GCS_TIMEOUT": (5.0, float, (0.05, 120.0), "s without traffic from MAV_GCS_SYSID before the GCS failsafe"),
    "RC_OVERRIDE_TIME": (3.0, float, (-1.0, 120.0), "s an RC override stays active (-1 forever)"),
    "JS_GAIN_DEFAULT": (0.5, float, (0.1, 1.0), "joystick gain: MANUAL_CONTROL +-1000 -> +-400*gain us"),
    "JS_THR_GAIN": (1.0, float, (0.5, 4.0), "throttle gain scalar of MANUAL_CONTROL z"),
    "MAV_GCS_SYSID": (255, int, (1, 255), "the system id whose RC overrides, MANUAL_CONTROL and heartbeats count"),
    "SIM_EKF_ORIGIN_S": (0.0, float, (0.0, 600.0), "s after boot before the EKF has an origin (LOCAL_POSITION_NED)"),
    "SIM_NAV_DELAY_MS": (35.0, float, (0.0, 1000.0), "age of the state in ATTITUDE / LOCAL_POSITION_NED"),
    "SIM_COMPANION": (0, int, {0, 1}, "1: a companion computer heartbeat (sysid 1, compid 100) at 1 Hz"),
    "SIM_PREARM_FAIL": ("", str, None, "text of a failing pre-arm check (empty: none)"),
    "SIM_MSG_INTERVAL": (0, int, {0, 2, 3, 4}, "MAV_CMD_SET_MESSAGE_INTERVAL: 0 handled; 3 refused UNSUPPORTED (a firmware "
                                               "without it), 2 DENIED / 4 FAILED (set_message_interval's refusals)"),
    "FRAME_CONFIG": (-1, int, {-1, 1, 2}, "1 vectored, 2 vectored_6dof; -1: from the vehicle file (4 vertical thrusters: 2)"),
    "MOT_FV_CPLNG_K": (1.0, float, (0.0, 1.5), "vectored frame: forward/vertical decoupling factor (AP_Motors6DOF FV_CPLNG_K)"),
}
ALIASES = {"JS_GAIN": "JS_GAIN_DEFAULT", "SYSID_MYGCS": "MAV_GCS_SYSID"}  # older / shorter names


def parse_params(items) -> dict:
    """`NAME=VALUE` strings -> the full parameter dict (defaults filled in); ValueError names the bad one."""
    out = {k: v[0] for k, v in PARAMS.items()}
    for item in items or ():
        name, sep, text = str(item).partition("=")
        name = ALIASES.get(name.strip().upper(), name.strip().upper())
        if not sep:
            raise ValueError(f"--param {item!r}: expected NAME=VALUE")
        if name not in PARAMS:
            raise ValueError(f"--param {item!r}: unknown parameter {name} (known: {', '.join(sorted(PARAMS))})")
        _, kind, allowed, _ = PARAMS[name]
        if kind is str:
            out[name] = text
            continue
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"--param {item!r}: {name} must be a number") from None
        if not math.isfinite(value) or (kind is int and value != int(value)):
            raise ValueError(f"--param {item!r}: {name} must be {'an integer' if kind is int else 'finite'}")
        value = kind(value)
        if isinstance(allowed, set) and value not in allowed:
            raise ValueError(f"--param {item!r}: {name} must be one of {sorted(allowed)}")
        if isinstance(allowed, tuple) and not (allowed[0] <= value <= allowed[1]):
            raise ValueError(f"--param {item!r}: {name} must be in [{allowed[0]:g}, {allowed[1]:g}]")
        out[name] = value
    return out


# ---------------------------------------------------------------- pure models

RC_MIN, RC_TRIM, RC_MAX = PWM_MIN, NEUTRAL, PWM_MAX  # RCn_MIN / RCn_TRIM / RCn_MAX defaults (RC_Channel.cpp)
# ArduSub/radio.cpp init_rc_in: channel order (service.rc_channels) and default dead zones (RCn_DZ)
ARM_CHECK_CHANNELS = (("Roll", CH_ROLL, 30), ("Pitch", CH_PITCH, 30), ("Yaw", CH_YAW, 40))

# AP_Motors6DOF::setup_motors, SUB_FRAME_VECTORED and SUB_FRAME_VECTORED_6DOF, motors 1-4: (yaw, forward, lateral) factors
VECTORED_FACTORS = ((1.0, -1.0, 1.0), (-1.0, -1.0, -1.0), (-1.0, 1.0, 1.0), (1.0, 1.0, -1.0))
# the vertical motors: (roll, pitch, throttle) factors. SUB_FRAME_VECTORED motors 5-6 (BlueROV2), SUB_FRAME_VECTORED_6DOF
# motors 5-8 (BlueROV2 Heavy). Throttle factor -1: a positive (upward) throttle gives a negative output, and a positive
# output pushes DOWN (SIM_Submarine's Thruster: linear z = -throttle_factor, body z down).
VERTICAL_FACTORS = {
    "vectored": ((1.0, 0.0, -1.0), (-1.0, 0.0, -1.0)),
    "vectored_6dof": ((1.0, -1.0, -1.0), (-1.0, -1.0, -1.0), (1.0, 1.0, -1.0), (-1.0, 1.0, -1.0)),
}
FRAME_NAMES = {1: "vectored", 2: "vectored_6dof"}  # FRAME_CONFIG values (ArduSub/Parameters.cpp)
FORWARD_COUPLING_DIRECTION = (-1, -1, 1, 1)  # output_armed_stabilizing_vectored: the "rear" motors per direction
DEAD_ZONE_US = 25  # SIM_Submarine: no thrust for 1475 < pwm < 1525


def norm_input(pwm: float) -> float:
    """RC_Channel::norm_input: pwm -> [-1, 1] about the trim, no dead zone (MANUAL uses this one)."""
    if pwm < RC_TRIM:
        v = (pwm - RC_TRIM) / (RC_TRIM - RC_MIN)
    else:
        v = (pwm - RC_TRIM) / (RC_MAX - RC_TRIM)
    return max(-1.0, min(1.0, v))


def throttle_bidirectional(rc3_pwm: float) -> float:
    """MANUAL's heave input: ModeManual::run sets the motors' throttle to (norm_input + 1) / 2 and the 6-DOF mixers take
    get_throttle_bidirectional() = 2 (throttle - 0.5), so it is norm_input(RC3) itself: 1500 neutral, + up
    (PILOT_THR_FILT 0, the default: no throttle filter)."""
    return max(-1.0, min(1.0, 2.0 * ((norm_input(rc3_pwm) + 1.0) / 2.0 - 0.5)))


def motor_outputs(yaw: float, forward: float, lateral: float, frame: str = "vectored", throttle: float = 0.0,
                  fv_cplng_k: float = 1.0) -> tuple[float, ...]:
    """The horizontal motors 1-4. AP_Motors6DOF::output_armed_stabilizing_vectored: each motor's yaw/forward/lateral mix
    clamped to [-1, 1], the forward input of the "rear" motors (for the direction of travel) limited to
    1 - FV_CPLNG_K |throttle|; output_armed_stabilizing_vectored_6dof: no coupling limit, the four scaled down together by
    the largest magnitude when it exceeds 1."""
    if frame == "vectored_6dof":
        raw = [fy * yaw + ff * forward + fl * lateral for fy, ff, fl in VECTORED_FACTORS]
        peak = max(abs(v) for v in raw)
        return tuple(v / peak for v in raw) if peak > 1.0 else tuple(raw)
    limit = max(0.0, 1.0 - fv_cplng_k * abs(throttle))
    out = []
    for (fy, ff, fl), direction in zip(VECTORED_FACTORS, FORWARD_COUPLING_DIRECTION):
        f = forward
        if forward != 0.0 and (forward < 0) == (direction < 0):
            f = max(-limit, min(limit, forward))
        out.append(max(-1.0, min(1.0, fy * yaw + ff * f + fl * lateral)))
    return tuple(out)


def vertical_outputs(throttle: float, roll: float = 0.0, pitch: float = 0.0, frame: str = "vectored_6dof") -> tuple[float, ...]:
    """The vertical motors (5-6 vectored, 5-8 vectored_6dof): roll/pitch/throttle mix, clamped per motor (vectored) or
    scaled down together by the largest magnitude when it exceeds 1 (vectored_6dof, rpt_max)."""
    raw = [fr * roll + fp * pitch + ft * throttle for fr, fp, ft in VERTICAL_FACTORS[frame]]
    if frame == "vectored_6dof":
        peak = max(abs(v) for v in raw)
        return tuple(v / peak for v in raw) if peak > 1.0 else tuple(raw)
    return tuple(max(-1.0, min(1.0, v)) for v in raw)


def motor_pwm(output: float) -> int:
    """AP_Motors6DOF output_to_motors: calc_thrust_to_pwm = constrain_int16(1500 + 400 * output, 1100, 1900), the
    float truncated towards zero by the conversion to int16 (not rounded)."""
    return int(RC_TRIM + STICK_US * max(-1.0, min(1.0, output)))


def thrust(pwm: float, k: float) -> float:
    """SIM_Submarine::calculate_forces: k * o * |o|, o = (pwm - 1500) / 400, zero in the dead zone 1475-1525 us, its
    ends included (it thrusts only for pwm < 1475 or pwm > 1525)."""
    if abs(pwm - RC_TRIM) <= DEAD_ZONE_US or not (1000 < pwm < 2000):
        return 0.0
    o = (pwm - RC_TRIM) / STICK_US
    return k * o * abs(o)


def frame_for(thrusters, frame_config: int = -1) -> str:
    """The ArduSub frame the face mixes for: FRAME_CONFIG (1 vectored, 2 vectored_6dof) or, at -1, from the vehicle file:
    4 vertical thrusters -> vectored_6dof (the BlueROV2 Heavy), otherwise vectored (ArduSub's default FRAME_CONFIG)."""
    if frame_config in FRAME_NAMES:
        return FRAME_NAMES[frame_config]
    return "vectored_6dof" if sum(1 for t in thrusters if t.vertical) == 4 else "vectored"


def output_signs(thrusters, frame: str | None = None) -> tuple[float, ...]:
    """+1 if ArduSub's positive output of motor i pushes along the TOML thruster i's direction, else -1.

    The TOML lists ArduSub's motors in order: the 4 horizontal ones (positive output along (forward, lateral) factors
    / sqrt(2)), then the vertical ones, if any (positive output pushes down, as the TOML's vertical direction: +1),
    2 for the vectored frame, 4 for vectored_6dof, each on the side and end its roll and pitch factors say (roll +1:
    starboard, pitch -1: front)."""
    frame = frame or frame_for(thrusters)
    horizontal = [t for t in thrusters if not t.vertical]
    vertical = [t for t in thrusters if t.vertical]
    if len(horizontal) != len(VECTORED_FACTORS) or any(t.vertical for t in thrusters[:len(VECTORED_FACTORS)]):
        raise ValueError(f"the ArduSub face models the vectored frames' 4 horizontal thrusters first; the vehicle has "
                         f"{len(horizontal)} horizontal thrusters" + (" (listed after a vertical one)" if len(horizontal) == 4 else ""))
    if vertical and len(vertical) != len(VERTICAL_FACTORS[frame]):
        raise ValueError(f"the {frame} frame has {len(VERTICAL_FACTORS[frame])} vertical motors; the vehicle has {len(vertical)}")
    signs = []
    for (_, ff, fl), t in zip(VECTORED_FACTORS, thrusters):
        dot = ff * math.cos(t.angle) + fl * math.sin(t.angle)
        if abs(dot) < 0.5:
            raise ValueError(f"thruster {t.name}: direction {math.degrees(t.angle):g} deg does not match ArduSub's vectored motor")
        signs.append(1.0 if dot > 0 else -1.0)
    for i, ((fr, fp, _), t) in enumerate(zip(VERTICAL_FACTORS[frame], vertical)):
        if (fr and (t.y > 0) != (fr > 0)) or (fp and (t.x > 0) != (fp < 0)):
            raise ValueError(f"thruster {t.name} (x {t.x:g}, y {t.y:g}): not where ArduSub's {frame} motor {5 + i} is "
                             f"(roll factor {fr:g}: {'starboard' if fr > 0 else 'port'}"
                             + (f", pitch factor {fp:g}: {'front' if fp < 0 else 'rear'}" if fp else "") + ")")
        signs.append(1.0)
    return tuple(signs)


def thruster_forces(pwms, thrusters, signs) -> tuple[float, ...]:
    """Force of each TOML thruster along its own positive direction (N) for the motor PWMs:
    max_forward_n is the full thrust along that direction, max_reverse_n the other way."""
    out = []
    for pwm, t, s in zip(pwms, thrusters, signs):
        along = s * (pwm - RC_TRIM)  # > 0: along the TOML direction
        out.append(s * thrust(pwm, t.max_forward_n if along > 0 else t.max_reverse_n))
    return tuple(out)


def manual_control_channels(x: int, y: int, z: int, r: int, gain: float, thr_gain: float = 1.0, s: int = 0,
                            t: int = 0) -> dict[int, int]:
    """ArduSub/joystick.cpp transform_manual_control_to_rc_override (no buttons, no trims, no
    input hold): 0-based channel -> override PWM for channels 1-8, each constrained to 1100-1900.
    Pitch and roll are the extension axes s and t about 1500 (0 when the GCS does not send them);
    camera pan and tilt (channels 7, 8) are set to 1500 by every message."""
    rpy = 0.4 * gain  # -1000..1000 -> -400..400 us times the gain
    thr = 0.8 * gain * thr_gain
    thr_base = RC_TRIM - 500 * thr
    c = clamp_pwm  # constrain_int16 of a float truncates
    return {CH_PITCH: c(s + RC_TRIM), CH_ROLL: c(t + RC_TRIM), CH_THROTTLE: c(z * thr + thr_base), CH_YAW: c(r * rpy + RC_TRIM),
            CH_FORWARD: c(x * rpy + RC_TRIM), CH_LATERAL: c(y * rpy + RC_TRIM),
            CH_CAM_PAN: RC_TRIM, CH_CAM_TILT: RC_TRIM}


def arming_check(radio_in) -> str | None:
    """AP_Arming::arm_checks (RC part): roll, pitch and yaw must be inside their dead zone."""
    for name, ch, dz in ARM_CHECK_CHANNELS:
        if abs(radio_in[ch] - RC_TRIM) > dz:
            return f"Arm: {name} (RC{ch + 1}) is not neutral"
    return None


def wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def delayed(history, now: float, delay_s: float):
    """The newest (t, x) sample of `history` (oldest first) at least delay_s old; the oldest if none is."""
    cut = now - delay_s
    for t, x in reversed(history):
        if t <= cut:
            return x
    return history[0][1] if history else None


def inverse_curve(demand: float) -> float:
    """Normalised stick for a normalised thrust demand through the quadratic curve (PD modes)."""
    d = max(-1.0, min(1.0, demand))
    return math.copysign(math.sqrt(abs(d)), d)


class State(collections.namedtuple("State", "N E D psi u v w r")):
    """The plant's state by name: x = (N, E, psi, u, v, r) (3 DOF, D = w = 0) or (N, E, D, psi, u, v, w, r) (4 DOF)."""


def state_parts(x) -> State:
    if len(x) == 8:
        return State(*x)
    if len(x) == 6:
        return State(x[0], x[1], 0.0, x[2], x[3], x[4], 0.0, x[5])
    raise ValueError(f"plant state of length {len(x)}: expected 6 (3 DOF) or 8 (4 DOF)")


# ---------------------------------------------------------------- the MAVLink shell

TELEMETRY = {  # message id -> default interval (s): GCS_MAVLink_Parameters.cpp, ArduSub's default stream rates
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 0.5,  # EXT_STAT 2 Hz
    mav.MAVLINK_MSG_ID_ATTITUDE: 0.1,  # EXTRA1 10 Hz
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 3.0,  # POSITION 3 Hz
    mav.MAVLINK_MSG_ID_RC_CHANNELS: 0.5,  # RC_CHAN 2 Hz
    mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 0.5,  # RC_CHAN 2 Hz
}
DATA_STREAMS = {  # REQUEST_DATA_STREAM stream id -> messages
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: (mav.MAVLINK_MSG_ID_SYS_STATUS,),
    mav.MAV_DATA_STREAM_RC_CHANNELS: (mav.MAVLINK_MSG_ID_RC_CHANNELS, mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW),
    mav.MAV_DATA_STREAM_POSITION: (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,),
    mav.MAV_DATA_STREAM_EXTRA1: (mav.MAVLINK_MSG_ID_ATTITUDE,),
}


def stream_interval(rate_hz: int) -> float:
    """A REQUEST_DATA_STREAM rate as the interval ArduPilot sends at (GCS_MAVLINK::get_interval_for_stream):
    1000 / rate in whole milliseconds (30 Hz -> 33 ms, 30.3 Hz); rate 0 stops the stream, and so does a rate
    above 1000 Hz (0 ms, which set_ap_message_interval takes as "not sent")."""
    ms = 1000 // int(rate_hz) if rate_hz > 0 else 0
    return ms / 1000.0 if ms else math.inf


class Link:
    """One MAVLink link of the vehicle: a pymavlink connection, its stream intervals, its receive thread."""

    def __init__(self, url: str, face: "ArduSubFace"):
        self.url = url
        self.face = face
        self.intervals = dict(TELEMETRY)
        self.next = {k: 0.0 for k in TELEMETRY}
        self.next_companion = 0.0
        self.send_lock = threading.Lock()
        self.stop = threading.Event()
        self.conn = mavutil.mavlink_connection(url, source_system=SYSID, source_component=COMPID, dialect="ardupilotmega")
        self.companion = mav.MAVLink(self.conn, srcSystem=SYSID, srcComponent=COMPANION_COMPID)
        self.thread = threading.Thread(target=self._rx, daemon=True)
        self.thread.start()

    def send(self, fn, *args) -> None:
        with self.send_lock:
            try:
                fn(*args)
            except (OSError, ValueError, AttributeError):
                pass  # no peer yet, or it went away: keep serving

    def close(self) -> None:
        self.stop.set()
        self.thread.join(1.0)
        try:
            self.conn.close()
        except OSError:
            pass

    def _rx(self) -> None:
        while not self.stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError, AttributeError):
                time.sleep(0.02)
                continue
            if m is not None and m.get_type() != "BAD_DATA":
                self.face.handle(m, self)


class ArduSubFace:
    """The simulated ArduSub vehicle on one or more MAVLink links (e.g. "tcpin:127.0.0.1:5760")."""

    def __init__(self, urls, state_fn, thrusters, params: dict | None = None):
        self.urls = [urls] if isinstance(urls, str) else list(urls)
        self.p = params if params is not None else parse_params(())
        self.state_fn = state_fn  # () -> (t_sim, x): the plant's truth
        self.thrusters = tuple(thrusters)
        self.frame = frame_for(self.thrusters, self.p["FRAME_CONFIG"])
        self.signs = output_signs(self.thrusters, self.frame)
        self.n_motors = len(VECTORED_FACTORS) + len(VERTICAL_FACTORS[self.frame])  # the frame's motors (SERVO_OUTPUT_RAW)
        self.heave = any(t.vertical for t in self.thrusters)  # a 4-DOF vehicle: state (N, E, D, psi, u, v, w, r)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.history: collections.deque = collections.deque(maxlen=int(LOOP_HZ * 2))
        self.forces = (0.0,) * len(self.thrusters)
        self.reboots = 0
        self._reboot_at: float | None = None
        self._boot(time.monotonic())
        self.links = [Link(u, self) for u in self.urls]
        self._thread = threading.Thread(target=self._scheduler, daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ state

    def _boot(self, now: float) -> None:
        """Power-on state (Sub::init_ardupilot): disarmed, MANUAL, sticks at trim, no overrides."""
        with self._lock:
            self.t0 = now
            self.armed = False
            self.mode = MODES["MANUAL"]
            # Sub::init_rc_in overrides channels 1-8 to 1500 at boot (no receiver: radio_in keeps them)
            self.radio_in = [RC_TRIM] * 8 + [0] * 8
            self.ovr_value = [RC_TRIM] * 8 + [0] * 8
            self.ovr_time = [now] * 8 + [-math.inf] * 8
            self.new_overrides = False  # RC_Channels::has_new_overrides: read_input updates radio_in only then
            self.loops = 0
            self.last_pilot_input = now  # failsafe.last_pilot_input_ms starts at 0 = boot
            self.gcs_last_seen: float | None = None
            self.fs_pilot = False
            self.fs_gcs = False
            self.last_gcs_warn = -math.inf
            self.pwm = (RC_TRIM,) * self.n_motors
            self.hold: tuple[float, float, float] | None = None  # GUIDED/POSHOLD target (N, E, psi)
            self.depth_hold: float | None = None  # GUIDED/POSHOLD/ALT_HOLD depth target (D, m)
            self.heading_hold: float | None = None  # STABILIZE/ALT_HOLD/ACRO heading

    def thruster_targets(self, now: float) -> tuple[float, ...]:
        """What the plant asks each step: the force of each TOML thruster (N), from the motors' PWM."""
        return self.forces

    def statustext(self, severity: int, text: str) -> None:
        for link in self.links:
            link.send(link.conn.mav.statustext_send, severity, text[:50].encode())
        log.info("face STATUSTEXT: %s", text)

    def _disarm(self) -> None:
        if self.armed:
            self.armed = False
            self.statustext(mav.MAV_SEVERITY_INFO, "Disarming motors")

    def _set_mode(self, mode: int, now: float) -> int:
        """Sub::set_mode: unknown mode or a position mode without an EKF origin -> MAV_RESULT_FAILED."""
        if mode not in MODE_NAMES:
            self.statustext(mav.MAV_SEVERITY_WARNING, "No such mode")
            return mav.MAV_RESULT_FAILED
        if mode in POSITION_MODES and not self._ekf_origin(now):
            return mav.MAV_RESULT_FAILED
        if mode == MODES["MANUAL"]:
            self._neutral_controls(now)  # ModeManual::init
        self.mode = mode
        self.hold = None
        self.heading_hold = None
        self.depth_hold = None
        return mav.MAV_RESULT_ACCEPTED

    def _neutral_controls(self, now: float) -> None:
        """Sub::set_neutral_controls: radio_in of channels 1-6 set to their trim, 1500 (the overrides are left as they are:
        the next RC read after a new override applies the active ones again)."""
        for ch in range(6):
            self.radio_in[ch] = RC_TRIM

    def _set_override(self, ch: int, value: int, now: float) -> None:
        """RC_Channel::set_override: the time always, the value unless UINT16_MAX; radio_in changes at the next rc_loop."""
        self.ovr_time[ch] = now
        if value != 65535:
            self.ovr_value[ch] = value
        self.new_overrides = True

    def _rc_update(self, now: float) -> None:
        """Sub::rc_loop -> RC_Channels::read_input (50 Hz), no receiver: nothing unless a new override came; then
        RC_Channel::update on every channel: an active override sets radio_in, else radio_in is KEPT."""
        if not self.new_overrides:
            return
        self.new_overrides = False
        timeout = self.p["RC_OVERRIDE_TIME"]
        for ch in range(16):
            v = self.ovr_value[ch]
            if v > 0 and (timeout < 0 or now - self.ovr_time[ch] < timeout):
                self.radio_in[ch] = v

    def _ekf_origin(self, now: float) -> bool:
        return now - self.t0 >= self.p["SIM_EKF_ORIGIN_S"]

    # ------------------------------------------------------------ receive

    def handle(self, m, link: Link) -> None:
        kind = m.get_type()
        target = getattr(m, "target_system", None)
        if target is not None and target not in (0, SYSID):
            return  # MAVLink routing: for another system
        now = time.monotonic()
        src = m.get_srcSystem()
        gcs = src == self.p["MAV_GCS_SYSID"]
        if self._reboot_at is not None:
            return  # rebooting: AP_Vehicle::reboot processes no MAVLink during its delay
        with self._lock:
            if kind == "HEARTBEAT":
                if gcs:  # GCS_MAVLINK::handle_heartbeat -> sysid_mygcs_seen
                    self.gcs_last_seen = now
            elif kind == "RC_CHANNELS_OVERRIDE" and gcs:
                self.last_pilot_input = now  # GCS_MAVLINK_Sub::handle_message
                raw = [getattr(m, f"chan{i}_raw", 0) for i in range(1, 19)]
                for ch in range(16):
                    v = raw[ch]
                    if ch < 8:
                        if v != 65535:
                            self._set_override(ch, v, now)  # 0 releases (override_value 0)
                    elif v not in (0, 65535):
                        self._set_override(ch, 0 if v == 65534 else v, now)
                self.gcs_last_seen = now  # GCS_MAVLINK::handle_rc_channels_override
            elif kind == "MANUAL_CONTROL" and gcs and m.target == SYSID:
                chans = manual_control_channels(m.x, m.y, m.z, m.r, self.p["JS_GAIN_DEFAULT"], self.p["JS_THR_GAIN"],
                                                getattr(m, "s", 0), getattr(m, "t", 0))
                for ch, v in chans.items():
                    self._set_override(ch, v, now)
                self.last_pilot_input = now
                self.gcs_last_seen = now
            elif kind == "COMMAND_LONG":
                self._command(m, link, now)
            elif kind == "SET_MODE":
                if m.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                    result = self._set_mode(int(m.custom_mode), now)
                else:
                    result = mav.MAV_RESULT_UNSUPPORTED
                link.send(link.conn.mav.command_ack_send, mav.MAVLINK_MSG_ID_SET_MODE, result)
            elif kind == "REQUEST_DATA_STREAM" and m.start_stop in (0, 1):  # GCS_MAVLINK::handle_request_data_stream
                ids = [i for s, msgs in DATA_STREAMS.items() if m.req_stream_id in (s, mav.MAV_DATA_STREAM_ALL) for i in msgs]
                period = stream_interval(m.req_message_rate if m.start_stop else 0)
                for i in ids:
                    link.intervals[i] = period
                    link.next[i] = now

    def _command(self, m, link: Link, now: float) -> None:
        """COMMAND_LONG from any system (ArduPilot takes commands from every GCS, not only MAV_GCS_SYSID)."""
        ack = lambda result: link.send(link.conn.mav.command_ack_send, m.command, result)  # noqa: E731
        if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if m.param1 != 1.0:
                self._disarm()
                return ack(mav.MAV_RESULT_ACCEPTED)
            if self.armed:
                return ack(mav.MAV_RESULT_ACCEPTED)
            if self.p["SIM_PREARM_FAIL"]:
                self.statustext(mav.MAV_SEVERITY_CRITICAL, f"PreArm: {self.p['SIM_PREARM_FAIL']}")
                return ack(mav.MAV_RESULT_FAILED)
            why = arming_check(self.radio_in)  # radio_in as the last rc_loop read it
            if why:
                self.statustext(mav.MAV_SEVERITY_CRITICAL, why)
                return ack(mav.MAV_RESULT_FAILED)
            self.armed = True
            self.statustext(mav.MAV_SEVERITY_INFO, "Arming motors")  # AP_Arming::send_arm_disarm_statustext
            self.hold = None
            self.heading_hold = None
            self.depth_hold = None
            return ack(mav.MAV_RESULT_ACCEPTED)
        if m.command == mav.MAV_CMD_DO_SET_MODE:
            if not int(m.param1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return ack(mav.MAV_RESULT_UNSUPPORTED)
            return ack(self._set_mode(int(m.param2), now))
        if m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            if self.p["SIM_MSG_INTERVAL"]:  # refused as a firmware that lacks it (UNSUPPORTED) or will not set it
                return ack(self.p["SIM_MSG_INTERVAL"])
            msg_id, us = int(m.param1), m.param2
            if msg_id not in TELEMETRY:
                return ack(mav.MAV_RESULT_UNSUPPORTED)
            link.intervals[msg_id] = TELEMETRY[msg_id] if us == 0 else (math.inf if us < 0 else us / 1e6)
            link.next[msg_id] = now
            return ack(mav.MAV_RESULT_ACCEPTED)
        if m.command == mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            # GCS_MAVLINK::handle_preflight_reboot: refused when armed unless forced (param6 = 20190226, COMMAND_INT y),
            # then param1 must be 1 (reboot) or 3 (to the bootloader: here a reboot too)
            if self.armed and m.param6 != FORCE_REBOOT:
                return ack(mav.MAV_RESULT_FAILED)
            if m.param1 not in (1.0, 3.0):
                return ack(mav.MAV_RESULT_UNSUPPORTED)
            ack(mav.MAV_RESULT_ACCEPTED)
            self._reboot_at = now + 0.2  # ArduPilot delays 200 ms after the ACK
            return None
        return ack(mav.MAV_RESULT_UNSUPPORTED)

    # ------------------------------------------------------------ scheduler

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for link in self.links:
            link.close()

    def _scheduler(self) -> None:
        period = 1.0 / LOOP_HZ
        nxt = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if self._reboot_at is not None:
                # AP_Vehicle::reboot: safety forced on (motors stopped), then a 200 ms delay in which the main loop does
                # not run (no telemetry, no failsafes) and no MAVLink is processed; then the process starts afresh
                self.forces = (0.0,) * len(self.thrusters)
                if now >= self._reboot_at:
                    self._reboot()
                    nxt = time.monotonic()
                    continue
                nxt += 1.0 / LOOP_HZ
                time.sleep(max(0.0, nxt - time.monotonic()))
                continue
            try:
                _, x = self.state_fn()
                self.history.append((now, tuple(x)))
                with self._lock:
                    self.loops += 1
                    if self.loops % FIFTY_HZ_EVERY == 0:  # rc_loop, then fifty_hz_loop's pilot-input failsafe
                        self._rc_update(now)
                        self._pilot_failsafe(now)
                    self._gcs_failsafe(now)
                    self._motors(now, x)
                for link in self.links:
                    self._telemetry(link, now)
            except Exception:  # never let the vehicle die silently
                log.exception("ArduSub face scheduler")
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))
            if time.monotonic() - nxt > 0.1:
                nxt = time.monotonic()

    def _reboot(self) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: links drop, then the vehicle boots again."""
        log.info("ArduSub face rebooting")
        self._reboot_at = None
        self.forces = (0.0,) * len(self.thrusters)
        for link in self.links:
            link.close()
        self._stop.wait(REBOOT_DOWN_S)
        self._boot(time.monotonic())
        self.reboots += 1
        self.links = [Link(u, self) for u in self.urls]
        log.info("ArduSub face on %s again (reboot %d)", ", ".join(self.urls), self.reboots)

    def _pilot_failsafe(self, now: float) -> None:
        # Sub::failsafe_pilot_input_check, 50 Hz (no armed check in the firmware either)
        if self.p["FS_PILOT_INPUT"] == 0:
            self.fs_pilot = False
        elif now - self.last_pilot_input < self.p["FS_PILOT_TIMEOUT"]:
            self.fs_pilot = False
        elif not self.fs_pilot:
            self.fs_pilot = True
            self.statustext(mav.MAV_SEVERITY_CRITICAL, "Lost manual control")
            self._neutral_controls(now)
            if self.p["FS_PILOT_INPUT"] == 2:
                self._disarm()

    def _gcs_failsafe(self, now: float) -> None:
        # Sub::failsafe_gcs_check
        if self.p["FS_GCS_ENABLE"] == 0 or self.gcs_last_seen is None:
            return
        if now - self.gcs_last_seen < self.p["FS_GCS_TIMEOUT"]:
            self.fs_gcs = False
            return
        if now - self.last_gcs_warn > 30.0:
            self.last_gcs_warn = now
            self.statustext(mav.MAV_SEVERITY_WARNING, f"MYGCS: {self.p['MAV_GCS_SYSID']}, heartbeat lost")
        if self.fs_gcs or not self.armed:
            return
        self.fs_gcs = True
        action = self.p["FS_GCS_ENABLE"]
        if action == 2:
            self._disarm()
        elif action == 3:
            self._set_mode(MODES["ALT_HOLD"], now)
        elif action == 4:
            self._set_mode(MODES["SURFACE"], now)

    def _sticks(self, now: float, x) -> tuple[float, float, float, float, float, float]:
        """(yaw, forward, lateral, throttle, roll, pitch) motor inputs in [-1, 1] for the current mode (throttle + up)."""
        yaw, fwd, lat = (norm_input(self.radio_in[c]) for c in (CH_YAW, CH_FORWARD, CH_LATERAL))
        thr = throttle_bidirectional(self.radio_in[CH_THROTTLE])
        roll, pitch = norm_input(self.radio_in[CH_ROLL]), norm_input(self.radio_in[CH_PITCH])
        if self.mode == MODES["MANUAL"]:
            return yaw, fwd, lat, thr, roll, pitch  # ModeManual::run: norm_input straight to the motors
        s = state_parts(x)
        cap = self._capacity()
        if self.mode == MODES["SURFACE"] and s.D < SURFACE_DEPTH_M:
            # ModeSurface::run: at the surface (Sub::update_surface_and_bottom_detector, depth above SURFACE_DEPTH) ->
            # ALT_HOLD (ModeReason::SURFACE_COMPLETE), holding depth there; a 3-DOF plant (D = 0) is at the surface at once
            self._set_mode(MODES["ALT_HOLD"], now)
        if self.mode == MODES["SURFACE"]:  # approximation: it only ascends, at WPNAV_SPEED_UP (2.5 m/s) as a rate demand
            return 0.0, 0.0, 0.0, self._climb(-2.5, s, cap), 0.0, 0.0
        psi, r = s.psi, s.r
        if self.mode in POSITION_MODES:  # approximation: PD position, depth and heading hold
            if self.hold is None:
                self.hold = (s.N, s.E, psi)
            c, sn = math.cos(psi), math.sin(psi)
            en, ee = self.hold[0] - s.N, self.hold[1] - s.E
            ex, ey = c * en + sn * ee, -sn * en + c * ee  # body-frame position error
            fx = 20.0 * ex - 40.0 * s.u
            fy = 20.0 * ey - 40.0 * s.v
            mz = 2.4 * wrap(self.hold[2] - psi) - 2.4 * r
            return (inverse_curve(mz / cap[0]), inverse_curve(fx / cap[1]), inverse_curve(fy / cap[2]),
                    self._depth_hold(s, cap), 0.0, 0.0)
        # STABILIZE / ALT_HOLD / ACRO (approximation): translation as MANUAL, the yaw stick a rate demand
        # (full stick 90 deg/s), the heading held when the stick is inside its dead zone
        if abs(self.radio_in[CH_YAW] - RC_TRIM) > 40:
            self.heading_hold = None
            r_des = math.radians(90.0) * yaw
            mz = 3.0 * (r_des - r)
        else:
            if self.heading_hold is None:
                self.heading_hold = psi
            mz = 2.4 * wrap(self.heading_hold - psi) - 2.4 * r
        if self.mode == MODES["ALT_HOLD"]:  # the throttle stick a climb-rate demand outside THR_DZ (100 us), else depth held
            if abs(self.radio_in[CH_THROTTLE] - RC_TRIM) > 100:
                self.depth_hold = None
                thr = self._climb(-0.5 * thr, s, cap)  # PILOT_SPEED_UP 50 cm/s at full stick
            else:
                thr = self._depth_hold(s, cap)
        return inverse_curve(mz / cap[0]), fwd, lat, thr, 0.0, 0.0

    def _depth_hold(self, s, cap) -> float:
        """Approximation of ArduSub's depth controller: a PD on depth (40 N/m, 40 N s/m) through the inverse curve;
        upward throttle positive (the heave force it returns is down positive, hence the sign)."""
        if self.depth_hold is None:
            self.depth_hold = s.D
        fz = 40.0 * (self.depth_hold - s.D) - 40.0 * s.w
        return -inverse_curve(fz / cap[3])

    def _climb(self, w_des: float, s, cap) -> float:
        """A climb-rate demand (w_des, m/s, down positive) as a P of 40 N per m/s."""
        return -inverse_curve(40.0 * (w_des - s.w) / cap[3])

    def _capacity(self) -> tuple[float, float, float, float]:
        """Full-stick yaw moment, surge, sway and heave force of the frame (for the PD modes' scaling)."""
        if not hasattr(self, "_cap"):
            caps = []
            for axis in range(4):
                stick = [0.0, 0.0, 0.0, 0.0]
                stick[axis] = 1.0
                f = thruster_forces([motor_pwm(o) for o in self._mix(*stick, 0.0, 0.0)], self.thrusters, self.signs)
                h = [(fi, t) for fi, t in zip(f, self.thrusters) if not t.vertical]
                fx = sum(fi * math.cos(t.angle) for fi, t in h)
                fy = sum(fi * math.sin(t.angle) for fi, t in h)
                mz = sum(fi * (t.x * math.sin(t.angle) - t.y * math.cos(t.angle)) for fi, t in h)
                fz = sum(fi for fi, t in zip(f, self.thrusters) if t.vertical)
                caps.append(abs((mz, fx, fy, fz)[axis]) or 1.0)
            self._cap = tuple(caps)
        return self._cap

    def _mix(self, yaw, fwd, lat, thr, roll, pitch) -> tuple[float, ...]:
        """The frame's motor outputs, horizontal motors 1-4 then the vertical ones."""
        return (motor_outputs(yaw, fwd, lat, self.frame, thr, self.p["MOT_FV_CPLNG_K"])
                + vertical_outputs(thr, roll, pitch, self.frame))

    def _motors(self, now: float, x) -> None:
        if not self.armed:
            self.pwm = (RC_TRIM,) * self.n_motors
            self.forces = (0.0,) * len(self.thrusters)
            return
        self.pwm = tuple(motor_pwm(o) for o in self._mix(*self._sticks(now, x)))
        # the vehicle file's thrusters are the frame's motors in order (a 3-DOF file has no vertical ones: their
        # thrust goes nowhere, the plant has no heave)
        self.forces = thruster_forces(self.pwm[:len(self.thrusters)], self.thrusters, self.signs)

    # ------------------------------------------------------------ telemetry

    def _delayed_state(self, now: float):
        x = delayed(self.history, now, self.p["SIM_NAV_DELAY_MS"] / 1000.0)
        return x if x is not None else self.state_fn()[1]

    def _telemetry(self, link: Link, now: float) -> None:
        m = link.conn.mav
        boot_ms = int((now - self.t0) * 1000) & 0xFFFFFFFF
        if self.p["SIM_COMPANION"] and now >= link.next_companion:
            link.next_companion = now + 1.0
            link.send(link.companion.heartbeat_send, mav.MAV_TYPE_CAMERA, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
        for msg_id, period in link.intervals.items():
            if period == math.inf or now < link.next[msg_id]:
                continue
            nxt = link.next[msg_id] + period  # keep the asked rate on a 2.5 ms tick
            link.next[msg_id] = nxt if nxt > now else now + period
            if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
                # the state read under the vehicle's lock, the way the firmware's single loop reads it: a heartbeat cannot
                # say disarmed after the COMMAND_ACK of an arm on the same link (handle() changes state, then ACKs)
                with self._lock:
                    base = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                            | mav.MAV_MODE_FLAG_STABILIZE_ENABLED)
                    if self.mode in POSITION_MODES:
                        base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
                    if self.armed:
                        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
                    state = (mav.MAV_STATE_CRITICAL if (self.fs_pilot or self.fs_gcs) else
                             mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY)
                    link.send(m.heartbeat_send, mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, state)
            elif msg_id == mav.MAVLINK_MSG_ID_SYS_STATUS:
                link.send(m.sys_status_send, 0, 0, 0, 500, 16000, -1, -1, 0, 0, 0, 0, 0, 0)
            elif msg_id == mav.MAVLINK_MSG_ID_ATTITUDE:
                st = state_parts(self._delayed_state(now))
                link.send(m.attitude_send, boot_ms, 0.0, 0.0, wrap(st.psi), 0.0, 0.0, st.r)
            elif msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                if not self._ekf_origin(now):
                    continue  # no origin, no local position
                st = state_parts(self._delayed_state(now))
                c, s = math.cos(st.psi), math.sin(st.psi)
                # z, vz down positive: the plant's D and, the vehicle level, D' = w (0 for a 3-DOF plant)
                link.send(m.local_position_ned_send, boot_ms, st.N, st.E, st.D, c * st.u - s * st.v, s * st.u + c * st.v, st.w)
            elif msg_id == mav.MAVLINK_MSG_ID_RC_CHANNELS:
                ch = list(self.radio_in)
                link.send(m.rc_channels_send, boot_ms, 16, *ch, 0, 0, 255)
            elif msg_id == mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
                pwm = (list(self.pwm) + [0] * 8)[:8]  # the frame's motors (6 vectored, 8 vectored_6dof), 0 for the rest
                link.send(m.servo_output_raw_send, int((now - self.t0) * 1e6) & 0xFFFFFFFF, 0, *pwm[:8])
