"""The plant's actuators: commands -> per-thruster forces with first-order lag and limits.

Independent of the controller's allocation (service/allocation.py): a wrench command is
spread over the thrusters here with the plant's own least-squares solve, and the thrust
matrix B is the plant's own too. Wrenches have one entry per DOF, heading last: (X, Y, N)
or, in 4 DOF, (X, Y, Z, N) with Z the body heave force, down positive; a vertical thruster
pushes along body z (down for a positive force) at (x, y), so on a level vehicle it gives
no yaw moment (its roll and pitch moments are not modelled: the vehicle is held level).
`gain` ([sim] thrust_scale) makes the thrusters differ from the vehicle file's: each delivers
gain times the force it is commanded (targets are in the file's newtons, clipped to the file's
limits; a 2x thruster then gives up to twice them), the mismatch a thrust curve that is not the
file's makes, whichever command drives them (wrench, normalised, or the ArduSub face's motors).
Pure functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.config import Thruster


@dataclass(frozen=True)
class ThrusterModel:
    B: tuple[tuple[float, ...], ...]  # n_dof x m: body wrench of unit thrust per thruster
    spread: tuple[tuple[float, ...], ...]  # m x n_dof: least-squares inverse of B
    f_max: tuple[float, ...]
    f_min: tuple[float, ...]  # negative
    tau_s: float  # first-order time constant of each thruster
    gain: float = 1.0  # delivered force / commanded force (thrust_scale): 1 for the file's thrusters


def _column(t: Thruster, n: int) -> tuple[float, ...]:
    """The body wrench of a unit force of thruster t, n = 3 or 4 entries."""
    if t.vertical:
        if n != 4:
            raise ValueError(f"thruster {t.name!r} is vertical: only a 4-DOF vehicle has heave")
        return (0.0, 0.0, 1.0, 0.0)
    c, s = math.cos(t.angle), math.sin(t.angle)
    yaw = t.x * s - t.y * c  # moment arm x F_y - y F_x
    return (c, s, yaw) if n == 3 else (c, s, 0.0, yaw)


def thruster_model(thrusters: tuple[Thruster, ...], tau_s: float, n: int = 3, gain: float = 1.0) -> ThrusterModel:
    """The thrusters of a vehicle of n DOF (3 or 4); n is the vehicle's (`Vehicle.n`); gain: thrust_scale."""
    if n not in (3, 4):
        raise ValueError(f"the plant has 3 or 4 DOF, got {n}")
    if not (math.isfinite(gain) and gain > 0.0):
        raise ValueError(f"thrust gain must be a finite number > 0, got {gain!r}")
    B = np.array([_column(t, n) for t in thrusters]).T
    spread, *_ = np.linalg.lstsq(B, np.eye(n), rcond=None)  # m x n
    return ThrusterModel(
        B=tuple(tuple(float(x) for x in row) for row in B),
        spread=tuple(tuple(float(x) for x in row) for row in spread),
        f_max=tuple(t.max_forward_n for t in thrusters),
        f_min=tuple(-t.max_reverse_n for t in thrusters),
        tau_s=tau_s,
        gain=float(gain),
    )


def targets_from_wrench(m: ThrusterModel, tau) -> tuple[float, ...]:
    """Per-thruster force targets (N) for a body wrench, each clipped to its limits."""
    out = []
    for row, hi, lo in zip(m.spread, m.f_max, m.f_min):
        f = sum(a * b for a, b in zip(row, tau))
        out.append(min(hi, max(lo, f)))
    return tuple(out)


def targets_from_normalised(m: ThrusterModel, u) -> tuple[float, ...]:
    """Per-thruster force targets (N) for normalised commands in [-1, 1]."""
    return tuple((min(1.0, x) * hi if x >= 0.0 else max(-1.0, x) * -lo) for x, hi, lo in zip(u, m.f_max, m.f_min))


SETTLED_N = 1e-6


def lag(m: ThrusterModel, forces, targets, dt: float) -> tuple[float, ...]:
    """One step of the first-order lag f' = (gain target - f) / tau_s (exact for a held target): the forces the
    thrusters deliver, gain times those commanded."""
    a = 1.0 - math.exp(-dt / m.tau_s) if m.tau_s > 0.0 else 1.0
    if m.gain != 1.0:
        targets = tuple(m.gain * t for t in targets)
    # within 1 uN of the target it is the target: a decay to zero ends at zero, not in denormals
    return tuple(t if abs(t - f) * (1.0 - a) < SETTLED_N else f + a * (t - f) for f, t in zip(forces, targets))


def wrench(m: ThrusterModel, forces) -> tuple[float, ...]:
    """The body wrench B f the thrusters exert."""
    return tuple(sum(b * f for b, f in zip(row, forces)) for row in m.B)  # type: ignore[return-value]
