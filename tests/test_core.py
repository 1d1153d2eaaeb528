"""The daemon's tick as a pure function, in closed loop with the plant, no bus."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_sim.dynamics import plant_params, rk4_step
from service import modes
from service.allocation import allocate, make_allocator
from service.bus import Envelope, Goal, Nav, ReferenceSample
from service.config import load_daemon
from service.core import CoreState, Inputs, make_core_config, tick
from service.watchdog import Freshness

from conftest import ROOT

DAEMON = ROOT / "configs" / "controller.toml"


@pytest.fixture(scope="module")
def dcfg():
    return load_daemon(DAEMON)


@pytest.fixture(scope="module")
def cfg(dcfg):
    return make_core_config(dcfg)


class Loop:
    """The tick against the plant at the control rate: what the daemon does, minus the bus."""

    def __init__(self, dcfg, cfg, x0=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), current=(0.0, 0.0, 0.0)):
        self.cfg, self.plant = cfg, plant_params(dcfg.vehicle)
        self.x, self.current = tuple(x0), current
        self.state, self.t, self.seq = CoreState(), 0.0, 0
        self.nav_fresh, self.guidance = Freshness(), Freshness()
        self.nav, self.setpoint, self.setpoint_rx = None, None, -math.inf
        self.nav_on, self.requests, self.log = True, [], []
        self.shore_gone_t = None  # [operator]: when the shore's presence went (None: present)

    def env(self):
        self.seq += 1
        return Envelope("test", self.seq, self.t)

    def goal(self, eta, speed=None):
        self.setpoint, self.setpoint_rx = Goal(self.env(), tuple(eta), speed), self.t

    def reference(self, eta, eta_dot=(0.0, 0.0, 0.0), eta_ddot=(0.0, 0.0, 0.0)):
        self.setpoint, self.setpoint_rx = ReferenceSample(self.env(), tuple(eta), tuple(eta_dot), tuple(eta_ddot)), self.t
        self.guidance = self.guidance.received(self.t, self.cfg.watchdog.guidance_timeout_s)

    def step(self, n=1, overrun=False, stream=None, periods=1):
        for _ in range(n):
            if self.nav_on:
                self.nav = Nav(self.env(), self.x[0:3], self.x[3:6])
                self.nav_fresh = self.nav_fresh.received(self.t, self.cfg.watchdog.nav_timeout_s)
            if stream is not None:
                self.reference(*stream(self.t))
            inp = Inputs(self.t, self.nav, self.nav_fresh, self.setpoint, self.setpoint_rx, self.guidance,
                         tuple(self.requests), overrun or periods > 1, shore_gone_t=self.shore_gone_t, periods=periods)
            self.requests = []
            self.state, out = tick(self.state, inp, self.cfg)
            self.log.append((self.t, self.state.mode, out, self.x))
            self.last = out
            self.x = rk4_step(self.x, out.alloc.tau, self.current, self.cfg.dt, self.plant)
            self.t += self.cfg.dt
        return self.last

    def stall(self, periods, told=True):
        """The loop misses periods - 1 deadlines (the plant moves on under the held command, as the SITL plant
        catches up), then ticks, told how many periods passed (as service.loop tells it) or not."""
        for _ in range(periods - 1):
            self.x = rk4_step(self.x, self.last.alloc.tau, self.current, self.cfg.dt, self.plant)
            self.t += self.cfg.dt
        return self.step(periods=periods if told else 1)

    def request(self, cmd, rid=1):
        self.requests.append((rid, cmd))
        return self.step().replies

    def run_until(self, t_end, **kw):
        return self.step(int(round((t_end - self.t) / self.cfg.dt)), **kw)


def test_arm_needs_fresh_nav(dcfg, cfg):
    lp = Loop(dcfg, cfg)
    lp.nav_on = False
    assert lp.request("arm") == ((1, False, "refused: navigation is not fresh"),)
    assert lp.state.mode == modes.STANDBY
    lp.nav_on = True
    lp.step()
    (rid, ok, why), = lp.request("arm")
    assert ok and lp.state.mode == modes.HOLD


def test_goal_is_reached_under_current(dcfg, cfg):
    lp = Loop(dcfg, cfg, current=(30.0, -20.0, 5.0))
    lp.step()
    lp.request("arm")
    lp.goal((3.0, -2.0, math.radians(45.0)))
    lp.step()
    assert lp.state.mode == modes.ACTIVE
    lp.run_until(40.0)
    err = np.array(lp.x[0:3]) - (3.0, -2.0, math.radians(45.0))
    assert np.abs(err).max() < 1e-3
    speeds = [math.hypot(*e[3][3:5]) for e in lp.log]
    assert max(speeds) <= dcfg.reference_model.v_max * 1.05  # the reference model's limit holds


def test_nav_loss_failsafe_within_one_tick_and_recovery_without_jump(dcfg, cfg):
    lp = Loop(dcfg, cfg, current=(30.0, -20.0, 5.0))
    lp.step()
    lp.request("arm")
    lp.goal((1.0, 1.0, 0.0))
    lp.run_until(10.0)
    assert lp.state.mode == modes.ACTIVE and max(abs(x) for x in lp.last.alloc.tau) > 1.0
    lp.nav_on = False
    t_lost = lp.t - cfg.dt  # the last nav sample
    out = lp.run_until(t_lost + dcfg.watchdog.nav_timeout_s + 1.5 * cfg.dt)
    assert lp.state.mode == modes.FAILSAFE and lp.state.reason == "navigation stale"
    assert out.alloc.tau == (0.0, 0.0, 0.0) and all(u == 0.0 for u in out.alloc.u)
    entered = next(t for t, m, _, _ in lp.log if m == modes.FAILSAFE)
    assert entered - t_lost <= dcfg.watchdog.nav_timeout_s + cfg.dt + 1e-9
    z3_frozen = lp.state.z3
    lp.run_until(lp.t + 0.5)
    assert lp.state.z3 == z3_frozen
    lp.nav_on = True
    t_back = lp.t
    lp.run_until(t_back + dcfg.watchdog.recovery_s - 0.01)
    assert lp.state.mode == modes.FAILSAFE  # not before the recovery time
    lp.run_until(t_back + dcfg.watchdog.recovery_s + dcfg.watchdog.transfer_s + 1.0)
    assert lp.state.mode == modes.HOLD
    after = [e for e in lp.log if e[0] >= t_back]
    taus = np.array([e[2].alloc.tau for e in after])
    first = next(e for e in after if e[1] == modes.HOLD)
    # No jump: the first command after recovery is near the safe (zero) output, and the
    # command then moves by at most 2 N (N m) per tick: under 0.2 % of the ~1130 N the
    # thrusters can give, where the drop into FAILSAFE was hundreds of newtons in one tick.
    assert max(abs(x) for x in first[2].alloc.tau) < 1.0
    assert np.abs(np.diff(taus, axis=0)).max() < 2.0
    assert np.abs(taus[-1]).max() > 5.0  # and it does command something: it holds against the current


def test_guidance_loss_holds_and_resumes(dcfg, cfg):
    lp = Loop(dcfg, cfg)
    lp.step()
    lp.request("arm")
    track = lambda t: ((0.2 * t, 0.0, 0.0), (0.2, 0.0, 0.0), (0.0, 0.0, 0.0))  # noqa: E731
    lp.run_until(5.0, stream=track)
    assert lp.state.mode == modes.ACTIVE and lp.state.source == "reference"
    t_stop = lp.t
    lp.run_until(t_stop + dcfg.watchdog.guidance_timeout_s + 2 * cfg.dt)
    assert lp.state.mode == modes.HOLD and lp.state.reason == "guidance stale"
    lp.run_until(lp.t + 5.0)
    assert abs(lp.x[3]) < 0.05  # stopped: holding
    t_back = lp.t
    lp.run_until(t_back + dcfg.watchdog.recovery_s + 0.1, stream=track)
    assert lp.state.mode == modes.ACTIVE and lp.state.reason == "guidance fresh again"


def test_overrun_run_is_a_fault(dcfg, cfg):
    lp = Loop(dcfg, cfg)
    lp.step()
    lp.request("arm")
    lp.step(dcfg.watchdog.overrun_limit - 1, overrun=True)
    assert lp.state.mode == modes.HOLD
    lp.step(1, overrun=True)
    assert lp.state.mode == modes.FAILSAFE and lp.state.reason == "run of deadline overruns"


def test_disarm_gives_zero_and_resets_z3(dcfg, cfg):
    lp = Loop(dcfg, cfg, current=(30.0, 0.0, 0.0))
    lp.step()
    lp.request("arm")
    lp.run_until(3.0)
    assert lp.state.z3 != (0.0, 0.0, 0.0)
    lp.request("disarm")
    assert lp.state.mode == modes.STANDBY and lp.last.alloc.tau == (0.0, 0.0, 0.0) and lp.state.z3 == (0.0, 0.0, 0.0)


def _after_saturation(dcfg, cfg, antiwindup):
    """Holding at the origin, a current stronger than the thrusters for 10 s, then gone."""
    lp = Loop(dcfg, replace(cfg, antiwindup=antiwindup))
    lp.step()
    lp.request("arm")
    lp.run_until(2.0)
    lp.current = (1500.0, 0.0, 0.0)  # beyond the ~1130 N the X layout can push in surge
    lp.run_until(12.0)
    saturated = sum(1 for e in lp.log if e[0] > 2.5 and e[2].alloc.saturated[0])
    drift = lp.x[0]
    lp.current = (0.0, 0.0, 0.0)
    t_off = lp.t
    lp.run_until(t_off + 80.0)
    north = np.array([e[3][0] for e in lp.log if e[0] >= t_off])
    still_saturated = lp.last.alloc.saturated[0]
    return saturated, drift, north, still_saturated


@pytest.mark.slow  # two 92 s runs, ~60 s
def test_antiwindup_prevents_overshoot_after_long_saturation(dcfg, cfg):
    # the two 92 s runs (92 000 ticks each) side by side, one per core: pure and deterministic, so
    # where they run changes nothing
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(2) as pool:  # spawn: no fork of a process with Zenoh threads
        # the anti-windup alone: 10 s saturated trips the runaway monitor (tests/test_runaway.py), so it is off here
        runs = [pool.apply_async(_after_saturation, (dcfg, replace(cfg, runaway=None), aw)) for aw in ("freeze", "none")]
        (sat, drift, north, still), (sat_n, drift_n, north_n, still_n) = (r.get(timeout=600) for r in runs)
    assert sat > 9000 and drift > 5.0  # saturated nearly all the 10 s, pushed metres away
    # With anti-windup the vehicle comes back at the reference model's speed and stops
    # at the hold pose: no overshoot past it (south of 0), settled within 80 s.
    assert north.min() > -0.01 and abs(north[-1]) < 0.01 and not still
    # Without it the integral winds up during the saturation: 80 s after the current has
    # gone the thrusters are still saturated and the vehicle is nowhere near the hold pose.
    assert sat_n > 9000
    assert still_n and abs(north_n[-1]) > 1.0 and abs(north_n[-1]) > 1000 * abs(north[-1])


big = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(tau=st.tuples(big, big, big), mode=st.sampled_from(["direction", "priority"]))
def test_allocation_never_leaves_the_limits(dcfg, tau, mode):
    al = make_allocator(dcfg.vehicle.thrusters, mode, ("yaw", "surge", "sway"))
    a = allocate(al, tau)
    for f, t in zip(a.forces, dcfg.vehicle.thrusters):
        assert -t.max_reverse_n - 1e-9 <= f <= t.max_forward_n + 1e-9
    assert all(-1.0 <= u <= 1.0 for u in a.u)
    if mode == "direction" and max(abs(x) for x in tau) > 0:
        # direction kept: delivered = s * demanded
        s = min(a.fraction)
        np.testing.assert_allclose(a.tau, [s * x for x in tau], atol=1e-6 * max(abs(x) for x in tau) + 1e-9)


def test_allocation_within_capacity_is_exact(dcfg):
    al = make_allocator(dcfg.vehicle.thrusters, "direction", ("yaw", "surge", "sway"))
    a = allocate(al, (100.0, -50.0, 20.0))
    np.testing.assert_allclose(a.tau, (100.0, -50.0, 20.0), atol=1e-9)
    assert a.fraction == (1.0, 1.0, 1.0) and a.saturated == (False, False, False)
    p = allocate(make_allocator(dcfg.vehicle.thrusters, "priority", ("yaw", "surge", "sway")), (5000.0, 0.0, 100.0))
    assert p.fraction[2] == 1.0 and p.fraction[0] < 1.0  # yaw first, surge gets what is left


@settings(max_examples=200, deadline=None)
@given(eta=st.tuples(big, big, st.floats(-1e3, 1e3)), nu=st.tuples(*(st.floats(-100, 100),) * 3))
def test_tick_output_finite_and_in_limits_for_any_valid_nav(dcfg, cfg, eta, nu):
    env = Envelope("x", 1, 0.0)
    state = replace(CoreState(), mode=modes.HOLD, goal=(0.0, 0.0, 0.0))
    fresh = Freshness().received(0.0, 1.0)
    s, out = tick(state, Inputs(0.0, Nav(env, eta, nu), fresh, None, -math.inf, Freshness()), cfg)
    assert all(math.isfinite(x) for x in (*out.alloc.tau, *out.alloc.u, *s.z3))
    assert all(-1.0 <= u <= 1.0 for u in out.alloc.u)


def test_failsafe_hold_keeps_the_last_command_for_a_bounded_time(dcfg, cfg):
    hold_cfg = replace(cfg, watchdog=replace(cfg.watchdog, failsafe_output="hold", failsafe_hold_s=0.5))
    lp = Loop(dcfg, hold_cfg, current=(30.0, -20.0, 5.0))
    lp.step()
    lp.request("arm")
    lp.run_until(5.0)
    lp.nav_on = False
    lp.run_until(lp.t + dcfg.watchdog.nav_timeout_s + 2 * cfg.dt)
    assert lp.state.mode == modes.FAILSAFE
    held = lp.last.alloc.tau
    assert max(abs(x) for x in held) > 5.0  # still pushing against the current
    np.testing.assert_allclose(held, lp.state.failsafe_tau, rtol=1e-12)
    lp.run_until(lp.state.failsafe_t0 + 0.49)
    np.testing.assert_allclose(lp.last.alloc.tau, held, rtol=1e-12)
    lp.run_until(lp.state.failsafe_t0 + 0.51)
    assert lp.last.alloc.tau == (0.0, 0.0, 0.0)  # then zero


def test_path_goal_is_the_last_waypoint_whose_time_has_come():
    from service.core import _path_goal
    pts = ((0.0, 0.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0), (1.0, 2.0, 0.0, 0.5), (3.0, 3.0, 1.0, 1.0))
    s = replace(CoreState(), path=pts, path_t0=10.0, goal=pts[0][1:])
    assert _path_goal(s, 10.999) is s  # not yet due: the same state, nothing built
    assert _path_goal(s, 11.0 - 1e-12).goal == (2.0, 0.0, 0.5)  # due within float error; of two at t=1 the last
    assert _path_goal(s, 12.99).goal == (2.0, 0.0, 0.5)
    assert _path_goal(s, 100.0).goal == (3.0, 1.0, 1.0)  # past the end: the last waypoint is kept


def test_external_reference_is_carried_to_now_at_constant_acceleration():
    from service.core import _extrapolated
    sample = ReferenceSample(Envelope("x", 1, 0.0), (1.0, 2.0, 0.5), (0.5, -1.0, 0.1), (0.2, 0.0, -0.4))
    r = _extrapolated(sample, 0.5)
    np.testing.assert_allclose(r.pos, (1.0 + 0.25 + 0.025, 2.0 - 0.5, 0.5 + 0.05 - 0.05), rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.vel, (0.6, -1.0, -0.1), rtol=0, atol=1e-15)
    assert r.acc == sample.eta_ddot
    assert _extrapolated(sample, -0.01).pos == sample.eta  # arrived "after" now (clock jitter): never carried back


@pytest.mark.parametrize("told", [True, False])
def test_a_tick_after_a_stall_advances_the_reference_by_the_time_that_passed(dcfg, cfg, told):
    # a 60 m leg at v_max; the stalled loop misses 20 of every 100 deadlines (a 20 ms stall every 0.1 s)
    cfg = replace(cfg, runaway=None)  # the catch-up alone: run one dt per tick (told=False) and the runaway monitor trips
    steady, stalled = Loop(dcfg, cfg, current=(5.0, 2.0, 0.0)), Loop(dcfg, cfg, current=(5.0, 2.0, 0.0))
    for lp in (steady, stalled):
        lp.step()
        lp.request("arm")
        lp.goal((60.0, 0.0, 0.0))
        lp.run_until(5.0)
    steady.run_until(25.0)
    worst = 0.0
    for _ in range(200):
        stalled.step(79)
        out = stalled.stall(21, told)
        worst = max(worst, abs(stalled.x[0] - out.plan.pos[0]))
    assert stalled.t == pytest.approx(steady.t) and stalled.state.mode == steady.state.mode == modes.ACTIVE
    lag = steady.last.plan.pos[0] - stalled.last.plan.pos[0]
    print(f"\nlag {lag * 1e3:.2f} mm, worst {worst * 1e3:.2f} mm")
    if told:  # on time, and held to it: the vehicle coasted through each stall on the held command
        assert abs(lag) < 0.005 and abs(steady.x[0] - stalled.x[0]) < 0.01 and worst < 0.005, (lag, worst)
    else:  # one dt per tick: the reference (and the vehicle held to it) lose a fifth of the time
        assert lag > 1.5, lag


def test_a_long_stall_advances_the_reference_by_at_most_the_catch_up_bound(dcfg, cfg):
    from service.core import CATCH_UP_MAX_S

    lp = Loop(dcfg, cfg)
    lp.step()
    lp.request("arm")
    lp.goal((60.0, 0.0, 0.0))
    before = lp.run_until(10.0).plan
    after = lp.stall(3000).plan  # 3 s missed
    moved = after.pos[0] - before.pos[0]
    assert 0.9 * CATCH_UP_MAX_S * before.vel[0] < moved <= CATCH_UP_MAX_S * dcfg.reference_model.v_max + 1e-3, moved
    assert all(map(math.isfinite, lp.state.z3)) and lp.state.mode == modes.ACTIVE
