"""ArduSub SITL's own vehicle behind the face, all real processes (daemon -> bridge -> MAVLink -> face): issue 22.

configs/sim.ardusub_sitl_4dof.toml is SIM_Submarine's vehicle (10.5 kg, no added mass, +-1 thruster factors, drag
4-7x below the BlueROV2 file's). With the files shipped for it, the 10 m diagonal with a 90 degree turn that ran away
on a real SITL with the BlueROV2 files arrives; and with the BlueROV2 file's gains and the paper's drag term (the
runaway's ingredients), the runaway monitor stops it through the bus. Measured from the plant's truth.
"""

from __future__ import annotations

import math
import time

from bench.ardusub import ArduSubChain, measure_goto
from clients.launch import wait_for

from conftest import ROOT

SITL_SIM = ROOT / "configs" / "sim.ardusub_sitl_4dof.toml"
SITL_CONTROLLER = ROOT / "configs" / "controller.ardusub_sitl_4dof.toml"
SITL_VEHICLE = ROOT / "configs" / "vehicles" / "ardusub_sitl_4dof.identified.toml"
BLUEROV2_CONTROLLER = ROOT / "configs" / "controller.bluerov2_4dof.toml"


def _chain(tmp_path, name, daemon_base, **kw):
    return ArduSubChain(tmp_path, name, four_dof=True, daemon_base=daemon_base, sim_base=SITL_SIM,
                        vehicle=SITL_VEHICLE if daemon_base == SITL_CONTROLLER else None,
                        daemon_overrides={"watchdog.nav_rate_window_s": "1.0", **kw.pop("daemon_overrides", {})}, **kw)


def test_the_sitl_files_fly_the_diagonal_with_a_turn_that_ran_away(tmp_path):
    chain = _chain(tmp_path, f"sitl{time.monotonic_ns() % 10**6}", SITL_CONTROLLER)
    try:
        assert chain.cli("arm").returncode == 0  # at the surface: it holds at the envelope's 0.5 m
        dive = measure_goto(chain, 0.0, 0.0, 0.0, depth=10.0, hold_s=2.0, timeout_s=60.0)
        m = measure_goto(chain, 7.07, 7.07, 90.0, depth=10.0, hold_s=3.0, timeout_s=60.0)
        print(f"\ndive {dive}\ndiagonal + 90 deg {m}")
        # ArduSub GUIDED on the real SITL: dive 8.9 s, the diagonal 14.3 s to 5 cm with 16.1 cm of overshoot
        assert m["t_5cm_s"] < 14.3 and m["overshoot_m"] < 0.05 and m["heading_max_deg"] < 2.0, m
        assert dive["t_5cm_s"] < 20.0 and dive["overshoot_m"] < 0.05, dive
        assert not any(s["mode"] == "FAILSAFE" for _, s in chain.status), {s["reason"] for _, s in chain.status}
    finally:
        chain.close()


def test_the_runaway_monitor_stops_the_papers_drag_term_through_the_bus(tmp_path):
    """The BlueROV2 gains with eq (19)'s drag at the measured velocity, on SITL's vehicle: it runs away (it circles the
    goal at ~1.7 m/s on the in-process chain, tests/test_runaway.py); the daemon goes FAILSAFE "runaway: ..." within
    3 s of the goto and the neutral vehicle stops."""
    chain = _chain(tmp_path, f"run{time.monotonic_ns() % 10**6}", BLUEROV2_CONTROLLER,
                   daemon_overrides={"gains.drag_at": '"measured"'})
    try:
        assert chain.cli("arm").returncode == 0
        wait_for(lambda: chain.truth and abs(chain.truth[-1][1][2] - 0.5) < 0.05, 20.0, "holding at 0.5 m")
        t0 = time.monotonic()  # the dive and the diagonal in one goto: the dive alone runs away too (heave 1.7 m/s)
        r = chain.cli("goto", "7.07", "7.07", "90", "--depth", "10")
        assert r.returncode == 0, r.stdout + r.stderr
        t_fs, st = wait_for(lambda: next(((t, s) for t, s in list(chain.status) if t >= t0 and s["mode"] == "FAILSAFE"), None),
                            10.0, "the runaway's FAILSAFE")
        assert st["reason"].startswith("runaway:") and t_fs - t0 < 3.0, (t_fs - t0, st["reason"])
        wait_for(lambda: chain.truth[-1][0] > t_fs + 3.0, 10.0, "3 s of truth after it")
        speed = math.hypot(*chain.truth[-1][2][:2])
        print(f"\nFAILSAFE {t_fs - t0:.2f} s after the goto ({st['reason']}); speed 3 s later {speed:.3f} m/s")
        assert speed < 0.3 and chain.status[-1][1]["mode"] == "FAILSAFE"  # latched: nav is fine, it waits for an arm
    finally:
        chain.close()
