"""The plant's actuators: commands -> per-thruster forces with first-order lag and limits.

Independent of the controller's allocation (service/allocation.py): a wrench command is
spread over the thrusters here with the plant's own least-squares solve. Pure functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.config import Thruster


@dataclass(frozen=True)
class ThrusterModel:
    B: tuple[tuple[float, ...], ...]  # 3 x n: body wrench of unit thrust per thruster
    spread: tuple[tuple[float, float, float], ...]  # n x 3: least-squares inverse of B
    f_max: tuple[float, ...]
    f_min: tuple[float, ...]  # negative
    tau_s: float  # first-order time constant of each thruster


def thruster_model(thrusters: tuple[Thruster, ...], tau_s: float) -> ThrusterModel:
    cols = [(math.cos(t.angle), math.sin(t.angle), t.x * math.sin(t.angle) - t.y * math.cos(t.angle)) for t in thrusters]
    B = np.array(cols).T
    spread, *_ = np.linalg.lstsq(B, np.eye(3), rcond=None)  # n x 3
    return ThrusterModel(
        B=tuple(tuple(float(x) for x in row) for row in B),
        spread=tuple(tuple(float(x) for x in row) for row in spread),
        f_max=tuple(t.max_forward_n for t in thrusters),
        f_min=tuple(-t.max_reverse_n for t in thrusters),
        tau_s=tau_s,
    )


def targets_from_wrench(m: ThrusterModel, tau) -> tuple[float, ...]:
    """Per-thruster force targets (N) for a body wrench, each clipped to its limits."""
    out = []
    for row, hi, lo in zip(m.spread, m.f_max, m.f_min):
        f = row[0] * tau[0] + row[1] * tau[1] + row[2] * tau[2]
        out.append(min(hi, max(lo, f)))
    return tuple(out)


def targets_from_normalised(m: ThrusterModel, u) -> tuple[float, ...]:
    """Per-thruster force targets (N) for normalised commands in [-1, 1]."""
    return tuple((min(1.0, x) * hi if x >= 0.0 else max(-1.0, x) * -lo) for x, hi, lo in zip(u, m.f_max, m.f_min))


SETTLED_N = 1e-6


def lag(m: ThrusterModel, forces, targets, dt: float) -> tuple[float, ...]:
    """One step of the first-order lag f' = (target - f) / tau_s (exact for a held target)."""
    a = 1.0 - math.exp(-dt / m.tau_s) if m.tau_s > 0.0 else 1.0
    # within 1 uN of the target it is the target: a decay to zero ends at zero, not in denormals
    return tuple(t if abs(t - f) * (1.0 - a) < SETTLED_N else f + a * (t - f) for f, t in zip(forces, targets))


def wrench(m: ThrusterModel, forces) -> tuple[float, float, float]:
    """The body wrench B f the thrusters exert."""
    return tuple(sum(b * f for b, f in zip(row, forces)) for row in m.B)  # type: ignore[return-value]
