"""`phtrack bridge --mavlink URL --config FILE`: phtrack on an ArduSub vehicle, over MAVLink.

ArduSub's navigation becomes phtrack nav; the daemon's `cmd/rc` becomes
RC_CHANNELS_OVERRIDE (or MANUAL_CONTROL) pilot input; ArduSub's own safety stays on.
- GCS identity (system id 255 by default), HEARTBEAT at 1 Hz; waits for the vehicle's
  heartbeat and refuses a peer that is not MAV_TYPE_SUBMARINE. Heartbeats count only from
  the autopilot component (MAV_COMP_ID_AUTOPILOT1 = 1, autopilot not MAV_AUTOPILOT_INVALID):
  a companion computer on the same system id (BlueOS: compid 100, MAV_TYPE_CAMERA) says
  nothing about armed or mode.
- Telemetry: ATTITUDE and LOCAL_POSITION_NED at `telemetry_hz`, RC_CHANNELS at
  `rc_channels_hz`, asked with MAV_CMD_SET_MESSAGE_INTERVAL. If the vehicle refuses it (any
  COMMAND_ACK other than ACCEPTED: UNSUPPORTED from a firmware without the command, DENIED or
  FAILED from one that will not set that interval), from then on with REQUEST_DATA_STREAM too:
  the streams EXTRA1 (ATTITUDE) and POSITION (LOCAL_POSITION_NED) at `telemetry_hz`, RC_CHANNELS
  at `rc_channels_hz`, in whole Hz, which also sets the other messages of those streams
  (ArduSub: AHRS2, GLOBAL_POSITION_INT, SERVO_OUTPUT_RAW, ...); an event says so. Asked again at
  once after a vehicle reboot (time_boot_ms going back, or the heartbeat lost and back: a reboot
  resets ArduSub's stream rates to ATTITUDE 10 Hz / LOCAL_POSITION_NED 3 Hz), and whenever one
  of the three arrived below 80 % of its asked rate over the last 2 s (no sooner than 2.5 s after
  the last request, backing off to 20 s while it does not help, e.g. before the EKF has an
  origin); an event each time. `rates_hz` in status: the three as received over the last 2 s.
- Heartbeat lost (none from the autopilot for `heartbeat_timeout_s`): an event and
  vehicle_alive false (the daemon's vehicle fault); no LOCAL_POSITION_NED, so no nav (the
  daemon's nav timeout acts first). The link reconnects by itself (pymavlink autoreconnect: a
  `tcp:` peer that closed is dialled again, 1 s apart); the first heartbeat after the loss asks
  for telemetry again.
- Nav out on each LOCAL_POSITION_NED (with the newest ATTITUDE): eta, body-frame nu,
  stamped with the sample's time mapped from time_boot_ms (clients/ardusub.py, BootClock);
  3-vectors for a 3-DOF `vehicle`, 4-vectors for a 4-DOF one (D = z, w = vz: the vehicle level);
  status reports the ages it applied (nav_age_ms p50/p99: transport jitter and the bridge's
  holding time; the vehicle's own state lag is not visible in MAVLink's send-time stamps).
- The controller's status (`phtrack/<v>/status`): its mode, reason and runaway safe action, aged: older than 3 of its
  periods (the median of its last intervals; the daemon's [status] rate_hz) + 0.2 s, 0.8 s at the shipped 5 Hz, the
  controller is unknown (`controller_mode` None in bridge/status, at once) and treated as dead: its commands no longer
  count, whatever cmd/rc says (neutral sticks, then `on_stale`, below), and its STANDBY disarms nothing.
- Pilot input only while there is something to say (clients/ardusub.py, OverridePolicy):
  the daemon's commands, fresh (within `command_timeout_s`, the controller's status fresh) and from an armed controller
  mode (ACTIVE, HOLD, FAILSAFE), are sent at `command_rate_hz` (channels 4-6, and 3, the throttle, for a
  4-DOF vehicle; 1-2 and 7-8 always neutral): as they are while the vehicle
  is in the bridge's mode, as neutral sticks while another GCS has put it in another mode
  (harmless there, and without them ArduSub's pilot-input failsafe, which runs in every mode,
  would disarm a vehicle the other GCS is driving), and not at all while another pilot is
  seen or the vehicle is disarmed: no sticks to fight another pilot with, no stale action. Commands stale -> neutral
  sticks at once; after `stale_action_after_s` of that, `on_stale`: "disarm"
  (MAV_CMD_COMPONENT_ARM_DISARM 0), an ArduSub mode name such as "SURFACE" or "POSHOLD"
  (MAV_CMD_DO_SET_MODE), or "hold_neutral" (nothing): each confirmed by COMMAND_ACK (3 tries,
  1 s each; a refusal is reported with ArduSub's STATUSTEXT), skipped when the vehicle is
  disarmed, and a "disarm" skipped when phtrack did not arm the vehicle (below). Then the bridge sends no pilot input at
  all (but the marker, only while another pilot is live: below), not even release values: every
  RC_CHANNELS_OVERRIDE or MANUAL_CONTROL counts as pilot input, so only silence lets
  ArduSub's pilot-input failsafe (FS_PILOT_INPUT, default 2 = disarm, after FS_PILOT_TIMEOUT,
  3 s) act. ArduSub keeps the last override values after RC_OVERRIDE_TIME: the bridge's last
  values are always neutral, throttle (channel 3) included: on every stop a buoyant vehicle rises (no heave thrust),
  the usual ROV failsafe.
- The controller's runaway monitor (its FAILSAFE "runaway: ..." with `safe_action` in its status): "hold" puts ArduSub in
  ALT_HOLD (the firmware's own depth and heading hold) at once, "surface" in SURFACE, each once per runaway (per FAILSAFE),
  confirmed by COMMAND_ACK (3 tries, 1 s each; the refusal and ArduSub's STATUSTEXT reported), an event and `failsafe` in
  bridge/status, nothing done to a disarmed vehicle; the vehicle then in a mode not the bridge's, the controller's neutral
  FAILSAFE commands go out as neutral sticks (ArduSub's pilot-input failsafe kept quiet). "neutral": as for stale
  commands, neutral sticks, then `on_stale` after `stale_action_after_s`, then silence. The controller armed again
  (HOLD or ACTIVE after an operator's arm): the configured mode again, as arming sets it (the arm through
  bridge/control does it; a HOLD/ACTIVE seen with the vehicle still in the runaway's mode does it too).
- Clean exit (SIGTERM, SIGINT): neutral sticks (0.2 s), then `on_exit` (the same choices;
  default "disarm", skipped for a vehicle phtrack did not arm) confirmed by COMMAND_ACK within 2 s, then exit: the last
  command is never left applied. A vehicle another GCS armed, to which the bridge sends nothing, is left alone. Killed (SIGKILL): ArduSub keeps the last command until its pilot-input
  failsafe fires (FS_PILOT_TIMEOUT), or its GCS failsafe (FS_GCS_ENABLE, FS_GCS_TIMEOUT) if
  that is off.
- Another pilot: the bridge remembers the channel values it sent (MANUAL_CONTROL turned into
  channels as ArduSub does, with `js_gain` = the vehicle's JS_GAIN_DEFAULT, read from the vehicle
  when it answers PARAM_REQUEST_READ). RC_CHANNELS channels 1-6 and 8 that differ by more than 2 us
  from every value sent within 0.5 s before the vehicle sampled them (or from the last one
  before; or from neutral while the bridge sends nothing) are another GCS's MANUAL_CONTROL or
  overrides. ArduSub applies whichever override came last before its 50 Hz RC read, so against the
  bridge's own stream a competing GCS shows on a share of the samples only (the bridge's send
  times are jittered +-30 % so no fixed phase hides it), and a centred joystick's channels 1-6 are
  the bridge's neutral sticks. So channel 7 (camera pan, RC7 = MOUNT1_YAW), which every
  MANUAL_CONTROL sets to 1500, carries the bridge's marker: 1503 us (3 us: inside the mount's own
  10 us dead band; nothing else on a BlueROV2), written every 0.5 s (`command = "rc"`: in its
  RC overrides, which otherwise leave channel 7 alone, UINT16_MAX), and ArduSub keeps it until
  someone writes there. RC_CHANNELS showing the marker and then not (or not within 0.5 s of
  writing it) is another pilot, sticks centred or not, from its first message to its last. While
  silent the bridge writes the marker alone (every other channel UINT16_MAX) every 0.5 s only while
  such a pilot is live on it: each is pilot input for ArduSub, and a value merely left over on the
  channels must not hold off ArduSub's pilot-input failsafe; once the pilot is gone the marker stays
  and the flag clears (within 1.1 s of its last message: 0.5 s to the next marker, 0.5 s of hold).
  `other_pilot` in bridge/status says what was seen, kept 0.5 s after the last such sample, an event
  on each change. Arming with `other_pilot` set: refused while the marker (written by the
  arming's neutral sticks) is overwritten, else the flag is taken as a value left over and
  cleared. Until the bridge first sends pilot input (and again after a vehicle reboot) channel 7 holds what it held
  (ArduSub's 1500 from boot): a centred joystick shows only from then on (one off centre at once, as before).
  With `command = "manual"` the bridge's own MANUAL_CONTROL sets channel 7 too: the marker
  is written once when it falls silent, and while it sends only the share of samples shows another
  pilot. A second GCS's centred MANUAL_CONTROL at 25 Hz against the controller driving (bench/sitl_bridge_checks.py,
  tests/test_bridge.py): on the real ArduSub SITL detected in 0.013-0.015 s, in every bridge/status for the 10 s it
  was sent, cleared 0.79-0.86 s after it stopped (3 runs; before the marker: cleared after 1.0 s while it went on,
  18 of 20 statuses said nobody); on the face 0.01-0.03 s, kept, cleared 0.6-0.9 s after.
  RC_CHANNELS samples are compared with what was sent up to their arrival, not only up to their vehicle stamp: a
  stamp mapped from a SITL's time_boot_ms can be early (once, on the real SITL, the bridge's own newest throttle was
  flagged as another pilot's during a dive).
- Arming only on explicit request: the controller's `arm` asks the bridge
  (`phtrack/<v>/bridge/control`), which first sends neutral sticks until RC_CHANNELS shows
  them (ArduSub refuses to arm with sticks off neutral, "Arm: Yaw (RC4) is not neutral"),
  then sets the configured mode and arms, each acknowledged or refused with ArduSub's reason
  (and STATUSTEXT) back to the CLI. From then the vehicle is phtrack's (`armed_by_phtrack` in bridge/status) until it is
  seen disarmed (HEARTBEAT, "Disarming motors") or rebooted: only such a vehicle does the bridge disarm, when its
  controller asks (its `disarm`, or its STANDBY, fresh, after the arm), and by `on_stale` / `on_exit`. A vehicle another
  GCS armed while phtrack is idle is theirs: the bridge sends it nothing and leaves it armed.
- `phtrack/<v>/bridge/status` at 2 Hz and at once when vehicle_alive, vehicle_armed,
  vehicle_mode or other_pilot change: vehicle_alive, vehicle_armed, vehicle_mode (custom_mode),
  vehicle_mode_name, expected_mode, other_pilot, failsafe (the newest failsafe STATUSTEXT or
  the bridge's own stale/exit action; cleared by an arm), nav_age_ms, rates_hz,
  commands_fresh, pilot_input (sending | neutral | silent), events, controller_mode (None: unknown), armed_by_phtrack,
  rejected, realtime (the send thread runs as [realtime] asks); at once also when controller_mode changes.
"""

from __future__ import annotations

import collections
import logging
import math
import random
import signal
import statistics
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import zenoh

from clients.ardusub import (MODES, NEUTRAL8, RC_IGNORE, RC_RELEASE, BootClock, OverridePolicy, action_error, foreign_channel, is_failsafe_text,
                             low_rates, manual_control_channels, manual_control_for, mode_name, nav_from_mavlink,
                             percentiles, rc_override, received_rate)
from service import bus
from service.config import DOF_3, ConfigError, Section, ZenohConfig, choice, load_vehicle, read_toml, realtime_section, zenoh_section
from service.rc_channels import NEUTRAL
from service import realtime as rt
from service.realtime import RealtimeConfig
from service.runtime import configure_logging, limit_malloc_arenas
from service.transport import open_session
from service.validate import mavlink_url

log = logging.getLogger("phtrack.bridge")
ARMED_MODES = ("ACTIVE", "HOLD", "FAILSAFE")  # controller modes whose commands the bridge sends
AUTOPILOT_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1
OTHER_PILOT_HOLD_S = 0.5  # other_pilot stays set this long after the last foreign sample
SENT_WINDOW_S = 0.5  # uplink latency (and a busy vehicle computer) allowed between a sent value and RC_CHANNELS showing it
ARM_NEUTRAL_TIMEOUT_S = 1.0
ARM_GRACE_S = 0.5  # a controller STANDBY status must be this much newer than an arm to disarm
ACK_TIMEOUT_S = 1.0
ACTION_TRIES = 3
EXIT_ACTION_BOUND_S = 2.0
RATE_RECHECK_S = (2.5, 20.0)  # telemetry re-requests: first and longest spacing
CONTROLLER_PERIODS = 3  # the controller's status older than this many of its periods (+ the slack): the controller unknown
CONTROLLER_SLACK_S = 0.2
CONTROLLER_FIRST_PERIOD_S = 1.0  # its period until two statuses have come (the daemon's [status] rate_hz: 0.1-100 Hz)
PROBE_CH = 6  # 0-based: channel 7 (camera pan, RC7 = MOUNT1_YAW), which every MANUAL_CONTROL sets to 1500
PROBE_US = 1503  # the bridge's marker on it: 3 us off its trim (the mount's own dead zone is 10 us)
PROBE_PERIOD_S = 0.5  # the marker written again this often while the bridge sends, and while another pilot is live
PROBE_ARM_QUIET_S = 0.15  # arming over a flagged other pilot: the marker seen kept this long = nobody writes
SAFE_ACTIONS = {"hold": "ALT_HOLD", "surface": "SURFACE"}  # the controller's runaway safe action -> ArduSub mode


@dataclass(frozen=True)
class BridgeConfig:
    path: Path
    name: str
    source_system: int
    telemetry_hz: float
    rc_channels_hz: float
    command: str  # "rc" | "manual"
    command_rate_hz: float
    command_timeout_s: float
    stale_action_after_s: float
    on_stale: str  # "disarm" | "hold_neutral" | an ArduSub mode name
    on_exit: str
    heartbeat_timeout_s: float
    arm_with_controller: bool
    mode: str
    js_gain: float
    zenoh: ZenohConfig
    realtime: RealtimeConfig  # the MAVLink send thread's scheduling (service/realtime.py)
    vehicle: Path | None = None  # the vehicle file: its DOF say 3- or 4-vector nav and whether channel 3 is driven
    dof: tuple[str, ...] = DOF_3

    @property
    def heave(self) -> bool:
        return "heave" in self.dof


def _action(sec: Section, key: str) -> str:
    why = action_error(sec.get(key))
    if why:
        raise sec.error(key, why)
    return sec.get(key)


def load_bridge(path: str | Path) -> BridgeConfig:
    path = Path(path)
    doc = Section(path, "", read_toml(path))
    doc.check_keys({"bridge", "zenoh", "realtime"})
    b = doc.sub("bridge")
    if "release_after_s" in b.table:
        raise b.error("release_after_s", "no longer used: the bridge never sends release values; "
                                         "use stale_action_after_s and on_stale (see configs/bridge.toml)")
    b.check_keys({"name", "source_system", "telemetry_hz", "rc_channels_hz", "command", "command_rate_hz",
                  "command_timeout_s", "stale_action_after_s", "on_stale", "on_exit", "heartbeat_timeout_s",
                  "arm_with_controller", "mode", "js_gain", "vehicle"})
    command = choice(b, "command", ("rc", "manual"))
    mode = choice(b, "mode", tuple(MODES))
    arm = b.get("arm_with_controller")
    if not isinstance(arm, bool):
        raise b.error("arm_with_controller", "must be true or false")
    sysid = b.number("source_system", 1, 255)
    vehicle_file = (path.parent / b.string("vehicle")).resolve()
    try:
        vehicle = load_vehicle(vehicle_file)
    except ConfigError as e:
        raise b.error("vehicle", f"{vehicle_file}: {e}") from None
    return BridgeConfig(vehicle=vehicle_file, dof=tuple(vehicle.dof), path=path, name=b.string("name"), source_system=int(sysid),
                        telemetry_hz=b.number("telemetry_hz", 1.0, 200.0),
                        rc_channels_hz=b.number("rc_channels_hz", 2.0, 100.0), command=command,
                        command_rate_hz=b.number("command_rate_hz", 10.0, 200.0),
                        command_timeout_s=b.number("command_timeout_s", 0.0, 5.0, lo_open=True),
                        stale_action_after_s=b.number("stale_action_after_s", 0.0, 60.0),
                        on_stale=_action(b, "on_stale"), on_exit=_action(b, "on_exit"),
                        heartbeat_timeout_s=b.number("heartbeat_timeout_s", 0.5, 60.0),
                        arm_with_controller=arm, mode=mode, js_gain=b.number("js_gain", 0.1, 1.0),
                        zenoh=zenoh_section(path, doc.get("zenoh")), realtime=realtime_section(path, doc))


def _short(text: str | None, limit: int = 200) -> str | None:
    """bridge/status texts within the daemon's limit (service/bus.py, decode_vehicle_state: 200 characters)."""
    return text if text is None or len(text) <= limit else text[:limit - 3] + "..."


class NotASubmarine(RuntimeError):
    pass


class Bridge:
    def __init__(self, cfg: BridgeConfig, url: str):
        from pymavlink import mavutil
        from pymavlink.dialects.v20 import ardupilotmega as mav

        why = rt.refusal(cfg.realtime, str(cfg.path))
        if why is not None:  # before the MAVLink link opens: one line, exit 2
            raise ConfigError(why)
        self.mav = mav
        self.cfg, self.url = cfg, url
        self.realtime = False  # the send thread runs as [realtime] asks (set by it as it starts)
        self.keys = bus.Keys(cfg.name)
        self.conn = mavutil.mavlink_connection(url, source_system=cfg.source_system, source_component=190,
                                               dialect="ardupilotmega", autoreconnect=True)
        self.src = f"bridge-{uuid.uuid4().hex[:8]}"
        self._seq = 0
        self._seq_lock = threading.Lock()
        self._send_lock = threading.Lock()  # one MAVLink writer at a time
        self._command_lock = threading.Lock()  # one command transaction (arm, action) at a time
        self.clock = BootClock()
        self.attitude = None
        self.vehicle_hb = -math.inf
        self.vehicle_armed = False
        self.vehicle_mode = None
        self.target = (1, AUTOPILOT_COMPONENT)
        self.rates: dict[str, collections.deque] = {k: collections.deque() for k in ("ATTITUDE", "LOCAL_POSITION_NED", "RC_CHANNELS")}
        self.events: list[str] = []  # acks, refusals, STATUSTEXT, actions (newest last)
        self.n_events = 0  # events ever (self.events keeps the last 20)
        self.failsafe: str | None = None
        self.pwm = None
        self.pwm_rx = -math.inf
        self.pwm_mode = None
        self.rc_gate = bus.Gate()
        self.control_gate = bus.Gate()  # bridge/control queries: fresh and in order, or refused
        self._control_lock = threading.Lock()
        self.rejected: collections.Counter = collections.Counter()  # cmd/rc samples refused, by reason
        self._controller: dict = {}  # the controller's newest status: mode, reason, safe_action
        self._controller_t = -math.inf  # when its status last came
        self._controller_periods: collections.deque = collections.deque(maxlen=10)  # s between its statuses
        self.armed_by_phtrack = False  # the bridge armed it (the controller asked) and it has not been disarmed since
        self._runaway_acted = False  # this FAILSAFE's safe action taken
        self._runaway_mode: str | None = None  # the mode the bridge put the vehicle in for a runaway (restored on HOLD/ACTIVE)
        self._runaway_thread: threading.Thread | None = None
        self._armed_at = -math.inf  # when an arm request last succeeded
        self._last_arm_try = -math.inf
        self.acks: dict[int, tuple[int, float]] = {}  # command -> (result, monotonic time)
        self.policy = OverridePolicy(cfg.stale_action_after_s)
        self._force_neutral = False  # arming: neutral sticks whatever the commands
        self._sent: collections.deque = collections.deque(maxlen=int(cfg.command_rate_hz * 3) + 10)  # (t, channels 1-8)
        self._sent_lock = threading.Lock()
        self.rc_seen = None  # (local receive time, channels 1-8)
        # channel 7, the marker: what the bridge last wrote there (None: not yet known), when, whether RC_CHANNELS has shown
        # it since, when it was last written, and when RC_CHANNELS last showed it overwritten (another pilot, live)
        self._ch7: int | None = None
        self._ch7_t = -math.inf
        self._ch7_seen = False
        self._plant_t = -math.inf
        self._ch7_foreign_t = -math.inf
        self.other_pilot: str | None = None
        self._other_pilot_t = -math.inf
        self.js_gain = cfg.js_gain
        self.nav_ages: collections.deque = collections.deque(maxlen=500)  # ms
        self._asked_t = -math.inf  # last telemetry request
        self._recheck_s = RATE_RECHECK_S[0]
        self._fell_back = False
        self._telemetry_why: str | None = None  # a telemetry request for the tx thread to send
        self._publish_lock = threading.Lock()
        self._changed = threading.Event()  # something status reports at once changed
        self._stop = threading.Event()
        self._tx_stop = threading.Event()
        self._action_thread: threading.Thread | None = None

    def _next(self) -> int:
        with self._seq_lock:
            self._seq += 1
            return self._seq

    def _event(self, text: str, level: int = logging.INFO) -> None:
        log.log(level, "%s", text)
        self.events = (self.events + [text])[-20:]
        self.n_events += 1

    def _events_since(self, n: int) -> list[str]:
        k = self.n_events - n
        return self.events[-k:] if k > 0 else []

    def _send(self, fn: str, *args) -> bool:
        """One MAVLink message (conn.mav.<fn>_send); False when the link is down (autoreconnect)."""
        try:
            with self._send_lock:
                getattr(self.conn.mav, f"{fn}_send")(*args)
            return True
        except (OSError, ValueError):
            return False

    # ------------------------------------------------------------------ MAVLink in

    def _is_autopilot(self, m) -> bool:
        return m.get_srcComponent() == AUTOPILOT_COMPONENT and m.autopilot != self.mav.MAV_AUTOPILOT_INVALID

    def wait_vehicle(self, timeout: float) -> None:
        """Heartbeats until the vehicle's autopilot's arrives; NotASubmarine if the peer is something else."""
        deadline = time.monotonic() + timeout
        next_hb = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_hb:
                self._gcs_heartbeat()
                next_hb = time.monotonic() + 1.0
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() == self.cfg.source_system or not self._is_autopilot(m):
                continue  # ourselves, another GCS, a companion computer's component
            if m.type != self.mav.MAV_TYPE_SUBMARINE:
                raise NotASubmarine(f"the MAVLink peer at {self.url} (system {m.get_srcSystem()}) is not a submarine: "
                                    f"MAV_TYPE {m.type}, autopilot {m.autopilot}; phtrack drives ArduSub only")
            self.target = (m.get_srcSystem(), AUTOPILOT_COMPONENT)
            self._heartbeat(m, time.monotonic())
            return
        raise TimeoutError(f"no vehicle heartbeat on {self.url} within {timeout:g} s")

    def _gcs_heartbeat(self) -> None:
        self._send("heartbeat", self.mav.MAV_TYPE_GCS, self.mav.MAV_AUTOPILOT_INVALID, 0, 0, self.mav.MAV_STATE_ACTIVE)

    def _heartbeat(self, m, now: float) -> None:
        if not self._is_autopilot(m) or m.type != self.mav.MAV_TYPE_SUBMARINE:
            return  # a companion (MAV_TYPE_CAMERA, autopilot INVALID) says nothing about the vehicle
        lost_for = now - self.vehicle_hb
        armed, mode = bool(m.base_mode & self.mav.MAV_MODE_FLAG_SAFETY_ARMED), m.custom_mode
        if armed != self.vehicle_armed or mode != self.vehicle_mode or lost_for > self.cfg.heartbeat_timeout_s:
            self._changed.set()
        self.vehicle_hb, self.vehicle_armed, self.vehicle_mode = now, armed, mode
        if not armed:
            self._not_phtracks("its heartbeat says disarmed")
        if math.isfinite(lost_for) and lost_for > self.cfg.heartbeat_timeout_s:
            self.request_telemetry(f"vehicle heartbeat back after {lost_for:.1f} s")

    def _not_phtracks(self, why: str) -> None:
        """The vehicle is no longer one phtrack armed: the bridge will not disarm it (another GCS may arm it next)."""
        if self.armed_by_phtrack:
            self.armed_by_phtrack = False
            self._event(f"vehicle disarmed ({why}): no longer armed by phtrack")

    def _command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._send("command_long", self.target[0], self.target[1], command, 0, *p)

    def request_telemetry(self, why: str) -> None:
        """Ask for telemetry: sent by the tx thread (a write on a dropped link blocks in pymavlink's reconnect)."""
        self._asked_t = time.monotonic()
        self._telemetry_why = why

    def _send_telemetry_requests(self, why: str) -> None:
        """ATTITUDE, LOCAL_POSITION_NED at telemetry_hz and RC_CHANNELS at rc_channels_hz (not waiting for the acks);
        after a refusal of SET_MESSAGE_INTERVAL, their streams with REQUEST_DATA_STREAM too."""
        mav = self.mav
        streams = self._streams()
        how = (" (REQUEST_DATA_STREAM, SET_MESSAGE_INTERVAL refused: "
               + ", ".join(f"{name} at {hz} Hz" for name, _, hz in streams) + ")") if self._fell_back else ""
        self._event(f"telemetry requested ({why}): ATTITUDE, LOCAL_POSITION_NED at {self.cfg.telemetry_hz:g} Hz, "
                    f"RC_CHANNELS at {self.cfg.rc_channels_hz:g} Hz{how}")
        for msg_id, hz in ((mav.MAVLINK_MSG_ID_ATTITUDE, self.cfg.telemetry_hz),
                           (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.cfg.telemetry_hz),
                           (mav.MAVLINK_MSG_ID_RC_CHANNELS, self.cfg.rc_channels_hz)):
            self._command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
        if self._fell_back:
            for _, stream, hz in streams:
                self._send("request_data_stream", self.target[0], self.target[1], stream, hz, 1)
        self._send("param_request_read", self.target[0], self.target[1], b"JS_GAIN_DEFAULT", -1)

    def _streams(self) -> tuple[tuple[str, int, int], ...]:
        """REQUEST_DATA_STREAM's (name, stream id, whole Hz) for the three messages: ATTITUDE is in EXTRA1,
        LOCAL_POSITION_NED in POSITION, RC_CHANNELS in RC_CHANNELS (ArduPilot's stream tables, GCS_MAVLink_Parameters.cpp).
        Not MAV_DATA_STREAM_ALL: that would raise every other stream (RAW_SENSORS, EXTRA3, ...) to the nav rate."""
        mav, tel, rc = self.mav, max(1, round(self.cfg.telemetry_hz)), max(1, round(self.cfg.rc_channels_hz))
        return (("EXTRA1", mav.MAV_DATA_STREAM_EXTRA1, tel), ("POSITION", mav.MAV_DATA_STREAM_POSITION, tel),
                ("RC_CHANNELS", mav.MAV_DATA_STREAM_RC_CHANNELS, rc))

    def _check_rates(self, now: float) -> None:
        """Re-request telemetry when it arrives below 80 % of what was asked (rate-limited, backing off)."""
        if now - self.vehicle_hb > 1.5 or now - self._asked_t < self._recheck_s:
            return  # no heartbeat for over a period (HEARTBEAT is 1 Hz): the link is down, not slow
        asked = {"ATTITUDE": self.cfg.telemetry_hz, "LOCAL_POSITION_NED": self.cfg.telemetry_hz,
                 "RC_CHANNELS": self.cfg.rc_channels_hz}
        low = low_rates(self.rates, now, asked)
        if not low:
            self._recheck_s = RATE_RECHECK_S[0]
            return
        self._recheck_s = min(RATE_RECHECK_S[1], self._recheck_s * 2)
        self.request_telemetry("; ".join(f"{k} at {r:.1f} Hz, below 80 % of {asked[k]:g} Hz" for k, r in low.items()))

    def _boot_time(self, boot_ms: int, now: float) -> None:
        rebooted = boot_ms / 1000.0 < self.clock.last_boot_s
        self.clock = self.clock.observe(boot_ms, now)
        if rebooted:
            self._recheck_s = RATE_RECHECK_S[0]
            self.request_telemetry("the vehicle rebooted (time_boot_ms went back)")
            self._rebooted()

    def _rebooted(self) -> None:
        """A rebooted ArduSub is disarmed, its overrides cleared and its channels at 1500 (Sub::init_rc_in): nothing the
        bridge or another pilot sent before is on them."""
        self._not_phtracks("the vehicle rebooted")
        with self._sent_lock:
            self._sent.clear()
            self._ch7, self._ch7_t, self._ch7_seen, self._plant_t = None, -math.inf, False, -math.inf
        if self.other_pilot is not None:
            self._event("other pilot: the vehicle rebooted, its channels are at 1500")
            self.other_pilot = None
            self._changed.set()

    def _rx(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):
                time.sleep(0.1)
                continue
            if m is None or m.get_srcSystem() != self.target[0]:
                continue
            try:
                self._handle(m)
            except Exception as e:  # one odd message (a NaN, a bad field) must not kill the receive thread
                self.rejected[f"mavlink {m.get_type()}"] += 1
                log.warning("MAVLink %s not handled: %s: %s", m.get_type(), type(e).__name__, e)

    def _handle(self, m) -> None:
        """One MAVLink message from the vehicle."""
        kind = m.get_type()
        now = time.monotonic()
        if kind == "STATUSTEXT":  # from any component of the vehicle
            self._statustext(m)
            return
        if m.get_srcComponent() != AUTOPILOT_COMPONENT:
            return
        if kind == "HEARTBEAT":
            self._heartbeat(m, now)
        elif kind == "ATTITUDE":
            self._boot_time(m.time_boot_ms, now)
            self.attitude = (m.yaw, m.yawspeed)
            self._rate("ATTITUDE", now)
        elif kind == "LOCAL_POSITION_NED":
            self._boot_time(m.time_boot_ms, now)
            self._rate("LOCAL_POSITION_NED", now)
            if self.attitude is not None:
                depth = (m.z, m.vz) if self.cfg.heave else (None, None)
                eta, nu = nav_from_mavlink(m.x, m.y, m.vx, m.vy, *self.attitude, *depth)
                age = max(0.0, self.clock.age(m.time_boot_ms, now))
                self.nav_ages.append(age * 1000.0)
                self.pub_nav.put(bus.encode_nav(bus.Envelope(self.src, self._next(), time.time() - age), eta, nu))
        elif kind == "RC_CHANNELS":
            self._boot_time(m.time_boot_ms, now)
            self._rate("RC_CHANNELS", now)
            self._rc_channels(m, now)
        elif kind == "COMMAND_ACK":
            if getattr(m, "target_system", 0) not in (0, self.cfg.source_system):
                return  # another GCS's
            self.acks[m.command] = (m.result, now)
            ok = m.result == self.mav.MAV_RESULT_ACCEPTED
            if m.command == self.mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                if not ok and not self._fell_back:
                    self._fell_back = True
                    self._event(f"SET_MESSAGE_INTERVAL refused (result {m.result}): falling back to REQUEST_DATA_STREAM")
                    self.request_telemetry(f"SET_MESSAGE_INTERVAL refused, result {m.result}")  # sent by the tx thread
                return
            self._event(f"COMMAND_ACK {m.command}: {'accepted' if ok else f'REFUSED (result {m.result})'}")
        elif kind == "PARAM_VALUE" and m.param_id == "JS_GAIN_DEFAULT":
            if abs(m.param_value - self.js_gain) > 1e-3:
                self._event(f"vehicle JS_GAIN_DEFAULT {m.param_value:g} (configured js_gain {self.cfg.js_gain:g}): "
                            "using the vehicle's")
            self.js_gain = min(1.0, max(0.1, float(m.param_value)))

    def _rate(self, kind: str, now: float) -> None:
        q = self.rates[kind]
        q.append(now)
        while q and now - q[0] > 2.5:
            q.popleft()

    def _statustext(self, m) -> None:
        text = m.text if isinstance(m.text, str) else bytes(m.text).decode(errors="replace")
        self._event(f"ArduSub: {text}")
        if text.startswith("Disarming motors"):  # AP_Arming_Sub::disarm, on every disarm (the heartbeat may be 1 s away)
            self._not_phtracks("ArduSub: Disarming motors")
        if is_failsafe_text(text):
            self.failsafe = f"ArduSub: {text}"

    def _rc_channels(self, m, now: float) -> None:
        """Another pilot: channel values this bridge did not send (clients/ardusub.py, foreign_channel)."""
        seen = tuple(getattr(m, f"chan{i}_raw") for i in range(1, 9))
        self.rc_seen = (now, seen)
        stamp = min(now, self.clock.local_time(m.time_boot_ms) if math.isfinite(self.clock.offset) else now)
        with self._sent_lock:
            sent = list(self._sent)
            marker = self._marker(seen[PROBE_CH], stamp, now)
            idle = NEUTRAL8[:PROBE_CH] + (RC_IGNORE,) + NEUTRAL8[PROBE_CH + 1:]
        # channel 7 is the marker's (below); the others against what was sent
        f = foreign_channel(seen[:PROBE_CH] + (RC_IGNORE,) + seen[PROBE_CH + 1:], stamp, sent, SENT_WINDOW_S, idle=idle,
                            received=now)
        f = f or marker
        if f is not None:
            ch, v, want = f
            what = "sends nothing" if self.policy.phase == "silent" else f"sent {want} us"
            if ch == PROBE_CH + 1:
                mark = f"over this bridge's {want} us marker" if want == PROBE_US else f"where {want} us was"
                text = f"channel {ch} at {v} us {mark}: another GCS's MANUAL_CONTROL (sticks centred or not) or RC override"
            else:
                text = f"channel {ch} at {v} us, this bridge {what}: another GCS's MANUAL_CONTROL or RC override"
            self._other_pilot_t = now
            if self.other_pilot is None or not self.other_pilot.startswith(f"channel {ch} "):
                self._event(f"other pilot: {text}")
                self._changed.set()
            self.other_pilot = text
        elif self.other_pilot is not None and now - self._other_pilot_t > OTHER_PILOT_HOLD_S:
            self._event("other pilot: no longer seen")
            self.other_pilot = None
            self._changed.set()

    def _marker(self, v: int, stamp: float, now: float):
        """Channel 7 against the bridge's marker (under _sent_lock): (7, value, marker) when someone overwrote it, or None.

        Every MANUAL_CONTROL sets channel 7 (camera pan) to 1500 and the bridge's own RC overrides leave it alone but for
        the marker (PROBE_US) every PROBE_PERIOD_S, so a joystick with centred sticks, whose channels 1-6 are what the
        bridge's neutral sticks are, still shows there, and keeps showing: ArduSub applies the newest override and keeps
        it. Overwritten = RC_CHANNELS showed the marker and then not, or never within SENT_WINDOW_S of writing it."""
        if v in (RC_RELEASE, RC_IGNORE):
            return None
        if self._ch7 is None:  # connected (or rebooted): whatever channel 7 holds is the baseline
            self._ch7, self._ch7_t, self._ch7_seen = int(v), stamp, True
            return None
        if abs(v - self._ch7) <= 2:
            self._ch7_seen = True
            return None
        if self._ch7_seen or stamp - self._ch7_t > SENT_WINDOW_S:
            self._ch7_foreign_t = now
            return PROBE_CH + 1, int(v), int(self._ch7)
        return None  # written, not applied yet

    def _ch7_written(self, value: int, t: float) -> None:
        """The bridge wrote `value` on channel 7 at t (under _sent_lock)."""
        if value != self._ch7:
            self._ch7, self._ch7_t, self._ch7_seen = value, t, False
        if value == PROBE_US:
            self._plant_t = t

    def _probe_due(self, now: float) -> bool:
        """While silent: write the marker again? Only while another pilot is live on channel 7 (it overwrote the marker
        within PROBE_PERIOD_S + OTHER_PILOT_HOLD_S), every PROBE_PERIOD_S: the probe is pilot input for ArduSub, and a
        value merely left over on the channels (no one writing) must not hold off ArduSub's pilot-input failsafe."""
        return (self.other_pilot is not None and now - self._ch7_foreign_t < PROBE_PERIOD_S + OTHER_PILOT_HOLD_S
                and now - self._plant_t >= PROBE_PERIOD_S and now - self.vehicle_hb <= self.cfg.heartbeat_timeout_s)

    # ------------------------------------------------------------------ MAVLink out

    def _tx(self) -> None:
        # the thread that keeps the pilot input's rate gets [realtime]; the receive thread waits on the link
        rt.set_thread_name("phtrack-tx")
        self.realtime = rt.apply_thread(self.cfg.realtime, self._rt_process, "realtime (phtrack-tx)").realtime
        period = 1.0 / self.cfg.command_rate_hz
        next_hb = 0.0
        while not self._tx_stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self._gcs_heartbeat()
                next_hb = now + 1.0
            why, self._telemetry_why = self._telemetry_why, None
            if why is not None:
                self._send_telemetry_requests(why)
            self._drain_commands(now)
            # the controller's commands count while they are fresh and its status too: a controller whose status stopped
            # is a dead one, whatever its commands say
            fresh = self.pwm is not None and now - self.pwm_rx <= self.cfg.command_timeout_s and self._controller_fresh(now)
            theirs = self._not_ours()
            runaway = self._runaway_action(now)
            if self._force_neutral:
                commanded = NEUTRAL8
            elif runaway == "neutral":
                commanded = None  # the controller's runaway safe action: neutral sticks, then on_stale, as for stale commands
            elif fresh and self.pwm_mode in ARMED_MODES and theirs is None:
                # in another mode (another GCS's GUIDED, say) only neutral sticks: harmless there, and they keep
                # ArduSub's pilot-input failsafe from disarming a vehicle the other GCS is driving
                commanded = rc_override(self.pwm, self.cfg.heave) if self.vehicle_mode == MODES[self.cfg.mode] else NEUTRAL8
            else:
                commanded = None
            phase = self.policy.phase
            if theirs is not None and commanded is None:
                # another pilot has the sticks, or the vehicle is disarmed: not even neutral sticks to fight
                # them with, and no stale action on a vehicle that is not ours
                self.policy, out, act = OverridePolicy(self.policy.after_s, "silent", now), None, False
            else:
                self.policy, out, act = self.policy.step(now, commanded)
            if self.policy.phase != phase:
                cause = (theirs if theirs is not None else "controller runaway, safe action neutral" if runaway == "neutral"
                         else f"controller {self.pwm_mode}" if fresh else
                         f"commands stale {self.cfg.command_timeout_s:g} s" if self._controller_fresh(now)
                         else "controller status stale")
                note = f" ({cause}: neutral sticks)" if self.policy.phase == "neutral" else ""
                self._event(f"pilot input: {self.policy.phase}{note}")
            if out is not None:
                self._pilot_input(out)
            elif self._probe_due(now) or (self.policy.phase != phase and self._ch7 != PROBE_US):
                self._probe(now)  # another pilot live on channel 7; or gone silent with the marker not there (manual)
            if act:
                why = ("controller runaway: safe action neutral" if runaway == "neutral" else
                       f"controller {self.pwm_mode}, nothing to send" if fresh else
                       f"commands stale ({self.cfg.command_timeout_s:g} s, then {self.cfg.stale_action_after_s:g} s neutral)")
                self._start_action(self.cfg.on_stale, why)
            self._follow_controller(now)
            self._follow_runaway(now)
            # jittered (+-30 %, mean period kept): a competing GCS's messages cannot stay in a fixed phase with
            # ours, so its share of the applied values shows on RC_CHANNELS samples (another pilot)
            time.sleep(max(0.0, period * random.uniform(0.7, 1.3) - (time.monotonic() - now)))

    def _not_ours(self) -> str | None:
        """Why phtrack must give no pilot input at all now (another pilot, the vehicle disarmed), or None."""
        if self.other_pilot is not None:
            return f"another pilot ({self.other_pilot})"
        if not self.vehicle_armed:
            return "vehicle disarmed"
        return None

    def _pilot_input(self, channels) -> None:
        """One RC_CHANNELS_OVERRIDE (or MANUAL_CONTROL), remembered as the channel values ArduSub will show.

        Remembered before it is written, stamped with the time before the write: a sending thread
        preempted after the write (a loaded computer) must not let the vehicle's RC_CHANNELS echo of
        it arrive before the bridge knows it sent it (CI once took its own value for another pilot's)."""
        now = time.monotonic()
        if self.cfg.command == "rc":
            # channel 7 left alone (UINT16_MAX) but for the marker every PROBE_PERIOD_S: what anyone else writes there
            # stays until then (another pilot, below)
            plant = self._ch7 != PROBE_US or now - self._plant_t >= PROBE_PERIOD_S
            out = tuple(channels[:PROBE_CH]) + (PROBE_US if plant else RC_IGNORE,) + tuple(channels[PROBE_CH + 1:8])
            expected, ch7 = tuple(channels[:PROBE_CH]) + (RC_IGNORE,) + tuple(channels[PROBE_CH + 1:8]), PROBE_US if plant else None
            send = ("rc_channels_override", self.target[0], self.target[1], *out)
        else:
            x, y, z, r = manual_control_for(channels, self.js_gain, self.cfg.heave)
            expected = manual_control_channels(x, y, z, r, self.js_gain)
            ch7, expected = expected[PROBE_CH], expected[:PROBE_CH] + (RC_IGNORE,) + expected[PROBE_CH + 1:]
            send = ("manual_control", self.target[0], x, y, z, r, 0)
        self._write(now, expected, ch7, send)

    def _probe(self, now: float) -> None:
        """The marker on channel 7 alone (every other channel UINT16_MAX: no stick touched)."""
        out = (RC_IGNORE,) * PROBE_CH + (PROBE_US,) + (RC_IGNORE,) * (7 - PROBE_CH)
        self._write(now, None, PROBE_US, ("rc_channels_override", self.target[0], self.target[1], *out))

    def _write(self, now: float, expected, ch7: int | None, send: tuple) -> None:
        """One pilot-input message: what ArduSub will show for it (channels 1-8, channel 7 apart, which _ch7 follows; None: no
        stick touched, nothing to remember) remembered first, then sent."""
        with self._sent_lock:
            entry = (now, expected) if expected is not None else None
            if entry is not None:
                self._sent.append(entry)
            if ch7 is not None:
                saved = (self._ch7, self._ch7_t, self._ch7_seen, self._plant_t)
                self._ch7_written(ch7, now)
        if not self._send(*send):
            with self._sent_lock:
                try:
                    if entry is not None:
                        self._sent.remove(entry)
                except ValueError:
                    pass
                if ch7 is not None:
                    self._ch7, self._ch7_t, self._ch7_seen, self._plant_t = saved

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
            self.pwm, self.pwm_rx, self.pwm_mode = rc.pwm, now, rc.mode

    def _follow_controller(self, now: float) -> None:
        """Disarm the vehicle when the controller is disarmed (its status fresh, STANDBY), if phtrack armed it: a vehicle
        another GCS armed while phtrack is idle is theirs. Arming is only ever on request."""
        if (not self.cfg.arm_with_controller or self.controller_mode != "STANDBY" or not self.vehicle_armed
                or not self.armed_by_phtrack):
            return
        if self._controller_t < self._armed_at + ARM_GRACE_S:
            return  # that STANDBY may predate the arm the controller itself asked for
        if now - self._last_arm_try >= 2.0:
            self._last_arm_try = now
            self._command(self.mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            self._event("controller STANDBY: disarming")

    def _runaway_action(self, now: float) -> str | None:
        """The controller's runaway safe action ("neutral", "hold", "surface") while its fresh status says FAILSAFE with one."""
        c = self._controller
        if c.get("mode") != "FAILSAFE" or not self._controller_fresh(now):
            return None
        a = c.get("safe_action")
        return a if a in ("neutral", *SAFE_ACTIONS) else None

    def _follow_runaway(self, now: float) -> None:
        """The controller's runaway monitor: its safe action once per FAILSAFE (hold: ALT_HOLD, surface: SURFACE, at once;
        neutral: neutral sticks, then on_stale, in _tx); the configured mode back once it holds or tracks again."""
        if not self._controller_fresh(now):
            return
        mode = self._controller.get("mode")
        if mode != "FAILSAFE":
            self._runaway_acted = False
        action = self._runaway_action(now)
        why = f"controller FAILSAFE ({_short(self._controller.get('reason'), 120)}): safe action {action}"
        if action is not None and not self._runaway_acted:
            if action == "neutral":
                self._runaway_acted = True
                self._event(f"{why}: neutral sticks, then on_stale ({self.cfg.on_stale}) after {self.cfg.stale_action_after_s:g} s")
            elif self._start_runaway(SAFE_ACTIONS[action], why, True):
                self._runaway_acted = True
        elif (mode in ("HOLD", "ACTIVE") and self._runaway_mode is not None and self.vehicle_armed
              and self.vehicle_mode != MODES[self.cfg.mode]):
            if self._start_runaway(self.cfg.mode, f"controller {mode} again after the runaway ({self._runaway_mode})", False):
                self._runaway_mode = None

    def _start_runaway(self, mode: str, why: str, runaway: bool) -> bool:
        """A mode change in its own thread (not the sender's); False while the previous one is still under way."""
        if self._runaway_thread is not None and self._runaway_thread.is_alive():
            return False
        self._runaway_thread = threading.Thread(target=self._mode_action, args=(mode, why, runaway), daemon=True)
        self._runaway_thread.start()
        return True

    def _mode_action(self, mode: str, why: str, runaway: bool) -> str:
        """An ArduSub mode for the controller's runaway (or back to the configured one), confirmed by COMMAND_ACK."""
        with self._command_lock:
            if not self.vehicle_armed:
                text, ok = f"{why}: the vehicle is disarmed, nothing to do (mode {mode})", False
            else:
                ok, what = self._transact(self.mav.MAV_CMD_DO_SET_MODE, (1, MODES[mode]), f"mode {mode}", ACTION_TRIES,
                                          ACK_TIMEOUT_S)
                text = f"{why}: {what}"
        if runaway:
            if ok:
                self._runaway_mode = mode
            self.failsafe = f"bridge: {text}"
        self._event(text, logging.WARNING if runaway else logging.INFO)
        self._changed.set()
        return text

    # ------------------------------------------------------------------ commands

    def _await_ack(self, command: int, since: float, timeout: float = 3.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            a = self.acks.get(command)
            if a is not None and a[1] >= since:
                return a[0]
            time.sleep(0.005)
        return None

    def _refusal_texts(self, since_events: int) -> str:
        texts = [e for e in self._events_since(since_events) if e.startswith("ArduSub:")][-2:]
        return f": {'; '.join(texts)}" if texts else ""

    def _transact(self, command: int, params: tuple, what: str, tries: int, timeout: float) -> tuple[bool, str]:
        """Send a command until ArduSub acknowledges it (tries x timeout): (accepted, what happened)."""
        for _ in range(tries):
            n, t0 = self.n_events, time.monotonic()
            self._command(command, *params)
            result = self._await_ack(command, t0, timeout)
            if result is None:
                continue
            if result == self.mav.MAV_RESULT_ACCEPTED:
                self._accepted(command, params)
                return True, f"{what}: accepted (COMMAND_ACK)"
            return False, f"{what}: REFUSED by ArduSub (MAV_RESULT {result}){self._refusal_texts(n)}"
        return False, f"{what}: not acknowledged ({tries} x {timeout:g} s)"

    def do_action(self, action: str, why: str, tries: int = ACTION_TRIES, timeout: float = ACK_TIMEOUT_S) -> str:
        """The configured stale/exit action, confirmed by COMMAND_ACK; what happened, also as `failsafe`."""
        mav = self.mav
        with self._command_lock:
            if action == "hold_neutral":
                text = f"{why}: neutral sticks held, pilot input stopped (ArduSub's FS_PILOT_INPUT governs)"
            elif not self.vehicle_armed:
                text = f"{why}: the vehicle is disarmed, nothing to do ({action})"
                self._event(text)
                return text
            elif action == "disarm" and not self.armed_by_phtrack:
                text = f"{why}: the vehicle was not armed by phtrack (another GCS's), not disarmed"
                self._event(text)
                return text
            elif action == "disarm":
                text = f"{why}: " + self._transact(mav.MAV_CMD_COMPONENT_ARM_DISARM, (0,), "disarm", tries, timeout)[1]
            else:
                text = f"{why}: " + self._transact(mav.MAV_CMD_DO_SET_MODE, (1, MODES[action]), f"mode {action}", tries, timeout)[1]
        self.failsafe = f"bridge: {text}"
        self._event(text)
        self._changed.set()
        return text

    def _start_action(self, action: str, why: str) -> None:
        if self._action_thread is not None and self._action_thread.is_alive():
            return
        self._action_thread = threading.Thread(target=self.do_action, args=(action, why), daemon=True)
        self._action_thread.start()

    def _sticks_neutral(self, timeout: float) -> bool:
        """Neutral pilot input until RC_CHANNELS shows neutral sticks (a sample newer than the first neutral sent)."""
        self._force_neutral = True
        t0 = time.monotonic() + 0.05
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            seen = self.rc_seen
            if seen is not None and seen[0] > t0 and all(abs(v - NEUTRAL) <= 2 or v in (RC_RELEASE, RC_IGNORE) for v in seen[1][:6]):
                return True
            time.sleep(0.01)
        return False

    def arm(self, on: bool) -> tuple[bool, str]:
        """Arming: neutral sticks first, then the mode, then arm; each acknowledged, or the refusal said. Or disarm."""
        mav = self.mav
        if time.monotonic() - self.vehicle_hb > self.cfg.heartbeat_timeout_s:
            return False, "no heartbeat from the vehicle"
        with self._command_lock:
            try:
                if on and not self._sticks_neutral(ARM_NEUTRAL_TIMEOUT_S):
                    self._event(f"arming: RC_CHANNELS did not show neutral sticks within {ARM_NEUTRAL_TIMEOUT_S:g} s; trying anyway")
                elif on and self.other_pilot is not None:
                    live = self._pilot_live()
                    if live is not None:
                        return False, f"another pilot is on the sticks ({live}): not armed"
                    # the channels show what this bridge sends and nobody overwrites its marker: what was seen was a value
                    # left over (ArduSub keeps the last override, e.g. of a bridge killed with FS_PILOT_INPUT 0)
                    self._event("other pilot: the channels are neutral now, as sent for arming")
                    self.other_pilot = None
                steps = [(mav.MAV_CMD_DO_SET_MODE, (1, MODES[self.cfg.mode]), f"mode {self.cfg.mode}")] if on else []
                steps.append((mav.MAV_CMD_COMPONENT_ARM_DISARM, (1 if on else 0,), "arm" if on else "disarm"))
                for command, params, what in steps:
                    n, t0 = self.n_events, time.monotonic()
                    self._command(command, *params)
                    result = self._await_ack(command, t0)
                    if result is None:
                        return False, f"ArduSub did not acknowledge {what} within 3 s"
                    if result == mav.MAV_RESULT_ACCEPTED:
                        self._accepted(command, params)
                    else:
                        self._await_text(n, 0.2)  # the STATUSTEXT saying why may trail the ACK
                        return False, f"ArduSub refused {what} (MAV_RESULT {result}){self._refusal_texts(n)}"
            finally:
                self._force_neutral = False
        if on:
            self._armed_at = time.monotonic()
            self.failsafe = None
            self._runaway_mode = None  # the configured mode is set
        elif self.armed_by_phtrack:
            self._event("vehicle disarmed at the controller's request: no longer armed by phtrack")
        self.armed_by_phtrack = on
        self.publish_status()  # before the reply: the controller's next tick sees the vehicle as it is
        return True, f"vehicle {'armed in ' + self.cfg.mode if on else 'disarmed'}"

    def _pilot_live(self) -> str | None:
        """Arming with another pilot flagged: the marker (written by the neutral sticks sent for arming) overwritten, or
        kept for PROBE_ARM_QUIET_S after RC_CHANNELS first showed it: what was seen, or None (nobody writes now).
        With command = "manual" the bridge's own MANUAL_CONTROL sets channel 7: no probe, None."""
        if self.cfg.command != "rc":
            return None
        t0 = self._plant_t
        deadline = time.monotonic() + SENT_WINDOW_S + PROBE_ARM_QUIET_S + 0.1
        seen_at = None
        while time.monotonic() < deadline:
            if self._ch7_foreign_t > t0:
                return self.other_pilot or "channel 7 overwritten"
            if self._ch7 == PROBE_US and self._ch7_seen:
                seen_at = seen_at or time.monotonic()
                if time.monotonic() - seen_at >= PROBE_ARM_QUIET_S:
                    return None
            time.sleep(0.01)
        return None

    def _accepted(self, command: int, params: tuple) -> None:
        """An accepted arm/disarm or mode change is the vehicle's new state now (its next HEARTBEAT can be 1 s away)."""
        if command == self.mav.MAV_CMD_COMPONENT_ARM_DISARM:
            self.vehicle_armed = params[0] == 1
            if self.vehicle_armed:  # only arm() arms: at the controller's request
                self.armed_by_phtrack = True
            else:
                self._not_phtracks("disarmed by this bridge")
        elif command == self.mav.MAV_CMD_DO_SET_MODE:
            self.vehicle_mode = int(params[1])
        self._changed.set()

    def _await_text(self, since_events: int, timeout: float) -> bool:
        """A STATUSTEXT may trail its COMMAND_ACK by a moment."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(e.startswith("ArduSub:") for e in self._events_since(since_events)):
                return True
            time.sleep(0.01)
        return False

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
        """The controller's status (phtrack/<v>/status): its mode, reason and runaway safe action, and when it came."""
        try:
            st = bus.decode_map(sample.payload.to_bytes())
        except bus.BusError:
            return
        now = time.monotonic()
        if math.isfinite(self._controller_t):
            self._controller_periods.append(now - self._controller_t)
        fields = {k: st.get(k) if isinstance(st.get(k), str) else None for k in ("mode", "reason", "safe_action")}
        if fields["mode"] != self._controller.get("mode") or not self._controller_fresh(now):
            self._changed.set()
        self._controller, self._controller_t = fields, now

    def controller_timeout(self) -> float:
        """How old the controller's status may be: CONTROLLER_PERIODS of its period (the median of the last intervals) and
        the slack (0.8 s at the shipped 5 Hz)."""
        p = self._controller_periods
        period = statistics.median(p) if p else CONTROLLER_FIRST_PERIOD_S
        return CONTROLLER_PERIODS * period + CONTROLLER_SLACK_S

    def _controller_fresh(self, now: float) -> bool:
        return now - self._controller_t <= self.controller_timeout()

    @property
    def controller_mode(self) -> str | None:
        """The controller's mode from its fresh status; None when it is unknown (no status, or a stale one: a dead
        controller)."""
        return self._controller.get("mode") if self._controller_fresh(time.monotonic()) else None

    def status(self) -> dict:
        now = time.monotonic()
        if self.other_pilot is not None and now - self._other_pilot_t > OTHER_PILOT_HOLD_S:
            self._event("other pilot: no longer seen")
            self.other_pilot = None  # RC_CHANNELS stopped coming: nothing seen within the last 0.5 s
        return {**bus.envelope(self.src, self._next(), time.time()),
                "vehicle_alive": now - self.vehicle_hb <= self.cfg.heartbeat_timeout_s,
                "vehicle_armed": self.vehicle_armed, "vehicle_mode": self.vehicle_mode,
                "vehicle_mode_name": mode_name(self.vehicle_mode) or "", "expected_mode": self.cfg.mode,
                "other_pilot": _short(self.other_pilot), "failsafe": _short(self.failsafe),
                "nav_age_ms": percentiles(list(self.nav_ages)),
                "rates_hz": {k: received_rate(list(v), now) for k, v in self.rates.items()},
                "commands_fresh": now - self.pwm_rx <= self.cfg.command_timeout_s, "pilot_input": self.policy.phase,
                "events": self.events[-5:], "controller_mode": self.controller_mode,
                "armed_by_phtrack": self.armed_by_phtrack and self.vehicle_armed, "rejected": dict(self.rejected),
                "realtime": self.realtime}

    def publish_status(self) -> dict:
        with self._publish_lock:  # in sequence order: the daemon refuses an older seq after a newer one
            st = self.status()
            self.pub_status.put(bus.pack(st))
        return st

    @staticmethod
    def _signature(st: dict) -> tuple:
        return st["vehicle_alive"], st["vehicle_armed"], st["vehicle_mode"], st["other_pilot"] is None, st["controller_mode"]

    def _exit(self) -> None:
        """Clean exit: neutral sticks, then on_exit confirmed by COMMAND_ACK within a bound; never the last command left."""
        self._tx_stop.set()
        self.tx_thread.join(1.0)
        if time.monotonic() - self.vehicle_hb > self.cfg.heartbeat_timeout_s:
            log.warning("exiting without a vehicle: nothing sent")
            return
        if self.policy.phase == "silent" and self.vehicle_armed and not self.armed_by_phtrack:
            self._event("bridge exiting: the vehicle is armed, not by phtrack, and phtrack sends nothing: left alone")
            self.publish_status()
            return
        if self.policy.phase != "silent" or self.vehicle_armed:
            for _ in range(10):  # 0.2 s of neutral at 50 Hz
                self._pilot_input(NEUTRAL8)
                time.sleep(0.02)
        self.do_action(self.cfg.on_exit, "bridge exiting", tries=2, timeout=EXIT_ACTION_BOUND_S / 2)
        self.publish_status()

    def run(self) -> int:
        try:
            self.session = open_session(self.cfg.zenoh, f"{self.cfg.path}: [zenoh]")
        except ConfigError:
            self.conn.close()
            raise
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
        log.info("vehicle: system %d, armed %s, mode %s", self.target[0], self.vehicle_armed, mode_name(self.vehicle_mode))
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        # the process's threads (Zenoh's, this one, the receive thread) one priority below the send thread
        self._rt_process = rt.apply_process(self.cfg.realtime, "realtime (phtrack-tx)")
        self.rx_thread = threading.Thread(target=self._rx, daemon=True)
        self.tx_thread = threading.Thread(target=self._tx, daemon=True)
        self.rx_thread.start()
        self.request_telemetry("connected")
        self.token = self.session.liveliness().declare_token(self.keys.alive("bridge"))
        self.tx_thread.start()
        last_sig, next_pub, lost_said = None, 0.0, False
        while not stop.is_set():
            self._changed.wait(0.05)
            self._changed.clear()
            now = time.monotonic()
            alive = now - self.vehicle_hb <= self.cfg.heartbeat_timeout_s
            if not alive and not lost_said:  # an event before the status that says vehicle_alive false
                self._event(f"vehicle heartbeat lost ({now - self.vehicle_hb:.1f} s without one): no nav; "
                            "waiting for it (the link reconnects by itself)", logging.WARNING)
            lost_said = not alive
            with self._publish_lock:
                st = self.status()
                sig = self._signature(st)
                if sig != last_sig or now >= next_pub:
                    self.pub_status.put(bus.pack(st))
                    last_sig, next_pub = sig, now + 0.5
            self._check_rates(now)
        try:
            self._exit()
        finally:
            self._stop.set()
            self.rx_thread.join(1.0)
            self.session.close()
        return 0


def main(url: str, config: str) -> int:
    limit_malloc_arenas()  # before any Zenoh thread exists
    configure_logging()
    problem = mavlink_url(url)
    if problem is not None:
        print(f"error: --mavlink {url} {problem}", file=sys.stderr)
        return 2
    try:
        cfg = load_bridge(config)
        try:
            bridge = Bridge(cfg, url)
        except OSError as e:  # e.g. a udpin port taken, a serial device absent
            raise ConfigError(f"--mavlink {url}: cannot open: {e}") from None
        return bridge.run()
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except NotASubmarine as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except TimeoutError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
