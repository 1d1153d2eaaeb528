"""The controller on the ArduSub chain, all real processes: daemon -> bridge -> MAVLink -> the
plant's ArduSub face (quadratic thrust, dead zone, 35 ms nav delay) -> bridge -> daemon.

A 5 m goto (at the reference's top speed for most of it) tracks without chatter; the controller follows what happens to the vehicle
behind its back (another GCS puts it in GUIDED, disarms it, or drives its sticks): it
leaves ACTIVE with the reason, winds nothing up, and comes back without a lurch.
Measured from the plant's ground truth (`truth`), not from the nav the loop sees.
"""

from __future__ import annotations

import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bench.ardusub import ArduSubChain, measure_goto
from clients.ardusub import MODES
from clients.launch import free_port, wait_for

from test_ardusub_face import Gcs


@pytest.fixture
def chain(tmp_path, request):
    gcs_port = free_port()
    c = ArduSubChain(tmp_path, f"t{abs(hash(request.node.name)) % 10**7}", plant_args=("--mavlink", f"tcpin:127.0.0.1:{gcs_port}"),
                     sim_overrides=getattr(request, "param", {}))
    c.gcs_port = gcs_port
    yield c
    c.close()


def status_after(chain, t0, pred, timeout, what):
    return wait_for(lambda: next(((t, s) for t, s in list(chain.status) if t >= t0 and pred(s)), None), timeout, what)


def test_a_goto_tracks_without_chatter(chain):
    t_arm = time.monotonic()
    assert chain.cli("arm").returncode == 0
    wait_for(lambda: chain.truth and chain.status[-1][0] > time.monotonic() - 0.1 and chain.status[-1][0] > t_arm + 3.0, 10,
             "3 s of holding after arming")
    held = [s for t, s in chain.status if t >= t_arm and s["mode"] == "HOLD"]
    assert held and not any(any(s["saturated"]) for s in held), "a saturating burst after arming"
    assert max(max(abs(x) for x in s["tau"]) for s in held) < 10.0
    # 5 m, most of it at the top speed (v_max 0.641 m/s), where chatter showed; `phtrack bench ardusub` flies 10 m
    m = measure_goto(chain, 5.0, 0.0, 0.0, hold_s=5.0)
    print(f"\n5 m goto on the face: {m}")
    assert m["t_5cm_s"] is not None and m["t_5cm_s"] < 20.0
    assert m["peak_speed_m_s"] > 0.55, m
    assert m["cross_track_max_m"] < 0.05 and m["overshoot_m"] < 0.05
    # no chatter: at most one status sample in 50 saturated after the first second, and then barely (a
    # single sample near top speed in some runs: the loop acts on 35 ms old nav), against 41 % of them
    # saturated, at +-400 us, with the linear RC map on the real firmware
    assert m["saturated_share"] <= 0.02 and m["min_fraction"] > 0.9, m
    assert m["hold_rms_m"] < 0.01


def test_a_guided_interlude_winds_nothing_up_and_the_return_holds_without_a_lurch(chain):
    assert chain.cli("arm").returncode == 0
    wait_for(lambda: chain.truth, 10, "truth")
    assert chain.cli("goto", "1", "0", "0", "--wait", "--wait-timeout", "60").returncode == 0
    qgc = Gcs(chain.gcs_port)  # another GCS, on another link of the vehicle
    try:
        t0 = time.monotonic()
        qgc.command(mav.MAV_CMD_DO_SET_MODE, 1, MODES["GUIDED"])
        _, s = status_after(chain, t0, lambda s: s["mode"] == "FAILSAFE", 5, "the controller out of ACTIVE")
        assert "GUIDED" in s["reason"], s["reason"]
        z3 = s["z3"]
        wait_for(lambda: chain.status[-1][0] > t0 + 4.0, 20, "4 s in GUIDED")  # z3 compared exactly: any wind-up shows
        assert chain.status[-1][1]["z3"] == z3 and chain.status[-1][1]["mode"] == "FAILSAFE"
        r = chain.cli("goto", "2", "0", "0")
        assert r.returncode == 1 and "GUIDED" in r.stdout, r.stdout + r.stderr
        t1 = time.monotonic()
        qgc.command(mav.MAV_CMD_DO_SET_MODE, 1, MODES["MANUAL"])
        status_after(chain, t1, lambda s: s["mode"] == "HOLD", 10, "the controller holding again")
        wait_for(lambda: chain.status[-1][0] > t1 + 3.0, 10, "3 s after the return")
        after = [s for t, s in chain.status if t >= t1]
        assert not any(any(s["saturated"]) for s in after), "a lurch: saturated after the return"
        peak = max(max(abs(x) for x in s["tau"][:2]) for s in after)
        assert peak < 30.0, peak  # a hold, not a lurch (full surge is ~130 N)
    finally:
        qgc.close()


def test_the_vehicle_disarmed_by_another_gcs_is_followed_and_re_armed(chain):
    assert chain.cli("arm").returncode == 0
    wait_for(lambda: chain.truth, 10, "truth")
    qgc = Gcs(chain.gcs_port)
    try:
        t0 = time.monotonic()
        assert qgc.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
        _, s = status_after(chain, t0, lambda s: s["mode"] == "FAILSAFE", 5, "the controller out of HOLD")
        assert "disarmed" in s["reason"], s["reason"]
        r = chain.cli("goto", "1", "0", "0")
        assert r.returncode == 1 and "disarmed" in r.stdout, r.stdout + r.stderr
    finally:
        qgc.close()
    r = chain.cli("arm")
    assert r.returncode == 0, r.stdout + r.stderr
    t1 = time.monotonic()
    status_after(chain, t1 - 1.0, lambda s: s["mode"] == "HOLD", 10, "HOLD after re-arming")
    wait_for(lambda: chain.bridge_status[-1][1]["vehicle_armed"], 10, "the vehicle armed again")
    assert chain.cli("goto", "0.5", "0", "0", "--wait", "--wait-timeout", "60").returncode == 0


def test_another_pilot_on_the_sticks_takes_the_controller_out_of_active(chain):
    assert chain.cli("arm").returncode == 0
    assert chain.cli("goto", "0.5", "0", "0").returncode == 0
    qgc = Gcs(chain.gcs_port)
    try:
        t0 = time.monotonic()
        qgc.manual = (0, 0, 500, 300)  # QGroundControl's joystick: yaw deflected, at 20 Hz
        t, s = status_after(chain, t0, lambda s: s["mode"] == "FAILSAFE", 5, "the controller out of ACTIVE")
        assert "another pilot" in s["reason"], s["reason"]
        print(f"\nanother pilot: controller out of ACTIVE {t - t0:.2f} s after its first MANUAL_CONTROL")
        assert t - t0 < 1.0
    finally:
        qgc.close()
