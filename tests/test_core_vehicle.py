"""The tick follows the vehicle behind a MAVLink bridge, and its anti-windup keeps the truth (pure, no bus).

The BlueROV2 Heavy with the RC output (configs/controller.bluerov2.toml), in closed loop
with the plant at the control rate; the vehicle's state (armed, mode, another pilot) is
what the bridge would report.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from service import modes
from service.bus import Envelope, Nav, VehicleState
from service.config import load_daemon
from service.core import Inputs, make_core_config, tick
from service.law import wrap_angle
from service.rc_map import NEUTRAL
from plant_sim.dynamics import rk4_step

from conftest import ROOT
from test_core import Loop

DAEMON = ROOT / "configs" / "controller.bluerov2.toml"


@pytest.fixture(scope="module")
def dcfg():
    return load_daemon(DAEMON)


@pytest.fixture(scope="module")
def cfg(dcfg):
    return make_core_config(dcfg)


def vehicle(armed=True, mode="MANUAL", other=None, failsafe=None, alive=True):
    return VehicleState(Envelope("bridge", 1, 0.0), alive, armed, mode, "MANUAL", other, failsafe)


class VLoop(Loop):
    def __init__(self, dcfg, cfg, **kw):
        super().__init__(dcfg, cfg, **kw)
        self.vehicle = vehicle()

    def step(self, n=1, overrun=False, stream=None):
        for _ in range(n):
            self.nav = Nav(self.env(), self.x[0:3], self.x[3:6])
            self.nav_fresh = self.nav_fresh.received(self.t, self.cfg.watchdog.nav_timeout_s)
            inp = Inputs(self.t, self.nav, self.nav_fresh, self.setpoint, self.setpoint_rx, self.guidance,
                         tuple(self.requests), overrun, None, self.vehicle)
            self.requests = []
            self.state, out = tick(self.state, inp, self.cfg)
            self.log.append((self.t, self.state.mode, out, self.x))
            self.last = out
            self.x = rk4_step(self.x, out.alloc.tau, self.current, self.cfg.dt, self.plant)
            self.t += self.cfg.dt
        return self.last


def armed_loop(dcfg, cfg, **kw) -> VLoop:
    lp = VLoop(dcfg, cfg, **kw)
    lp.step(5)
    assert lp.request("arm")[0][1], lp.last.replies
    lp.run_until(3.0)
    return lp


def test_the_vehicle_disarmed_leaves_active_with_neutral_sticks_and_z3_frozen(dcfg, cfg):
    lp = armed_loop(dcfg, cfg, current=(4.0, -3.0, 0.3))
    lp.goal((1.0, 0.5, 0.2))
    lp.run_until(20.0)
    assert lp.state.mode == modes.ACTIVE
    lp.vehicle = vehicle(armed=False, failsafe="Lost manual control")
    out = lp.step()
    assert lp.state.mode == modes.FAILSAFE and lp.state.reason == "vehicle disarmed (Lost manual control)"
    z3 = lp.state.z3
    lp.run_until(30.0)
    assert lp.state.mode == modes.FAILSAFE and lp.state.z3 == z3  # frozen, not wound up
    assert lp.last.pwm == (NEUTRAL,) * 8 and out.pwm == (NEUTRAL,) * 8
    # armed again by someone else: a disarm phtrack did not ask for is not recovered from by itself
    lp.vehicle = vehicle()
    lp.run_until(33.0)
    assert lp.state.mode == modes.FAILSAFE and lp.last.pwm == (NEUTRAL,) * 8
    # re-armed through the bridge: the request takes it back into HOLD, with the disturbance estimate kept
    reply = lp.request("arm")
    assert reply[0][1] and lp.state.mode == modes.HOLD and lp.state.z3 == z3, reply


def test_a_guided_interlude_winds_nothing_up_and_the_return_is_smooth(dcfg, cfg):
    lp = armed_loop(dcfg, cfg, current=(4.0, -3.0, 0.3))
    lp.run_until(15.0)
    z3, held = lp.state.z3, [abs(x) for x in lp.last.alloc.tau]
    lp.vehicle = vehicle(mode="GUIDED")  # another GCS took the vehicle
    lp.step()
    assert lp.state.mode == modes.FAILSAFE and lp.state.reason == "vehicle in GUIDED, not MANUAL"
    lp.run_until(37.0)  # 22 s in GUIDED, the current pushing the vehicle away
    assert lp.state.z3 == z3
    lp.vehicle = vehicle()  # back to MANUAL
    t_back = lp.t
    lp.run_until(t_back + 3.0)
    hold = next(t for t, m, _, _ in lp.log if t >= t_back and m == modes.HOLD)
    assert hold - t_back == pytest.approx(cfg.watchdog.recovery_s, abs=2 * cfg.dt)
    after = [o.alloc.tau for t, _, o, _ in lp.log if t >= t_back]
    # no lurch: the command grows smoothly from zero to what holding against the current takes
    assert max(abs(x[0]) for x in after) < 3 * max(held[0], 2.0) and max(abs(x[2]) for x in after) < 3 * max(held[2], 0.5)
    assert not any(any(o.alloc.saturated) for t, _, o, _ in lp.log if t >= t_back)


def test_another_pilot_is_a_fault_at_once_and_arming_is_refused(dcfg, cfg):
    lp = VLoop(dcfg, cfg)
    lp.step(5)
    lp.request("arm")
    lp.vehicle = vehicle(other="RC4 1620 us, phtrack sent 1500 us")
    lp.step()  # within the grace after arming: another pilot is not waited for
    assert lp.state.mode == modes.FAILSAFE and lp.state.reason.startswith("another pilot: RC4")
    reply = lp.request("arm")
    assert not reply[0][1] and "another pilot" in reply[0][2]
    lp.vehicle = vehicle()  # the other pilot's sticks went quiet: still out until an explicit arm
    lp.run_until(lp.t + 2.0)
    assert lp.state.mode == modes.FAILSAFE
    assert lp.request("arm")[0][1] and lp.state.mode == modes.HOLD
    lp2 = VLoop(dcfg, cfg)
    lp2.vehicle = vehicle(other="RC5 1700 us")
    lp2.step(5)
    reply = lp2.request("arm")
    assert not reply[0][1] and "another pilot" in reply[0][2] and lp2.state.mode == modes.STANDBY


def test_just_after_arming_a_lagging_heartbeat_is_believed_only_after_the_grace(dcfg, cfg):
    lp = VLoop(dcfg, cfg)
    lp.vehicle = vehicle(armed=False)  # what the bridge reports until ArduSub's next heartbeat
    lp.step(5)
    t_arm = lp.t
    assert lp.request("arm")[0][1]
    lp.run_until(t_arm + cfg.watchdog.vehicle_grace_s - 0.1)
    assert lp.state.mode == modes.HOLD
    lp.run_until(t_arm + cfg.watchdog.vehicle_grace_s + 0.1)
    assert lp.state.mode == modes.FAILSAFE and "disarmed" in lp.state.reason


def test_saturated_the_reference_never_follows_the_vehicle_away_from_the_goal(dcfg, cfg):
    """Issue 22: the anti-windup once put the reference at a saturated vehicle whatever its motion, so a vehicle going
    away was followed. Now, saturated, the reference slows (the governor) and is taken to the vehicle only while the
    vehicle is not moving away from the goal: a 10 m goto against a current the thrusters cannot hold for 4 s (the
    runaway monitor, which would stop this, off: tests/test_runaway.py)."""
    lp = armed_loop(dcfg, replace(cfg, runaway=None))
    lp.goal((10.0, 0.0, 0.0))
    lp.run_until(4.0)
    lp.current = (-400.0, 0.0, 0.0)  # beyond the thrusters' surge force: pushed back whatever the law does
    lp.run_until(8.0)
    lp.current = (0.0, 0.0, 0.0)
    lp.run_until(45.0)
    log = [(t, o, x) for t, m, o, x in lp.log if m == modes.ACTIVE]
    sat = [(t, o, x) for t, o, x in log if any(o.alloc.saturated)]
    assert len(sat) > 100, "the current saturates the thrusters"
    away = 0
    for (_, a, _), (_, b, x) in zip(log, log[1:]):
        if x[3] < -1e-3:  # the vehicle moving away from the goal (north at heading 0): the reference never follows
            away += 1
            assert b.ref.pos[0] >= a.ref.pos[0] - 1e-9, (a.ref.pos, b.ref.pos, x)
    assert away > 50, "it was pushed back"
    assert lp.state.ref_scale == 1.0  # the governor gave the speed back
    north = [x[0] for t, _, x in log if t > 8.0]
    assert max(north) < 10.0 + 0.01, "no overshoot once it could follow again"
    assert math.hypot(lp.x[0] - 10.0, lp.x[1]) < 0.02 and abs(wrap_angle(lp.x[2])) < 0.01, lp.x


def test_a_spin_under_saturation_is_braked_and_the_heading_goal_kept(dcfg, cfg):
    # tracking a goal, the vehicle is twisted by more yaw moment than its thrusters have (a snagged tether) for 1.5 s;
    # the runaway monitor off (it would stop the spin at 45 deg/s: tests/test_runaway.py)
    lp = armed_loop(dcfg, replace(cfg, runaway=None))
    lp.goal((3.0, 0.0, 0.0))
    lp.run_until(6.0)
    lp.current = (0.0, 0.0, 45.0)
    lp.run_until(7.5)
    lp.current = (0.0, 0.0, 0.0)
    lp.run_until(30.0)
    log = [(t, o, x) for t, m, o, x in lp.log if t >= 6.0 and m == modes.ACTIVE]
    sat = [(t, o, x) for t, o, x in log if any(o.alloc.saturated)]
    assert len(sat) > 100, "the twist saturates the yaw moment"
    for _, o, x in sat:  # while saturated, the law's heading reference never turns away from the goal's heading
        # (but for the reference model's own overshoot of the goal heading after a re-plan at the spin's rate: < 50 mrad)
        e = wrap_angle(0.0 - o.ref.pos[2])
        assert o.ref.vel[2] * e >= 0.0 or abs(e) < 0.05, (o.ref, x)
    worst = max(abs(wrap_angle(x[2] - o.ref.pos[2])) for _, o, x in log)
    assert worst > math.radians(20.0), worst  # the twist is seen as an error, never absorbed into the reference
    assert abs(wrap_angle(lp.x[2])) < 0.01 and math.hypot(lp.x[0] - 3.0, lp.x[1]) < 0.02
    assert lp.state.plan is lp.state.ref
