"""Loading and validating the TOML configuration files (vehicle, controller).

Every error names the file, the key and the allowed range. Unknown keys are errors too:
a misspelt gain must not silently fall back to something else. There are no defaults in
code for anything a file is expected to state.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.envelope import Envelope
from service.law import DRAG_AT, Gains
from service.model import Damping, VesselModel
from service.realtime import CPU_LATENCY_MAX_US, CPU_SETSIZE, POLICIES, RealtimeConfig

# The shipped configuration files (the CLI's and the benches' defaults)
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
PAPER_VEHICLE = CONFIG_DIR / "vehicles" / "paper_rov.toml"
PAPER_CONTROLLER = CONFIG_DIR / "controller.paper.toml"


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or has a bad value."""


DOF_3 = ("surge", "sway", "yaw")
DOF_4 = ("surge", "sway", "heave", "yaw")


@dataclass(frozen=True)
class Thruster:
    """One thruster: position (x forward, y starboard) and thrust direction.

    A horizontal thruster pushes along `angle` in the x-y plane; a vertical one (4-DOF
    vehicles) pushes along body z, down for a positive force (`angle` is then 0).
    """

    name: str
    x: float  # m
    y: float  # m
    angle: float  # rad, thrust direction measured from the x axis towards y
    max_forward_n: float  # N, > 0
    max_reverse_n: float  # N, > 0, magnitude
    vertical: bool = False


@dataclass(frozen=True)
class Vehicle:
    name: str
    source: str
    model: VesselModel
    thrusters: tuple[Thruster, ...]
    path: Path
    dof: tuple[str, ...] = DOF_3  # DOF_3 (surge, sway, yaw) or DOF_4 (surge, sway, heave, yaw)
    net_buoyancy_n: float = 0.0  # weight - buoyancy, N, positive down (4 DOF: the plant simulates it)

    @property
    def n(self) -> int:
        return len(self.dof)


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float
    gains: Gains
    path: Path
    nav_delay_s: float = 0.0  # age of nav when the law uses it; the certificate covers it
    plant_gain: tuple[float, float] = (1.0, 1.0)  # delivered / commanded wrench, the range certified
    drag_range: tuple[float, float] = (1.0, 1.0)  # the vehicle's drag / the file's D(nu), the range certified (at speed)
    mass_range: tuple[float, float] = (1.0, 1.0)  # the vehicle's M / the file's, the range certified


class Section:
    """A TOML table with the file and section name attached, for error messages."""

    def __init__(self, path: Path, name: str, table: Any):
        self.path, self.name = path, name
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: [{name}] must be a table")
        self.table = table

    def error(self, key: str, msg: str) -> ConfigError:
        where = f"[{self.name}] " if self.name else ""
        return ConfigError(f"{self.path}: {where}{key}: {msg}")

    def check_keys(self, allowed: set[str]) -> None:
        for key in self.table:
            if key not in allowed:
                raise self.error(key, f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def get(self, key: str) -> Any:
        if key not in self.table:
            raise self.error(key, "missing")
        return self.table[key]

    def sub(self, key: str) -> "Section":
        return Section(self.path, f"{self.name}.{key}" if self.name else key, self.get(key))

    def string(self, key: str) -> str:
        value = self.get(key)
        if not isinstance(value, str) or not value:
            raise self.error(key, f"must be a non-empty string, got {value!r}")
        return value

    def number(self, key: str, lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False) -> float:
        value = self.get(key)
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if ok:
            ok = (value > lo if lo_open else value >= lo) and value <= hi
        if not ok:
            bracket = "(" if lo_open else "["
            raise self.error(key, f"must be a finite number in {bracket}{lo:g}, {hi:g}], got {value!r}")
        return float(value)

    def array(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        value = self.get(key)
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != shape or not np.all(np.isfinite(arr)):
            raise self.error(key, f"must be finite numbers of shape {list(shape)}, got {value!r}")
        return arr

    def vector(self, key: str, lo: float, lo_open: bool, n: int = 3) -> np.ndarray:
        arr = self.array(key, (n,))
        if np.any(arr <= lo) if lo_open else np.any(arr < lo):
            rng = f"({lo:g}, inf)" if lo_open else f"[{lo:g}, inf)"
            raise self.error(key, f"every entry must be in {rng}, got {arr.tolist()}")
        return arr

    def damping(self, linear_key: str, speed_key: str, definite: bool, n: int = 3) -> Damping:
        """A Damping; its linear part's symmetric part must be positive (semi)definite."""
        linear = self.array(linear_key, (n, n))
        lowest = np.linalg.eigvalsh(0.5 * (linear + linear.T)).min()
        if lowest < 0.0 or (definite and lowest == 0.0):
            kind = "positive definite" if definite else "positive semi-definite"
            raise self.error(linear_key, f"symmetric part must be {kind} (smallest eigenvalue {lowest:g})")
        speed = self.array(speed_key, (n, n))
        if np.any(speed < 0.0):
            raise self.error(speed_key, f"every entry must be in [0, inf), got {speed.tolist()}")
        return Damping(linear=linear, speed=speed)


def set_keys(text: str, overrides: dict[str, str]) -> tuple[str, set[str]]:
    """A TOML file's text with the lines of `overrides` ({"section.key": "toml value"}) replaced, and
    the keys it did not have (a copy of a config for a run, or for a fleet's vehicle, keeps every comment)."""
    section, lines, used = None, [], set()
    for line in text.splitlines():
        m = re.match(r"^\[([\w.]+)\]", line)
        if m:
            section = m.group(1)
        km = re.match(r"^(\w+)\s*=", line)
        key = f"{section}.{km.group(1)}" if km else None
        if key in overrides:
            line = f"{km.group(1)} = {overrides[key]}"
            used.add(key)
        lines.append(line)
    return "\n".join(lines) + "\n", set(overrides) - used


def read_toml(path: Path) -> dict:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def load_vehicle(path: str | Path) -> Vehicle:
    """Read and validate a vehicle file (configs/vehicles/*.toml).

    `[vehicle] dof` names the DOF: ["surge", "sway", "yaw"] (the default, 3-DOF files of
    before) or ["surge", "sway", "heave", "yaw"]; every matrix is n x n in that order.
    """
    path = Path(path)
    doc = Section(path, "", read_toml(path))
    doc.check_keys({"vehicle", "model", "thrusters"})
    head = doc.sub("vehicle")
    head.check_keys({"name", "source", "dof"})
    dof = tuple(head.table.get("dof", DOF_3)) if isinstance(head.table.get("dof", DOF_3), (list, tuple)) else None
    if dof not in (DOF_3, DOF_4):
        raise head.error("dof", f"must be {list(DOF_3)} or {list(DOF_4)}, got {head.table.get('dof')!r}")
    n = len(dof)
    model = doc.sub("model")
    model.check_keys({"M", "D_linear", "D_speed"} | ({"net_buoyancy_n"} if n == 4 else set()))
    M = model.array("M", (n, n))
    if not np.allclose(M, M.T, rtol=0.0, atol=1e-12 * np.abs(M).max()):
        raise model.error("M", "must be symmetric")
    if np.linalg.eigvalsh(M).min() <= 0.0:
        raise model.error("M", "must be positive definite")
    net_buoyancy = model.number("net_buoyancy_n", -1e6, 1e6) if n == 4 else 0.0
    thrusters = []
    raw = doc.table.get("thrusters", [])
    if not isinstance(raw, list):
        raise doc.error("thrusters", "must be an array of tables [[thrusters]]")
    for i, t in enumerate(raw):
        sec = Section(path, f"thrusters #{i + 1}", t)
        sec.check_keys({"name", "x", "y", "angle_deg", "max_forward_n", "max_reverse_n", "vertical"})
        vertical = sec.table.get("vertical", False)
        if not isinstance(vertical, bool):
            raise sec.error("vertical", f"must be true or false, got {vertical!r}")
        if vertical and n == 3:
            raise sec.error("vertical", "a vertical thruster needs a 4-DOF vehicle ([vehicle] dof with heave)")
        if vertical and "angle_deg" in sec.table:
            raise sec.error("angle_deg", "a vertical thruster pushes along body z (down for a positive force): no angle")
        thrusters.append(
            Thruster(
                name=sec.string("name"),
                x=sec.number("x", -100.0, 100.0),
                y=sec.number("y", -100.0, 100.0),
                angle=0.0 if vertical else math.radians(sec.number("angle_deg", -360.0, 360.0)),
                max_forward_n=sec.number("max_forward_n", 0.0, 1e7, lo_open=True),
                max_reverse_n=sec.number("max_reverse_n", 0.0, 1e7, lo_open=True),
                vertical=vertical,
            )
        )
    _check_thrust_rank(doc, tuple(thrusters), dof)
    return Vehicle(
        name=head.string("name"),
        source=head.string("source"),
        model=VesselModel(M=M, D=model.damping("D_linear", "D_speed", definite=False, n=n)),
        thrusters=tuple(thrusters),
        path=path,
        dof=dof,
        net_buoyancy_n=net_buoyancy,
    )


def _check_thrust_rank(doc: Section, thrusters: tuple[Thruster, ...], dof: tuple[str, ...]) -> None:
    """The thrusters must produce every wrench of the DOF (thrust matrix B of rank n), or the
    allocation (service/allocation.py make_allocator) cannot be built: refused at load, naming the file."""
    from service.allocation import thrust_matrix

    n = len(dof)
    rank = int(np.linalg.matrix_rank(thrust_matrix(thrusters, dof))) if thrusters else 0
    if rank < n:
        raise doc.error("thrusters", f"{len(thrusters)} [[thrusters]] cannot produce every {'/'.join(dof)} wrench "
                        f"(thrust matrix of rank {rank}, {n} needed): a {n}-DOF vehicle needs at least {n} thrusters "
                        f"placed and angled so that they span {', '.join(dof)}")


_DAEMON_SECTIONS = {"controller", "gains", "watchdog", "reference_model", "envelope", "allocation", "rc", "status", "zenoh",
                    "realtime", "operator", "runaway"}
_CONTROLLER_KEYS = {"rate_hz", "name", "vehicle", "nav_rate_hz", "output", "clock", "nav_delay_s", "plant_gain",
                    "drag_range", "mass_range"}


def load_controller(path: str | Path) -> ControllerConfig:
    """Read and validate the [controller] rate and the [gains] of a controller file.

    The daemon's file (`load_daemon`) has more sections; they are checked there, not here.
    """
    path = Path(path)
    doc = Section(path, "", read_toml(path))
    doc.check_keys(_DAEMON_SECTIONS)
    doc.sub("controller").check_keys(_CONTROLLER_KEYS)
    return _controller_from(path, doc)


def _controller_from(path: Path, doc: Section, required: bool = False, n: int | None = None) -> ControllerConfig:
    """[controller] rate_hz, nav_delay_s, plant_gain and [gains]; the last two keys are
    required in a daemon file (`required`), optional elsewhere (no delay, gain 1).

    The gains have n entries (the vehicle's DOF); without a vehicle, n is K2's length."""
    ctl = doc.sub("controller")
    gains = _gains(doc.sub("gains"), n, required)
    delay = ctl.number("nav_delay_s", 0.0, 1.0) if required or "nav_delay_s" in ctl.table else 0.0
    plant_gain = _plant_gain(ctl) if required or "plant_gain" in ctl.table else (1.0, 1.0)
    ranges = {key: _plant_gain(ctl, key) if required or key in ctl.table else (1.0, 1.0) for key in ("drag_range", "mass_range")}
    return ControllerConfig(rate_hz=ctl.number("rate_hz", 1.0, 100_000.0), gains=gains, path=path,
                            nav_delay_s=delay, plant_gain=plant_gain, **ranges)


def _plant_gain(ctl: Section, key: str = "plant_gain") -> tuple[float, float]:
    """plant_gain = [lo, hi]: the delivered wrench is g times the commanded one, lo <= g <= hi (drag_range and
    mass_range alike: the vehicle's drag or mass over the file's)."""
    value = ctl.get(key)
    ok = (isinstance(value, list) and len(value) == 2
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value))
    if ok:
        lo, hi = float(value[0]), float(value[1])
        ok = 0.0 < lo <= 1.0 <= hi <= 10.0
    if not ok:
        raise ctl.error(key, f"must be two numbers [lo, hi] with 0 < lo <= 1 <= hi <= 10, got {value!r}")
    return lo, hi


def _gains(g: Section, n: int | None = None, required: bool = False) -> Gains:
    """[gains]: n entries per diagonal gain, n x n Dd (n = 3 or 4; None: as K2 is long), drag_at.

    drag_at is required in a daemon's file (`required`); a gains-only file without it has the paper's eq (19)."""
    g.check_keys({"K2", "K3", "D2", "D3", "Dd", "drag_at"})
    if n is None:
        k2 = g.get("K2")
        n = 4 if isinstance(k2, list) and len(k2) == 4 else 3
    dd = g.sub("Dd")
    dd.check_keys({"linear", "speed"})
    return Gains(
        K2=g.vector("K2", 0.0, lo_open=True, n=n),
        K3=g.vector("K3", 0.0, lo_open=True, n=n),
        D2=g.vector("D2", 0.0, lo_open=False, n=n),
        D3=g.vector("D3", 0.0, lo_open=False, n=n),
        Dd=dd.damping("linear", "speed", definite=True, n=n),  # eq (27) needs Dd > 0
        drag_at=choice(g, "drag_at", DRAG_AT) if required or "drag_at" in g.table else "measured",
    )


GAIN_KEYS = ("K2", "K3", "D2", "D3", "Dd_linear", "Dd_speed")


def gains_as_table(g: Gains) -> dict:
    """Gains as plain lists, keyed as a live `params` change names them."""
    return {"K2": g.K2.tolist(), "K3": g.K3.tolist(), "D2": g.D2.tolist(), "D3": g.D3.tolist(),
            "Dd_linear": g.Dd.linear.tolist(), "Dd_speed": g.Dd.speed.tolist()}


def gains_with(base: Gains, changes: dict, where: str = "params") -> Gains:
    """`base` with some gains replaced, validated exactly as a controller file's [gains]."""
    unknown = [k for k in changes if k not in GAIN_KEYS]
    if unknown:
        raise ConfigError(f"{where}: {', '.join(map(str, unknown))}: unknown gain (allowed: {', '.join(GAIN_KEYS)})")
    t = {**gains_as_table(base), **changes}
    table = {"K2": t["K2"], "K3": t["K3"], "D2": t["D2"], "D3": t["D3"],
             "Dd": {"linear": t["Dd_linear"], "speed": t["Dd_speed"]}, "drag_at": base.drag_at}  # not changed live
    return _gains(Section(Path(where), "gains", table), len(base.K2))


# ----------------------------------------------------------------------------- the daemon


@dataclass(frozen=True)
class WatchdogConfig:
    nav_timeout_s: float  # nav older than this -> FAILSAFE
    guidance_timeout_s: float  # streamed reference older than this -> HOLD
    recovery_s: float  # fresh for this long before a recovery
    failsafe_output: str  # "zero" | "hold" (hold the last command for failsafe_hold_s, then zero)
    failsafe_hold_s: float
    overrun_limit: int  # this many consecutive missed deadlines make a fault
    max_sample_age_s: float  # samples whose timestamp is older (wall clock) are rejected
    transfer_s: float  # after a transition the output blends from the last command over this time
    nav_rate_window_s: float  # the nav rate is counted over this window (vs the certificate's minimum)
    vehicle_grace_s: float  # after arming, a vehicle (MAVLink bridge) still reported disarmed or in another mode is trusted after this


@dataclass(frozen=True)
class OperatorConfig:
    """[operator]: what the vehicle does without its operator (the shore's presence token, docs/fleet.md)."""

    timeout_s: float  # without the shore this long -> on_loss; 0: not watched
    on_loss: str  # "continue" (keep the goal or path) | "hold" (station-keep where it is) | "surface" (4-DOF: depth 0 here)
    shore_timeout_s: float  # no heartbeat (phtrack/<name>/shore) this long, or its liveliness token gone: the shore is gone


OPERATOR_ON_LOSS = ("continue", "hold", "surface")


@dataclass(frozen=True)
class RunawayConfig:
    """[runaway]: the last line of defence, independent of the certificate (issue 22). While ACTIVE or HOLD, any of
    these -> FAILSAFE "runaway: ...", latched until an operator's arm, with `action` as the safe output."""

    speed_factor: float  # the vehicle faster than the envelope's v_max (heave_v_max, r_max) times this ...
    speed_s: float  # ... for this long, s
    away_m: float  # farther from the goal than the law's reference is (from the reference, when streamed) by this, not closing ...
    away_s: float  # ... for this long, s
    saturated_s: float  # saturated without a break this long, s (0: not watched)
    oscillation_fraction: float  # a DOF's velocity reversing after a peak above its envelope limit times this ...
    oscillation_count: int  # ... this many times ...
    oscillation_window_s: float  # ... within this long, s
    action: str  # "neutral" | "hold" (ArduSub ALT_HOLD, via the bridge) | "surface" (ArduSub SURFACE, via the bridge)


RUNAWAY_ACTIONS = ("neutral", "hold", "surface")


@dataclass(frozen=True)
class ReferenceModelConfig:
    omega: float
    zeta: float
    v_max: float
    a_max: float
    r_max: float  # rad/s
    r_acc_max: float  # rad/s^2
    heave_v_max: float | None = None  # m/s (4-DOF vehicles only)
    heave_a_max: float | None = None  # m/s^2 (4-DOF vehicles only)


@dataclass(frozen=True)
class AllocationConfig:
    mode: str  # "direction" | "priority"
    priority: tuple[str, ...]
    antiwindup: str  # "freeze" | "none"
    condition_after_s: float  # saturated this long before the governor slows the reference
    slow_down_s: float  # saturated, the governor takes the reference's speed limits from full to zero in this, s
    speed_up_s: float  # not saturated, it gives them back over this, s
    integral_bleed: bool  # as the reference slows, z3's gain since it last rested shrinks with the model's drag (core._bleed)


@dataclass(frozen=True)
class RcConfig:
    frame: str  # ArduSub's frame (its motor mixing): "vectored" | "vectored_6dof"
    motor_dead_zone_us: float  # motor PWM within 1500 +- this gives no thrust (T200 / SIM_Submarine: 25)
    thrust_scale: float  # the motors' thrust curve relative to the vehicle file's thruster limits
    reverse: tuple[bool, ...]  # one per DOF


@dataclass(frozen=True)
class ZenohConfig:
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    config_file: Path | None  # a Zenoh JSON5 file; when set it is used as is


@dataclass(frozen=True)
class DaemonConfig:
    path: Path
    name: str  # bus vehicle name: keys under phtrack/<name>/
    vehicle: Vehicle
    controller: ControllerConfig
    nav_rate_hz: float
    output: str  # "thrusters" | "rc" (the wrench is always published)
    clock: str  # "realtime" | "lockstep" (one tick per nav sample, on a virtual clock)
    status_rate_hz: float
    publish_reference: bool  # publish the reference each tick tracked (for recordings and plots)
    watchdog: WatchdogConfig
    reference_model: ReferenceModelConfig
    envelope: Envelope
    allocation: AllocationConfig
    rc: RcConfig
    zenoh: ZenohConfig
    realtime: RealtimeConfig
    operator: OperatorConfig
    runaway: RunawayConfig


def choice(sec: Section, key: str, allowed: tuple[str, ...]) -> str:
    value = sec.get(key)
    if value not in allowed:
        raise sec.error(key, f"must be one of {', '.join(allowed)}, got {value!r}")
    return value


def _endpoints(sec: Section, key: str) -> tuple[str, ...]:
    from service.validate import endpoint

    value = sec.get(key)
    if not isinstance(value, list) or not all(isinstance(e, str) for e in value):
        raise sec.error(key, f"must be a list of Zenoh endpoints like 'tcp/127.0.0.1:7447', got {value!r}")
    for e in value:
        problem = endpoint(e)
        if problem is not None:
            raise sec.error(key, f"{e!r} {problem}")
    return tuple(value)


def zenoh_section(path: Path, table: Any) -> ZenohConfig:
    """The [zenoh] section shared by every phtrack process."""
    z = Section(path, "zenoh", table)
    z.check_keys({"listen", "connect", "config_file"})
    cfg_file = z.table.get("config_file", "")
    if not isinstance(cfg_file, str):
        raise z.error("config_file", "must be a path string ('' for none)")
    resolved = None
    if cfg_file:
        # relative to the TOML file, as `vehicle` is: the same file whatever the current directory (systemd: /)
        resolved = (path.parent / cfg_file).resolve()
        if not resolved.is_file():
            rel = "" if Path(cfg_file).is_absolute() else f" ({cfg_file!r} is taken relative to {path.parent.resolve()}/)"
            raise z.error("config_file", f"no such file: {resolved}{rel}")
    return ZenohConfig(listen=_endpoints(z, "listen"), connect=_endpoints(z, "connect"), config_file=resolved)


def realtime_section(path: Path, doc: Section) -> RealtimeConfig:
    """The [realtime] section shared by the daemon, the plant and the bridge (service/realtime.py).

    Required, as every section of these files: how the loop is scheduled is the file's to say.
    """
    if "realtime" not in doc.table:
        raise doc.error("realtime", "missing: add a [realtime] section (policy, priority, lock_memory, cpus, "
                        "cpu_latency_us, required; see configs/controller.toml and docs/daemon.md)")
    r = Section(path, "realtime", doc.table["realtime"])
    r.check_keys({"policy", "priority", "lock_memory", "cpus", "cpu_latency_us", "required"})
    policy = choice(r, "policy", POLICIES)
    priority = r.get("priority")
    whole = isinstance(priority, int) and not isinstance(priority, bool)
    if policy == "other":
        if not whole or priority != 0:
            raise r.error("priority", f"must be 0 with policy = \"other\" (SCHED_OTHER has no static priority), got {priority!r}")
    elif not whole or not 1 <= priority <= 99:
        raise r.error("priority", f"must be a whole number in [1, 99] with policy = {policy!r}, got {priority!r}")
    flags = {}
    for key in ("lock_memory", "required"):
        flags[key] = r.get(key)
        if not isinstance(flags[key], bool):
            raise r.error(key, f"must be true or false, got {flags[key]!r}")
    cpus = r.get("cpus")
    # whether this machine has them (and lets the process use them) is checked where it runs (service/realtime.py)
    if (not isinstance(cpus, list) or len(set(map(repr, cpus))) != len(cpus)
            or not all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c < CPU_SETSIZE for c in cpus)):
        raise r.error("cpus", f"must be a list of distinct CPU numbers in [0, {CPU_SETSIZE - 1}] ([] = any CPU), got {cpus!r}")
    lat = r.get("cpu_latency_us")
    if not (isinstance(lat, int) and not isinstance(lat, bool) and (lat == -1 or 0 <= lat <= CPU_LATENCY_MAX_US)):
        raise r.error("cpu_latency_us", f"must be -1 (leave the system's) or a whole number of us in [0, {CPU_LATENCY_MAX_US}], "
                      f"got {lat!r}")
    return RealtimeConfig(policy=policy, priority=priority, lock_memory=flags["lock_memory"], cpus=tuple(cpus),
                          required=flags["required"], cpu_latency_us=lat)


_HEAVE_LIMITS = ("heave_v_max", "heave_a_max")
_DEPTH_LIMITS = ("depth_min_m", "depth_max_m")


def _heave_keys(sec: Section, keys: tuple[str, ...], four: bool) -> None:
    """4-DOF vehicles need these keys; a 3-DOF vehicle has no heave, so they would be ignored: refused."""
    for key in keys:
        if four and key not in sec.table:
            raise sec.error(key, "missing (the vehicle is 4-DOF: surge, sway, heave, yaw)")
        if not four and key in sec.table:
            raise sec.error(key, "the vehicle is 3-DOF (surge, sway, yaw): it has no heave")


def _envelope(e: Section, refm: ReferenceModelConfig, r: Section, four: bool) -> Envelope:
    """[envelope]; the reference model's limits must lie within it (it never demands more)."""
    e.check_keys({"home", "radius_m", "v_max", "a_max", "r_max_deg_s", "r_acc_max_deg_s2", *_HEAVE_LIMITS, *_DEPTH_LIMITS})
    _heave_keys(e, _HEAVE_LIMITS + _DEPTH_LIMITS, four)
    home = e.array("home", (2,))
    heave = {}
    if four:
        heave = {"heave_v_max": e.number("heave_v_max", 0.0, 10.0, lo_open=True),
                 "heave_a_max": e.number("heave_a_max", 0.0, 20.0, lo_open=True),
                 "depth_min_m": e.number("depth_min_m", 0.0, 11_000.0, lo_open=True),  # > 0: never at the surface
                 "depth_max_m": e.number("depth_max_m", 0.0, 11_000.0, lo_open=True)}
        if heave["depth_max_m"] <= heave["depth_min_m"]:
            raise e.error("depth_max_m", f"must be deeper than depth_min_m = {heave['depth_min_m']:g} m, "
                          f"got {heave['depth_max_m']:g}")
    env = Envelope(home=(float(home[0]), float(home[1])), radius_m=e.number("radius_m", 0.0, 1e6, lo_open=True),
                   v_max=e.number("v_max", 0.0, 20.0, lo_open=True), a_max=e.number("a_max", 0.0, 20.0, lo_open=True),
                   r_max=math.radians(e.number("r_max_deg_s", 0.0, 360.0, lo_open=True)),
                   r_acc_max=math.radians(e.number("r_acc_max_deg_s2", 0.0, 3600.0, lo_open=True)), **heave)
    pairs = [("v_max", refm.v_max, env.v_max, 1.0), ("a_max", refm.a_max, env.a_max, 1.0),
             ("r_max_deg_s", refm.r_max, env.r_max, math.degrees(1.0)),
             ("r_acc_max_deg_s2", refm.r_acc_max, env.r_acc_max, math.degrees(1.0))]
    if four:
        pairs += [("heave_v_max", refm.heave_v_max, env.heave_v_max, 1.0),
                  ("heave_a_max", refm.heave_a_max, env.heave_a_max, 1.0)]
    for key, mine, lim, unit in pairs:
        if mine > lim * (1.0 + 1e-12):
            raise r.error(key, f"must not exceed [envelope] {key} = {lim * unit:g} (the reference model must stay "
                          f"inside the envelope), got {mine * unit:g}")
    return env


def load_daemon(path: str | Path) -> DaemonConfig:
    """Read and validate the daemon's file (configs/controller.toml): every section is required."""
    path = Path(path)
    doc = Section(path, "", read_toml(path))
    doc.check_keys(_DAEMON_SECTIONS)
    ctl_sec = doc.sub("controller")
    ctl_sec.check_keys(_CONTROLLER_KEYS)
    for section in ("watchdog", "reference_model", "envelope", "allocation", "rc", "status", "zenoh", "operator", "runaway"):
        doc.get(section)
    vehicle_file = (path.parent / ctl_sec.string("vehicle")).resolve()
    vehicle = load_vehicle(vehicle_file)
    controller = _controller_from(path, doc, required=True, n=vehicle.n)
    name = ctl_sec.string("name")
    if not re.match(r"^[A-Za-z0-9_-]{1,64}$", name):
        raise ctl_sec.error("name", f"must be 1-64 of A-Z a-z 0-9 _ -, got {name!r}")

    w = doc.sub("watchdog")
    w.check_keys({"nav_timeout_s", "guidance_timeout_s", "recovery_s", "failsafe_output", "failsafe_hold_s",
                  "overrun_limit", "max_sample_age_s", "transfer_s", "nav_rate_window_s", "vehicle_grace_s"})
    overrun_limit = w.number("overrun_limit", 1, 100_000)
    if overrun_limit != int(overrun_limit):
        raise w.error("overrun_limit", "must be a whole number")
    watchdog = WatchdogConfig(
        nav_timeout_s=w.number("nav_timeout_s", 0.0, 10.0, lo_open=True),
        guidance_timeout_s=w.number("guidance_timeout_s", 0.0, 60.0, lo_open=True),
        recovery_s=w.number("recovery_s", 0.0, 60.0),
        failsafe_output=choice(w, "failsafe_output", ("zero", "hold")),
        failsafe_hold_s=w.number("failsafe_hold_s", 0.0, 60.0),
        overrun_limit=int(overrun_limit),
        max_sample_age_s=w.number("max_sample_age_s", 0.0, 60.0, lo_open=True),
        transfer_s=w.number("transfer_s", 0.0, 10.0),
        nav_rate_window_s=w.number("nav_rate_window_s", 0.0, 10.0, lo_open=True),
        vehicle_grace_s=w.number("vehicle_grace_s", 0.0, 30.0),
    )
    r = doc.sub("reference_model")
    r.check_keys({"omega", "zeta", "v_max", "a_max", "r_max_deg_s", "r_acc_max_deg_s2", *_HEAVE_LIMITS})
    four = vehicle.n == 4
    _heave_keys(r, _HEAVE_LIMITS, four)
    refm = ReferenceModelConfig(
        omega=r.number("omega", 0.0, 100.0, lo_open=True),
        zeta=r.number("zeta", 0.0, 10.0, lo_open=True),
        v_max=r.number("v_max", 0.0, 20.0, lo_open=True),
        a_max=r.number("a_max", 0.0, 20.0, lo_open=True),
        r_max=math.radians(r.number("r_max_deg_s", 0.0, 360.0, lo_open=True)),
        r_acc_max=math.radians(r.number("r_acc_max_deg_s2", 0.0, 3600.0, lo_open=True)),
        heave_v_max=r.number("heave_v_max", 0.0, 10.0, lo_open=True) if four else None,
        heave_a_max=r.number("heave_a_max", 0.0, 20.0, lo_open=True) if four else None,
    )
    envelope = _envelope(doc.sub("envelope"), refm, r, four)
    a = doc.sub("allocation")
    a.check_keys({"mode", "priority", "antiwindup", "condition_after_s", "slow_down_s", "speed_up_s", "integral_bleed"})
    bleed = a.get("integral_bleed")
    if not isinstance(bleed, bool):
        raise a.error("integral_bleed", f"must be true or false, got {bleed!r}")
    priority = a.get("priority")
    if (not isinstance(priority, list) or not all(isinstance(d, str) for d in priority)
            or sorted(priority) != sorted(vehicle.dof)):
        raise a.error("priority", f"must order the vehicle's DOF {', '.join(vehicle.dof)}, each once, got {priority!r}")
    alloc = AllocationConfig(mode=choice(a, "mode", ("direction", "priority")), priority=tuple(priority),
                             antiwindup=choice(a, "antiwindup", ("freeze", "none")),
                             condition_after_s=a.number("condition_after_s", 0.0, 10.0),
                             slow_down_s=a.number("slow_down_s", 0.0, 60.0, lo_open=True),
                             speed_up_s=a.number("speed_up_s", 0.0, 60.0, lo_open=True), integral_bleed=bleed)
    rc = doc.sub("rc")
    rc.check_keys({"frame", "motor_dead_zone_us", "thrust_scale", "reverse"})
    rev = rc.get("reverse")
    if not isinstance(rev, list) or len(rev) != vehicle.n or not all(isinstance(b, bool) for b in rev):
        raise rc.error("reverse", f"must be {vehicle.n} booleans (one per DOF: {', '.join(vehicle.dof)}), got {rev!r}")
    rc_cfg = RcConfig(frame=choice(rc, "frame", ("vectored", "vectored_6dof")),
                      motor_dead_zone_us=rc.number("motor_dead_zone_us", 0.0, 100.0),
                      thrust_scale=rc.number("thrust_scale", 0.05, 20.0), reverse=tuple(rev))  # type: ignore[arg-type]
    st = doc.sub("status")
    st.check_keys({"rate_hz", "publish_reference"})
    publish_reference = st.get("publish_reference")
    if not isinstance(publish_reference, bool):
        raise st.error("publish_reference", f"must be true or false, got {publish_reference!r}")
    clock = choice(ctl_sec, "clock", ("realtime", "lockstep"))
    if clock == "lockstep" and ctl_sec.number("nav_rate_hz", 1.0, 100_000.0) != controller.rate_hz:
        raise ctl_sec.error("nav_rate_hz", "must equal rate_hz with clock = \"lockstep\" (one tick per nav sample)")
    nav_rate_hz = ctl_sec.number("nav_rate_hz", 1.0, 100_000.0)
    if watchdog.nav_rate_window_s * nav_rate_hz < 5.0:
        raise w.error("nav_rate_window_s", f"must hold at least 5 nav samples at nav_rate_hz {nav_rate_hz:g} "
                      f"(>= {5.0 / nav_rate_hz:g} s), got {watchdog.nav_rate_window_s:g}")
    if not vehicle.thrusters:
        raise ConfigError(f"{vehicle_file}: thrusters: the daemon needs at least three [[thrusters]]")
    op = doc.sub("operator")
    op.check_keys({"timeout_s", "on_loss", "shore_timeout_s"})
    operator = OperatorConfig(timeout_s=op.number("timeout_s", 0.0, 86400.0), on_loss=choice(op, "on_loss", OPERATOR_ON_LOSS),
                              shore_timeout_s=op.number("shore_timeout_s", 0.3, 60.0))
    if operator.on_loss == "surface" and "heave" not in vehicle.dof:
        raise op.error("on_loss", f"\"surface\" needs a vehicle with heave; {vehicle_file} has {', '.join(vehicle.dof)} "
                       "(use continue or hold)")
    ra = doc.sub("runaway")
    ra.check_keys({"speed_factor", "speed_s", "away_m", "away_s", "saturated_s", "oscillation_fraction", "oscillation_count",
                   "oscillation_window_s", "action"})
    count = ra.number("oscillation_count", 2, 1000)
    if count != int(count):
        raise ra.error("oscillation_count", f"must be a whole number, got {count!r}")
    runaway = RunawayConfig(speed_factor=ra.number("speed_factor", 1.0, 10.0), speed_s=ra.number("speed_s", 0.0, 60.0),
                            away_m=ra.number("away_m", 0.0, 1000.0, lo_open=True), away_s=ra.number("away_s", 0.0, 60.0),
                            saturated_s=ra.number("saturated_s", 0.0, 600.0),
                            oscillation_fraction=ra.number("oscillation_fraction", 0.0, 10.0, lo_open=True),
                            oscillation_count=int(count), oscillation_window_s=ra.number("oscillation_window_s", 0.0, 600.0, lo_open=True),
                            action=choice(ra, "action", RUNAWAY_ACTIONS))
    if runaway.action != "neutral" and ctl_sec.get("output") != "rc":
        raise ra.error("action", f"{runaway.action!r} is an ArduSub mode the MAVLink bridge sets: it needs output = \"rc\" "
                       "(with thruster output the safe action is neutral)")
    if ctl_sec.get("output") == "rc":
        from service.rc_map import make_rc_map

        try:
            make_rc_map(vehicle.thrusters, rc_cfg.frame, rc_cfg.motor_dead_zone_us, rc_cfg.thrust_scale, rc_cfg.reverse,
                        vehicle.dof)
        except ValueError as e:
            raise rc.error("frame", f"does not fit the vehicle {vehicle_file}: {e}") from None
    return DaemonConfig(
        path=path,
        name=name,
        vehicle=vehicle,
        controller=controller,
        nav_rate_hz=nav_rate_hz,
        output=choice(ctl_sec, "output", ("thrusters", "rc")),
        clock=clock,
        status_rate_hz=st.number("rate_hz", 0.1, 100.0),
        publish_reference=publish_reference,
        watchdog=watchdog,
        reference_model=refm,
        envelope=envelope,
        allocation=alloc,
        rc=rc_cfg,
        zenoh=zenoh_section(path, doc.get("zenoh")),
        realtime=realtime_section(path, doc),
        operator=operator,
        runaway=runaway,
    )
