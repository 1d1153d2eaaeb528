"""Open-loop steps on ArduSub SITL's vehicle and on the face with configs/sim.ardusub_sitl_4dof.toml, side by side.

    flock /tmp/sitl.lock .venv/bin/python -m bench.sitl_compare sitl --instance 0 --out /tmp/sitl.json
    flock /tmp/sitl.lock .venv/bin/python -m bench.sitl_compare face --out /tmp/face.json
    .venv/bin/python -m bench.sitl_compare report /tmp/sitl.json /tmp/face.json
    (--model vectored: the 3-DOF frame and configs/sim.ardusub_sitl.toml, the horizontal steps at the surface, where
    the firmware's vehicle floats and the face's 3-DOF plant has no depth)

`sitl` starts the real firmware (`../shared/ardusub-sitl/run.sh OUTDIR vectored_6dof INSTANCE`), `face` starts
`phtrack sim --config configs/sim.ardusub_sitl_4dof.toml --mavlink ... --mavlink ...` (its own Zenoh ports). Both are
flown by the same schedule from a GCS link (system id 255: heartbeat, MANUAL, arm, RC overrides at 25 Hz) and recorded
by a read-only link (system id 250: no heartbeat, no control; it only asks its own link's message rates):
LOCAL_POSITION_NED and ATTITUDE at 50 Hz (what phtrack's bridge sees) and, on the firmware, SIM_STATE (its physics'
truth: altitude, NED speeds, yaw rate, roll, pitch). Schedule: float at the surface, dive with the throttle to 10 m,
then one stick at a time (forward, lateral, yaw, throttle down and up) held for a few seconds and released, depth held
between the horizontal steps by a P on the throttle (the vertical motors are mixed apart from the horizontal ones in
vectored_6dof), then a climb and a float at the surface. `report` gives per step the steady speed (median of the last
1.5 s held) and the time from the command to 76.2 % of it (tanh(1): the time constant m / (d U) of a quadratic-drag
body from rest), the floating depth, and SIM_Submarine's own figures for each. Needs no phtrack process but the face.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from pymavlink import mavutil

from clients.launch import ROOT, configure, free_port

SITL_DIR = Path(os.environ.get("SITL_DIR", "/work/sitl"))
RUN_SH = Path(os.environ.get("SITL_RUN", "/work/shared/ardusub-sitl/run.sh"))
SIM_CONFIG = {"vectored_6dof": ROOT / "configs" / "sim.ardusub_sitl_4dof.toml",
              "vectored": ROOT / "configs" / "sim.ardusub_sitl.toml"}
GCS_SYSID, OBSERVER_SYSID = 255, 250
CH = {"throttle": 2, "yaw": 3, "forward": 4, "lateral": 5}  # 0-based RC channels (ArduSub: 3, 4, 5, 6)
MANUAL = 19
DEPTH_M = 10.0
# (name, channel, PWM, held s, released s): one stick at a time, from rest at ~10 m
STEPS = (
    ("forward_1700", "forward", 1700, 6.0, 6.0),
    ("forward_1900", "forward", 1900, 5.0, 6.0),
    ("reverse_1300", "forward", 1300, 6.0, 6.0),
    ("lateral_1700", "lateral", 1700, 6.0, 6.0),
    ("yaw_1600", "yaw", 1600, 4.0, 4.0),
    ("yaw_1350", "yaw", 1350, 4.0, 4.0),
    ("down_1300", "throttle", 1300, 4.0, 4.0),
    ("up_1700", "throttle", 1700, 4.0, 6.0),
)
# SIM_Submarine (libraries/SITL/SIM_Submarine.*): 51.48 N o|o| per thruster, 4 per DOF (yaw: x 0.25 m); quadratic drag
# 0.5 * 1023.6 * A * C_D, A = pi/4 (3 V / 4)^(2/3), yaw 1.05 A 500 * 0.2 m; 10.5 kg, Iz 2 m r^2 / 5 (m 16.755 kg)
_V = 4 * math.pi * 0.2 ** 3 / 3
_A = math.pi / 4 * (_V * 3 / 4) ** (2 / 3)
MODEL = {"forward": (10.5, 0.5 * 1023.6 * _A * 1.4, 4 * 51.48), "lateral": (10.5, 0.5 * 1023.6 * _A * 1.8, 4 * 51.48),
         "throttle": (10.5, 0.5 * 1023.6 * _A * 2.0, 4 * 51.48),
         "yaw": (2 * _V * 500 * 0.04 / 5, 1.05 * _A * 500 * 0.2, 4 * 51.48 * 0.25)}
BUOYANCY_N = 1.0 * 10.5 / (_V * 500)  # SIM_BUOYANCY 1 N on the 16.755 kg mass, as a force on 10.5 kg


class Vehicle:
    """The GCS link (255) and the observer (250) on one vehicle; the observer's messages recorded with arrival time."""

    def __init__(self, gcs_url: str, observer_url: str, sitl: bool):
        self.t0 = time.monotonic()
        self.sitl = sitl
        self.rc = [1500] * 8
        self.log: list[tuple[float, str, dict]] = []
        self.events: list[tuple[float, str]] = []
        self.last: dict[str, dict] = {}
        self.armed = False
        self._stop = threading.Event()
        self.gcs = self._connect(gcs_url, GCS_SYSID)
        self.obs = self._connect(observer_url, OBSERVER_SYSID)
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._record, self._pilot, self._gcs_rx)]
        for t in self._threads:
            t.start()

    @staticmethod
    def _connect(url: str, sysid: int):
        deadline = time.monotonic() + 120.0
        while True:
            try:
                conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=190, autoreconnect=True)
                if conn.wait_heartbeat(timeout=5) is not None:
                    return conn
                conn.close()
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise SystemExit(f"no heartbeat on {url}")
            time.sleep(1.0)

    def now(self) -> float:
        return time.monotonic() - self.t0

    def event(self, name: str) -> None:
        self.events.append((self.now(), name))
        print(f"{self.now():7.2f} s  {name}", flush=True)

    def _record(self) -> None:
        wanted = {"LOCAL_POSITION_NED", "ATTITUDE", "SIM_STATE", "SERVO_OUTPUT_RAW", "HEARTBEAT", "STATUSTEXT"}
        while not self._stop.is_set():
            m = self.obs.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_type() not in wanted:
                continue
            d = m.to_dict()
            d.pop("mavpackettype", None)
            if m.get_type() == "HEARTBEAT":
                if m.get_srcComponent() != 1:
                    continue
                self.armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if m.get_type() == "STATUSTEXT":
                print(f"{self.now():7.2f} s  STATUSTEXT {m.text}", flush=True)
            self.last[m.get_type()] = d
            self.log.append((self.now(), m.get_type(), d))

    def _gcs_rx(self) -> None:
        while not self._stop.is_set():
            self.gcs.recv_match(blocking=True, timeout=0.2)  # drain: the link's buffer never fills

    def _pilot(self) -> None:
        """Heartbeat at 1 Hz and RC overrides of channels 1-8 at 25 Hz from the GCS (MAV_GCS_SYSID)."""
        next_hb = 0.0
        while not self._stop.is_set():
            t = time.monotonic()
            if t >= next_hb:
                next_hb = t + 1.0
                self.gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self.gcs.mav.rc_channels_override_send(1, 1, *self.rc)
            time.sleep(0.04)

    def ask_rates(self) -> None:
        for msg_id in (mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavutil.mavlink.MAVLINK_MSG_ID_ATTITUDE,
                       *((mavutil.mavlink.MAVLINK_MSG_ID_SIM_STATE,) if self.sitl else ())):
            self.obs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 20000,
                                           0, 0, 0, 0, 0)
            time.sleep(0.1)

    def arm(self) -> None:
        self.gcs.mav.set_mode_send(1, mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL)
        for _ in range(30):
            if self.armed:
                return
            self.gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            time.sleep(1.0)
        raise SystemExit("the vehicle did not arm")

    def disarm(self) -> None:
        self.rc = [1500] * 8
        self.gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)

    def depth(self) -> float | None:
        p = self.last.get("LOCAL_POSITION_NED")
        return None if p is None else p["z"]

    def hold_depth(self, target: float, seconds: float) -> None:
        """A P-D on LOCAL_POSITION_NED z through the throttle (up is > 1500), the other sticks as they are."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            p = self.last["LOCAL_POSITION_NED"]
            up = max(-0.3, min(0.3, 0.4 * (p["z"] - target) + 0.6 * p["vz"]))
            self.rc[CH["throttle"]] = int(round(1500 + 400 * up))
            time.sleep(0.02)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self.gcs.close()
        self.obs.close()


def fly_surface(v: Vehicle, float_s: float) -> None:
    """The 3-DOF frame: the horizontal steps at the surface, the throttle neutral (SIM_Submarine's horizontal physics
    does not depend on depth; the vectored frame's forward/vertical coupling limit is 1 at neutral throttle)."""
    deadline = time.monotonic() + 180.0
    while "LOCAL_POSITION_NED" not in v.last:
        if time.monotonic() > deadline:
            raise SystemExit("no LOCAL_POSITION_NED in 180 s")
        v.ask_rates()
        time.sleep(2.0)
    v.ask_rates()
    v.event("float")
    time.sleep(float_s)
    v.arm()
    v.event("armed")
    time.sleep(2.0)
    for name, stick, pwm, on, off in STEPS:
        if stick == "throttle":
            continue
        v.event(f"{name} on")
        v.rc[CH[stick]] = pwm
        time.sleep(on)
        v.rc[CH[stick]] = 1500
        v.event(f"{name} off")
        time.sleep(off)
    v.disarm()
    v.event("end")


def fly(v: Vehicle, float_s: float) -> None:
    deadline = time.monotonic() + 180.0
    while v.depth() is None:  # no LOCAL_POSITION_NED before the EKF has an origin (~40 s on the firmware)
        if time.monotonic() > deadline:
            raise SystemExit("no LOCAL_POSITION_NED in 180 s")
        v.ask_rates()
        time.sleep(2.0)
    v.ask_rates()
    v.event("float")
    time.sleep(float_s)
    v.arm()
    v.event("armed")
    v.rc[CH["throttle"]] = 1300  # down: 4 x 51.48 N x 0.25 = 51.5 N
    v.event("dive")
    while v.depth() < DEPTH_M - 0.3:
        time.sleep(0.02)
    v.event("hold")
    v.hold_depth(DEPTH_M, 8.0)
    for name, stick, pwm, on, off in STEPS:
        heave = stick == "throttle"
        if not heave:
            v.event(f"{name} on")
            v.rc[CH[stick]] = pwm
            v.hold_depth(DEPTH_M, on)
            v.rc[CH[stick]] = 1500
            v.event(f"{name} off")
            v.hold_depth(DEPTH_M, off)
        else:
            v.event(f"{name} on")
            v.rc[CH[stick]] = pwm
            time.sleep(on)
            v.rc[CH[stick]] = 1500
            v.event(f"{name} off")
            time.sleep(off)
            v.hold_depth(DEPTH_M, 6.0)
    v.rc[CH["throttle"]] = 1700
    v.event("climb")
    while v.depth() > 1.0:
        time.sleep(0.02)
    v.rc[CH["throttle"]] = 1500
    v.event("surface")
    time.sleep(60.0)
    v.disarm()
    v.event("end")


def run(target: str, instance: int, out: Path, float_s: float, model: str = "vectored_6dof") -> None:
    log = open(out.with_suffix(".log"), "w")
    if target == "sitl":
        base = 5760 + 10 * instance
        proc = subprocess.Popen(["bash", str(RUN_SH), str(SITL_DIR), model, str(instance)], stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        gcs_url, obs_url = f"tcp:127.0.0.1:{base}", f"tcp:127.0.0.1:{base + 3}"
        time.sleep(3.0)
    else:
        p1, p2 = free_port(), free_port()
        cfg = configure(SIM_CONFIG[model], out.parent, f"cmp{p1}", free_port(), (free_port(),))
        proc = subprocess.Popen([str(ROOT / ".venv/bin/phtrack"), "sim", "--config", str(cfg), "--mavlink",
                                 f"tcpin:127.0.0.1:{p1}", "--mavlink", f"tcpin:127.0.0.1:{p2}"], stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)
        gcs_url, obs_url = f"tcp:127.0.0.1:{p1}", f"tcp:127.0.0.1:{p2}"
        time.sleep(2.0)
    v = None
    try:
        v = Vehicle(gcs_url, obs_url, target == "sitl")
        (fly if model == "vectored_6dof" else fly_surface)(v, float_s)
    finally:
        if v is not None:
            v.close()
            out.write_text(json.dumps({"target": target, "model": model, "events": v.events, "log": v.log}))
        os.killpg(proc.pid, 15)
        proc.wait(timeout=10)


# ---------------------------------------------------------------- analysis


def _stamped(rec: dict):
    """(t, kind, fields) with t the vehicle's own send time where the message has one (time_boot_ms, mapped to this
    script's clock by the least-delayed arrival), not the arrival: a host stall delivers a burst of samples at once
    (seen: 4 SIM_STATE in 2 ms after a 90 ms gap). SIM_STATE has no stamp: it takes the ATTITUDE sent with it (the
    same 50 Hz pass, arriving within 10 ms before it), else its arrival. The firmware's clock drifts from the wall's
    (0.1 s in 230 s, in steps, on a busy host), so the offset is the least delay within +-2 s, not over the run."""
    blocks: dict[int, float] = {}  # 1 s block of arrival -> least (arrival - send time) in it
    for t, kind, d in rec["log"]:
        if "time_boot_ms" in d:
            k = int(t)
            blocks[k] = min(blocks.get(k, math.inf), t - d["time_boot_ms"] / 1000.0)
    last = None  # (arrival, stamped t) of the latest ATTITUDE
    for t, kind, d in rec["log"]:
        if "time_boot_ms" in d:
            offset = min(blocks.get(k, math.inf) for k in range(int(t) - 2, int(t) + 3))
            ts = d["time_boot_ms"] / 1000.0 + offset
            if kind == "ATTITUDE":
                last = (t, ts)
            yield ts, kind, d
        elif kind == "SIM_STATE":
            yield (last[1] if last is not None and 0.0 <= t - last[0] < 0.010 else t), kind, d
        else:
            yield t, kind, d


def series(rec: dict, source: str):
    """[(t, signals)] with body u, v, earth w, yaw rate r and depth D, from LOCAL_POSITION_NED + ATTITUDE (what the
    bridge sees) or SIM_STATE (the firmware's physics)."""
    out, yaw = [], 0.0
    if source == "sim_state":
        for t, kind, d in _stamped(rec):
            if kind == "SIM_STATE":
                c, s = math.cos(d["yaw"]), math.sin(d["yaw"])
                out.append((t, {"forward": c * d["vn"] + s * d["ve"], "lateral": -s * d["vn"] + c * d["ve"],
                                "throttle": d["vd"], "yaw": d["zgyro"], "D": -d["alt"], "roll": d["roll"],
                                "pitch": d["pitch"]}))
        return out
    for t, kind, d in _stamped(rec):
        if kind == "ATTITUDE":
            yaw = d["yaw"]
            out.append((t, {"yaw": d["yawspeed"]}))
        elif kind == "LOCAL_POSITION_NED":
            c, s = math.cos(yaw), math.sin(yaw)
            out.append((t, {"forward": c * d["vx"] + s * d["vy"], "lateral": -s * d["vx"] + c * d["vy"],
                            "throttle": d["vz"], "D": d["z"]}))
    return sorted(out, key=lambda p: p[0])


def event_time(rec: dict, name: str) -> float | None:
    return next((t for t, n in rec["events"] if n == name), None)


def _crossing(pts, t_on: float, base: float, rise: float, level: float) -> float | None:
    """s after t_on at which the step response first reaches `level` of its rise (linear between samples)."""
    prev = None
    for t, x in pts:
        f = (x - base) / rise
        if f >= level:
            if prev is None:
                return t - t_on
            (t0, f0) = prev
            return t0 + (t - t0) * (level - f0) / (f - f0) - t_on if f != f0 else t - t_on
        prev = (t, f)
    return None


def step_figures(rec: dict, source: str) -> dict:
    """Per step: steady value, t76 (command to tanh(1) = 76.2 % of the rise: the time constant plus every delay), and
    the time constant alone, T = (t76 - t05) / (1 - atanh(0.05)) (a tanh from rest reaches 5 % at 0.050 T), which
    leaves out the delays (RC override period, the loop, the nav delay) that only shift the response."""
    data = series(rec, source)
    figures = {}
    for name, stick, pwm, on, _ in STEPS:
        t_on = event_time(rec, f"{name} on")
        t_off = event_time(rec, f"{name} off")
        if t_on is None or t_off is None:  # not flown (the 3-DOF frame has no heave steps)
            continue
        pts = [(t, s[stick]) for t, s in data if stick in s and t_on <= t <= t_off]
        if len(pts) < 10:
            continue
        steady = statistics.median(x for t, x in pts if t >= t_off - 1.5)
        base = statistics.median([s[stick] for t, s in data if stick in s and t_on - 1.0 <= t < t_on] or [0.0])
        rise = steady - base
        t76 = _crossing(pts, t_on, base, rise, math.tanh(1.0)) if rise else None
        t05 = _crossing(pts, t_on, base, rise, 0.05) if rise else None
        tau = (t76 - t05) / (1.0 - math.atanh(0.05)) if t76 is not None and t05 is not None else None
        figures[name] = {"steady": steady, "t76_s": t76, "tau_s": tau,
                         "delay_s": t05 - math.atanh(0.05) * tau if tau is not None else None}
    return figures


def model_figures() -> dict:
    """SIM_Submarine's steady speed sqrt(F / d) and time constant m / (d U) for each step (no delay)."""
    out = {}
    for name, stick, pwm, _, _ in STEPS:
        m, d, k = MODEL[stick]
        o = (pwm - 1500) / 400.0
        f = k * o * abs(o)
        if stick == "throttle":
            f = -f - BUOYANCY_N  # throttle up (o > 0) pushes up: w < 0; the buoyancy adds to it
        u = math.copysign(math.sqrt(abs(f) / d), f)
        out[name] = {"steady": u, "t76_s": m / (d * abs(u)), "tau_s": m / (d * abs(u)), "delay_s": 0.0}
    return out


def floating(rec: dict, source: str) -> dict:
    """Depth at the surface: the float before arming (last 10 s) and after the climb (the last 20 s)."""
    data = [(t, s["D"]) for t, s in series(rec, source) if "D" in s]
    t_float, t_arm, t_end = event_time(rec, "float"), event_time(rec, "armed"), event_time(rec, "end")
    before = [x for t, x in data if max(t_float, t_arm - 10.0) <= t < t_arm]
    after = [x for t, x in data if t_end - 20.0 <= t < t_end]
    f = lambda xs: {"mean": statistics.fmean(xs), "min": min(xs), "max": max(xs)} if xs else None  # noqa: E731
    return {"before_arm": f(before), "after_climb": f(after)}


def report(paths: list[Path]) -> None:
    recs = [json.loads(Path(p).read_text()) for p in paths]
    model = model_figures()
    cols = [("SIM_Submarine formula", None, model)]
    for p, rec in zip(paths, recs):
        cols.append((f"{rec['target']} LOCAL_POSITION_NED/ATTITUDE", rec, step_figures(rec, "local")))
        if rec["target"] == "sitl":
            cols.append(("sitl SIM_STATE (truth)", rec, step_figures(rec, "sim_state")))
    print("| step | " + " | ".join(c[0] for c in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for name, stick, *_ in STEPS:
        unit = "rad/s" if stick == "yaw" else "m/s"
        cells = []
        ms = lambda x: "-" if x is None else f"{x * 1000:.0f}"  # noqa: E731
        for _, _, fig in cols:
            f = fig.get(name)
            cells.append("-" if f is None else
                         f"{f['steady']:+.3f} {unit}, T {ms(f['tau_s'])} ms (+{ms(f['delay_s'])} delay; t76 {ms(f['t76_s'])})")
        print(f"| {name} | " + " | ".join(cells) + " |")
    for p, rec in zip(paths, recs):
        for source in ("local", "sim_state") if rec["target"] == "sitl" else ("local",):
            print(f"floating depth, {rec['target']} {source}: {json.dumps(floating(rec, source))}")
        if rec["target"] == "sitl":
            tilt = [max(abs(s["roll"]), abs(s["pitch"])) for t, s in series(rec, "sim_state")
                    if t >= event_time(rec, "armed")]
            print(f"sitl largest roll/pitch after arming: {math.degrees(max(tilt)):.2f} deg")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    for name in ("sitl", "face"):
        p = sub.add_parser(name)
        p.add_argument("--instance", type=int, default=0)
        p.add_argument("--out", type=Path, required=True)
        p.add_argument("--float-s", type=float, default=20.0, help="s at the surface before arming")
        p.add_argument("--model", choices=tuple(SIM_CONFIG), default="vectored_6dof")
    r = sub.add_parser("report")
    r.add_argument("paths", nargs="+", type=Path)
    a = ap.parse_args(argv)
    if a.what == "report":
        report(a.paths)
    else:
        run(a.what, a.instance, a.out, a.float_s, a.model)
    return 0


if __name__ == "__main__":
    sys.exit(main())
