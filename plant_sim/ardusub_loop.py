"""The whole ArduSub chain in one process, no bus: the controller's tick -> RC PWM -> ArduSub's MANUAL mixing
and thrust curve -> the thrusters' lag -> the plant's rigid body -> nav back, late and at the telemetry rate.

What `phtrack controller` + `phtrack bridge` + `phtrack sim --mavlink` do on the bus, as one deterministic
loop that runs ~20x faster than real time, so a test can fly a vehicle through hundreds of gotos (issue 22's
runaway, its property test). Each part is the one that runs: `service.core.tick` with the daemon's own
configuration, the face's MANUAL mixing and curve (`plant_sim.ardusub_face`: norm_input, motor_outputs,
vertical_outputs, motor_pwm, thruster_forces), and the plant's `plant_sim.sim.step`. The bridge is modelled
by what it does to timing: it forwards the newest RC PWM at its command rate (50 Hz shipped) and nav at its
telemetry rate (50 Hz), the face's nav SIM_NAV_DELAY_MS (35 ms) old. Not modelled: MAVLink losses, the
bridge's arming and mode logic (the vehicle is armed in MANUAL throughout), ArduSub's failsafes.

Like `closed_loop`, this composes the controller and the plant; neither imports the other.
"""

from __future__ import annotations

import collections
import math
import random
from dataclasses import dataclass, field

import numpy as np

from plant_sim.ardusub_face import (frame_for, motor_outputs, motor_pwm, norm_input, output_signs, thruster_forces,
                                    throttle_bidirectional, vertical_outputs)
from plant_sim.disturbance import DisturbanceConfig
from plant_sim.config import SimConfig
from plant_sim.dynamics import Surface, plant_params
from plant_sim.sim import initial, step, truth
from plant_sim.thrusters import thruster_model
from service import bus, modes
from service.config import DaemonConfig, Vehicle
from service.core import Inputs, initial_state, make_core_config, tick
from service.rc_channels import CH_FORWARD, CH_LATERAL, CH_ROLL, CH_PITCH, CH_THROTTLE, CH_YAW, NEUTRAL
from service.watchdog import Freshness, RateWindow


@dataclass(frozen=True)
class Chain:
    """The parts between the controller and the vehicle, and how the vehicle differs from its file."""

    nav_hz: float = 50.0  # Hz, the bridge's telemetry (ATTITUDE + LOCAL_POSITION_NED)
    nav_delay_s: float = 0.035  # s, the age of that state (the face's SIM_NAV_DELAY_MS)
    rc_hz: float = 50.0  # Hz, the bridge's RC override rate (command_rate_hz)
    step_hz: float = 1000.0  # Hz, the plant's RK4 step
    thruster_tau_s: float = 0.02  # s, each thruster's first-order lag
    mass_scale: float = 1.0  # the vehicle's M and D over its file's (plant_sim.dynamics.plant_params)
    damping_scale: float = 1.0
    thrust_scale: float = 1.0  # every thruster's force over what the file's curve gives
    surface: Surface | None = None  # the water's surface at D = 0 (4 DOF; plant_sim.dynamics.Surface), None: water everywhere
    current: tuple[float, ...] | None = None  # earth-fixed force (N, N, (N,) N m) from t = 0; None: still water
    min_nav_rate_hz: float = 0.0  # the certificate's minimum nav rate the watchdog holds the stream to (0: unchecked)


@dataclass
class Flight:
    """One run's record, one row per controller tick."""

    t: np.ndarray  # s
    x: np.ndarray  # the vehicle's true (eta, nu) per tick, 2n columns, heading wrapped
    tau_c: np.ndarray  # the law's demand, n columns
    saturated: np.ndarray  # bool: any DOF saturated
    modes: list[str]
    reasons: list[str]
    transitions: list[modes.Transition] = field(default_factory=list)

    @property
    def n(self) -> int:
        return self.tau_c.shape[1]

    def first(self, mode: str) -> float | None:
        """The time the controller first entered `mode`, or None."""
        for tr in self.transitions:
            if tr.new == mode:
                return tr.t
        return None


def chain_for(sim: SimConfig, **changes) -> Chain:
    """The chain of a plant file behind the face: its thruster lag, scales, surface and the face's nav delay (and `changes`)."""
    from plant_sim.ardusub_face import parse_params

    base = dict(thruster_tau_s=sim.thruster_tau_s, mass_scale=sim.mass_scale, damping_scale=sim.damping_scale,
                thrust_scale=sim.thrust_scale, surface=sim.surface,
                nav_delay_s=parse_params(sim.face_params)["SIM_NAV_DELAY_MS"] / 1000.0)  # the face's, as the file sets it
    return Chain(**{**base, **changes})


def _goal(eta, seq: int, t: float, speed: float | None = None) -> bus.Goal:
    return bus.Goal(bus.Envelope("chain", seq, t), tuple(float(a) for a in eta), speed)


def fly(cfg: DaemonConfig, vehicle: Vehicle, chain: Chain, start, setpoints, t_end: float,
        stop=None, seed: int = 1) -> Flight:
    """Arm at t = 0 and fly `setpoints` ((t, eta) goals, or (t, bus.Path/bus.Goal)) until t_end.

    cfg: the controller's daemon file (rc output: its [rc] map is what the bridge sends); vehicle: the plant's
    truth (its thrusters in ArduSub's motor order, as the face needs); start: (N, E, (D,) psi deg) as a sim file's.
    stop(t, x, mode): True ends the run early. Deterministic.
    """
    if cfg.output != "rc":
        raise ValueError(f"{cfg.path}: the ArduSub chain needs output = \"rc\"")
    core = make_core_config(cfg, min_nav_rate_hz=chain.min_nav_rate_hz)
    n = vehicle.n
    if cfg.vehicle.n != n:
        raise ValueError(f"the controller has {cfg.vehicle.n} DOF, the vehicle {n}")
    pp = plant_params(vehicle, chain.mass_scale, chain.damping_scale, chain.surface)
    tm = thruster_model(vehicle.thrusters, chain.thruster_tau_s, n, chain.thrust_scale)  # as the plant process does
    frame = frame_for(vehicle.thrusters)
    signs = output_signs(vehicle.thrusters, frame)
    zero = (0.0,) * n
    dist = DisturbanceConfig(current=tuple(chain.current or zero), t_on=0.0, slow_amplitude=zero,
                             slow_period_s=60.0, wave_std=zero, wave_tau_s=1.0)
    rng = random.Random(seed)
    eta0 = (*start[:-1], math.radians(start[-1]))
    sim = initial(tuple(float(a) for a in eta0), len(vehicle.thrusters))
    h = 1.0 / chain.step_hz
    per_tick = max(1, round(chain.step_hz / cfg.controller.rate_hz))
    per_nav = max(1, round(chain.step_hz / chain.nav_hz))
    per_rc = max(1, round(chain.step_hz / chain.rc_hz))
    lag = round(chain.nav_delay_s * chain.step_hz)
    history = collections.deque([sim.x], maxlen=lag + 1)

    state = initial_state(core)
    nav = None
    fresh = Freshness()
    rate = RateWindow.over(cfg.watchdog.nav_rate_window_s)
    queue = sorted(((float(t), sp) for t, sp in setpoints), key=lambda p: p[0])
    sp, sp_rx, seq = None, -math.inf, 0
    pwm = None  # the newest RC the daemon put out
    targets = (0.0,) * len(vehicle.thrusters)
    rows_t, rows_x, rows_tau, rows_sat, rows_mode, rows_reason, transitions = [], [], [], [], [], [], []
    k, requests = 0, ((1, "arm"),)
    steps = round(t_end * chain.step_hz)
    while k <= steps:
        t = k * h
        if k % per_nav == 0:  # the bridge's nav: the state of nav_delay_s ago
            eta, nu = truth(history[0])
            seq += 1
            nav = bus.Nav(bus.Envelope("chain", seq, t), eta, nu)
            fresh = fresh.received(t, cfg.watchdog.nav_timeout_s)
            rate = rate.received(t)
        if k % per_tick == 0:
            while queue and queue[0][0] <= t + 1e-12:
                _, item = queue.pop(0)
                seq += 1
                if isinstance(item, (bus.Goal, bus.Path)):
                    sp = type(item)(bus.Envelope("chain", seq, t), *[getattr(item, f) for f in ("points" if isinstance(item, bus.Path) else "eta", "speed")])
                else:
                    sp = _goal(item, seq, t)
                sp_rx = t
            inp = Inputs(t, nav, fresh, sp, sp_rx, Freshness(), requests, False, rate.rate(t), None, None, 1)
            requests = ()
            state, out = tick(state, inp, core)
            transitions.extend(out.transitions)
            pwm = out.pwm
            rows_t.append(t)
            rows_x.append(truth(sim.x)[0] + truth(sim.x)[1])
            rows_tau.append(out.tau_c)
            rows_sat.append(any(out.alloc.saturated))
            rows_mode.append(state.mode)
            rows_reason.append(state.reason)
            if stop is not None and stop(t, sim.x, state.mode):
                break
        if k % per_rc == 0 and pwm is not None:  # the bridge's override, ArduSub's MANUAL mixing and the curve
            targets = face_forces(pwm, vehicle, frame, signs)
        sim, _ = step(sim, targets, h, pp, tm, dist, rng)
        history.append(sim.x)
        k += 1
    return Flight(np.array(rows_t), np.array(rows_x), np.array(rows_tau), np.array(rows_sat), rows_mode, rows_reason,
                  transitions)


def face_forces(pwm, vehicle: Vehicle, frame: str, signs) -> tuple[float, ...]:
    """Per-thruster force (N) for 8 RC channels in MANUAL: norm_input -> the frame's mixing -> motor PWM -> curve."""
    yaw, fwd, lat = (norm_input(pwm[c]) for c in (CH_YAW, CH_FORWARD, CH_LATERAL))
    thr = throttle_bidirectional(pwm[CH_THROTTLE])
    roll, pitch = norm_input(pwm[CH_ROLL]), norm_input(pwm[CH_PITCH])
    outputs = motor_outputs(yaw, fwd, lat, frame, thr) + vertical_outputs(thr, roll, pitch, frame)
    motors = [motor_pwm(o) for o in outputs]
    return thruster_forces(motors[:len(vehicle.thrusters)], vehicle.thrusters, signs)


NEUTRAL_PWM = (NEUTRAL,) * 8
