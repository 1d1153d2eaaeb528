"""The operating envelope: where and how fast the vehicle may be asked to go. Pure.

Two jobs, both from the `[envelope]` section of the daemon's config:
- `refusal(setpoint, env)`: the reason a setpoint is outside the envelope, or None. The
  daemon refuses such a setpoint whole (it changes nothing) and says why on the bus.
  Goals and path waypoints must lie within `radius_m` of `home` and their speed cap
  within `v_max`; an external reference sample must also keep its velocity,
  yaw rate and accelerations within the limits.
- `limit(ref, env)`: the reference handed to the law, with its velocity and acceleration
  clipped into the envelope. The reference model's own limits are validated to be within
  the envelope at start-up, so this only acts on an extrapolated external sample or on the
  measured motion the reference is set to while saturated. Positions are not clipped:
  holding the pose the vehicle is at is always allowed, wherever it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.bus import Goal, Path, ReferenceSample
from service.reference_model import RefState


@dataclass(frozen=True)
class Envelope:
    home: tuple[float, float]  # N, E (m), earth frame
    radius_m: float  # goals farther than this from home are refused
    v_max: float  # m/s, horizontal speed
    a_max: float  # m/s^2, per horizontal axis
    r_max: float  # rad/s, yaw rate
    r_acc_max: float  # rad/s^2


def _outside(n: float, e: float, env: Envelope) -> str | None:
    d = math.hypot(n - env.home[0], e - env.home[1])
    if d > env.radius_m:
        return f"({n:g}, {e:g}) is {d:.1f} m from home ({env.home[0]:g}, {env.home[1]:g}), limit {env.radius_m:g} m"
    return None


def refusal(sp: Goal | Path | ReferenceSample, env: Envelope) -> str | None:
    """Why `sp` is outside the envelope ("outside the envelope: ..."), or None if it is inside."""
    why = None
    if isinstance(sp, Goal):
        why = _outside(sp.eta[0], sp.eta[1], env)
        if why is None and sp.speed is not None and sp.speed > env.v_max:
            why = f"speed {sp.speed:g} m/s above {env.v_max:g} m/s"
    elif isinstance(sp, Path):
        for i, (_, n, e, _) in enumerate(sp.points):
            why = _outside(n, e, env)
            if why is not None:
                why = f"waypoint {i + 1}: {why}"
                break
        if why is None and sp.speed is not None and sp.speed > env.v_max:
            why = f"speed {sp.speed:g} m/s above {env.v_max:g} m/s"
    else:
        (n, e, _), (vn, ve, r), (an, ae, rd) = sp.eta, sp.eta_dot, sp.eta_ddot
        speed = math.hypot(vn, ve)
        why = _outside(n, e, env)
        if why is None and speed > env.v_max:
            why = f"speed {speed:g} m/s above {env.v_max:g} m/s"
        elif why is None and abs(r) > env.r_max:
            why = f"yaw rate {math.degrees(r):g} deg/s beyond {math.degrees(env.r_max):g} deg/s"
        elif why is None and max(abs(an), abs(ae)) > env.a_max:
            why = f"acceleration {max(abs(an), abs(ae)):g} m/s^2 beyond {env.a_max:g} m/s^2"
        elif why is None and abs(rd) > env.r_acc_max:
            why = f"yaw acceleration {math.degrees(rd):g} deg/s^2 beyond {math.degrees(env.r_acc_max):g} deg/s^2"
    return None if why is None else f"outside the envelope: {why}"


def _clip(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)


def limit(ref: RefState, env: Envelope) -> RefState:
    """`ref` with horizontal speed <= v_max, |yaw rate| <= r_max and accelerations within limits."""
    (vn, ve, r), (an, ae, rd) = ref.vel, ref.acc
    speed = math.hypot(vn, ve)
    inside = (speed <= env.v_max and -env.r_max <= r <= env.r_max and -env.a_max <= an <= env.a_max
              and -env.a_max <= ae <= env.a_max and -env.r_acc_max <= rd <= env.r_acc_max)
    if inside:  # the usual case: no new tuples
        return ref
    k = env.v_max / speed if speed > env.v_max else 1.0
    return RefState(ref.pos, (vn * k, ve * k, _clip(r, env.r_max)),
                    (_clip(an, env.a_max), _clip(ae, env.a_max), _clip(rd, env.r_acc_max)))
