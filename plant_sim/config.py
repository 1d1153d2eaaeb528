"""Loading and validating the plant's file (configs/sim.toml); errors name file, key and range.

The DOF come from the vehicle file: every vector (start, current, slow_amplitude,
wave_std) has one entry per DOF, heading last. A 4-DOF plant's [nav] also states the
depth and heave-rate noise (`depth_std_m`, `heave_velocity_std_m_s`); a 3-DOF file must
not (it has no heave).

Optional [sim] keys (a file without them runs as before): `thrust_scale` (1.0: every thruster
delivers that many times its commanded force), and, 4 DOF only, `surface` (false: water
everywhere; true: the surface at D = 0 as ArduSub SITL's SIM_Submarine has it,
plant_sim/dynamics.py `Surface`) with `hull_height_m` and `weight_in_air_n`, which it needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from plant_sim.disturbance import DisturbanceConfig
from plant_sim.dynamics import Surface
from service.config import Section, Vehicle, choice, ZenohConfig, load_vehicle, read_toml, realtime_section, zenoh_section
from service.realtime import RealtimeConfig


@dataclass(frozen=True)
class NavConfig:
    rate_hz: float
    latency_s: float
    position_std_m: float
    heading_std_rad: float
    velocity_std: float
    yaw_rate_std: float
    depth_std_m: float = 0.0  # 4 DOF only
    heave_velocity_std: float = 0.0  # 4 DOF only, m/s


@dataclass(frozen=True)
class SimConfig:
    path: Path
    name: str
    vehicle: Vehicle
    step_hz: float
    command: str  # "wrench" | "thrusters"
    command_timeout_s: float
    thruster_tau_s: float
    mass_scale: float
    damping_scale: float
    seed: int
    start: tuple[float, ...]  # N, E, (D,) psi (rad)
    nav: NavConfig
    disturbance: DisturbanceConfig
    zenoh: ZenohConfig
    realtime: RealtimeConfig  # the step thread's scheduling (real time only; lockstep has no clock)
    thrust_scale: float = 1.0  # delivered / commanded force of every thruster ([sim] thrust_scale)
    surface: Surface | None = None  # the water's surface at D = 0 (4 DOF, [sim] surface = true), else none
    face_params: tuple[str, ...] = ()  # [face] params: the ArduSub face's NAME=VALUE defaults for this vehicle (--param overrides)


def load_sim(path: str | Path) -> SimConfig:
    path = Path(path)
    doc = Section(path, "", read_toml(path))
    doc.check_keys({"sim", "nav", "disturbance", "zenoh", "realtime", "face"})
    s = doc.sub("sim")
    s.check_keys({"name", "vehicle", "step_hz", "command", "command_timeout_s", "thruster_tau_s", "mass_scale",
                  "damping_scale", "seed", "start", *OPTIONAL_SIM_KEYS})
    command = choice(s, "command", ("wrench", "thrusters"))
    seed = s.number("seed", 0, 2**31)
    if seed != int(seed):
        raise s.error("seed", "must be a whole number")
    vehicle = load_vehicle((path.parent / s.string("vehicle")).resolve())
    ndof = vehicle.n
    heave = ndof == 4
    layout = "[N, E, D, psi_deg]" if heave else "[N, E, psi_deg]"
    if not isinstance(s.get("start"), list) or len(s.get("start")) != ndof:
        raise s.error("start", f"must be {layout} for the {ndof}-DOF vehicle {vehicle.name}, got {s.get('start')!r}")
    start = s.array("start", (ndof,))
    surface = _surface(s, vehicle)
    n = doc.sub("nav")
    nav_keys = {"rate_hz", "latency_s", "position_std_m", "heading_std_deg", "velocity_std_m_s", "yaw_rate_std_deg_s"}
    heave_keys = {"depth_std_m", "heave_velocity_std_m_s"}
    if not heave:
        for key in heave_keys & set(n.table):
            raise n.error(key, f"only for a 4-DOF vehicle ({vehicle.name} has {', '.join(vehicle.dof)})")
    n.check_keys(nav_keys | heave_keys if heave else nav_keys)
    d = doc.sub("disturbance")
    d.check_keys({"current", "current_on_s", "slow_amplitude", "slow_period_s", "wave_std", "wave_tau_s"})
    step_hz = s.number("step_hz", 100.0, 100_000.0)
    nav_rate = n.number("rate_hz", 1.0, 100_000.0)
    if nav_rate > step_hz:
        raise n.error("rate_hz", f"must not exceed [sim] step_hz ({step_hz:g})")
    what = "N, N, N, N m (N, E, D, yaw)" if heave else "N, N, N m (N, E, yaw)"

    def dvec(key: str):
        value = d.get(key)
        if not isinstance(value, list) or len(value) != ndof:
            raise d.error(key, f"must be {ndof} numbers, {what}, for the {ndof}-DOF vehicle {vehicle.name}, got {value!r}")
        return d.array(key, (ndof,))

    wave_std = dvec("wave_std")
    if (wave_std < 0).any():
        raise d.error("wave_std", "every entry must be in [0, inf)")
    return SimConfig(
        path=path,
        name=s.string("name"),
        vehicle=vehicle,
        step_hz=step_hz,
        command=command,
        command_timeout_s=s.number("command_timeout_s", 0.0, 10.0, lo_open=True),
        thruster_tau_s=s.number("thruster_tau_s", 0.0, 10.0),
        mass_scale=s.number("mass_scale", 0.1, 10.0),
        damping_scale=s.number("damping_scale", 0.1, 10.0),
        seed=int(seed),
        start=(*(float(a) for a in start[:-1]), math.radians(float(start[-1]))),
        nav=NavConfig(
            rate_hz=nav_rate,
            latency_s=n.number("latency_s", 0.0, 10.0),
            position_std_m=n.number("position_std_m", 0.0, 100.0),
            heading_std_rad=math.radians(n.number("heading_std_deg", 0.0, 180.0)),
            velocity_std=n.number("velocity_std_m_s", 0.0, 10.0),
            yaw_rate_std=math.radians(n.number("yaw_rate_std_deg_s", 0.0, 360.0)),
            depth_std_m=n.number("depth_std_m", 0.0, 100.0) if heave else 0.0,
            heave_velocity_std=n.number("heave_velocity_std_m_s", 0.0, 10.0) if heave else 0.0,
        ),
        disturbance=DisturbanceConfig(
            current=tuple(float(x) for x in dvec("current")),
            t_on=d.number("current_on_s", 0.0, 1e6),
            slow_amplitude=tuple(float(x) for x in dvec("slow_amplitude")),
            slow_period_s=d.number("slow_period_s", 0.0, 1e6),
            wave_std=tuple(float(x) for x in wave_std),
            wave_tau_s=d.number("wave_tau_s", 0.0, 1e3),
        ),
        zenoh=zenoh_section(path, doc.get("zenoh")),
        realtime=realtime_section(path, doc),
        thrust_scale=s.number("thrust_scale", *THRUST_SCALE_RANGE) if "thrust_scale" in s.table else 1.0,
        surface=surface,
        face_params=_face_params(doc),
    )


def _face_params(doc: Section) -> tuple[str, ...]:
    """Optional [face] params = ["NAME=VALUE", ...]: what `phtrack sim --mavlink` starts its ArduSub face with for this
    vehicle (ArduSub SITL's: its EKF's lag, not a BlueROV2's), each checked as --param checks it; --param overrides."""
    if "face" not in doc.table:
        return ()
    f = doc.sub("face")
    f.check_keys({"params"})
    items = f.get("params")
    if not isinstance(items, list) or not all(isinstance(i, str) for i in items):
        raise f.error("params", f'must be a list of "NAME=VALUE" strings, got {items!r}')
    from plant_sim.ardusub_face import parse_params  # the face's own names and ranges

    try:
        parse_params(items)
    except ValueError as e:
        raise f.error("params", str(e).replace("--param ", "")) from None
    return tuple(items)


OPTIONAL_SIM_KEYS = ("thrust_scale", "surface", "hull_height_m", "weight_in_air_n")
# a thrust curve off by this much either way is a test of robustness, not a vehicle file (issue 22 flies 0.5x-4x)
THRUST_SCALE_RANGE = (0.1, 10.0)
HULL_HEIGHT_RANGE_M = (0.0, 10.0)  # open below: a hull has a height
WEIGHT_IN_AIR_RANGE_N = (0.0, 1e6)  # open below: out of the water the vehicle falls


def _surface(s: Section, vehicle: Vehicle) -> Surface | None:
    """[sim] surface (default false) and, with it, hull_height_m and weight_in_air_n: both needed by a surface,
    validated when present either way (so a file can keep them and turn the surface off)."""
    value = s.table.get("surface", False)
    if not isinstance(value, bool):
        raise s.error("surface", f"must be true or false, got {value!r}")
    if value and vehicle.n != 4:
        raise s.error("surface", f"only for a 4-DOF vehicle: the surface acts along D ({vehicle.name} has "
                      f"{', '.join(vehicle.dof)})")
    got = {}
    for key, (lo, hi), what in (("hull_height_m", HULL_HEIGHT_RANGE_M, "the hull's height, m"),
                                ("weight_in_air_n", WEIGHT_IN_AIR_RANGE_N, "the vehicle's weight out of the water, N")):
        if key in s.table:
            got[key] = s.number(key, lo, hi, lo_open=True)
        elif value:
            raise s.error(key, f"missing: surface = true needs it ({what}, in ({lo:g}, {hi:g}])")
    return Surface(height_m=got["hull_height_m"], weight_n=got["weight_in_air_n"]) if value else None
