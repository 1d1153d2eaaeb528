"""Depth through the MAVLink chain (issue 11), all real processes: the 4-DOF daemon
(configs/controller.bluerov2_4dof.toml) -> bridge (the 4-DOF Heavy: channel 3 driven, 4-vector nav)
-> MAVLink -> the plant's ArduSub face (vectored_6dof, quadratic thrust, dead zone, 35 ms nav delay)
-> bridge -> daemon, in MANUAL: phtrack holds depth itself against 2 N of buoyancy.
Measured from the plant's ground truth (`truth`), not from the nav the loop sees.
"""

from __future__ import annotations

import time

import pytest

from bench.ardusub import ArduSubChain, measure_goto
from clients.launch import free_port, wait_for


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """One chain for the module: the dive test leaves the vehicle held at depth, which is where the daemon-kill test
    needs it (run alone, that test dives first), and the kill test, which ends the chain, comes last."""
    c = ArduSubChain(tmp_path_factory.mktemp("ardusub_depth"), f"d{free_port()}", four_dof=True)
    yield c
    c.close()


def test_dive_holds_depth_and_a_goto_at_depth_keeps_it(chain):
    # armed before the face's current comes on (bench.ardusub.FOUR_DOF_CURRENT_ON_S), which it does during the dive.
    # 5 m and 3 m: the dive and the move each reach the reference's top speed (heave_v_max 0.656 m/s, v_max 0.641 m/s)
    # and hold after it as the 10 m ones of `phtrack bench ardusub` (README) do, in half the time
    chain.arm_before_the_current()
    wait_for(lambda: chain.truth and len(chain.truth[-1][1]) == 4, 10, "4-DOF truth from the plant")
    dive = measure_goto(chain, 0.0, 0.0, 0.0, hold_s=4.0, depth=5.0)
    print(f"\ndive 0 -> 5 m through the face: {dive}")
    assert dive["t_5cm_s"] is not None and dive["t_5cm_s"] < 30.0
    assert dive["overshoot_m"] < 0.05
    assert dive["peak_heave_m_s"] > 0.6, dive  # at the reference's top speed, as in a longer dive
    # the integral action carries the buoyancy: no steady-state depth error (over the 2 s of hold measured)
    assert abs(dive["depth_hold_mean_m"]) < 0.005 and dive["depth_hold_max_m"] < 0.02, dive
    assert dive["saturated_share"] <= 0.02
    move = measure_goto(chain, 3.0, 0.0, 0.0, hold_s=3.0, depth=5.0)
    print(f"3 m north at 5 m depth through the face: {move}")
    assert move["t_5cm_s"] is not None and move["t_5cm_s"] < 20.0
    assert move["peak_speed_m_s"] > 0.55, move  # near the top speed (0.641 m/s), as in a longer move
    assert move["depth_move_max_m"] < 0.02 and move["depth_hold_rms_m"] < 0.01, move
    assert move["cross_track_max_m"] < 0.05 and move["heading_move_max_deg"] < 2.0
    assert move["saturated_share"] <= 0.02


def test_daemon_killed_gives_neutral_throttle_and_the_buoyant_vehicle_rises(chain):
    assert chain.cli("arm").returncode == 0  # already armed after the dive test: "already armed", exit 0
    wait_for(lambda: chain.truth and len(chain.truth[-1][1]) == 4, 10, "4-DOF truth from the plant")
    # held where the dive test left it (5 m down); on a fresh chain, dive to 3 m first
    here = chain.truth[-1][1]
    goal = max(3.0, here[2])
    measure_goto(chain, here[0], here[1], 0.0, hold_s=2.0, depth=goal)
    held = chain.truth[-1][1][2]
    assert abs(held - goal) < 0.05
    t_kill = time.monotonic()
    chain.daemon.proc.kill()  # SIGKILL: no clean exit
    # the bridge: commands stale -> neutral sticks (throttle 1500) at once, then on_stale (disarm): no heave thrust,
    # and 2 N of buoyancy lift the vehicle (the usual ROV failsafe)
    wait_for(lambda: any(not s["commands_fresh"] for t, s in chain.bridge_status if t > t_kill), 5, "commands stale at the bridge")
    wait_for(lambda: any(not s["vehicle_armed"] for t, s in chain.bridge_status if t > t_kill), 10, "the vehicle disarmed")
    rising = wait_for(lambda: next((eta for t, eta, nu in reversed(chain.truth) if t > t_kill + 1.0 and eta[2] < held - 0.1
                                    and nu[2] < 0.0), None), 20, "the vehicle rising")
    assert rising[2] < held - 0.1
