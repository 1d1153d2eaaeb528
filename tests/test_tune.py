"""`phtrack tune` (issue 15): PH gains from what a user knows, certified by the sampled-loop certificate.

The closed form (service/tuning.py) places a triple pole at -omega per DOF; the certificate's own
linearisation must agree with it. On the shipped vehicles at ArduSub-like nav (50 Hz, 60 ms, plant
gain 0.5-2, realistic nav noise) the tuned gains must pass an independent certificate with a 50 %
delay margin and keep the noise-driven thruster command within 5 % of each thruster's limit. A
random plausible vehicle is either tuned to that standard or refused with a TuneError naming the
DOF or the noise bound. The CLI writes a controller file the daemon loads and `phtrack stability`
certifies; `set_key` edits the base file in place.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, event, given, settings
from hypothesis import strategies as st

from clients.tune import set_key
from service.config import ConfigError, Thruster, Vehicle, load_daemon
from service.model import Damping, VesselModel
from service.stability import certify, continuous_eigenvalues, linearise, spectral_radius
from service.tuning import NavNoise, TuneError, TuneSpec, axis_gains, char_poly, command_noise, gains_for, tune

from conftest import PAPER_VEHICLE, PHTRACK, ROOT

DOF = ("surge", "sway", "yaw")
# issue 15: ArduSub-like nav into the law
RATE_HZ, DELAY_S, GAIN_RANGE = 50.0, 0.06, (0.5, 2.0)
ISSUE15_NOISE = NavNoise(position_m=0.01, heading_rad=math.radians(0.5), velocity_m_s=0.02,
                         yaw_rate_rad_s=math.radians(0.5))
NOISE_BOUND_PCT = 5.0
TOL_PCT = 1e-6  # the tuner meets the bound to ~1e-9 relative; anything more is over it


def _noise_pct(vehicle, gains, noise) -> np.ndarray:
    """Command-noise std per thruster as % of its smaller limit, recomputed from command_noise."""
    _, f = command_noise(vehicle, gains, noise)
    return 100.0 * f / np.array([min(t.max_forward_n, t.max_reverse_n) for t in vehicle.thrusters])


# ----------------------------------------------------------------------------- 1. the derivation


@settings(max_examples=200, deadline=None)
@given(m=st.floats(1e-2, 1e4), omega=st.floats(1e-2, 1e3))
def test_axis_gains_place_a_triple_pole(m, omega):
    a2, a1, a0 = char_poly(m, *axis_gains(m, omega))
    # (s + w)^3 = s^3 + 3w s^2 + 3w^2 s + w^3
    assert a2 == pytest.approx(3.0 * omega, rel=1e-9)
    assert a1 == pytest.approx(3.0 * omega**2, rel=1e-9)
    assert a0 == pytest.approx(omega**3, rel=1e-9)


def test_certificate_linearisation_agrees_with_the_closed_form(paper_vehicle):
    """M made diagonal (the DOF then decouple near rest): the certificate's continuous loop,
    built by differencing the law and the plant that run, has exactly the poles placed."""
    model = VesselModel(M=np.diag(np.diag(paper_vehicle.model.M)), D=paper_vehicle.model.D)
    lam = continuous_eigenvalues(linearise(model, gains_for(model, [1.0, 2.0, 3.0])))
    assert len(lam) == 9
    assert np.abs(lam.imag).max() < 1e-2  # a triple root splits by ~cube root of the differencing error
    got = np.sort(lam.real)
    assert got == pytest.approx([-3.0] * 3 + [-2.0] * 3 + [-1.0] * 3, abs=1e-3)
    # and the roots of the polynomial tune() reports as poles are the same
    for i, w in enumerate([1.0, 2.0, 3.0]):
        g = gains_for(model, [1.0, 2.0, 3.0])
        coeffs = char_poly(float(model.M[i, i]), g.K2[i], g.K3[i], g.D2[i], g.D3[i], g.Dd.linear[i, i])
        assert np.roots([1.0, *coeffs]).real == pytest.approx([-w] * 3, abs=1e-3)


def test_gains_for_uses_the_diagonal_mass(paper_vehicle):
    g = gains_for(paper_vehicle.model, [1.5, 2.0, 0.5])
    m = np.diag(paper_vehicle.model.M)
    assert g.K2 == pytest.approx(m * np.array([1.5, 2.0, 0.5]) ** 2 / 2)
    assert g.K3 == pytest.approx(1.0 / m)
    assert g.D2 * g.K2 == pytest.approx([1.5, 2.0, 0.5])
    assert np.all(g.D3 == 0.0)
    assert np.diag(g.Dd.linear) == pytest.approx(2.0 * m * np.array([1.5, 2.0, 0.5]))
    assert np.all(g.Dd.linear == np.diag(np.diag(g.Dd.linear))) and np.all(g.Dd.speed == 0.0)


# ----------------------------------------------------------------------------- 2. issue 15's test


@pytest.fixture(scope="module")
def issue15(paper_vehicle, bluerov2):
    spec = TuneSpec(nav_rate_hz=RATE_HZ, delay_s=DELAY_S, gain_range=GAIN_RANGE, noise=ISSUE15_NOISE)
    out = {}
    for vehicle in (paper_vehicle, bluerov2):
        result = tune(vehicle, spec)
        cert = certify(vehicle.model, result.gains, RATE_HZ, delay_s=DELAY_S, gain_range=GAIN_RANGE,
                       with_delay_margin=True)
        out[vehicle.name] = (vehicle, result, cert)
    return out


@pytest.mark.parametrize("name", ["paper_rov", "bluerov2_heavy"])
def test_issue15_tuned_gains_are_certified_with_margin_and_quiet(issue15, name):
    vehicle, result, cert = issue15[name]
    print(f"\n{name}: bandwidth {', '.join(f'{w:.3f}' for w in result.omega)} rad/s "
          f"(limited by {', '.join(result.limited_by)}); worst spectral radius {cert.spectral_radius:.5f} "
          f"(tune's {result.spectral_radius:.5f}), delay margin {cert.delay_margin_s}, "
          f"noise {', '.join(f'{p:.3f}' for p in result.noise_pct)} %")
    assert cert.stable, f"{name}: spectral radius {cert.spectral_radius}"
    assert cert.spectral_radius == pytest.approx(result.spectral_radius, abs=1e-9)
    # the delay margin: None means stable up to 1 s
    assert cert.delay_margin_s is None or cert.delay_margin_s >= 1.5 * DELAY_S, cert.delay_margin_s
    # tune's own scan (16 steps of its cap, bisected to 0.5 ms) agrees with the certificate's
    assert result.delay_margin_s == pytest.approx(cert.delay_margin_s, abs=1e-3)
    # the noise bound, as reported and recomputed
    assert len(result.noise_pct) == len(vehicle.thrusters)
    assert max(result.noise_pct) <= NOISE_BOUND_PCT + TOL_PCT, result.noise_pct
    pct = _noise_pct(vehicle, result.gains, ISSUE15_NOISE)
    assert pct == pytest.approx(result.noise_pct, rel=1e-9)
    assert np.all(pct <= NOISE_BOUND_PCT + TOL_PCT)
    # the gains are the closed form's at the bandwidths reported, which are real controllers
    ref = gains_for(vehicle.model, result.omega)
    for k in ("K2", "K3", "D2", "D3"):
        assert getattr(result.gains, k) == pytest.approx(getattr(ref, k), rel=1e-12)
    assert all(0.05 <= w <= math.pi * RATE_HZ for w in result.omega)
    for i, poles in enumerate(result.poles):
        assert np.real(poles) == pytest.approx([-result.omega[i]] * 3, rel=1e-3)
    # tuning stopped where a limit binds: the noise (one scale for all DOF) or every DOF's certificate
    assert set(result.limited_by) <= {"noise", "certificate"}
    if "noise" in result.limited_by:
        assert max(result.noise_pct) == pytest.approx(NOISE_BOUND_PCT, rel=1e-2)


def test_issue15_reference_limits_fit_the_capacity(issue15):
    for name, (vehicle, result, _) in issue15.items():
        ref = result.reference
        print(f"\n{name}: reference omega {ref.omega:.3f} rad/s, v_max {ref.v_max:.3f} m/s, a_max {ref.a_max:.3f} m/s^2, "
              f"goto {result.goto_s:.1f} s, turn {result.turn_s:.1f} s")
        assert ref.omega == pytest.approx(min(result.omega[0], result.omega[1]))
        assert 0 < ref.v_max and 0 < ref.a_max and 0 < ref.r_max <= math.radians(30) + 1e-12
        assert 0 < ref.r_acc_max <= math.radians(30) + 1e-12
        for i in (0, 1):  # the feed-forward at the limits, against the 0.2 m/s current, within 70 %
            nu = np.zeros(3)
            nu[i] = ref.v_max + 0.2
            drag = abs((vehicle.model.D.matrix(nu) @ nu)[i])
            assert drag + vehicle.model.M[i, i] * ref.a_max <= 0.7 * result.capacity[i] * (1 + 1e-9)
        assert 0 < result.goto_s < 600 and 0 < result.turn_s < 600


# ----------------------------------------------------------------------------- 3. the property


LAYOUT = ((1, 1, -45.0), (1, -1, 45.0), (-1, 1, -135.0), (-1, -1, 135.0))  # the paper ROV's X


def _uniform(lo: float, hi: float):
    """A float in [lo, hi], spread evenly (st.floats favours the ends: mostly the noisiest specs)."""
    return st.integers(0, 10_000).map(lambda k: lo + (hi - lo) * k / 10_000)


@st.composite
def vehicles(draw):
    mass = [draw(_uniform(5.0, 500.0)), draw(_uniform(5.0, 500.0)), draw(_uniform(0.5, 200.0))]
    linear = [draw(_uniform(0.0, 600.0)) for _ in range(3)]
    speed = [draw(_uniform(0.0, 300.0)) for _ in range(3)]
    hx, hy = draw(_uniform(0.1, 0.8)), draw(_uniform(0.1, 0.8))
    thrusters = tuple(
        Thruster(name=f"t{k}", x=sx * hx, y=sy * hy, angle=math.radians(a),
                 max_forward_n=draw(_uniform(20.0, 500.0)), max_reverse_n=draw(_uniform(20.0, 500.0)))
        for k, (sx, sy, a) in enumerate(LAYOUT))
    model = VesselModel(M=np.diag(mass), D=Damping(linear=np.diag(linear), speed=np.diag(speed)))
    return Vehicle(name="random", source="hypothesis", model=model, thrusters=thrusters, path=Path("random.toml"))


@st.composite
def specs(draw):
    noise = NavNoise(position_m=draw(_uniform(0.0, 0.05)), heading_rad=math.radians(draw(_uniform(0.0, 1.0))),
                     velocity_m_s=draw(_uniform(0.0, 0.05)), yaw_rate_rad_s=math.radians(draw(_uniform(0.0, 1.0))))
    return TuneSpec(nav_rate_hz=draw(_uniform(10.0, 200.0)), delay_s=draw(_uniform(0.0, 0.1)),
                    gain_range=GAIN_RANGE, noise=noise)


def _names_dof_or_noise(message: str) -> bool:
    return bool(re.match(r"^(surge|sway|yaw): ", message)) or message.startswith("nav noise: ")


def _tune_without_report_scans(vehicle, spec):
    """tune(), with its final certify() (whose results only fill the report; the gains are chosen
    before it) cut to the spectral radius: its minimum-rate scan is ~40 % of a tune, and not what
    this property checks."""
    import service.tuning
    from service.stability import Certificate, worst_radius

    def light_certify(model, gains, rate_hz, *, delay_s=0.0, gain_range=(1.0, 1.0), with_delay_margin=False):
        rho, g = worst_radius(linearise(model, gains), rate_hz, delay_s, gain_range)
        return Certificate(rate_hz=rate_hz, spectral_radius=rho, min_stable_rate_hz=None, delay_s=delay_s,
                           gain_range=tuple(gain_range), worst_gain=g)

    with mock.patch.object(service.tuning, "certify", light_certify):
        return tune(vehicle, spec)


@settings(max_examples=6, deadline=None, derandomize=True, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=[HealthCheck.too_slow])
@given(vehicle=vehicles(), spec=specs())
def test_tune_certifies_or_says_why(vehicle, spec):
    try:
        result = _tune_without_report_scans(vehicle, spec)
    except TuneError as e:
        assert _names_dof_or_noise(str(e)), f"TuneError naming no DOF nor the noise bound: {e}"
        event(f"TuneError: {str(e).split(':')[0]}")
        return
    event(f"tuned, limited by {', '.join(sorted(set(result.limited_by)))}")
    # the certificate's stability criterion (certify's spectral radius), independently at 1.5 x the delay
    rho = spectral_radius(linearise(vehicle.model, result.gains), spec.nav_rate_hz, 1.5 * spec.delay_s, spec.gain_range)
    assert rho < 1.0, f"not certified at {1.5 * spec.delay_s} s: spectral radius {rho}"
    pct = _noise_pct(vehicle, result.gains, spec.noise)
    assert np.all(pct <= NOISE_BOUND_PCT + TOL_PCT), pct
    assert pct == pytest.approx(result.noise_pct, rel=1e-9, abs=1e-12)


def _x_vehicle(mass, linear, limit):
    thrusters = tuple(Thruster(name=f"t{k}", x=0.5 * sx, y=0.4 * sy, angle=math.radians(a), max_forward_n=limit,
                               max_reverse_n=limit) for k, (sx, sy, a) in enumerate(LAYOUT))
    model = VesselModel(M=np.diag(mass), D=Damping(linear=np.diag(linear), speed=np.zeros((3, 3))))
    return Vehicle(name="x", source="test", model=model, thrusters=thrusters, path=Path("x.toml"))


def test_noise_below_the_certified_interval_says_noise():
    """5 kg, 50 N s/m: at plant gain 2 the fed-forward damping is over-cancelled, so only ~2.3-6.8 rad/s
    is certified at 50 Hz / 45 ms in every DOF, while this nav noise allows ~1.3 rad/s. tune() refuses,
    naming the noise bound and the lowest certified bandwidths (it once backed off below the interval
    and said only that the coupled loop was not certified)."""
    vehicle = _x_vehicle((5.0, 5.0, 0.5), (50.0, 50.0, 5.0), 20.0)
    spec = TuneSpec(nav_rate_hz=50.0, delay_s=0.03, gain_range=GAIN_RANGE,
                    noise=NavNoise(0.05, math.radians(1.0), 0.05, math.radians(1.0)))
    with pytest.raises(TuneError, match=r"^nav noise: with the lowest certified bandwidths \(surge 2\.\d+"):
        tune(vehicle, spec)
    # the same vehicle with quieter nav: tuned, and no DOF below its certified interval
    quiet = TuneSpec(nav_rate_hz=50.0, delay_s=0.03, gain_range=GAIN_RANGE, noise=NavNoise(0.002, 0.0, 0.002, 0.0))
    result = tune(vehicle, quiet)
    assert all(w > 2.0 for w in result.omega), result.omega
    assert spectral_radius(linearise(vehicle.model, result.gains), 50.0, 0.045, GAIN_RANGE) < 1.0


# ----------------------------------------------------------------------------- 4. targets that cannot be met


def test_an_unmet_target_names_its_dof(paper_vehicle):
    spec = TuneSpec(nav_rate_hz=RATE_HZ, delay_s=DELAY_S, gain_range=GAIN_RANGE, bandwidth=(5.0, 5.0, 5.0))
    with pytest.raises(TuneError, match=r"^surge: a bandwidth of 5 rad/s is not certified at 50 Hz with 90 ms delay"):
        tune(paper_vehicle, spec)
    spec = TuneSpec(nav_rate_hz=RATE_HZ, delay_s=DELAY_S, gain_range=GAIN_RANGE, bandwidth=(1.0, 5.0, 1.0))
    with pytest.raises(TuneError, match=r"^sway: a bandwidth of 5 rad/s"):
        tune(paper_vehicle, spec)
    with pytest.raises(TuneError, match=r"3 values, got 2"):
        tune(paper_vehicle, TuneSpec(nav_rate_hz=RATE_HZ, delay_s=DELAY_S, bandwidth=(1.0, 1.0)))


def test_a_target_too_noisy_names_the_noise_bound(paper_vehicle):
    spec = TuneSpec(nav_rate_hz=RATE_HZ, delay_s=DELAY_S, gain_range=GAIN_RANGE, noise=ISSUE15_NOISE,
                    bandwidth=(2.4, 2.4, 2.4))
    with pytest.raises(TuneError, match=r"^nav noise: with the target bandwidth .* over the 5 % allowed"):
        tune(paper_vehicle, spec)


def _cli_in_process(argv) -> int:
    """clients.cli.main's exit code, argparse's own (SystemExit) included."""
    from clients.cli import main

    try:
        return main(argv)
    except SystemExit as e:
        return e.code


def test_cli_unmet_target_exits_1(capsys):
    code = _cli_in_process(["tune", "--vehicle", str(PAPER_VEHICLE), "--bandwidth", "5"])
    out, err = capsys.readouterr()
    assert code == 1, err
    assert "cannot meet the target" in err and "surge: a bandwidth of 5 rad/s" in err
    assert out == ""


@pytest.mark.parametrize("args, option", [(("--nav-rate", "-3"), "--nav-rate"), (("--gain-range", "2", "3"), "--gain-range"),
                                          (("--gain-range", "0.5", "11"), "--gain-range"),
                                          (("--bandwidth", "1", "2"), "--bandwidth")])
def test_cli_bad_option_exits_2(args, option, capsys):
    code = _cli_in_process(["tune", "--vehicle", str(PAPER_VEHICLE), *args])
    out, err = capsys.readouterr()
    assert code == 2, (out, err)
    assert option in err, err
    assert out == ""


# ----------------------------------------------------------------------------- 5. the CLI end to end


def _report_gains(stdout: str) -> dict:
    """{dof: (K2, K3, D2, D3, Dd)} from the report's table, as printed."""
    rows = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] in DOF:
            rows[cells[0]] = tuple(float(c) for c in cells[5:10])
    return rows


def test_cli_writes_a_controller_the_daemon_loads_and_stability_certifies(tmp_path):
    out = tmp_path / "c.toml"
    rest = ("--drag-range", "1", "1", "--mass-range", "1", "1", "--speed-margin", "0")  # issue 15's tune: about rest
    text = subprocess.Popen([*PHTRACK, "tune", "--vehicle", "configs/vehicles/paper_rov.toml", "--position-std", "0.01",
                             *rest, "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    as_json = subprocess.Popen([*PHTRACK, "tune", "--vehicle", "configs/vehicles/paper_rov.toml", "--position-std", "0.01",
                                *rest, "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    stdout, stderr = text.communicate(timeout=60)
    assert text.returncode == 0, stderr
    assert f"wrote {out}" in stdout
    # the JSON report: the same tuning
    j_out, j_err = as_json.communicate(timeout=60)
    assert as_json.returncode == 0, j_err
    report = json.loads(j_out)
    assert "bandwidth" in report and "gains" in report and len(report["bandwidth"]) == 3
    assert set(report["gains"]) >= {"K2", "K3", "D2", "D3", "Dd_linear"}

    cfg = load_daemon(out)
    printed = _report_gains(stdout)
    assert set(printed) == set(DOF)
    g = cfg.controller.gains
    for i, d in enumerate(DOF):
        got = (g.K2[i], g.K3[i], g.D2[i], g.D3[i], g.Dd.linear[i, i])
        assert got == pytest.approx(printed[d], rel=5e-4, abs=1e-12), d
        json_gains = (report["gains"]["K2"][i], report["gains"]["K3"][i], report["gains"]["D2"][i],
                      report["gains"]["D3"][i], report["gains"]["Dd_linear"][i][i])
        assert got == pytest.approx(json_gains, rel=5e-4, abs=1e-12), d
    assert np.all(g.Dd.speed == 0.0)
    assert np.count_nonzero(g.Dd.linear - np.diag(np.diag(g.Dd.linear))) == 0
    assert cfg.vehicle.name == "paper_rov"
    assert cfg.nav_rate_hz == 50.0
    assert cfg.controller.nav_delay_s == 0.06
    assert tuple(cfg.controller.plant_gain) == (0.5, 2.0)
    assert cfg.controller.drag_range == (1.0, 1.0) and cfg.controller.mass_range == (1.0, 1.0)
    assert g.drag_at == "measured" and report["drag_at"] == "measured" and report["speed"] is None
    assert cfg.controller.rate_hz >= cfg.nav_rate_hz
    assert cfg.watchdog.nav_timeout_s >= 10.0 / 50.0
    r, e = cfg.reference_model, cfg.envelope
    assert 0 < r.v_max <= e.v_max and 0 < r.a_max <= e.a_max
    assert 0 < r.r_max <= e.r_max and 0 < r.r_acc_max <= e.r_acc_max
    assert r.omega == pytest.approx(min(report["bandwidth"][0:2]), rel=5e-4)
    assert r.v_max == pytest.approx(report["reference"]["v_max"], rel=5e-4)
    assert r.a_max == pytest.approx(report["reference"]["a_max"], rel=5e-4)
    # the file records what it was tuned for, and the base's other keys survive
    written = out.read_text()
    assert written.startswith("#") and "# Gains by `phtrack tune`" in written
    assert 'output = "thrusters"' in written and 'priority = ["yaw", "surge", "sway"]' in written

    run = subprocess.run([*PHTRACK, "stability", "--vehicle", "configs/vehicles/paper_rov.toml", "--controller", str(out),
                          "--rate", "50", "--delay-ms", "60", "--gain-range", "0.5", "2"],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "stable" in run.stdout


# ----------------------------------------------------------------------------- 6. set_key


BASE = """# top
[controller]
name = "old"      # bus prefix
rate_hz = 1000.0  # loop rate
vehicle = "a # not a comment"  # path

[gains]
K2 = [1.0,
      2.0,
      3.0]   # multi-line
K3 = [0.1, 0.2, 0.3]

[gains.Dd]
linear = [[1.0, 0.0],
          [0.0, 1.0]]
speed = [[0.0, 0.0], [0.0, 0.0]]
"""


def test_set_key_replaces_a_value_and_keeps_the_comment():
    text = set_key(BASE, "controller", "rate_hz", "50.0")
    assert "rate_hz = 50.0  # loop rate\n" in text
    assert text.replace("rate_hz = 50.0", "rate_hz = 1000.0") == BASE
    text = set_key(BASE, "controller", "vehicle", '"b"')
    assert 'vehicle = "b"  # path\n' in text
    assert text.replace('"b"', '"a # not a comment"') == BASE


def test_set_key_replaces_the_comment_when_given_a_note():
    text = set_key(BASE, "controller", "name", '"new"', "    # by tune")
    assert 'name = "new"    # by tune\nrate_hz = 1000.0' in text
    assert "bus prefix" not in text


def test_set_key_replaces_a_multi_line_array():
    import tomllib

    text = set_key(BASE, "gains", "K2", "[7.0, 8.0, 9.0]")
    assert "K2 = [7.0, 8.0, 9.0]   # multi-line\nK3 = [0.1, 0.2, 0.3]" in text
    doc = tomllib.loads(text)
    assert doc["gains"]["K2"] == [7.0, 8.0, 9.0] and doc["gains"]["K3"] == [0.1, 0.2, 0.3]
    text = set_key(text, "gains.Dd", "linear", "[[5.0, 0.0], [0.0, 6.0]]")
    doc = tomllib.loads(text)
    assert doc["gains"]["Dd"] == {"linear": [[5.0, 0.0], [0.0, 6.0]], "speed": [[0.0, 0.0], [0.0, 0.0]]}
    # [gains] K3 is not [gains.Dd]'s, nor the other way round
    assert tomllib.loads(set_key(BASE, "gains", "K3", "[1.0]"))["gains"]["K3"] == [1.0]


def test_set_key_refuses_a_missing_section_or_key():
    with pytest.raises(ConfigError, match=r"no \[envelope\]"):
        set_key(BASE, "envelope", "v_max", "1.0")
    with pytest.raises(ConfigError, match=r"no \[controller\] plant_gain"):
        set_key(BASE, "controller", "plant_gain", "[0.5, 2.0]")
    with pytest.raises(ConfigError, match=r"no \[gains\] linear"):  # it is in [gains.Dd], not [gains]
        set_key(BASE, "gains", "linear", "[[1.0]]")
    with pytest.raises(ConfigError, match=r"no \[gains.Dd\] K2"):  # the key of another section
        set_key(BASE, "gains.Dd", "K2", "[1.0]")


# ----------------------------------------------------------------------------- 7. issue 22: drag, mass, speed; plausible models

SITL_3DOF = ROOT / "configs" / "vehicles" / "ardusub_sitl.toml"
BLUEROV2_4DOF = ROOT / "configs" / "vehicles" / "bluerov2_heavy_4dof.toml"


@pytest.fixture(scope="module")
def robust(tmp_path_factory):
    """`phtrack tune` with its defaults (drag 0.1-3, mass 0.5-2, steady motion up to 1.25 x the reference's limits) on
    ArduSub SITL's 3-DOF vehicle, at its 35 ms nav delay: the file it writes and the JSON report."""
    out = tmp_path_factory.mktemp("robust") / "c.toml"
    args = [*PHTRACK, "tune", "--vehicle", str(SITL_3DOF), "--delay-ms", "35", "--current", "0", "--share", "0.9",
            "--base", str(ROOT / "configs" / "controller.bluerov2.toml")]
    r = subprocess.run([*args, "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    j = subprocess.run([*args, "--json"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0 and j.returncode == 0, r.stderr + j.stderr
    print("\n" + r.stdout)
    return out, json.loads(j.stdout), r.stdout


def test_robust_tune_takes_the_reference_form_and_says_why(robust):
    """With the BlueROV2-like margins of issue 22 no gains certify the measured form at speed (the over-estimated drag's
    compensation is negative damping): tune takes drag_at = reference and names the measured form's failure."""
    _, report, stdout = robust
    assert report["drag_at"] == "reference"
    assert report["drag_note"].startswith("drag_at = reference: with drag_at = measured, ")
    assert "drag_at = measured" in stdout and "drag 0.1-3, mass 0.5-2" in stdout
    assert report["drag_range"] == [0.1, 3.0] and report["mass_range"] == [0.5, 2.0]


def test_robust_tune_is_certified_over_drag_mass_and_speed(robust):
    from service.allocation import make_allocator
    from service.config import load_vehicle
    from service.stability import Speeds, reach_of, worst_case

    out, report, _ = robust
    cfg = load_daemon(out)
    c, vehicle = cfg.controller, load_vehicle(SITL_3DOF)
    assert c.drag_range == (0.1, 3.0) and c.mass_range == (0.5, 2.0) and c.gains.drag_at == "reference"
    assert c.nav_delay_s == 0.035 and c.plant_gain == (0.5, 2.0)
    sp = report["speed"]
    speed = Speeds(sp["horizontal_m_s"], sp["heave_m_s"], sp["yaw_rate_rad_s"])
    r = cfg.reference_model
    # the speeds certified are 1.25 x the reference's limits as written (lowered where the loop needed it)
    assert speed.horizontal == pytest.approx(1.25 * r.v_max, rel=1e-3)
    assert speed.yaw_rate == pytest.approx(1.25 * r.r_max, rel=1e-3)
    assert all(0.0 < f <= 1.0 for f in report["speed_factors"])
    reach = reach_of(make_allocator(vehicle.thrusters, dof=vehicle.dof))
    cert = certify(vehicle.model, c.gains, 50.0, delay_s=0.035, gain_range=c.plant_gain, drag_range=c.drag_range,
                   mass_range=c.mass_range, speed=speed, reach=reach)
    assert cert.stable and cert.spectral_radius == pytest.approx(report["spectral_radius"], abs=1e-6)
    # with the 50 % delay margin, as the gains were written (5 digits)
    w = worst_case(vehicle.model, c.gains, 50.0, 1.5 * 0.035, c.plant_gain, c.drag_range, c.mass_range, speed, reach)
    assert w.spectral_radius < 1.0, w
    # and the measured form is not: the same gains with eq (19)'s drag at the measured nu
    from dataclasses import replace

    m = worst_case(vehicle.model, replace(c.gains, drag_at="measured"), 50.0, 0.035, c.plant_gain, c.drag_range,
                   c.mass_range, speed, reach, refine=False)
    assert m.spectral_radius > 1.0, m


def _identified_at_the_surface(tmp_path) -> Path:
    """Issue 22's model: identify at the surface fitted 0.77 kg in heave (the up-steps end at the surface)."""
    import re as _re

    text = BLUEROV2_4DOF.read_text()
    text = _re.sub(r"\[\[0\.0, 0\.0, 32\.18, 0\.0\]", "[[0.0, 0.0, 0.77, 0.0]", text)
    text = text.replace("[0.0, 0.0, 32.18, 0.0],", "[0.0, 0.0, 0.77, 0.0],")
    path = tmp_path / "surface_identified.toml"
    path.write_text(text)
    return path


def test_implausible_models_are_named_with_their_bound(tmp_path):
    from service.config import load_vehicle
    from service.tuning import implausible

    for f in sorted((ROOT / "configs" / "vehicles").glob("*.toml")):
        assert implausible(load_vehicle(f)) == [], f
    bad = load_vehicle(_identified_at_the_surface(tmp_path))
    assert bad.model.M[2, 2] == 0.77
    problems = implausible(bad)
    assert any("M[2][2] (heave mass)" in p and "0.77 kg" in p and "g, over 4 g" in p for p in problems), problems
    assert any("M[1][1] (sway mass) 20.62 kg is over 5 x the heave mass 0.77 kg" in p for p in problems), problems
    assert all(p.startswith(str(bad.path)) for p in problems)


def test_cli_refuses_an_implausible_model_without_force(tmp_path, capsys):
    path = _identified_at_the_surface(tmp_path)
    code = _cli_in_process(["tune", "--vehicle", str(path)])
    out, err = capsys.readouterr()
    assert code == 2 and out == "", (out, err)
    assert f"error: implausible model: {path}: [model] M[2][2] (heave mass) 0.77 kg" in err and "--force" in err
    code = _cli_in_process(["tune", "--vehicle", str(path), "--force", "--drag-range", "1", "1", "--mass-range", "1", "1",
                            "--speed-margin", "0", "--json"])
    out, err = capsys.readouterr()
    # forced past the bounds, it is tuned as any model is (here: 0.77 kg of heave is not certified at 50 Hz, 90 ms)
    assert code in (0, 1) and "warning: implausible model (--force)" in err and "refusing" not in err, err
    assert code == 0 or "cannot meet the target: heave" in err


@pytest.mark.parametrize("args, option", [(("--drag-range", "2", "3"), "--drag-range"), (("--mass-range", "0.5", "0.9"), "--mass-range"),
                                          (("--drag-range", "0", "1"), "--drag-range"), (("--speed-margin", "-1"), "--speed-margin"),
                                          (("--drag-at", "nowhere"), "--drag-at")])
def test_cli_bad_range_exits_2(args, option, capsys):
    code = _cli_in_process(["tune", "--vehicle", str(PAPER_VEHICLE), *args])
    out, err = capsys.readouterr()
    assert code == 2 and option in err and out == "", (out, err)


def test_the_shipped_ardusub_sitl_controller_is_certified_as_it_says():
    """configs/controller.ardusub_sitl_4dof.toml (tune on the identified SITL vehicle, 50 Hz, 35 ms): certified over its
    plant gain, drag and mass ranges at steady motion up to 1.25 x its reference's limits, with the 50 % delay margin,
    and the reference form of the drag term; its bridge file names the same bus prefix and vehicle."""
    import tomllib

    from service.allocation import make_allocator
    from service.stability import SPEED_MARGIN, certified_speed, reach_of, worst_case

    path = ROOT / "configs" / "controller.ardusub_sitl_4dof.toml"
    cfg = load_daemon(path)
    c, v = cfg.controller, cfg.vehicle
    # drag 0.5-2 and mass 0.8-1.25: several times identify's errors on that vehicle (drag 3.2 %, mass 3 %); the
    # runaway monitor beyond (0.1-3 / 0.5-2 certifies only a 0.345 m/s reference: a 10 m goto in 30 s)
    assert (cfg.nav_rate_hz, c.nav_delay_s, c.plant_gain, c.drag_range, c.mass_range) == (50.0, 0.035, (0.5, 2.0),
                                                                                          (0.5, 2.0), (0.8, 1.25))
    assert c.gains.drag_at == "reference" and v.name == "ardusub_sitl_4dof_identified"
    reach = reach_of(make_allocator(v.thrusters, dof=v.dof))
    speed = certified_speed(cfg.reference_model, SPEED_MARGIN)
    cert = certify(v.model, c.gains, 50.0, delay_s=c.nav_delay_s, gain_range=c.plant_gain, drag_range=c.drag_range,
                   mass_range=c.mass_range, speed=speed, reach=reach)
    print(f"\n{path.name}: radius {cert.spectral_radius:.5f} at gain {cert.worst_gain:.3g}, drag {cert.worst_drag:.3g}, mass "
          f"{cert.worst_mass:.3g}, nu {cert.worst_motion}; speed {speed}")
    assert cert.stable
    assert worst_case(v.model, c.gains, 50.0, 1.5 * c.nav_delay_s, c.plant_gain, c.drag_range, c.mass_range, speed,
                      reach).spectral_radius < 1.0
    bridge = tomllib.loads((ROOT / "configs" / "bridge.ardusub_sitl_4dof.toml").read_text())["bridge"]
    assert bridge["name"] == cfg.name and (path.parent / bridge["vehicle"]).resolve() == v.path.resolve()
