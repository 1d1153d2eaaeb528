"""`phtrack identify` on the plant's ArduSub face: a fit in newtons that does not depend on the step size, and
(issue 22) a heave fit that is not made against the surface: from the surface of ArduSub SITL's vehicle (the face
with its surface) identify dives first; told not to, it refuses the fit and writes nothing.

The face drives the BlueROV2 Heavy (von Benzon et al.) through ArduSub's vectored mixing and
the thrusters' quadratic, dead-zoned curve. Fitted in thrust units through the same chain,
+-100 us and +-200 us steps must give the same model and the truth, mass, linear and quadratic
damping, within about twice what four runs measured (the bounds are next to the asserts). Each
nav sample is labelled with the input the vehicle reported (RC_CHANNELS, on its own clock).
"""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest

from bench.ardusub import ArduSubChain, measure_goto
from clients.identify import fit_dof
from clients.launch import ROOT, Process, configure, free_port, wait_for
from service.config import load_vehicle

TRUTH_M = (19.86, 20.62, 0.592)
TRUTH_D2 = (141.0, 217.0, 1.5)
TRUTH_D1 = (13.7, 0.0, 0.0)
# N s/m (N m s/rad in yaw). Sway's and yaw's linear damping is zero in the truth and trades against the
# quadratic term over the small speed range of a +-100 us step: CI fitted d1 1.55 with d2 209 in sway, the
# same damping force within 0.3 N at 0.2 m/s; the bound is on that trade, not 2x the 0.10 first measured
D1_TOLERANCE = (1.5, 2.5, 0.1)


def test_fit_dof_recovers_a_known_model():
    import numpy as np

    m, d1, d2 = 0.2, 0.15, 1.2
    t = np.arange(0.0, 12.0, 0.02)
    u = np.where(t < 3, 0.25, np.where(t < 6, 0.0, np.where(t < 9, -0.25, 0.0)))
    v = np.zeros_like(t)
    for k in range(1, len(t)):  # fine Euler integration of the true model
        h, vv = (t[k] - t[k - 1]) / 50, v[k - 1]
        for _ in range(50):
            vv += h * (u[k - 1] - d1 * vv - d2 * abs(vv) * vv) / m
        v[k] = vv
    f = fit_dof(t, u, v)
    assert abs(f["m"] - m) / m < 0.05 and abs(f["d1"] - d1) / d1 < 0.1 and abs(f["d2"] - d2) / d2 < 0.05
    assert f["nrmse"] < 0.02


def face(tmp_path, *params):
    zp, mp = free_port(), free_port()
    cfg = configure(ROOT / "configs/sim.bluerov2.toml", tmp_path, f"idt{mp}", zp, (free_port(),), **{"disturbance.current_on_s": "1e6"})
    plant = Process(["sim", "--mavlink", f"tcpin:127.0.0.1:{mp}", "--config", str(cfg), *params])
    wait_for(lambda: any("ArduSub face" in ln for ln in plant.lines), 30, "the plant's ArduSub face")
    return plant, mp


def _identify_args(port, out, *args):
    return [sys.executable, "-m", "clients.cli", "identify", "--mavlink", f"tcp:127.0.0.1:{port}", "--out", str(out),
            "--step-s", "2", *args]


def identify(port, out, *args, timeout=180):
    return subprocess.run(_identify_args(port, out, *args), cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _face4(tmp_path):
    zp, mp = free_port(), free_port()
    cfg = configure(ROOT / "configs/sim.bluerov2_4dof.toml", tmp_path, f"idh{mp}", zp, (free_port(),),
                    **{"disturbance.current_on_s": "1e6", "sim.start": "[0.0, 0.0, 20.0, 0.0]"})
    plant = Process(["sim", "--mavlink", f"tcpin:127.0.0.1:{mp}", "--config", str(cfg)])
    wait_for(lambda: any("ArduSub face" in ln for ln in plant.lines), 30, "the plant's ArduSub face")
    return plant, mp


def _face_sitl(tmp_path):
    """The face with ArduSub SITL's own vehicle and its surface (configs/sim.ardusub_sitl_4dof.toml), at the surface."""
    zp, mp = free_port(), free_port()
    cfg = configure(ROOT / "configs/sim.ardusub_sitl_4dof.toml", tmp_path, f"ids{mp}", zp, (free_port(),))
    plant = Process(["sim", "--mavlink", f"tcpin:127.0.0.1:{mp}", "--config", str(cfg)])
    wait_for(lambda: any("ArduSub face" in ln for ln in plant.lines), 30, "the plant's ArduSub face")
    return plant, mp


class Identified:
    """Three vehicles (faces) identified at once: +-100 us and +-200 us steps of the 3-DOF Heavy, and +-150 us of the
    4-DOF one (heave). The same figures as one after the other (each sample is labelled with the input its own vehicle
    reported, and the plant keeps to real time through a stall), in a third of the time. Each run is waited for only
    when a test asks for it: the 3-DOF runs end ~8 s before the 4-DOF one (4 DOFs to step), and the tests that need
    only them, or none, run meanwhile. identified[name] -> (exit code, output, vehicle file)."""

    SITL = ("--step-pwm", "150", "--vehicle", str(ROOT / "configs/vehicles/ardusub_sitl_4dof.toml"))
    JOBS = {"100": ("--step-pwm", "100"), "200": ("--step-pwm", "200"),
            "heave": ("--step-pwm", "150", "--vehicle", str(ROOT / "configs/vehicles/bluerov2_heavy_4dof.toml")),
            "surface": (*SITL, "--depth", "0"), "dive": SITL}

    def __init__(self, tmp):
        self.faces, self.runs, self.done, self._waiters = {}, {}, {}, {}
        try:
            for name in self.JOBS:
                (tmp / name).mkdir()
                self.faces[name] = (_face4(tmp / name) if name == "heave" else _face_sitl(tmp / name)
                                    if name in ("surface", "dive") else face(tmp / name))
            for name, args in self.JOBS.items():
                out = tmp / f"identified_{name}.toml"
                self.runs[name] = (out, subprocess.Popen(_identify_args(self.faces[name][1], out, *args), cwd=ROOT, text=True,
                                                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
                # its face stopped as soon as the run ends, not when a test asks: an idle face still steps at 1 kHz
                self._waiters[name] = threading.Thread(target=self._wait, args=(name,), daemon=True)
                self._waiters[name].start()
        except BaseException:
            self.close()
            raise

    def _wait(self, name: str) -> None:
        out, proc = self.runs[name]
        try:
            text, _ = proc.communicate(timeout=240)
        except subprocess.TimeoutExpired:
            proc.kill()
            text, _ = proc.communicate()
            text += "\n(identify killed after 180 s)"
        self.faces[name][0].stop()
        self.done[name] = (proc.returncode, text, out)

    def __getitem__(self, name: str) -> tuple[int, str, Path]:
        self._waiters[name].join(260)
        assert name in self.done, f"identify {name}: no result"
        return self.done[name]

    def close(self) -> None:
        for _, proc in self.runs.values():
            if proc.poll() is None:
                proc.kill()
        for t in self._waiters.values():
            t.join(10)
        for plant, _ in self.faces.values():
            plant.stop()


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    ids = Identified(tmp_path_factory.mktemp("identify"))
    yield ids
    ids.close()


def test_identify_agrees_at_two_step_sizes(identified):
    fits = []
    for name in ("100", "200"):
        code, text, out = identified[name]
        assert code == 0, text
        assert "NRMSE" in text
        print("".join(ln for ln in text.splitlines(keepends=True) if "NRMSE" in ln), end="")
        v = load_vehicle(out)  # a valid vehicle file, thrusters included
        assert len(v.thrusters) == 4
        fits.append(v)
    small, large = fits
    for i in range(3):
        m1, m2 = small.model.M[i, i], large.model.M[i, i]
        q1, q2 = small.model.D.speed[i, i], large.model.D.speed[i, i]
        l1, l2 = small.model.D.linear[i, i], large.model.D.linear[i, i]
        print(f"DOF {i}: m {m1:.3f} / {m2:.3f} (truth {TRUTH_M[i]}), d2 {q1:.3f} / {q2:.3f} (truth {TRUTH_D2[i]}), "
              f"d1 {l1:.3f} / {l2:.3f} (truth {TRUTH_D1[i]})")
        # bounds about 2x the worst of 6 runs (README): agreement 7.0 % (m, yaw), 3.7 % (d2); from the truth 6.9 % (m, yaw),
        # 3.7 % (d2), linear damping within 0.9 N s/m in surge (13.7); sway and yaw (both 0): see D1_TOLERANCE
        assert abs(m1 - m2) / m2 < 0.14 and abs(q1 - q2) / q2 < 0.06, (i, m1, m2, q1, q2)
        for m, q, lin in ((m1, q1, l1), (m2, q2, l2)):
            assert abs(m - TRUTH_M[i]) / TRUTH_M[i] < 0.14 and abs(q - TRUTH_D2[i]) / TRUTH_D2[i] < 0.07, (i, m, q)
            assert abs(lin - TRUTH_D1[i]) < D1_TOLERANCE[i], (i, lin)


def test_identify_refuses_to_move_without_navigation(tmp_path):
    plant, port = face(tmp_path, "--param", "SIM_EKF_ORIGIN_S=600")
    try:
        r = identify(port, tmp_path / "x.toml", "--nav-timeout", "3", timeout=60)
    finally:
        plant.stop()
    assert r.returncode == 2 and "no LOCAL_POSITION_NED" in r.stderr and "not arming" in r.stderr, r.stdout + r.stderr
    assert "Traceback" not in r.stderr and "armed" not in r.stdout
    assert not (tmp_path / "x.toml").exists()


@pytest.mark.parametrize("args, fragment", [(("--step-pwm", "500"), "--step-pwm"), (("--nav-timeout", "0"), "--nav-timeout"),
                                            (("--vehicle", "/nonexistent.toml"), "nonexistent")])
def test_identify_bad_arguments_are_one_line(tmp_path, args, fragment):
    r = identify(free_port(), tmp_path / "x.toml", *args, timeout=60)
    assert r.returncode == 2 and fragment in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_fit_dof_with_an_offset_recovers_the_net_buoyancy():
    import numpy as np

    m, d1, d2, b = 32.18, 33.0, 190.0, -2.0  # the Heavy in heave, 2 N buoyant
    t = np.arange(0.0, 12.0, 0.02)
    u = np.where(t < 3, 30.0, np.where(t < 6, 0.0, np.where(t < 9, -30.0, 0.0)))
    v = np.zeros_like(t)
    for k in range(1, len(t)):
        h, vv = (t[k] - t[k - 1]) / 50, v[k - 1]
        for _ in range(50):
            vv += h * (u[k - 1] + b - d1 * vv - d2 * abs(vv) * vv) / m
        v[k] = vv
    f = fit_dof(t, u, v, offset=True)
    assert abs(f["m"] - m) / m < 0.05 and abs(f["d2"] - d2) / d2 < 0.05 and abs(f["b"] - b) < 0.3, f
    assert f["nrmse"] < 0.02
    assert fit_dof(t, u, v)["b"] == 0.0  # without the offset: none


def test_samples_out_of_time_order_are_dropped_before_the_fit():
    # a repeated or reordered LOCAL_POSITION_NED has no derivative (np.gradient divides by dt = 0; the fit
    # then failed with "SVD did not converge" after a stall)
    from clients.identify import in_time_order

    rows = [(0.00, 1.0, 0.0), (0.02, 1.0, 0.1), (0.02, 1.0, 0.1), (0.01, 1.0, 0.05), (0.04, 1.0, 0.2)]
    data, dropped = in_time_order(rows)
    assert dropped == 2 and data[:, 0].tolist() == [0.0, 0.02, 0.04]
    assert in_time_order([])[0].shape == (0, 3)


def test_identify_tune_fly_reaches_a_ten_metre_goal_within_5_cm(identified, tmp_path):
    """Issue 15's chain on the ArduSub face, from a vehicle nobody told phtrack about: the model
    `phtrack identify` fitted (the +-100 us run above), `phtrack tune` on it for ArduSub's 50 Hz nav
    with 60 ms delay, then the daemon with the tuned file through the bridge. README, "From an
    unknown vehicle to tracking", gives the same commands."""
    code, text, vehicle = identified["100"]
    assert code == 0 and vehicle.is_file(), text
    tuned = tmp_path / "controller.identified.toml"
    # certified over what identify can be off by: the worst of 6 runs was 7 % in mass and 4 % in drag (README), x 1.25
    r = subprocess.run([sys.executable, "-m", "clients.cli", "tune", "--vehicle", str(vehicle), "--current", "0.1",
                        "--drag-range", "0.8", "1.25", "--mass-range", "0.8", "1.25",
                        "--base", str(ROOT / "configs/controller.bluerov2.toml"), "--out", str(tuned)],
                       cwd=ROOT, capture_output=True, text=True, timeout=240)
    print("\n" + r.stdout)
    assert r.returncode == 0 and tuned.is_file(), r.stderr
    chain = ArduSubChain(tmp_path, f"itf{free_port()}", daemon_base=tuned)
    try:
        assert chain.cli("arm").returncode == 0
        wait_for(lambda: chain.truth and chain.status[-1][1]["mode"] == "HOLD", 10, "HOLD after arming")
        m = measure_goto(chain, 10.0, 0.0, 0.0, hold_s=3.0, timeout_s=60.0)
    finally:
        chain.close()
    print(f"identify -> tune -> fly, 10 m goto on the face: {m}")
    assert m["t_5cm_s"] is not None and m["overshoot_m"] < 0.05 and m["cross_track_max_m"] < 0.05, m
    assert m["hold_rms_m"] is None or m["hold_rms_m"] < 0.05, m


def test_identify_steps_heave_on_a_4_dof_vehicle(identified):
    code, text, out = identified["heave"]
    assert code == 0, text
    assert "heave" in text and "net buoyancy" in text
    v = load_vehicle(out)
    assert v.n == 4 and len(v.thrusters) == 8
    m, q = v.model.M[2, 2], v.model.D.speed[2, 2]
    print(f"\nheave: m {m:.3f} (truth 32.18), d2 {q:.3f} (truth 190), d1 {v.model.D.linear[2, 2]:.3f} (truth 33), "
          f"net buoyancy {v.net_buoyancy_n:.3f} N (truth -2)")
    # about 2x the worst of 6 runs (README): m 3.4 %, d2 2.1 %, d1 0.95 N s/m, net buoyancy 0.11 N
    assert abs(m - 32.18) / 32.18 < 0.07 and abs(q - 190.0) / 190.0 < 0.05 and abs(v.model.D.linear[2, 2] - 33.0) < 2.0
    assert abs(v.net_buoyancy_n + 2.0) < 0.2


# ----------------------------------------------------------------------------- issue 22: heave away from the surface


def test_identify_from_the_surface_refuses_heave_and_writes_nothing(identified):
    """ArduSub SITL's vehicle floats at 0.127 m; with --depth 0 the heave up-steps end against the surface, and
    identify says so and does not write the file (exit 1)."""
    code, text, out = identified["surface"]
    assert code == 1, text
    assert "error: poor fit: heave: the steps came to 0." in text and "of the surface" in text and "--depth" in text
    assert "not writing" in text and not out.exists()


def test_identify_dives_first_and_fits_heave_at_depth(identified):
    """From the surface, by default: a dive to 5 m, the depth held through the other steps, back to it for heave.
    The SITL vehicle's 10.5 kg, 68.98 N/(m/s)^2 and -0.627 N (configs/vehicles/ardusub_sitl_4dof.toml) are fitted."""
    code, text, out = identified["dive"]
    assert code == 0, text
    assert "diving to 5 m" in text
    v = load_vehicle(out)
    m, q, b = v.model.M[2, 2], v.model.D.speed[2, 2], v.net_buoyancy_n
    print(f"\nSITL heave from 5 m: m {m:.3f} (truth 10.5), d2 {q:.3f} (truth 68.98), net buoyancy {b:.3f} N (truth -0.627)")
    # one run: m +2.8 %, d2 -0.5 %, b 0.013 N; at the surface the same steps gave m 8.31, b -0.29
    assert abs(m - 10.5) / 10.5 < 0.08 and abs(q - 68.98) / 68.98 < 0.05 and abs(b + 0.627) < 0.1
    for i, (truth_m, truth_d2) in enumerate(((10.5, 48.28), (10.5, 62.08))):
        assert abs(v.model.M[i, i] - truth_m) / truth_m < 0.08 and abs(v.model.D.speed[i, i] - truth_d2) / truth_d2 < 0.05


def test_depth_throttle_is_a_bounded_pd():
    from clients.identify import depth_throttle

    assert depth_throttle(5.0, 0.0, 5.0, 150) == 1500
    assert depth_throttle(0.0, 0.0, 5.0, 150) == 1350  # shallow: down, at the bound (throttle below neutral pushes down)
    assert depth_throttle(10.0, 0.0, 5.0, 150) == 1650
    assert depth_throttle(4.9, 0.3, 5.0, 150) == 1500 - round(300.0 * 0.1 - 400.0 * 0.3)  # moving down fast: brake


def test_fit_problems_name_the_dof_value_and_bound():
    from clients.identify import fit_problems

    good = {"m": 10.0, "d1": 0.1, "d2": 50.0, "b": 0.0, "delay_s": 0.046, "nrmse": 0.01, "samples": 400, "v_max": 0.7}
    assert fit_problems({"surge": good, "heave": good}, min_depth=4.8) == []
    # issue 22's fit from the surface: 192 ms, NRMSE 0.156, up-steps ending at 0.13 m
    bad = dict(good, delay_s=0.192, nrmse=0.156)
    problems = fit_problems({"surge": good, "heave": bad}, min_depth=0.13, vehicle_problems=["x: implausible"])
    assert problems == ["heave: NRMSE 0.156, over 0.1: the fitted model does not reproduce the motion",
                        "heave: fitted delay 192 ms, over 150 ms: no estimator lags that much; the motion was not free",
                        "heave: the steps came to 0.13 m of the surface (under 0.5 m): an up-step there ends against it; "
                        "identify deeper (--depth)", "x: implausible"]
