"""The sampled-loop stability certificate, checked against brute-force nonlinear simulation."""

from __future__ import annotations

import math
import json
import subprocess
from dataclasses import replace

import numpy as np
import pytest

from plant_sim.closed_loop import simulate_sampled
from plant_sim.dynamics import plant_params
from service.law import make_params
from service.model import Damping
from service.stability import certify, expm, linearise, min_stable_rate, spectral_radius
from service.trajectory import Manoeuvre

from conftest import PAPER_CONTROLLER, PAPER_VEHICLE, PHTRACK, ROOT

AT_REST = Manoeuvre(start=(0.0, 0.0, 0.0), changes=())
X0 = (0.05, -0.03, 0.02, 0.01, 0.0, 0.0)


def gain_sets(paper_vehicle, bluerov2, g):
    """A few (vehicle, gains) pairs with quite different minimum rates."""
    soft = replace(
        g,
        K2=np.array([40.0, 40.0, 10.0]),
        K3=np.array([0.05, 0.05, 0.5]),
        D3=np.array([20.0, 20.0, 5.0]),
        Dd=Damping(linear=np.diag([20.0, 25.0, 1.0]), speed=np.zeros((3, 3))),
    )
    return {
        "paper": (paper_vehicle, g),
        "paper, D2 halved": (paper_vehicle, replace(g, D2=g.D2 * 0.5)),
        "paper, K2 doubled": (paper_vehicle, replace(g, K2=g.K2 * 2.0, D3=g.D3 * 0.5)),
        "bluerov2, soft gains": (bluerov2, soft),
    }


def _peak_state(vehicle, gains, rate_hz, ticks=1500):
    run = simulate_sampled(plant_params(vehicle), make_params(vehicle.model, gains), AT_REST, ticks / rate_hz, rate_hz,
                           x0=X0, divergence_limit=1e3)
    states = run.data[:, 1:7]
    final = np.abs(states[-1])
    return (np.inf if not np.all(np.isfinite(final)) else float(final.max())), run


@pytest.fixture(scope="module")
def sets(paper_vehicle, bluerov2, paper_controller):
    return gain_sets(paper_vehicle, bluerov2, paper_controller.gains)


@pytest.mark.parametrize("name", ["paper", "paper, D2 halved", "paper, K2 doubled", "bluerov2, soft gains"])
def test_min_stable_rate_separates_converging_from_diverging(sets, name):
    vehicle, gains = sets[name]
    lin = linearise(vehicle.model, gains)
    f_min = min_stable_rate(lin)
    assert f_min is not None and f_min > 1
    # whole-rate resolution: f_min is stable, f_min - 1 is not
    assert spectral_radius(lin, f_min) < 1.0 <= spectral_radius(lin, f_min - 1)
    initial = max(abs(x) for x in X0)
    below = f_min - max(2.0, 0.03 * f_min)
    above = f_min + max(1.0, 0.03 * f_min)
    peak_below, _ = _peak_state(vehicle, gains, below)
    peak_above, run_above = _peak_state(vehicle, gains, above)
    # Below: rest repels the state (it grows; with purely quadratic damping, as on the
    # BlueROV2, it may end in a bounded limit cycle instead of blowing up).
    assert peak_below > 2 * initial, f"{name}: {below:g} Hz should diverge (final |x| {peak_below:.3g})"
    assert peak_above < 0.5 * initial, f"{name}: {above:g} Hz should converge (final |x| {peak_above:.3g})"
    assert np.all(np.isfinite(run_above.data))


def test_paper_gains_need_a_few_hundred_hertz(paper_vehicle, paper_controller):
    cert = certify(paper_vehicle.model, paper_controller.gains, 1000.0)
    assert cert.stable and 0.99 < cert.spectral_radius < 1.0
    assert 300 <= cert.min_stable_rate_hz <= 400  # the z2 mode near -D2 K2 = -700 1/s sets it
    assert not certify(paper_vehicle.model, paper_controller.gains, 200.0).stable


def test_expm_against_eigendecomposition():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(9, 9))
    s = (a + a.T) * 20.0  # symmetric: exp by eigendecomposition is exact to rounding
    w, v = np.linalg.eigh(s)
    want = (v * np.exp(w)) @ v.T
    np.testing.assert_allclose(expm(s), want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    np.testing.assert_allclose(expm(np.zeros((4, 4))), np.eye(4))


def test_unstable_continuous_loop_has_no_stable_rate(paper_vehicle, paper_controller):
    # A negative integral damping makes the continuous loop itself unstable: no rate helps.
    g = replace(paper_controller.gains, D3=np.array([-400.0, 400.0, 200.0]))
    assert min_stable_rate(linearise(paper_vehicle.model, g)) is None


def _cli(*args):
    return subprocess.run([*PHTRACK, "stability", "--vehicle", str(PAPER_VEHICLE), "--controller", str(PAPER_CONTROLLER), *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)


def test_cli_json_and_exit_codes():
    ok = _cli("--rate", "1000", "--json")
    assert ok.returncode == 0, ok.stderr
    doc = json.loads(ok.stdout)
    assert set(doc) == {"rate_hz", "spectral_radius", "min_stable_rate_hz", "delay_s", "gain_range", "worst_gain", "margin",
                        "delay_margin_s"}
    assert doc["delay_s"] == 0.0 and doc["gain_range"] == [1.0, 1.0] and doc["worst_gain"] == 1.0
    assert doc["rate_hz"] == 1000.0 and doc["spectral_radius"] < 1.0
    bad = _cli("--rate", str(doc["min_stable_rate_hz"] - 1), "--json")
    assert bad.returncode == 1
    assert json.loads(bad.stdout)["spectral_radius"] >= 1.0
    text = _cli("--rate", "100")
    assert text.returncode == 1 and "UNSTABLE" in text.stdout and f"{doc['min_stable_rate_hz']} Hz" in text.stdout
    assert _cli().returncode == 0  # the controller file's own rate (1 kHz)
    usage = _cli("--rate", "abc")
    assert usage.returncode == 2 and "not a number" in usage.stderr


# ----------------------------------------------------------------------------- delay and plant gain

SOFT = dict(K2=[40.0, 40.0, 10.0], K3=[0.05, 0.05, 0.5], D2=[1.0, 1.0, 1.0], D3=[20.0, 20.0, 5.0])
BLUEROV2_CONTROLLER = ROOT / "configs" / "controller.bluerov2.toml"


def _old_gains(g):
    """The BlueROV2 gains shipped before issue 10 (the issue's figures are for these)."""
    return replace(g, **{k: np.array(v) for k, v in SOFT.items()},
                   Dd=Damping(linear=np.diag([20.0, 25.0, 1.0]), speed=np.zeros((3, 3))))


def _todays_matrix(lin, rate_hz):
    """The undelayed one-tick map exactly as service/stability.py built it before the delay."""
    from service.law import integrate_z3
    from service.stability import _jacobian

    T = 1.0 / rate_hz
    aug = np.zeros((9, 9))
    aug[0:6, 0:6], aug[0:6, 6:9] = lin.A, lin.B
    e = expm(aug * T)
    Ad, Bd = e[0:6, 0:6], e[0:6, 6:9]
    Ez = _jacobian(lambda d: np.asarray(integrate_z3(d, np.zeros(3), T)), 3)
    Ezd = _jacobian(lambda d: np.asarray(integrate_z3(np.zeros(3), d, T)), 3)
    phi = np.zeros((9, 9))
    phi[0:6, 0:6] = Ad + Bd @ lin.Kx
    phi[0:6, 6:9] = Bd @ lin.Kz
    phi[6:9, 0:6] = Ezd @ lin.Gx
    phi[6:9, 6:9] = Ez + Ezd @ lin.Gz
    return phi


def test_zero_delay_and_unit_gain_give_exactly_todays_radius(sets):
    for name, (vehicle, gains) in sets.items():
        lin = linearise(vehicle.model, gains)
        for rate in (30.0, 50.0, 400.0, 1000.0):
            want = float(np.abs(np.linalg.eigvals(_todays_matrix(lin, rate))).max())
            assert spectral_radius(lin, rate) == want, (name, rate)
            assert spectral_radius(lin, rate, 0.0, (1.0, 1.0)) == want
            c = certify(vehicle.model, gains, rate) if rate == 50.0 else None
            if c is not None:
                assert c.spectral_radius == want and c.delay_s == 0.0 and c.worst_gain == 1.0


def test_the_issues_figures_for_the_old_bluerov2_gains(bluerov2, paper_controller):
    lin = linearise(bluerov2.model, _old_gains(paper_controller.gains))
    assert spectral_radius(lin, 50.0) == pytest.approx(0.979, abs=5e-4)
    assert spectral_radius(lin, 50.0, 0.040) == pytest.approx(1.109, abs=5e-4)


def _growth_per_tick(run, rate_hz, skip_s=1.0, window_s=0.5):
    """The state's growth factor per tick: the slope of log max|x| over consecutive windows
    (the run stops at its divergence limit, so only the linear regime is used)."""
    data = run.data[np.all(np.isfinite(run.data), axis=1)]
    t, x = data[:, 0], np.abs(data[:, 1:7]).max(axis=1)
    edges = np.arange(skip_s, t[-1] - window_s + 1e-9, window_s)
    assert len(edges) >= 4, "too short a run to measure growth"
    peaks = [x[(t >= e) & (t < e + window_s)].max() for e in edges]
    return math.exp(np.polyfit(edges * rate_hz, np.log(peaks), 1)[0])


@pytest.mark.parametrize("gain", [1.0, 2.0])
def test_delayed_certificate_agrees_with_a_delayed_simulation(bluerov2, paper_controller, gain):
    """Just below and just above the delay margin: the simulated loop (nonlinear plant and law,
    a delay line on the nav, the thrust scaled) decays and grows, at the certified rate."""
    from service.stability import delay_margin

    gains = _old_gains(paper_controller.gains)
    lin = linearise(bluerov2.model, gains)
    rate = 50.0
    margin = delay_margin(lin, rate, (gain, gain))
    assert 0.005 < margin < 0.05
    tiny = tuple(1e-9 * a for a in X0)  # about rest: the quadratic damping is negligible
    for delay_ms, stable in ((math.floor(margin * 1e3), True), (math.ceil(margin * 1e3) + 1, False)):
        d = delay_ms / 1e3
        rho = spectral_radius(lin, rate, d, (gain, gain))
        assert (rho < 1.0) == stable
        run = simulate_sampled(plant_params(bluerov2), make_params(bluerov2.model, gains), AT_REST, 12.0, rate,
                               x0=tiny, nav_delay_s=d, thrust_gain=gain, divergence_limit=1e-5)
        growth = _growth_per_tick(run, rate)
        assert (growth < 1.0) == stable, (delay_ms, growth, rho)
        assert growth == pytest.approx(rho, abs=2e-3), (delay_ms, growth, rho)


def test_fractional_delay_agrees_with_simulation(bluerov2, paper_controller):
    """A delay that is not a whole number of ticks (47 ms at 50 Hz: 2 ticks + 7 ms), gain 0.7."""
    gains = _old_gains(paper_controller.gains)
    lin = linearise(bluerov2.model, gains)
    rho = spectral_radius(lin, 50.0, 0.047, (0.7, 0.7))
    run = simulate_sampled(plant_params(bluerov2), make_params(bluerov2.model, gains), AT_REST, 12.0, 50.0,
                           x0=tuple(1e-9 * a for a in X0), nav_delay_s=0.047, thrust_gain=0.7)
    assert _growth_per_tick(run, 50.0) == pytest.approx(rho, abs=2e-3)
    # and the fractional split matters: the neighbouring whole-tick delays give other radii
    assert abs(spectral_radius(lin, 50.0, 0.040, (0.7, 0.7)) - rho) > 5e-3
    assert abs(spectral_radius(lin, 50.0, 0.060, (0.7, 0.7)) - rho) > 5e-3


def test_shipped_bluerov2_gains_are_certified_with_delay_and_gain_range():
    from service.config import load_daemon
    from service.stability import worst_radius

    cfg = load_daemon(BLUEROV2_CONTROLLER)
    c = cfg.controller
    assert c.nav_delay_s == 0.06 and c.plant_gain == (0.5, 2.0) and cfg.nav_rate_hz == 50.0
    lin = linearise(cfg.vehicle.model, c.gains)
    rho, g = worst_radius(lin, 50.0, c.nav_delay_s, c.plant_gain)
    assert rho <= 0.98  # phtrack tune's gains (0.9758)
    # tune certified them at 1.5 x the delay with the measured drag term; the file now takes it at the reference
    # (drag_at, issue 22), which leaves them a delay margin of 83 ms, not 90
    from dataclasses import replace as _replace

    assert worst_radius(linearise(cfg.vehicle.model, _replace(c.gains, drag_at="measured")), 50.0, 1.5 * c.nav_delay_s,
                        c.plant_gain)[0] < 1.0
    assert worst_radius(lin, 50.0, 1.3 * c.nav_delay_s, c.plant_gain)[0] < 1.0
    # the 9-point grid refined near its worst is the worst of a dense grid
    from service.stability import closed_loop_matrix

    dense = max(float(np.abs(np.linalg.eigvals(closed_loop_matrix(lin, 50.0, 0.06, gg))).max())
                for gg in np.geomspace(0.5, 2.0, 201))
    assert dense <= rho + 1e-9
    cert = certify(cfg.vehicle.model, c.gains, 50.0, delay_s=0.06, gain_range=(0.5, 2.0))
    f_min = cert.min_stable_rate_hz
    assert cert.stable and f_min is not None and f_min < 50
    assert spectral_radius(lin, f_min, 0.06, (0.5, 2.0)) < 1.0 <= spectral_radius(lin, f_min - 1, 0.06, (0.5, 2.0))


def _cli_bluerov2(*args):
    return subprocess.run([*PHTRACK, "stability", "--vehicle", str(ROOT / "configs" / "vehicles" / "bluerov2_heavy.toml"),
                           "--controller", str(BLUEROV2_CONTROLLER), *args], capture_output=True, text=True, cwd=ROOT, timeout=60)


def test_cli_delay_and_gain_range():
    ok = _cli_bluerov2("--rate", "50", "--delay-ms", "60", "--gain-range", "0.5", "2", "--json")
    assert ok.returncode == 0, ok.stderr
    doc = json.loads(ok.stdout)
    assert doc["delay_s"] == 0.06 and doc["gain_range"] == [0.5, 2.0] and doc["spectral_radius"] <= 0.98
    assert doc["margin"] == pytest.approx(1.0 - doc["spectral_radius"]) and 0.5 <= doc["worst_gain"] <= 2.0
    # tune's margin was 1.5 x the 60 ms with the measured drag term; at the reference (the file's drag_at) 83 ms
    assert doc["delay_margin_s"] >= 0.08
    text = _cli_bluerov2("--rate", "50", "--delay-ms", "60", "--gain-range", "0.5", "2")
    assert text.returncode == 0 and "stable" in text.stdout and "delay margin" in text.stdout
    too_late = _cli_bluerov2("--rate", "50", "--delay-ms", str(doc["delay_margin_s"] * 1e3 + 5), "--gain-range", "0.5", "2")
    assert too_late.returncode == 1 and "UNSTABLE" in too_late.stdout
    for bad, why in ((("--gain-range", "2", "1"), "LO must not exceed HI"), (("--gain-range", "0", "1"), "plant gain"),
                     (("--delay-ms", "-1"), "delay must be in"), (("--delay-ms", "x"), "not a number")):
        r = _cli_bluerov2(*bad)
        assert r.returncode == 2 and why in r.stderr, (bad, r.stderr)


@pytest.mark.parametrize("key, value, why", [
    ("nav_delay_s", "-0.01", "[controller] nav_delay_s: must be a finite number in [0, 1]"),
    ("nav_delay_s", "2.0", "[controller] nav_delay_s: must be a finite number in [0, 1]"),
    ("plant_gain", "[2.0, 0.5]", "[controller] plant_gain: must be two numbers [lo, hi] with 0 < lo <= 1 <= hi <= 10"),
    ("plant_gain", "[0.0, 1.0]", "0 < lo <= 1 <= hi <= 10"),
    ("plant_gain", "[1.2, 2.0]", "0 < lo <= 1 <= hi <= 10"),
    ("plant_gain", "[0.5, 11.0]", "0 < lo <= 1 <= hi <= 10"),
    ("plant_gain", "1.0", "0 < lo <= 1 <= hi <= 10"),
])
def test_config_keys_are_validated(tmp_path, key, value, why):
    import re

    from service.config import ConfigError, load_daemon

    text = BLUEROV2_CONTROLLER.read_text()
    text = re.sub(rf"^{key} = .*$", f"{key} = {value}", text, count=1, flags=re.M)
    text = text.replace('vehicle = "vehicles/', f'vehicle = "{ROOT}/configs/vehicles/')
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_daemon(path)
    assert str(path) in str(e.value) and why in str(e.value)
    # required in a daemon file
    path.write_text(re.sub(rf"^{key} = .*$\n", "", text, count=1, flags=re.M))
    with pytest.raises(ConfigError, match=f"{key}: missing"):
        load_daemon(path)


# ----------------------------------------------------------------------------- at speed, over drag and mass (issue 22)

SITL_4DOF = ROOT / "configs" / "vehicles" / "ardusub_sitl_4dof.toml"
BLUEROV2_4DOF = ROOT / "configs" / "vehicles" / "bluerov2_heavy_4dof.toml"


def _gains(vehicle, omega, drag_at):
    from service.tuning import gains_for

    return gains_for(vehicle.model, [omega] * vehicle.n, drag_at)


def _steady_reference(nu0, n):
    """t -> (eta*, eta*', eta*'') of steady motion at body velocity nu0 from the origin, heading 0: a straight line,
    or a circle when turning."""
    y = n - 1
    u, v, r = nu0[0], nu0[1], nu0[y]
    w = nu0[2] if n == 4 else 0.0

    def ref(t):
        psi = r * t
        c, s = math.cos(psi), math.sin(psi)
        N, E = (u * t, v * t) if r == 0.0 else ((s * u + (c - 1.0) * v) / r, ((1.0 - c) * u + s * v) / r)
        heave = ([w * t], [w], [0.0]) if n == 4 else ([], [], [])
        return ((N, E, *heave[0], psi), (c * u - s * v, s * u + c * v, *heave[1], r),
                (r * (-s * u - c * v), r * (c * u - s * v), *heave[2], 0.0))
    return ref


def _steady_run(vehicle, gains, nu0, drag, mass, gain, delay_s, rate_hz, seconds, eps, plant_rate_hz=1000.0):
    """Brute force about a steady motion: plant_sim's nonlinear plant with M and D scaled (net buoyancy left out, as
    the certificate leaves it), the law that runs with its integral state at the equilibrium the certificate found,
    the nav delayed (the delay line filled with the steady motion: the vehicle leads its reference by the delay, so
    what the law sees is on it), the thrust scaled. Returns (t, |deviation from the steady motion|) per tick."""
    from plant_sim.dynamics import rk4_step
    from service.law import integrate_z3, tracking_law
    from service.stability import _Family, _LawAt, plant_at

    n = vehicle.n
    p = make_params(vehicle.model, gains)
    fam = _Family(plant_at(vehicle.model, nu0), _LawAt(p, nu0), drag, mass)
    z3 = tuple(fam.law.steady_z3(fam.tau_eq / gain)[0])
    pp = replace(plant_params(vehicle, mass, drag), buoyancy=0.0)
    ref = _steady_reference(nu0, n)
    steady = lambda t: np.array((*ref(t + delay_s)[0], *nu0))  # noqa: E731
    dt = 1.0 / rate_hz
    n_sub = max(1, math.ceil(plant_rate_hz / rate_hz - 1e-9))
    h = dt / n_sub
    lag = int(round(delay_s / h))
    assert abs(lag * h - delay_s) < 1e-9, "the delay must be whole plant steps"
    x = tuple(steady(0.0) + eps * np.random.default_rng(1).normal(size=2 * n))
    history, out, zero = [x], [], (0.0,) * n
    for k in range(int(round(seconds * rate_hz))):
        t = k * dt
        j = k * n_sub - lag
        seen = history[j] if j >= 0 else tuple(steady(j * h))
        o = tracking_law(seen[0:n], seen[n:], *ref(t), z3, p)
        dev = np.array(x) - steady(t)
        dev[n - 1] = math.remainder(dev[n - 1], 2.0 * math.pi)
        out.append((t, float(np.linalg.norm(dev))))
        tau = tuple(gain * a for a in o.tau_c)
        for _ in range(n_sub):
            x = rk4_step(x, tau, zero, h, pp)
            history.append(x)
        z3 = integrate_z3(z3, o.z3_dot, dt)
    return np.array(out)


def _growth(rec, rate_hz, lo=1e-12, hi=1e-6, window_s=0.4, skip_s=0.3):
    """Growth factor per tick of the deviation while it is in the linear regime [lo, hi] (window peaks, fitted)."""
    t, x = rec[:, 0], rec[:, 1]
    over = np.nonzero(~(x < hi))[0]  # past the linear regime (or not finite): stop there
    end = t[over[0]] if len(over) else t[-1]
    idx = np.nonzero((t >= skip_s) & (t < end) & (x > lo))[0]
    edges = np.arange(t[idx[0]], t[idx[-1]] - window_s + 1e-9, window_s)
    assert len(edges) >= 4, "too short a linear regime to measure growth"
    peaks = [x[(t >= e) & (t < e + window_s)].max() for e in edges]
    return math.exp(np.polyfit(edges * rate_hz, np.log(peaks), 1)[0])


@pytest.mark.parametrize("which, drag_at, nu0, drag, mass, gain, delay_s", [
    # issue 22's runaway: the file's drag 6.7x the vehicle's, measured form, 1 m/s: the compensation pushes
    ("bluerov2", "measured", (0.5, 0.0, 0.0), 0.15, 1.0, 1.0, 0.0),
    ("bluerov2", "reference", (1.0, 0.0, 0.0), 0.15, 1.0, 1.0, 0.0),
    ("bluerov2", "reference", (0.6, 0.3, 0.3), 0.3, 0.7, 1.5, 0.02),  # a turn while moving, everything off
    ("sitl4", "reference", (0.0, 0.0, 0.0, 0.524), 3.0, 0.5, 0.5, 0.052),  # a turn on the spot: unstable
    ("sitl4", "measured", (0.5, -0.4, 0.3, 0.0), 0.5, 2.0, 0.7, 0.035),  # heave too
])
def test_at_speed_the_certificate_agrees_with_a_steady_simulation(bluerov2, which, drag_at, nu0, drag, mass, gain, delay_s):
    """The linearisation about steady motion, over drag, mass and gain, against the nonlinear loop started 1e-9
    off that motion: the deviation grows or decays per tick at the certified radius (to 3e-3)."""
    from service.config import load_vehicle
    from service.stability import _Family, _LawAt, plant_at

    vehicle = bluerov2 if which == "bluerov2" else load_vehicle(SITL_4DOF)
    gains = _gains(vehicle, 2.0 if which == "bluerov2" else 1.5, drag_at)
    fam = _Family(plant_at(vehicle.model, nu0), _LawAt(make_params(vehicle.model, gains), nu0), drag, mass)
    rho = fam.radius(50.0, delay_s, gain)
    # started far below the linear regime's top when it grows, far above rounding (~1e-14 of 20 m) when it decays
    eps = 1e-14 if rho > 1.0 else 1e-6
    rec = _steady_run(vehicle, gains, nu0, drag, mass, gain, delay_s, 50.0, 20.0, eps)
    growth = _growth(rec, 50.0, lo=1e-15, hi=1e-5, window_s=1.0, skip_s=1.0)  # windows over the modes' periods
    print(f"\n{which} {drag_at} nu0 {nu0} drag {drag} mass {mass} gain {gain} delay {delay_s}: certified {rho:.5f}, "
          f"simulated {growth:.5f}")
    assert growth == pytest.approx(rho, abs=3e-3)
    assert (growth < 1.0) == (rho < 1.0)


def test_the_equilibrium_is_one_of_the_nonlinear_loop():
    """Started exactly on the steady motion (the integral state the certificate solved for), the nonlinear loop stays
    on it: 3x the drag on half the mass at half the thrust, turning while moving, with the nav 52 ms late."""
    from service.config import load_vehicle

    vehicle = load_vehicle(SITL_4DOF)
    rec = _steady_run(vehicle, _gains(vehicle, 1.5, "reference"), (0.5, 0.3, 0.0, 0.2), 3.0, 0.5, 0.5, 0.052, 50.0, 2.0, 0.0)
    assert rec[:, 1].max() < 1e-8, rec[:, 1].max()


def test_issue22_over_estimated_drag_at_speed():
    """The BlueROV2 file on a vehicle with 0.15x its drag (tune's gains at 2 rad/s): the measured form is certified
    about rest and not at 1 m/s (the compensation's (1 - k_d)(d_lin + 2 d_quad |u|) of negative damping: radius
    1.140); the reference form at both (0.987)."""
    from service.config import load_vehicle
    from service.stability import Speeds

    vehicle = load_vehicle(BLUEROV2_4DOF)
    for drag_at, at_speed in (("measured", False), ("reference", True)):
        g = _gains(vehicle, 2.0, drag_at)
        rest = certify(vehicle.model, g, 50.0, delay_s=0.035, drag_range=(0.15, 0.15))
        moving = certify(vehicle.model, g, 50.0, delay_s=0.035, drag_range=(0.15, 0.15), speed=Speeds(1.0, 0.0, 0.0))
        assert rest.stable, (drag_at, rest)
        assert moving.stable == at_speed, (drag_at, moving.spectral_radius, moving.worst_motion)
        assert moving.worst_motion is not None and len(moving.worst_motion) == 4


def test_the_new_ranges_at_one_and_no_speed_are_the_old_certificate(sets):
    from service.stability import Speeds

    for vehicle, gains in sets.values():
        for kw in (dict(), dict(drag_range=(1, 1), mass_range=(1.0, 1.0)), dict(speed=Speeds())):
            c = certify(vehicle.model, gains, 50.0, delay_s=0.04, gain_range=(0.5, 2.0), **kw)
            old = certify(vehicle.model, gains, 50.0, delay_s=0.04, gain_range=(0.5, 2.0))
            assert c == old and "drag_range" not in c.as_dict()


def test_about_rest_mass_is_gain_over_mass():
    """About rest with no linear drag (ArduSub SITL's vehicle) the plant is B / k_m and its drag nothing: a mass
    scale k is a gain of 1 / k, exactly, and the drag scale does nothing."""
    from service.config import load_vehicle
    from service.stability import worst_case

    vehicle = load_vehicle(SITL_4DOF)
    g = _gains(vehicle, 1.5, "reference")
    for k in (0.5, 2.0):
        a = worst_case(vehicle.model, g, 50.0, 0.035, mass_range=(k, k), drag_range=(0.1, 3.0)).spectral_radius
        b = worst_case(vehicle.model, g, 50.0, 0.035, gain_range=(1 / k, 1 / k)).spectral_radius
        # to the central difference's h d of a quadratic drag at 0 (5e-5 N s/m), which the drag scale scales
        assert a == pytest.approx(b, abs=1e-6)


def test_the_law_jacobian_at_an_integral_state_is_the_law_differenced_there(paper_vehicle, paper_controller):
    """Kx(z3) = Kx(0) + (Kz(z3) - Kz(0)) K3^-1 dg1/dx (the law's structure), and the quadratic short cut for a linear
    Dd, against differencing the whole law at random integral states: Appendix I's Dd (speed terms, the general
    path) and tune's (linear, the short cut)."""
    from service.law import tracking_law
    from service.stability import _LawAt, _jacobian
    from service.tuning import gains_for

    rng = np.random.default_rng(7)
    for gains in (paper_controller.gains, gains_for(paper_vehicle.model, [1.2, 1.5, 1.1], "reference")):
        p = make_params(paper_vehicle.model, gains)
        for nu0 in ((0.0, 0.0, 0.0), (0.8, -0.3, 0.2), (0.0, 0.5, -0.4)):
            law = _LawAt(p, nu0)
            assert (law.H is None) == bool(np.any(gains.Dd.speed))
            for _ in range(3):
                z3 = rng.normal(size=3) / np.asarray(p.K3)
                Kx, Kz = law.jacobians(z3)
                full = _jacobian(lambda d: tracking_law(d[0:3], np.asarray(nu0) + d[3:6], (0.0,) * 3, nu0, law.acc,
                                                        tuple(z3 + d[6:9]), p).tau_c, 9)
                scale = np.abs(full).max()
                np.testing.assert_allclose(Kx, full[:, 0:6], atol=1e-6 * scale)
                np.testing.assert_allclose(Kz, full[:, 6:9], atol=1e-6 * scale)
                np.testing.assert_allclose(law.tau(z3), tracking_law((0.0,) * 3, nu0, (0.0,) * 3, nu0, law.acc, tuple(z3),
                                                                     p).tau_c, atol=1e-9 * scale)


def test_a_motion_the_thrusters_cannot_hold_is_left_out():
    """3x the drag at 2 m/s takes 1.7 kN in surge, the SITL vehicle's thrusters 206 N: with `reach` that motion is
    not part of the linear loop (saturated), without it, it is, and the radius there is its own."""
    from service.allocation import make_allocator
    from service.config import load_vehicle
    from service.stability import Speeds, reach_of, worst_case

    vehicle = load_vehicle(SITL_4DOF)
    g = _gains(vehicle, 1.5, "reference")
    reach = reach_of(make_allocator(vehicle.thrusters, dof=vehicle.dof))
    fast = Speeds(2.0, 0.0, 0.0)
    held = worst_case(vehicle.model, g, 50.0, 0.035, drag_range=(3.0, 3.0), speed=fast, reach=reach)
    every = worst_case(vehicle.model, g, 50.0, 0.035, drag_range=(3.0, 3.0), speed=fast)
    assert max(abs(x) for x in held.motion) <= 1.0 + 1e-9  # only the half-speed motions (1 m/s: 145 N) are held
    assert max(abs(x) for x in every.motion) > 1.0 or every.spectral_radius >= held.spectral_radius


def test_cli_drag_mass_and_speed():
    ok = _cli_bluerov2("--rate", "50", "--delay-ms", "35", "--gain-range", "0.5", "2", "--drag-range", "0.5", "2",
                       "--mass-range", "0.8", "1.25", "--speed", "0.5", "--json")
    assert ok.returncode in (0, 1), ok.stderr
    doc = json.loads(ok.stdout)
    assert doc["drag_range"] == [0.5, 2.0] and doc["mass_range"] == [0.8, 1.25]
    assert doc["speed"] == {"horizontal_m_s": 0.5, "heave_m_s": 0.0, "yaw_rate_rad_s": 0.0}
    assert 0.5 <= doc["worst_drag"] <= 2.0 and 0.8 <= doc["worst_mass"] <= 1.25 and len(doc["worst_motion"]) == 3
    assert (ok.returncode == 0) == (doc["spectral_radius"] < 1.0)
    text = _cli_bluerov2("--rate", "50", "--delay-ms", "35", "--drag-range", "0.5", "2", "--speed", "0.5")
    assert "drag 0.5-2" in text.stdout and "steady motion up to 0.5 m/s" in text.stdout
    assert "note: controller.bluerov2.toml states drag_range = [1, 1], mass_range = [1, 1]" in text.stdout
    for bad, why in ((("--drag-range", "2", "1"), "LO must not exceed HI"), (("--mass-range", "0", "1"), "mass scale"),
                     (("--speed", "-1"), "speed must be in")):
        r = _cli_bluerov2(*bad)
        assert r.returncode == 2 and why in r.stderr, (bad, r.stderr)
