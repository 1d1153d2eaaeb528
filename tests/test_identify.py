"""`phtrack identify` on the plant's ArduSub face: a fit in newtons that does not depend on the step size.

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


class Identified:
    """Three vehicles (faces) identified at once: +-100 us and +-200 us steps of the 3-DOF Heavy, and +-150 us of the
    4-DOF one (heave). The same figures as one after the other (each sample is labelled with the input its own vehicle
    reported, and the plant keeps to real time through a stall), in a third of the time. Each run is waited for only
    when a test asks for it: the 3-DOF runs end ~8 s before the 4-DOF one (4 DOFs to step), and the tests that need
    only them, or none, run meanwhile. identified[name] -> (exit code, output, vehicle file)."""

    JOBS = {"100": ("--step-pwm", "100"), "200": ("--step-pwm", "200"),
            "heave": ("--step-pwm", "150", "--vehicle", str(ROOT / "configs/vehicles/bluerov2_heavy_4dof.toml"))}

    def __init__(self, tmp):
        self.faces, self.runs, self.done, self._waiters = {}, {}, {}, {}
        try:
            for name in self.JOBS:
                (tmp / name).mkdir()
                self.faces[name] = _face4(tmp / name) if name == "heave" else face(tmp / name)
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
            text, _ = proc.communicate(timeout=180)
        except subprocess.TimeoutExpired:
            proc.kill()
            text, _ = proc.communicate()
            text += "\n(identify killed after 180 s)"
        self.faces[name][0].stop()
        self.done[name] = (proc.returncode, text, out)

    def __getitem__(self, name: str) -> tuple[int, str, Path]:
        self._waiters[name].join(200)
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
    r = subprocess.run([sys.executable, "-m", "clients.cli", "tune", "--vehicle", str(vehicle), "--current", "0.1",
                        "--base", str(ROOT / "configs/controller.bluerov2.toml"), "--out", str(tuned)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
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
