"""The simulated plant: rigid body in water in 3 DOF (surge, sway, yaw) or 4 DOF (surge,
sway, heave, yaw), written independently of service.model.

Same physics as the controller's model (Fossen's equations; FOUR_DOF.md for heave):
    M nu' + C(nu) nu + D(nu) nu = tau + tau_d,    eta' = J(psi) nu
but coded from the mass-matrix entries directly, with its own inverse, so a bug in the
controller's model cannot hide itself in simulation. State x = (eta, nu) of length 2n,
heading last in each: (N, E, psi, u, v, r) or (N, E, D, psi, u, v, w, r). In 4 DOF the
vehicle is level (roll, pitch passively stable), so the earth D axis is the body heave
axis and the net buoyancy (weight - buoyancy, positive down) is a force along it: constant,
or, with a `Surface`, fading out near D = 0 as ArduSub SITL's vehicle has it.
Plain floats: this runs four times per plant step, at 1 kHz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.config import Vehicle


@dataclass(frozen=True)
class Surface:
    """The water's surface at D = 0 as ArduSub SITL models it (libraries/SITL/SIM_Submarine.cpp,
    Submarine::calculate_buoyancy_acceleration, 2025-07-21), in forces on the plant's body.

    SIM_Submarine measures `below_water_level = D - height / 2` and gives a buoyancy acceleration
    of 0 above the water (below_water_level < 0: the vehicle falls at g), g + B / mass fully below
    (below_water_level > height / 2, i.e. D > height), and g + B (below_water_level / height) / mass
    between: so the net force along D is the weight out of the water, the full net buoyancy below
    D = height, and net_buoyancy * below_water_level / height in between (0 at D = height / 2,
    half of it at D = height, then a step to all of it). A buoyant vehicle floats at D = height / 2
    (0.127 m for SITL's 0.254 m) and cannot rise above it: the first millimetre out of the water
    brings its whole weight back. Not a physical hull (the buoyancy of a real one grows with the
    submerged volume from D = -height / 2); it is what the firmware's simulation does."""

    height_m: float  # m: hull height (SIM_Submarine frame_property.height)
    weight_n: float  # N, down: the weight, all that is left once the vehicle is out of the water


@dataclass(frozen=True)
class PlantParams:
    """Mass matrix and its inverse, damping, row-major floats (n x n); net buoyancy and the surface."""

    m: tuple[float, ...]  # M, n*n
    m_inv: tuple[float, ...]  # M^-1, n*n
    d_lin: tuple[float, ...]  # n*n
    d_spd: tuple[float, ...]  # n*n: D[i][i] += d_spd[i][j] |nu_j|
    n: int = 3  # DOF: 3 (surge, sway, yaw) or 4 (surge, sway, heave, yaw)
    buoyancy: float = 0.0  # N, weight - buoyancy along earth D (4 DOF only; down positive), fully submerged
    surface: Surface | None = None  # None: water everywhere (the buoyancy constant, D may go negative)


def heave_static_force(depth: float, pp: PlantParams) -> float:
    """Weight - buoyancy along D (N, down positive) at depth D (m): the net buoyancy, or with a
    surface SIM_Submarine's fade (`Surface`)."""
    s = pp.surface
    if s is None:
        return pp.buoyancy
    below = depth - 0.5 * s.height_m  # SIM_Submarine's below_water_level
    if below < 0.0:
        return s.weight_n  # out of the water: no buoyancy, the weight alone
    if below > 0.5 * s.height_m:
        return pp.buoyancy
    return pp.buoyancy * below / s.height_m


def floating_depth(pp: PlantParams) -> float | None:
    """D (m) at which a buoyant vehicle with a surface rests with no thrust: height / 2; None without a
    surface or for a vehicle that sinks."""
    if pp.surface is None or pp.buoyancy >= 0.0:
        return None
    return 0.5 * pp.surface.height_m


def _inverse3(a: tuple[float, ...]) -> tuple[float, ...]:
    """Inverse of a 3x3 row-major matrix by cofactors."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = a
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    if det == 0.0 or not math.isfinite(det):
        raise ValueError("mass matrix is singular")
    k = 1.0 / det
    return (
        c00 * k, (a02 * a21 - a01 * a22) * k, (a01 * a12 - a02 * a11) * k,
        c01 * k, (a00 * a22 - a02 * a20) * k, (a02 * a10 - a00 * a12) * k,
        c02 * k, (a01 * a20 - a00 * a21) * k, (a00 * a11 - a01 * a10) * k,
    )


def _inverse(a: tuple[float, ...], n: int) -> tuple[float, ...]:
    """Inverse of an n x n row-major matrix: Gauss-Jordan with partial pivoting."""
    if n == 3:
        return _inverse3(a)
    rows = [[float(a[i * n + j]) for j in range(n)] + [1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
    scale = max(abs(x) for x in a)
    for col in range(n):
        piv = max(range(col, n), key=lambda i: abs(rows[i][col]))
        if not math.isfinite(rows[piv][col]) or abs(rows[piv][col]) <= 1e-14 * scale:
            raise ValueError("mass matrix is singular")
        rows[col], rows[piv] = rows[piv], rows[col]
        p = rows[col][col]
        rows[col] = [x / p for x in rows[col]]
        for i in range(n):
            if i != col and rows[i][col] != 0.0:
                f = rows[i][col]
                rows[i] = [x - f * y for x, y in zip(rows[i], rows[col])]
    return tuple(rows[i][n + j] for i in range(n) for j in range(n))


def plant_params(vehicle: Vehicle, mass_scale: float = 1.0, damping_scale: float = 1.0,
                 surface: Surface | None = None) -> PlantParams:
    """Plant parameters from a vehicle file; the scales make a deliberate model mismatch.

    The net buoyancy and the surface's weight are not scaled: they are weighed facts of the
    vehicle, not a model. A surface needs a 4-DOF vehicle (it acts along D)."""
    if surface is not None and vehicle.n != 4:
        raise ValueError(f"{vehicle.path}: a surface acts along D: the vehicle has no heave ({vehicle.n} DOF)")
    n = vehicle.n
    if vehicle.model.M.shape != (n, n):
        raise ValueError(f"{vehicle.path}: M is {vehicle.model.M.shape}, the vehicle has {n} DOF")
    m = tuple(float(x) * mass_scale for x in vehicle.model.M.ravel())
    return PlantParams(
        m=m,
        m_inv=_inverse(m, n),
        d_lin=tuple(float(x) * damping_scale for x in vehicle.model.D.linear.ravel()),
        d_spd=tuple(float(x) * damping_scale for x in vehicle.model.D.speed.ravel()),
        n=n,
        buoyancy=float(vehicle.net_buoyancy_n) if n == 4 else 0.0,
        surface=surface,
    )


def derivatives(x, tau, f_earth, pp: PlantParams):
    """x' for x = (eta, nu) under body force tau and an earth-fixed force f_earth.

    f_earth = (F_N, F_E, M_z), or (F_N, F_E, F_D, M_z) in 4 DOF, is, e.g., what a constant
    current exerts: its N, E part is turned into the body frame at the current heading; its
    D part (and the net buoyancy, `heave_static_force`) acts along body heave, the vehicle
    being level.
    """
    if pp.n == 4:
        return _derivatives4(x, tau, f_earth, pp)
    psi, u, v, r = x[2], x[3], x[4], x[5]
    c = math.cos(psi)
    s = math.sin(psi)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = pp.m
    # Coriolis-centripetal forces of rigid body + added mass (Fossen 3-DOF, M symmetric):
    # C(nu) = [[0, 0, -(m10 u + m11 v + m12 r)], [0, 0, m00 u + m01 v + m02 r], [., ., 0]]
    sway_momentum = m10 * u + m11 * v + m12 * r
    surge_momentum = m00 * u + m01 * v + m02 * r
    l = pp.d_lin
    k = pp.d_spd
    au, av, ar = abs(u), abs(v), abs(r)
    f0 = tau[0] + c * f_earth[0] + s * f_earth[1]
    f1 = tau[1] - s * f_earth[0] + c * f_earth[1]
    f2 = tau[2] + f_earth[2]
    f0 -= -sway_momentum * r + l[0] * u + l[1] * v + l[2] * r + (k[0] * au + k[1] * av + k[2] * ar) * u
    f1 -= surge_momentum * r + l[3] * u + l[4] * v + l[5] * r + (k[3] * au + k[4] * av + k[5] * ar) * v
    f2 -= sway_momentum * u - surge_momentum * v + l[6] * u + l[7] * v + l[8] * r + (k[6] * au + k[7] * av + k[8] * ar) * r
    mi = pp.m_inv
    return (
        c * u - s * v,
        s * u + c * v,
        r,
        mi[0] * f0 + mi[1] * f1 + mi[2] * f2,
        mi[3] * f0 + mi[4] * f1 + mi[5] * f2,
        mi[6] * f0 + mi[7] * f1 + mi[8] * f2,
    )


def _derivatives4(x, tau, f_earth, pp: PlantParams):
    """4 DOF: x = (N, E, D, psi, u, v, w, r); eta' = J(psi) nu (J rotates N, E only)."""
    psi, u, v, w, r = x[3], x[4], x[5], x[6], x[7]
    c = math.cos(psi)
    s = math.sin(psi)
    m = pp.m
    # C(p) nu with p = M nu (FOUR_DOF.md): only surge/sway momenta couple, through yaw;
    # heave has a zero row and column (level vehicle).
    surge_momentum = m[0] * u + m[1] * v + m[2] * w + m[3] * r
    sway_momentum = m[4] * u + m[5] * v + m[6] * w + m[7] * r
    l = pp.d_lin
    k = pp.d_spd
    au, av, aw, ar = abs(u), abs(v), abs(w), abs(r)
    f0 = tau[0] + c * f_earth[0] + s * f_earth[1]
    f1 = tau[1] - s * f_earth[0] + c * f_earth[1]
    f2 = tau[2] + f_earth[2] + (pp.buoyancy if pp.surface is None else heave_static_force(x[2], pp))
    f3 = tau[3] + f_earth[3]
    f0 -= -sway_momentum * r + l[0] * u + l[1] * v + l[2] * w + l[3] * r + (k[0] * au + k[1] * av + k[2] * aw + k[3] * ar) * u
    f1 -= surge_momentum * r + l[4] * u + l[5] * v + l[6] * w + l[7] * r + (k[4] * au + k[5] * av + k[6] * aw + k[7] * ar) * v
    f2 -= l[8] * u + l[9] * v + l[10] * w + l[11] * r + (k[8] * au + k[9] * av + k[10] * aw + k[11] * ar) * w
    f3 -= (sway_momentum * u - surge_momentum * v + l[12] * u + l[13] * v + l[14] * w + l[15] * r
           + (k[12] * au + k[13] * av + k[14] * aw + k[15] * ar) * r)
    mi = pp.m_inv
    return (
        c * u - s * v,
        s * u + c * v,
        w,
        r,
        mi[0] * f0 + mi[1] * f1 + mi[2] * f2 + mi[3] * f3,
        mi[4] * f0 + mi[5] * f1 + mi[6] * f2 + mi[7] * f3,
        mi[8] * f0 + mi[9] * f1 + mi[10] * f2 + mi[11] * f3,
        mi[12] * f0 + mi[13] * f1 + mi[14] * f2 + mi[15] * f3,
    )


def rk4_step(x, tau, f_earth, dt: float, pp: PlantParams):
    """One classical Runge-Kutta step of `derivatives`, tau and f_earth held over the step."""
    k1 = derivatives(x, tau, f_earth, pp)
    h = 0.5 * dt
    idx = range(len(k1))
    k2 = derivatives([x[i] + h * k1[i] for i in idx], tau, f_earth, pp)
    k3 = derivatives([x[i] + h * k2[i] for i in idx], tau, f_earth, pp)
    k4 = derivatives([x[i] + dt * k3[i] for i in idx], tau, f_earth, pp)
    w = dt / 6.0
    return tuple(x[i] + w * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in idx)
