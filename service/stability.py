"""Stability certificate of the sampled closed loop (zero-order hold, fixed rate).

The paper's proof (eq 27) is continuous-time. The daemon runs `service.law.tracking_law`
once per tick, holds tau_c over the tick, and integrates z3 with
`service.law.integrate_z3`. This module linearises exactly that discrete loop about rest
(on a reference at rest, eta = eta* = 0, nu = 0, z3 = 0) and checks its spectral radius:

    x = [eta, nu] (6), plant  x' = A x + B tau          (model.dynamics, linearised)
    controller   tau_k = Kx x_k + Kz z3_k,  z3_{k+1} = z3_k + T (Gx x_k + Gz z3_k)
    Phi(T) = [[Ad + Bd Kx, Bd Kz], [T Gx, I + T Gz]],  Ad = e^{AT}, Bd = int_0^T e^{As} ds B

The Jacobians are taken by central differences of the very functions that run, so the
certificate covers any model and gains. The loop is locally exponentially stable at rate f
iff spectral_radius(Phi(1/f)) < 1.

The real loop (issue 10): nav arrives d seconds late and the plant delivers g times the
wrench asked for, g anywhere in a range. `loop_parts` builds the one-tick map with an
input delay d = l T + m (fractional: two-part input matrices, the state augmented with the
controller outputs still in flight; for this LTI loop a measurement delay is the same) as
P0 + g P1; `worst_radius` takes the worst over a log grid of g refined near its worst.
With d = 0 and g = 1 the map is the one above, bit for bit. See docs/law.md.

Issue 22: the loop about steady motion too (`Speeds`, `motions`), with the reference moving with the vehicle, for a
plant whose drag is k_d and whose mass matrix is k_m times the file's, the law's integral state at its equilibrium
there (`worst_case`; docs/law.md, "The certificate at speed, over drag and mass"). `certify` takes the ranges and
the speeds; with drag_range = mass_range = (1, 1) and no speed it is the certificate about rest, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.law import Gains, LawParams, integrate_z3, make_params, tracking_law
from service.model import Damping, VesselModel, dynamics

_H = 1e-6  # central-difference step: the law is polynomial near rest, so this is exact to ~1e-9


@dataclass(frozen=True)
class Linearisation:
    """Continuous plant (A, B) and the law's Jacobians about rest."""

    A: np.ndarray  # 2n x 2n (n = 3 or 4 DOF)
    B: np.ndarray  # 2n x n
    Kx: np.ndarray  # n x 2n, d tau_c / d x
    Kz: np.ndarray  # n x n, d tau_c / d z3
    Gx: np.ndarray  # n x 2n, d z3' / d x
    Gz: np.ndarray  # n x n, d z3' / d z3

    @property
    def n(self) -> int:
        return self.B.shape[1]


@dataclass(frozen=True)
class Certificate:
    rate_hz: float
    spectral_radius: float  # the worst over the plant-gain range (and drag, mass, motions when certified)
    min_stable_rate_hz: int | None  # None: no rate stabilises (continuous loop not stable)
    delay_s: float = 0.0  # nav (equivalently, input) delay certified
    gain_range: tuple[float, float] = (1.0, 1.0)  # plant input gain range certified
    worst_gain: float = 1.0  # the gain of the worst spectral radius
    delay_margin_s: float | None = None  # the largest stable delay at rate_hz (None: not computed)
    drag_range: tuple[float, float] = (1.0, 1.0)  # the vehicle's drag / the file's, range certified
    mass_range: tuple[float, float] = (1.0, 1.0)  # the vehicle's mass matrix / the file's, range certified
    speed: "Speeds | None" = None  # the steady motions certified besides rest (None: rest only)
    worst_drag: float = 1.0  # the drag scale of the worst spectral radius
    worst_mass: float = 1.0  # its mass scale
    worst_motion: tuple[float, ...] | None = None  # its steady body velocity nu0 (None: only rest was certified)

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    @property
    def margin(self) -> float:
        """1 - spectral radius: the per-tick decay of the slowest mode (negative: unstable)."""
        return 1.0 - self.spectral_radius

    @property
    def robust(self) -> bool:
        """Certified over drag, mass or motion, not only about rest over the gain range."""
        return self.worst_motion is not None

    def as_dict(self) -> dict:
        """The certificate as JSON; the drag, mass and motion keys only when it covers them (as before they did)."""
        out = {
            "rate_hz": self.rate_hz,
            "spectral_radius": self.spectral_radius,
            "min_stable_rate_hz": self.min_stable_rate_hz,
            "delay_s": self.delay_s,
            "gain_range": list(self.gain_range),
            "worst_gain": self.worst_gain,
            "margin": self.margin,
            "delay_margin_s": self.delay_margin_s,
        }
        if self.robust:
            out.update(drag_range=list(self.drag_range), mass_range=list(self.mass_range),
                       speed=None if self.speed is None else self.speed.as_dict(), worst_drag=self.worst_drag,
                       worst_mass=self.worst_mass, worst_motion=list(self.worst_motion))
        return out


def _jacobian(f, n_in: int) -> np.ndarray:
    cols = []
    for i in range(n_in):
        d = np.zeros(n_in)
        d[i] = _H
        cols.append((np.asarray(f(d)) - np.asarray(f(-d))) / (2.0 * _H))
    return np.column_stack(cols)


def linearise(model: VesselModel, gains: Gains) -> Linearisation:
    """Jacobians of the plant model and of the law about rest."""
    p = make_params(model, gains)
    n = p.n
    zero = (0.0,) * n

    def plant(xu):  # xu = [eta, nu, tau]
        eta_dot, nu_dot = dynamics(model, xu[0:n], xu[n:2 * n], xu[2 * n:3 * n])
        return np.concatenate([eta_dot, nu_dot])

    def law(xz):  # xz = [eta, nu, z3] -> [tau_c, z3']
        o = tracking_law(xz[0:n], xz[n:2 * n], zero, zero, zero, xz[2 * n:3 * n], p)
        return (*o.tau_c, *o.z3_dot)

    jp = _jacobian(plant, 3 * n)
    jl = _jacobian(law, 3 * n)
    x, u = slice(0, 2 * n), slice(2 * n, 3 * n)
    return Linearisation(A=jp[:, x], B=jp[:, u], Kx=jl[0:n, x], Kz=jl[0:n, u], Gx=jl[n:2 * n, x], Gz=jl[n:2 * n, u])


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small dense matrices)."""
    norm = np.linalg.norm(a, 1)
    s = max(0, int(math.ceil(math.log2(norm / 0.5)))) if norm > 0.5 else 0
    x = a / (2.0**s)
    term = np.eye(a.shape[0])
    result = term.copy()
    for k in range(1, 30):  # ||x|| <= 0.5: 0.5^30/30! is far below machine precision
        term = term @ x / k
        result = result + term
        if np.abs(term).max() <= 1e-18 * np.abs(result).max():
            break
    for _ in range(s):
        result = result @ result
    return result


def split_delay(delay_s: float, T: float) -> tuple[int, float]:
    """delay = l T + m with l whole and 0 <= m < T (m within 1e-9 T of 0 or T is rounded)."""
    if delay_s < 0.0 or not math.isfinite(delay_s):
        raise ValueError(f"delay must be a finite number >= 0, got {delay_s!r}")
    n = delay_s / T
    l = int(math.floor(n + 1e-9))
    m = delay_s - l * T
    return l, (0.0 if m < 1e-9 * T else m)


def _zoh(lin: Linearisation, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{A tau}, int_0^tau e^{A s} ds B): the exact zero-order-hold pair over tau."""
    n = lin.n
    aug = np.zeros((3 * n, 3 * n))
    aug[0:2 * n, 0:2 * n] = lin.A
    aug[0:2 * n, 2 * n:] = lin.B
    e = expm(aug * tau)
    return e[0:2 * n, 0:2 * n], e[0:2 * n, 2 * n:]


_Z3_MAPS: dict = {}


def _z3_map(T: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The z3 update's Jacobians, by linearising integrate_z3 itself (forward Euler: I + T dz3'/d.): d z3_{k+1} /
    d z3_k and / d z3'_k. Computed once per tick length and DOF count (the robust search asks thousands of times)."""
    key = (float(T), int(k))
    if key not in _Z3_MAPS:
        z_next = lambda z, zd: np.asarray(integrate_z3(z, zd, T))  # noqa: E731
        _Z3_MAPS[key] = (_jacobian(lambda d: z_next(d, np.zeros(k)), k), _jacobian(lambda d: z_next(np.zeros(k), d), k))
    return _Z3_MAPS[key]


def _zoh_parts(lin: Linearisation, rate_hz: float, delay_s: float):
    """The plant's side of the one-tick map (loop_parts): T, e^{AT}, its input matrix Bd, the two input
    matrices G0, G1 of a delay (G1 None unless it is fractional), l, the number p of outputs in flight, and the
    z3 update's two Jacobians (of integrate_z3)."""
    T = 1.0 / rate_hz
    l, m = split_delay(delay_s, T)
    p = l + (1 if m > 0.0 else 0)
    Ad, Bd = _zoh(lin, T)
    Ez, Ezd = _z3_map(T, lin.n)
    if p == 0:
        return T, Ad, Bd, None, None, l, p, Ez, Ezd
    if m > 0.0:
        E_rest, G0 = _zoh(lin, T - m)
        G1 = E_rest @ _zoh(lin, m)[1]
    else:
        G0, G1 = Bd, None
    return T, Ad, Bd, G0, G1, l, p, Ez, Ezd


def _assemble(lin: Linearisation, parts) -> tuple[np.ndarray, np.ndarray]:
    """(P0, P1) of loop_parts from the plant's side (_zoh_parts of a loop with the same A and B) and lin's law."""
    T, Ad, Bd, G0, G1, l, p, Ez, Ezd = parts
    k = lin.n
    X, Z = slice(0, 2 * k), slice(2 * k, 3 * k)  # plant state, z3
    size = 3 * k + k * p
    P0, P1 = np.zeros((size, size)), np.zeros((size, size))
    P0[X, X] = Ad
    P0[Z, X] = Ezd @ lin.Gx
    P0[Z, Z] = Ez + Ezd @ lin.Gz
    if p == 0:
        P1[X, X] = Bd @ lin.Kx
        P1[X, Z] = Bd @ lin.Kz
        return P0, P1

    def line(j):  # the columns of u_{k-j} in the state, j >= 1
        c = 3 * k + k * (j - 1)
        return slice(c, c + k)

    def add_input(G, j):  # x_{k+1} += G u_{k-j}
        if j == 0:
            P1[X, X] += G @ lin.Kx
            P1[X, Z] += G @ lin.Kz
        else:
            P1[X, line(j)] += G
    add_input(G0, l)
    if G1 is not None:
        add_input(G1, l + 1)
    # the delay line: w1' = u_k, w_j' = w_{j-1}
    P0[line(1), X] = lin.Kx
    P0[line(1), Z] = lin.Kz
    for j in range(2, p + 1):
        P0[line(j), line(j - 1)] = np.eye(k)
    return P0, P1


def loop_parts(lin: Linearisation, rate_hz: float, delay_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(P0, P1) with Phi(g) = P0 + g P1: the one-tick map of the sampled loop, T = 1/rate,
    for a plant whose input matrix is g B, with an input (equivalently, measurement) delay.

    State xi_k = [x_k (2n), z3_k (n), u_{k-1}, ..., u_{k-p}] (n each), u_k = Kx x_k + Kz z3_k
    (n = 3 or 4 DOF; below, for n = 3).
    With delay = l T + m (0 <= m < T), over [kT, (k+1)T) the plant receives u_{k-l-1} for the
    first m and u_{k-l} for the rest (Astrom & Wittenmark, Computer-Controlled Systems,
    sec. 2.3, "systems with time delay"):

        x_{k+1} = Ad x_k + G0 u_{k-l} + G1 u_{k-l-1},   Ad = e^{AT},
        G0 = int_0^{T-m} e^{As} ds B,   G1 = e^{A(T-m)} int_0^m e^{As} ds B

    and p = l (+1 when m > 0) delayed outputs are kept. No delay: p = 0 and Phi is the
    9x9 map of the undelayed loop. Everything B touches is linear in g, hence P0 + g P1.
    """
    return _assemble(lin, _zoh_parts(lin, rate_hz, delay_s))


def closed_loop_matrix(lin: Linearisation, rate_hz: float, delay_s: float = 0.0, gain: float = 1.0) -> np.ndarray:
    """Phi(T): the one-tick map of the linearised sampled loop, T = 1/rate (see loop_parts)."""
    P0, P1 = loop_parts(lin, rate_hz, delay_s)
    return P0 + gain * P1


def _rho(m: np.ndarray) -> float:
    return float(np.abs(np.linalg.eigvals(m)).max())


def _dof_blocks(lin: Linearisation, size: int) -> list[np.ndarray] | None:
    """The one-tick map's states grouped by the DOF that couple in lin (any non-zero of A, B, Kx, Kz, Gx, Gz
    between them), as index arrays; None when every DOF couples. A DOF's states: its eta and nu, its z3 and its
    outputs in flight. Groups that nothing links give a block-diagonal map (e^{AT} of a block-diagonal A is
    block-diagonal to the last bit), so its radius is the largest of theirs."""
    n = lin.n
    link = np.eye(n, dtype=bool)
    for m in (lin.A, lin.B, lin.Kx, lin.Kz, lin.Gx, lin.Gz):
        link |= (m != 0.0).reshape(m.shape[0] // n, n, m.shape[1] // n, n).any(axis=(0, 2))
    link |= link.T
    for _ in range(n):  # transitive closure of a graph of at most 4 nodes
        link = (link.astype(int) @ link.astype(int)) > 0
    groups = {tuple(np.nonzero(row)[0]) for row in link}
    if len(groups) == 1:
        return None
    return [np.array(sorted(j for i in g for j in range(i, size, n))) for g in sorted(groups)]


def _rho_blocks(m: np.ndarray, blocks) -> float:
    if blocks is None:
        return _rho(m)
    return max(float(np.abs(np.linalg.eigvals(m[np.ix_(b, b)])).max()) for b in blocks)


def gain_grid(gain_range: tuple[float, float], n: int = 9) -> np.ndarray:
    """n log-spaced plant gains from lo to hi, the ends included (one point if lo == hi)."""
    lo, hi = float(gain_range[0]), float(gain_range[1])
    if not (0.0 < lo <= hi and math.isfinite(hi)):
        raise ValueError(f"gain range must be 0 < lo <= hi, got {gain_range!r}")
    return np.array([lo]) if lo == hi else np.geomspace(lo, hi, n)


def _golden_max(f, a: float, b: float, iters: int = 24) -> tuple[tuple[float, float], tuple[float, float]]:
    """Golden-section search for the maximum of f on [a, b]: the last two points and their values."""
    k = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - k * (b - a), a + k * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iters):  # the bracket shrinks to 0.618^24 ~ 1e-5 of its width
        if fc >= fd:
            b, d, fd = d, c, fc
            c = b - k * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + k * (b - a)
            fd = f(d)
    return (c, fc), (d, fd)


def _refine_log(f, grid, i: int, best_x: float, best: float) -> tuple[float, float]:
    """(x, f(x)) of the maximum of f near grid[i] (golden-section in log x over its two neighbouring intervals),
    or (best_x, best) when that is higher."""
    if len(grid) < 2:
        return best_x, best
    a, b = math.log(grid[max(0, i - 1)]), math.log(grid[min(len(grid) - 1, i + 1)])
    for s, v in _golden_max(lambda s: f(math.exp(s)), a, b):
        if v > best:
            best_x, best = math.exp(s), v
    return best_x, best


def worst_radius(lin: Linearisation, rate_hz: float, delay_s: float = 0.0, gain_range=(1.0, 1.0),
                 refine: bool = True) -> tuple[float, float]:
    """(worst spectral radius, the plant gain giving it) over the gain range.

    The grid (gain_grid) is evaluated, then the maximum is refined by golden-section search
    in log g over the two grid intervals next to the worst grid point.
    """
    P0, P1 = loop_parts(lin, rate_hz, delay_s)
    grid = gain_grid(gain_range)
    rhos = [_rho(P0 + g * P1) for g in grid]
    i = int(np.argmax(rhos))
    best_g, best = float(grid[i]), float(rhos[i])
    if refine and len(grid) > 1:
        best_g, best = _refine_log(lambda g: _rho(P0 + g * P1), grid, i, best_g, best)
    return best, best_g


def spectral_radius(lin: Linearisation, rate_hz: float, delay_s: float = 0.0, gain_range=(1.0, 1.0)) -> float:
    """The worst spectral radius over the gain range (see worst_radius)."""
    return worst_radius(lin, rate_hz, delay_s, gain_range)[0]


def continuous_eigenvalues(lin: Linearisation, gain: float = 1.0) -> np.ndarray:
    """Eigenvalues of the linearised continuous-time loop (the paper's, eq 21), input matrix g B."""
    B = gain * lin.B
    n = lin.n
    X, Z = slice(0, 2 * n), slice(2 * n, 3 * n)
    acl = np.zeros((3 * n, 3 * n))
    acl[X, X] = lin.A + B @ lin.Kx
    acl[X, Z] = B @ lin.Kz
    acl[Z, X] = lin.Gx
    acl[Z, Z] = lin.Gz
    return np.linalg.eigvals(acl)


MAX_DELAY_TICKS = 64  # the min-rate scan stops at the rate where the delay is this many ticks


def _min_rate(coarse, fine, lam: np.ndarray, max_rate_hz: float, delay_s: float) -> int | None:
    """min_stable_rate's scan, for any loop: coarse(f) / fine(f) its worst radius at f Hz on the grid / refined,
    lam the continuous loop's eigenvalues over the range."""
    if np.any(lam.real >= 0.0):
        return None
    # Rates from which the sampled loop behaves like the continuous one: every mode well
    # resolved. Doubling until stable guards against lightly damped modes.
    top = max(2.0, 20.0 * float(np.abs(lam).max()))
    if delay_s > 0.0:
        max_rate_hz = min(max_rate_hz, max(2.0, MAX_DELAY_TICKS / delay_s))
        top = min(top, max_rate_hz)
    while coarse(top) >= 1.0:
        if top >= max_rate_hz:
            return None
        top = min(top * 2.0, max_rate_hz)
    grid = np.geomspace(1.0, top, max(2, int(math.log(top) / math.log(1.02)) + 1))
    unstable = [f for f in grid if coarse(f) >= 1.0]
    if not unstable:
        return 1
    f_u = max(unstable)
    n = int(math.ceil(grid[grid > f_u].min()))  # the first stable grid rate, rounded up
    while fine(n) >= 1.0:
        n += 1
    while n > 1 and fine(n - 1) < 1.0:  # walk down to the first unstable whole rate
        n -= 1
    return n


def min_stable_rate(lin: Linearisation, max_rate_hz: float = 1e6, delay_s: float = 0.0, gain_range=(1.0, 1.0)) -> int | None:
    """The lowest whole rate in Hz from which the sampled loop is stable at every rate up.

    Every rate is judged by its worst gain over the range (the grid; the whole-rate
    boundary by the refined worst). A log-spaced scan (2 % steps) finds the highest
    unstable rate below the first rate from which the loop stays stable; the whole rates
    inside that last step are then checked one by one. None when no rate up to
    `max_rate_hz` stabilises it. With a delay, the scan's top is at most the rate at which
    the delay spans MAX_DELAY_TICKS ticks (by then the sampled loop is the continuous
    delayed one to within a few per cent of a tick): "every rate up" means up to there.
    """
    grid_g = gain_grid(gain_range)
    lam = np.concatenate([continuous_eigenvalues(lin, g) for g in grid_g])
    coarse = lambda f: worst_radius(lin, f, delay_s, gain_range, refine=False)[0]  # noqa: E731
    fine = lambda f: worst_radius(lin, f, delay_s, gain_range)[0]  # noqa: E731
    return _min_rate(coarse, fine, lam, max_rate_hz, delay_s)


def _delay_margin(stable, rate_hz: float, max_delay_s: float, resolution_s: float) -> float | None:
    """delay_margin's scan, for any loop: stable(d) at delay d."""
    T = 1.0 / rate_hz
    if not stable(0.0):
        return 0.0
    lo, step = 0.0, T / 4.0
    while True:
        hi = min(lo + step, max_delay_s)
        if not stable(hi):
            break
        if hi >= max_delay_s:
            return None
        lo = hi
    while hi - lo > resolution_s:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def delay_margin(lin: Linearisation, rate_hz: float, gain_range=(1.0, 1.0), max_delay_s: float = 1.0,
                 resolution_s: float = 1e-4) -> float | None:
    """The largest delay (s) up to which the loop at `rate_hz` stays stable at its worst gain.

    Delays are scanned from zero in quarter ticks; the first unstable one is then bracketed
    by bisection to `resolution_s` (the result is the stable end of the bracket). 0.0 when
    the loop is not stable without delay; None when it is stable up to `max_delay_s`.
    """
    return _delay_margin(lambda d: worst_radius(lin, rate_hz, d, gain_range)[0] < 1.0, rate_hz, max_delay_s, resolution_s)


# ----------------------------------------------------------------------------- at speed, over drag and mass
#
# Issue 22: the loop about rest is not the loop at speed. With the BlueROV2 file's 141 u|u| against a vehicle with
# 4-7x less, the law's D(nu) nu at the measured nu adds (g - k_d)(d_lin + 2 d_quad |u|) of negative damping at
# speed u, which no linearisation at rest sees (its quadratic drag is zero there). So the certificate also
# linearises the loop about steady straight motion (and steady turns), with the reference moving at that motion,
# for a plant whose drag is k_d and whose mass matrix is k_m times the file's.
#
# The steady motion: body velocity nu0 = [u0, v0, (w0,) r0], the vehicle on the reference (eta = eta*), the
# reference's velocity J(psi) nu0. The law and the plant are invariant under a rotation of the earth frame about
# the vertical, so the heading is taken as 0 at the instant linearised, and the position error is expressed in the
# reference's own (turning) frame: eps = J^T(psi*) (eta - eta*), eps' = -S(r0) eps + ... . That error system is
# time-invariant, also in a turn (r0 != 0), where the earth-frame error system is not. The plant's steady force
# is tau_eq = k_m C(M nu0) nu0 + k_d D(nu0) nu0 (C is linear in M); the law meets it through its integral state,
# g tau_c(z3_0) = tau_eq, which is solved for z3_0 (the position error is zero there: z3' = 0 forces it). The
# loop is linearised about that equilibrium: its Jacobians depend on z3_0 through the law's -(C(z1) + Dd(g1)) g1.
# A plant gain g therefore moves the equilibrium, and the one-tick map is no longer affine in g: each gain has
# its own. Net buoyancy is left out, as about rest: a constant force along D that z3 absorbs, through terms the
# heave row of C does not have.

SPEED_LEVELS = (0.5, 1.0)  # of each stated speed: the steady motions linearised about (rest is always one)
DIRECTIONS = 8  # horizontal directions of the body velocity, 45 deg apart (surge, sway and the diagonals, both ways)
RANGE_POINTS = 3  # log-spaced drag and mass scales per range, ends included, before refinement


@dataclass(frozen=True)
class Speeds:
    """The steady motions certified besides rest, as the largest speed of each kind.

    horizontal (m/s): straight motion in each of DIRECTIONS body directions; heave (m/s, 4 DOF): straight up and
    down; yaw_rate (rad/s): a turn on the spot either way, and a turn at the top horizontal speed in each direction.
    Each at SPEED_LEVELS of its top. 0: that kind is not certified.
    """

    horizontal: float = 0.0
    heave: float = 0.0
    yaw_rate: float = 0.0

    def __post_init__(self):
        for name in ("horizontal", "heave", "yaw_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 100.0):
                raise ValueError(f"speed {name} must be a finite number in [0, 100], got {v!r}")

    @property
    def moving(self) -> bool:
        return self.horizontal > 0.0 or self.heave > 0.0 or self.yaw_rate > 0.0

    def scaled(self, k: float) -> "Speeds":
        return Speeds(self.horizontal * k, self.heave * k, self.yaw_rate * k)

    def as_dict(self) -> dict:
        return {"horizontal_m_s": self.horizontal, "heave_m_s": self.heave, "yaw_rate_rad_s": self.yaw_rate}


SPEED_MARGIN = 1.25  # tune and the daemon certify steady motion up to the reference model's limits times this


def certified_speed(ref, margin: float = SPEED_MARGIN) -> Speeds:
    """The steady motions certified for a reference model (anything with v_max, heave_v_max, r_max: tune's
    limits or a daemon file's [reference_model]): its limits times `margin`.

    Why the reference's limits, not the envelope's: a steady motion has the reference moving with the vehicle, and
    the reference never moves faster than its limits; the margin is for the vehicle's speed through the water
    above them (a current, the tracking overshoot). An envelope may allow speeds the thrusters cannot reach, where
    saturation, not the linear loop, governs (docs/tuning.md)."""
    return Speeds(horizontal=ref.v_max * margin, heave=(getattr(ref, "heave_v_max", None) or 0.0) * margin,
                  yaw_rate=ref.r_max * margin)


def motions(n: int, speeds: Speeds | None) -> tuple[tuple[float, ...], ...]:
    """The body velocities nu0 = [u, v, (w,) r] of the steady motions certified, rest first (Speeds)."""
    y = n - 1
    out = [(0.0,) * n]
    if speeds is None:
        return tuple(out)
    c = math.sqrt(0.5)
    unit = ((1.0, 0.0), (c, c), (0.0, 1.0), (-c, c), (-1.0, 0.0), (-c, -c), (0.0, -1.0), (c, -c))[:DIRECTIONS]

    def nu(u=0.0, v=0.0, w=0.0, r=0.0):
        x = [0.0] * n
        x[0], x[1], x[y] = u, v, r
        if n == 4:
            x[2] = w
        return tuple(x)

    for level in SPEED_LEVELS:
        h, w, r = speeds.horizontal * level, speeds.heave * level, speeds.yaw_rate * level
        if h > 0.0:
            out += [nu(u=h * a, v=h * b) for a, b in unit]
        if w > 0.0 and n == 4:
            out += [nu(w=w), nu(w=-w)]
        if r > 0.0:
            out += [nu(r=r), nu(r=-r)]
    if speeds.horizontal > 0.0 and speeds.yaw_rate > 0.0:  # turning while moving, at the top of both
        h, r = speeds.horizontal, speeds.yaw_rate
        out += [nu(u=h * a, v=h * b, r=s * r) for a, b in unit for s in (1.0, -1.0)]
    return tuple(out)


def range_grid(what: str, r, n: int = RANGE_POINTS) -> np.ndarray:
    """n log-spaced scales from lo to hi, the ends included (one point if lo == hi)."""
    lo, hi = float(r[0]), float(r[1])
    if not (0.0 < lo <= hi and math.isfinite(hi)):
        raise ValueError(f"{what} range must be 0 < lo <= hi, got {tuple(r)!r}")
    return np.array([lo]) if lo == hi else np.geomspace(lo, hi, n)


@dataclass(frozen=True)
class PlantAt:
    """The plant model linearised about a steady motion, as a family in its drag and mass scales:
    A(k_d, k_m) = A_free + (k_d / k_m) A_drag, B(k_m) = B / k_m (M -> k_m M, D -> k_d D: nu' = M^-1 (tau / k_m -
    C(M nu) nu - (k_d / k_m) D(nu) nu), exactly)."""

    A_free: np.ndarray  # without drag: kinematics, Coriolis, the turning frame
    A_drag: np.ndarray  # what the file's drag adds
    B: np.ndarray
    tau_C: np.ndarray  # the steady motion's Coriolis force C(M nu0) nu0, body frame
    tau_D: np.ndarray  # and its drag D(nu0) nu0

    def A(self, drag: float, mass: float) -> np.ndarray:
        return self.A_free + (drag / mass) * self.A_drag


def plant_at(model: VesselModel, nu0) -> PlantAt:
    n = model.M.shape[0]
    nu0 = np.asarray(nu0, dtype=float)
    free = VesselModel(M=model.M, D=Damping(linear=np.zeros((n, n)), speed=np.zeros((n, n))))

    def jac(m):
        def f(d):  # d = [eta, nu - nu0, tau], about heading 0
            eta_dot, nu_dot = dynamics(m, d[0:n], nu0 + d[n:2 * n], d[2 * n:3 * n])
            return np.concatenate([eta_dot, nu_dot])
        return _jacobian(f, 3 * n)

    jf, jd = jac(free), jac(model)
    A_free, A_drag, B = jf[:, 0:2 * n].copy(), jd[:, 0:2 * n] - jf[:, 0:2 * n], jd[:, 2 * n:]
    r0 = float(nu0[-1])  # the reference's frame turns at r0: eps' = -S(r0) eps + J^T (eta - eta*)'
    A_free[0, 1] += r0
    A_free[1, 0] -= r0
    zero = np.zeros(n)
    tau_C = -model.M @ dynamics(free, zero, nu0, zero)[1]
    tau_D = -model.M @ dynamics(model, zero, nu0, zero)[1] - tau_C
    return PlantAt(A_free=A_free, A_drag=A_drag, B=B, tau_C=tau_C, tau_D=tau_D)


class _LawAt:
    """The law linearised about a steady motion (reference at the vehicle, moving at nu0, heading 0), as a function
    of its integral state z3.

    tau_c = T(x) - Phi(g1) - D3 K3 z3 with g1 = h(x) + K3 z3 and z3' independent of z3 (service/law.py: Phi(g) =
    (C(M g) + Dd(g)) g; every other term is free of z3). Hence, exactly, d tau/d x at z3 is
    Kx(0) + (Kz(z3) - Kz(0)) K3^-1 dg1/dx, and only Kz needs differencing at each z3. With Dd linear (Dd.speed = 0,
    as tune writes it) Phi is quadratic, so tau_c(z3) = tau0 + Kz(0) z3 + (Kz(z3) - Kz(0)) z3 / 2 with Kz affine in
    z3: Kz(z3) = Kz(0) + sum_j z3_j H_j, H_j differenced once per motion, and no z3 needs the law again.
    """

    def __init__(self, p: LawParams, nu0):
        n = self.n = p.n
        y = n - 1
        self.p = p
        self.nu0 = tuple(float(x) for x in nu0)
        u, v, r = self.nu0[0], self.nu0[1], self.nu0[y]
        acc = [0.0] * n
        acc[0], acc[1] = -r * v, r * u  # eta*'' of the steady turn, J(0) S(r0) nu0
        self.zero, self.acc = (0.0,) * n, tuple(acc)
        nu = np.asarray(self.nu0)

        def law(xz):
            o = tracking_law(xz[0:n], nu + xz[n:2 * n], self.zero, self.nu0, self.acc, xz[2 * n:3 * n], p)
            return (*o.tau_c, *o.z3_dot, *o.g1)

        j = _jacobian(law, 3 * n)
        x, z = slice(0, 2 * n), slice(2 * n, 3 * n)
        self.Kx0, self.Kz0, self.Gx, self.Gz = j[0:n, x], j[0:n, z], j[n:2 * n, x], j[n:2 * n, z]
        self.G1x = j[2 * n:3 * n, x]
        self.tau0 = np.asarray(self._tau(np.zeros(n)))
        k3 = np.asarray(p.K3, dtype=float)
        self.k3_inv = None if np.any(k3 == 0.0) else np.diag(1.0 / k3)
        self._blocks: dict = {}
        self._warm = None  # (target, z3, Kz) of the last equilibrium found: the next one starts there
        self.H = None  # Kz's slope per unit z3_j, when tau_c is quadratic in z3
        if self.k3_inv is not None and not any(p.Dd_spd[0]) and not p.Dd_spd[1]:
            # a step of z3_j that moves g1_j by 1 (m/s, rad/s): Kz is affine, so any step is exact to rounding
            self.H = np.stack([(self._Kz(np.eye(n)[i] / k3[i]) - self.Kz0) * k3[i] for i in range(n)]).reshape(n, n * n)

    def _tau(self, z3) -> tuple[float, ...]:
        return tracking_law(self.zero, self.nu0, self.zero, self.nu0, self.acc, tuple(float(a) for a in z3), self.p).tau_c

    def _Kz(self, z3: np.ndarray) -> np.ndarray:
        return _jacobian(lambda d: np.asarray(self._tau(z3 + d)), self.n)

    def Kz(self, z3: np.ndarray) -> np.ndarray:
        """d tau_c / d z3 at z3."""
        return self._Kz(z3) if self.H is None else self.Kz0 + (z3 @ self.H).reshape(self.n, self.n)

    def tau(self, z3: np.ndarray, Kz: np.ndarray | None = None) -> np.ndarray:
        """tau_c at z3 on the steady motion (Kz: Kz(z3), if known)."""
        if self.H is None:
            return np.asarray(self._tau(z3))
        return self.tau0 + 0.5 * ((self.Kz0 + (self.Kz(z3) if Kz is None else Kz)) @ z3)

    def blocks(self, fam, size: int):
        """_dof_blocks of every loop about this motion (any drag, mass, gain): from the plant with and without
        drag and the law at a generic z3 (the quadratic case: Kz and Kx are affine in z3)."""
        if size not in self._blocks:
            n = self.n
            z = np.array([1.0, 0.7, 0.3, 0.9][:n]) / np.asarray(self.p.K3, dtype=float)
            Kx, Kz = self.jacobians(z)
            A = np.abs(fam.plant.A_free) + np.abs(fam.plant.A_drag)
            lin = Linearisation(A=A, B=fam.plant.B, Kx=np.abs(Kx) + np.abs(self.Kx0), Kz=np.abs(Kz) + np.abs(self.Kz0),
                                Gx=self.Gx, Gz=self.Gz)
            self._blocks[size] = _dof_blocks(lin, size)
        return self._blocks[size]

    def jacobians(self, z3: np.ndarray, Kz: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(Kx, Kz) at the integral state z3."""
        if not np.any(z3):
            return self.Kx0, self.Kz0
        Kz = self.Kz(z3) if Kz is None else Kz
        if self.k3_inv is None:  # a zero K3: difference the whole law there
            n = self.n
            nu = np.asarray(self.nu0)
            j = _jacobian(lambda d: tracking_law(d[0:n], nu + d[n:], self.zero, self.nu0, self.acc, tuple(z3), self.p).tau_c,
                          2 * n)
            return j, Kz
        return self.Kx0 + (Kz - self.Kz0) @ self.k3_inv @ self.G1x, Kz

    def _newton(self, target: np.ndarray, z: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Damped Newton on tau_c(z3) = target from z (the step halved until the residual falls)."""
        J = self.Kz(z)
        res = self.tau(z, J) - target
        norm = float(np.abs(res).max())
        for _ in range(50):
            if not math.isfinite(norm):
                return None
            if norm <= tol:
                return z, J
            step = np.linalg.solve(J, res)
            for _ in range(30):
                z_new = z - step
                J_new = self.Kz(z_new)
                res_new = self.tau(z_new, J_new) - target
                n_new = float(np.abs(res_new).max())
                if n_new < norm:
                    break
                step = 0.5 * step
            else:
                return None
            z, J, res, norm = z_new, J_new, res_new, n_new
        return None

    def steady_z3(self, target: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(z3, Kz there) with tau_c(z3) = target on the steady motion; None: none found (the law cannot hold
        this motion). Damped Newton from the linear solution; failing that, continuation from z3 = 0 (where
        tau_c = tau0) along the straight line of targets to this one, each step from the last."""
        res = self.tau0 - target
        if not np.any(res):
            return np.zeros(self.n), self.Kz0
        tol = 1e-11 * max(1.0, float(np.abs(target).max()), float(np.abs(self.tau0).max()))
        try:
            if self._warm is not None:  # the last solution, a step of its Newton away: neighbouring gains, scales
                t_last, z_last, J_last = self._warm
                out = self._newton(target, z_last - np.linalg.solve(J_last, t_last - target), tol)
            else:
                out = None
            if out is None:
                out = self._newton(target, -np.linalg.solve(self.Kz0, res), tol)
            if out is not None:
                self._warm = (target, *out)
                return out
            z, k, dk = np.zeros(self.n), 0.0, 0.125
            while k < 1.0:
                k_next = min(1.0, k + dk)
                out = self._newton(self.tau0 + k_next * (target - self.tau0), z, tol)
                if out is None:
                    dk *= 0.5
                    if dk < 1e-3:
                        return None
                    continue
                z, k = out[0], k_next
            self._warm = (target, *out)
            return out
        except np.linalg.LinAlgError:
            return None


def _holds(reach, tau: np.ndarray) -> bool:
    """Whether the thrusters deliver the commanded wrench tau unsaturated: reach = (B^+ (m x n), forward limits,
    reverse limits), the allocation's unconstrained minimum-norm forces within both (service/allocation.py)."""
    pinv, f_max, f_min = reach
    f = pinv @ tau
    return bool(np.all(f <= f_max * (1.0 + 1e-12)) and np.all(f >= f_min * (1.0 + 1e-12)))


def reach_of(allocator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """certify's `reach` from a service.allocation.Allocator: (B^+, forward limits, reverse limits (negative))."""
    return (np.array(allocator.pinv, dtype=float), np.array(allocator.f_max, dtype=float),
            np.array(allocator.f_min, dtype=float))


_BEYOND = -math.inf  # the radius of a point the thrusters cannot hold: not a steady motion of the unsaturated loop


class _Family:
    """One plant about one steady motion (drag and mass scales fixed), and the law about its equilibrium at each
    plant gain g: the loop that a gain range spans there. With `reach`, a gain at which the steady command
    tau_eq / g is beyond the thrusters is no point of the linear loop (saturated, the anti-windup governs it):
    its radius is _BEYOND, below every real one."""

    def __init__(self, plant: PlantAt, law: _LawAt, drag: float, mass: float, reach=None):
        self.plant, self.law, self.drag, self.mass, self.reach = plant, law, float(drag), float(mass), reach
        self.A, self.B = plant.A(drag, mass), plant.B / mass
        self.tau_eq = mass * plant.tau_C + drag * plant.tau_D
        self._zoh: dict = {}
        self._lin: dict = {}
        self._block_cache: dict = {}
        self.at_rest = not np.any(self.tau_eq) and not np.any(law.tau0)

    @property
    def nu0(self) -> tuple[float, ...]:
        return self.law.nu0

    def holds(self, g: float) -> bool:
        return self.reach is None or _holds(self.reach, self.tau_eq / g)

    def lin(self, g: float) -> Linearisation | None:
        """The loop linearised about its equilibrium at plant gain g (None: the law cannot hold this motion)."""
        key = 1.0 if self.at_rest else float(g)  # at rest the equilibrium is z3 = 0 whatever the gain
        if key not in self._lin:
            if len(self._lin) > 256:
                self._lin.clear()
            eq = self.law.steady_z3(self.tau_eq / g)
            if eq is None:
                self._lin[key] = None
            else:
                Kx, Kz = self.law.jacobians(*eq)
                self._lin[key] = Linearisation(A=self.A, B=self.B, Kx=Kx, Kz=Kz, Gx=self.law.Gx, Gz=self.law.Gz)
        return self._lin[key]

    def _blocks(self, lin: Linearisation, size: int):
        if self.law.H is not None:  # quadratic: every Kz(z3) is Kz(0) + sum z3_j H_j, so one generic z3 has all
            return self.law.blocks(self, size)  # the couplings any equilibrium of this motion can have
        key = (id(lin), size)
        if key not in self._block_cache:
            if len(self._block_cache) > 512:
                self._block_cache.clear()
            self._block_cache[key] = (lin, _dof_blocks(lin, size))  # lin kept: its id stays its own
        return self._block_cache[key][1]

    def radius(self, rate_hz: float, delay_s: float, g: float) -> float:
        if not self.holds(g):
            return _BEYOND
        lin = self.lin(g)
        if lin is None:
            return math.inf
        key = (float(rate_hz), float(delay_s))
        if key not in self._zoh:
            if len(self._zoh) > 8:
                self._zoh.clear()
            self._zoh[key] = [_zoh_parts(lin, rate_hz, delay_s), None]
        entry = self._zoh[key]
        if self.at_rest:  # one law for every gain: assemble once, P0 + g P1
            if entry[1] is None:
                entry[1] = _assemble(lin, entry[0])
            P0, P1 = entry[1]
        else:
            P0, P1 = _assemble(lin, entry[0])
        return _rho_blocks(P0 + g * P1, self._blocks(lin, P0.shape[0]))

    def worst(self, rate_hz: float, delay_s: float, gain_range, refine: bool = True,
              gain_points: int = 9) -> tuple[float, float]:
        """(worst radius, its gain) over the gain range, as worst_radius (_BEYOND: no gain of it is held)."""
        grid = gain_grid(gain_range, gain_points)
        rhos = [self.radius(rate_hz, delay_s, float(g)) for g in grid]
        i = int(np.argmax(rhos))
        best_g, best = float(grid[i]), float(rhos[i])
        if refine and len(grid) > 1 and math.isfinite(best):
            best_g, best = _refine_log(lambda g: self.radius(rate_hz, delay_s, g), grid, i, best_g, best)
        return best, best_g

    def continuous_eigenvalues(self, gain_range) -> np.ndarray:
        lam = []
        for g in gain_grid(gain_range):
            if not self.holds(float(g)):
                continue
            lin = self.lin(float(g))
            lam.append(np.array([complex(math.inf)]) if lin is None else continuous_eigenvalues(lin, float(g)))
        return np.concatenate(lam) if lam else np.zeros(0, dtype=complex)


@dataclass(frozen=True)
class Worst:
    """Where the worst spectral radius of a certificate over gain, drag, mass and the steady motions is."""

    spectral_radius: float
    gain: float
    drag: float
    mass: float
    motion: tuple[float, ...]  # nu0 = [u, v, (w,) r], body frame
    family: _Family


def worst_case(model: VesselModel, gains: Gains, rate_hz: float, delay_s: float = 0.0, gain_range=(1.0, 1.0),
               drag_range=(1.0, 1.0), mass_range=(1.0, 1.0), speed: Speeds | None = None, reach=None,
               refine: bool = True, points: tuple[int, int] = (9, RANGE_POINTS)) -> Worst:
    """The worst spectral radius of the one-tick map over the plant gain, drag and mass scales and the steady motions.

    Every motion of `motions(n, speed)` (rest first), every drag and mass scale of `range_grid` (RANGE_POINTS each)
    and every gain of `gain_grid` (9) is evaluated; at the worst point the gain, then the drag, then the mass are
    refined by golden-section search in log scale over the grid intervals next to it (as worst_radius refines the
    gain). A motion the law cannot hold (no equilibrium of its integral state) counts as unstable (radius inf).
    `points` = (gains, drag and mass scales) per range: fewer for a quick look (tune's searches), not a certificate.
    """
    p = make_params(model, gains)
    n = p.n
    drag_grid, mass_grid = range_grid("drag", drag_range, points[1]), range_grid("mass", mass_range, points[1])
    best = None
    for nu0 in motions(n, speed):
        plant, law = plant_at(model, nu0), _LawAt(p, nu0)
        for mass in mass_grid:
            for drag in drag_grid:
                fam = _Family(plant, law, float(drag), float(mass), reach)
                rho, g = fam.worst(rate_hz, delay_s, gain_range, refine=False, gain_points=points[0])
                if best is None or rho > best.spectral_radius:
                    best = Worst(rho, g, float(drag), float(mass), fam.nu0, fam)
    if not refine or not math.isfinite(best.spectral_radius):
        return best
    fam = best.family
    rho, g = fam.worst(rate_hz, delay_s, gain_range)
    best = Worst(max(rho, best.spectral_radius), g if rho >= best.spectral_radius else best.gain, best.drag, best.mass,
                 best.motion, fam)
    plant, law = fam.plant, fam.law
    for what, grid in (("drag", drag_grid), ("mass", mass_grid)):
        if len(grid) < 2:
            continue
        i = int(np.argmin(np.abs(np.log(grid) - math.log(getattr(best, what)))))

        def rho_at(x, what=what):
            d, m = (x, best.mass) if what == "drag" else (best.drag, x)
            return _Family(plant, law, d, m, reach).radius(rate_hz, delay_s, best.gain)

        x, r = _refine_log(rho_at, grid, i, getattr(best, what), best.spectral_radius)
        if r > best.spectral_radius:
            d, m = (x, best.mass) if what == "drag" else (best.drag, x)
            best = Worst(r, best.gain, d, m, best.motion, _Family(plant, law, d, m, reach))
    return best


_MIN_RATES: dict = {}
ROBUST_SCAN_X = 4.0  # the minimum stable rate at speed is scanned up to this many times the rate certified


def _cached_min_rate(key, scan):
    if key not in _MIN_RATES:  # the daemon certifies two rates of one loop: scan once
        if len(_MIN_RATES) > 64:
            _MIN_RATES.clear()
        _MIN_RATES[key] = scan()
    return _MIN_RATES[key]


def _pair(r) -> tuple[float, float]:
    return float(r[0]), float(r[1])


def certify(model: VesselModel, gains: Gains, rate_hz: float, *, delay_s: float = 0.0, gain_range=(1.0, 1.0),
            drag_range=(1.0, 1.0), mass_range=(1.0, 1.0), speed: Speeds | None = None, reach=None,
            with_delay_margin: bool = False) -> Certificate:
    """Certify the sampled loop at `rate_hz`.

    Parameters
    ----------
    model, gains
        The controller's model (the vehicle file) and gains.
    rate_hz
        The rate of the loop (the nav rate at the law).
    delay_s
        Nav (equivalently, input) delay, s.
    gain_range
        (lo, hi): delivered / commanded wrench.
    drag_range, mass_range
        (lo, hi): the vehicle's drag D(nu) and mass matrix M over the file's.
    speed
        The steady motions to linearise about besides rest (`Speeds`); None: rest only.
    reach
        (B^+, forward limits, reverse limits) of the thrusters (`reach_of(allocator)`): a steady motion whose
        command they cannot deliver unsaturated is left out (the anti-windup, not the linear loop, governs it).
        None: every motion counts, reachable or not.
    with_delay_margin
        Also find the largest stable delay at `rate_hz` (at the worst drag, mass and motion).

    Returns
    -------
    Certificate
        The worst spectral radius over the ranges and motions (`worst_case`), where it is, the minimum stable
        rate and the delay margin of the loop at that worst drag, mass and motion.

    Notes
    -----
    With drag_range = mass_range = (1, 1) and no speed, this is the certificate about rest, bit for bit as before
    the ranges existed: the map is affine in g and built once per rate. Otherwise every point has its own
    linearisation (`worst_case`); the minimum stable rate and the delay margin are then those of the worst point
    found at `rate_hz` (its motion, drag and mass, over the gain range), not a worst over every point at every
    rate, and "every rate up" is up to ROBUST_SCAN_X x `rate_hz` (None: not stable at some rate up to there).
    """
    gain_range, drag_range, mass_range = _pair(gain_range), _pair(drag_range), _pair(mass_range)
    if drag_range == mass_range == (1.0, 1.0) and (speed is None or not speed.moving):
        lin = linearise(model, gains)
        rho, g = worst_radius(lin, rate_hz, delay_s, gain_range)
        key = (*(m.tobytes() for m in (lin.A, lin.B, lin.Kx, lin.Kz, lin.Gx, lin.Gz)), float(delay_s), gain_range)
        return Certificate(
            rate_hz=float(rate_hz), spectral_radius=rho,
            min_stable_rate_hz=_cached_min_rate(key, lambda: min_stable_rate(lin, delay_s=delay_s, gain_range=gain_range)),
            delay_s=float(delay_s), gain_range=gain_range, worst_gain=g,
            delay_margin_s=delay_margin(lin, rate_hz, gain_range) if with_delay_margin else None,
        )
    w = worst_case(model, gains, rate_hz, delay_s, gain_range, drag_range, mass_range, speed, reach)
    fam = w.family
    key = ("robust", model.M.tobytes(), model.D.linear.tobytes(), model.D.speed.tobytes(),
           *(np.asarray(a, dtype=float).tobytes() for a in (gains.K2, gains.K3, gains.D2, gains.D3, gains.Dd.linear,
                                                              gains.Dd.speed)), gains.drag_at,
           float(delay_s), gain_range, fam.nu0, fam.drag, fam.mass, None if reach is None else tuple(a.tobytes() for a in reach))

    def scan():  # up to ROBUST_SCAN_X x the rate certified: at speed the plant's drag tangent can put the
        # continuous loop's fastest mode at 50 1/s (3 x the drag on half the mass), and a scan to 20 x that with a 60 ms
        # delay line took 30-60 s
        return _min_rate(lambda f: fam.worst(f, delay_s, gain_range, refine=False)[0],
                         lambda f: fam.worst(f, delay_s, gain_range)[0],
                         fam.continuous_eigenvalues(gain_range), ROBUST_SCAN_X * float(rate_hz),
                         delay_s) if math.isfinite(w.spectral_radius) else None

    dm = None
    if with_delay_margin:
        dm = _delay_margin(lambda d: fam.worst(rate_hz, d, gain_range)[0] < 1.0, rate_hz, 1.0, 1e-4)
    return Certificate(
        rate_hz=float(rate_hz), spectral_radius=w.spectral_radius, min_stable_rate_hz=_cached_min_rate(key, scan),
        delay_s=float(delay_s), gain_range=gain_range, worst_gain=w.gain, delay_margin_s=dm,
        drag_range=drag_range, mass_range=mass_range, speed=speed, worst_drag=w.drag, worst_mass=w.mass,
        worst_motion=w.motion,
    )
