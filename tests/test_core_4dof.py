"""The daemon's tick in four DOF (surge, sway, heave, yaw), as a pure function, no bus: a dive
against the controller's own model with net buoyancy, the depth envelope, the heave limits of
the reference model, and the 4-DOF daemon configuration."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service import modes
from service.bus import Envelope, Goal, Nav, Path, ReferenceSample
from service.config import ConfigError, load_daemon
from service.core import Inputs, initial_state, make_core_config, tick
from service.envelope import refusal
from service.model import dynamics
from service.reference_model import RefState, step
from service.watchdog import Freshness

from conftest import ROOT

DAEMON_4DOF = ROOT / "configs" / "controller.paper_4dof.toml"


@pytest.fixture(scope="module")
def dcfg():
    return load_daemon(DAEMON_4DOF)


@pytest.fixture(scope="module")
def cfg(dcfg):
    return make_core_config(dcfg)


def _rk4(model, x, tau, dt, buoyancy):
    """The controller's model (service.model) plus net buoyancy along D (level vehicle: body heave)."""
    n = len(x) // 2

    def f(x):
        t = np.asarray(tau, float).copy()
        t[2] += buoyancy
        eta_dot, nu_dot = dynamics(model, x[:n], x[n:], t)
        return np.concatenate([eta_dot, nu_dot])
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _dive(dcfg, cfg, goal, seconds, x0):
    """Arm, send `goal`, run `seconds`; the log of (t, mode, eta, tau delivered, saturated)."""
    model, buoyancy = dcfg.vehicle.model, dcfg.vehicle.net_buoyancy_n
    x = np.array(x0, float)
    state, fresh = initial_state(cfg), Freshness()
    log, seq, sp, sp_rx = [], 0, None, -math.inf
    t = 0.0
    for k in range(int(round(seconds / cfg.dt))):
        seq += 1
        nav = Nav(Envelope("nav", seq, t), tuple(x[:4]), tuple(x[4:]))
        fresh = fresh.received(t, cfg.watchdog.nav_timeout_s)
        requests = ((1, "arm"),) if k == 0 else ()
        if k == 1:
            sp, sp_rx = Goal(Envelope("cli", 1, t), goal, None), t
        state, out = tick(state, Inputs(t, nav, fresh, sp, sp_rx, Freshness(), requests), cfg)
        log.append((t, state.mode, tuple(x[:4]), out.alloc.tau, out.alloc.saturated))
        x = _rk4(model, x, out.alloc.tau, cfg.dt, buoyancy)
        t += cfg.dt
    return log


@pytest.mark.slow  # a 60 s dive at 1 kHz, ~19 s
def test_a_buoyant_vehicle_dives_to_depth_and_holds_it(dcfg, cfg):
    """0.5 -> 5 m while moving 2 m north; after the transient the depth error is under 2 cm and
    the integral action carries the 20 N buoyancy (no steady-state error)."""
    assert dcfg.vehicle.net_buoyancy_n < 0.0  # buoyant
    # 40 s: the reference is within 1 cm of the goal after 26.7 s; over 35-40 s the depth error is 0.31 mm, 1.7 mm under
    # the bound below (the run is deterministic), and it falls about tenfold every 5 s
    log = _dive(dcfg, cfg, (2.0, 0.0, 5.0, 0.0), 40.0, (0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert all(m == modes.ACTIVE for _, m, *_ in log[2:])
    depth = np.array([eta[2] for _, _, eta, _, _ in log])
    assert depth.max() < 5.0 + 0.02  # no overshoot worth the name
    late = [(eta, tau) for t, _, eta, tau, _ in log if t >= 35.0]
    assert max(abs(eta[2] - 5.0) for eta, _ in late) < 0.002
    assert max(math.hypot(eta[0] - 2.0, eta[1]) for eta, _ in late) < 0.002
    # the heave force that holds it is the buoyancy, pushing down
    heave = np.mean([tau[2] for _, tau in late])
    assert heave == pytest.approx(-dcfg.vehicle.net_buoyancy_n, rel=0.02)
    assert not any(any(sat) for *_, sat in log)


def test_heave_reference_respects_its_limits(dcfg, cfg):
    p = cfg.refm
    ref = RefState.at_rest((0.0, 0.0, 0.5, 0.0))
    worst_v = worst_a = 0.0
    for _ in range(int(120 / cfg.dt)):
        ref = step(ref, (0.0, 0.0, 50.0, 0.0), p, cfg.dt)
        worst_v, worst_a = max(worst_v, abs(ref.vel[2])), max(worst_a, abs(ref.acc[2]))
    assert worst_v <= p.heave_v_max + 1e-12 and worst_a <= p.heave_a_max + 1e-12
    assert worst_v == pytest.approx(p.heave_v_max)  # it does get there


@settings(max_examples=100, deadline=None)
@given(d0=st.floats(0.5, 100.0), d1=st.floats(0.5, 100.0), w0=st.floats(-1.0, 1.0))
def test_heave_reference_never_beyond_the_envelope(dcfg, cfg, d0, d1, w0):
    ref = RefState((0.0, 0.0, d0, 0.0), (0.0, 0.0, w0, 0.0), (0.0,) * 4)
    env = dcfg.envelope
    for k in range(3000):
        ref = step(ref, (0.0, 0.0, d1, 0.0), cfg.refm, cfg.dt)
        if k > 0:
            assert abs(ref.vel[2]) <= env.heave_v_max + 1e-9 and abs(ref.acc[2]) <= env.heave_a_max + 1e-9


def test_the_envelope_refuses_the_surface_and_the_deep(dcfg):
    env = dcfg.envelope
    e = Envelope("cli", 1, 0.0)
    assert refusal(Goal(e, (0.0, 0.0, 5.0, 0.0), None), env) is None
    assert "depth 0 m shallower than the minimum 0.5 m" in refusal(Goal(e, (0.0, 0.0, 0.0, 0.0), None), env)
    assert "deeper than the maximum 100 m" in refusal(Goal(e, (0.0, 0.0, 150.0, 0.0), None), env)
    path = Path(e, ((0.0, 0.0, 0.0, 5.0, 0.0), (10.0, 1.0, 0.0, 0.2, 0.0)), None)
    assert refusal(path, env).startswith("outside the envelope: waypoint 2: depth 0.2 m shallower")
    fast = ReferenceSample(e, (0.0, 0.0, 5.0, 0.0), (0.0, 0.0, 0.8, 0.0), (0.0,) * 4)
    assert "heave rate 0.8 m/s beyond 0.5 m/s" in refusal(fast, env)


def test_heave_keys_required_for_4dof_and_refused_for_3dof(tmp_path):
    text = DAEMON_4DOF.read_text().replace('vehicle = "vehicles/paper_rov_4dof.toml"',
                                           f'vehicle = "{ROOT / "configs" / "vehicles" / "paper_rov_4dof.toml"}"')
    p = tmp_path / "c.toml"
    p.write_text(text.replace("depth_min_m = 0.5", "#"))
    with pytest.raises(ConfigError, match=r"\[envelope\] depth_min_m: missing \(the vehicle is 4-DOF"):
        load_daemon(p)
    p.write_text(text.replace("heave_v_max = 0.3", "heave_v_max = 0.9"))
    with pytest.raises(ConfigError, match=r"\[reference_model\] heave_v_max: must not exceed \[envelope\] heave_v_max"):
        load_daemon(p)
    p.write_text(text.replace("depth_max_m = 100.0", "depth_max_m = 0.2"))
    with pytest.raises(ConfigError, match=r"depth_max_m: must be deeper than depth_min_m"):
        load_daemon(p)
    p.write_text(text.replace('reverse = [false, false, false, false]', 'reverse = [false, false, false]'))
    with pytest.raises(ConfigError, match=r"\[rc\] reverse: must be 4 booleans \(one per DOF: surge, sway, heave, yaw\)"):
        load_daemon(p)
    three = (ROOT / "configs" / "controller.toml").read_text().replace(
        'vehicle = "vehicles/paper_rov.toml"', f'vehicle = "{ROOT / "configs" / "vehicles" / "paper_rov.toml"}"')
    p.write_text(three.replace("r_acc_max_deg_s2 = 20.0", "r_acc_max_deg_s2 = 20.0\ndepth_min_m = 1.0"))
    with pytest.raises(ConfigError, match=r"\[envelope\] depth_min_m: the vehicle is 3-DOF"):
        load_daemon(p)
