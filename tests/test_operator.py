"""[operator]: what the vehicle does without its operator's shore (docs/fleet.md), as the pure
tick sees it: the shore's presence gone for timeout_s while armed -> on_loss, once per absence.
(The daemon's liveliness watch over real routers: tests/test_fleet_netns.py.)"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from service import modes
from service.bus import Envelope, Goal, Nav
from service.config import ConfigError, OperatorConfig, load_daemon
from service.core import Inputs, initial_state, make_core_config, tick
from service.watchdog import Freshness
from test_core import Loop

from conftest import ROOT

TIMEOUT = 2.0


@pytest.fixture(scope="module")
def dcfg():
    return load_daemon(ROOT / "configs" / "controller.toml")


def _loop(dcfg, on_loss: str) -> Loop:
    cfg = replace(make_core_config(dcfg), operator=OperatorConfig(TIMEOUT, on_loss, 1.0))
    lp = Loop(dcfg, cfg)
    lp.step()
    lp.request("arm")
    lp.goal((8.0, 0.0, 0.0))
    lp.run_until(3.0)
    assert lp.state.mode == modes.ACTIVE and lp.x[3] > 0.2  # under way
    return lp


def test_hold_stops_where_it_is_after_the_timeout_once_per_absence(dcfg):
    lp = _loop(dcfg, "hold")
    lp.shore_gone_t = t_gone = lp.t
    lp.run_until(t_gone + TIMEOUT - 0.01)
    assert lp.state.mode == modes.ACTIVE  # not before the timeout
    lp.run_until(t_gone + TIMEOUT + 0.01)
    assert (lp.state.mode, lp.state.reason) == (modes.HOLD, "operator lost: holding position")
    n_held = lp.x[0]
    lp.run_until(lp.t + 25.0)
    # back at rest where it was (the reference runs on from its speed, then returns), short of the goal
    assert abs(lp.x[3]) < 0.01 and abs(lp.x[0] - n_held) < 0.05 and lp.x[0] < 8.0 - 1.0, (n_held, lp.x)
    # still without the shore, a new goal is obeyed: the policy acted once for this absence
    lp.goal((lp.x[0] + 1.0, 0.0, 0.0))
    lp.run_until(lp.t + 1.0)
    assert lp.state.mode == modes.ACTIVE
    # the shore back, then gone again: it acts again
    lp.shore_gone_t = None
    lp.step()
    assert not lp.state.operator_lost
    lp.shore_gone_t = lp.t
    lp.run_until(lp.t + TIMEOUT + 0.01)
    assert (lp.state.mode, lp.state.reason) == (modes.HOLD, "operator lost: holding position")


def test_continue_keeps_the_goal(dcfg):
    lp = _loop(dcfg, "continue")
    lp.shore_gone_t = lp.t
    lp.run_until(30.0)
    assert lp.state.mode == modes.ACTIVE and lp.state.operator_lost
    assert abs(lp.x[0] - 8.0) < 1e-2, lp.x


def test_a_shore_back_within_the_timeout_changes_nothing(dcfg):
    lp = _loop(dcfg, "hold")
    lp.shore_gone_t = lp.t
    lp.run_until(lp.t + TIMEOUT - 0.5)
    lp.shore_gone_t = None
    lp.run_until(lp.t + TIMEOUT)
    assert lp.state.mode == modes.ACTIVE and not lp.state.operator_lost


def test_arming_while_the_shore_is_gone_is_the_local_operator_s(dcfg):
    """Armed without a shore (an operator on the vehicle host): the policy has nothing to act on; the goal is tracked."""
    cfg = replace(make_core_config(dcfg), operator=OperatorConfig(TIMEOUT, "hold", 1.0))
    lp = Loop(dcfg, cfg)
    lp.shore_gone_t = 0.0
    lp.run_until(TIMEOUT + 1.0)
    lp.request("arm")
    lp.goal((2.0, 0.0, 0.0))
    lp.run_until(lp.t + 6.0)
    assert lp.state.mode == modes.ACTIVE and lp.x[0] > 1.0, lp.x  # on its way (the reference takes ~8 s to 2 m)


def test_surface_rises_to_the_shallowest_depth_above_where_it_is():
    dcfg = load_daemon(ROOT / "configs" / "controller.paper_4dof.toml")
    cfg = replace(make_core_config(dcfg), operator=OperatorConfig(TIMEOUT, "surface", 1.0))
    state, fresh, t = initial_state(cfg), Freshness(), 0.0
    eta = (3.0, -1.0, 6.0, 0.4)
    goal = Goal(Envelope("cli", 1, 0.0), (3.0, -1.0, 6.0, 0.4), None)
    for k in range(int(4.0 / cfg.dt)):
        nav = Nav(Envelope("nav", k + 1, t), eta, (0.0,) * 4)
        fresh = fresh.received(t, cfg.watchdog.nav_timeout_s)
        gone = 1.0 if t >= 1.0 else None
        state, out = tick(state, Inputs(t, nav, fresh, goal, 0.0, Freshness(), ((1, "arm"),) if k == 0 else (),
                                        shore_gone_t=gone), cfg)
        if t < 1.0 + TIMEOUT - 0.01:
            assert state.goal == eta, (t, state.goal)
        t += cfg.dt
    assert (state.mode, state.reason) == (modes.ACTIVE, "operator lost: surfacing")
    assert state.goal == (3.0, -1.0, dcfg.envelope.depth_min_m, 0.4)
    assert all(math.isfinite(x) for x in out.alloc.tau)
    assert np.sign(out.tau_c[2]) < 0  # heave up (D is down)


def test_surface_needs_heave(tmp_path):
    text = (ROOT / "configs" / "controller.toml").read_text()
    text = text.replace('vehicle = "vehicles/paper_rov.toml"', f'vehicle = "{ROOT / "configs" / "vehicles" / "paper_rov.toml"}"')
    p = tmp_path / "c.toml"
    p.write_text(text.replace('on_loss = "continue"', 'on_loss = "surface"'))
    with pytest.raises(ConfigError, match=r"\[operator\] on_loss: \"surface\" needs a vehicle with heave"):
        load_daemon(p)
    p.write_text(text.replace("\ntimeout_s = 0.0 ", "\ntimeout_s = -1.0 "))
    with pytest.raises(ConfigError, match=r"\[operator\] timeout_s"):
        load_daemon(p)
    p.write_text(text.replace('on_loss = "continue"', 'on_loss = "wait"'))
    with pytest.raises(ConfigError, match=r"on_loss: must be one of continue, hold, surface"):
        load_daemon(p)
