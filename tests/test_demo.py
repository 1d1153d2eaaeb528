"""The one-command demo and lockstep: the three real processes plus the CLI and recorder.

Bounds, paper scenario: the tracking errors stay below 1.3e-4 m and rad, twice the measured
worst (6.53e-05 m, surge; the model is exact and the loop is deterministic at 500 Hz), and the
integral action removes them by the end (below 1e-6). Realistic scenario (issue 15: noise,
latency, 50 Hz nav, 20 % mismatch, current, waves; tuned gains): no DOF saturated for more
than 1 % of the ticks, and the errors over t >= 5 s within the paper's own figures (surge
0.2 m, sway 0.08 m, yaw 12 deg); measured 4.7 cm, 3.3 cm, 0.85 deg, nothing saturated.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from clients.demo import run_demo
from clients.record import read_log, run_from_log
from service import bus

from conftest import ROOT


PAPER_T_END = 100.0  # s: the paper's manoeuvre is over at 90 s (yaw blend 80-90 s); CI's `phtrack demo` runs all 120 s


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """The paper's demo here (to 100 s) and, at the same time, `phtrack demo --scenario realistic` as a user
    runs it (lockstep owes nothing to timing: the two share the machine, in little more wall time
    than the longer one alone)."""
    out, real = tmp_path_factory.mktemp("demo"), tmp_path_factory.mktemp("realistic")
    p = subprocess.Popen([sys.executable, "-m", "clients.cli", "demo", "--scenario", "realistic", "--out", str(real)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        summary = run_demo(out, 500.0, PAPER_T_END, quiet=True)
        text, _ = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    return (out, summary), (real, p.returncode, text)


@pytest.fixture(scope="module")
def demo(demos):
    return demos[0]


def test_the_realistic_scenario_with_tuned_gains_tracks_within_the_papers_figures(demos):
    real, code, text = demos[1]
    print("\n" + text[-1200:])
    assert code == 0, text
    s = json.loads((real / "summary.json").read_text())
    assert s["scenario"] == "realistic" and s["control_rate_hz"] == 50.0 and s["final_mode"] == "ACTIVE"
    assert all(p <= 1.0 for p in s["saturated_pct"]) and len(s["saturated_pct"]) == 3, s["saturated_pct"]
    bounds = {"surge": 0.2, "sway": 0.08, "yaw": 12.0 * 3.141592653589793 / 180.0}
    for dof, bound in bounds.items():
        assert s["dof"][dof]["max_abs_error"] < bound, (dof, s["dof"][dof])
    assert len(list(real.glob("fig*.png"))) == 7

def test_demo_tracks_the_manoeuvre_under_a_current(demo):
    out, summary = demo
    assert summary["diverged"] is False and summary["final_mode"] == "ACTIVE"
    for dof in ("surge", "sway", "yaw"):
        d = summary["dof"][dof]
        # lockstep is deterministic: 2x the measured worst (6.53e-05 m, surge) bounds every DOF
        assert d["max_abs_error"] < 1.3e-4 and abs(d["final_error"]) < 1e-6 and d["peak_force"] > 5.0
    assert summary["speed_up"] > 1.0  # lockstep is faster than real time
    assert len(list(out.glob("fig*.png"))) == 7
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["dof"] == summary["dof"] and "wall_s" in on_disk and "saturated_time_s" in on_disk


def test_plot_from_the_recording(demo, tmp_path):
    out, summary = demo
    r = subprocess.run([sys.executable, "-m", "clients.cli", "plot", str(out / "demo.mcap"), "--out", str(tmp_path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert len(list(tmp_path.glob("fig*.png"))) == 7
    again = json.loads((tmp_path / "summary.json").read_text())
    assert again["dof"] == summary["dof"]  # the same recording, judged the same way


def test_plot_refuses_what_is_not_a_log(tmp_path):
    bad = tmp_path / "x.log"
    bad.write_bytes(b"not a log")
    r = subprocess.run([sys.executable, "-m", "clients.cli", "plot", str(bad), "--out", str(tmp_path / "o")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not an MCAP file" in r.stderr and "Traceback" not in r.stderr


def _trajectory(log):
    header, samples = read_log(log)
    key = bus.Keys(header["vehicle"]).nav
    return [(n.eta, n.nu) for n in (bus.decode_nav(p) for _, k, p in samples if k == key)]


def test_lockstep_runs_are_bit_identical(demos, tmp_path):
    # lockstep owes nothing to timing: a second run, here alone, of what the fixture's realistic run did beside the
    # paper's demo (another load, other timing) must agree with it to the bit, over the 20 s it runs (the rest of a
    # run cannot change its start). The realistic scenario: nav noise, latency and wave forces come from the plant's
    # seeded generator
    real, code, text = demos[1]
    assert code == 0, text
    r = subprocess.run([sys.executable, "-m", "clients.cli", "demo", "--scenario", "realistic", "--out", str(tmp_path / "b"),
                        "--t-end", "20"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    ta, tb = _trajectory(real / "demo.mcap"), _trajectory(tmp_path / "b" / "demo.mcap")
    assert len(tb) == int(20.0 * 50) + 1 and len(ta) == int(120.0 * 50) + 1
    assert ta[:len(tb)] == tb  # every nav sample, to the last bit
    ra, _ = run_from_log(real / "demo.mcap")
    rb, _ = run_from_log(tmp_path / "b" / "demo.mcap")
    assert len(rb.data) > 0.99 * 20.0 * 50 and (ra.data[:len(rb.data)] == rb.data).all()  # and every command and reference


def test_demo_interrupted_leaves_no_children(tmp_path):
    import signal
    import time

    out = tmp_path / "interrupted"
    p = subprocess.Popen([sys.executable, "-m", "clients.cli", "demo", "--out", str(out)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    deadline = time.monotonic() + 60
    for line in p.stdout:  # wait until the lockstep run is under way
        lines.append(line)
        if "simulated" in line and "t =" in line or time.monotonic() > deadline:
            break
    p.send_signal(signal.SIGINT)
    rest, _ = p.communicate(timeout=30)
    assert p.returncode == 130, "".join(lines) + rest
    assert "interrupted; children stopped" in rest
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(out) not in ps and "phtrack-demo-" not in ps  # the recorder's and the children's argument
