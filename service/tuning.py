"""Choosing the PH gains from what a user knows (issue 15; `phtrack tune`, docs/tuning.md).

Near rest (R = I, C(.) = 0, Dd linear) the closed loop of eqs (21)-(26) decouples per DOF.
In the coordinates (p1 = z1, xt2, z3) of eq (22), with m = M_ii, a = Dd/m, b = D2 K2 and
c = D3 K3, one DOF's characteristic polynomial is (docs/tuning.md derives it)

    s^3 + (a + b + c) s^2 + (bc + K2 K3 + a (b + c) + K2/m + c D3/m) s
        + a (bc + K2 K3) + (c/m)(K2 + D3 b)

and the plant's own damping has cancelled: near rest the PH law *is* a PID on the position
error with the model's damping fed forward (Kd = m a2, Kp = m a1, Ki = m a0). So the sampled,
delayed loop near rest depends on three numbers per DOF, and the five PH gains only shape
how the loop leaves the linear region. We place a triple pole at -omega (critically damped:
the fastest decay for a given high-frequency gain, no oscillatory mode for the delay to
destabilise) with the closed form D3 = 0 (the integral then acts through the position error
only, z3' = R^T K2 xt2, eq 23):

    Dd = 2 m omega,  D2 K2 = omega,  K2 = m omega^2 / 2,  K3 = 1 / m,  D3 = 0

and choose omega per DOF within the interval the sampled-loop certificate accepts (at the
nav rate, the nav delay times `delay_factor`, over the plant-gain range), as high as the
noise-driven part of every thruster's command allows (within `noise_fraction` of its
limit): one scale on every DOF's highest certified bandwidth, none below its lowest. A target bandwidth (or settling time) is taken as it is, or refused with the reason. The reference model's limits are then the fastest 10 m goto (and
90 deg turn) whose feed-forward thrust against the design current stays within `share` of
each DOF's capacity. Pure functions; the shell is clients/tune.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from service.allocation import thrust_matrix
from service.config import Vehicle
from service.law import Gains
from service.model import Damping, VesselModel
from service.reference_model import RefModelParams, RefState
from service.reference_model import step as ref_step
from service.stability import certify, gain_grid, linearise, loop_parts, worst_radius

OMEGA_MIN = 0.05  # rad/s: slower than this is no controller (a 2 % settling of ~2.5 min)
RHO_EDGE = 0.9995  # "stable" at the margin: a hair inside 1, so gains written to 4-5 digits stay certified
SETTLE_X = 7.5415  # omega t at which e^-x (1 + x + x^2/2), a triple pole's envelope, is 2 %


class TuneError(ValueError):
    """Tuning cannot meet what was asked; the message says which DOF and which limit."""


@dataclass(frozen=True)
class NavNoise:
    """Standard deviations of one nav sample (white between samples), SI units, radians."""

    position_m: float = 0.0
    heading_rad: float = 0.0
    velocity_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    depth_m: float = 0.0  # 4 DOF
    heave_velocity_m_s: float = 0.0  # 4 DOF

    def state_std(self, n: int) -> np.ndarray:
        """Per component of x = [eta, nu] (2n)."""
        if n == 3:
            return np.array([self.position_m, self.position_m, self.heading_rad,
                             self.velocity_m_s, self.velocity_m_s, self.yaw_rate_rad_s])
        return np.array([self.position_m, self.position_m, self.depth_m, self.heading_rad,
                         self.velocity_m_s, self.velocity_m_s, self.heave_velocity_m_s, self.yaw_rate_rad_s])


@dataclass(frozen=True)
class TuneSpec:
    """What the user knows and wants. Every field is a `phtrack tune` option."""

    nav_rate_hz: float  # the rate the law sees new nav at (the certificate's rate)
    delay_s: float  # nav age at use plus the command path
    gain_range: tuple[float, float] = (0.5, 2.0)  # delivered / commanded wrench
    noise: NavNoise = NavNoise()
    current_m_s: float = 0.2  # design water current, any horizontal direction
    bandwidth: tuple[float | None, ...] | None = None  # rad/s per DOF; None: as fast as allowed
    delay_factor: float = 1.5  # certified at delay_s times this (a delay margin of 50 %)
    noise_fraction: float = 0.05  # noise-driven command std per thruster / its limit
    share: float = 0.7  # of each DOF's capacity the reference's feed-forward may use
    goto_m: float = 10.0  # the goto the reference limits are chosen for
    turn_deg: float = 90.0
    r_max: float = math.radians(30.0)  # rad/s: a cap on the reference's yaw rate (heading sensors, Coriolis)
    r_acc_max: float = math.radians(30.0)  # rad/s^2


@dataclass(frozen=True)
class RefLimits:
    omega: float
    v_max: float
    a_max: float
    r_max: float  # rad/s
    r_acc_max: float  # rad/s^2
    heave_v_max: float | None = None
    heave_a_max: float | None = None


@dataclass(frozen=True)
class Tuning:
    gains: Gains
    omega: tuple[float, ...]  # rad/s per DOF
    limited_by: tuple[str, ...]  # per DOF: "certificate" | "noise" | "target"
    reference: RefLimits
    spectral_radius: float  # worst over the gain range at the nav rate and delay
    worst_gain: float
    margin_radius: float  # the same at delay_s * delay_factor
    min_stable_rate_hz: int | None  # with the delay and gain range
    delay_margin_s: float | None  # at the nav rate, worst gain; None: over delay_margin_cap_s
    delay_margin_cap_s: float
    poles: tuple[tuple[complex, ...], ...]  # continuous closed-loop poles per DOF (nominal gain)
    noise_n: tuple[float, ...]  # predicted command noise std per thruster, N
    noise_pct: tuple[float, ...]  # the same, % of the thruster's smaller limit
    tau_noise: tuple[float, ...]  # per DOF, N or N m
    capacity: tuple[float, ...]  # per DOF, the largest wrench alone, N or N m
    goto_s: float  # the reference's time to within 5 cm of a goto_m goto
    turn_s: float  # ... and to within 1 deg of a turn_deg turn

    def settling_s(self) -> tuple[float, ...]:
        return tuple(SETTLE_X / w for w in self.omega)


# ----------------------------------------------------------------------------- gains


def axis_gains(m: float, omega: float) -> tuple[float, float, float, float, float]:
    """(K2, K3, D2, D3, Dd) of one DOF: a triple closed-loop pole at -omega (module docstring)."""
    return m * omega * omega / 2.0, 1.0 / m, 2.0 / (m * omega), 0.0, 2.0 * m * omega


def gains_for(model: VesselModel, omega) -> Gains:
    """Gains of every DOF from its bandwidth, m = M_ii (the coupling is the certificate's)."""
    rows = np.array([axis_gains(float(model.M[i, i]), float(w)) for i, w in enumerate(omega)])
    n = len(omega)
    return Gains(K2=rows[:, 0].copy(), K3=rows[:, 1].copy(), D2=rows[:, 2].copy(), D3=rows[:, 3].copy(),
                 Dd=Damping(linear=np.diag(rows[:, 4]), speed=np.zeros((n, n))))


def char_poly(m: float, K2: float, K3: float, D2: float, D3: float, Dd: float) -> tuple[float, float, float]:
    """(a2, a1, a0) of one DOF's closed loop near rest (module docstring)."""
    a, b, c = Dd / m, D2 * K2, D3 * K3
    return (a + b + c, b * c + K2 * K3 + a * (b + c) + K2 / m + c * D3 / m,
            a * (b * c + K2 * K3) + (c / m) * (K2 + D3 * b))


# ----------------------------------------------------------------------------- certificate


def _axis_block(model: VesselModel, gains: Gains, axis: int, rate_hz: float, delay_s: float):
    """One DOF's rows of the one-tick map P0 + g P1 (service.stability.loop_parts)."""
    P0, P1 = loop_parts(linearise(model, gains), rate_hz, delay_s)
    n = len(gains.K2)
    idx = [axis, n + axis] + list(range(2 * n + axis, P0.shape[0], n))
    return P0[np.ix_(idx, idx)], P1[np.ix_(idx, idx)]


def _worst(P0, P1, gain_range) -> float:
    return max(float(np.abs(np.linalg.eigvals(P0 + g * P1)).max()) for g in gain_grid(gain_range))


def axis_ok(model: VesselModel, omega, axis: int, spec: TuneSpec) -> bool:
    """Is this DOF certified (stable at delay_s * delay_factor over the gain range)?"""
    g = gains_for(model, omega)
    return _worst(*_axis_block(model, g, axis, spec.nav_rate_hz, spec.delay_s * spec.delay_factor), spec.gain_range) < RHO_EDGE


def _interval(ok, lo: float, hi: float, points: int = 60, iters: int = 30) -> tuple[float, float] | None:
    """The first interval of [lo, hi] where ok holds, scanning up a log grid (the first failure
    after a success ends it), each end then bisected. None: ok nowhere on the grid. (With plant
    gain g > 1 the model's damping, fed forward, is over-cancelled: (g - 1) D of negative
    damping, which too small a bandwidth cannot hold. So the certified bandwidths of a DOF are
    an interval with a lower end, not all those below a bound.)"""
    grid = [float(x) for x in np.geomspace(lo, hi, points)]
    first = last = None
    below = above = None
    for j, x in enumerate(grid):
        if ok(x):
            if first is None:
                first, below = x, (grid[j - 1] if j > 0 else None)
            last = x
        elif first is not None:
            above = x
            break
    if first is None:
        return None

    def bisect(good, bad):
        for _ in range(iters):
            mid = math.sqrt(good * bad)
            good, bad = (mid, bad) if ok(mid) else (good, mid)
            if max(good, bad) / min(good, bad) < 1.0 + 1e-4:
                break
        return good

    return (first if below is None else bisect(first, below)), (last if above is None else bisect(last, above))


def _between(lo, hi, s: float) -> list[float]:
    """Per DOF, max(lo, k hi) with k = k0^(1 - s), k0 = min(lo / hi): s = 1 the highest certified
    bandwidths, lower s one scale on all of them, no DOF below its lowest; s = 0 every lowest."""
    k0 = min(a / b for a, b in zip(lo, hi))
    k = k0 ** (1.0 - s)
    return [max(a, k * b) for a, b in zip(lo, hi)]


def _delay_margin(lin, rate_hz: float, gain_range, cap: float, resolution_s: float = 5e-4) -> float | None:
    """The largest stable delay up to `cap` (None: stable there), as service.stability.delay_margin
    but scanned in 16 steps of the cap, not quarter ticks: at 200 Hz the delayed state has a row per
    tick in flight, and a quarter-tick scan to 250 ms took a minute. (A loop unstable only inside a
    step and stable again above it would be missed; the certificate at the stated delay is exact.)"""
    stable = lambda d: worst_radius(lin, rate_hz, d, gain_range)[0] < 1.0  # noqa: E731
    if not stable(0.0):
        return 0.0
    lo = 0.0
    for k in range(1, 17):
        hi = cap * k / 16.0
        if not stable(hi):
            break
        lo = hi
    else:
        return None
    while hi - lo > resolution_s:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def _largest_s(ok, iters: int = 40) -> float | None:
    """The largest s in [0, 1] with ok(s), for ok true below some s* (bisection); None: not even 0."""
    if ok(1.0):
        return 1.0
    if not ok(0.0):
        return None
    good, bad = 0.0, 1.0
    for _ in range(iters):
        mid = 0.5 * (good + bad)
        good, bad = (mid, bad) if ok(mid) else (good, mid)
    return good


# ----------------------------------------------------------------------------- noise and capacity


def _pinv(vehicle: Vehicle) -> np.ndarray:
    return np.linalg.pinv(thrust_matrix(vehicle.thrusters, vehicle.dof))


def thruster_limits(vehicle: Vehicle) -> np.ndarray:
    """Each thruster's smaller limit, N."""
    return np.array([min(t.max_forward_n, t.max_reverse_n) for t in vehicle.thrusters])


def capacity(vehicle: Vehicle) -> np.ndarray:
    """Per DOF, the largest wrench it can have alone through the allocation's B^+ (N, N m)."""
    pinv, lim = _pinv(vehicle), thruster_limits(vehicle)
    return np.array([float(np.min(lim / np.maximum(np.abs(pinv[:, i]), 1e-12))) for i in range(vehicle.n)])


def command_noise(vehicle: Vehicle, gains: Gains, noise: NavNoise) -> tuple[np.ndarray, np.ndarray]:
    """(tau std per DOF, force std per thruster) driven by nav noise through the law's
    Jacobian at rest, d tau_c / d [eta, nu] (eqs 19, 26; linearised), white per nav sample."""
    lin = linearise(vehicle.model, gains)
    sx = noise.state_std(vehicle.n)
    cov_tau = lin.Kx @ np.diag(sx * sx) @ lin.Kx.T
    pinv = _pinv(vehicle)
    cov_f = pinv @ cov_tau @ pinv.T
    return np.sqrt(np.maximum(np.diag(cov_tau), 0.0)), np.sqrt(np.maximum(np.diag(cov_f), 0.0))


def noise_ok(vehicle: Vehicle, omega, spec: TuneSpec) -> bool:
    _, f = command_noise(vehicle, gains_for(vehicle.model, omega), spec.noise)
    return bool(np.all(f <= spec.noise_fraction * thruster_limits(vehicle) * (1.0 + 1e-9)))


# ----------------------------------------------------------------------------- reference limits


def _drag(model: VesselModel, axis: int, speed: float) -> float:
    """|D(nu) nu| along one DOF at that speed through the water (eq 5)."""
    nu = np.zeros(model.M.shape[0])
    nu[axis] = speed
    return float(abs((model.D.matrix(nu) @ nu)[axis]))


def _fastest(model: VesselModel, axes, budget, distance: float, current: float) -> tuple[float, float]:
    """(v, a) minimising distance/v + v/a (a trapezoidal move) with drag(v + current) +
    m a <= budget on every axis named."""
    best = (math.inf, 0.0, 0.0)
    for v in np.geomspace(1e-3, 10.0, 400):
        a = min((b - _drag(model, i, v + current)) / float(model.M[i, i]) for i, b in zip(axes, budget))
        if a <= 0.0:
            break
        t = distance / v + v / a
        if t < best[0]:
            best = (t, float(v), float(a))
    if best[1] == 0.0:
        raise TuneError(f"the thrusters cannot move the vehicle against a {current:g} m/s current within the "
                        "share of their capacity allowed")
    return best[1], best[2]


def reference_limits(vehicle: Vehicle, omega, spec: TuneSpec) -> RefLimits:
    """The reference model's limits: the fastest goto and turn whose feed-forward (m eta*''
    plus the drag at v_max against the design current) stays within `share` of capacity;
    the filter's omega at the slowest horizontal loop's (the loop then follows its reference)."""
    cap = spec.share * capacity(vehicle)
    model, n = vehicle.model, vehicle.n
    y = n - 1
    for i in (0, 1):
        if _drag(model, i, spec.current_m_s) >= cap[i]:
            raise TuneError(f"{vehicle.dof[i]}: holding against a {spec.current_m_s:g} m/s current takes "
                            f"{_drag(model, i, spec.current_m_s):.0f} N, over {100 * spec.share:g} % of the "
                            f"{cap[i] / spec.share:.0f} N the thrusters give")
    v, a = _fastest(model, (0, 1), cap[0:2], spec.goto_m, spec.current_m_s)
    r, ra = _fastest(model, (y,), cap[y:y + 1], math.radians(spec.turn_deg), 0.0)
    r, ra = min(r, spec.r_max), min(ra, spec.r_acc_max)
    heave = {}
    if n == 4:
        hb = cap[2] - abs(vehicle.net_buoyancy_n)
        if hb <= 0.0:
            raise TuneError(f"heave: the net buoyancy {vehicle.net_buoyancy_n:g} N takes all of "
                            f"{100 * spec.share:g} % of the heave capacity {cap[2] / spec.share:.0f} N")
        hv, ha = _fastest(model, (2,), (hb,), 2.0, 0.0)
        heave = {"heave_v_max": hv, "heave_a_max": ha}
    w_ref = min(omega[0], omega[1])
    return RefLimits(omega=float(w_ref), v_max=v, a_max=a, r_max=r, r_acc_max=ra, **heave)


def settle_time(ref: RefLimits, n: int, goal, tol_pos: float, tol_yaw: float, dt: float = 0.01, t_max: float = 600.0) -> float:
    """Time for the reference model (service.reference_model.step) from rest to within tol of goal."""
    p = RefModelParams(ref.omega, 1.0, ref.v_max, ref.a_max, ref.r_max, ref.r_acc_max, ref.heave_v_max, ref.heave_a_max)
    s = RefState.at_rest((0.0,) * n)
    t, last_out = 0.0, 0.0
    while t < t_max:
        s = ref_step(s, goal, p, dt)
        t += dt
        pos_err = math.hypot(s.pos[0] - goal[0], s.pos[1] - goal[1])
        if pos_err > tol_pos or abs(s.pos[-1] - goal[-1]) > tol_yaw:
            last_out = t
        elif t - last_out > 5.0:
            break
    return last_out


# ----------------------------------------------------------------------------- tune


def tune(vehicle: Vehicle, spec: TuneSpec) -> Tuning:
    """Gains, reference limits and their report for this vehicle and spec (module docstring).
    Raises TuneError, naming the DOF and the limit, when a target cannot be met."""
    n, model = vehicle.n, vehicle.model
    if spec.bandwidth is not None and len(spec.bandwidth) != n:
        raise TuneError(f"a bandwidth per DOF ({', '.join(vehicle.dof)}): {n} values, got {len(spec.bandwidth)}")
    top = math.pi * spec.nav_rate_hz  # Nyquist: no sampled loop is faster
    lo, hi = [1.0] * n, [1.0] * n
    limited = ["certificate"] * n
    for i in range(n):  # each DOF alone on its block of the one-tick map
        def ok(w, i=i):
            trial = [1.0] * n
            trial[i] = w
            return axis_ok(model, trial, i, spec)
        found = _interval(ok, OMEGA_MIN, top)
        if found is None:
            raise TuneError(f"{vehicle.dof[i]}: no bandwidth from {OMEGA_MIN:g} rad/s is certified at "
                            f"{spec.nav_rate_hz:g} Hz with {spec.delay_s * spec.delay_factor * 1e3:g} ms delay "
                            f"({spec.delay_factor:g} x {spec.delay_s * 1e3:g}) over plant gain "
                            f"{spec.gain_range[0]:g}-{spec.gain_range[1]:g}")
        lo[i], hi[i] = found
        target = None if spec.bandwidth is None else spec.bandwidth[i]
        if target is not None:
            if not lo[i] <= target <= hi[i]:
                raise TuneError(f"{vehicle.dof[i]}: a bandwidth of {target:g} rad/s is not certified at "
                                f"{spec.nav_rate_hz:g} Hz with {spec.delay_s * spec.delay_factor * 1e3:g} ms delay over "
                                f"plant gain {spec.gain_range[0]:g}-{spec.gain_range[1]:g}: only {lo[i]:.3g}-{hi[i]:.3g} "
                                "rad/s is" + (" (a faster nav rate or a shorter delay allows more)" if target > hi[i] else
                                               " (below it the fed-forward damping, over-cancelled at the top of the gain "
                                               "range, is not held)"))
            lo[i] = hi[i] = target
            limited[i] = "target"
    # the noise of every DOF reaches every thruster: one scale on the highest certified bandwidths,
    # none below its lowest (_between), as high as the bound allows
    s_noise = _largest_s(lambda s: noise_ok(vehicle, _between(lo, hi, s), spec))
    if s_noise is None:
        _, f = command_noise(vehicle, gains_for(model, lo), spec.noise)
        worst = int(np.argmax(f / thruster_limits(vehicle)))
        what = "the target bandwidth" if all(t == "target" for t in limited) else "the lowest certified bandwidths"
        raise TuneError(f"nav noise: with {what} ({', '.join(f'{d} {w:.3g}' for d, w in zip(vehicle.dof, lo))} rad/s) "
                        f"the command noise of thruster {vehicle.thrusters[worst].name} is "
                        f"{100 * f[worst] / thruster_limits(vehicle)[worst]:.1f} % of its limit, over the "
                        f"{100 * spec.noise_fraction:g} % allowed (less noisy nav, or a larger --noise-fraction)")
    if s_noise < 1.0:
        limited = [t if t == "target" else "noise" for t in limited]

    # the whole loop (the DOF couple through M's off-diagonal terms): the highest s it is certified at
    def coupled(s):
        g = gains_for(model, _between(lo, hi, s))
        return worst_radius(linearise(model, g), spec.nav_rate_hz, spec.delay_s * spec.delay_factor, spec.gain_range)[0] < RHO_EDGE

    s = s_noise if coupled(s_noise) else _largest_s(lambda x: x <= s_noise and coupled(x))
    if s is None:
        raise TuneError("the coupled loop (through the model's off-diagonal mass) is not certified anywhere between "
                        "the DOF's own certified bandwidths")
    omega = _between(lo, hi, s)
    gains = gains_for(model, omega)
    margin = worst_radius(linearise(model, gains), spec.nav_rate_hz, spec.delay_s * spec.delay_factor, spec.gain_range)[0]
    cert = certify(model, gains, spec.nav_rate_hz, delay_s=spec.delay_s, gain_range=spec.gain_range)
    # the delay margin, searched up to 4x the delay (at least 0.25 s): past that it is "more than"
    # (its scan grows the state with the delay: up to 1 s at a fast rate took minutes)
    cap = max(4.0 * spec.delay_s, 0.25)
    dm = _delay_margin(linearise(model, gains), spec.nav_rate_hz, spec.gain_range, cap)
    poles = tuple(tuple(complex(x) for x in np.roots([1.0, *char_poly(float(model.M[i, i]), *(float(v[i]) for v in
                  (gains.K2, gains.K3, gains.D2, gains.D3, np.diag(gains.Dd.linear))))])) for i in range(n))
    tau_n, f_n = command_noise(vehicle, gains, spec.noise)
    ref = reference_limits(vehicle, omega, spec)
    goal = (spec.goto_m,) + (0.0,) * (n - 1)
    turn = (0.0,) * (n - 1) + (math.radians(spec.turn_deg),)
    return Tuning(
        gains=gains, omega=tuple(float(w) for w in omega), limited_by=tuple(limited), reference=ref,
        spectral_radius=cert.spectral_radius, worst_gain=cert.worst_gain, margin_radius=margin,
        min_stable_rate_hz=cert.min_stable_rate_hz, delay_margin_s=dm, delay_margin_cap_s=cap, poles=poles,
        noise_n=tuple(float(x) for x in f_n),
        noise_pct=tuple(float(100.0 * x / lim) for x, lim in zip(f_n, thruster_limits(vehicle))),
        tau_noise=tuple(float(x) for x in tau_n), capacity=tuple(float(x) for x in capacity(vehicle)),
        goto_s=settle_time(ref, n, goal, 0.05, math.radians(1.0)),
        turn_s=settle_time(ref, n, turn, 0.05, math.radians(1.0)),
    )


def with_bandwidth(spec: TuneSpec, bandwidth) -> TuneSpec:
    return replace(spec, bandwidth=None if bandwidth is None else tuple(bandwidth))
