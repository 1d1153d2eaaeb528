"""A straightforward numpy transcription of EQUATIONS.md, eqs (9)-(27), term by term (3 or 4 DOF).

Not the hot path (`service.law.tracking_law` is): it exists to check the combined
plain-float form against the equations as printed, and as the benchmark's baseline.
"""

from __future__ import annotations

import numpy as np

from service.law import Gains, wrap_angle
from service.model import VesselModel, coriolis, rotation, rotation_T_dot


def tracking_law_numpy(eta, nu, ref_pos, ref_vel, ref_acc, z3, model: VesselModel, gains: Gains):
    """(tau_c, z3_dot, Hdz) exactly as eqs (9)-(26) and (22) are written."""
    eta, nu, z3 = np.asarray(eta, float), np.asarray(nu, float), np.asarray(z3, float)
    ref_pos, ref_vel, ref_acc = (np.asarray(a, float) for a in (ref_pos, ref_vel, ref_acc))
    M = model.M
    M_inv = np.linalg.inv(M)
    K2, K3, D2, D3 = (np.diag(g) for g in (gains.K2, gains.K3, gains.D2, gains.D3))
    n = len(eta)
    psi, r = eta[-1], nu[-1]
    R = rotation(psi, n)
    RT = R.T
    RT_dot = rotation_T_dot(psi, r, n)

    def Dd(p):  # Dd of a momentum-like argument, at the velocity M^-1 p
        return gains.Dd.matrix(M_inv @ p)

    x1 = M @ nu  # (3)
    x1_ref = M @ RT @ ref_vel  # (9)
    x1_drag = x1_ref if gains.drag_at == "reference" else x1  # where (19)'s D(x1) M^-1 x1 is evaluated (Gains.drag_at)
    x1_ref_dot = M @ RT_dot @ ref_vel + M @ RT @ ref_acc  # (10)
    xt1 = x1 - x1_ref  # (11)
    xt2 = eta - ref_pos  # (12)
    xt2[-1] = wrap_angle(xt2[-1])

    tau_r = (
        coriolis(x1) @ M_inv @ x1_ref
        + x1_ref_dot
        - Dd(xt1) @ M_inv @ xt1
        - RT @ K2 @ xt2
        + model.D.matrix(M_inv @ x1_drag) @ M_inv @ x1_drag
    )  # (19)

    z2 = xt2  # (24)
    z1 = xt1 + M @ RT @ D2 @ K2 @ z2 + M @ K3 @ z3  # (25)
    z3_dot = D3 @ M_inv @ xt1 + (D3 @ RT @ D2 + RT) @ K2 @ xt2  # (23)
    tau_i = (
        -(coriolis(z1) + Dd(z1)) @ M_inv @ z1
        + (coriolis(x1) + Dd(xt1) - M @ RT @ D2 @ K2 @ R - M @ K3 @ D3) @ M_inv @ xt1
        - (M @ K3 @ (D3 @ RT @ D2 + RT) + M @ RT_dot @ D2) @ K2 @ xt2
        - D3 @ K3 @ z3
    )  # (26)
    hdz = 0.5 * z1 @ M_inv @ z1 + 0.5 * z2 @ K2 @ z2 + 0.5 * z3 @ K3 @ z3  # (22)
    return tau_r + tau_i, z3_dot, float(hdz)


def closed_loop_structure(eta, nu, ref_pos, ref_vel, z3, model: VesselModel, gains: Gains):
    """(J, Rd) of the closed loop z' = (J - Rd) dHdz/dz + [tau_d; 0; 0] (eq 21), z = (z1, z2, z3)."""
    eta, nu, z3 = np.asarray(eta, float), np.asarray(nu, float), np.asarray(z3, float)
    M = model.M
    K2, K3, D2, D3 = (np.diag(g) for g in (gains.K2, gains.K3, gains.D2, gains.D3))
    n = len(eta)
    R = rotation(eta[-1], n)
    xt1 = M @ nu - M @ R.T @ np.asarray(ref_vel, float)
    z2 = eta - np.asarray(ref_pos, float)
    z2[-1] = wrap_angle(z2[-1])
    z1 = xt1 + M @ R.T @ D2 @ K2 @ z2 + M @ K3 @ z3  # (25)
    Z = np.zeros((n, n))
    J = np.block([[-coriolis(z1), -R.T, -D3], [R, Z, -R], [D3, R.T, Z]])
    Rd = np.block([[gains.Dd.matrix(np.linalg.solve(M, z1)), Z, Z], [Z, D2, Z], [Z, Z, D3]])
    return J, Rd
