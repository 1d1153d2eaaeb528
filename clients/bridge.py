"""`phtrack bridge --mavlink URL --config FILE`: phtrack on an ArduSub vehicle, over MAVLink.

ArduSub's navigation becomes phtrack nav; the daemon's `cmd/rc` becomes
RC_CHANNELS_OVERRIDE (or MANUAL_CONTROL) pilot input; ArduSub's own safety stays on.
- GCS identity (system id 255 by default), HEARTBEAT at 1 Hz; waits for the vehicle's
  heartbeat and refuses a peer that is not MAV_TYPE_SUBMARINE.
- Telemetry: ATTITUDE and LOCAL_POSITION_NED requested with MAV_CMD_SET_MESSAGE_INTERVAL
  (REQUEST_DATA_STREAM if that is not accepted); rates received are reported.
- Nav out on each LOCAL_POSITION_NED (with the newest ATTITUDE): eta, body-frame nu,
  stamped with the sample's time mapped from time_boot_ms (clients/ardusub.py).
- Commands in at a steady rate; stale phtrack commands -> neutral, then released (0), so
  ArduSub's failsafes take over. Vehicle heartbeat lost -> no nav, so the daemon fails safe.
- Arming only on explicit request: the controller's `arm` asks the bridge
  (`phtrack/<v>/bridge/control`), which sets the configured mode and arms, each
  acknowledged or refused with ArduSub's reason (and STATUSTEXT) back to the CLI; the
  controller's STANDBY disarms the vehicle. Events go to `phtrack/<v>/bridge/status`.
"""

from __future__ import annotations

import collections
import logging
import math
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import zenoh

from clients.ardusub import MODES, BootClock, manual_control, nav_from_mavlink, rc_override, rc_release
from service import bus
from service.config import ConfigError, Section, ZenohConfig, choice, read_toml, zenoh_section
from service.runtime import configure_logging
from service.transport import open_session

log = logging.getLogger("phtrack.bridge")
ARMED_MODES = ("ACTIVE", "HOLD", "FAILSAFE")


@dataclass(frozen=True)
class BridgeConfig:
    path: Path
    name: str
    source_system: int
    telemetry_hz: float
    command: str  # "rc" | "manual"
    command_rate_hz: float
    command_timeout_s: float
    release_after_s: float
    heartbeat_timeout_s: float
    arm_with_controller: bool
    mode: str
    zenoh: ZenohConfig


def load_bridge(path: str | Path) -> BridgeConfig:
    path = Path(path)
    doc = Section(path, "", read_toml(path))
    doc.check_keys({"bridge", "zenoh"})
    b = doc.sub("bridge")
    b.check_keys({"name", "source_system", "telemetry_hz", "command", "command_rate_hz", "command_timeout_s",
                  "release_after_s", "heartbeat_timeout_s", "arm_with_controller", "mode"})
    command = choice(b, "command", ("rc", "manual"))
    mode = choice(b, "mode", tuple(MODES))
    arm = b.get("arm_with_controller")
    if not isinstance(arm, bool):
        raise b.error("arm_with_controller", "must be true or false")
    sysid = b.number("source_system", 1, 255)
    return BridgeConfig(path=path, name=b.string("name"), source_system=int(sysid),
                        telemetry_hz=b.number("telemetry_hz", 1.0, 200.0), command=command,
                        command_rate_hz=b.number("command_rate_hz", 10.0, 200.0),
                        command_timeout_s=b.number("command_timeout_s", 0.0, 5.0, lo_open=True),
                        release_after_s=b.number("release_after_s", 0.0, 60.0),
                        heartbeat_timeout_s=b.number("heartbeat_timeout_s", 0.5, 60.0),
                        arm_with_controller=arm, mode=mode, zenoh=zenoh_section(path, doc.get("zenoh")))


class NotASubmarine(RuntimeError):
    pass


class Bridge:
    def __init__(self, cfg: BridgeConfig, url: str):
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import ardupilotmega as mav

        self.mav = mav
        self.cfg, self.url = cfg, url
        self.keys = bus.Keys(cfg.name)
        self.conn = mavutil.mavlink_connection(url, source_system=cfg.source_system, source_component=190,
                                               dialect="ardupilotmega", autoreconnect=True)
        self.src = f"bridge-{uuid.uuid4().hex[:8]}"
        self._seq = 0
        self.clock = BootClock()
        self.attitude = None
        self.vehicle_hb = -math.inf
        self.vehicle_armed = False
        self.vehicle_mode = None
        self.target = (1, 1)
        self.rates: dict[str, list[float]] = {"ATTITUDE": [], "LOCAL_POSITION_NED": []}
        self.events: list[str] = []  # acks, refusals, STATUSTEXT (newest last)
        self.pwm = None
        self.pwm_rx = -math.inf
        self.rc_gate = bus.Gate()
        self.control_gate = bus.Gate()  # bridge/control queries: fresh and in order, or refused
        self._control_lock = threading.Lock()
        self.rejected: collections.Counter = collections.Counter()  # cmd/rc samples refused, by reason
        self.controller_mode = None
        self._last_arm_try = -math.inf
        self.acks: dict[int, tuple[int, float]] = {}  # command -> (result, monotonic time)
        self._stop = threading.Event()

    def env(self) -> bus.Envelope:
        self._seq += 1
        return bus.Envelope(self.src, self._seq, time.time())

    def _event(self, text: str) -> None:
        log.info("%s", text)
        self.events = (self.events + [text])[-20:]

    # ------------------------------------------------------------------ MAVLink

    def wait_vehicle(self, timeout: float) -> None:
        """Heartbeats until the vehicle's arrives; NotASubmarine if the peer is something else."""
        deadline = time.monotonic() + timeout
        next_hb = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_hb:
                self._gcs_heartbeat()
                next_hb = time.monotonic() + 1.0
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() == self.cfg.source_system:
                continue
            if m.type != self.mav.MAV_TYPE_SUBMARINE:
                raise NotASubmarine(f"the MAVLink peer at {self.url} (system {m.get_srcSystem()}) is not a submarine: "
                                    f"MAV_TYPE {m.type}, autopilot {m.autopilot}; phtrack drives ArduSub only")
            self.target = (m.get_srcSystem(), m.get_srcComponent() or 1)
            self._heartbeat(m)
            return
        raise TimeoutError(f"no vehicle heartbeat on {self.url} within {timeout:g} s")

    def _gcs_heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(self.mav.MAV_TYPE_GCS, self.mav.MAV_AUTOPILOT_INVALID, 0, 0, self.mav.MAV_STATE_ACTIVE)

    def _heartbeat(self, m) -> None:
        self.vehicle_hb = time.monotonic()
        self.vehicle_armed = bool(m.base_mode & self.mav.MAV_MODE_FLAG_SAFETY_ARMED)
        self.vehicle_mode = m.custom_mode

    def _command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.target[0], self.target[1], command, 0, *p)

    def request_telemetry(self) -> None:
        us = 1e6 / self.cfg.telemetry_hz
        for msg_id in (self.mav.MAVLINK_MSG_ID_ATTITUDE, self.mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED):
            self._command(self.mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us)
        ack = self.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        if ack is None or ack.result != self.mav.MAV_RESULT_ACCEPTED:
            self._event("SET_MESSAGE_INTERVAL not accepted: falling back to REQUEST_DATA_STREAM")
            self.conn.mav.request_data_stream_send(self.target[0], self.target[1], self.mav.MAV_DATA_STREAM_ALL,
                                                   int(self.cfg.telemetry_hz), 1)

    def _rx(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):
                time.sleep(0.1)
                continue
            if m is None or m.get_srcSystem() != self.target[0]:
                continue
            kind = m.get_type()
            now = time.monotonic()
            if kind == "HEARTBEAT":
                self._heartbeat(m)
            elif kind == "ATTITUDE":
                self.clock = self.clock.observe(m.time_boot_ms, now)
                self.attitude = (m.yaw, m.yawspeed)
                self.rates["ATTITUDE"].append(now)
            elif kind == "LOCAL_POSITION_NED":
                self.clock = self.clock.observe(m.time_boot_ms, now)
                self.rates["LOCAL_POSITION_NED"].append(now)
                if self.attitude is not None:
                    eta, nu = nav_from_mavlink(m.x, m.y, m.vx, m.vy, *self.attitude)
                    age = max(0.0, self.clock.age(m.time_boot_ms, now))
                    self.pub_nav.put(bus.encode_nav(bus.Envelope(self.src, self._next(), time.time() - age), eta, nu))
            elif kind == "COMMAND_ACK":
                self.acks[m.command] = (m.result, now)
                ok = m.result == self.mav.MAV_RESULT_ACCEPTED
                self._event(f"COMMAND_ACK {m.command}: {'accepted' if ok else f'REFUSED (result {m.result})'}")
            elif kind == "STATUSTEXT":
                self._event(f"ArduSub: {m.text}")

    def _next(self) -> int:
        self._seq += 1
        return self._seq

    def _tx(self) -> None:
        period = 1.0 / self.cfg.command_rate_hz
        next_hb = 0.0
        stale_since = None
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self._gcs_heartbeat()
                next_hb = now + 1.0
            self._drain_commands(now)
            fresh = now - self.pwm_rx <= self.cfg.command_timeout_s and self.pwm is not None
            if fresh:
                stale_since = None
                pwm = rc_override(self.pwm)
            else:
                stale_since = now if stale_since is None else stale_since
                pwm = rc_override((1500,) * 8) if now - stale_since < self.cfg.release_after_s else rc_release()
            try:
                if self.cfg.command == "rc":
                    self.conn.mav.rc_channels_override_send(self.target[0], self.target[1], *pwm)
                else:
                    x, y, z, r = manual_control(*((p - 1500) / 400.0 if p else 0.0 for p in (pwm[4], pwm[5], pwm[3])))
                    self.conn.mav.manual_control_send(self.target[0], x, y, z, r, 0)
                self._follow_controller(now)
            except (OSError, ValueError):
                pass  # link down: autoreconnect
            time.sleep(max(0.0, period - (time.monotonic() - now)))

    def _drain_commands(self, now: float) -> None:
        while True:
            s = self.rc_sub.try_recv()
            if s is None:
                return
            try:
                rc = bus.decode_rc(s.payload.to_bytes())
            except bus.BusError as e:
                self.rejected[e.reason] += 1
                continue
            ok, why, gate = self.rc_gate.admit(rc.env, time.time(), bus.MAX_COMMAND_AGE_S)
            if not ok:  # stale, from the future, or a replay: never reaches the vehicle
                self.rejected[why] += 1
                continue
            self.rc_gate = gate
            self.pwm, self.pwm_rx = rc.pwm, now

    def _follow_controller(self, now: float) -> None:
        """Disarm the vehicle when the controller is disarmed. Arming is only ever on request."""
        if not self.cfg.arm_with_controller or self.controller_mode != "STANDBY" or not self.vehicle_armed:
            return
        if now - self._last_arm_try >= 2.0:
            self._last_arm_try = now
            self._command(self.mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            self._event("controller STANDBY: disarming")

    def _await_ack(self, command: int, since: float, timeout: float = 3.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            a = self.acks.get(command)
            if a is not None and a[1] >= since:
                return a[0]
            time.sleep(0.01)
        return None

    def arm(self, on: bool) -> tuple[bool, str]:
        """Set the mode (arming) and arm or disarm; each acknowledged, or the refusal said."""
        mav = self.mav
        if time.monotonic() - self.vehicle_hb > self.cfg.heartbeat_timeout_s:
            return False, "no heartbeat from the vehicle"
        steps = [(mav.MAV_CMD_DO_SET_MODE, (1, MODES[self.cfg.mode]), f"mode {self.cfg.mode}")] if on else []
        steps.append((mav.MAV_CMD_COMPONENT_ARM_DISARM, (1 if on else 0,), "arm" if on else "disarm"))
        for command, params, what in steps:
            t0 = time.monotonic()
            self._command(command, *params)
            result = self._await_ack(command, t0)
            if result is None:
                return False, f"ArduSub did not acknowledge {what} within 3 s"
            if result != mav.MAV_RESULT_ACCEPTED:
                texts = [e for e in self.events if e.startswith("ArduSub:")][-2:]
                return False, f"ArduSub refused {what} (MAV_RESULT {result}){': ' + '; '.join(texts) if texts else ''}"
        return True, f"vehicle {'armed in ' + self.cfg.mode if on else 'disarmed'}"

    def on_control(self, query) -> None:
        try:
            req = bus.decode_bridge_control(query.payload.to_bytes() if query.payload is not None else b"")
            with self._control_lock:
                admitted, why, gate = self.control_gate.admit(req.env, time.time(), bus.MAX_COMMAND_AGE_S)
                if admitted:
                    self.control_gate = gate
        except bus.BusError as e:
            req, admitted, why = None, False, f"{e.reason}: {e.detail}"
        if not admitted:  # malformed, stale or replayed: the vehicle is not touched
            self.rejected[f"control {why.split(':')[0]}"] += 1
            ok, reason = False, f"rejected ({why}); expected {{cmd: arm | disarm}}, fresh and in order"
        else:
            ok, reason = self.arm(req.cmd == "arm")
            self._event(f"{req.cmd} requested: {'ok' if ok else 'REFUSED'}: {reason}")
        query.reply(query.key_expr, bus.pack({**bus.envelope(self.src, self._next(), time.time()), "ok": ok, "reason": reason}))

    # ------------------------------------------------------------------ run

    def _on_status(self, sample) -> None:
        try:
            self.controller_mode = bus.decode_map(sample.payload.to_bytes()).get("mode")
        except bus.BusError:
            pass

    def status(self) -> dict:
        now = time.monotonic()

        def rate(ts):
            recent = [t for t in ts if now - t <= 2.0]
            return len(recent) / 2.0
        return {**bus.envelope(self.src, self._next(), time.time()), "vehicle_alive": now - self.vehicle_hb <= self.cfg.heartbeat_timeout_s,
                "vehicle_armed": self.vehicle_armed, "vehicle_mode": self.vehicle_mode,
                "rates_hz": {k: rate(v) for k, v in self.rates.items()},
                "commands_fresh": now - self.pwm_rx <= self.cfg.command_timeout_s, "events": self.events[-5:],
                "controller_mode": self.controller_mode, "rejected": dict(self.rejected)}

    def run(self) -> int:
        self.session = open_session(self.cfg.zenoh)
        self.pub_nav = self.session.declare_publisher(self.keys.nav)
        self.pub_status = self.session.declare_publisher(self.keys.bridge_status)
        self.rc_sub = self.session.declare_subscriber(self.keys.cmd_rc, zenoh.handlers.RingChannel(16))
        self.status_sub = self.session.declare_subscriber(self.keys.status, self._on_status)
        self.control = self.session.declare_queryable(self.keys.bridge_control, self.on_control)
        log.info("waiting for the vehicle's heartbeat on %s", self.url)
        try:
            self.wait_vehicle(60.0)
        except BaseException:
            self.session.close()  # an open session would keep the process from exiting
            self.conn.close()
            raise
        log.info("vehicle: system %d, armed %s, mode %s; requesting telemetry at %g Hz", self.target[0],
                 self.vehicle_armed, self.vehicle_mode, self.cfg.telemetry_hz)
        self.request_telemetry()
        self.token = self.session.liveliness().declare_token(self.keys.alive("bridge"))
        threads = [threading.Thread(target=self._rx, daemon=True), threading.Thread(target=self._tx, daemon=True)]
        for t in threads:
            t.start()
        import signal

        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        while not stop.wait(0.5):
            st = self.status()
            if not st["vehicle_alive"]:
                log.warning("vehicle heartbeat lost (%.1f s): nav stops; waiting for it", time.monotonic() - self.vehicle_hb)
            self.pub_status.put(bus.pack(st))
        self._stop.set()
        try:  # hand the sticks back on the way out
            self.conn.mav.rc_channels_override_send(self.target[0], self.target[1], *rc_release())
        except (OSError, ValueError):
            pass
        for t in threads:
            t.join(1.0)
        self.session.close()
        return 0


def main(url: str, config: str) -> int:
    configure_logging()
    try:
        cfg = load_bridge(config)
        return Bridge(cfg, url).run()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except NotASubmarine as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except TimeoutError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
