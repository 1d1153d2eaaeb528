"""The MAVLink mapping: a body wrench to ArduSub RC channel PWM (pilot input), and back.

ArduSub (MANUAL mode) reads RC channels 1-8 as pitch, roll, throttle, yaw, forward,
lateral, camera pan, camera tilt (1500 us neutral, +-400 us full). Each stick becomes a
normalised input in [-1, 1] (`ArduSub/mode_manual.cpp`: `norm_input()`), the frame's
mixing turns the inputs into one output per motor (`AP_Motors6DOF::setup_motors` factors,
`output_armed_stabilizing_vectored`: o_i = clamp(sum_j F_ij s_j, -1, 1)), the motor PWM is
1500 + 400 o_i (`calc_thrust_to_pwm`), and the thruster's thrust is quadratic in it with a
dead zone (the T200's curve; ArduPilot's `SIM_Submarine.cpp` as of 2025 models it as
k o |o|, zero for 1475 < pwm < 1525):

    T_i(o) = k+_i o^2 (o > dz),  -k-_i o^2 (o < -dz),  0 otherwise,   dz = 25/400

so the wrench the sticks deliver is  tau(s) = A T(F s),  A the thrust configuration of
the motors (wrench per newton along each motor's positive direction). This module
inverts that map exactly where it can: the thrusts must be the minimum-norm allocation
plus some null-space part, t = A^+ tau + N c, and the motor outputs o = T^-1(t) must lie
in the range of the mixing F, which fixes c (one monotone scalar equation for the
four-thruster vectored frame). Then s = F^+ o. Below the dead zone T^-1 is taken linear
(o = t / (k dz)): demands smaller than k dz^2 (0.4 % of full thrust) are not delivered,
as on the vehicle. Generic over DOF: each row of `channels` / columns of F is one DOF, so
heave is one more. The vectored_6dof frame normalises its horizontal outputs by the
largest instead of clamping them: the same for every command made here, which never asks
for an output beyond full. Pure.

Heave (4-DOF vehicles, the vectored_6dof frame): RC channel 3 is ArduSub's throttle. MANUAL
sets the motors' throttle to (norm_input + 1) / 2 and the mixer takes 2 (throttle - 0.5),
so the heave stick is norm_input(RC3), up positive; `output_armed_stabilizing_vectored_6dof`
gives each vertical motor roll, pitch and throttle times its factors (throttle -1 on motors
5-8), scaled by the largest when beyond 1. phtrack commands no roll or pitch (the vehicle is
assumed level), so the four vertical outputs are -throttle each, and their thrusts, down
positive, sum to the heave force through the same quadratic curve and dead zone. The two
blocks (motors 1-4: surge, sway, yaw; 5-8: heave) are independent, and the inverse above
handles both at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.rc_channels import CHANNELS, DOF_CHANNEL, NEUTRAL, PWM_MAX, PWM_MIN, STICK_US  # noqa: F401 (re-exported)

# ArduSub's mixing factors per frame (AP_Motors6DOF::setup_motors): the horizontal motors 1-4 as (motor number,
# {DOF: factor}), DOFs named as phtrack's (surge = forward, sway = lateral, yaw); then the vertical motors' throttle
# factor (5-6 on the vectored frame, 5-8 on vectored_6dof, the BlueROV2 Heavy). Throttle is ArduSub's heave input,
# positive UP; a vertical motor's positive output pushes DOWN (SIM_Submarine: linear z = -throttle factor), which is
# phtrack's positive heave, so its column of A is +1 in heave and its mixing factor -1.
HORIZONTAL = ((1, {"yaw": 1.0, "surge": -1.0, "sway": 1.0}), (2, {"yaw": -1.0, "surge": -1.0, "sway": -1.0}),
              (3, {"yaw": -1.0, "surge": 1.0, "sway": 1.0}), (4, {"yaw": 1.0, "surge": 1.0, "sway": -1.0}))
FRAMES = {"vectored": HORIZONTAL, "vectored_6dof": HORIZONTAL}  # the same four horizontal motors
VERTICAL_THROTTLE = {"vectored": (-1.0, -1.0), "vectored_6dof": (-1.0, -1.0, -1.0, -1.0)}
# 0-based RC channel of each DOF (service.rc_channels): surge -> 5 (forward), sway -> 6 (lateral), heave -> 3
# (throttle), yaw -> 4
DOF_3 = ("surge", "sway", "yaw")
DOF_4 = ("surge", "sway", "heave", "yaw")
DOFS = DOF_3


@dataclass(frozen=True)
class RcMap:
    """The stick -> wrench chain of one ArduSub vehicle, and what its inverse needs."""

    dofs: tuple[str, ...]  # DOF of each column (the wrench's order)
    channels: tuple[int, ...]  # 0-based RC channel per DOF
    F: tuple[tuple[float, ...], ...]  # m x n mixing: motor output per unit stick
    A: tuple[tuple[float, ...], ...]  # n x m: wrench per newton of thrust along each motor's positive output
    k_pos: tuple[float, ...]  # N at output +1, per motor
    k_neg: tuple[float, ...]  # N (magnitude) at output -1, per motor
    dead_zone: float  # motor output below which there is no thrust (25 us / 400 us)
    reverse: tuple[bool, ...]  # flip a channel's sign
    # precomputed for the inverse
    A_pinv: tuple[tuple[float, ...], ...]  # m x n
    N: tuple[tuple[float, ...], ...]  # m x (m - n): null space of A
    P: tuple[tuple[float, ...], ...]  # (m - n) x m: left null space of F (o in range F <=> P o = 0)
    F_pinv: tuple[tuple[float, ...], ...]  # n x m


def make_rc_map(thrusters, frame: str = "vectored", motor_dead_zone_us: float = 25.0, thrust_scale: float = 1.0,
                reverse: tuple[bool, ...] | None = None, dof: tuple[str, ...] | None = None) -> RcMap:
    """The map for a vehicle's thrusters (service.config.Thruster, in ArduSub's motor order) and frame.

    dof: the vehicle's DOF (service.config DOF_3 or DOF_4); None: DOF_4 when it has vertical thrusters, else DOF_3.
    reverse: one flag per DOF, in that order (None: none reversed).
    Each horizontal motor's positive ArduSub output pushes along its (forward, lateral) factors; the vehicle file gives
    the thruster's direction for phtrack's positive command, and its forward/reverse limits become k+ / k- accordingly.
    A 4-DOF vehicle lists its vertical thrusters after the four horizontal ones, in ArduSub's motor order (5-8 for
    vectored_6dof); a vertical thruster's positive force (down) is ArduSub's positive output. thrust_scale scales every
    limit (a thrust curve identified on the vehicle).
    """
    if frame not in FRAMES:
        raise ValueError(f"unknown ArduSub frame {frame!r}: one of {', '.join(FRAMES)}")
    thrusters = tuple(thrusters)
    vertical = [t for t in thrusters if getattr(t, "vertical", False)]
    horizontal = [t for t in thrusters if not getattr(t, "vertical", False)]
    dofs = tuple(dof) if dof is not None else (DOF_4 if vertical else DOF_3)
    if dofs not in (DOF_3, DOF_4):
        raise ValueError(f"DOF must be {DOF_3} or {DOF_4}, got {dofs}")
    reverse = tuple(reverse) if reverse is not None else (False,) * len(dofs)
    if len(reverse) != len(dofs):
        raise ValueError(f"reverse has {len(reverse)} entries; the vehicle has {len(dofs)} DOF ({', '.join(dofs)})")
    motors = FRAMES[frame]
    if len(horizontal) < len(motors) or any(getattr(t, "vertical", False) for t in thrusters[:len(motors)]):
        raise ValueError(f"the {frame} frame has {len(motors)} horizontal motors (listed first); the vehicle lists "
                         f"{len(horizontal)} horizontal thrusters")
    heave = "heave" in dofs
    if heave and frame == "vectored":
        raise ValueError("heave through the vectored frame is not inverted: its forward/vertical coupling limit "
                         "(MOT_FV_CPLNG_K) makes surge depend on throttle; use the vectored_6dof frame (BlueROV2 Heavy)")
    if heave and len(vertical) != len(VERTICAL_THROTTLE[frame]):
        raise ValueError(f"the {frame} frame has {len(VERTICAL_THROTTLE[frame])} vertical motors; the vehicle lists "
                         f"{len(vertical)} vertical thrusters")
    if vertical and not heave:
        raise ValueError("vertical thrusters on a 3-DOF vehicle")
    F_rows, A_cols, k_pos, k_neg = [], [], [], []
    for (_, fac), t in zip(motors, thrusters):
        c, s = math.cos(t.angle), math.sin(t.angle)
        sign = 1.0 if c * fac["surge"] + s * fac["sway"] > 0.0 else -1.0  # ArduSub's positive vs the file's
        col = {"surge": sign * c, "sway": sign * s, "heave": 0.0, "yaw": sign * (t.x * s - t.y * c)}
        A_cols.append([col[d] for d in dofs])
        F_rows.append([fac.get(d, 0.0) for d in dofs])
        hi, lo = (t.max_forward_n, t.max_reverse_n) if sign > 0 else (t.max_reverse_n, t.max_forward_n)
        k_pos.append(hi * thrust_scale)
        k_neg.append(lo * thrust_scale)
    if heave:
        for ft, t in zip(VERTICAL_THROTTLE[frame], vertical):  # level vehicle: roll and pitch inputs neutral
            A_cols.append([1.0 if d == "heave" else 0.0 for d in dofs])
            F_rows.append([ft if d == "heave" else 0.0 for d in dofs])
            k_pos.append(t.max_forward_n * thrust_scale)  # positive output: down, the file's positive direction
            k_neg.append(t.max_reverse_n * thrust_scale)
    F = np.array(F_rows)
    A = np.array(A_cols).T
    if np.linalg.matrix_rank(A) < len(dofs) or np.linalg.matrix_rank(F) < len(dofs):
        raise ValueError(f"the motors cannot produce every {'/'.join(dofs)} wrench")
    _, _, vt = np.linalg.svd(A)
    N = vt[len(dofs):].T  # m x (m - n)
    u, _, _ = np.linalg.svd(F)
    P = u[:, len(dofs):].T  # (m - n) x m
    t2 = lambda a: tuple(tuple(float(x) for x in row) for row in a)  # noqa: E731
    return RcMap(dofs=dofs, channels=tuple(DOF_CHANNEL[d] for d in dofs), F=t2(F), A=t2(A), k_pos=tuple(k_pos),
                 k_neg=tuple(k_neg), dead_zone=motor_dead_zone_us / STICK_US, reverse=tuple(reverse),
                 A_pinv=t2(np.linalg.pinv(A)), N=t2(N), P=t2(P), F_pinv=t2(np.linalg.pinv(F)))


# ----------------------------------------------------------------------------- forward


def motor_outputs(sticks, m: RcMap) -> tuple[float, ...]:
    """o = clamp(F s, -1, 1): ArduSub's vectored mixing (output_armed_stabilizing_vectored)."""
    return tuple(max(-1.0, min(1.0, sum(f * s for f, s in zip(row, sticks)))) for row in m.F)


def thrust(o: float, k_pos: float, k_neg: float, dead_zone: float) -> float:
    """A motor's thrust (N) at output o in [-1, 1]: quadratic, zero inside the dead zone."""
    if o > dead_zone:  # SIM_Submarine: no thrust at the dead zone's ends either
        return k_pos * o * o
    if o < -dead_zone:
        return -k_neg * o * o
    return 0.0


def wrench_from_sticks(sticks, m: RcMap) -> tuple[float, ...]:
    """The body wrench (N, N, (N,) N m; heave down positive) that ArduSub delivers for normalised sticks in [-1, 1]
    (one per DOF, in m.dofs order; the heave stick is ArduSub's throttle, up positive)."""
    t = [thrust(o, kp, kn, m.dead_zone) for o, kp, kn in zip(motor_outputs(sticks, m), m.k_pos, m.k_neg)]
    return tuple(sum(a * x for a, x in zip(row, t)) for row in m.A)


def sticks_from_pwm(pwm8, m: RcMap) -> tuple[float, ...]:
    """Normalised sticks from RC channel PWM (what ArduSub's norm_input gives)."""
    out = []
    for ch, rev in zip(m.channels, m.reverse):
        s = max(-1.0, min(1.0, (pwm8[ch] - NEUTRAL) / STICK_US))
        out.append(-s if rev else s)
    return tuple(out)


# ----------------------------------------------------------------------------- inverse


def _t_inv(t: float, kp: float, kn: float, dz: float) -> tuple[float, float]:
    """(o, do/dt): the motor output for thrust t, continuous and increasing (linear inside the dead zone)."""
    if t >= kp * dz * dz:
        o = math.sqrt(t / kp)
        return o, 0.5 / (kp * o)
    if t <= -kn * dz * dz:
        o = -math.sqrt(-t / kn)
        return o, -0.5 / (kn * o)
    k = kp if t >= 0.0 else kn
    return t / (k * dz), 1.0 / (k * dz)


def _solve(J, r) -> list[float]:
    """J x = r for a small square J (Gaussian elimination, partial pivoting): numpy costs more than the work here."""
    n = len(r)
    a = [list(row) + [ri] for row, ri in zip(J, r)]
    for i in range(n):
        p = max(range(i, n), key=lambda j: abs(a[j][i]))
        a[i], a[p] = a[p], a[i]
        if a[i][i] == 0.0:
            raise np.linalg.LinAlgError("singular Newton step")
        for j in range(i + 1, n):
            f = a[j][i] / a[i][i]
            if f:
                for c in range(i, n + 1):
                    a[j][c] -= f * a[i][c]
    x = [0.0] * n
    for i in reversed(range(n)):
        x[i] = (a[i][n] - sum(a[i][c] * x[c] for c in range(i + 1, n))) / a[i][i]
    return x


def _outputs_for(tau, m: RcMap, iterations: int = 30) -> list[float]:
    """Motor outputs o in range(F) whose thrusts deliver tau (|o| may exceed 1: not reachable)."""
    t0 = [sum(a * x for a, x in zip(row, tau)) for row in m.A_pinv]
    k = len(m.N[0]) if m.N and m.N[0] else 0
    c = [0.0] * k
    for _ in range(iterations if k else 0):
        od = [_t_inv(base + sum(nij * cj for nij, cj in zip(ni, c)), kp, kn, m.dead_zone)
              for base, ni, kp, kn in zip(t0, m.N, m.k_pos, m.k_neg)]
        r = [sum(p * o for p, (o, _) in zip(row, od)) for row in m.P]  # P o: zero when o is in range(F)
        if max(abs(x) for x in r) < 1e-12:
            break
        # Newton on c: dr/dc = P diag(do/dt) N
        J = [[sum(pa * d * ni[b] for pa, (_, d), ni in zip(row, od, m.N)) for b in range(k)] for row in m.P]
        step = [r[0] / J[0][0]] if k == 1 else _solve(J, r)
        c = [cj - sj for cj, sj in zip(c, step)]
    return [_t_inv(base + sum(nij * cj for nij, cj in zip(ni, c)), kp, kn, m.dead_zone)[0]
            for base, ni, kp, kn in zip(t0, m.N, m.k_pos, m.k_neg)]


def reachable_fraction(tau, m: RcMap, outputs=None) -> float:
    """The largest s in [0, 1] such that s tau is delivered without a motor output beyond +-1.

    Outside the dead zone the motor outputs scale with sqrt(s) (the curve is quadratic and
    the null-space part scales with the thrusts), so s = 1 / max|o|^2 directly; the dead
    zone's linear piece breaks that only near zero, where a short bisection settles it.
    """
    o = outputs if outputs is not None else _outputs_for(tau, m)
    peak = max(abs(x) for x in o)
    if peak <= 1.0:
        return 1.0
    k = 1.0 / (peak * peak)
    if max(abs(x) for x in _outputs_for([k * x for x in tau], m)) <= 1.0 + 1e-9:
        return k
    lo, hi = 0.0, k
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        if max(abs(x) for x in _outputs_for([mid * x for x in tau], m)) <= 1.0:
            lo = mid
        else:
            hi = mid
    return lo


def sticks_for_wrench(tau, m: RcMap) -> tuple[float, ...]:
    """Normalised sticks in [-1, 1] whose delivered wrench is tau (exact where it is reachable)."""
    return _sticks(_outputs_for(tau, m), m)


def _sticks(o, m: RcMap) -> tuple[float, ...]:
    """s = F^+ o (exact: o lies in the mixing's range), within [-1, 1]; non-finite -> 0."""
    s = [sum(f * x for f, x in zip(row, o)) for row in m.F_pinv]
    return tuple(max(-1.0, min(1.0, v)) if math.isfinite(v) else 0.0 for v in s)


def _pwm(sticks, m: RcMap) -> tuple[int, ...]:
    pwm = [NEUTRAL] * CHANNELS
    for s, ch, rev in zip(sticks, m.channels, m.reverse):
        pwm[ch] = min(PWM_MAX, max(PWM_MIN, int(round(NEUTRAL + (-s if rev else s) * STICK_US))))
    return tuple(pwm)


def wrench_to_pwm(tau, m: RcMap) -> tuple[int, ...]:
    """RC channels 1-8 (us) for the body wrench tau; non-finite input gives neutral."""
    if not all(math.isfinite(x) for x in tau):
        return neutral()
    return _pwm(sticks_for_wrench(tau, m), m)


def map_wrench(tau, m: RcMap) -> tuple[tuple[int, ...], float]:
    """(RC channels 1-8, fraction of tau delivered): tau scaled down along its direction when
    ArduSub's motors cannot give all of it (a motor output beyond +-1)."""
    if not all(math.isfinite(x) for x in tau):
        return neutral(), 0.0
    o = _outputs_for(tau, m)
    k = 1.0
    if max(abs(x) for x in o) > 1.0:
        k = reachable_fraction(tau, m, o)
        o = _outputs_for([k * x for x in tau], m)
    return _pwm(_sticks(o, m), m), k


def neutral() -> tuple[int, ...]:
    return (NEUTRAL,) * CHANNELS
