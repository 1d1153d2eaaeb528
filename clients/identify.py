"""`phtrack identify --mavlink URL`: the effective 3- or 4-DOF model of an ArduSub vehicle, from steps.

ArduSub's MANUAL mode turns a stick into motor outputs through its frame's mixing, and the
thrusters' thrust is quadratic in the motor output with a dead zone (service/rc_map.py).
This drives a short, bounded sequence per DOF (surge on channel 5, sway on 6, yaw on 4, and
for a 4-DOF `--vehicle` heave on channel 3, the throttle, with w = vz from LOCAL_POSITION_NED):
+step, neutral, -step, neutral, each `step_s` long, with RC overrides, while recording the
body-frame velocity from ATTITUDE / LOCAL_POSITION_NED. The force of each step is what
that chain delivers for the vehicle file's thrusters and frame (`--vehicle`, `--frame`),
so the fit is in newtons, per DOF:

    m v' + d1 v + d2 |v| v = tau(u)        (least squares on the recorded samples)

(heave adds a constant b, the net buoyancy W - B, down positive: m w' + d1 w + d2 |w| w = tau + b)
and does not depend on the step size when the curve is right (a fit in stick units
does: the force is quadratic in the stick). The fit quality is the normalised RMS error
of the fitted model simulated on the same input. It writes a vehicle TOML with the
fitted model and the vehicle file's thrusters, for `[rc] thrust_scale = 1.0`.
Nothing moves before navigation arrives (no LOCAL_POSITION_NED until ArduSub's EKF has an
origin); the vehicle is armed for the sequence, GCS heartbeats keep ArduSub's GCS
failsafe quiet, and on the way out, error or not, the sticks go neutral and the vehicle
is disarmed. Failures are one line and exit 2.

Heave needs free water (issue 22): at the surface the up-steps end against it (SIM_Submarine fades the buoyancy
out over the hull's height, a real hull leaves the water), and the fit then took 0.77 kg for 32 kg, a 192 ms
delay, NRMSE 0.156. So a 4-DOF vehicle first dives to `--depth` in MANUAL (a bounded PD on the throttle), holds
that depth with the throttle while surge, sway and yaw are stepped (the vectored_6dof frame's vertical motors
move nothing else), is brought back to it before the heave steps, and the heave steps' data are refused if the
vehicle came within SURFACE_CLEARANCE_M of the surface. A fit is checked (fit_problems: NRMSE, delay, the model's
physical plausibility, the surface); with any problem the file is not written without `--force`, exit 1.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from clients.ardusub import MODES, nav_from_mavlink, rc_override
from service import validate
from service.config import ConfigError, load_vehicle
from service.rc_channels import NEUTRAL, NEUTRAL8, STICK_US
from service.rc_map import FRAMES, RcMap, make_rc_map, wrench_from_sticks

DOFS = (("surge", 4), ("sway", 5), ("yaw", 3))  # (name, 0-based RC channel index)
DOFS_4 = (("surge", 4), ("sway", 5), ("heave", 2), ("yaw", 3))  # heave: channel 3, the throttle
THROTTLE = 2  # 0-based channel 3
DEFAULT_DEPTH_M = 5.0  # m: the heave steps' +-1-2 m stay clear of the surface, in water any pool or ROV has

# What a fit must meet to be written without --force (issue 22: 0.77 kg, 192 ms, NRMSE 0.156 from the surface).
# The face's fits are NRMSE 0.01-0.03 with a 35-60 ms delay (its SIM_NAV_DELAY_MS and the thrusters' lag); a real
# ArduSub's EKF and telemetry add 30-60 ms. 0.1 is several times any clean fit, and a 150 ms lag is no vehicle's
# estimator: it is a model fitted to something other than free motion (the surface, a tether, a wall).
NRMSE_MAX = 0.10
DELAY_MAX_S = 0.15
SURFACE_CLEARANCE_M = 0.5  # m: shallower than this during the heave steps, their data meet the surface
DEPTH_KP_US_M = 300.0  # throttle PD to reach and hold a depth: us per m of depth error ...
DEPTH_KD_US_M_S = 400.0  # ... and per m/s of heave speed (the BlueROV2: ~30 N/m, 40 N s/m; it stops ~0.2 m short of
# the target against its 2 N of buoyancy, the motors' 25 us dead zone and 40 us for 2 N)
DIVE_TOLERANCE_M, DIVE_SETTLED_S, DIVE_TIMEOUT_S = 0.3, 1.0, 120.0


def depth_throttle(depth: float, w: float, target: float, limit_us: float) -> int:
    """Channel 3's PWM that brings the vehicle to `target` depth (m, down positive; w down positive): a PD, bounded
    to `limit_us` from neutral (the steps' own bound). Throttle above neutral pushes up."""
    push_down = DEPTH_KP_US_M * (target - depth) - DEPTH_KD_US_M_S * w
    return int(round(NEUTRAL - max(-limit_us, min(limit_us, push_down))))


def fit_problems(fits: dict, min_depth: float | None = None, vehicle_problems: list[str] = ()) -> list[str]:
    """Why a fit is not one to write (each a line naming the DOF, the value and the bound): NRMSE over NRMSE_MAX, a
    delay over DELAY_MAX_S, heave steps within SURFACE_CLEARANCE_M of the surface (min_depth, m), and the model's
    implausibilities (service.tuning.implausible of the vehicle it makes)."""
    out = []
    for name, f in fits.items():
        if f["nrmse"] > NRMSE_MAX:
            out.append(f"{name}: NRMSE {f['nrmse']:.3f}, over {NRMSE_MAX:g}: the fitted model does not reproduce the motion")
        if f["delay_s"] > DELAY_MAX_S:
            out.append(f"{name}: fitted delay {1e3 * f['delay_s']:.0f} ms, over {1e3 * DELAY_MAX_S:.0f} ms: no estimator "
                       "lags that much; the motion was not free")
    if min_depth is not None and "heave" in fits and min_depth < SURFACE_CLEARANCE_M:
        out.append(f"heave: the steps came to {min_depth:.2f} m of the surface (under {SURFACE_CLEARANCE_M:g} m): an "
                   "up-step there ends against it; identify deeper (--depth)")
    return out + list(vehicle_problems)


def _fit(t: np.ndarray, u: np.ndarray, v: np.ndarray, offset: bool = False) -> tuple[float, float, float, float, float]:
    """(m, d1, d2, b, residual) of m v' + d1 v + d2 |v| v = u + b by least squares, dampings kept >= 0
    (b, a constant force such as the net buoyancy, only with `offset`; else 0)."""
    dv = np.gradient(v, t)
    cols = [dv, v, np.abs(v) * v] + ([-np.ones_like(v)] if offset else [])
    A = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(A, u, rcond=None)
    full = np.zeros(4)
    full[:len(coef)] = coef
    if full[1] < 0.0 or full[2] < 0.0:  # a damping must dissipate: refit without the offending term
        keep = [0] + [i for i in (1, 2) if full[i] >= 0.0] + ([3] if offset else [])
        sub, *_ = np.linalg.lstsq(A[:, keep], u, rcond=None)
        full = np.zeros(4)
        full[keep] = sub
    m, d1, d2, b = (float(c) for c in full)
    return m, d1, d2, b, float(np.sum((A @ full[:A.shape[1]] - u) ** 2))


def fit_dof(t: np.ndarray, u: np.ndarray, v: np.ndarray, max_delay_s: float = 0.2, offset: bool = False) -> dict:
    """(m, d1, d2) of m v' + d1 v + d2 |v| v = u (+ b with `offset`), the input's delay, and the NRMSE of the fitted model.

    Over one step's speed range d1 and d2 trade against each other; the damping force they
    give up to `v_max` (the largest |v| seen, also returned) is what the data pins down.

    The velocity reaches us late (ArduSub's estimator, the telemetry, the thrusters' lag):
    the input is shifted by each delay from 0 to `max_delay_s` (2 ms steps) and the delay
    whose fit leaves the least residual is kept, so the mass is not biased by the lag.
    """
    best = None
    for delay in np.arange(0.0, max_delay_s + 1e-9, 0.002):
        ud = np.interp(t - delay, t, u, left=0.0) if delay > 0 else u
        m, d1, d2, b, res = _fit(t, ud, v, offset)
        if best is None or res < best[4]:
            best = (m, d1, d2, float(delay), res, ud, b)
    m, d1, d2, delay, _, u, b = best
    sim = np.zeros_like(v)
    sim[0] = v[0]
    for k in range(1, len(t)):  # the fitted model on the same (shifted) input
        dt = t[k] - t[k - 1]
        sim[k] = sim[k - 1] + dt * (u[k - 1] + b - d1 * sim[k - 1] - d2 * abs(sim[k - 1]) * sim[k - 1]) / m
    span = float(np.ptp(v)) or 1.0
    return {"m": m, "d1": d1, "d2": d2, "b": b, "delay_s": delay, "nrmse": float(np.sqrt(np.mean((sim - v) ** 2)) / span),
            "samples": int(len(t)), "v_max": float(np.max(np.abs(v)))}


def in_time_order(rows: list[tuple[float, float, float]]) -> tuple[np.ndarray, int]:
    """Rows (t, force, nu) with t strictly increasing, and how many were dropped: a sample stamped at or
    before the one kept before it (a repeat, a reordered burst) has no velocity derivative to give."""
    kept, last = [], -np.inf
    for r in rows:
        if r[0] > last:
            kept.append(r)
            last = r[0]
    return np.array(kept).reshape(-1, 3), len(rows) - len(kept)


def relabel_with_vehicle_input(data: np.ndarray, seen_rc: list[tuple[float, int]], dof: int, rc: RcMap) -> np.ndarray:
    """Rows (t, force, nu) with the force the vehicle was given at t: the newest RC_CHANNELS value of
    the DOF's channel at or before t, both on the vehicle's clock.

    The force sent is taken when this process reads the sample; on a busy machine it can read a
    burst late, and the samples just before a step would be given the new force.
    """
    t_rc = np.array([t for t, _ in seen_rc])
    order = np.argsort(t_rc, kind="stable")
    t_rc = t_rc[order]
    force_rc = np.empty(len(seen_rc))
    for i, k in enumerate(order):
        stick = [0.0] * len(rc.dofs)
        stick[dof] = (seen_rc[k][1] - NEUTRAL) / STICK_US
        force_rc[i] = wrench_from_sticks(stick, rc)[dof]
    keep = data[:, 0] >= t_rc[0]  # before the first report the input is not known
    out = data[keep].copy()
    out[:, 1] = force_rc[np.searchsorted(t_rc, out[:, 0], side="right") - 1]
    return out


def _float(v: float) -> str:
    """A TOML float (6 digits): 0 is written 0.0, as every other entry of the file's matrices."""
    t = f"{v:.6g}"
    return t if any(c in t for c in ".en") else t + ".0"


def _diag(values) -> str:
    n = len(values)
    return "[" + ", ".join("[" + ", ".join(_float(v) if i == j else "0.0" for j in range(n)) + "]"
                           for i, v in enumerate(values)) + "]"


def vehicle_toml(name: str, fits: dict, url: str, vehicle_file: Path) -> str:
    dofs = DOFS_4 if "heave" in fits else DOFS
    m = [fits[d]["m"] for d, _ in dofs]
    d1 = [fits[d]["d1"] for d, _ in dofs]
    d2 = [fits[d]["d2"] for d, _ in dofs]
    q = ", ".join(f"{d}: NRMSE {fits[d]['nrmse']:.3f}" for d, _ in dofs)
    four = ""
    if "heave" in fits:
        four = ('dof = ["surge", "sway", "heave", "yaw"]\n')
    buoy = f"net_buoyancy_n = {fits['heave']['b']:.6g}          # fitted: weight - buoyancy, N, down positive\n" if "heave" in fits else ""
    text = Path(vehicle_file).read_text()
    thrusters = text[text.index("[[thrusters]]"):] if "[[thrusters]]" in text else ""
    return f"""# Identified by `phtrack identify --mavlink {url}` on {time.strftime('%Y-%m-%d %H:%M')}.
# Forces in newtons through ArduSub's mixing and the thrusters' quadratic curve of
# {vehicle_file}, whose thrusters are copied below: use it with [rc] thrust_scale = 1.0.
# Fit quality (normalised RMS error of the fitted model's velocity): {q}.

[vehicle]
name = "{name}"
source = "phtrack identify, {url}"
{four}
[model]
M = {_diag(m)}
D_linear = {_diag(d1)}
D_speed = {_diag(d2)}
{buoy}
{thrusters}"""


class IdentifyError(RuntimeError):
    """A one-line reason identification could not run or finish."""


def _heartbeat(conn, mav) -> None:
    conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)


def _wait_ack(conn, mav, command: int, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if ack is not None and ack.command == command:
            return ack
    return None


def identify(url: str, step_pwm: int, step_s: float, rc: RcMap, rate_hz: float = 50.0, nav_timeout_s: float = 60.0,
             say=print, depth_m: float = 0.0) -> dict:
    """The fits per DOF (fit_dof), and for a 4-DOF vehicle "_min_heave_depth": the shallowest depth during the heave
    steps. depth_m > 0 (4 DOF): dive there first and hold it (module docstring)."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mav

    if not 20 <= step_pwm <= 300:
        raise ValueError("--step-pwm must be in [20, 300] us: a bounded excitation")
    if not 0.5 <= step_s <= 30.0:
        raise ValueError("--step-s must be in [0.5, 30] s")
    conn = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="ardupilotmega")
    heave = "heave" in rc.dofs  # a 4-DOF vehicle: heave steps on channel 3 too
    target, armed = None, False
    try:
        deadline = time.monotonic() + 30.0
        hb = None
        while hb is None and time.monotonic() < deadline:
            _heartbeat(conn, mav)
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if m is not None and m.get_srcComponent() == 1 and m.autopilot != mav.MAV_AUTOPILOT_INVALID:
                hb = m  # the autopilot, not a companion computer on the same system id
        if hb is None or hb.type != mav.MAV_TYPE_SUBMARINE:
            raise IdentifyError(f"no ArduSub vehicle at {url}" + ("" if hb is None else f" (MAV_TYPE {hb.type})"))
        target = hb.get_srcSystem()
        # RC_CHANNELS too: the input as the vehicle saw it, stamped on the vehicle's clock like the nav
        for msg_id in (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_RC_CHANNELS):
            conn.mav.command_long_send(target, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / rate_hz, 0, 0, 0, 0, 0)
        # nothing moves blind: wait for navigation first
        say(f"identify: waiting for navigation (LOCAL_POSITION_NED) from system {target}")
        deadline, next_hb, seen = time.monotonic() + nav_timeout_s, 0.0, set()
        while seen != {"ATTITUDE", "LOCAL_POSITION_NED"} and time.monotonic() < deadline:
            if time.monotonic() >= next_hb:
                _heartbeat(conn, mav)
                next_hb = time.monotonic() + 1.0
            m = conn.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED"], blocking=True, timeout=0.2)
            if m is not None and m.get_srcSystem() == target:
                seen.add(m.get_type())
        if "LOCAL_POSITION_NED" not in seen:
            raise IdentifyError(f"no LOCAL_POSITION_NED from the vehicle within {nav_timeout_s:g} s (ArduSub's EKF has no "
                                "origin yet, or no position source): not arming")
        if "ATTITUDE" not in seen:
            raise IdentifyError(f"no ATTITUDE from the vehicle within {nav_timeout_s:g} s: not arming")
        conn.mav.command_long_send(target, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, MODES["MANUAL"], 0, 0, 0, 0, 0)
        ack = _wait_ack(conn, mav, mav.MAV_CMD_DO_SET_MODE, 3.0)
        if ack is None or ack.result != mav.MAV_RESULT_ACCEPTED:
            raise IdentifyError(f"MANUAL mode refused ({'no answer' if ack is None else f'MAV_RESULT {ack.result}'})")
        conn.mav.rc_channels_override_send(target, 1, *rc_override(NEUTRAL8))  # sticks neutral before arming
        conn.mav.command_long_send(target, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = _wait_ack(conn, mav, mav.MAV_CMD_COMPONENT_ARM_DISARM, 3.0)
        if ack is None or ack.result != mav.MAV_RESULT_ACCEPTED:
            raise IdentifyError(f"arming refused ({'no answer' if ack is None else f'MAV_RESULT {ack.result}'})")
        armed = True
        dofs = DOFS_4 if heave else DOFS
        state = {"att": None, "z": None, "vz": None, "next_hb": next_hb}

        def pump(timeout: float):
            """One message: keep the heartbeat, the latest attitude and depth; a disarm is an error."""
            now = time.monotonic()
            if now >= state["next_hb"]:
                _heartbeat(conn, mav)
                state["next_hb"] = now + 1.0
            m = conn.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED", "HEARTBEAT", "RC_CHANNELS"], blocking=True,
                                timeout=timeout)
            if m is None or m.get_srcSystem() != target:
                return None
            if m.get_type() == "HEARTBEAT":
                if m.get_srcComponent() == 1 and not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
                    raise IdentifyError("the vehicle disarmed itself during identification")
            elif m.get_type() == "ATTITUDE":
                state["att"] = (m.yaw, m.yawspeed)
            elif m.get_type() == "LOCAL_POSITION_NED":
                state["z"], state["vz"] = m.z, m.vz
            return m

        def settle_at(depth: float, why: str):
            """Sticks neutral but the throttle, which brings the vehicle to `depth` and holds it there a while."""
            say(f"identify: {why} to {depth:g} m (now {state['z'] if state['z'] is not None else float('nan'):.2f} m)")
            deadline, settled_since, next_send = time.monotonic() + DIVE_TIMEOUT_S, None, 0.0
            while True:
                now = time.monotonic()
                if now > deadline:
                    raise IdentifyError(f"could not reach {depth:g} m depth within {DIVE_TIMEOUT_S:g} s (at "
                                        f"{state['z']:.2f} m): not stepping heave near the surface")
                if now >= next_send and state["z"] is not None:
                    pwm = list(NEUTRAL8)
                    pwm[THROTTLE] = depth_throttle(state["z"], state["vz"], depth, step_pwm)
                    conn.mav.rc_channels_override_send(target, 1, *rc_override(pwm, heave))
                    next_send = now + 1.0 / rate_hz
                pump(0.05)
                if state["z"] is None:
                    continue
                if abs(state["z"] - depth) < DIVE_TOLERANCE_M and abs(state["vz"]) < 0.1:
                    settled_since = settled_since or now
                    if now - settled_since >= DIVE_SETTLED_S:
                        return
                else:
                    settled_since = None

        hold = heave and depth_m > 0.0
        if hold:
            while state["z"] is None:
                pump(0.2)
            depth_m = max(depth_m, float(state["z"]))  # deeper already: hold it there, do not rise to it
            settle_at(depth_m, "diving")
        say(f"identify: armed; {len(dofs)} DOFs x 4 steps of {step_s:g} s at +-{step_pwm} us")
        fits, recorded = {}, []
        min_heave_depth = None
        for name, ch in dofs:
            rows, seen_rc = [], []
            dof = rc.dofs.index(name)
            if hold and name == "heave":
                settle_at(depth_m, "back")
            # heave: down first (a buoyant vehicle near the surface would break it going up first)
            for level in ((-1, 0, 1, 0) if name == "heave" else (1, 0, -1, 0)):
                pwm = list(NEUTRAL8)
                pwm[ch] = NEUTRAL + level * step_pwm
                stick = [0.0] * len(rc.dofs)
                stick[dof] = level * step_pwm / STICK_US
                force = wrench_from_sticks(stick, rc)[dof]
                end = time.monotonic() + step_s
                next_send = 0.0
                while time.monotonic() < end:
                    now = time.monotonic()
                    if now >= next_send:
                        if hold and name != "heave" and state["z"] is not None:  # the other DOFs' steps at depth
                            pwm[THROTTLE] = depth_throttle(state["z"], state["vz"], depth_m, step_pwm)
                        conn.mav.rc_channels_override_send(target, 1, *rc_override(pwm, heave))
                        next_send = now + 1.0 / rate_hz
                    m = pump(0.05)
                    if m is None:
                        continue
                    if m.get_type() == "RC_CHANNELS":
                        seen_rc.append((m.time_boot_ms / 1000.0, getattr(m, f"chan{ch + 1}_raw")))
                    elif m.get_type() == "LOCAL_POSITION_NED" and state["att"] is not None:
                        _, nu = nav_from_mavlink(m.x, m.y, m.vx, m.vy, *state["att"], *((m.z, m.vz) if heave else (None, None)))
                        rows.append((m.time_boot_ms / 1000.0, force, nu[dof]))
                        if name == "heave":
                            min_heave_depth = m.z if min_heave_depth is None else min(min_heave_depth, m.z)
            recorded.append((name, ch, dof, rows, seen_rc))
        # fitted once the steps are over: a fit between two DOFs' steps sent no pilot input for as long as it took,
        # and a loaded machine took ArduSub's FS_PILOT_TIMEOUT (3 s) to fit, which disarms
        conn.mav.rc_channels_override_send(target, 1, *rc_override(NEUTRAL8))
        for name, ch, dof, rows, seen_rc in recorded:
            data, dropped = in_time_order(rows)
            if len(data) < 20:
                raise IdentifyError(f"only {len(data)} navigation samples during the {name} steps: too few to fit")
            if dropped:
                say(f"  {name}: {dropped} navigation samples dropped, stamped at or before the one before them")
            if len(seen_rc) >= 4 * step_s:  # the vehicle reports its input: label each nav sample with it
                data = relabel_with_vehicle_input(data, seen_rc, dof, rc)
            else:
                say(f"  {name}: no RC_CHANNELS from the vehicle; the steps are timed by when they were sent (less exact on a busy machine)")
            fits[name] = fit_dof(data[:, 0], data[:, 1], data[:, 2], offset=True)
            f = fits[name]
            if not (f["m"] > 0.0 and all(np.isfinite([f["m"], f["d1"], f["d2"]]))):
                raise IdentifyError(f"the {name} fit is not a vehicle (m {f['m']:.4g}, d1 {f['d1']:.4g}, d2 {f['d2']:.4g}): "
                                    "too little motion? try a larger --step-pwm or a longer --step-s")
            extra = f", net buoyancy {f['b']:.3g} N (down +)" if name == "heave" else ""
            if name == "heave":
                extra += f", depth {min_heave_depth:.2f} m at the shallowest"
            say(f"  {name}: m {f['m']:.4g}, d1 {f['d1']:.4g}, d2 {f['d2']:.4g} (N, N m){extra}, delay {1e3 * f['delay_s']:.0f} ms, NRMSE {f['nrmse']:.3f}, "
                f"{f['samples']} samples, |v| up to {f['v_max']:.3g}")
        if heave:
            fits["_min_heave_depth"] = min_heave_depth
        return fits
    finally:
        try:
            if target is not None:
                conn.mav.rc_channels_override_send(target, 1, *rc_override(NEUTRAL8))
                if armed:
                    conn.mav.command_long_send(target, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
                    _wait_ack(conn, mav, mav.MAV_CMD_COMPONENT_ARM_DISARM, 2.0)
        except OSError:
            pass
        conn.close()


def add_parser(sub) -> None:
    p = sub.add_parser("identify", help="fit the 3- or 4-DOF model of an ArduSub vehicle from bounded steps")
    p.add_argument("--mavlink", required=True, metavar="URL")
    p.add_argument("--out", type=Path, default=Path("out/identified.toml"), help="vehicle TOML to write")
    p.add_argument("--name", default="identified")
    p.add_argument("--step-pwm", type=_step_pwm, default=100, help="step size, us from neutral (20-300, default 100)")
    p.add_argument("--step-s", type=validate.arg(lambda v: validate.in_range(v, 0.5, 30.0, " s")), default=3.0,
                   help="seconds per step (0.5-30, default 3)")
    p.add_argument("--vehicle", type=Path, default=Path(__file__).resolve().parents[1] / "configs/vehicles/bluerov2_heavy.toml",
                   help="vehicle file whose thrusters (layout, limits) the steps' forces come from (default: the BlueROV2 Heavy)")
    p.add_argument("--frame", choices=tuple(FRAMES), default=None,
                   help="ArduSub's frame (default: vectored_6dof for a 4-DOF vehicle, vectored otherwise)")
    p.add_argument("--nav-timeout", type=validate.arg(lambda v: validate.in_range(v, 1.0, 600.0, " s")), default=60.0,
                   help="seconds to wait for navigation before giving up (1-600, default 60)")
    p.add_argument("--depth", type=validate.arg(lambda v: validate.in_range(v, 0.0, 300.0, " m")), default=DEFAULT_DEPTH_M,
                   metavar="M", help=f"4 DOF: dive to this depth first and hold it for the steps (default {DEFAULT_DEPTH_M:g} m; "
                                     "0: stay where it is)")
    p.add_argument("--force", action="store_true", help="write the file even when the fit is poor (exit 1 still)")
    p.set_defaults(func=_main)


def _step_pwm(text: str) -> int:
    """--step-pwm: a whole number of microseconds from neutral, a bounded excitation."""
    v = validate.arg(lambda v: validate.in_range(v, 20, 300, " us") or (None if v == int(v) else "must be whole microseconds"))(text)
    return int(v)


def _identified_vehicle(text: str, path: Path):
    """The vehicle the fit makes, loaded as tune will load it (from the text about to be written)."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d) / path.name
        tmp.write_text(text)
        v = load_vehicle(tmp)
    from dataclasses import replace

    return replace(v, path=path)


def _main(args) -> int:
    from service.tuning import implausible

    problem = validate.mavlink_url(args.mavlink)
    if problem is not None:
        print(f"error: --mavlink {args.mavlink!r} {problem}", file=sys.stderr)
        return 2
    try:
        vehicle = load_vehicle(args.vehicle)
        frame = args.frame or ("vectored_6dof" if vehicle.n == 4 else "vectored")
        rc = make_rc_map(vehicle.thrusters, frame, dof=vehicle.dof)
        fits = identify(args.mavlink, args.step_pwm, args.step_s, rc, nav_timeout_s=args.nav_timeout,
                        depth_m=args.depth if vehicle.n == 4 else 0.0)
        min_depth = fits.pop("_min_heave_depth", None)
        text = vehicle_toml(args.name, fits, args.mavlink, args.vehicle)
        problems = fit_problems(fits, min_depth, implausible(_identified_vehicle(text, args.out)))
        if problems and not args.force:
            for line in problems:
                print(f"error: poor fit: {line}", file=sys.stderr)
            print(f"identify: not writing {args.out} (--force writes it anyway)", file=sys.stderr)
            return 1
        for line in problems:
            print(f"warning: poor fit (--force): {line}", file=sys.stderr)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text if not problems else text.replace("\n\n[vehicle]", "\n# POOR FIT, written with --force:\n"
                                                                   + "".join(f"#   {p}\n" for p in problems) + "\n[vehicle]", 1))
    except (ConfigError, IdentifyError, ValueError, OSError, np.linalg.LinAlgError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 1 if problems else 0
