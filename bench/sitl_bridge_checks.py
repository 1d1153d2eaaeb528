"""The bridge against the real ArduSub SITL (issue 22, "Also found on the real SITL"), and the same checks on the face.

    flock /tmp/sitl.lock .venv/bin/python -m bench.sitl_bridge_checks sitl --instance 3 --out /tmp/checks_sitl.json
    flock /tmp/sitl.lock .venv/bin/python -m bench.sitl_bridge_checks face --out /tmp/checks_face.json
    .venv/bin/python -m bench.sitl_bridge_checks report /tmp/checks_sitl.json [/tmp/checks_face.json ...]
    (--root DIR runs phtrack's processes from another checkout, e.g. a worktree with the older bridge: the "before";
    --label names the run in the report)

`sitl` starts the firmware (`../shared/ardusub-sitl/run.sh OUTDIR vectored_6dof INSTANCE`; MAVLink on 5760 + 10 I for
the bridge, + 2 for a second GCS, + 3 for a read-only observer), `face` the plant's ArduSub face
(`configs/sim.ardusub_sitl_4dof.toml`, three links, SIM_EKF_ORIGIN_S 40 as the firmware's). Then phtrack's daemon
(`configs/controller.bluerov2_4dof.toml`) and bridge (`configs/bridge.bluerov2_4dof.toml`), their own ports and name,
a second GCS (system id 255, MAV_GCS_SYSID, as QGroundControl: heartbeats, commands, MANUAL_CONTROL) and an observer
(system id 250: no heartbeat, no control; RC_CHANNELS and HEARTBEAT at its link's asked rates). In order:

1. other_gcs_arm: phtrack idle (STANDBY), the second GCS sets GUIDED and arms: is it still armed 5 s later, and what
   did the bridge do (issue: "controller STANDBY: disarming" 0.24 s later)?
2. centred_pilot: phtrack armed, diving to 3 m then driving 2 m north; the second GCS's centred MANUAL_CONTROL at 25 Hz
   for 10 s: when bridge/status first says other_pilot, whether it says so in every status until the joystick stops,
   and when it clears after (issue: set 0.21 s, cleared at 1.2 s); channel 7 as the observer sees it.
3. controller_killed: phtrack armed and holding, the daemon SIGKILLed: when bridge/status says controller_mode None
   (issue: ACTIVE for 4.4 s), neutral, on_stale. The daemon is started again.
4. reboot: phtrack armed and holding, the second GCS reboots the vehicle, forced (param6 20190226; an unforced one is
   refused while armed): the bridge back, nav back at 50 Hz (EKF origin), the daemon's FAILSAFE reason, then
   `setpoint arm`: its answer, HOLD, the vehicle armed in MANUAL, still holding 5 s later.
5. runaway (the bridge's own runaway handling, no daemon: this script publishes the controller's status and neutral
   cmd/rc as the daemon does, and asks bridge/control to arm): FAILSAFE "runaway: ..." with safe_action hold, then
   surface: the firmware's mode and the bridge's COMMAND_ACK event; HOLD again: MANUAL.
Each check's figures go to the JSON file; `report` prints them side by side.
"""

from __future__ import annotations

import argparse
import json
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
GUIDED, MANUAL, ALT_HOLD, SURFACE = 4, 19, 2, 9
FORCE_REBOOT = 20190226


class Proc:
    """A phtrack subcommand run from `root`, its output kept."""

    def __init__(self, root: Path, args: list[str]):
        self.proc = subprocess.Popen([sys.executable, "-m", "clients.cli", *args], cwd=root, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(8)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Mav:
    """A MAVLink peer of the vehicle: every message kept with its arrival time; optionally a GCS (heartbeats at 1 Hz,
    MANUAL_CONTROL at `manual` = (x, y, z, r, hz))."""

    def __init__(self, url: str, sysid: int, gcs: bool):
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=190, dialect="ardupilotmega",
                                               autoreconnect=True)
        self.mav = self.conn.mav
        self.gcs, self.manual = gcs, None
        self.msgs: list = []
        self.lock = threading.Lock()
        self.stop_ev = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def send(self, fn, *args):
        with self.lock:
            try:
                getattr(self.conn.mav, f"{fn}_send")(*args)
            except (OSError, ValueError):
                pass

    def _run(self):
        next_hb = next_manual = 0.0
        while not self.stop_ev.is_set():
            now = time.monotonic()
            if self.gcs and now >= next_hb:
                self.send("heartbeat", 6, 8, 0, 0, 4)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE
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
            if m is not None and m.get_type() != "BAD_DATA" and m.get_srcSystem() == 1:
                self.msgs.append((time.monotonic(), m))

    def of(self, kind: str, since: float = 0.0):
        return [(t, m) for t, m in list(self.msgs) if t >= since and m.get_type() == kind and m.get_srcComponent() == 1]

    def command(self, cmd: int, *params: float, timeout: float = 5.0):
        t0 = time.monotonic()
        p = list(params) + [0.0] * (7 - len(params))
        self.send("command_long", 1, 1, cmd, 0, *p)
        try:
            t, m = wait_for(lambda: next(((t, m) for t, m in self.of("COMMAND_ACK", t0) if m.command == cmd), None), timeout,
                            f"COMMAND_ACK {cmd}")
        except AssertionError:
            return None, None
        return t - t0, m.result

    def ask(self, msg_id: int, hz: float):
        self.send("command_long", 1, 1, 511, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)  # MAV_CMD_SET_MESSAGE_INTERVAL

    def texts(self, since: float):
        return [(round(t - since, 3), m.text) for t, m in self.of("STATUSTEXT", since)]

    def close(self):
        self.stop_ev.set()
        self.thread.join(2)
        self.conn.close()


def armed(m) -> bool:
    return bool(m.base_mode & 128)


class Rig:
    def __init__(self, target: str, instance: int, root: Path, out: Path):
        self.target, self.root, self.out = target, root, out
        self.tmp = out.parent / f"{out.stem}-files"
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.vlog = open(self.tmp / "vehicle.log", "w")
        if target == "sitl":
            base = 5760 + 10 * instance
            self.vehicle = subprocess.Popen(["bash", str(RUN_SH), str(SITL_DIR), "vectored_6dof", str(instance)],
                                            stdout=self.vlog, stderr=subprocess.STDOUT, start_new_session=True)
            self.urls = [f"tcp:127.0.0.1:{base + k}" for k in (0, 2, 3)]
        else:
            ports = [free_port() for _ in range(3)]
            cfg = configure(root / "configs/sim.ardusub_sitl_4dof.toml", self.tmp, f"face{ports[0]}", free_port(), (free_port(),))
            args = [sys.executable, "-m", "clients.cli", "sim", "--config", str(cfg), "--param", "SIM_EKF_ORIGIN_S=40"]
            for p in ports:
                args += ["--mavlink", f"tcpin:127.0.0.1:{p}"]
            self.vehicle = subprocess.Popen(args, cwd=root, stdout=self.vlog, stderr=subprocess.STDOUT, start_new_session=True)
            self.urls = [f"tcp:127.0.0.1:{p}" for p in ports]
        self.name = f"chk{os.getpid() % 100000}"
        self.keys = bus.Keys(self.name)
        self.ctl, self.bp = free_port(), free_port()
        self.daemon_cfg = configure(root / "configs/controller.bluerov2_4dof.toml", self.tmp, self.name, self.ctl, (self.bp,))
        self.bridge_cfg = configure(root / "configs/bridge.bluerov2_4dof.toml", self.tmp, self.name, self.bp, (self.ctl,))
        self.t0 = time.monotonic()
        self.results: dict = {"target": target, "root": str(root), "commit": _commit(root)}
        self.daemon = self.bridge = None
        self.gcs = self.obs = None
        self.session = None

    def start(self):
        time.sleep(2.0)  # the vehicle's sockets listening (SITL waits for its first link, the bridge's, to connect)
        self.bridge = Proc(self.root, ["bridge", "--mavlink", self.urls[0], "--config", str(self.bridge_cfg)])
        self.daemon = Proc(self.root, ["controller", "--config", str(self.daemon_cfg)])
        self.session = open_session(ZenohConfig(listen=(), connect=(f"tcp/127.0.0.1:{self.ctl}", f"tcp/127.0.0.1:{self.bp}"),
                                                config_file=None))
        self.status, self.bstatus = [], []
        for key, out in ((self.keys.status, self.status), (self.keys.bridge_status, self.bstatus)):
            self.session.declare_subscriber(key, lambda s, out=out: out.append((time.monotonic(), bus.decode_map(s.payload.to_bytes()))))
        wait_for(lambda: self.bstatus and self.bstatus[-1][1]["vehicle_alive"], 60, "the bridge on the vehicle")
        self.gcs = Mav(self.urls[1], GCS_SYSID, gcs=True)
        self.obs = Mav(self.urls[2], OBSERVER_SYSID, gcs=False)
        wait_for(lambda: self.obs.of("HEARTBEAT"), 20, "the vehicle's heartbeat on the observer's link")
        self.obs.ask(65, 50.0)  # RC_CHANNELS at 50 Hz on the observer's link
        t_nav = wait_for(lambda: next((t for t, s in self.status if (s.get("nav_rate_hz") or 0) > 40), None), 120,
                         "nav at 50 Hz at the daemon (the EKF origin)")
        self.results["nav_after_start_s"] = round(t_nav - self.t0, 1)
        self.log(f"nav at 50 Hz {t_nav - self.t0:.1f} s after the start")

    # ------------------------------------------------------------ helpers

    def log(self, text):
        print(f"[{time.monotonic() - self.t0:7.2f}] {text}", flush=True)

    def cli(self, *args, timeout=120):
        r = subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", args[0], "--vehicle", self.name, "--connect",
                            f"tcp/127.0.0.1:{self.ctl}", *args[1:]], cwd=self.root, capture_output=True, text=True, timeout=timeout)
        self.log(f"setpoint {' '.join(args)}: exit {r.returncode}: {r.stdout.strip()[-300:]}")
        return r

    def b(self):
        return self.bstatus[-1][1]

    def d(self):
        return self.status[-1][1]

    def first(self, samples, since, pred):
        return next(((t, s) for t, s in list(samples) if t >= since and pred(s)), (None, None))

    def events(self, since):
        """The bridge's log lines from `since` (monotonic), as (s after since, text)."""
        wall0 = time.time() - (time.monotonic() - since)
        out = []
        for ln in list(self.bridge.lines):
            if ln[:2] != "20":
                continue
            t = time.mktime(time.strptime(ln[:19], "%Y-%m-%d %H:%M:%S")) + int(ln[20:23]) / 1000.0
            if t >= wall0 - 0.001:
                out.append((round(t - wall0, 3), ln[24:].split(" ", 2)[-1]))
        return out

    def hold(self):
        """phtrack armed and holding (arming again if it must)."""
        if self.d()["mode"] != "HOLD":
            r = self.cli("arm")
            if r.returncode != 0:
                raise RuntimeError(f"arm refused: {r.stdout} {r.stderr}")
        wait_for(lambda: self.d()["mode"] == "HOLD" and self.b()["vehicle_armed"], 10, "HOLD, armed")

    def close(self):
        for m in (self.gcs, self.obs):
            if m is not None:
                m.close()
        for p in (self.bridge, self.daemon):
            if p is not None:
                p.stop()
        if self.session is not None:
            self.session.close()
        try:
            os.killpg(self.vehicle.pid, signal.SIGTERM)
            self.vehicle.wait(10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(self.vehicle.pid, signal.SIGKILL)
        (self.tmp / "bridge.log").write_text("\n".join(self.bridge.lines if self.bridge else []))
        (self.tmp / "daemon.log").write_text("\n".join(self.daemon.lines if self.daemon else []))

    # ------------------------------------------------------------ the checks

    def other_gcs_arm(self):
        g = self.gcs
        assert self.d()["mode"] == "STANDBY", self.d()["mode"]
        r = {"mode_ack": g.command(176, 1, GUIDED)[1]}  # MAV_CMD_DO_SET_MODE
        t0 = time.monotonic()
        dt, r["arm_ack"] = g.command(400, 1)  # MAV_CMD_COMPONENT_ARM_DISARM
        time.sleep(5.0)
        hb = self.obs.of("HEARTBEAT", t0 + (dt or 0) + 0.05)
        off = next((t for t, m in hb if not armed(m)), None)
        r["heartbeats"] = len(hb)
        r["disarmed_after_s"] = None if off is None else round(off - t0, 2)
        r["armed_all_5s"] = bool(hb) and off is None
        r["modes"] = sorted({m.custom_mode for _, m in hb})
        r["bridge_events"] = self.events(t0)
        r["bridge_armed_by_phtrack"] = self.b().get("armed_by_phtrack")
        r["texts"] = self.obs.texts(t0)
        self.log(f"other GCS arm in GUIDED: {r}")
        g.command(400, 0)
        g.command(176, 1, MANUAL)
        self.results["other_gcs_arm"] = r

    def centred_pilot(self):
        self.hold()
        self.cli("goto", "0", "0", "0", "--depth", "3", "--wait", "--wait-timeout", "60")
        self.cli("goto", "2", "0", "0")
        time.sleep(1.0)
        r = {"daemon_mode_before": self.d()["mode"]}
        t0 = time.monotonic()
        self.gcs.manual = (0, 0, 500, 0, 25.0)
        time.sleep(10.0)
        t_off = time.monotonic()
        self.gcs.manual = None
        time.sleep(4.0)
        seen_t, seen = self.first(self.bstatus, t0, lambda s: s["other_pilot"])
        r["set_after_s"] = None if seen_t is None else round(seen_t - t0, 3)
        r["first_text"] = seen and seen["other_pilot"]
        during = [(t, s) for t, s in self.bstatus if seen_t is not None and seen_t <= t <= t_off]
        gaps = [round(t - t0, 2) for t, s in during if not s["other_pilot"]]
        r["statuses_while_sent"], r["statuses_saying_nobody"] = len(during), len(gaps)
        r["first_cleared_while_sent_s"] = gaps[0] if gaps else None
        clear_t, _ = self.first(self.bstatus, t_off, lambda s: not s["other_pilot"])
        r["cleared_after_stop_s"] = None if clear_t is None else round(clear_t - t_off, 3)
        ch7 = [(round(t - t0, 3), m.chan7_raw) for t, m in self.obs.of("RC_CHANNELS", t0 - 1.0)]
        r["ch7_changes"] = [c for i, c in enumerate(ch7) if i == 0 or c[1] != ch7[i - 1][1]][:40]
        fs_t, fs = self.first(self.status, t0, lambda s: s["mode"] == "FAILSAFE")
        r["daemon_failsafe_after_s"] = None if fs_t is None else round(fs_t - t0, 3)
        r["daemon_reason"] = fs and fs["reason"]
        r["bridge_events"] = self.events(t0)[:30]
        self.log(f"centred pilot: {r}")
        self.results["centred_pilot"] = r

    def controller_killed(self):
        self.hold()
        t0 = time.monotonic()
        self.daemon.proc.kill()
        time.sleep(6.0)
        r = {}
        t, _ = self.first(self.bstatus, t0, lambda s: s["controller_mode"] is None)
        r["controller_unknown_after_s"] = None if t is None else round(t - t0, 3)
        last = [s["controller_mode"] for tt, s in self.bstatus if tt >= t0]
        r["controller_mode_seen"] = sorted({str(m) for m in last})
        t, _ = self.first(self.bstatus, t0, lambda s: not s["vehicle_armed"])
        r["disarmed_after_s"] = None if t is None else round(t - t0, 3)
        r["bridge_events"] = self.events(t0)
        self.log(f"controller killed: {r}")
        self.results["controller_killed"] = r
        self.daemon = Proc(self.root, ["controller", "--config", str(self.daemon_cfg)])
        wait_for(lambda: self.status and self.status[-1][0] > time.monotonic() - 0.5 and self.d()["mode"] == "STANDBY"
                 and (self.d().get("nav_rate_hz") or 0) > 40, 30, "the daemon again, nav at 50 Hz")

    def reboot(self):
        self.hold()
        r = {"unforced_ack": self.gcs.command(246, 1)[1]}  # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
        t0 = time.monotonic()
        r["forced_ack"] = self.gcs.command(246, 1, 0, 0, 0, 0, FORCE_REBOOT)[1]
        t, s = wait_for(lambda: next(((t, s) for t, s in self.status if t > t0 and s["mode"] == "FAILSAFE"), None), 10, "FAILSAFE")
        r["daemon_failsafe_after_s"], r["daemon_failsafe_reason"] = round(t - t0, 2), s["reason"]
        t_lost, _ = self.first(self.bstatus, t0, lambda s: not s["vehicle_alive"])
        r["bridge_vehicle_lost_after_s"] = None if t_lost is None else round(t_lost - t0, 2)
        t_back = wait_for(lambda: next((t for t, s in self.bstatus if t > t0 + 0.5 and s["vehicle_alive"]
                                        and any("rebooted" in e or "heartbeat back" in e for e in s["events"])), None), 60,
                          "the bridge back on the rebooted vehicle")
        r["bridge_back_after_s"] = round(t_back - t0, 2)
        t_nav = wait_for(lambda: next((t for t, s in self.status if t > t_back + 2.0 and (s.get("nav_rate_hz") or 0) > 40), None),
                         120, "nav back at 50 Hz")
        r["nav_50hz_after_s"] = round(t_nav - t0, 2)
        time.sleep(1.5)
        r["daemon_after_nav"] = f"{self.d()['mode']}: {self.d()['reason']}"
        t1 = time.monotonic()
        a = self.cli("arm")
        r["arm_exit"], r["arm_answer"] = a.returncode, a.stdout.strip()
        t, _ = self.first(self.status, t1, lambda s: s["mode"] == "HOLD")
        r["hold_after_arm_s"] = None if t is None else round(t - t1, 2)
        t, b = self.first(self.bstatus, t1, lambda s: s["vehicle_armed"] and s["vehicle_mode_name"] == "MANUAL")
        r["armed_manual_after_arm_s"] = None if t is None else round(t - t1, 2)
        time.sleep(5.0)
        r["5s_later"] = f"{self.d()['mode']}: {self.d()['reason']}; vehicle armed {self.b()['vehicle_armed']} in {self.b()['vehicle_mode_name']}"
        r["bridge_events"] = self.events(t0)[:30]
        r["texts"] = self.obs.texts(t0)[:20]
        self.log(f"reboot: {r}")
        self.results["reboot"] = r

    def runaway(self):
        """This script as the controller (the daemon stopped): status and cmd/rc published, arm through bridge/control."""
        self.daemon.stop()
        time.sleep(2.5)  # the bridge's on_stale after the daemon's exit
        pub_status = self.session.declare_publisher(self.keys.status)
        pub_rc = self.session.declare_publisher(self.keys.cmd_rc)
        state = {"mode": "HOLD", "reason": "armed: holding position", "safe_action": None}
        stop = threading.Event()
        seq = [0]

        def env():
            seq[0] += 1
            return bus.Envelope("sitl-check", seq[0], time.time())

        def run():
            k = 0
            while not stop.is_set():
                pub_rc.put(bus.encode_rc(env(), (1500,) * 8, state["mode"]))
                if k % 10 == 0:
                    e = env()
                    pub_status.put(bus.pack({**bus.envelope(e.src, e.seq, e.t), **state}))
                k += 1
                time.sleep(0.02)
        th = threading.Thread(target=run, daemon=True)
        th.start()
        r = {}
        try:
            time.sleep(1.0)
            e = env()
            rep = list(self.session.get(self.keys.bridge_control, payload=bus.pack({**bus.envelope(e.src, e.seq, e.t), "cmd": "arm"}),
                                        timeout=8.0))
            r["arm"] = bus.decode_map(rep[0].ok.payload.to_bytes()).get("reason") if rep and rep[0].ok else "no reply"
            for action, mode in (("hold", ALT_HOLD), ("surface", SURFACE)):
                t0 = time.monotonic()
                state.update(mode="FAILSAFE", reason="runaway: saturated for 3 s without a break", safe_action=action)
                time.sleep(3.0)
                hb = [(round(t - t0, 2), m.custom_mode, armed(m)) for t, m in self.obs.of("HEARTBEAT", t0)]
                t_mode, _ = self.first(self.bstatus, t0, lambda s, mode=mode: s["vehicle_mode"] == mode)
                r[action] = {"mode_after_s": None if t_mode is None else round(t_mode - t0, 3), "heartbeats": hb,
                             "bridge_events": self.events(t0), "texts": self.obs.texts(t0)}
                t1 = time.monotonic()
                state.update(mode="HOLD", reason="armed: holding position", safe_action=None)
                time.sleep(2.0)
                t_back, _ = self.first(self.bstatus, t1, lambda s: s["vehicle_mode"] == MANUAL)
                r[action]["manual_again_after_s"] = None if t_back is None else round(t_back - t1, 3)
                r[action]["events_back"] = self.events(t1)
            self.log(f"runaway: {r}")
        finally:
            stop.set()
            th.join(2)
        self.results["runaway"] = r


def clock_drift(obs: Mav) -> list:
    """The vehicle's clock against this host's: per 10 s of each boot, the least (arrival - time_boot_ms) of RC_CHANNELS
    on the observer's link, less the first block's (s; positive: time_boot_ms fell behind the wall)."""
    out, base, blocks, last_boot = [], None, {}, -1.0
    for t, m in obs.of("RC_CHANNELS"):
        boot = m.time_boot_ms / 1000.0
        if boot < last_boot:  # rebooted: a new segment
            out.append(_blocks(blocks, base))
            base, blocks = None, {}
        last_boot = boot
        k = int(boot // 10)
        blocks[k] = min(blocks.get(k, float("inf")), t - boot)
    out.append(_blocks(blocks, base))
    return out


def _blocks(blocks: dict, base) -> list:
    if not blocks:
        return []
    first = blocks[min(blocks)]
    return [(k * 10, round(v - first, 3)) for k, v in sorted(blocks.items())]


def _commit(root: Path) -> str:
    try:
        return subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def run(target: str, instance: int, root: Path, out: Path, checks: list[str], label: str = "") -> None:
    rig = Rig(target, instance, root, out)
    rig.results["label"] = label
    try:
        rig.start()
        for name in checks:
            try:
                getattr(rig, name)()
            except Exception as e:  # one check failing must not lose the others' figures
                rig.results[name] = {"error": f"{type(e).__name__}: {e}"}
                rig.log(f"{name} failed: {type(e).__name__}: {e}")
            out.write_text(json.dumps(rig.results, indent=1, default=str))
    finally:
        if rig.obs is not None:
            rig.results["vehicle_clock_behind_s"] = clock_drift(rig.obs)
        if rig.bstatus:
            rig.results["bridge_nav_age_ms_last"] = rig.b().get("nav_age_ms")
        rig.close()
        out.write_text(json.dumps(rig.results, indent=1, default=str))


def report(paths: list[Path]) -> None:
    runs = [json.loads(p.read_text()) for p in paths]
    keys = {
        "other_gcs_arm": ("arm_ack", "armed_all_5s", "disarmed_after_s"),
        "centred_pilot": ("set_after_s", "statuses_while_sent", "statuses_saying_nobody", "first_cleared_while_sent_s",
                          "cleared_after_stop_s", "daemon_reason"),
        "controller_killed": ("controller_unknown_after_s", "disarmed_after_s"),
        "reboot": ("unforced_ack", "forced_ack", "daemon_failsafe_after_s", "bridge_back_after_s", "nav_50hz_after_s",
                   "daemon_after_nav", "arm_exit", "hold_after_arm_s", "armed_manual_after_arm_s", "5s_later"),
    }
    print(" | ".join(["check", *(f"{r['target']} {r.get('label', '')} @{r.get('commit')}" for r in runs)]))
    for check, ks in keys.items():
        for k in ks:
            print(" | ".join([f"{check}.{k}", *(str(r.get(check, {}).get(k, r.get(check, {}).get("error", "-"))) for r in runs)]))
    for r in runs:
        ra = r.get("runaway")
        if ra:
            for a in ("hold", "surface"):
                x = ra.get(a, {})
                print(f"runaway.{a} ({r['target']}): mode after {x.get('mode_after_s')} s, MANUAL again after "
                      f"{x.get('manual_again_after_s')} s; {[e for _, e in x.get('bridge_events', []) if 'safe action' in e]}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    for name in ("sitl", "face"):
        q = sub.add_parser(name)
        q.add_argument("--instance", type=int, default=3)
        q.add_argument("--root", type=Path, default=HERE)
        q.add_argument("--out", type=Path, required=True)
        q.add_argument("--label", default="", help="what this run is, in the report (e.g. before, after)")
        q.add_argument("--checks", default="other_gcs_arm,centred_pilot,controller_killed,reboot,runaway")
    q = sub.add_parser("report")
    q.add_argument("files", type=Path, nargs="+")
    a = p.parse_args()
    if a.what == "report":
        report(a.files)
        return 0
    run(a.what, a.instance, a.root.resolve(), a.out.resolve(), a.checks.split(","), a.label)
    return 0


if __name__ == "__main__":
    sys.exit(main())
