"""Loading and validating the plant's file (configs/sim.toml); errors name file, key and range."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from plant_sim.disturbance import DisturbanceConfig
from service.config import Section, Vehicle, choice, ZenohConfig, load_vehicle, read_toml, zenoh_section


@dataclass(frozen=True)
class NavConfig:
    rate_hz: float
    latency_s: float
    position_std_m: float
    heading_std_rad: float
    velocity_std: float
    yaw_rate_std: float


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
    start: tuple[float, float, float]  # N, E, psi (rad)
    nav: NavConfig
    disturbance: DisturbanceConfig
    zenoh: ZenohConfig


def load_sim(path: str | Path) -> SimConfig:
    path = Path(path)
    doc = Section(path, "", read_toml(path))
    doc.check_keys({"sim", "nav", "disturbance", "zenoh"})
    s = doc.sub("sim")
    s.check_keys({"name", "vehicle", "step_hz", "command", "command_timeout_s", "thruster_tau_s", "mass_scale",
                  "damping_scale", "seed", "start"})
    command = choice(s, "command", ("wrench", "thrusters"))
    seed = s.number("seed", 0, 2**31)
    if seed != int(seed):
        raise s.error("seed", "must be a whole number")
    start = s.array("start", (3,))
    n = doc.sub("nav")
    n.check_keys({"rate_hz", "latency_s", "position_std_m", "heading_std_deg", "velocity_std_m_s", "yaw_rate_std_deg_s"})
    d = doc.sub("disturbance")
    d.check_keys({"current", "current_on_s", "slow_amplitude", "slow_period_s", "wave_std", "wave_tau_s"})
    step_hz = s.number("step_hz", 100.0, 100_000.0)
    nav_rate = n.number("rate_hz", 1.0, 100_000.0)
    if nav_rate > step_hz:
        raise n.error("rate_hz", f"must not exceed [sim] step_hz ({step_hz:g})")
    wave_std = d.array("wave_std", (3,))
    if (wave_std < 0).any():
        raise d.error("wave_std", "every entry must be in [0, inf)")
    return SimConfig(
        path=path,
        name=s.string("name"),
        vehicle=load_vehicle((path.parent / s.string("vehicle")).resolve()),
        step_hz=step_hz,
        command=command,
        command_timeout_s=s.number("command_timeout_s", 0.0, 10.0, lo_open=True),
        thruster_tau_s=s.number("thruster_tau_s", 0.0, 10.0),
        mass_scale=s.number("mass_scale", 0.1, 10.0),
        damping_scale=s.number("damping_scale", 0.1, 10.0),
        seed=int(seed),
        start=(float(start[0]), float(start[1]), math.radians(float(start[2]))),
        nav=NavConfig(
            rate_hz=nav_rate,
            latency_s=n.number("latency_s", 0.0, 10.0),
            position_std_m=n.number("position_std_m", 0.0, 100.0),
            heading_std_rad=math.radians(n.number("heading_std_deg", 0.0, 180.0)),
            velocity_std=n.number("velocity_std_m_s", 0.0, 10.0),
            yaw_rate_std=math.radians(n.number("yaw_rate_std_deg_s", 0.0, 360.0)),
        ),
        disturbance=DisturbanceConfig(
            current=tuple(float(x) for x in d.array("current", (3,))),  # type: ignore[arg-type]
            t_on=d.number("current_on_s", 0.0, 1e6),
            slow_amplitude=tuple(float(x) for x in d.array("slow_amplitude", (3,))),  # type: ignore[arg-type]
            slow_period_s=d.number("slow_period_s", 0.0, 1e6),
            wave_std=tuple(float(x) for x in wave_std),  # type: ignore[arg-type]
            wave_tau_s=d.number("wave_tau_s", 0.0, 1e3),
        ),
        zenoh=zenoh_section(path, doc.get("zenoh")),
    )
