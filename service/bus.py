"""The bus schema: every key expression and every message of phtrack, and their codecs.

Documented in docs/bus.md. Payloads are msgpack maps that all carry an envelope:
    v    schema version (int, == SCHEMA_VERSION)
    src  the publisher's instance id (str, 1-64 chars; new on every start)
    seq  per-publisher sequence number (int >= 0, increasing)
    t    the publisher's wall-clock time of the sample (float seconds since the epoch)
One decode function per message type (of a payload, or of the map a recording holds, checked
the same); each returns a frozen dataclass or raises BusError
with a short reason code (counted by the daemon) and a human-readable detail. A decoder
never changes anything: acceptance against earlier samples (order, age) is `Gate`'s job.
"""

from __future__ import annotations

import math
import re
import threading
from dataclasses import dataclass
from typing import Any

import msgpack

from service import validate
from service.rc_channels import CHANNELS, PWM_MAX, PWM_MIN
from service.validate import VELOCITY_BOUND

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 4096
PREFIX = "phtrack"
_VEHICLE_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
ENVELOPE = ("v", "src", "seq", "t")
MODES = ("STANDBY", "ACTIVE", "HOLD", "FAILSAFE", "STOPPING")
CONTROL_COMMANDS = ("arm", "disarm", "hold")


class BusError(ValueError):
    """A payload that is not a valid message of its type."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason  # oversize | malformed | version | fields | type | nonfinite | range
        self.detail = detail


@dataclass(frozen=True)
class Keys:
    """The key expressions of one vehicle. Multi-vehicle = different vehicle names."""

    vehicle: str

    def __post_init__(self):
        if not _VEHICLE_RE.match(self.vehicle):
            raise ValueError(f"vehicle name must match {_VEHICLE_RE.pattern}, got {self.vehicle!r}")

    @property
    def prefix(self) -> str:
        return f"{PREFIX}/{self.vehicle}"

    @property
    def nav(self) -> str:  # plant / bridge -> daemon: navigation state
        return f"{self.prefix}/nav"

    @property
    def truth(self) -> str:  # plant -> recorders: ground truth (simulation only)
        return f"{self.prefix}/truth"

    @property
    def setpoint(self) -> str:  # guidance / CLI -> daemon
        return f"{self.prefix}/setpoint"

    @property
    def reference(self) -> str:  # daemon -> recorders: the reference each tick tracked (when enabled)
        return f"{self.prefix}/reference"

    @property
    def cmd_wrench(self) -> str:  # daemon -> plant: tau_c after saturation
        return f"{self.prefix}/cmd/wrench"

    @property
    def cmd_thrusters(self) -> str:  # daemon -> plant / drivers: normalised thruster commands
        return f"{self.prefix}/cmd/thrusters"

    @property
    def cmd_rc(self) -> str:  # daemon -> MAVLink bridge: ArduSub RC channel PWM
        return f"{self.prefix}/cmd/rc"

    @property
    def status(self) -> str:  # daemon -> anyone: mode, timing, counters (a few Hz, and on every transition)
        return f"{self.prefix}/status"

    @property
    def params(self) -> str:  # queryable: read and live-set gains
        return f"{self.prefix}/params"

    @property
    def control(self) -> str:  # queryable: arm, disarm, hold
        return f"{self.prefix}/control"

    @property
    def sim_status(self) -> str:  # plant -> anyone: applied thrust, command age, rejects (a few Hz)
        return f"{self.prefix}/sim/status"

    @property
    def bridge_status(self) -> str:  # MAVLink bridge -> anyone: vehicle link, telemetry rates, acks
        return f"{self.prefix}/bridge/status"

    @property
    def bridge_control(self) -> str:  # queryable of the MAVLink bridge: arm, disarm (asked by the controller)
        return f"{self.prefix}/bridge/control"

    @property
    def sim_control(self) -> str:  # queryable of a lockstep plant: run to a time, pause
        return f"{self.prefix}/sim/control"

    @property
    def shore(self) -> str:  # the shore router's heartbeat to this vehicle (phtrack router --presence), every 0.2 s
        return f"{self.prefix}/shore"

    def alive(self, node: str) -> str:  # liveliness token of a node (controller, sim, bridge, ...)
        return f"{self.prefix}/alive/{node}"


# ----------------------------------------------------------------------------- messages


@dataclass(frozen=True)
class Envelope:
    src: str
    seq: int
    t: float

    def __init__(self, src: str, seq: int, t: float):
        # the generated frozen __init__ sets each field through object.__setattr__ (~1.5 us
        # here); the instance is as frozen afterwards. Built several times every tick.
        d = self.__dict__
        d["src"], d["seq"], d["t"] = src, seq, t


# Vectors have one entry per DOF: 3 (eta = [N, E, psi], nu = [u, v, r]) or 4 (eta = [N, E, D, psi],
# nu = [u, v, w, r]; FOUR_DOF.md). A reader tells them apart by the length; heading is always last.
# The decoders accept either; the daemon refuses a length other than its vehicle's (reason "dof").
DOF_COUNTS = (3, 4)


@dataclass(frozen=True)
class Nav:
    """Navigation state: eta = [N, E, (D,) psi] (m, rad, earth; D down), nu = [u, v, (w,) r] (body)."""

    env: Envelope
    eta: tuple[float, ...]
    nu: tuple[float, ...]

    def __init__(self, env: Envelope, eta: tuple[float, ...], nu: tuple[float, ...]):  # as Envelope's: 1 kHz
        d = self.__dict__
        d["env"], d["eta"], d["nu"] = env, eta, nu


@dataclass(frozen=True)
class Goal:
    """A goal pose; the daemon's reference model makes eta*, eta*', eta*'' from it."""

    env: Envelope
    eta: tuple[float, ...]  # [N, E, psi] or [N, E, D, psi]
    speed: float | None  # m/s cap for this goal (<= the configured limit), None: the configured limit


@dataclass(frozen=True)
class Path:
    """Timed waypoints: from t_i seconds after the path is accepted, the goal is (N_i, E_i, (D_i,) psi_i)."""

    env: Envelope
    points: tuple[tuple[float, ...], ...]  # (t, N, E, psi) or (t, N, E, D, psi), t >= 0 and non-decreasing
    speed: float | None


@dataclass(frozen=True)
class ReferenceSample:
    """A full reference sample from an external guidance system (earth frame)."""

    env: Envelope
    eta: tuple[float, ...]
    eta_dot: tuple[float, ...]
    eta_ddot: tuple[float, ...]


@dataclass(frozen=True)
class WrenchCmd:
    env: Envelope
    tau: tuple[float, ...]  # N, N, (N,) N m (body), after saturation
    mode: str
    fraction: float  # fraction of the demand delivered, 0..1
    saturated: tuple[bool, ...]  # per DOF
    nav_seq: int  # seq of the nav sample this command was computed from (-1: none)


@dataclass(frozen=True)
class ThrusterCmd:
    env: Envelope
    u: tuple[float, ...]  # normalised commands in [-1, 1], one per configured thruster
    mode: str


@dataclass(frozen=True)
class RcCmd:
    env: Envelope
    pwm: tuple[int, ...]  # RC channels 1..8, microseconds, 1100..1900
    mode: str


@dataclass(frozen=True)
class ControlRequest:
    env: Envelope
    cmd: str  # one of CONTROL_COMMANDS


@dataclass(frozen=True)
class ParamsRequest:
    env: Envelope
    set: dict | None  # None: read; else {gain name: value} to apply atomically


# ----------------------------------------------------------------------------- encoding


_packers = threading.local()  # one Packer per thread: msgpack.packb builds a new one on every call (~2 us)


def pack(msg: dict) -> bytes:
    """Encode a message map (with its envelope fields) as msgpack."""
    try:
        p = _packers.p
    except AttributeError:
        p = _packers.p = msgpack.Packer(use_bin_type=True)
    return p.pack(msg)


def envelope(src: str, seq: int, t: float) -> dict:
    return {"v": SCHEMA_VERSION, "src": src, "seq": seq, "t": t}

# The per-tick encoders below build their map in one literal, in the same key order as
# {**envelope(...), ...} (so the bytes are the same), without the intermediate dicts.


def encode_nav(env: Envelope, eta, nu) -> bytes:
    return pack({"v": SCHEMA_VERSION, "src": env.src, "seq": env.seq, "t": env.t, "eta": list(eta), "nu": list(nu)})


def encode_goal(env: Envelope, eta, speed: float | None = None) -> bytes:
    msg = {**envelope(env.src, env.seq, env.t), "kind": "goal", "eta": list(eta)}
    if speed is not None:
        msg["speed"] = speed
    return pack(msg)


def encode_path(env: Envelope, points, speed: float | None = None) -> bytes:
    msg = {**envelope(env.src, env.seq, env.t), "kind": "path", "points": [list(p) for p in points]}
    if speed is not None:
        msg["speed"] = speed
    return pack(msg)


def encode_reference(env: Envelope, eta, eta_dot, eta_ddot) -> bytes:
    return pack({**envelope(env.src, env.seq, env.t), "kind": "reference", "eta": list(eta),
                 "eta_dot": list(eta_dot), "eta_ddot": list(eta_ddot)})


def encode_wrench(env: Envelope, tau, mode: str, fraction: float, saturated, nav_seq: int = -1) -> bytes:
    return pack({"v": SCHEMA_VERSION, "src": env.src, "seq": env.seq, "t": env.t, "tau": list(tau), "mode": mode,
                 "fraction": fraction, "saturated": list(saturated), "nav_seq": nav_seq})


def encode_tracked(env: Envelope, t_tick: float, ref, nav_seq: int) -> bytes:
    """The reference a tick tracked (ref: service.reference_model.RefState) and the nav it used."""
    return pack({"v": SCHEMA_VERSION, "src": env.src, "seq": env.seq, "t": env.t, "t_tick": t_tick, "eta": list(ref.pos),
                 "eta_dot": list(ref.vel), "eta_ddot": list(ref.acc), "nav_seq": nav_seq})


def encode_thrusters(env: Envelope, u, mode: str) -> bytes:
    return pack({"v": SCHEMA_VERSION, "src": env.src, "seq": env.seq, "t": env.t, "u": list(u), "mode": mode})


def encode_rc(env: Envelope, pwm, mode: str) -> bytes:
    return pack({"v": SCHEMA_VERSION, "src": env.src, "seq": env.seq, "t": env.t, "pwm": list(pwm), "mode": mode})


def encode_control(env: Envelope, cmd: str) -> bytes:
    return pack({**envelope(env.src, env.seq, env.t), "cmd": cmd})


def encode_params_request(env: Envelope, set_: dict | None = None) -> bytes:
    msg = envelope(env.src, env.seq, env.t)
    if set_ is not None:
        msg["set"] = set_
    return pack(msg)


# ----------------------------------------------------------------------------- decoding


def _unpack(payload: bytes | dict, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> tuple[dict, Envelope]:
    if type(payload) is dict:  # the message's map as a recording holds it (clients/recording.py): checked the same
        raw = payload
    else:
        if type(payload) is not bytes:  # bytes (what Zenoh's to_bytes gives) skips the check and the copy
            if not isinstance(payload, (bytes, bytearray, memoryview)):
                raise BusError("malformed", f"payload must be bytes, got {type(payload).__name__}")
            payload = bytes(payload)
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise BusError("oversize", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
        try:
            raw = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
        except Exception as e:  # msgpack raises a family of errors, and ValueError/TypeError on limits
            raise BusError("malformed", f"not msgpack: {type(e).__name__}") from None
    if not isinstance(raw, dict):
        raise BusError("malformed", f"not a map but {type(raw).__name__}")
    if "v" in raw and raw["v"] != SCHEMA_VERSION:
        raise BusError("version", f"schema version {raw['v']!r}, expected {SCHEMA_VERSION}")
    sets = _FIELD_SETS.get((required, optional))
    need, allowed = sets if sets is not None else _field_sets(required, optional)
    keys = raw.keys()
    if not (keys == need or need <= keys <= allowed):  # ==: no optional field, the usual case (one comparison)
        missing = need - keys
        if missing:
            raise BusError("fields", f"missing {', '.join(sorted(missing))}")
        raise BusError("fields", f"unexpected {', '.join(sorted(map(str, keys - allowed)))}")
    if type(raw["v"]) is not int:
        raise BusError("version", f"schema version {raw['v']!r}, expected {SCHEMA_VERSION}")
    src, seq, t = raw["src"], raw["seq"], raw["t"]
    if not isinstance(src, str) or not 1 <= len(src) <= 64:
        raise BusError("type", "src must be a string of 1-64 characters")
    if type(seq) is not int or not 0 <= seq < 2**63:
        raise BusError("type", "seq must be an integer in [0, 2^63)")
    t = _number(t, "t")
    return raw, Envelope(src, seq, t)


_FIELD_SETS: dict = {}


def _field_sets(required: tuple[str, ...], optional: tuple[str, ...]) -> tuple[frozenset, frozenset]:
    """(required, allowed) field sets of a message type, built once per type."""
    key = (required, optional)
    sets = _FIELD_SETS.get(key)
    if sets is None:
        need = frozenset(ENVELOPE) | frozenset(required)
        sets = _FIELD_SETS[key] = (need, need | frozenset(optional))
    return sets


def _number(x: Any, name: str) -> float:
    if type(x) not in (int, float):
        raise BusError("type", f"{name} must be a number, got {type(x).__name__}")
    x = float(x)
    if not math.isfinite(x):
        raise BusError("nonfinite", f"{name} is {x}")
    return x


def _vec(x: Any, name: str, n: int | tuple[int, ...] = 3, bound: float = 1e6) -> tuple[float, ...]:
    """A list of n numbers within +-bound (n: one length or the lengths allowed)."""
    if type(x) is not list or (len(x) != n if type(n) is int else len(x) not in n):
        raise BusError("type", f"{name} must be a list of {n if type(n) is int else ' or '.join(map(str, n))} numbers")
    n = len(x)
    out = []
    for a in x:
        t = type(a)
        if t is not float and t is not int:
            raise BusError("type", f"{name} must be a list of {n} numbers")
        a = float(a)
        if not -bound <= a <= bound:  # also false for NaN
            raise BusError("nonfinite" if not math.isfinite(a) else "range",
                           f"{name} has an entry {a} beyond +-{bound:g}")
        out.append(a)
    return tuple(out)


def _str(x: Any, name: str, allowed: tuple[str, ...]) -> str:
    if x not in allowed:
        raise BusError("range", f"{name} must be one of {', '.join(allowed)}")
    return x


# Bounds on physical inputs: beyond these a value is a fault, not a state.
POSITION_BOUND = 1e6  # m from the origin of the local frame
ACCEL_BOUND = 100.0  # m/s^2 or rad/s^2
ANGLE_BOUND = 1e3  # rad (headings are wrapped by the law; this only rejects garbage)


def _pose(x: Any, name: str) -> tuple[float, ...]:
    """[N, E, psi] or [N, E, D, psi]: positions within POSITION_BOUND, the heading (last) within ANGLE_BOUND."""
    p = _vec(x, name, DOF_COUNTS, POSITION_BOUND)
    if abs(p[-1]) > ANGLE_BOUND:
        raise BusError("range", f"{name} heading beyond +-{ANGLE_BOUND:g} rad")
    return p


def decode_nav(payload: bytes) -> Nav:
    raw, env = _unpack(payload, ("eta", "nu"))
    eta = _pose(raw["eta"], "eta")
    return Nav(env, eta, _vec(raw["nu"], "nu", len(eta), VELOCITY_BOUND))


MAX_PATH_POINTS = 64


def _speed(raw: dict) -> float | None:
    if "speed" not in raw:
        return None
    speed = _number(raw["speed"], "speed")
    if (why := validate.speed(speed)) is not None:
        raise BusError("range", f"speed {why}")
    return speed


def decode_setpoint(payload: bytes) -> Goal | ReferenceSample | Path:
    raw, env = _unpack(payload, ("kind",), ("eta", "speed", "eta_dot", "eta_ddot", "points"))
    kind = _str(raw["kind"], "kind", ("goal", "reference", "path"))
    if kind == "path":
        if set(raw) - set(ENVELOPE) - {"kind", "points", "speed"}:
            raise BusError("fields", "a path carries points and an optional speed only")
        pts = raw.get("points")
        if type(pts) is not list or not 1 <= len(pts) <= MAX_PATH_POINTS:
            raise BusError("type", f"points must be a list of 1-{MAX_PATH_POINTS} [t, N, E, psi] or [t, N, E, D, psi]")
        points: list[tuple[float, ...]] = []
        for p in pts:
            pt = _vec(p, "points", (4, 5) if not points else len(points[0]), POSITION_BOUND)
            if pt[0] < 0.0 or (points and pt[0] < points[-1][0]) or abs(pt[-1]) > ANGLE_BOUND:
                raise BusError("range", "path times must be >= 0 and non-decreasing, headings within +-1e3 rad")
            points.append(pt)
        return Path(env, tuple(points), _speed(raw))
    if "eta" not in raw or "points" in raw:
        raise BusError("fields", f"a {kind} carries eta (and no points)")
    if kind == "goal":
        if "eta_dot" in raw or "eta_ddot" in raw:
            raise BusError("fields", "a goal carries no eta_dot/eta_ddot")
        return Goal(env, _pose(raw["eta"], "eta"), _speed(raw))
    if "speed" in raw or "eta_dot" not in raw or "eta_ddot" not in raw:
        raise BusError("fields", "a reference carries eta, eta_dot and eta_ddot, and no speed")
    eta = _pose(raw["eta"], "eta")
    return ReferenceSample(env, eta, _vec(raw["eta_dot"], "eta_dot", len(eta), VELOCITY_BOUND),
                           _vec(raw["eta_ddot"], "eta_ddot", len(eta), ACCEL_BOUND))


def decode_wrench(payload: bytes) -> WrenchCmd:
    raw, env = _unpack(payload, ("tau", "mode", "fraction", "saturated", "nav_seq"))
    tau = _vec(raw["tau"], "tau", DOF_COUNTS, 1e7)
    sat = raw["saturated"]
    if not isinstance(sat, list) or len(sat) != len(tau) or not all(isinstance(b, bool) for b in sat):
        raise BusError("type", f"saturated must be a list of {len(tau)} booleans (one per entry of tau)")
    fraction = _number(raw["fraction"], "fraction")
    if not 0.0 <= fraction <= 1.0:
        raise BusError("range", "fraction must be in [0, 1]")
    nav_seq = raw["nav_seq"]
    if type(nav_seq) is not int or not -1 <= nav_seq < 2**63:
        raise BusError("type", "nav_seq must be an integer >= -1")
    return WrenchCmd(env, tau, _str(raw["mode"], "mode", MODES), fraction, tuple(sat), nav_seq)


def decode_thrusters(payload: bytes) -> ThrusterCmd:
    raw, env = _unpack(payload, ("u", "mode"))
    u = raw["u"]
    if not isinstance(u, list) or not 1 <= len(u) <= 16:
        raise BusError("type", "u must be a list of 1-16 numbers")
    vals = tuple(_number(a, "u") for a in u)
    if any(abs(a) > 1.0 for a in vals):
        raise BusError("range", "thruster commands must be in [-1, 1]")
    return ThrusterCmd(env, vals, _str(raw["mode"], "mode", MODES))


def decode_rc(payload: bytes) -> RcCmd:
    raw, env = _unpack(payload, ("pwm", "mode"))
    pwm = raw["pwm"]
    if not isinstance(pwm, list) or len(pwm) != CHANNELS or not all(type(p) is int for p in pwm):
        raise BusError("type", f"pwm must be a list of {CHANNELS} integers")
    if any(not PWM_MIN <= p <= PWM_MAX for p in pwm):
        raise BusError("range", f"pwm must be in [{PWM_MIN}, {PWM_MAX}] us")
    return RcCmd(env, tuple(pwm), _str(raw["mode"], "mode", MODES))


def decode_control(payload: bytes) -> ControlRequest:
    raw, env = _unpack(payload, ("cmd",))
    return ControlRequest(env, _str(raw["cmd"], "cmd", CONTROL_COMMANDS))


def decode_params_request(payload: bytes) -> ParamsRequest:
    raw, env = _unpack(payload, (), ("set",))
    s = raw.get("set")
    if s is not None and (not isinstance(s, dict) or not s):
        raise BusError("type", "set must be a non-empty map of gain name to value")
    return ParamsRequest(env, s)


def decode_map(payload: bytes | dict) -> dict:
    """Any enveloped message as a plain map (status, replies): for clients and recorders (a recording's
    map is checked the same)."""
    if type(payload) is dict:
        if payload.get("v") != SCHEMA_VERSION:
            raise BusError("version", "not a phtrack message of this schema version")
        return payload
    if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) > 64 * MAX_PAYLOAD_BYTES:
        raise BusError("oversize", "payload too large")
    try:
        raw = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as e:
        raise BusError("malformed", f"not msgpack: {type(e).__name__}") from None
    if not isinstance(raw, dict) or raw.get("v") != SCHEMA_VERSION:
        raise BusError("version", "not a phtrack message of this schema version")
    return raw


def decode_bridge_control(payload: bytes) -> ControlRequest:
    """The controller's request to the MAVLink bridge: arm or disarm the vehicle."""
    raw, env = _unpack(payload, ("cmd",))
    return ControlRequest(env, _str(raw["cmd"], "cmd", ("arm", "disarm")))


@dataclass(frozen=True)
class VehicleState:
    """What the MAVLink bridge knows of the vehicle (from its bridge/status): the daemon follows it."""

    env: Envelope
    alive: bool  # the autopilot's heartbeat is fresh
    armed: bool
    mode_name: str  # ArduSub's mode, e.g. "MANUAL", "GUIDED", "mode 7"
    expected_mode: str  # the mode phtrack drives the vehicle in
    other_pilot: str | None  # another GCS or pilot seen on the RC channels
    failsafe: str | None  # the newest failsafe text from the vehicle or the bridge

    def latching(self) -> bool:
        """A fault phtrack does not recover from by itself: another pilot, or a disarm it did not ask for
        (only an explicit arm takes the vehicle back); another mode or a lost link recover when they end."""
        return bool(self.other_pilot) or (self.alive and not self.armed)

    def fault(self) -> str | None:
        """Why phtrack must not command the vehicle now, or None."""
        if not self.alive:
            return "vehicle heartbeat lost"
        if self.other_pilot:
            return f"another pilot: {self.other_pilot}"
        if not self.armed:
            return "vehicle disarmed" + (f" ({self.failsafe})" if self.failsafe else "")
        if self.mode_name != self.expected_mode:
            return f"vehicle in {self.mode_name}, not {self.expected_mode}"
        return None


def decode_vehicle_state(payload: bytes) -> VehicleState:
    """The vehicle's state from a bridge/status message (extra fields are the bridge's own)."""
    raw = decode_map(payload)
    try:
        env = Envelope(raw["src"], raw["seq"], _number(raw["t"], "t"))
    except KeyError as e:
        raise BusError("fields", f"missing {e.args[0]}") from None
    if not isinstance(env.src, str) or type(env.seq) is not int:
        raise BusError("type", "src must be a string and seq an integer")

    def flag(name: str) -> bool:
        v = raw.get(name)
        if not isinstance(v, bool):
            raise BusError("type", f"{name} must be true or false, got {v!r}")
        return v

    def text(name: str, optional: bool) -> str | None:
        v = raw.get(name)
        if v is None and optional:
            return None
        if not isinstance(v, str) or len(v) > 200:
            raise BusError("type", f"{name} must be a string of at most 200 characters, got {v!r}")
        return v
    return VehicleState(env, flag("vehicle_alive"), flag("vehicle_armed"), text("vehicle_mode_name", False) or "",
                        text("expected_mode", False) or "", text("other_pilot", True), text("failsafe", True))


# ----------------------------------------------------------------------------- acceptance


MAX_COMMAND_AGE_S = 0.5  # plant and bridge: commands stamped further than this from now are refused
GATE_SOURCES = 16  # publisher instances whose sequence numbers a gate remembers


@dataclass(frozen=True)
class Gate:
    """Per-topic acceptance of decoded samples: in order, not replayed, and not too old.

    A sample is accepted when its seq is higher than the last one accepted from the same
    publisher instance (src) and its timestamp is within `max_age_s` of the receiver's
    wall clock (either way). The high-water marks of the last GATE_SOURCES instances are
    kept, so a replayed sample of an earlier instance (a restarted plant, an earlier CLI
    call) is rejected too, while publishers that take turns (guidance and a CLI) are not.
    Wall-clock stamps are only compared with each other, never used as durations: a clock
    step loses the samples in flight at that moment, nothing more. Pure: returns
    (accepted?, reason, new gate).
    """

    marks: tuple[tuple[str, int], ...] = ()  # (src, highest seq accepted), newest first

    def __init__(self, marks: tuple[tuple[str, int], ...] = ()):  # as Envelope's: a new gate every accepted sample
        self.__dict__["marks"] = marks

    def admit(self, env: Envelope, now_wall: float, max_age_s: float) -> tuple[bool, str, "Gate"]:
        if now_wall - env.t > max_age_s:
            return False, "stale", self
        if env.t - now_wall > max_age_s:
            return False, "future", self
        marks = self.marks
        if marks and marks[0][0] == env.src:  # the usual case: the same publisher again
            if env.seq <= marks[0][1]:
                return False, "out_of_order", self
            return True, "", Gate(((env.src, env.seq),) + marks[1:])
        for src, seq in marks:
            if src == env.src and env.seq <= seq:
                return False, "out_of_order", self
        rest = tuple(m for m in marks if m[0] != env.src)[:GATE_SOURCES - 1]
        return True, "", Gate(((env.src, env.seq),) + rest)


# ----------------------------------------------------------------------------- JSON Schemas
# What each key's messages carry, as JSON Schema (draft 2020-12), for recordings and live views
# (clients/recording.py): a tool such as Foxglove reads the fields from them. The decoders above
# remain the authority on what is accepted; these describe what is published.

def _array(items: dict, lo: int, hi: int) -> dict:
    return {"type": "array", "items": items, "minItems": lo, "maxItems": hi}


_NUM = {"type": "number"}
_DOF_VEC = _array(_NUM, min(DOF_COUNTS), max(DOF_COUNTS))
_DOF_VEC_OR_NULL = {**_DOF_VEC, "type": ["array", "null"]}  # a status field with nothing to say yet (no nav, no goal)
_ENVELOPE_PROPS = {"v": {"const": SCHEMA_VERSION}, "src": {"type": "string"}, "seq": {"type": "integer", "minimum": 0},
                   "t": {"type": "number", "description": "publisher's wall clock, s since the epoch"}}


def _message(title: str, description: str, props: dict, required: tuple[str, ...], closed: bool = True) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description,
            "type": "object", "properties": {**_ENVELOPE_PROPS, **props}, "required": [*ENVELOPE, *required],
            "additionalProperties": not closed}


_MODE = {"enum": list(MODES)}
_NAV = _message("phtrack.Nav", "eta = [N, E, (D,) psi] (m, rad, earth, D down), nu = [u, v, (w,) r] (body)",
                {"eta": _DOF_VEC, "nu": _DOF_VEC}, ("eta", "nu"))
_STATUS_FIELDS = ("the node's state: the fields docs/bus.md lists; the common ones are typed here, the rest are "
                  "the node's own")
JSON_SCHEMAS: dict[str, dict] = {  # key relative to phtrack/<vehicle>/ -> schema of its messages
    "nav": _NAV,
    "truth": {**_NAV, "title": "phtrack.Truth", "description": "the plant's ground truth, as nav"},
    "setpoint": _message("phtrack.Setpoint", "a goal (eta, speed), a timed path (points: [t, N, E, (D,) psi]) or an "
                         "external reference sample (eta, eta_dot, eta_ddot)",
                         {"kind": {"enum": ["goal", "path", "reference"]}, "eta": _DOF_VEC, "speed": _NUM,
                          "eta_dot": _DOF_VEC, "eta_ddot": _DOF_VEC,
                          "points": _array(_array(_NUM, 4, 5), 1, MAX_PATH_POINTS)}, ("kind",)),
    "reference": _message("phtrack.Reference", "the reference a tick tracked (eta*, eta*', eta*'') and the nav it used",
                          {"t_tick": _NUM, "eta": _DOF_VEC, "eta_dot": _DOF_VEC, "eta_ddot": _DOF_VEC,
                           "nav_seq": {"type": "integer", "minimum": -1}},
                          ("t_tick", "eta", "eta_dot", "eta_ddot", "nav_seq")),
    "cmd/wrench": _message("phtrack.Wrench", "tau_c after saturation (N, N, (N,) N m, body), the fraction of the "
                           "demand delivered, per-DOF saturation, the nav it was computed from",
                           {"tau": _DOF_VEC, "mode": _MODE, "fraction": {"type": "number", "minimum": 0, "maximum": 1},
                            "saturated": _array({"type": "boolean"}, min(DOF_COUNTS), max(DOF_COUNTS)),
                            "nav_seq": {"type": "integer", "minimum": -1}},
                           ("tau", "mode", "fraction", "saturated", "nav_seq")),
    "cmd/thrusters": _message("phtrack.Thrusters", "normalised thruster commands in [-1, 1]",
                              {"u": _array({"type": "number", "minimum": -1, "maximum": 1}, 1, 16), "mode": _MODE},
                              ("u", "mode")),
    "cmd/rc": _message("phtrack.Rc", "ArduSub RC channels 1-8, us",
                       {"pwm": _array({"type": "integer", "minimum": PWM_MIN, "maximum": PWM_MAX}, CHANNELS, CHANNELS),
                        "mode": _MODE}, ("pwm", "mode")),
    "status": _message("phtrack.Status", _STATUS_FIELDS,
                       {"mode": _MODE, "reason": {"type": ["string", "null"]}, "rate_hz": _NUM, "tau_c": _DOF_VEC_OR_NULL,
                        "tau": _DOF_VEC_OR_NULL, "error": _DOF_VEC_OR_NULL, "eta": _DOF_VEC_OR_NULL},
                       ("mode",), closed=False),
    "sim/status": _message("phtrack.SimStatus", _STATUS_FIELDS,
                           {"t_sim": _NUM, "tau": _DOF_VEC, "forces": {"type": "array", "items": _NUM}}, (), closed=False),
    "bridge/status": _message("phtrack.BridgeStatus", _STATUS_FIELDS,
                              {"vehicle_alive": {"type": "boolean"}, "vehicle_armed": {"type": "boolean"}}, (),
                              closed=False),
}
OTHER_SCHEMA = _message("phtrack.Message", "an enveloped phtrack message of a key without a schema of its own", {}, (),
                        closed=False)


def json_schema(key: str) -> dict:
    """The JSON Schema of the messages on a key expression phtrack/<vehicle>/<rest>."""
    parts = key.split("/", 2)
    return JSON_SCHEMAS.get(parts[2], OTHER_SCHEMA) if len(parts) == 3 and parts[0] == PREFIX else OTHER_SCHEMA
