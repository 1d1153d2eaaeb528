"""Never a runaway (issue 22): the reference cannot run away, and the runaway monitor is the last line of defence.

On the whole ArduSub chain in one process (plant_sim.ardusub_loop: the daemon's own tick, the face's MANUAL mixing
and thrust curve, the plant), with ArduSub SITL's own vehicle (configs/vehicles/ardusub_sitl_4dof.toml): the shipped
BlueROV2 gains with the paper's drag term ran 256 m past a 10 m goal on a real SITL. Pure: no bus, no process.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from plant_sim.ardusub_loop import Chain, chain_for, fly
from plant_sim.config import load_sim
from service import modes
from service.bus import Envelope, Nav
from service.config import load_daemon
from service.core import Inputs, initial_state, make_core_config, tick
from service.watchdog import Freshness

from conftest import ROOT

BLUEROV2 = ROOT / "configs" / "controller.bluerov2_4dof.toml"
SITL_SIM = ROOT / "configs" / "sim.ardusub_sitl_4dof.toml"
BLUEROV2_SIM = ROOT / "configs" / "sim.bluerov2_4dof.toml"
DIAGONAL = (7.07, 7.07, 10.0, math.radians(90.0))  # issue 22's goto 7.07 7.07 90 at 10 m


@pytest.fixture(scope="module")
def bluerov2():
    return load_daemon(BLUEROV2)


@pytest.fixture(scope="module")
def sitl():
    return load_sim(SITL_SIM)


def _with(cfg, drag_at: str | None = None, runaway: bool = True):
    """The controller file with another drag term, or without the runaway monitor."""
    ctl = cfg.controller
    if drag_at is not None:
        ctl = dataclasses.replace(ctl, gains=dataclasses.replace(ctl.gains, drag_at=drag_at))
    return dataclasses.replace(cfg, controller=ctl, runaway=cfg.runaway if runaway else None)


def _speed(f) -> np.ndarray:
    return np.hypot(f.x[:, 4], f.x[:, 5])


def _dist(f, goal) -> np.ndarray:
    return np.sqrt((f.x[:, 0] - goal[0]) ** 2 + (f.x[:, 1] - goal[1]) ** 2 + (f.x[:, 2] - goal[2]) ** 2)


def test_the_papers_drag_term_runs_wild_on_the_sitl_vehicle_without_the_monitor(bluerov2, sitl):
    """What issue 22 found: the BlueROV2 file's drag (141 u|u|) on a vehicle with 48 u|u| (in 10.5 kg): the measured
    drag term pushes along the motion above ~1 m/s. With the old anti-windup (the reference put at the vehicle) that
    was a steady run at 1.7 m/s, 254 m past the goal on the real SITL (the face at c434801: 1.71 m/s, 93 m out after
    60 s). With the governor it is no longer a latch, but still wild: near 2 m/s (the envelope's 1 m/s), saturated a
    quarter of the time and metres off the goal 10 s after the goto, with the face's 10 ms nav delay (0.7 m off after
    40 s at 35 ms)."""
    f = fly(_with(bluerov2, "measured", runaway=False), sitl.vehicle, chain_for(sitl, step_hz=500.0), (0, 0, 10, 0),
            [(1.0, DIAGONAL)], 20.0)
    assert _speed(f).max() > 1.5 and f.saturated.mean() > 0.2
    assert _dist(f, DIAGONAL)[f.t > 10.0].max() > 2.0 and {m for t, m in zip(f.t, f.modes) if t > 1.5} == {modes.ACTIVE}


def test_the_monitor_stops_it_within_3_s(bluerov2, sitl):
    f = fly(_with(bluerov2, "measured"), sitl.vehicle, chain_for(sitl, step_hz=500.0), (0, 0, 10, 0),
            [(1.0, DIAGONAL)], 12.0)
    t = f.first(modes.FAILSAFE)
    assert t is not None and t - 1.0 < 3.0, t
    assert f.reasons[-1].startswith("runaway: speed"), f.reasons[-1]
    assert _speed(f)[-1] < 0.2  # neutral: the vehicle's own drag stopped it
    assert f.modes[-1] == modes.FAILSAFE  # latched: nav is fine, yet it does not recover by itself


def test_with_the_drag_term_at_the_reference_it_arrives(bluerov2, sitl):
    f = fly(_with(bluerov2, "reference"), sitl.vehicle, chain_for(sitl, step_hz=500.0), (0, 0, 10, 0),
            [(1.0, DIAGONAL)], 30.0)
    assert f.first(modes.FAILSAFE) is None
    d = _dist(f, DIAGONAL)
    assert d[-1] < 0.05 and abs(math.remainder(f.x[-1, 3] - DIAGONAL[3], 2 * math.pi)) < math.radians(1.0)
    path = np.sum(np.hypot(np.diff(f.x[:, 0]), np.diff(f.x[:, 1])))
    assert path < 1.2 * math.hypot(DIAGONAL[0], DIAGONAL[1]), path


def test_an_operators_arm_takes_a_runaway_back(bluerov2, sitl):
    """Latched until an arm: then HOLD where it is, z3 from zero."""
    cfg = _with(bluerov2, "measured")
    f = fly(cfg, sitl.vehicle, chain_for(sitl, step_hz=500.0), (0, 0, 10, 0), [(1.0, DIAGONAL)], 6.0)
    assert f.modes[-1] == modes.FAILSAFE
    core = make_core_config(cfg)
    s = dataclasses.replace(initial_state(core), mode=modes.FAILSAFE, reason="runaway: test", runaway=True,
                            safe_action="neutral", z3=(1.0, 2.0, 3.0, 0.1))
    nav = Nav(Envelope("t", 1, 10.0), (3.0, 4.0, 10.0, 0.5), (0.0,) * 4)
    inp = Inputs(10.0, nav, Freshness(10.0, 5.0), None, 0.0, Freshness(), ((1, "arm"),), False, 50.0, None, None, 1)
    s, out = tick(s, inp, core)
    assert s.mode == modes.HOLD and out.replies[0][1] and s.z3 == (0.0,) * 4 and not s.runaway
    assert s.goal == nav.eta
    inp = Inputs(10.005, nav, Freshness(10.0, 5.0), None, 0.0, Freshness(), (), False, 50.0, None, None, 1)
    s2, _ = tick(dataclasses.replace(s, mode=modes.FAILSAFE, reason="runaway: test", runaway=True), inp, core)
    assert s2.mode == modes.FAILSAFE, "without an arm it stays"


# ----------------------------------------------------------------------------- the property test
# Random cases from a fixed seed, flown two at a time (one per core): each flight is deterministic, so where it runs
# changes nothing, and a failure names its case.

_CACHE: dict = {}


def _load(path):
    if path not in _CACHE:
        _CACHE[path] = load_daemon(path) if "[controller]" in path.read_text() else load_sim(path)
    return _CACHE[path]


def _settled_or_safe(goal):
    """A stop condition: FAILSAFE for 3 s, or within 2 cm and 1 cm/s of the goal for 3 s."""
    state = {"since": None}

    def stop(t, x, mode):
        done = mode == modes.FAILSAFE or (math.dist(x[:3], goal[:3]) < 0.02 and math.hypot(*x[4:7]) < 0.01)
        if not done:
            state["since"] = None
            return False
        state["since"] = t if state["since"] is None else state["since"]
        return t - state["since"] >= 3.0
    return stop


def fly_case(case) -> dict:
    """One flight: (controller, sim, start, setpoints, t_end, chain changes) -> what the judges need."""
    controller, sim_path, start, setpoints, t_end, changes = case
    cfg, sim = _load(controller), _load(sim_path)
    f = fly(cfg, sim.vehicle, chain_for(sim, step_hz=500.0, **changes), start, setpoints, t_end,
            stop=_settled_or_safe(setpoints[-1][1]))
    return {"t": f.t, "x": f.x, "modes": f.modes, "reasons": f.reasons, "saturated": f.saturated,
            "failsafe_t": f.first(modes.FAILSAFE), "case": case}


def fly_all(cases) -> list[dict]:
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(2) as pool:  # spawn: no fork of a process with Zenoh threads
        return pool.map(fly_case, cases, chunksize=1)


def _random_cases(n: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        goal = (rng.uniform(-12, 12), rng.uniform(-12, 12), rng.uniform(2.0, 14.0), math.radians(rng.uniform(-180, 180)))
        gain = math.exp(rng.uniform(math.log(0.25), math.log(8.0)))  # delivered / commanded: the thrusters' scale
        mass, drag = math.exp(rng.uniform(math.log(0.5), math.log(2.0))), rng.uniform(0.1, 3.0)
        start = (0.0, 0.0, 8.0, rng.uniform(-180, 180))
        cases.append((BLUEROV2, BLUEROV2_SIM, start, [(0.5, goal)], 60.0,
                      {"mass_scale": mass, "damping_scale": drag, "thrust_scale": gain, "thruster_tau_s": 0.02}))
    return cases


@pytest.mark.slow  # 16 flights, ~30 s on two cores
def test_the_distance_to_the_goal_eventually_decreases_or_the_daemon_failed_safe():
    """Random goals (translation and heading change together, any direction), a plant gain of 0.25x-8x (every
    thruster's force and limit that many times the file's: down to a quarter), mass 0.5x-2x and drag 0.1x-3x of the
    file's, with the shipped BlueROV2 gains: each run ends at the goal, or still closing on it, or with the daemon in
    FAILSAFE (a runaway). Never going away while ACTIVE."""
    bad = []
    for r in fly_all(_random_cases(16, seed=22)):
        why = _judge(r)
        if why:
            bad.append((why, r["case"][2:]))
    assert not bad, bad


def _judge(r) -> str | None:
    """Why a flight is neither arriving nor safe, or None."""
    goal = r["case"][3][-1][1]
    t, x = r["t"], r["x"]
    d = np.sqrt((x[:, 0] - goal[0]) ** 2 + (x[:, 1] - goal[1]) ** 2 + (x[:, 2] - goal[2]) ** 2)
    if r["modes"][-1] == modes.FAILSAFE:
        return None if r["reasons"][-1].startswith("runaway") else f"FAILSAFE {r['reasons'][-1]}"
    if r["modes"][-1] != modes.ACTIVE:
        return f"{r['modes'][-1]} {r['reasons'][-1]}"
    if d[-1] < 0.05:
        return None
    last, before = d[t > t[-1] - 5.0], d[(t > t[-1] - 10.0) & (t <= t[-1] - 5.0)]
    return None if last.max() < before.min() else f"ACTIVE, not closing: {d[-1]:.3f} m, last 5 s max {last.max():.3f}"


# ----------------------------------------------------------------------------- issue 22's manoeuvres
# On ArduSub SITL's vehicle (with the gains shipped for it) and on the BlueROV2 file's vehicle made heavier, lighter,
# draggier, slicker, weaker and stronger (with the BlueROV2 gains): 10 m gotos in 8 directions, each with a 90 degree
# heading change, the L-path of the issue, a dive from the surface to 10 m. Each arrives (no overshoot over 5 cm, a
# path under 1.2x the straight line) or fails safe within 3 s of going wrong; none keeps going.

SITL_CONTROLLER = ROOT / "configs" / "controller.ardusub_sitl_4dof.toml"
VEHICLES = {
    "sitl": (SITL_CONTROLLER if SITL_CONTROLLER.exists() else BLUEROV2, SITL_SIM, {}),
    "mass 0.5x": (BLUEROV2, BLUEROV2_SIM, {"mass_scale": 0.5}),
    "mass 2x": (BLUEROV2, BLUEROV2_SIM, {"mass_scale": 2.0}),
    "drag 0.15x": (BLUEROV2, BLUEROV2_SIM, {"damping_scale": 0.15}),
    "drag 3x": (BLUEROV2, BLUEROV2_SIM, {"damping_scale": 3.0}),
    "thrust 0.5x": (BLUEROV2, BLUEROV2_SIM, {"thrust_scale": 0.5}),
    "thrust 2x": (BLUEROV2, BLUEROV2_SIM, {"thrust_scale": 2.0}),
    "thrust 4x": (BLUEROV2, BLUEROV2_SIM, {"thrust_scale": 4.0}),
}
L_LEG2_T = 30.0  # s: the L-path's second goto, after the first has arrived (ArduSub GUIDED: 13.3 s)


def _manoeuvres(controller, sim, changes, directions: int = 8) -> list:
    """(case, kind): the gotos (8 directions, or the first 4: on a vehicle symmetric front-back and side-side the other
    four mirror them, the same figures to the digit), the L-path, the dive; cases as fly_case takes them."""
    out = []
    for k in range(directions):
        a = k * math.pi / 4
        goal = (10.0 * math.cos(a), 10.0 * math.sin(a), 10.0, math.radians(90.0))
        out.append(((controller, sim, (0.0, 0.0, 10.0, 0.0), [(0.5, goal)], 45.0, changes), f"goto {math.degrees(a):.0f} deg"))
    l_path = [(0.5, (8.0, 0.0, 10.0, 0.0)), (L_LEG2_T, (8.0, 6.0, 10.0, math.radians(90.0)))]
    out.append(((controller, sim, (0.0, 0.0, 10.0, 0.0), l_path, L_LEG2_T + 30.0, changes), "L-path"))
    out.append(((controller, sim, (0.0, 0.0, 0.0, 0.0), [(0.5, (0.0, 0.0, 10.0, 0.0))], 45.0, changes), "dive"))
    return out


def _legs(r):
    """(start, goal, t0, t1) of each leg of a flight: the start pose, then each setpoint's goal until the next."""
    start, sps = r["case"][2], r["case"][3]
    pose = (*start[:-1], math.radians(start[-1]))
    legs = []
    for i, (t0, goal) in enumerate(sps):
        t1 = sps[i + 1][0] if i + 1 < len(sps) else math.inf
        legs.append((pose, goal, t0, t1))
        pose = goal
    return legs


def _verdict(r) -> str | None:
    """Why a flight neither arrived nor failed safe in time, or None."""
    t, x = r["t"], r["x"]
    ts = r["failsafe_t"]
    for start, goal, t0, t1 in _legs(r):
        span = (t >= t0) & (t < min(t1, ts if ts is not None else math.inf))
        p = x[span, :3]
        if not len(p):
            continue
        line = np.subtract(goal[:3], start[:3])
        length = float(np.linalg.norm(line))
        past = (p - np.asarray(goal[:3])) @ (line / length)  # > 0: beyond the goal along the way
        over = np.flatnonzero(past > 0.05)
        if ts is not None:  # failed safe: it must be a runaway, stopped within 3 s of going wrong
            if not r["reasons"][-1].startswith("runaway"):
                return f"FAILSAFE: {r['reasons'][-1]}"
            # going wrong: past the goal, faster than the monitor allows (1.5 x the envelope's 1 m/s), or going away
            # (0.25 m farther from the goal than its closest so far)
            fast = np.flatnonzero(np.hypot(x[span, 4], x[span, 5]) > 1.5)
            dist = np.linalg.norm(p - np.asarray(goal[:3]), axis=1)
            away = np.flatnonzero(dist > np.minimum.accumulate(dist) + 0.25)
            wrong = min([t[span][i[0]] for i in (over, fast, away) if len(i)], default=ts)
            if ts - wrong > 3.0:
                return f"failed safe {ts - wrong:.1f} s after going wrong (at {wrong:.1f} s)"
            return None
        if len(over):
            return f"overshoot {past.max() * 100:.1f} cm past the goal at {t[span][over[0]]:.1f} s"
        walked = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
        if walked > 1.2 * length:
            return f"path {walked:.2f} m, {walked / length:.2f}x the straight line"
        if t1 == math.inf or span.sum() == 0:
            end = p[-1]
            if math.dist(end, goal[:3]) > 0.05 or abs(math.remainder(x[span][-1, 3] - goal[3], 2 * math.pi)) > math.radians(2.0):
                return f"not arrived: {math.dist(end, goal[:3]):.3f} m, ended {r['modes'][-1]} {r['reasons'][-1]}"
        elif math.dist(p[-1], goal[:3]) > 0.05:
            return f"leg to {goal[:3]} not arrived before the next: {math.dist(p[-1], goal[:3]):.3f} m"
    return None


@pytest.mark.slow  # 10 flights each, 7-30 s on two cores
@pytest.mark.parametrize("vehicle", list(VEHICLES))
def test_issue_22s_manoeuvres_arrive_or_fail_safe(vehicle):
    controller, sim, changes = VEHICLES[vehicle]
    # SITL's vehicle: all 8 directions; the BlueROV2 file's variants: 4 (the file is symmetric: 180-315 deg mirror 0-135)
    flights = _manoeuvres(controller, sim, changes, 8 if vehicle == "sitl" else 4)
    results = fly_all([c for c, _ in flights])
    bad = [(kind, why) for (_, kind), r in zip(flights, results) if (why := _verdict(r))]
    assert not bad, bad


def test_arming_at_the_surface_holds_at_the_envelopes_minimum_depth(bluerov2, sitl):
    """Issue 22: the envelope's depth limits hold the vehicle, not only goals: a hold where the vehicle floats (SITL's
    vehicle at D = 0.127 m) holds at depth_min_m (0.5 m) instead, never at the surface."""
    f = fly(bluerov2, sitl.vehicle, chain_for(sitl, step_hz=500.0), (0.0, 0.0, 0.0, 0.0), [], 20.0)
    d_min = bluerov2.envelope.depth_min_m
    assert f.x[0, 2] < d_min and set(f.modes[1:]) == {modes.HOLD}
    assert abs(f.x[-1, 2] - d_min) < 0.01 and np.all(f.x[f.t > 10.0, 2] > d_min - 0.02), f.x[-1, 2]


def test_a_failsafe_entered_saturated_does_not_trip_the_monitor_at_recovery(bluerov2):
    """A nav cut that began while saturated (the Appendix gains' command grows fast in a gap): 12 s later nav is
    back, the daemon recovers into HOLD, and that HOLD's first tick must not read the old run as 'saturated for 3 s'
    (test_netcut's 12 s cut caught it)."""
    core = make_core_config(bluerov2)
    n = core.n
    s = dataclasses.replace(initial_state(core), mode=modes.ACTIVE, reason="new setpoint", saturated_run=50,
                            saturated_t0=0.0, goal=(1.0, 0.0, 5.0, 0.0))
    stale = Nav(Envelope("t", 1, 0.0), (0.0, 0.0, 5.0, 0.0), (0.0,) * n)
    s, _ = tick(s, Inputs(0.5, stale, Freshness(0.0, 0.0), None, 0.0, Freshness(), (), False, 50.0, None, None, 1), core)
    assert s.mode == modes.FAILSAFE and s.reason == "navigation stale" and s.saturated_run == 0
    back = Nav(Envelope("t", 2, 12.0), (0.0, 0.0, 5.0, 0.0), (0.0,) * n)
    s, _ = tick(s, Inputs(13.0, back, Freshness(13.0, 12.0), None, 0.0, Freshness(), (), False, 50.0, None, None, 1), core)
    assert s.mode == modes.HOLD, s.reason
    s, _ = tick(s, Inputs(13.005, back, Freshness(13.005, 12.0), None, 0.0, Freshness(), (), False, 50.0, None, None, 1), core)
    assert s.mode == modes.HOLD and not s.runaway, s.reason
