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

from service.allocation import make_allocator, thrust_matrix
from service.config import Vehicle
from service.law import DRAG_AT, Gains, make_params, tracking_law
from service.model import Damping, VesselModel
from service.reference_model import RefModelParams, RefState
from service.reference_model import step as ref_step
from service.stability import (Linearisation, Speeds, _jacobian, _rho, certified_speed, certify, gain_grid, linearise,
                               loop_parts, plant_at, range_grid, reach_of, worst_case, worst_radius)

OMEGA_MIN = 0.05  # rad/s: slower than this is no controller (a 2 % settling of ~2.5 min)
RHO_EDGE = 0.9995  # "stable" at the margin: a hair inside 1, so gains written to 4-5 digits stay certified
# Certified over drag and mass ranges, a loop has slow modes whose radius per tick is near 1 by nature: 3x the
# file's drag on half its mass puts the integral's pair at ~0.1 rad/s, 0.9997 per 50 Hz tick, stable. Rounding the
# gains to 5 digits (5e-5 relative) moves a radius by about that much where it is delay-bound and far less where it
# is slow, so 1e-4 below 1 keeps a written file certified without refusing the slow modes (RHO_EDGE would)
ROBUST_EDGE = 1.0 - 1e-4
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
    # issue 22: the vehicle's drag and mass over the file's, and the steady motions (the reference's limits times
    # speed_margin; None: rest only) the certificate covers; drag_at None: "measured" if it certifies, else "reference"
    drag_range: tuple[float, float] = (1.0, 1.0)
    mass_range: tuple[float, float] = (1.0, 1.0)
    speed_margin: float | None = None
    drag_at: str | None = None

    @property
    def robust(self) -> bool:
        """Certified over drag, mass or speed, not only about rest over the plant gain (the tune of issue 15)."""
        return self.drag_range != (1.0, 1.0) or self.mass_range != (1.0, 1.0) or self.speed_margin is not None

    def ranges(self) -> str:
        """The ranges certified, as the messages and the report name them."""
        out = f"plant gain {self.gain_range[0]:g}-{self.gain_range[1]:g}"
        if self.robust:
            out += (f", drag {self.drag_range[0]:g}-{self.drag_range[1]:g}, mass {self.mass_range[0]:g}-"
                    f"{self.mass_range[1]:g}")
        return out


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
    drag_at: str = "measured"  # the form of eq (19)'s drag term the gains are certified with
    drag_note: str | None = None  # why that form (when tune chose it)
    speed: Speeds | None = None  # the steady motions certified (None: rest only)
    worst_drag: float = 1.0  # where the worst radius is: drag and mass scales, steady body velocity
    worst_mass: float = 1.0
    worst_motion: tuple[float, ...] | None = None
    speed_factors: tuple[float, float, float] = (1.0, 1.0, 1.0)  # of the reference's (horizontal, heave, yaw) speed
                                                                  # limits kept: lowered to what is certified

    def settling_s(self) -> tuple[float, ...]:
        return tuple(SETTLE_X / w for w in self.omega)


# ----------------------------------------------------------------------------- gains


def axis_gains(m: float, omega: float) -> tuple[float, float, float, float, float]:
    """(K2, K3, D2, D3, Dd) of one DOF: a triple closed-loop pole at -omega (module docstring)."""
    return m * omega * omega / 2.0, 1.0 / m, 2.0 / (m * omega), 0.0, 2.0 * m * omega


def gains_for(model: VesselModel, omega, drag_at: str = "measured") -> Gains:
    """Gains of every DOF from its bandwidth, m = M_ii (the coupling is the certificate's).

    With drag_at = "reference" the law does not feed the model's damping back (its D(nu) nu is taken at the
    reference's nu*), so near rest the vehicle's own linear damping d adds to the loop's Kd = Dd + m D2 K2:
    Dd = 2 m omega - d keeps the triple pole, floored at m omega (a vehicle that damped is then more damped
    than the triple pole, never less)."""
    rows = np.array([axis_gains(float(model.M[i, i]), float(w)) for i, w in enumerate(omega)])
    n = len(omega)
    dd = rows[:, 4].copy()
    if drag_at == "reference":
        m = np.diag(model.M)
        dd = np.maximum(dd - np.diag(model.D.linear), m * np.asarray(omega, dtype=float))
    return Gains(K2=rows[:, 0].copy(), K3=rows[:, 1].copy(), D2=rows[:, 2].copy(), D3=rows[:, 3].copy(),
                 Dd=Damping(linear=np.diag(dd), speed=np.zeros((n, n))), drag_at=drag_at)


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


AXIS_LEVELS = (0.5, 1.0)  # of the axis's certified speed, besides rest, in the per-DOF scan


def _axis_law(p, nu0, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Kx, Kz, Gx, Gz) of one DOF's own states [eta_i, nu_i], z3_i, by differencing the law along them about the
    steady motion nu0 (reference at the vehicle, moving with it; service.stability's linearisation at speed)."""
    n = p.n
    zero = (0.0,) * n
    nu = np.asarray(nu0, dtype=float)

    def law(d):  # d = [eta_i, nu_i, z3_i]
        eta, v, z = np.zeros(n), nu.copy(), np.zeros(n)
        eta[axis], z[axis] = d[0], d[2]
        v[axis] += d[1]
        o = tracking_law(eta, v, zero, tuple(nu), zero, z, p)
        return (o.tau_c[axis], o.z3_dot[axis])

    j = _jacobian(law, 3)
    return j[0:1, 0:2], j[0:1, 2:3], j[1:2, 0:2], j[1:2, 2:3]


class _AxisCheck:
    """One DOF alone (its rows of the plant and the law, nothing else), about rest and about motion along
    itself at AXIS_LEVELS of `speed`, over the plant gain, drag and mass (RANGE_POINTS scales each): the
    per-DOF scan's certificate. A motion whose steady command is over `cap` (this DOF's capacity alone) is left
    out, as certify's `reach` leaves it out. Along one's own axis the equilibrium's z3 reaches this DOF's rows only through
    the C(z1) g1 of other DOF (zero for a diagonal M), so the map is affine in g here (P0 + g P1); the coupled
    loop, equilibria and all, is certify's."""

    def __init__(self, model: VesselModel, axis: int, speed: float, spec: TuneSpec, cap: float = math.inf):
        self.model, self.axis, self.spec, self.cap = model, axis, spec, cap
        n = model.M.shape[0]
        self.motions = [tuple(0.0 for _ in range(n))]
        for level in AXIS_LEVELS if speed > 0.0 else ():
            nu0 = [0.0] * n
            nu0[axis] = speed * level
            self.motions.append(tuple(nu0))
        self.plants = [plant_at(model, nu0) for nu0 in self.motions]  # no gains in them: once per DOF
        self.drag, self.mass = range_grid("drag", spec.drag_range), range_grid("mass", spec.mass_range)
        self.edge = ROBUST_EDGE

    def ok(self, gains: Gains) -> bool:
        spec, i = self.spec, self.axis
        n = self.model.M.shape[0]
        idx = [i, n + i]
        p = make_params(self.model, gains)
        delay = spec.delay_s * spec.delay_factor
        for nu0, plant in zip(self.motions, self.plants):
            Kx, Kz, Gx, Gz = _axis_law(p, nu0, i)
            for mass in self.mass:
                for drag in self.drag:
                    force = abs(mass * plant.tau_C[i] + drag * plant.tau_D[i])  # the steady force, delivered
                    gains_held = [g for g in gain_grid(spec.gain_range) if force <= g * self.cap]
                    if not gains_held:
                        continue
                    A = plant.A(drag, mass)[np.ix_(idx, idx)]
                    B = (plant.B / mass)[np.ix_(idx, [i])]
                    P0, P1 = loop_parts(Linearisation(A=A, B=B, Kx=Kx, Kz=Kz, Gx=Gx, Gz=Gz), spec.nav_rate_hz, delay)
                    if max(_rho(P0 + g * P1) for g in gains_held) >= self.edge:
                        return False
        return True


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
    return _delay_margin_of(lambda d: worst_radius(lin, rate_hz, d, gain_range)[0] < 1.0, cap, resolution_s)


def _delay_margin_of(stable, cap: float, resolution_s: float = 5e-4) -> float | None:
    """_delay_margin's scan for any loop: stable(d) at delay d."""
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


def _largest_s_below(ok, s_max: float, step: float = 0.05, iters: int = 8) -> float | None:
    """The largest s in [0, s_max] with ok(s), for ok true on an interval: scanned down from s_max in `step`s to the
    first s that is ok, then bisected up towards the failure above it; None: no step is ok."""
    grid = [s_max - k * step for k in range(int(s_max / step) + 1)] + ([0.0] if s_max % step else [])
    for j, x in enumerate(grid):
        if ok(x):
            if j == 0:
                return x
            good, bad = x, grid[j - 1]
            for _ in range(iters):
                mid = 0.5 * (good + bad)
                good, bad = (mid, bad) if ok(mid) else (good, mid)
            return good
    return None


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


def noise_ok(vehicle: Vehicle, omega, spec: TuneSpec, drag_at: str = "measured") -> bool:
    _, f = command_noise(vehicle, gains_for(vehicle.model, omega, drag_at), spec.noise)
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


# ----------------------------------------------------------------------------- plausibility (issue 22)

G = 9.81  # m/s^2
ADDED_MASS_RATIO = 5.0  # the largest translational M_ii over the smallest
ACCEL_G = 4.0  # a translational DOF's capacity alone / its mass, in g
YAW_INERTIA = (0.02, 10.0)  # I_z over m r^2: m the smallest translational mass, r the farthest thruster's radius


def implausible(vehicle: Vehicle) -> list[str]:
    """What in a vehicle file's model no real vehicle has: one line per problem, naming the file, the key, the
    value and the bound (docs/tuning.md gives the physics of each). [] when plausible.

    - Added mass is >= 0, so every translational M_ii is at least the rigid body's mass m: M_ii >= m, and the
      smallest is an upper bound on m. A plate-like frame broadside has at most ~4 m of added mass, so the
      largest over the smallest is <= ADDED_MASS_RATIO (the BlueROV2's heave/surge is 1.6).
    - Thrust: a vehicle weighs at least 4x its thrusters, and a thruster gives at most ~15x its own weight (the
      T200: 51.5 N from 344 g), so capacity / M_ii <= ACCEL_G g (BlueROV2 0.6 g, ArduSub SITL's vehicle 2 g).
    - Every DOF is damped (a vehicle in water is). How much is drag_range's to cover (0.1-3 by default): a
      wrong drag is what the certificate covers; a mass off by more than mass_range is what it cannot.
    - Yaw inertia over m r^2 within YAW_INERTIA (a ring of mass at the thrusters' radius is 1).
    """
    model, n, path = vehicle.model, vehicle.n, vehicle.path
    M = np.diag(model.M)
    trans = [i for i, d in enumerate(vehicle.dof) if d in ("surge", "sway", "heave")]
    out = []
    m_min = float(min(M[i] for i in trans))
    i_min = min(trans, key=lambda i: M[i])
    for i in trans:
        if M[i] > ADDED_MASS_RATIO * m_min:
            out.append(f"{path}: [model] M[{i}][{i}] ({vehicle.dof[i]} mass) {M[i]:.4g} kg is over {ADDED_MASS_RATIO:g} x "
                       f"the {vehicle.dof[i_min]} mass {m_min:.4g} kg: added mass is >= 0, so every translational mass is at "
                       f"least the rigid body's, and no frame has over {ADDED_MASS_RATIO - 1:g}x its mass added; one of "
                       "the two is wrong (identify near the surface under-fits heave)")
    cap = capacity(vehicle)
    for i in trans:
        a = cap[i] / M[i]
        if a > ACCEL_G * G:
            out.append(f"{path}: [model] M[{i}][{i}] ({vehicle.dof[i]} mass) {M[i]:.4g} kg: the thrusters ({cap[i]:.4g} N "
                       f"alone) would accelerate it at {a / G:.3g} g, over {ACCEL_G:g} g (a vehicle weighs at least 4x its "
                       f"thrusters, and a thruster gives at most ~15x its weight): the mass is at least "
                       f"{cap[i] / (ACCEL_G * G):.3g} kg")
    for i in range(n):
        d1, d2 = float(model.D.linear[i, i]), float(model.D.speed[i, i])
        if d1 <= 0.0 and d2 <= 0.0:
            out.append(f"{path}: [model] D_linear[{i}][{i}] and D_speed[{i}][{i}] ({vehicle.dof[i]}): both 0, an undamped "
                       "DOF: a vehicle in water has drag in every DOF")
            continue
    if n >= 3 and vehicle.dof[-1] == "yaw":
        r = max((math.hypot(t.x, t.y) for t in vehicle.thrusters), default=0.0)
        if r > 0.0:
            k = float(M[n - 1]) / (m_min * r * r)
            if not YAW_INERTIA[0] <= k <= YAW_INERTIA[1]:
                out.append(f"{path}: [model] M[{n - 1}][{n - 1}] (yaw inertia) {M[n - 1]:.4g} kg m^2 is {k:.3g} x m r^2 (m = "
                           f"{m_min:.4g} kg, thrusters out to r = {r:.3g} m), outside {YAW_INERTIA[0]:g}-{YAW_INERTIA[1]:g} "
                           "(a ring of the whole mass at the thrusters is 1)")
    return out


# ----------------------------------------------------------------------------- tune


SPEED_STEPS = 5  # halvings of each reference speed limit's factor when the loop is not certified at its top (3 %)


def tune(vehicle: Vehicle, spec: TuneSpec) -> Tuning:
    """Gains, reference limits and their report for this vehicle and spec (module docstring).
    Raises TuneError, naming the DOF and the limit, when a target cannot be met.

    Robust (drag, mass or speed ranges): with drag_at None, the paper's form ("measured") is taken when it is
    certified at the reference's full speed limits, else "reference" (Tuning.drag_note says why), whose
    reference limits are lowered, kind by kind, to the speeds its loop is certified at."""
    if spec.drag_at is not None and spec.drag_at not in DRAG_AT:
        raise TuneError(f"drag_at must be one of {', '.join(DRAG_AT)}, got {spec.drag_at!r}")
    if not spec.robust:
        return _tune(vehicle, spec, spec.drag_at or "measured", None, lower_speeds=False)
    if spec.drag_at is not None:
        return _tune(vehicle, spec, spec.drag_at, None, lower_speeds=True)
    try:
        return _tune(vehicle, spec, "measured", None, lower_speeds=False)
    except TuneError as measured:
        note = f"drag_at = reference: with drag_at = measured, {measured}"
        try:
            return _tune(vehicle, spec, "reference", note, lower_speeds=True)
        except TuneError as e:
            raise TuneError(f"{e} (and with drag_at = measured: {measured})") from None


def _what(spec: TuneSpec, speed: Speeds | None) -> str:
    """The certificate's conditions, for messages."""
    out = (f"at {spec.nav_rate_hz:g} Hz with {spec.delay_s * spec.delay_factor * 1e3:g} ms delay "
           f"({spec.delay_factor:g} x {spec.delay_s * 1e3:g}) over {spec.ranges()}")
    if speed is not None and speed.moving:
        out += (f", at up to {speed.horizontal:.3g} m/s" + (f", heave {speed.heave:.3g} m/s" if speed.heave else "")
                + f", {math.degrees(speed.yaw_rate):.3g} deg/s")
    return out


def _tune(vehicle: Vehicle, spec: TuneSpec, drag_at: str, note: str | None, lower_speeds: bool) -> Tuning:
    """tune() with one form of the drag term. lower_speeds False: certified at the full speeds (every DOF's scan
    and the coupled loop at them); True: bandwidths certified at rest (over the ranges), then the highest speed
    limits, kind by kind, the coupled loop is certified at."""
    n, model = vehicle.n, vehicle.model
    if spec.bandwidth is not None and len(spec.bandwidth) != n:
        raise TuneError(f"a bandwidth per DOF ({', '.join(vehicle.dof)}): {n} values, got {len(spec.bandwidth)}")
    top = math.pi * spec.nav_rate_hz  # Nyquist: no sampled loop is faster
    lo, hi = [1.0] * n, [1.0] * n
    limited = ["certificate"] * n
    # the reference's speed limits do not depend on the bandwidths (only its filter's omega does)
    full = certified_speed(reference_limits(vehicle, [1.0] * n, spec), spec.speed_margin) if spec.speed_margin else None
    scan_speed = None if lower_speeds else full  # what the DOF's scans and the bandwidths' search certify at
    reach = reach_of(make_allocator(vehicle.thrusters, dof=vehicle.dof)) if spec.robust else None
    what = _what(spec, scan_speed)
    own = (lambda i: 0.0) if scan_speed is None else (
        lambda i: scan_speed.heave if vehicle.dof[i] == "heave" else scan_speed.yaw_rate if i == n - 1
        else scan_speed.horizontal)
    form = f" with drag_at = {drag_at}" if spec.robust else ""
    for i in range(n):  # each DOF alone on its block of the one-tick map
        check = _AxisCheck(model, i, own(i), spec, float(capacity(vehicle)[i])) if spec.robust else None

        def ok(w, i=i, check=check):
            trial = [1.0] * n
            trial[i] = w
            if check is None:
                return axis_ok(model, trial, i, spec)
            return check.ok(gains_for(model, trial, drag_at))
        found = _interval(ok, OMEGA_MIN, top)
        if found is None:
            raise TuneError(f"{vehicle.dof[i]}: no bandwidth from {OMEGA_MIN:g} rad/s is certified {what}{form}")
        lo[i], hi[i] = found
        target = None if spec.bandwidth is None else spec.bandwidth[i]
        if target is not None:
            if not lo[i] <= target <= hi[i]:
                raise TuneError(f"{vehicle.dof[i]}: a bandwidth of {target:g} rad/s is not certified {what}{form}: only "
                                f"{lo[i]:.3g}-{hi[i]:.3g} rad/s is"
                                + (" (a faster nav rate or a shorter delay allows more)" if target > hi[i] else
                                   " (below it the fed-forward damping, over-cancelled at the top of the gain "
                                   "range, is not held)"))
            lo[i] = hi[i] = target
            limited[i] = "target"
    # the noise of every DOF reaches every thruster: one scale on the highest certified bandwidths,
    # none below its lowest (_between), as high as the bound allows
    s_noise = _largest_s(lambda s: noise_ok(vehicle, _between(lo, hi, s), spec, drag_at))
    if s_noise is None:
        _, f = command_noise(vehicle, gains_for(model, lo, drag_at), spec.noise)
        worst = int(np.argmax(f / thruster_limits(vehicle)))
        which = "the target bandwidth" if all(t == "target" for t in limited) else "the lowest certified bandwidths"
        raise TuneError(f"nav noise: with {which} ({', '.join(f'{d} {w:.3g}' for d, w in zip(vehicle.dof, lo))} rad/s) "
                        f"the command noise of thruster {vehicle.thrusters[worst].name} is "
                        f"{100 * f[worst] / thruster_limits(vehicle)[worst]:.1f} % of its limit, over the "
                        f"{100 * spec.noise_fraction:g} % allowed (less noisy nav, or a larger --noise-fraction)")
    if s_noise < 1.0:
        limited = [t if t == "target" else "noise" for t in limited]

    delay_m = spec.delay_s * spec.delay_factor
    edge = ROBUST_EDGE if spec.robust else RHO_EDGE

    def radius(g: Gains, speed: Speeds | None, quick: bool = False):
        """The worst over the ranges and motions at 1.5 x the delay: (radius, where), the daemon's certificate
        (quick: SEARCH_POINTS and no refinement, for a search whose result is then certified in full)."""
        if not spec.robust:
            return worst_radius(linearise(model, g), spec.nav_rate_hz, delay_m, spec.gain_range)[0], None
        w = worst_case(model, g, spec.nav_rate_hz, delay_m, spec.gain_range, spec.drag_range, spec.mass_range, speed,
                       reach, refine=not quick, points=SEARCH_POINTS if quick else (9, 3))
        return w.spectral_radius, w

    # the whole loop (the DOF couple through M's off-diagonal terms, and at speed through the heading and
    # C(nu)): the highest s it is certified at
    def coupled(s, quick=False):
        return radius(gains_for(model, _between(lo, hi, s), drag_at), scan_speed, quick)[0] < edge

    if not spec.robust:
        s = s_noise if coupled(s_noise) else _largest_s(lambda x: x <= s_noise and coupled(x))
    else:  # over drag and mass ranges the certified scales are an interval too (slow modes at its bottom):
        # scanned down quickly, then certified in full, a step lower at a time if need be
        s = _largest_s_below(lambda x: coupled(x, quick=True), s_noise, step=0.1, iters=5)
        while s is not None and not coupled(s):
            s = None if s <= 0.0 else max(0.0, s - 0.05)
    if s is None:
        why = ("the coupled loop (through the model's off-diagonal mass) is not certified anywhere between "
               "the DOF's own certified bandwidths")
        if spec.robust:
            rho, w = radius(gains_for(model, lo, drag_at), scan_speed)
            why = (f"{_dof_of(vehicle, w)}: the coupled loop is not certified {what}{form} anywhere between the DOF's "
                   f"own certified bandwidths (at the lowest, radius {rho:.4f} at gain {w.gain:.3g}, drag {w.drag:.3g}, "
                   f"mass {w.mass:.3g}, nu {_fmt_nu(w.motion)})")
        raise TuneError(why)
    factors, speed = (1.0, 1.0, 1.0), full
    if lower_speeds and full is not None:
        s, factors, speed = _trade_speed(vehicle, spec, drag_at, lo, hi, s, full, reach, edge, form)
    omega = _between(lo, hi, s)
    gains = gains_for(model, omega, drag_at)
    margin = radius(gains, speed)[0]
    kw = dict(drag_range=spec.drag_range, mass_range=spec.mass_range, speed=speed, reach=reach) if spec.robust else {}
    cert = certify(model, gains, spec.nav_rate_hz, delay_s=spec.delay_s, gain_range=spec.gain_range, **kw)
    # the delay margin, searched up to 4x the delay (at least 0.25 s): past that it is "more than"
    # (its scan grows the state with the delay: up to 1 s at a fast rate took minutes)
    cap = max(4.0 * spec.delay_s, 0.25)
    if spec.robust:  # at the worst drag, mass and motion found at the nav rate, over the gain range
        fam = worst_case(model, gains, spec.nav_rate_hz, spec.delay_s, spec.gain_range, spec.drag_range,
                         spec.mass_range, speed, reach).family
        dm = _delay_margin_of(lambda d: fam.worst(spec.nav_rate_hz, d, spec.gain_range)[0] < 1.0, cap)
    else:
        dm = _delay_margin(linearise(model, gains), spec.nav_rate_hz, spec.gain_range, cap)
    d_lin = np.diag(model.D.linear) if drag_at == "reference" else np.zeros(n)  # not cancelled: part of Kd
    poles = tuple(tuple(complex(x) for x in np.roots([1.0, *char_poly(float(model.M[i, i]), *(float(v[i]) for v in
                  (gains.K2, gains.K3, gains.D2, gains.D3, np.diag(gains.Dd.linear) + d_lin)))])) for i in range(n))
    tau_n, f_n = command_noise(vehicle, gains, spec.noise)
    ref = reference_limits(vehicle, omega, spec)
    if factors != (1.0, 1.0, 1.0):  # the reference never demands a speed its loop is not certified at
        ref = replace(ref, v_max=ref.v_max * factors[0], r_max=ref.r_max * factors[2],
                      heave_v_max=None if ref.heave_v_max is None else ref.heave_v_max * factors[1])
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
        drag_at=drag_at, drag_note=note, speed=speed, worst_drag=cert.worst_drag, worst_mass=cert.worst_mass,
        worst_motion=cert.worst_motion, speed_factors=factors,
    )


SEARCH_POINTS = (5, 2)  # gains, drag and mass scales of worst_case in the speed search (the result is certified in full)
SPEED_BACKOFF = (0.0, 0.05, 0.1, 0.15, 0.2)  # bandwidth scales below the certified top tried for faster speed limits


def _trade_speed(vehicle: Vehicle, spec: TuneSpec, drag_at: str, lo, hi, s_top: float, full: Speeds, reach,
                 edge: float, form: str):
    """(s, speed factors, speeds): the bandwidth scale (s_top or up to 0.2 below, SPEED_BACKOFF) and the reference's
    speed limits whose loop is certified, choosing the fastest reference (a goto_m goto plus a turn_deg turn).

    At the top of its certified bandwidths a loop has no margin left for speed (the rest loop is at the edge there),
    and at low bandwidth the integral's equilibrium at speed is large (the law's -C(z1) g1 spins the error frame at
    g1_r = the yaw torque it absorbs / Dd_r): the speeds allowed peak in between. Each candidate's factors come from
    a quick look (SEARCH_POINTS), then are lowered 10 % at a time until the full certificate (worst_case) passes.
    The candidates are tried from the top down, until one is no faster than the one above it."""
    model, n = vehicle.model, vehicle.n
    delay_m = spec.delay_s * spec.delay_factor

    def certified(g: Gains, sp: Speeds, quick: bool) -> bool:
        w = worst_case(model, g, spec.nav_rate_hz, delay_m, spec.gain_range, spec.drag_range, spec.mass_range, sp,
                       reach, refine=not quick, points=SEARCH_POINTS if quick else (9, 3))
        return w.spectral_radius < edge

    base = reference_limits(vehicle, [1.0] * n, spec)
    goal = (spec.goto_m,) + (0.0,) * (n - 1)
    turn = (0.0,) * (n - 1) + (math.radians(spec.turn_deg),)
    best = None
    for back in SPEED_BACKOFF:
        s = max(0.0, s_top - back)
        g = gains_for(model, _between(lo, hi, s), drag_at)
        f = _speed_factors(lambda sp: certified(g, sp, True), full, n)
        if min(f[0], f[2], f[1] if n == 4 else 1.0) <= 0.0:
            continue
        for _ in range(8):
            sp = Speeds(full.horizontal * f[0], full.heave * f[1], full.yaw_rate * f[2])
            if certified(g, sp, False):
                break
            f = tuple(0.9 * x for x in f)
        else:
            continue
        omega = _between(lo, hi, s)
        ref = replace(base, omega=min(omega[0], omega[1]), v_max=base.v_max * f[0], r_max=base.r_max * f[2],
                      heave_v_max=None if base.heave_v_max is None else base.heave_v_max * f[1])
        t = settle_time(ref, n, goal, 0.05, math.radians(1.0)) + settle_time(ref, n, turn, 0.05, math.radians(1.0))
        if best is not None and t >= best[0]:
            break  # past the peak: lower bandwidths only slow it further
        best = (t, s, f, sp)
        if f == (1.0, 1.0, 1.0):
            break
    if best is None:
        raise TuneError(f"{vehicle.dof[0]}: the coupled loop{form} is certified about rest {_what(spec, None)[3:]}, "
                        f"at no bandwidth near the top of its range at {100 / 2 ** SPEED_STEPS:.2g} % of the reference's "
                        f"speed limits (x {spec.speed_margin:g}: {full.horizontal:.3g} m/s, heave {full.heave:.3g} m/s, "
                        f"{math.degrees(full.yaw_rate):.3g} deg/s) nor above")
    return best[1], best[2], best[3]


def _speed_factors(ok, full: Speeds, n: int) -> tuple[float, float, float]:
    """(horizontal, heave, yaw) factors of the full speeds, each the largest of 1, 1/2, 3/4, ... (SPEED_STEPS
    halvings of the interval) with ok(Speeds) for that kind alone; then, while the kinds together (the turns
    while moving) are not ok, the horizontal and yaw factors scaled down together the same way. 0 where even
    the slowest is not ok: that kind is then not certified at any speed but rest (ok(None) is the caller's)."""
    def largest(make) -> float:
        if ok(make(1.0)):
            return 1.0
        good, bad = 0.0, 1.0
        for _ in range(SPEED_STEPS):
            mid = 0.5 * (good + bad)
            good, bad = (mid, bad) if ok(make(mid)) else (good, mid)
        return good

    h = largest(lambda k: Speeds(full.horizontal * k, 0.0, 0.0)) if full.horizontal > 0.0 else 1.0
    w = largest(lambda k: Speeds(0.0, full.heave * k, 0.0)) if n == 4 and full.heave > 0.0 else 1.0
    r = largest(lambda k: Speeds(0.0, 0.0, full.yaw_rate * k)) if full.yaw_rate > 0.0 else 1.0
    both = lambda k: Speeds(full.horizontal * h * k, full.heave * w, full.yaw_rate * r * k)  # noqa: E731
    if h > 0.0 and r > 0.0 and not ok(both(1.0)):
        k = largest(both)
        h, r = h * k, r * k
    return h, w, r


def _fmt_nu(nu) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in nu) + "]"


def _dof_of(vehicle: Vehicle, w) -> str:
    """The DOF a worst point is about: the one moving fastest in it (rest: the DOF named first)."""
    if w is None or not any(w.motion):
        return vehicle.dof[0]
    return vehicle.dof[int(np.argmax(np.abs(w.motion)))]


def with_bandwidth(spec: TuneSpec, bandwidth) -> TuneSpec:
    return replace(spec, bandwidth=None if bandwidth is None else tuple(bandwidth))
