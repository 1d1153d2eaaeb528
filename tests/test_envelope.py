"""The operating envelope and the nav-rate watchdog, as pure code: refusals, the limit on
what the law is asked for, the config checks, and the tick's reaction to a slow nav stream."""

from __future__ import annotations

import math
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service import modes
from service.bus import Envelope as Env
from service.bus import Goal, Nav, Path, ReferenceSample
from service.config import ConfigError, load_daemon
from service.core import CoreState, Inputs, make_core_config, tick
from service.envelope import Envelope, limit, refusal
from service.reference_model import RefModelParams, RefState
from service.reference_model import step as ref_step
from service.watchdog import Freshness, RateWindow

from conftest import ROOT

DAEMON = ROOT / "configs" / "controller.toml"
E = Envelope(home=(10.0, -5.0), radius_m=50.0, v_max=1.0, a_max=0.5, r_max=math.radians(30), r_acc_max=math.radians(20))
ENV = Env("test", 1, 0.0)


def ref_sample(eta=(10.0, -5.0, 0.0), eta_dot=(0.0, 0.0, 0.0), eta_ddot=(0.0, 0.0, 0.0)):
    return ReferenceSample(ENV, eta, eta_dot, eta_ddot)


@pytest.mark.parametrize("sp, fragment", [
    (Goal(ENV, (70.0, -5.0, 0.0), None), "60.0 m from home (10, -5), limit 50 m"),
    (Goal(ENV, (10.0, 40.0, 0.0), 2.0), "45.0 m"),  # inside, but...
    (Path(ENV, ((0.0, 10.0, -5.0, 0.0), (5.0, 10.0, 60.0, 0.0)), None), "waypoint 2: (10, 60) is 65.0 m"),
    (Path(ENV, ((0.0, 10.0, -5.0, 0.0),), 1.5), "speed 1.5 m/s above 1 m/s"),
    (ref_sample(eta=(-45.0, -5.0, 0.0)), "55.0 m from home"),
    (ref_sample(eta_dot=(0.8, 0.8, 0.0)), "speed 1.13137 m/s above 1 m/s"),
    (ref_sample(eta_dot=(0.0, 0.0, math.radians(45))), "yaw rate 45 deg/s beyond 30 deg/s"),
    (ref_sample(eta_ddot=(0.0, -0.6, 0.0)), "acceleration 0.6 m/s^2 beyond 0.5 m/s^2"),
    (ref_sample(eta_ddot=(0.0, 0.0, math.radians(25))), "yaw acceleration 25 deg/s^2 beyond 20 deg/s^2"),
])
def test_setpoints_outside_are_refused_with_the_reason(sp, fragment):
    why = refusal(sp, E)
    if fragment == "45.0 m":  # the goal is 45 m away (inside); its speed cap of 2 m/s is what is refused
        assert why == "outside the envelope: speed 2 m/s above 1 m/s"
        return
    assert why is not None and why.startswith("outside the envelope: ") and fragment in why, why


@pytest.mark.parametrize("sp", [
    Goal(ENV, (59.9, -5.0, 3.0), 1.0),
    Path(ENV, ((0.0, 10.0, -5.0, 0.0), (40.0, -39.0, -5.0, 1.0)), None),
    ref_sample(eta=(10.0, 44.0, 3.0), eta_dot=(0.7, 0.7, math.radians(29)), eta_ddot=(0.5, -0.5, math.radians(19))),
])
def test_setpoints_inside_pass(sp):
    assert refusal(sp, E) is None


@given(st.tuples(*[st.floats(-5.0, 5.0)] * 3), st.tuples(*[st.floats(-5.0, 5.0)] * 3))
def test_limit_keeps_the_reference_inside_and_leaves_inside_alone(vel, acc):
    ref = RefState((1.0, 2.0, 3.0), vel, acc)
    out = limit(ref, E)
    assert out.pos == ref.pos
    assert math.hypot(out.vel[0], out.vel[1]) <= E.v_max * (1 + 1e-12) and abs(out.vel[2]) <= E.r_max
    assert max(abs(out.acc[0]), abs(out.acc[1])) <= E.a_max and abs(out.acc[2]) <= E.r_acc_max
    if refusal(ref_sample(eta=(10.0, -5.0, 0.0), eta_dot=vel, eta_ddot=acc), E) is None:
        assert out is ref


@settings(max_examples=60, deadline=None)
@given(st.tuples(st.floats(-49.0, 49.0), st.floats(-49.0, 49.0), st.floats(-10.0, 10.0)),
       st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-0.5, 0.5)))
def test_reference_model_within_the_configured_envelope(goal, start_vel):
    """Whatever the goal and however the reference starts moving, the reference model of the
    shipped config, after the envelope's limit, never asks for more than the envelope."""
    d = load_daemon(DAEMON)
    r, env = d.reference_model, d.envelope
    p = RefModelParams(r.omega, r.zeta, r.v_max, r.a_max, r.r_max, r.r_acc_max)
    ref = limit(RefState((0.0, 0.0, 0.0), start_vel, (0.0, 0.0, 0.0)), env)
    for _ in range(3000):  # 30 s at 100 Hz
        ref = limit(ref_step(ref, goal, p, 0.01), env)
        assert math.hypot(ref.vel[0], ref.vel[1]) <= env.v_max * (1 + 1e-12)
        assert abs(ref.vel[2]) <= env.r_max and max(abs(a) for a in ref.acc[:2]) <= env.a_max
        assert abs(ref.acc[2]) <= env.r_acc_max


def _with(tmp_path, **edits) -> object:
    text = DAEMON.read_text()
    for key, value in edits.items():
        section, k = key.split(".")
        block = re.search(rf"^\[{section}\].*?(?=^\[|\Z)", text, flags=re.M | re.S)
        new_block = re.sub(rf"^{k} = .*$", f"{k} = {value}", block.group(0), flags=re.M)
        text = text.replace(block.group(0), new_block)
    text = text.replace('vehicle = "vehicles/', f'vehicle = "{ROOT}/configs/vehicles/')
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("edits, fragment", [
    ({"reference_model.v_max": "1.5"}, "[reference_model] v_max: must not exceed [envelope] v_max = 1"),
    ({"reference_model.r_max_deg_s": "45.0"}, "[reference_model] r_max_deg_s: must not exceed [envelope] r_max_deg_s = 30"),
    ({"envelope.radius_m": "-1.0"}, "[envelope] radius_m: must be a finite number in (0, 1e+06]"),
    ({"envelope.home": "[1.0]"}, "[envelope] home: must be finite numbers of shape [2]"),
    ({"watchdog.nav_rate_window_s": "0.001"}, "[watchdog] nav_rate_window_s: must hold at least 5 nav samples"),
])
def test_config_envelope_checks(tmp_path, edits, fragment):
    with pytest.raises(ConfigError) as e:
        load_daemon(_with(tmp_path, **edits))
    assert fragment in str(e.value) and "c.toml" in str(e.value)


def test_rate_window_counts_over_its_window():
    w = RateWindow.over(0.2)
    for k in range(150):  # 1 kHz for 150 ms: not a whole window yet
        w = w.received(k * 0.001)
    assert w.rate(0.15) is None
    for k in range(150, 1000):
        w = w.received(k * 0.001)
    assert w.rate(1.0) == pytest.approx(1000.0, rel=0.01)
    # a 50 ms stall is not a slow stream
    for k in range(1050, 1200):
        w = w.received(k * 0.001)
    assert w.rate(1.2) > 700.0
    # a drop to 200 Hz is seen within one window
    t = 1.2
    while t < 1.45:
        w = w.received(t)
        t += 0.005
    assert w.rate(1.45) == pytest.approx(200.0, rel=0.1)
    # and silence is rate 0
    assert w.rate(5.0) == 0.0


def test_slow_nav_fails_safe_and_recovers_only_after_recovery_s():
    d = load_daemon(DAEMON)
    cfg = make_core_config(d, min_nav_rate_hz=352.0)
    w = d.watchdog
    state, fresh, rate, t = CoreState(), Freshness(), RateWindow.over(w.nav_rate_window_s), 0.0
    seq = 0

    def run(until, nav_period, requests=()):
        nonlocal state, fresh, rate, t, seq
        outs, next_nav = [], t
        while t < until - 1e-12:
            if t >= next_nav - 1e-12:
                seq += 1
                fresh, rate = fresh.received(t, w.nav_timeout_s), rate.received(t)
                next_nav += nav_period
            nav = Nav(Env("nav", seq, t), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            state, out = tick(state, Inputs(t, nav, fresh, None, -math.inf, Freshness(), tuple(requests), False,
                                            rate.rate(t)), cfg)
            requests = ()
            outs.append((t, state.mode, state.reason, out))
            t += cfg.dt
        return outs

    run(0.5, 0.001)
    out = run(0.501, 0.001, requests=((1, "arm"),))
    assert out[-1][1] == modes.HOLD
    # nav at 200 Hz: fresh by the timeout (5 ms < 20 ms), too slow by the certificate
    outs = run(1.0, 0.005)
    t_fs = next(tt for tt, m, _, _ in outs if m == modes.FAILSAFE)
    assert t_fs - 0.501 <= w.nav_rate_window_s + 0.01
    assert next(r for _, m, r, _ in outs if m == modes.FAILSAFE) == "navigation rate below the certified minimum"
    assert all(o.alloc.tau == (0.0, 0.0, 0.0) for tt, m, _, o in outs if m == modes.FAILSAFE)
    # back to 1 kHz: HOLD once the rate has been good for recovery_s, not before
    outs = run(3.0, 0.001)
    t_hold = next(tt for tt, m, _, _ in outs if m == modes.HOLD)
    assert w.recovery_s <= t_hold - 1.0 <= w.nav_rate_window_s + w.recovery_s + 0.01
    # at the certified minimum itself, nothing happens
    outs = run(5.0, 1 / 352)
    assert {m for _, m, _, _ in outs} == {modes.HOLD}
    # slow again, disarmed: arming is refused, with the numbers
    run(5.5, 0.005)
    run(5.501, 0.005, requests=((2, "disarm"),))
    out = run(5.502, 0.005, requests=((3, "arm"),))
    assert out[-1][1] == modes.STANDBY
    assert out[-1][3].replies[0][1] is False and "below the certified 352 Hz" in out[-1][3].replies[0][2]
