"""Issue 22's flights at 10 m depth on the real ArduSub SITL or on the face, measured from outside phtrack.

    flock /tmp/sitl.lock .venv/bin/python -m bench.sitl_flights sitl --instance 1 --out /tmp/flights_sitl.json
    flock /tmp/sitl.lock .venv/bin/python -m bench.sitl_flights face --out /tmp/flights_face.json
    flock /tmp/sitl.lock .venv/bin/python -m bench.sitl_flights guided --instance 1 --out /tmp/flights_guided.json
    .venv/bin/python -m bench.sitl_flights report /tmp/flights_sitl.json [/tmp/flights_face.json ...]

    --root DIR       run phtrack's processes from another checkout (e.g. `git worktree add /tmp/pre c434801`: before
                     the fix); its configs are read there too
    --controller F --bridge F   the daemon's and the bridge's files (relative to --root; default the shipped BlueROV2
                     4-DOF files, configs/controller.bluerov2_4dof.toml and configs/bridge.bluerov2_4dof.toml)
    --flights        dive,north2,diagonal,L (default, in that order) or a subset
    --record-s S     every flight after the dive recorded for S s whatever happens (a runaway's speed and distance over
                     time), instead of ending hold_s after arrival
    --label TEXT     what this run is, in the report (e.g. "A: before, face")

Targets. `sitl` starts ArduPilot's own firmware (`/work/shared/ardusub-sitl/run.sh /work/sitl vectored_6dof INSTANCE`:
MAVLink tcp 5760 + 10 I for the bridge, + 3 for the observer; the EKF origin ~40 s after start), then phtrack's bridge
and daemon from --root with their own loopback ports and name. `face` starts the plant's ArduSub face
(`phtrack sim --config configs/sim.ardusub_sitl_4dof.toml --mavlink tcpin:... --mavlink tcpin:...`, from --root: its
own Zenoh island and name, so its truth is not the daemon's nav) instead. `guided` flies the same manoeuvres with
ArduSub's own GUIDED position controller on the real SITL and no phtrack process: a GCS (system id 255, MAV_GCS_SYSID)
on 5760 + 10 I sends heartbeats, a centred MANUAL_CONTROL at 10 Hz (ArduSub's pilot-input failsafe disarms after 3 s
without pilot input, in every mode), GUIDED, arm, then one SET_POSITION_TARGET_LOCAL_NED (position and yaw) per goto.

Measurement. A read-only MAVLink observer (system id 250, no heartbeat, no control: it only asks its own link for
LOCAL_POSITION_NED and ATTITUDE at 50 Hz) records the vehicle as ArduSub's EKF reports it (on the face: the plant's
truth 35 ms late); on the face the plant's ground truth (Zenoh `phtrack/<sim>/truth`, 1 kHz, kept at 100 Hz) is used
instead (--measure observer: the observer there too). The goal is published on the bus by this script (t = 0 when it
went out; the same message `phtrack setpoint goto N E YAW --depth 10` sends), so the CLI's start-up is not in the times.

The flights (N, E, depth, heading): the dive (0, 0, 10, 0) from the surface right after arming; 2 m north (2, 0, 10, 0);
the 10 m diagonal with a 90 degree turn (7.07, 7.07, 10, 90); the L-path (8, 0, 10, 0) then (8, 6, 10, 90), the second
leg from where the first held. Before each but the dive and the L's second leg the vehicle is taken back to
(0, 0, 10, 0) (not measured). Per flight: time to within 10 cm and 5 cm of the goal in 3-D (first entry) and to stay
within 5 cm (last entry), overshoot past the goal along the straight line from the start, path length (positions at
5 Hz: the EKF's noise does not add to it) until the first 5 cm, then to the goal, over the straight line, peak horizontal and vertical
speed (vertical: deeper than 1 m, not the fall through the surface), position RMS and heading RMS over the hold (from 2 s after the first 5 cm to the end), depth error (largest
|D - goal| over the move, RMS over the hold), the daemon's FAILSAFE (first time and reason, every mode and reason seen)
and the share of ACTIVE status samples with a saturated DOF. A flight ends `hold_s` after the first 5 cm, `after_s`
after a FAILSAFE, or at `timeout_s`; after a FAILSAFE, `setpoint arm` (HOLD where it is) before the next one.
ArduSub GUIDED's figures from issue 22 are printed beside phtrack's. Every flight's samples (the measurement's, the
daemon's nav as the bridge published it, the daemon's status) go to WORK/flightN-*.json; `report --recompute` measures
them again. The SITL and the observer's receive thread run at SCHED_FIFO 10 (--fifo): at a load average of 8-13 (other
tests on this 2-core host) the firmware at normal priority fell behind real time (its heartbeat lost for 3 s, telemetry
at 39 Hz) and the daemon never had 50 Hz nav.

Measured on this host (2026-12-21, `report` prints the tables; to 5 cm, overshoot):
- before the fix (c434801, the BlueROV2 files): the diagonal ran away, ACTIVE, saturated 100 %, at 1.73 m/s on the real
  SITL (92.5 m from the goal after 60 s, heading -8.9 deg for +90) and 1.71 m/s on the face (93.0 m); the L's first leg
  reached 10 cm in 9.2 s at 1.92 m/s and kept going (29 m past after 24 s), the second never turned (-78.8 deg) and
  flew on at 1.91 m/s. The dive arrived (17.3 s, 0.6 cm).
- after it, the BlueROV2 files (7105cf6) on the real SITL: dive 17.0 s / 0.6 cm, 2 m 4.49 s / 0.3 cm, diagonal 16.7 s /
  1.4 cm, L 13.8 s / 0.4 cm and 10.6 s / 1.6 cm, no FAILSAFE, never saturated (peak 0.84-0.87 m/s); the ArduSub SITL
  files (7105cf6): 9.14 s / 0.8 cm, 2.87 s / 0.4 cm, 8.26 s / 1.3 cm, 6.98 s / 0.8 cm and 5.54 s / 1.1 cm; the face
  with them 8.39, 2.83, 8.29, 6.96, 5.57 s. GUIDED (two runs): 8.69-8.82 s / 0.8-1.7 cm, 5.15-5.22 s / 8.5-8.6 cm,
  14.8 s / 16 cm, 13.8 s / 17 cm and 9.5-9.55 s / 15 cm, staying within 5 cm only 6-10 s later (hold RMS 27-87 mm).
- the face at its default SIM_NAV_DELAY_MS 35 does not agree with the firmware for the BlueROV2 files: heave (and
  yaw) chatter at ~4 Hz on every arrival, and the runaway monitor's FAILSAFE "runaway: oscillating, 4 reversals in
  0.3-1.3 s" 0.4-5 s into every flight; the real SITL never oscillated. With --face-param SIM_NAV_DELAY_MS=10 the face
  agrees: 15.9 s, 4.50 s, 16.8 s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from pymavlink import mavutil

from clients.launch import configure, free_port, wait_for
from service import bus
from service.config import ZenohConfig
from service.transport import open_session

SITL_DIR = Path(os.environ.get("SITL_DIR", "/work/sitl"))
RUN_SH = Path(os.environ.get("SITL_RUN", "/work/shared/ardusub-sitl/run.sh"))
HERE = Path(__file__).resolve().parents[1]
GCS_SYSID, OBSERVER_SYSID = 255, 250
GUIDED_MODE = 4
DEPTH = 10.0
CONTROLLER = "configs/controller.bluerov2_4dof.toml"
BRIDGE = "configs/bridge.bluerov2_4dof.toml"
SIM = "configs/sim.ardusub_sitl_4dof.toml"
# name -> legs (label, (N, E, D, heading deg)); every flight but the dive starts from (0, 0, 10, 0)
FLIGHTS = {
    "dive": (("dive 0 -> 10 m", (0.0, 0.0, DEPTH, 0.0)),),
    "north2": (("2 m north", (2.0, 0.0, DEPTH, 0.0)),),
    "diagonal": (("10 m diagonal + 90 deg", (7.07, 7.07, DEPTH, 90.0)),),
    "L": (("L leg 1: 8 m north", (8.0, 0.0, DEPTH, 0.0)), ("L leg 2: 6 m east + 90 deg", (8.0, 6.0, DEPTH, 90.0))),
}
# ArduSub GUIDED on the real SITL (issue 22): to 5 cm (s), overshoot (m)
ISSUE_GUIDED = {"dive 0 -> 10 m": (8.9, 0.019), "2 m north": (5.3, 0.082), "10 m diagonal + 90 deg": (14.3, 0.161),
                "L leg 1: 8 m north": (13.3, 0.0), "L leg 2: 6 m east + 90 deg": (9.6, 0.152)}
HOME = (0.0, 0.0, DEPTH, 0.0)


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _die_with_launcher() -> None:
    import ctypes

    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: nothing left behind if this script is killed


class Proc:
    """A phtrack subcommand run from `root` (its own code and configs), its output kept."""

    def __init__(self, root: Path, args: list[str], log: Path):
        self.log = open(log, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "clients.cli", *args], cwd=root, stdout=self.log,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True,
                                     preexec_fn=_die_with_launcher)

    def stop(self, timeout: float = 8.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


class Link:
    """A MAVLink link to the vehicle. Observer (gcs=False): no heartbeat, nothing but SET_MESSAGE_INTERVAL for its own
    link; keeps LOCAL_POSITION_NED paired with the latest ATTITUDE, HEARTBEATs and STATUSTEXTs of the autopilot.
    GCS (gcs=True, system id 255): heartbeats at 1 Hz and, when `manual` is set, a centred MANUAL_CONTROL at 10 Hz."""

    def __init__(self, url: str, sysid: int, gcs: bool, fifo: int = 0):
        self.fifo = fifo
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=190, autoreconnect=True)
        self.gcs, self.manual = gcs, False
        self.lock = threading.Lock()
        self.att = None  # (yaw, yawspeed)
        self.track: list[tuple] = []  # (t, N, E, D, psi, vN, vE, vD)
        self.heartbeats: list[tuple[float, int, bool]] = []  # (t, custom_mode, armed)
        self.texts: list[tuple[float, str]] = []
        self.acks: list[tuple[float, int, int]] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._rx, daemon=True)]
        if gcs:
            self._threads.append(threading.Thread(target=self._tx, daemon=True))
        for t in self._threads:
            t.start()

    def send(self, fn: str, *args) -> None:
        with self.lock:
            try:
                getattr(self.conn.mav, f"{fn}_send")(*args)
            except (OSError, ValueError):
                pass

    def _tx(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.send("heartbeat", mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                          mavutil.mavlink.MAV_STATE_ACTIVE)
                next_hb = now + 1.0
            if self.manual:
                self.send("manual_control", 1, 0, 0, 500, 0, 0)
            time.sleep(0.1)

    def _rx(self) -> None:
        if self.fifo:  # this thread only (Linux: pid 0 is the calling thread): arrival times not delayed by a busy host
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo))
            except OSError:
                pass
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.2)
            except (OSError, ValueError):
                time.sleep(0.05)
                continue
            if m is None or m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                continue
            t, kind = time.monotonic(), m.get_type()
            if kind == "ATTITUDE":
                self.att = (m.yaw, m.yawspeed)
            elif kind == "LOCAL_POSITION_NED" and self.att is not None:
                self.track.append((t, m.x, m.y, m.z, self.att[0], m.vx, m.vy, m.vz))
            elif kind == "HEARTBEAT":
                self.heartbeats.append((t, m.custom_mode, bool(m.base_mode & 128)))
            elif kind == "STATUSTEXT":
                self.texts.append((t, m.text))
            elif kind == "COMMAND_ACK":
                self.acks.append((t, m.command, m.result))

    def ask(self, msg_id: int, hz: float) -> None:
        self.send("command_long", 1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)

    def command(self, cmd: int, *params: float, timeout: float = 5.0):
        t0 = time.monotonic()
        p = list(params) + [0.0] * (7 - len(params))
        self.send("command_long", 1, 1, cmd, 0, *p)
        try:
            return wait_for(lambda: next(((r,) for t, c, r in list(self.acks) if t >= t0 and c == cmd), None), timeout,
                            f"COMMAND_ACK {cmd}", interval=0.02)[0]  # (result,): MAV_RESULT_ACCEPTED is 0
        except AssertionError:
            return None

    def armed(self) -> bool | None:
        return self.heartbeats[-1][2] if self.heartbeats else None

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2)
        self.conn.close()


class Rig:
    """The vehicle (real SITL or the face), phtrack's daemon and bridge (not for `guided`), the observer, the bus."""

    def __init__(self, a):
        self.a, self.target, self.root = a, a.what, a.root
        self.work = a.work
        self.work.mkdir(parents=True, exist_ok=True)
        self.t_start = time.monotonic()
        self.name = f"flt{os.getpid() % 100000}"
        self.keys = bus.Keys(self.name)
        self.status: list[tuple[float, dict]] = []
        self.bstatus: list[tuple[float, dict]] = []
        self.truth: list[tuple] = []
        self.nav: list[tuple] = []  # the daemon's nav (the bridge's, on the bus): (t, N, E, D, psi, u, v, w, r)
        self.vehicle = self.daemon = self.bridge = None
        self.obs = self.gcs = None
        self.session = None
        self.src, self.seq = f"flights-{free_port()}", 0
        self.vlog = open(self.work / "vehicle.log", "w")
        if self.target in ("sitl", "guided"):
            base = 5760 + 10 * a.instance
            chrt = ["chrt", "-f", str(a.fifo)] if a.fifo else []
            self.vehicle = subprocess.Popen([*chrt, "bash", str(RUN_SH), str(SITL_DIR), "vectored_6dof", str(a.instance)],
                                            stdout=self.vlog, stderr=subprocess.STDOUT, start_new_session=True,
                                            preexec_fn=_die_with_launcher)
            self.urls = {"control": f"tcp:127.0.0.1:{base}", "observer": f"tcp:127.0.0.1:{base + 3}"}
        else:
            ports = [free_port(), free_port()]
            self.simname, self.zp = f"{self.name}face", free_port()
            froot = a.face_root or self.root
            cfg = configure(froot / a.sim, self.work, self.simname, self.zp, ())
            args = [sys.executable, "-m", "clients.cli", "sim", "--config", str(cfg), "--param", f"SIM_EKF_ORIGIN_S={a.ekf_origin_s:g}"]
            for kv in a.face_param:
                args += ["--param", kv]
            for p in ports:
                args += ["--mavlink", f"tcpin:127.0.0.1:{p}"]
            self.vehicle = subprocess.Popen(args, cwd=froot, stdout=self.vlog, stderr=subprocess.STDOUT,
                                            start_new_session=True, preexec_fn=_die_with_launcher)
            self.urls = {"control": f"tcp:127.0.0.1:{ports[0]}", "observer": f"tcp:127.0.0.1:{ports[1]}"}
        self.results: dict = {"target": self.target, "label": a.label, "root": str(self.root), "commit": _commit(self.root),
                              "controller": None if self.target == "guided" else a.controller,
                              "bridge": None if self.target == "guided" else a.bridge,
                              "sim": a.sim if self.target == "face" else None, "instance": a.instance,
                              "face_root": str(a.face_root) if a.face_root and self.target == "face" else None,
                              "daemon_set": list(a.daemon_set), "fifo": a.fifo,
                              "face_param": list(a.face_param) if self.target == "face" else [],
                              "measured_from": self.measured_from(), "flights": []}
        if self.target != "guided":
            self.results["file_versions"] = {rel: _file_version(self.root, rel) for rel in (a.controller, a.bridge)}
        if self.target == "face":
            self.results["file_versions"][a.sim] = _file_version(a.face_root or self.root, a.sim)

    def measured_from(self) -> str:
        if self.target == "face" and self.a.measure == "truth":
            return "the plant's truth (Zenoh, 1 kHz kept at 100 Hz)"
        return "read-only observer: LOCAL_POSITION_NED + ATTITUDE at 50 Hz, system id 250"

    def log(self, text: str) -> None:
        print(f"[{time.monotonic() - self.t_start:7.1f}] {text}", flush=True)

    # ------------------------------------------------------------------ start

    def start(self) -> None:
        time.sleep(2.0)  # the vehicle listening (the SITL waits for its first link, serial0, to connect)
        zc = []
        if self.target == "guided":
            self.gcs = Link(self.urls["control"], GCS_SYSID, gcs=True, fifo=self.a.fifo)
        else:
            self.ctl, self.bp = free_port(), free_port()
            dcfg = configure(self.root / self.a.controller, self.work, self.name, self.ctl, (self.bp,),
                             **dict(kv.split("=", 1) for kv in self.a.daemon_set))
            bcfg = configure(self.root / self.a.bridge, self.work, self.name, self.bp, (self.ctl,))
            self.bridge = Proc(self.root, ["bridge", "--mavlink", self.urls["control"], "--config", str(bcfg)], self.work / "bridge.log")
            self.daemon = Proc(self.root, ["controller", "--config", str(dcfg)], self.work / "daemon.log")
            zc = [self.ctl, self.bp]
        if self.target == "face":
            zc.append(self.zp)
        if zc:
            self.session = open_session(ZenohConfig(listen=(), connect=tuple(f"tcp/127.0.0.1:{p}" for p in zc), config_file=None))
        if self.target != "guided":
            for key, out in ((self.keys.status, self.status), (self.keys.bridge_status, self.bstatus)):
                self.session.declare_subscriber(key, lambda s, out=out: out.append((time.monotonic(), bus.decode_map(s.payload.to_bytes()))))
            self.session.declare_subscriber(self.keys.nav, self._on_nav)
            wait_for(lambda: self.bstatus and self.bstatus[-1][1].get("vehicle_alive"), 90, "the bridge on the vehicle")
        if self.target == "face":
            self.session.declare_subscriber(bus.Keys(self.simname).truth, self._on_truth)
        self.obs = Link(self.urls["observer"], OBSERVER_SYSID, gcs=False, fifo=self.a.fifo)
        wait_for(lambda: self.obs.heartbeats, 30, "the vehicle's heartbeat on the observer's link")
        for msg_id in (mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavutil.mavlink.MAVLINK_MSG_ID_ATTITUDE):
            self.obs.ask(msg_id, 50.0)
            time.sleep(0.1)
        wait_for(lambda: len(self.obs.track) > 50, 150, "LOCAL_POSITION_NED on the observer's link (the EKF origin)")
        self.results["nav_after_start_s"] = round(time.monotonic() - self.t_start, 1)
        if self.target != "guided":
            wait_for(lambda: (self.d().get("nav_rate_hz") or 0) > 40, 60, "nav at 50 Hz at the daemon")
        self.log(f"nav {self.results['nav_after_start_s']} s after the start; measuring from {self.measured_from()}")
        if self.target == "face" and self.a.measure == "truth":
            wait_for(lambda: self.truth, 10, "the plant's truth")

    def _on_truth(self, sample) -> None:
        t = time.monotonic()
        if self.truth and t - self.truth[-1][0] < 0.01:
            return
        n = bus.decode_nav(sample.payload.to_bytes())
        (N, E, D, psi), (u, v, w, _r) = n.eta, n.nu
        c, s = math.cos(psi), math.sin(psi)
        self.truth.append((t, N, E, D, psi, u * c - v * s, u * s + v * c, w))

    def _on_nav(self, sample) -> None:
        n = bus.decode_nav(sample.payload.to_bytes())
        self.nav.append((time.monotonic(), *n.eta, *n.nu))

    def track(self) -> list:
        return self.truth if (self.target == "face" and self.a.measure == "truth") else self.obs.track

    def d(self) -> dict:
        return self.status[-1][1] if self.status else {}

    def b(self) -> dict:
        return self.bstatus[-1][1] if self.bstatus else {}

    def cli(self, *args, timeout: float = 60.0):
        r = subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", args[0], "--vehicle", self.name, "--connect",
                            f"tcp/127.0.0.1:{self.ctl}", *args[1:]], cwd=self.root, capture_output=True, text=True, timeout=timeout)
        self.log(f"setpoint {' '.join(args)}: exit {r.returncode}: {(r.stdout.strip() or r.stderr.strip())[-300:]}")
        return r

    # ------------------------------------------------------------------ arming and goals

    def arm(self) -> None:
        if self.target == "guided":
            g = self.gcs
            g.manual = True
            time.sleep(1.0)
            r1 = g.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED_MODE)
            r2 = g.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            self.log(f"GUIDED: mode ACK {r1}, arm ACK {r2}")
            wait_for(lambda: self.obs.heartbeats and self.obs.heartbeats[-1][2] and self.obs.heartbeats[-1][1] == GUIDED_MODE, 10,
                     "armed in GUIDED")
            return
        for attempt in range(3):
            t1 = time.monotonic()
            r = self.cli("arm")
            if r.returncode == 0 or "stale request" not in r.stdout + r.stderr:  # a loaded host: the CLI's request late
                break
        if r.returncode != 0:
            raise RuntimeError(f"arm refused: {r.stdout} {r.stderr}")
        wait_for(lambda: self.status[-1][0] > t1 and self.bstatus[-1][0] > t1 and self.d().get("mode") == "HOLD"
                 and self.b().get("vehicle_armed"), 15, "HOLD, the vehicle armed", interval=0.05)

    def send_goal(self, goal: tuple) -> float:
        """Publish the goal (N, E, D, heading deg); returns t0 (when it went out)."""
        n, e, dd, yaw = goal
        if self.target == "guided":
            t0 = time.monotonic()
            mask = (mavutil.mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavutil.mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                    | mavutil.mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mavutil.mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                    | mavutil.mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavutil.mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                    | mavutil.mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
            self.gcs.send("set_position_target_local_ned", 0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, mask, n, e, dd,
                          0, 0, 0, 0, 0, 0, math.radians(yaw), 0)
            return t0
        self.seq += 1
        env = bus.Envelope(self.src, self.seq, time.time())
        t0 = time.monotonic()
        self.session.put(self.keys.setpoint, bus.encode_goal(env, (n, e, dd, math.radians(yaw))))
        _, st = wait_for(lambda: next(((t, s) for t, s in list(self.status) if t >= t0 and (
            s.get("setpoint_id") == [env.src, env.seq] or (s.get("setpoint_refused") or {}).get("id") == [env.src, env.seq])), None),
            5, "the controller to take the goal")
        if st.get("setpoint_id") != [env.src, env.seq] or st["mode"] != "ACTIVE":
            raise RuntimeError(f"goto not taken: {st['mode']}: {(st.get('setpoint_refused') or {}).get('reason') or st['reason']}")
        return t0

    def failsafe_since(self, t0: float):
        return next(((t, s) for t, s in list(self.status) if t >= t0 and s.get("mode") == "FAILSAFE"), (None, None))

    def recover(self) -> bool:
        """After a FAILSAFE (or a disarm): `setpoint arm` again, HOLD where the vehicle is."""
        if self.target == "guided":
            if self.obs.armed():
                return True
            self.arm()
            return True
        time.sleep(2.5)  # the bridge's safe action settled (neutral, then on_stale's disarm 1 s later)
        for _ in range(3):
            if self.d().get("mode") in ("HOLD", "ACTIVE") and self.b().get("vehicle_armed"):
                return True
            try:
                self.arm()
                return True
            except (RuntimeError, AssertionError) as e:
                self.log(f"re-arm failed: {e}")
                time.sleep(2.0)
        return False

    def position(self, goal: tuple, timeout_s: float = 90.0) -> str | None:
        """Take the vehicle to `goal` (not measured): within 5 cm, then 3 s there without a FAILSAFE. After a FAILSAFE,
        `setpoint arm` and again (3 tries); returns None, or why the flight starts from elsewhere."""
        why = None
        for attempt in range(3):
            tr = self.track()
            far = math.dist(tr[-1][1:4], goal[:3]) if tr else 0.0
            t0 = self.send_goal(goal)
            try:
                wait_for(lambda: (self.failsafe_since(t0)[0] is not None) or next(
                    (True for s in reversed(self.track()[-50:]) if s[0] > t0 and math.dist(s[1:4], goal[:3]) < 0.05), False),
                    max(timeout_s, far / 0.4 + 30.0), f"the vehicle back at {goal}", interval=0.05)
            except AssertionError as e:
                why = f"positioning: {e}"
                self.log(why)
                return why
            if self.failsafe_since(t0)[0] is None:
                time.sleep(3.0)
            t, s = self.failsafe_since(t0)
            if t is None:
                return None
            why = f"positioning to {goal} (try {attempt + 1}): FAILSAFE {t - t0:.1f} s after its goal: {s.get('reason')}"
            self.log(why + "; re-arming")
            if not self.recover():
                raise RuntimeError("could not re-arm after a FAILSAFE while positioning")
        return why

    # ------------------------------------------------------------------ one flight

    def fly(self, label: str, goal: tuple, record_s: float | None) -> dict:
        a = self.a
        tr = self.track()
        start = tr[-1]
        t0 = self.send_goal(goal)
        self.log(f"{label}: goal {goal} from ({start[1]:.3f}, {start[2]:.3f}, {start[3]:.3f}, {math.degrees(start[4]):.1f} deg)")
        t_arrive = t_fs = None
        next_print = t0 + (2.0 if record_s else 5.0)
        while True:
            time.sleep(0.05)
            now = time.monotonic()
            last = self.track()[-1]
            if t_arrive is None:
                t_arrive = next((s[0] for s in self.track()[-100:] if s[0] > t0 and math.dist(s[1:4], goal[:3]) < 0.05), None)
            if t_fs is None and self.target != "guided":
                t_fs, st = self.failsafe_since(t0)
                if t_fs is not None:
                    self.log(f"{label}: FAILSAFE {t_fs - t0:.2f} s after the goal: {st.get('reason')} (safe_action {st.get('safe_action')})")
            if now >= next_print:
                next_print += 2.0 if record_s else 5.0
                d = self.d()
                self.log(f"  t {now - t0:5.1f} s  N {last[1]:7.2f} E {last[2]:7.2f} D {last[3]:6.2f} psi {math.degrees(last[4]):6.1f}  "
                         f"speed {math.hypot(last[5], last[6]):.2f} m/s  to goal {math.dist(last[1:4], goal[:3]):6.2f} m  "
                         + ("" if self.target == "guided" else f"{d.get('mode')} sat {d.get('saturated')} gov {_r(d.get('governor'))}"))
            if record_s is not None:
                if now - t0 >= record_s:
                    break
                continue
            if t_arrive is not None and now - t_arrive >= a.hold_s:
                break
            if t_fs is not None and now - t_fs >= a.after_s:
                break
            if now - t0 >= a.timeout_s:
                break
            if math.dist(last[1:4], goal[:3]) > a.abort_m:
                self.log(f"{label}: {a.abort_m:g} m from the goal: ended")
                break
        t_end = time.monotonic()
        samples = [s for s in self.track() if t0 <= s[0] <= t_end]
        status = [(t, s) for t, s in self.status if t0 <= t <= t_end]
        m = measure(samples, t0, goal, start, status)
        raw = {"t0": t0, "columns": ["t", "N", "E", "D", "psi", "vN", "vE", "vD"], "track": samples,
               "nav_columns": ["t", "N", "E", "D", "psi", "u", "v", "w", "r"], "nav": [x for x in self.nav if t0 <= x[0] <= t_end],
               "status": status}
        raw_path = self.work / f"flight{len(self.results['flights'])}-{label.split(':')[0].replace(' ', '_')}.json"
        raw_path.write_text(json.dumps(raw, default=str))
        m["raw"] = str(raw_path)
        m.update(label=label, goal=list(goal), start=[round(x, 4) for x in start[1:5]], duration_s=round(t_end - t0, 2),
                 loadavg=[round(x, 2) for x in os.getloadavg()])
        if status:  # how well the daemon kept time on this host during the flight
            m["daemon_nav_age_p99_ms"] = _r(max((s.get("nav_age_ms") or {}).get("p99") or 0 for _, s in status), 1)
            m["daemon_missed_deadlines"] = (status[-1][1].get("missed_deadlines") or 0) - (status[0][1].get("missed_deadlines") or 0)
            m["oscillation"] = oscillation(self.nav, m["failsafe_s"] and t0 + m["failsafe_s"])
        if self.target == "guided":
            m["vehicle_modes"] = sorted({(mode, armed) for t, mode, armed in self.obs.heartbeats if t0 <= t <= t_end})
            m["texts"] = [(round(t - t0, 2), x) for t, x in self.obs.texts if t0 <= t <= t_end]
        else:
            m["bridge_events"] = sorted({e for t, s in self.bstatus if t0 <= t <= t_end for e in (s.get("events") or [])})[-20:]
            m["texts"] = [(round(t - t0, 2), x) for t, x in self.obs.texts if t0 <= t <= t_end]
        self.log(f"{label}: " + ", ".join(f"{k} {v}" for k, v in m.items() if k in SUMMARY_KEYS))
        return m

    def close(self) -> None:
        for link in (self.gcs, self.obs):
            if link is not None:
                link.close()
        for p in (self.bridge, self.daemon):
            if p is not None:
                p.stop()
        if self.session is not None:
            self.session.close()
        if self.vehicle is not None:
            try:
                os.killpg(self.vehicle.pid, signal.SIGTERM)
                self.vehicle.wait(10)
            except ProcessLookupError:
                pass
            except subprocess.TimeoutExpired:
                os.killpg(self.vehicle.pid, signal.SIGKILL)
                self.vehicle.wait(5)
        self.vlog.close()


SUMMARY_KEYS = ("t_10cm_s", "t_5cm_s", "t_5cm_settled_s", "overshoot_m", "path_ratio", "peak_speed_m_s", "hold_rms_m",
                "heading_hold_rms_deg", "depth_move_max_m", "failsafe_s", "failsafe_reason", "final_distance_m")


def _r(x, n: int = 3):
    return None if x is None else round(x, n)


def measure(samples: list, t0: float, goal: tuple, start: tuple, status: list) -> dict:
    """The figures of one flight from (t, N, E, D, psi, vN, vE, vD) samples and the daemon's status samples."""
    g3, s3 = goal[:3], start[1:4]
    psi_g = math.radians(goal[3])
    dist = lambda s: math.dist(s[1:4], g3)  # noqa: E731
    straight = math.dist(g3, s3) or 1e-9
    u = [(g - s) / straight for g, s in zip(g3, s3)]
    first = lambda tol: next((s[0] - t0 for s in samples if dist(s) < tol), None)  # noqa: E731
    t5, t10 = first(0.05), first(0.10)
    settled = None
    if samples and dist(samples[-1]) < 0.05:
        out = [s for s in samples if dist(s) >= 0.05]
        settled = (next((s[0] for s in samples if s[0] > out[-1][0]), samples[0][0]) - t0) if out else 0.0
    rel = [[a - b for a, b in zip(s[1:4], s3)] for s in samples]
    along = [sum(r * x for r, x in zip(p, u)) for p in rel]
    cross = [math.dist(p, [al * x for x in u]) for p, al in zip(rel, along)]
    # path length over 5 Hz positions, up to the first 5 cm (or the end)
    t_path_end = t0 + t5 if t5 is not None else (samples[-1][0] if samples else t0)
    pts, nxt = [], t0
    for s in samples:
        if s[0] > t_path_end:
            break
        if s[0] >= nxt:
            pts.append(s[1:4])
            nxt = s[0] + 0.2
    if samples and t5 is not None:
        pts.append(next(s for s in samples if s[0] >= t_path_end)[1:4])
        pts.append(g3)  # the last few cm to the goal itself: a straight flight scores 1
    path = sum(math.dist(p, q) for p, q in zip(pts, pts[1:]))
    hold = [s for s in samples if t5 is not None and s[0] >= t0 + t5 + 2.0]
    fs = next(((t, s) for t, s in status if s.get("mode") == "FAILSAFE"), None)
    if fs is not None:  # the hold is not a hold after a FAILSAFE
        hold = [s for s in hold if s[0] < fs[0]]
    active = [s for t, s in status if t >= t0 + 1.0 and s.get("mode") == "ACTIVE"]
    rms = lambda xs: math.sqrt(sum(x * x for x in xs) / len(xs)) if xs else None  # noqa: E731
    hdg = lambda s: math.degrees(wrap(s[4] - psi_g))  # noqa: E731
    move = [s for s in samples if t5 is None or s[0] <= t0 + t5]
    horizontal = math.hypot(g3[0] - s3[0], g3[1] - s3[1]) > 0.5
    m = {
        "distance_m": _r(straight),
        "t_10cm_s": _r(t10, 2), "t_5cm_s": _r(t5, 2), "t_5cm_settled_s": _r(settled, 2),
        "overshoot_m": _r(max(0.0, max(along, default=0.0) - straight), 4),
        "cross_track_max_m": _r(max(cross, default=0.0), 4),
        "path_m": _r(path, 3), "path_ratio": _r(path / straight, 3),
        "peak_speed_m_s": _r(max((math.hypot(s[5], s[6]) for s in samples), default=None)),
        "peak_heave_m_s": _r(max((abs(s[7]) for s in samples if s[3] > 1.0), default=None)),  # deeper than 1 m: not the surface's fall
        "hold_s": _r(hold[-1][0] - hold[0][0], 1) if hold else None,
        "hold_rms_m": _r(rms([dist(s) for s in hold]), 4),
        "heading_hold_rms_deg": _r(rms([hdg(s) for s in hold]), 3),
        "heading_move_max_deg": _r(max((abs(hdg(s)) for s in move), default=None), 1) if not abs(goal[3] - math.degrees(start[4])) > 5 else None,
        "heading_final_deg": _r(hdg(samples[-1]), 2) if samples else None,
        "depth_move_max_m": _r(max((abs(s[3] - g3[2]) for s in move), default=None), 4) if horizontal else None,
        "depth_hold_rms_m": _r(rms([s[3] - g3[2] for s in hold]), 4),
        "final_distance_m": _r(dist(samples[-1])) if samples else None,
        "speed_last_20s_m_s": _r(sum(math.hypot(s[5], s[6]) for s in samples if s[0] >= samples[-1][0] - 20.0)
                                 / max(1, sum(1 for s in samples if s[0] >= samples[-1][0] - 20.0))) if samples else None,
        "max_distance_m": _r(max((dist(s) for s in samples), default=None)),
        "failsafe_s": _r(fs[0] - t0, 2) if fs else None,
        "failsafe_reason": fs[1].get("reason") if fs else None,
        "failsafe_safe_action": fs[1].get("safe_action") if fs else None,
        "failsafe_at": ({"eta": [_r(x) for x in (fs[1].get("eta") or [])], "error": [_r(x) for x in (fs[1].get("error") or [])],
                         "tau_c": [_r(x, 2) for x in (fs[1].get("tau_c") or [])]} if fs else None),
        "modes": sorted({f"{s.get('mode')}: {s.get('reason')}" for t, s in status}),
        "saturated_share": _r(sum(1 for s in active if any(s.get("saturated") or [])) / len(active), 3) if active else None,
        "governor_min": _r(min((s.get("governor") for s in active if s.get("governor") is not None), default=None)),
    }
    # the time series, every 0.5 s: t, N, E, D, heading (deg), horizontal speed, distance to the goal, daemon mode,
    # saturated (any DOF), governor
    series, nxt, k = [], t0, 0
    for s in samples:
        if s[0] < nxt:
            continue
        nxt = s[0] + 0.5
        while k + 1 < len(status) and status[k + 1][0] <= s[0]:
            k += 1
        st = status[k][1] if status and status[k][0] <= s[0] else {}
        series.append([_r(s[0] - t0, 2), _r(s[1]), _r(s[2]), _r(s[3]), _r(math.degrees(s[4]), 1), _r(math.hypot(s[5], s[6])),
                       _r(dist(s)), st.get("mode"), any(st.get("saturated") or []) if st else None, _r(st.get("governor"))])
    m["series"] = series
    m["series_columns"] = ["t_s", "N", "E", "D", "psi_deg", "speed_m_s", "dist_m", "mode", "saturated", "governor"]
    return m


def oscillation(nav: list, t_fs: float | None, window_s: float = 1.5) -> dict | None:
    """Before a FAILSAFE: per DOF of the daemon's nav (earth vN, vE, w, yaw rate), the sign changes of its velocity and
    its range over the last `window_s` (which DOF the monitor saw reverse)."""
    if t_fs is None:
        return None
    part = [x for x in nav if t_fs - window_s <= x[0] <= t_fs]
    if not part:
        return None
    fns = {"vN": lambda x: x[5] * math.cos(x[4]) - x[6] * math.sin(x[4]), "vE": lambda x: x[5] * math.sin(x[4]) + x[6] * math.cos(x[4]),
           "w": lambda x: x[7], "r_deg_s": lambda x: math.degrees(x[8])}
    out = {}
    for k, fn in fns.items():
        v = [fn(x) for x in part]
        sg = [1 if a > 0 else -1 for a in v]
        out[k] = {"sign_changes": sum(1 for a, b in zip(sg, sg[1:]) if a != b), "min": _r(min(v)), "max": _r(max(v))}
    return out


def _file_version(root: Path, rel: str | None) -> str | None:
    """The last commit that changed `rel` in `root`, and "+ local changes" if it differs from it (files move under us)."""
    if not rel:
        return None
    try:
        last = subprocess.run(["git", "-C", str(root), "log", "-1", "--format=%h", "--", rel], capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", rel], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"
    return (last or "untracked") + (" + local changes" if dirty else "")


def _commit(root: Path) -> str:
    try:
        return subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def wait_quiet(max_load: float, timeout_s: float) -> None:
    """Until the 1-minute load average is below max_load (this is a 2-core machine others run tests on)."""
    t0 = time.monotonic()
    while os.getloadavg()[0] >= max_load and time.monotonic() - t0 < timeout_s:
        print(f"load average {os.getloadavg()[0]:.2f} >= {max_load:g}: waiting", flush=True)
        time.sleep(30.0)


def run(a) -> dict:
    if a.max_load:
        wait_quiet(a.max_load, a.max_load_wait_s)
    rig = Rig(a)
    res = rig.results
    res["loadavg_start"] = [round(x, 2) for x in os.getloadavg()]
    out = a.out
    try:
        rig.start()
        rig.arm()
        for name in a.flights:
            legs = FLIGHTS[name]
            start_note = None
            if name != "dive":
                start_note = rig.position(HOME)
            for label, goal in legs:
                try:
                    m = rig.fly(label, goal, a.record_s if name != "dive" else None)
                    if start_note:
                        m["start_note"] = start_note
                except (RuntimeError, AssertionError) as e:
                    m = {"label": label, "goal": list(goal), "error": f"{type(e).__name__}: {e}"}
                    rig.log(f"{label}: {m['error']}")
                res["flights"].append(m)
                if out:
                    out.write_text(json.dumps(res, indent=1, default=str))
                if m.get("failsafe_s") is not None or m.get("error"):
                    if not rig.recover():
                        raise RuntimeError("could not re-arm after a FAILSAFE")
    except Exception as e:  # the figures so far are kept
        res["error"] = f"{type(e).__name__}: {e}"
        rig.log(res["error"])
    finally:
        res["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
        if rig.status:
            res["daemon_last"] = {k: rig.d().get(k) for k in ("mode", "reason", "nav_rate_hz", "nav_age_ms", "missed_deadlines", "rejected")}
        if rig.bstatus:
            res["bridge_last"] = {k: rig.b().get(k) for k in ("vehicle_armed", "vehicle_mode_name", "rates_hz", "events")}
        rig.close()
        if out:
            out.write_text(json.dumps(res, indent=1, default=str))
    return res


def _f(x, unit: str = "", scale: float = 1.0, digits: int = 3) -> str:
    if x is None:
        return "-"
    return f"{x * scale:.0f}{unit}" if abs(x * scale) >= 10 ** digits else f"{x * scale:.{digits}g}{unit}"


def table(res: dict) -> str:
    who = "ArduSub GUIDED" if res["target"] == "guided" else f"phtrack ({res.get('controller')})"
    load = f"load average {res.get('loadavg_start')} at start, {res.get('loadavg_end')} at end"
    if res.get("file_versions"):
        who += " (files at " + ", ".join(f"{Path(k).name} {v}" for k, v in res["file_versions"].items()) + ")"
    lines = [f"### {res.get('label') or res['target']}: {who} on {'the face' if res['target'] == 'face' else 'the real SITL'} "
             f"@{res.get('commit')} ({res.get('root')}); measured from {res.get('measured_from')}"
             + (f"; face from {res['face_root']}" if res.get("face_root") else "")
             + (f"; daemon file with {res['daemon_set']}" if res.get("daemon_set") else "")
             + (f"; face with {res['face_param']}" if res.get("face_param") else "")
             + (f"; SITL and observer at SCHED_FIFO {res['fifo']}" if res.get("fifo") else "") + f"; {load}",
             "| flight | to 10 cm | to 5 cm | stays in 5 cm | overshoot | path / line | peak speed (h / v) | hold RMS | "
             "heading hold RMS | depth err move max / hold RMS | FAILSAFE | saturated | GUIDED (issue) to 5 cm / overshoot |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in res["flights"]:
        if m.get("error") and "t_5cm_s" not in m:
            lines.append(f"| {m['label']} | error: {m['error']} |")
            continue
        g = ISSUE_GUIDED.get(m["label"])
        fs = "no" if m["failsafe_s"] is None else f"{m['failsafe_s']:g} s: {m['failsafe_reason']}"
        lines.append(
            f"| {m['label']} | {_f(m['t_10cm_s'], ' s')} | {_f(m['t_5cm_s'], ' s')} | {_f(m['t_5cm_settled_s'], ' s')} | "
            f"{_f(m['overshoot_m'], ' cm', 100, 2) if (m['overshoot_m'] or 0) < 1 else _f(m['overshoot_m'], ' m')} | {_f(m['path_ratio'], '', 1, 4)} | {_f(m['peak_speed_m_s'], '')} / "
            f"{_f(m['peak_heave_m_s'], ' m/s')} | {_f(m['hold_rms_m'], ' mm', 1000, 2)} | {_f(m['heading_hold_rms_deg'], ' deg', 1, 2)} | "
            f"{_f(m['depth_move_max_m'], ' cm', 100, 2)} / {_f(m['depth_hold_rms_m'], ' mm', 1000, 2)} | {fs} | "
            f"{_f(m['saturated_share'], ' %', 100, 2)} | {'-' if g is None else f'{g[0]:g} s / {g[1] * 100:g} cm'} |")
    extra = [m for m in res["flights"] if m.get("final_distance_m") is not None and (m["final_distance_m"] > 0.25 or m["failsafe_s"] is not None)]
    for m in extra:
        lines.append(f"- {m['label']}: after {m['duration_s']:g} s {m['final_distance_m']:g} m from the goal (at most "
                     f"{m['max_distance_m']:g} m), path {m['path_m']:g} m, peak speed {m['peak_speed_m_s']:g} m/s, mean speed over the "
                     f"last 20 s {m.get('speed_last_20s_m_s')} m/s, final heading "
                     f"error {m['heading_final_deg']:g} deg; modes {m['modes']}; at FAILSAFE {m['failsafe_at']}"
                     + (f"; nav 1.5 s before it (sign changes, range): " + ", ".join(
                         f"{k} {o['sign_changes']} [{o['min']:g}, {o['max']:g}]" for k, o in m['oscillation'].items())
                        if m.get("oscillation") else ""))
    for m in res["flights"]:
        if m.get("start_note"):
            lines.append(f"- {m['label']}: started from {m.get('start')}, not (0, 0, 10, 0): {m['start_note']}")
    if res.get("error"):
        lines.append(f"- run error: {res['error']}")
    return "\n".join(lines)


def series_table(m: dict, every_s: float = 2.0) -> str:
    lines = [f"{m['label']}: " + " ".join(f"{c:>9}" for c in m["series_columns"])]
    nxt = 0.0
    for row in m["series"]:
        if row[0] + 1e-6 >= nxt:
            nxt += every_s
            lines.append(" " * (len(m['label']) + 2) + " ".join(f"{str(x):>9}" for x in row))
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(prog="python -m bench.sitl_flights", description=__doc__.split("\n")[0],
                                epilog=__doc__.split("\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    for name in ("sitl", "face", "guided"):
        q = sub.add_parser(name, help={"sitl": "phtrack on the real ArduSub SITL", "face": "phtrack on the plant's ArduSub face",
                                       "guided": "ArduSub GUIDED on the real ArduSub SITL (no phtrack)"}[name])
        q.add_argument("--instance", type=int, default=1, help="SITL instance (MAVLink on 5760 + 10 I); default 1")
        q.add_argument("--root", type=Path, default=HERE, help="the checkout phtrack's processes run from (default this one)")
        q.add_argument("--controller", default=CONTROLLER, help=f"daemon file, relative to --root (default {CONTROLLER})")
        q.add_argument("--bridge", default=BRIDGE, help=f"bridge file, relative to --root (default {BRIDGE})")
        q.add_argument("--sim", default=SIM, help=f"face: plant file, relative to --root (default {SIM})")
        q.add_argument("--face-root", type=Path, default=None, help="face: run the face from this checkout instead (default --root)")
        q.add_argument("--face-param", action="append", default=[], metavar="NAME=VALUE",
                       help="face: an ArduSub parameter of the face, e.g. SIM_NAV_DELAY_MS=10 (repeatable)")
        q.add_argument("--daemon-set", action="append", default=[], metavar="SECTION.KEY=TOML",
                       help='a key of the daemon file\'s copy, e.g. gains.drag_at=\'"measured"\' (diagnostics; repeatable)')
        q.add_argument("--measure", choices=("truth", "observer"), default="truth", help="face: from the plant's truth (default) or the observer")
        q.add_argument("--ekf-origin-s", type=float, default=0.0, help="face: SIM_EKF_ORIGIN_S (the firmware's is ~40 s)")
        q.add_argument("--flights", default="dive,north2,diagonal,L", help="dive,north2,diagonal,L (default: all, in order)")
        q.add_argument("--hold-s", type=float, default=15.0, help="a flight ends this long after the first 5 cm (default 15)")
        q.add_argument("--timeout-s", type=float, default=60.0, help="a flight ends at this if it has not arrived (default 60)")
        q.add_argument("--after-s", type=float, default=5.0, help="a flight ends this long after a FAILSAFE (default 5)")
        q.add_argument("--abort-m", type=float, default=60.0, help="a flight ends this far from its goal (default 60)")
        q.add_argument("--record-s", type=float, default=None, help="flights after the dive recorded for exactly this long")
        q.add_argument("--fifo", type=int, default=10 if name != "face" else 0,
                       help="SCHED_FIFO priority of the SITL (chrt -f) and of the observer's receive thread, below phtrack's 20: "
                            "the firmware keeps real time on a busy host (default 10 for sitl/guided; 0: normal scheduling)")
        q.add_argument("--max-load", type=float, default=None, help="first wait until the 1-min load average is below this")
        q.add_argument("--max-load-wait-s", type=float, default=1800.0, help="... for at most this long (default 1800)")
        q.add_argument("--label", default="", help="what this run is, in the report")
        q.add_argument("--out", type=Path, default=None, help="JSON file of the figures (also printed)")
        q.add_argument("--work", type=Path, default=None, help="logs and config copies (default /tmp/sitl_flights-<pid>)")
    q = sub.add_parser("report", help="the tables of earlier runs' JSON files")
    q.add_argument("files", type=Path, nargs="+")
    q.add_argument("--series", action="store_true", help="also each flight's time series, every 2 s")
    q.add_argument("--recompute", action="store_true", help="the figures again from each flight's raw file (this version's measure)")
    a = p.parse_args()
    if a.what == "report":
        for f in a.files:
            res = json.loads(f.read_text())
            if a.recompute:
                for i, m in enumerate(res["flights"]):
                    if m.get("raw") and Path(m["raw"]).exists():
                        raw = json.loads(Path(m["raw"]).read_text())
                        keep = {k: m[k] for k in ("label", "goal", "start", "duration_s", "loadavg", "daemon_nav_age_p99_ms",
                                                  "daemon_missed_deadlines", "oscillation", "raw", "start_note", "bridge_events",
                                                  "texts", "vehicle_modes") if k in m}
                        res["flights"][i] = {**measure(raw["track"], raw["t0"], tuple(m["goal"]), (raw["t0"], *m["start"]),
                                                       raw["status"]), **keep}
            print(table(res))
            if a.series:
                for m in res["flights"]:
                    if m.get("series"):
                        print(series_table(m))
            print()
        return 0
    a.root = a.root.resolve()
    a.face_root = a.face_root.resolve() if a.face_root else None
    a.flights = [f for f in a.flights.split(",") if f]
    bad = [f for f in a.flights if f not in FLIGHTS]
    if bad:
        p.error(f"unknown flights {bad}: choose from {','.join(FLIGHTS)}")
    a.work = (a.work or Path(f"/tmp/sitl_flights-{os.getpid()}")).resolve()
    if a.out:
        a.out = a.out.resolve()
    res = run(a)
    print(json.dumps({k: v for k, v in res.items() if k != "flights"} | {"flights": [{k: v for k, v in m.items() if k != "series"}
                                                                               for m in res["flights"]]}, indent=1, default=str))
    print()
    print(table(res))
    if a.record_s:
        for m in res["flights"]:
            if m.get("series"):
                print(series_table(m))
    return 1 if res.get("error") else 0


if __name__ == "__main__":
    sys.exit(main())
