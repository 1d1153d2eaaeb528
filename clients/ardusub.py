"""ArduSub <-> phtrack conversions for the MAVLink bridge (issue 5), as pure functions.

- nav: LOCAL_POSITION_NED (x north, y east, z down, vx, vy, vz in the local NED frame) and
  ATTITUDE (yaw, yawspeed) -> eta = [N, E, psi] and the body-frame nu = R(psi)^T [vx, vy, r],
  or for a 4-DOF vehicle eta = [N, E, D, psi], nu = [u, v, w, r] with D = z and w = vz (the
  vehicle assumed level, as the law's J(psi) does: body z is earth down, so D' = w exactly);
- clocks: ArduSub's time_boot_ms mapped to the local clock by the smallest observed
  offset (the sample with the least transport delay bounds it), giving each sample's age;
- pilot input: a wrench or RC PWM -> RC_CHANNELS_OVERRIDE channel values (channels 1-8;
  3 throttle neutral for a 3-DOF vehicle, driven for a 4-DOF one), the release values of the MAVLink spec,
  and MANUAL_CONTROL axes in ArduSub's convention (z in [0, 1000] with 500 neutral);
- the bridge's rules (issue 10): when to send pilot input at all (OverridePolicy), which
  RC_CHANNELS values it did not send (foreign_channel), the stale/exit actions, telemetry
  rates below what was asked, failsafe STATUSTEXTs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.law import wrap_angle as wrap  # one heading wrap for the whole project
from service.rc_channels import NEUTRAL, NEUTRAL8, clamp_pwm  # noqa: F401 (NEUTRAL8 re-exported)

NEUTRAL_PWM = NEUTRAL  # service.rc_channels
RC_RELEASE = 0  # RC_CHANNELS_OVERRIDE, channels 1-8: 0 hands the channel back to the RC radio
RC_IGNORE = 65535  # UINT16_MAX: leave the channel as it is
MANUAL_LIMIT = 1000
MANUAL_Z_NEUTRAL = 500  # ArduSub reads z in [0, 1000] with 500 neutral (the spec says [-1000, 1000])


# ArduSub's custom modes (HEARTBEAT.custom_mode, MAV_CMD_DO_SET_MODE param2)
# (ArduSub/mode.h, enum class Mode::Number)
MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "CIRCLE": 7, "SURFACE": 9, "POSHOLD": 16,
         "MANUAL": 19, "MOTOR_DETECT": 20, "SURFTRAK": 21}


def mode_name(custom_mode) -> str | None:
    """"MANUAL" for 19, "mode 42" for a number ArduSub does not define here, None for None."""
    if custom_mode is None:
        return None
    return next((k for k, v in MODES.items() if v == custom_mode), f"mode {custom_mode}")


def nav_from_mavlink(x: float, y: float, vx: float, vy: float, yaw: float, yawspeed: float,
                     z: float | None = None, vz: float | None = None):
    """(eta, nu) from LOCAL_POSITION_NED and ATTITUDE: velocities turned into the body frame.

    With z and vz (a 4-DOF vehicle): eta = (N, E, D, psi), nu = (u, v, w, r), D = z and w = vz, both down positive.
    The law's J(psi) rotates only N and E (FOUR_DOF.md: the vehicle level), so w = vz keeps D' = w; ATTITUDE's roll
    and pitch are not used (they would mix u and v into w by their sines)."""
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = c * vx + s * vy, -s * vx + c * vy
    if z is None:
        return (x, y, wrap(yaw)), (u, v, yawspeed)
    return (x, y, z, wrap(yaw)), (u, v, vz, yawspeed)


@dataclass(frozen=True)
class BootClock:
    """Maps the vehicle's time since boot to the local monotonic clock.

    offset = min over samples of (local receive time - boot time): the least-delayed
    sample bounds the true offset from above, so sample ages are never underestimated by
    more than that sample's own delay. A reboot (boot time going backwards) starts afresh.
    The bound creeps up by DRIFT (200 ppm of the time between samples) so that a vehicle
    clock running slower than ours is followed instead of leaving the offset behind
    (a crystal is good to ~50 ppm); a faster one lowers the minimum by itself.
    """

    offset: float = math.inf
    last_boot_s: float = -math.inf
    DRIFT = 2e-4

    def observe(self, time_boot_ms: int, local_rx: float) -> "BootClock":
        boot = time_boot_ms / 1000.0
        if boot < self.last_boot_s:  # the vehicle rebooted
            return BootClock(local_rx - boot, boot)
        crept = self.offset + self.DRIFT * max(0.0, boot - self.last_boot_s) if self.last_boot_s > -math.inf else self.offset
        return BootClock(min(crept, local_rx - boot), boot)

    def local_time(self, time_boot_ms: int) -> float:
        return time_boot_ms / 1000.0 + self.offset

    def age(self, time_boot_ms: int, now: float) -> float:
        return now - self.local_time(time_boot_ms)


def rc_override(pwm8, heave: bool = False) -> tuple[int, ...]:
    """RC_CHANNELS_OVERRIDE values for channels 1-8 from the daemon's cmd/rc PWM.

    Channels 4 (yaw), 5 (forward), 6 (lateral) as commanded, and channel 3 (throttle) for a
    4-DOF vehicle (heave), clamped to 1100-1900; 1 (pitch), 2 (roll) and 7-8 always neutral
    (the vehicle is kept level: roll and pitch are not controlled), and 3 neutral for a 3-DOF one.
    """
    out = list(NEUTRAL8)
    for ch in ((2, 3, 4, 5) if heave else (3, 4, 5)):  # 0-based: channels (3,) 4, 5, 6
        out[ch] = clamp_pwm(pwm8[ch])
    return tuple(out)


def rc_release() -> tuple[int, ...]:
    """Channels 1-8 handed back: ArduSub's own failsafes then govern."""
    return (RC_RELEASE,) * 8


def manual_control(forward: float, lateral: float, yaw: float) -> tuple[int, int, int, int]:
    """MANUAL_CONTROL (x, y, z, r) from normalised inputs in [-1, 1]; z (heave) neutral."""
    def axis(v: float) -> int:
        v = 0.0 if not math.isfinite(v) else max(-1.0, min(1.0, v))
        return int(round(v * MANUAL_LIMIT))
    return axis(forward), axis(lateral), MANUAL_Z_NEUTRAL, axis(yaw)


def manual_control_for(pwm8, js_gain: float, heave: bool = False) -> tuple[int, int, int, int]:
    """MANUAL_CONTROL (x, y, z, r) that makes ArduSub's channels 5, 6, 4 (and 3) what rc_override(pwm8) would set.

    ArduSub turns MANUAL_CONTROL into overrides (ArduSub/joystick.cpp,
    Sub::transform_manual_control_to_rc_override): channel = 1500 + axis * 0.4 * gain, gain
    being JS_GAIN (0.5 by default, so +-1000 reaches only +-200 us); the axis is clamped to
    +-1000, so what JS_GAIN cannot reach is not reached. Throttle: channel 3 = 1500 + (z - 500) *
    0.8 * gain * JS_THR_GAIN with z in [0, 1000] (JS_THR_GAIN taken as its default, 1).
    """
    ch = rc_override(pwm8, heave)
    scale = 0.4 * js_gain
    thr_scale = 0.8 * js_gain

    def axis(p: int) -> int:
        return int(max(-MANUAL_LIMIT, min(MANUAL_LIMIT, round((p - NEUTRAL_PWM) / scale))))
    z = int(max(0, min(MANUAL_LIMIT, round(MANUAL_Z_NEUTRAL + (ch[2] - NEUTRAL_PWM) / thr_scale))))
    return axis(ch[4]), axis(ch[5]), z, axis(ch[3])


def manual_control_channels(x: int, y: int, z: int, r: int, js_gain: float) -> tuple[int, ...]:
    """Channels 1-8 as ArduSub sets them from one MANUAL_CONTROL (joystick.cpp, as above):
    pitch and roll neutral (no trim), throttle 1500 at z = 500, yaw/forward/lateral 1500 + axis * 0.4 * gain
    (truncated to an integer and clamped to 1100-1900), camera pan and tilt 1500."""
    scale = 0.4 * js_gain

    def ch(v: float) -> int:
        return clamp_pwm(v * scale + NEUTRAL_PWM)
    throttle_scale = 0.8 * js_gain  # JS_THR_GAIN 1
    thr = clamp_pwm(z * throttle_scale + NEUTRAL_PWM - MANUAL_Z_NEUTRAL * throttle_scale)
    return (NEUTRAL_PWM, NEUTRAL_PWM, thr, ch(r), ch(x), ch(y), NEUTRAL_PWM, NEUTRAL_PWM)


# ----------------------------------------------------------------------------- the bridge's rules

ACTIONS = ("disarm", "hold_neutral")  # or a mode name (MODES)


def action_error(value) -> str | None:
    """None if `value` is a valid on_stale / on_exit action, else what is wrong."""
    if isinstance(value, str) and (value in ACTIONS or value in MODES):
        return None
    return f"must be disarm, hold_neutral or an ArduSub mode ({', '.join(MODES)}), got {value!r}"


@dataclass(frozen=True)
class OverridePolicy:
    """When the bridge sends pilot input at all, and when its stale action is due.

    Every RC_CHANNELS_OVERRIDE or MANUAL_CONTROL from the GCS counts as pilot input
    (ArduSub/GCS_MAVLink_Sub.cpp, GCS_MAVLINK_Sub::handle_message: failsafe.last_pilot_input_ms),
    release values too, so a bridge that always sends keeps ArduSub's pilot-input failsafe
    (ArduSub/failsafe.cpp, Sub::failsafe_pilot_input_check) from ever firing. Phases:
    "sending" while there is something to say (the daemon's fresh commands, or neutral while
    arming); "neutral" once that stops (neutral sticks, at once) for `after_s`; then the stale
    action is due once and the bridge goes "silent": nothing is sent, ArduSub keeps the last
    (neutral) values (RC_Channel::update does not touch radio_in after RC_OVERRIDE_TIME), and its
    own failsafes govern.
    """

    after_s: float
    phase: str = "silent"
    since: float = -math.inf

    def step(self, now: float, commanded) -> tuple["OverridePolicy", tuple | None, bool]:
        """commanded: channels 1-8 to send now, or None when there is nothing to say.
        Returns (next policy, channels to send or None, whether the stale action is due now)."""
        if commanded is not None:
            return OverridePolicy(self.after_s, "sending", now), tuple(commanded), False
        if self.phase == "sending":
            return OverridePolicy(self.after_s, "neutral", now), NEUTRAL8, False
        if self.phase == "neutral":
            if now - self.since >= self.after_s:
                return OverridePolicy(self.after_s, "silent", now), None, True
            return self, NEUTRAL8, False
        return self, None, False


def foreign_channel(seen, stamp: float, sent, window_s: float = 0.2, tol_us: int = 2, idle=NEUTRAL8,
                    received: float | None = None):
    """The first of channels 1-8 on RC_CHANNELS that this bridge did not send, or None.

    seen: the channel values (chan1_raw...); stamp: when the vehicle sampled them, on the local
    clock; sent: [(local send time, channels 1-8)], oldest first. What the vehicle applies at
    `stamp` is one of the values sent within `window_s` before it (the uplink's latency) or the
    last one before those (ArduSub keeps the last override); when nothing was sent in that
    window, `idle` is also expected (neutral: the bridge always ends with neutral). 0 and UINT16_MAX
    (no value, or a channel the caller checks otherwise) are skipped, in `seen` and in what was sent.
    `received` (the sample's local arrival): the window runs to it, not only to `stamp`: the sample was
    taken before it arrived, and a stamp mapped from the vehicle's clock can be early (a SITL's
    time_boot_ms falls behind the wall in host stalls; BootClock follows a slow clock at 200 ppm only).
    Returns (channel number, value seen, nearest value expected).
    """
    end = max(stamp, received if received is not None else stamp)
    in_window = [c for t, c in sent if stamp - window_s <= t <= end + 0.02]
    before = [c for t, c in sent if t < stamp - window_s][-1:]
    cands = in_window + before + ([] if in_window else [idle])
    for i, v in enumerate(tuple(seen)[:8]):
        if v in (RC_RELEASE, RC_IGNORE):
            continue
        want = [c[i] for c in cands if c[i] not in (RC_RELEASE, RC_IGNORE)]
        if want and all(abs(v - e) > tol_us for e in want):
            return i + 1, int(v), int(min(want, key=lambda e: abs(v - e)))
    return None


def received_rate(times, now: float, window_s: float = 2.0) -> float:
    """Messages per second over the last `window_s` (times: local receive times)."""
    return sum(1 for t in times if now - window_s <= t <= now) / window_s


def low_rates(times_by_msg: dict, now: float, asked_hz: dict, fraction: float = 0.8, window_s: float = 2.0) -> dict:
    """{message: rate} for the messages received below fraction * their asked rate (asked_hz: {message: Hz})
    over the last window_s."""
    rates = {k: received_rate(v, now, window_s) for k, v in times_by_msg.items()}
    return {k: r for k, r in rates.items() if r < fraction * asked_hz[k]}


def percentiles(values, qs=(50, 99)) -> dict | None:
    """{"p50": ..., "p99": ...} (nearest rank), or None without values."""
    v = sorted(values)
    if not v:
        return None
    return {f"p{q}": float(v[min(len(v) - 1, max(0, math.ceil(q / 100 * len(v)) - 1))]) for q in qs}


# STATUSTEXTs ArduSub sends when a failsafe fires (ArduSub/failsafe.cpp; AP_BattMonitor for the battery)
FAILSAFE_TEXTS = ("lost manual control", "heartbeat lost", "failsafe", "leak detected", "ekf bad", "crash detected",
                  "depth sensor error", "internal pressure critical", "internal temperature critical", "battery")


def is_failsafe_text(text: str) -> bool:
    t = text.lower()
    return not t.startswith(("prearm", "arm:")) and any(s in t for s in FAILSAFE_TEXTS)
