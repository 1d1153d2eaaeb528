"""The port-Hamiltonian tracking law with integral action (Donaire, Perez & Renton, eqs 9-27).

`tracking_law` is the hot-path form: plain floats and a handful of tuples, no numpy,
because 3x3 numpy calls are dominated by their per-call overhead. `service.law_reference`
holds a line-by-line numpy transcription of EQUATIONS.md; tests hold the two together.

One function for 3 DOF (surge, sway, yaw) and 4 DOF (surge, sway, heave, yaw): R(psi)
becomes J(psi), which rotates only N and E (`FOUR_DOF.md`). The eqs (19) and (26) are
combined algebraically before they are coded (derivation in docs/law.md). With
vt = M^-1 xt1 = nu - R^T eta*' (the body-frame velocity error):

    g1   = M^-1 z1 = vt + R^T D2 K2 xt2 + K3 z3                               (24)
    z3'  = D3 (vt + R^T D2 K2 xt2) + R^T K2 xt2                               (23)
    tau_c = C(M nu) nu + D(nu) nu - R^T K2 xt2 - (C(z1) + Dd(g1)) g1 - D3 K3 z3
            + M [ (R^T)' (eta*' - D2 K2 xt2) + R^T eta*'' - R^T D2 K2 R vt - K3 z3' ]

The Dd(xt1) terms of (19) and (26) cancel exactly, so they are not computed. With
`Gains.drag_at = "reference"` the D(nu) nu above is D(nu*) nu*, nu* = J^T eta*' (docs/law.md).
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from service.model import Damping, VesselModel

_TWO_PI = 2.0 * math.pi
_fadd, _fsub, _fmul = operator.add, operator.sub, operator.mul


@dataclass(frozen=True)
class Gains:
    """Controller gains of eqs (21)-(26). K2, K3, D2, D3 are diagonal (n entries each)."""

    K2: np.ndarray  # > 0: position-error stiffness
    K3: np.ndarray  # > 0: integral-state stiffness
    D2: np.ndarray  # >= 0: z2 damping
    D3: np.ndarray  # >= 0: integral damping
    Dd: Damping  # desired damping Dd(.), evaluated at the velocity M^-1 of its argument
    # where eq (19)'s drag term D(x1) M^-1 x1 is evaluated: "measured" (the paper: the vehicle's nu) or "reference"
    # (nu* = J^T eta*', feedforward): with a model that over-estimates the vehicle's drag, the measured form is a
    # push along the vehicle's own velocity that outgrows Dd at speed (issue 22); at the reference it cannot (docs/law.md)
    drag_at: str = "measured"


DRAG_AT = ("measured", "reference")  # Gains.drag_at: where eq (19)'s D(nu) nu is evaluated
Sparse = tuple[tuple[float, ...], tuple[tuple[int, int, float], ...]]  # (diagonal, off-diagonal (i, j, a_ij) non-zeros)


@dataclass(frozen=True)
class LawParams:
    """Model and gains flattened to floats for the hot path, for n = 3 or 4 DOF.

    Matrices are kept as their diagonal and their off-diagonal non-zeros: the models are
    nearly diagonal, so a product costs n multiplications and a few more, not n^2.
    """

    n: int  # 3: [surge, sway, yaw]; 4: [surge, sway, heave, yaw]
    M: Sparse
    D_lin: Sparse
    D_spd: Sparse
    Dd_lin: Sparse
    Dd_spd: Sparse
    K2: tuple[float, ...]
    K3: tuple[float, ...]
    D2: tuple[float, ...]
    D3: tuple[float, ...]
    D2K2: tuple[float, ...]  # D2 K2, elementwise
    drag_ref: bool = False  # True: eq (19)'s D(nu) nu at the reference's body velocity nu* (Gains.drag_at "reference")


def _sparse(a: np.ndarray) -> Sparse:
    a = np.asarray(a, dtype=float)
    n = a.shape[0]
    off = tuple((i, j, float(a[i, j])) for i in range(n) for j in range(n) if i != j and a[i, j] != 0.0)
    return tuple(float(a[i, i]) for i in range(n)), off


def _vec(a) -> tuple[float, ...]:
    return tuple(float(x) for x in np.asarray(a, dtype=float).ravel())


def make_params(model: VesselModel, gains: Gains) -> LawParams:
    """Compile a model and gains into the float form `tracking_law` takes."""
    n = model.M.shape[0]
    if n not in (3, 4):
        raise ValueError(f"the law has 3 or 4 DOF, got a {n}x{n} model")
    K2, K3, D2, D3 = (_vec(g) for g in (gains.K2, gains.K3, gains.D2, gains.D3))
    if any(len(g) != n for g in (K2, K3, D2, D3)) or gains.Dd.linear.shape != (n, n) or model.D.linear.shape != (n, n):
        raise ValueError(f"gains and damping must match the model's {n} DOF")
    if gains.drag_at not in DRAG_AT:
        raise ValueError(f"drag_at must be one of {', '.join(DRAG_AT)}, got {gains.drag_at!r}")
    return LawParams(
        n=n, M=_sparse(model.M), D_lin=_sparse(model.D.linear), D_spd=_sparse(model.D.speed),
        Dd_lin=_sparse(gains.Dd.linear), Dd_spd=_sparse(gains.Dd.speed),
        K2=K2, K3=K3, D2=D2, D3=D3, D2K2=tuple(d * k for d, k in zip(D2, K2)), drag_ref=gains.drag_at == "reference",
    )


class LawOutput(NamedTuple):
    """What one evaluation of the law gives (n-tuples, n = 3 or 4)."""

    tau_c: tuple[float, ...]  # commanded generalised force, body frame (eq 19 + 26)
    z3_dot: tuple[float, ...]  # integral-state rate (eq 23)
    hdz: float  # closed-loop Hamiltonian Hdz (eq 22)
    dissipation: float  # -g1'Dd g1 - g2'D2 g2 - g3'D3 g3 <= 0 (eq 27 without tau_d)
    g1: tuple[float, ...]  # dHdz/dz1 = M^-1 z1, the port conjugate to tau_d


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = math.remainder(a, _TWO_PI)
    return math.pi if w == -math.pi else w


def hdz_rate(out: LawOutput, tau_d) -> float:
    """Predicted dHdz/dt of eq (27): dissipation + g1^T tau_d."""
    return out.dissipation + sum(g * t for g, t in zip(out.g1, tau_d))


def integrate_z3(z3, z3_dot, dt: float) -> tuple[float, ...]:
    """The daemon's z3 integration scheme: forward Euler over one tick, z3 += dt z3'.

    The stability certificate linearises exactly this map, so what is certified is what runs.
    """
    return tuple(z + dt * zd for z, zd in zip(z3, z3_dot))


def _mul(m: Sparse, x) -> list[float]:
    """A x for A given as its diagonal and off-diagonal non-zeros."""
    out = list(map(_fmul, m[0], x))
    for i, j, a in m[1]:
        out[i] += a * x[j]
    return out


def _damp(lin: Sparse, spd: Sparse, x) -> list[float]:
    """D(x) x with D(x) = linear + diag(speed @ |x|) (eq 5)."""
    out = _mul(lin, x)
    d = _mul(spd, list(map(abs, x)))
    return list(map(_fadd, out, map(_fmul, d, x)))


def _coriolis(p, x, y: int) -> list[float]:
    """C(p) x (eq 4; FOUR_DOF.md): only surge, sway and yaw (index y) couple."""
    out = [0.0] * len(x)
    out[0] = -p[1] * x[y]
    out[1] = p[0] * x[y]
    out[y] = p[1] * x[0] - p[0] * x[1]
    return out


def tracking_law(eta, nu, ref_pos, ref_vel, ref_acc, z3, p: LawParams) -> LawOutput:
    """tau_c = tau_r + tau_i and z3' of eqs (19), (23)-(26); Hdz of eq (22).

    eta = [N, E, (D,) psi] (earth), nu = [u, v, (w,) r] (body), n = p.n; ref_* = eta*, eta*',
    eta*'' (earth); z3 the integral state. J(psi) rotates only the first two components, so
    heave passes through (FOUR_DOF.md). Heading errors are wrapped to (-pi, pi].
    """
    n = p.n
    y = n - 1  # yaw is last
    psi = eta[y]
    r = nu[y]
    c = math.cos(psi)
    s = math.sin(psi)
    rv0, rv1 = ref_vel[0], ref_vel[1]

    # xt2 = eta - eta* (eq 12), heading wrapped
    e = list(map(_fsub, eta, ref_pos))
    e[y] = wrap_angle(e[y])

    # vt = M^-1 xt1 = nu - J^T eta*'  (eqs 9, 11)
    vt = list(map(_fsub, nu, ref_vel))
    vt[0] = nu[0] - (c * rv0 + s * rv1)
    vt[1] = nu[1] - (-s * rv0 + c * rv1)

    # a = K2 xt2 (= g2), b = D2 a; w = J^T a, q = J^T b
    a = list(map(_fmul, p.K2, e))
    b = list(map(_fmul, p.D2, a))
    w = a.copy()
    w[0] = c * a[0] + s * a[1]
    w[1] = -s * a[0] + c * a[1]
    q = b.copy()
    q[0] = c * b[0] + s * b[1]
    q[1] = -s * b[0] + c * b[1]

    # g3 = K3 z3; g1 = M^-1 z1 = vt + q + g3 (eq 24); z3' = D3 h + w (eq 23)
    g3 = list(map(_fmul, p.K3, z3))
    h = list(map(_fadd, vt, q))
    g1 = list(map(_fadd, h, g3))
    zd = list(map(_fadd, map(_fmul, p.D3, h), w))

    # z1 = M g1; C(M nu) nu, D(nu) nu (eqs 4, 5; at nu* = nu - vt = J^T eta*' with drag_ref); C(z1) g1, Dd(g1) g1
    z1 = _mul(p.M, g1)
    cn = _coriolis(_mul(p.M, nu), nu, y)
    dn = _damp(p.D_lin, p.D_spd, list(map(_fsub, nu, vt)) if p.drag_ref else nu)
    cz = _coriolis(z1, g1, y)
    dd = _damp(p.Dd_lin, p.Dd_spd, g1)

    # yv = D2 K2 J vt (earth); f = eta*' - D2 K2 xt2; (J^T)' f = r [[-s, c], [-c, -s]] f (heave, yaw: 0)
    vt0, vt1 = vt[0], vt[1]
    yv = list(map(_fmul, p.D2K2, vt))
    yv[0] = p.D2K2[0] * (c * vt0 - s * vt1)
    yv[1] = p.D2K2[1] * (s * vt0 + c * vt1)
    f0 = rv0 - b[0]
    f1 = rv1 - b[1]
    ra0, ra1 = ref_acc[0], ref_acc[1]
    # i = (J^T)' f + J^T eta*'' - J^T yv - K3 z3'
    k3zd = list(map(_fmul, p.K3, zd))
    i = list(map(_fsub, map(_fsub, ref_acc, yv), k3zd))
    i[0] = r * (-s * f0 + c * f1) + (c * ra0 + s * ra1) - (c * yv[0] + s * yv[1]) - k3zd[0]
    i[1] = r * (-c * f0 - s * f1) + (-s * ra0 + c * ra1) - (-s * yv[0] + c * yv[1]) - k3zd[1]

    # tau_c = C(M nu) nu + D(nu) nu - J^T K2 xt2 - C(z1) g1 - Dd(g1) g1 - D3 K3 z3 + M i
    d3g3 = list(map(_fmul, p.D3, g3))
    tau = tuple([c_ + d_ - w_ - z_ - q_ - g_ + m_ for c_, d_, w_, z_, q_, g_, m_ in zip(cn, dn, w, cz, dd, d3g3, _mul(p.M, i))])

    # Hdz (eq 22) and its dissipation (eq 27)
    hdz = 0.5 * (sum(map(_fmul, g1, z1)) + sum(map(_fmul, e, a)) + sum(map(_fmul, z3, g3)))
    dissipation = -(sum(map(_fmul, g1, dd)) + sum(map(_fmul, b, a)) + sum(map(_fmul, d3g3, g3)))
    return LawOutput(tau, tuple(zd), hdz, dissipation, tuple(g1))
