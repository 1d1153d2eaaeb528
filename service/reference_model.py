"""The daemon's reference model: a goal pose in, a smooth (eta*, eta*', eta*'') out.

Fossen's third-order reference filter (Handbook of Marine Craft Hydrodynamics and Motion
Control, 2011, sec. 10.2.1): a first-order low-pass in cascade with a mass-spring-damper,
per DOF in the earth frame,

    eta_d''' + (2 zeta + 1) w eta_d'' + (2 zeta + 1) w^2 eta_d' + w^3 eta_d = w^3 r

with the velocity and acceleration saturated: horizontal speed sqrt(N'^2 + E'^2) <= v_max,
|N''|, |E''| <= a_max, |psi'| <= r_max, |psi''| <= r_acc_max, and in 4 DOF (eta = [N, E, D, psi])
|D'| <= heave_v_max, |D''| <= heave_a_max. The heading (always last) is taken the short way
round. Integrated once per control tick (semi-implicit Euler). Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.law import wrap_angle

Vec3 = tuple[float, ...]  # one entry per DOF: [N, E, psi] or [N, E, D, psi]
ZERO: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RefModelParams:
    omega: float  # rad/s, natural frequency of the filter
    zeta: float  # relative damping (1: critically damped)
    v_max: float  # m/s, horizontal speed limit
    a_max: float  # m/s^2, per horizontal axis
    r_max: float  # rad/s, yaw-rate limit
    r_acc_max: float  # rad/s^2
    heave_v_max: float | None = None  # m/s, |D'| (4 DOF only)
    heave_a_max: float | None = None  # m/s^2, |D''| (4 DOF only)


@dataclass(frozen=True)
class RefState:
    pos: Vec3  # eta*
    vel: Vec3  # eta*'
    acc: Vec3  # eta*''

    @staticmethod
    def at_rest(eta: Vec3) -> "RefState":
        zero = (0.0,) * len(eta)
        return RefState(tuple(eta), zero, zero)


def _clamp(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)


def step(state: RefState, goal: Vec3, p: RefModelParams, dt: float, speed_cap: float | None = None,
         scale: float = 1.0) -> RefState:
    """Advance the reference one tick of `dt` towards `goal`; `speed_cap` lowers v_max.

    scale in [0, 1] scales the speed limits (v_max, r_max, heave_v_max; not the accelerations): the anti-windup's
    governor slows the reference while the thrusters saturate (service/core.py). A speed above the lowered limit comes
    down at the acceleration limit, never in a step; the unscaled limits hold at every tick.
    """
    w = p.omega
    k1 = (2.0 * p.zeta + 1.0) * w
    k2 = (2.0 * p.zeta + 1.0) * w * w
    k3 = w * w * w
    x, v, a = state.pos, state.vel, state.acc
    n = len(x)
    y = n - 1  # heading is last
    target = list(goal)
    target[y] = x[y] + wrap_angle(goal[y] - x[y])  # heading: the short way round
    a_lim = [p.a_max, p.a_max, p.r_acc_max] if n == 3 else [p.a_max, p.a_max, p.heave_a_max, p.r_acc_max]
    new_a = [0.0] * n
    new_v = [0.0] * n
    for i in range(n):
        jerk = k3 * (target[i] - x[i]) - k2 * v[i] - k1 * a[i]
        new_a[i] = _clamp(a[i] + dt * jerk, a_lim[i])
        new_v[i] = v[i] + dt * new_a[i]
    v_max = p.v_max if speed_cap is None else min(p.v_max, speed_cap)
    limits = [(y, p.r_max, p.r_acc_max)] if n == 3 else [(2, p.heave_v_max, p.heave_a_max), (y, p.r_max, p.r_acc_max)]
    if scale < 1.0 and dt > 0.0:  # the governor's lower limits: approached at the acceleration limits
        speed = math.hypot(new_v[0], new_v[1])
        if speed > v_max * scale:
            k = v_max * scale / speed
            for i in (0, 1):
                new_v[i] = v[i] + _clamp(new_v[i] * k - v[i], p.a_max * dt)
                new_a[i] = (new_v[i] - v[i]) / dt
        for i, v_lim, a_lim_i in limits:
            if abs(new_v[i]) > v_lim * scale:
                new_v[i] = v[i] + _clamp(math.copysign(v_lim * scale, new_v[i]) - v[i], a_lim_i * dt)
                new_a[i] = (new_v[i] - v[i]) / dt
    speed = math.hypot(new_v[0], new_v[1])
    if speed > v_max:  # the limits themselves (the envelope's, at most): never exceeded
        k = v_max / speed
        for i in (0, 1):
            # at the limit, stop accelerating further along the velocity
            new_a[i] = (new_v[i] * k - v[i]) / dt if dt > 0 else 0.0
            new_a[i] = _clamp(new_a[i], p.a_max)
            new_v[i] *= k
    for i, v_lim, a_lim_i in limits:
        if abs(new_v[i]) > v_lim:
            lim = math.copysign(v_lim, new_v[i])
            new_a[i] = _clamp((lim - v[i]) / dt, a_lim_i) if dt > 0 else 0.0
            new_v[i] = lim
    new_x = tuple([xi + dt * vi for xi, vi in zip(x, new_v)])
    return RefState(new_x, tuple(new_v), tuple(new_a))
