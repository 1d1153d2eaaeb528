"""One controller tick, as a pure function: (state, inputs, config) -> (state, output).

The daemon's loop (service/loop.py) calls `tick` once per period with the newest inputs and
publishes what comes out; `phtrack paper`-style in-process runs and the tests call it
directly. `tick` runs these phases, in order (each a function below):
1. `_monitor`: the inputs' health (nav fresh, nav rate above the certified minimum, overruns);
2. `_requests`: the operator's arm, disarm and hold through the mode table (service/modes.py);
3. `_supervise`: the watchdog's events (nav lost or slow, overruns, the vehicle not ours ->
   FAILSAFE; all well again for recovery_s -> HOLD);
4. `_take_setpoint`: a new goal, path or external reference becomes what is tracked;
5. `_guidance`: a streamed reference gone stale -> HOLD, fresh again -> ACTIVE;
   `_operator`: without the shore, [operator] on_loss;
   `_runaway`: the runaway monitor, the last line of defence (too fast, going away from the goal, or saturated
   too long -> FAILSAFE "runaway: ...", latched until an operator's arm; [runaway]);
6. in ACTIVE/HOLD, `_track`:
   `_reference` (eqs 9-12's eta*, eta*', eta*'': the reference model towards the goal or the
   hold pose, or the newest external sample extrapolated to now; kept within the envelope),
   the law (service/law.py, eqs 19, 22-26), `_blend` (the bumpless transfer after a
   transition), `_deliver` (allocation with saturation, service/allocation.py, and RC PWM),
   `_antiwindup` ("freeze": z3 integrates (eq 23, forward Euler, as certified) only while the
   loop delivers what the law asks; it is frozen while saturated, while blending after a
   transition, and outside ACTIVE/HOLD. While saturated, a governor lowers the reference
   model's speed limits towards zero, so the reference slows down and waits on its way to
   the goal, and it is taken to the vehicle only where the vehicle is not moving away from
   the goal: a vehicle pushed off is taken up where it stops, one running away is braked,
   never followed);
   otherwise `_idle_output`: zero or FAILSAFE's held command, neutral RC sticks.
z3 on transitions: reset to zero on arming from STANDBY; kept (frozen) through FAILSAFE,
so the disturbance estimate is still there when the vehicle recovers into HOLD.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service import modes
from service.allocation import Allocation, Allocator, allocate
from service.bus import Goal, Nav, Path, ReferenceSample, VehicleState
from service.config import OperatorConfig, RunawayConfig, WatchdogConfig
from service.envelope import Envelope, limit
from service.law import LawParams, integrate_z3, tracking_law, wrap_angle
from service.rc_map import RcMap, make_rc_map, map_wrench, neutral
from service.reference_model import RefModelParams, RefState
from service.reference_model import step as ref_step
from service.watchdog import Freshness, OverrunMonitor

_isfinite = math.isfinite
_new, _setattr = object.__new__, object.__setattr__
Vec3 = tuple[float, ...]  # one entry per DOF (3: surge, sway, yaw; 4: surge, sway, heave, yaw)
ZERO: Vec3 = (0.0, 0.0, 0.0)
# a tick after a stall integrates the time the loop missed, up to this (the plant's own bound, plant_sim.process);
# a longer stall is lost time, and the watchdog's nav timeout and overrun limit see it
CATCH_UP_MAX_S = 0.1
# the reference model's longest step when it catches up: 10 ms is omega dt <= 0.015 at the configs' omega (<= 1.5 rad/s)
REF_STEP_MAX_S = 0.01


@dataclass(frozen=True)
class CoreConfig:
    dt: float  # control period, s
    law: LawParams  # swapped atomically between ticks by a params change
    allocator: Allocator
    refm: RefModelParams
    watchdog: WatchdogConfig
    antiwindup: str  # "freeze" | "none"
    condition_ticks: int  # saturated this many ticks in a row before the governor slows the reference
    rc: RcMap | None  # None: no RC output
    envelope: Envelope  # the reference handed to the law is kept within its limits
    min_nav_rate_hz: float  # the stability certificate's minimum; a slower nav stream -> FAILSAFE
    zero: Vec3 = ZERO  # n zeros, n the vehicle's DOF
    operator: OperatorConfig = OperatorConfig(0.0, "continue", 1.0)  # the daemon's is its file's; a hand-built one: not watched
    runaway: RunawayConfig | None = None  # the runaway monitor ([runaway]); None: not watched (a hand-built config)
    slow_down_s: float = 1.0  # s: saturated, the governor takes the reference's speed limits from full to zero in this
    integral_bleed: bool = False  # as the reference slows, z3's gain since it last rested shrinks with the model's drag
    speed_up_s: float = 2.0  # s: not saturated, it gives them back over this

    @property
    def n(self) -> int:
        return len(self.zero)


@dataclass(frozen=True)
class Inputs:
    now: float  # monotonic time of this tick
    nav: Nav | None  # newest accepted nav sample
    nav_fresh: Freshness
    setpoint: Goal | ReferenceSample | Path | None  # newest accepted setpoint
    setpoint_rx: float  # its monotonic arrival time
    guidance: Freshness  # of streamed reference samples
    requests: tuple[tuple[int, str], ...] = ()  # (request id, "arm" | "disarm" | "hold")
    overrun: bool = False  # this tick started after its deadline + one period
    nav_rate_hz: float | None = None  # measured nav rate (service.watchdog.RateWindow), None: not known yet
    vehicle: VehicleState | None = None  # the vehicle as the MAVLink bridge sees it; None: no bridge
    shore_gone_t: float | None = None  # monotonic time the shore's presence went (or the start, never seen); None: present
    periods: int = 1  # control periods since the last tick: 1 + the deadlines the loop skipped

    def __init__(self, now: float, nav: Nav | None, nav_fresh: Freshness, setpoint, setpoint_rx: float,
                 guidance: Freshness, requests: tuple[tuple[int, str], ...] = (), overrun: bool = False,
                 nav_rate_hz: float | None = None, vehicle: VehicleState | None = None, shore_gone_t: float | None = None,
                 periods: int = 1):
        # the generated frozen __init__ sets each of the twelve fields through object.__setattr__;
        # this one builds the same (still frozen) instance in one dict update, every tick
        self.__dict__.update(now=now, nav=nav, nav_fresh=nav_fresh, setpoint=setpoint, setpoint_rx=setpoint_rx,
                             guidance=guidance, requests=requests, overrun=overrun, nav_rate_hz=nav_rate_hz,
                             vehicle=vehicle, shore_gone_t=shore_gone_t, periods=periods)


@dataclass(frozen=True)
class CoreState:
    mode: str = modes.STANDBY
    reason: str = "started"
    z3: Vec3 = ZERO
    ref: RefState | None = None
    goal: Vec3 | None = None
    goal_speed: float | None = None
    source: str = "goal"  # "goal" (reference model) | "reference" (external samples)
    hold_after_guidance_loss: bool = False
    last_tau: Vec3 = ZERO  # the wrench delivered at the previous tick
    transfer_from: Vec3 = ZERO
    transfer_t0: float = -math.inf
    failsafe_t0: float = -math.inf
    failsafe_tau: Vec3 = ZERO
    overruns: OverrunMonitor = OverrunMonitor()
    saturated_run: int = 0  # consecutive saturated ticks
    conditioned_t: float = -math.inf  # the last tick the reference was conditioned (saturation)
    setpoint_id: tuple[str, int] | None = None  # (src, seq) of the last setpoint acted on
    path: tuple | None = None  # timed waypoints (t, N, E, psi) being followed
    path_t0: float = 0.0  # the tick time the path was accepted
    nav_slow_t: float = -math.inf  # the last tick the nav rate was below the certified minimum
    plan: RefState | None = None  # the goal's reference: the reference model's, never conditioned (status error)
    armed_t: float = -math.inf  # when the controller last armed (the vehicle's state may lag it)
    vehicle_fault: bool = False  # in FAILSAFE because of the vehicle (disarmed, other mode, other pilot)
    vehicle_latched: bool = False  # ... and only an explicit arm ends it (another pilot, a disarm not asked for)
    vehicle_bad_t: float = -math.inf  # the last tick the vehicle was not ours to command
    operator_lost: bool = False  # [operator] on_loss applied for this absence of the shore (once per absence)
    ref_scale: float = 1.0  # the governor: the reference's speed limits times this (1 free, 0 waiting), saturation lowers it
    saturated_t0: float = math.inf  # when the current run of saturated ticks began
    runaway: bool = False  # in FAILSAFE because the runaway monitor tripped: only an operator's arm ends it
    safe_action: str | None = None  # the runaway's [runaway] action while in that FAILSAFE (the bridge acts on it)
    away_t0: float = math.inf  # since when the vehicle has been away_m farther from the goal than its reference
    fast_t0: float = math.inf  # since when it has been faster than the runaway's speed limits
    swing: tuple = ()  # per DOF (N, E, (D,) yaw; earth frame): (direction -1/0/1, peak speed since it last reversed)
    reversals: tuple[float, ...] = ()  # times of the recent reversals of a DOF's velocity after a peak over the limit
    z3_rest: tuple[float, ...] | None = None  # K3 z3 when the reference last rested, earth frame (N, E rotated): the bleed's floor
    drag_prev: tuple[float, ...] = ()  # the model's drag magnitude per DOF at the reference's velocity, last tick


@dataclass(frozen=True)
class Output:
    tau_c: Vec3  # what the law demands (zero outside ACTIVE/HOLD)
    alloc: Allocation  # what is delivered: forces, u, tau, fraction, saturated
    pwm: tuple[int, ...] | None
    hdz: float
    ref: RefState | None  # the reference the law tracked (conditioned while saturated)
    plan: RefState | None  # the goal's reference (what status reports the error against)
    transitions: tuple[modes.Transition, ...]
    replies: tuple[tuple[int, bool, str], ...]  # (request id, accepted, reason)
    integrating: bool  # z3 integrated this tick

    def __init__(self, tau_c: Vec3, alloc: Allocation, pwm: tuple[int, ...] | None, hdz: float, ref: RefState | None,
                 plan: RefState | None, transitions: tuple[modes.Transition, ...], replies: tuple[tuple[int, bool, str], ...],
                 integrating: bool):
        # as Inputs': the generated frozen __init__ costs ~1 us (nine object.__setattr__); this builds the same instance
        d = self.__dict__
        d["tau_c"], d["alloc"], d["pwm"], d["hdz"], d["ref"], d["plan"] = tau_c, alloc, pwm, hdz, ref, plan
        d["transitions"], d["replies"], d["integrating"] = transitions, replies, integrating


def initial_state(cfg: CoreConfig) -> CoreState:
    """STANDBY, with the vehicle's number of DOF in every vector."""
    z = cfg.zero
    return CoreState(z3=z, last_tau=z, transfer_from=z, failsafe_tau=z)


def replace(obj, **changes):
    """dataclasses.replace for the frozen state, without its per-call introspection (~10x faster)."""
    d = obj.__dict__.copy()  # one copy of the state's ~25 fields, faster than inserting them one by one
    d.update(changes)
    new = _new(type(obj))
    _setattr(new, "__dict__", d)  # past the frozen __setattr__, as dataclasses' own __init__ does
    return new


def _measured(nav: Nav) -> RefState:
    """A reference state equal to the measured motion: eta, J(psi) nu, zero acceleration."""
    c, sn = math.cos(nav.eta[-1]), math.sin(nav.eta[-1])
    u, v = nav.nu[0], nav.nu[1]
    return RefState(nav.eta, (c * u - sn * v, sn * u + c * v, *nav.nu[2:]), (0.0,) * len(nav.nu))


def _replanned(nav: Nav, ref: RefState, goal, p: RefModelParams, scale: float) -> RefState:
    """The reference while the thrusters saturate: for each of the horizontal position, the depth and the heading, the
    vehicle's own (at rest but for its motion towards the goal, within the reference model's limits times the
    governor's scale) while the vehicle is not moving away from the goal in it; the reference model's otherwise.

    So a vehicle pushed off its goal is taken up where it is once it stops (no lurch back at full thrust), and a vehicle
    moving away from its goal, pushed or running away, is braked and never followed (issue 22: a reference put at the
    vehicle whatever its motion followed it 254 m past the goal)."""
    eta, nu = nav.eta, nav.nu
    psi = eta[-1]
    c, sn = math.cos(psi), math.sin(psi)
    vn, ve = c * nu[0] - sn * nu[1], sn * nu[0] + c * nu[1]
    dn, de = goal[0] - eta[0], goal[1] - eta[1]
    d = math.hypot(dn, de)
    towards = vn * dn + ve * de  # > 0: the horizontal motion goes towards the goal
    pos, vel, acc = list(ref.pos), list(ref.vel), list(ref.acc)
    if towards >= 0.0 or d < 1e-9:
        along = 0.0 if d < 1e-9 else min(towards / d, p.v_max * scale)
        pos[0], pos[1] = eta[0], eta[1]
        vel[0], vel[1] = (0.0, 0.0) if d < 1e-9 else (along * dn / d, along * de / d)
        acc[0] = acc[1] = 0.0
    e, r = wrap_angle(goal[-1] - psi), nu[-1]
    if r * e >= 0.0:
        lim = p.r_max * scale
        pos[-1], vel[-1], acc[-1] = psi, (max(-lim, min(lim, r)) if r * e > 0.0 else 0.0), 0.0
    if len(eta) == 4:
        w, ed = nu[2], goal[2] - eta[2]  # level vehicle: body heave rate = D'
        if w * ed >= 0.0:
            lim = p.heave_v_max * scale  # type: ignore[operator]
            pos[2], vel[2], acc[2] = eta[2], (max(-lim, min(lim, w)) if w * ed > 0.0 else 0.0), 0.0
    return RefState(tuple(pos), tuple(vel), tuple(acc))


def _vehicle_fault(s: CoreState, v: VehicleState | None, now: float, grace_s: float) -> str | None:
    """Why the vehicle behind a MAVLink bridge is not phtrack's to command (disarmed, in another
    mode, another pilot on the sticks, its heartbeat lost), or None. Just after arming, a
    report of disarmed or another mode is the vehicle's 1 Hz heartbeat not having told yet."""
    why = v.fault() if v is not None else None
    if why is not None and v.alive and not v.other_pilot and now - s.armed_t < grace_s:  # type: ignore[union-attr]
        return None
    return why


def pose_error(eta, ref) -> list[float]:
    """eta - ref, [N, E, (D,) psi], the heading (last) wrapped."""
    return [*(x - y for x, y in zip(eta[:-1], ref[:-1])), wrap_angle(eta[-1] - ref[-1])]


def _enter(state: CoreState, event: str, now: float, nav: Nav | None, transitions: list, why: str | None = None) -> CoreState:
    """Apply one event through the mode table; entry actions of the new mode. `why` replaces the table's reason."""
    step = modes.next_mode(state.mode, event)
    if step is None:
        return state
    new, reason = step
    reason = why or reason
    transitions.append(modes.Transition(state.mode, new, event, reason, now))
    # every transition starts the runaway monitor's clocks afresh: a run of saturated ticks (or a fast spell) before a
    # FAILSAFE must not count against the HOLD that recovers from it (a 12 s nav cut, saturated when it began, read
    # as "saturated for 3 s" at the recovery's first tick)
    s = replace(state, mode=new, reason=reason, transfer_from=state.last_tau, transfer_t0=now, saturated_run=0,
                saturated_t0=math.inf, fast_t0=math.inf, away_t0=math.inf, swing=(), reversals=())
    if new == modes.HOLD and nav is not None:
        pose = nav.eta
        # From ACTIVE the reference carries on smoothly; otherwise it starts at the measured
        # pose and velocity, so the law's errors start at zero (no jump), and the reference
        # model brings it back to rest at the pose held.
        ref = s.ref if (s.ref is not None and state.mode == modes.ACTIVE) else _measured(nav)
        s = replace(s, ref=ref, plan=ref, goal=pose, goal_speed=None, source="goal", path=None,
                    hold_after_guidance_loss=(event == "guidance_lost"), vehicle_fault=False, vehicle_latched=False,
                    runaway=False, safe_action=None, ref_scale=1.0)
        if state.mode == modes.STANDBY or event == "reset":  # a fresh start: after a runaway z3 is not trusted
            s = replace(s, z3=(0.0,) * len(state.z3))
        if event in ("arm", "rearm", "reset"):
            s = replace(s, armed_t=now)
    elif new == modes.STANDBY:
        s = replace(s, z3=(0.0,) * len(state.z3), ref=None, plan=None, goal=None, vehicle_fault=False, vehicle_latched=False,
                    runaway=False, safe_action=None)
    elif new == modes.FAILSAFE:
        s = replace(s, failsafe_t0=now, failsafe_tau=state.last_tau, vehicle_fault=(event == "vehicle"))
    return s


def _deliver(cfg: CoreConfig, demand) -> tuple[Allocation, tuple[int, ...] | None]:
    """The allocation within the thruster limits and, for an ArduSub vehicle, the RC PWM that
    delivers it; what ArduSub's mixing cannot give is cut along the wrench's direction and
    counts as saturation, like the thrusters' own limits."""
    alloc = allocate(cfg.allocator, demand)
    if cfg.rc is None:
        return alloc, None
    pwm, k = map_wrench(alloc.tau, cfg.rc)
    if k < 1.0:
        tau = tuple(k * x for x in alloc.tau)
        fraction = tuple(f * k if d != 0.0 else 1.0 for f, d in zip(alloc.fraction, demand))
        alloc = Allocation(tuple(k * f for f in alloc.forces), tuple(k * u for u in alloc.u), tau, fraction,  # type: ignore[arg-type]
                           tuple(f < 1.0 - 1e-12 for f in fraction))  # type: ignore[arg-type]
    return alloc, pwm


# ----------------------------------------------------------------------------- the tick, phase by phase
# Each phase is a module-level function called once from `tick`, in this order. Phases that can
# change the mode append to the tick's own `transitions` (and `replies`) lists: nothing outside
# the tick is written. Plain calls and tuples, no objects of their own: the tick is on the 1 kHz path.


def _monitor(state: CoreState, inp: Inputs, cfg: CoreConfig) -> tuple[CoreState, bool, bool]:
    """Inputs' health: nav fresh, nav rate above the certified minimum, the overrun run -> (state, nav_fresh, nav_ok)."""
    w, now = cfg.watchdog, inp.now
    nav_fresh = inp.nav is not None and inp.nav_fresh.fresh(now, w.nav_timeout_s)
    # one sample of slack: a stream at exactly the minimum can be counted one short at the window's edges
    nav_slow = inp.nav_rate_hz is not None and inp.nav_rate_hz + 1.0 / w.nav_rate_window_s < cfg.min_nav_rate_hz
    om = state.overruns
    # an on-time tick after on-time ticks leaves the monitor as it is (OverrunMonitor.tick would build an equal one)
    s = state if not inp.overrun and om.run == 0 else replace(state, overruns=om.tick(inp.overrun))
    if nav_slow:
        s = replace(s, nav_slow_t=now)
    return s, nav_fresh, nav_fresh and not nav_slow


def _requests(s: CoreState, inp: Inputs, cfg: CoreConfig, nav_fresh: bool, nav_ok: bool,
              transitions: list, replies: list) -> CoreState:
    """The operator's requests (arm, disarm, hold) through the mode table, each answered in `replies`."""
    now = inp.now
    for rid, cmd in inp.requests:
        if cmd == "arm" and s.mode == modes.STANDBY and not nav_ok:
            replies.append((rid, False, "refused: navigation is not fresh" if not nav_fresh else
                            f"refused: navigation at {inp.nav_rate_hz:.0f} Hz, below the certified {cfg.min_nav_rate_hz:g} Hz"))
            continue
        if cmd == "arm" and s.mode in modes.ARMED:
            replies.append((rid, True, f"already armed ({s.mode})"))
            continue
        if cmd == "hold" and s.mode not in modes.ARMED:
            replies.append((rid, False, f"refused: not armed ({s.mode})"))
            continue
        hard = inp.vehicle is not None and (not inp.vehicle.alive or inp.vehicle.other_pilot)  # not cured by arming
        if cmd == "arm" and s.mode == modes.FAILSAFE:
            if s.runaway and nav_ok and not hard:
                # the operator takes it back: HOLD where it is now, z3 from zero
                before = s.mode
                s = _enter(s, "reset", now, inp.nav, transitions)
                replies.append((rid, True, f"{before} -> {s.mode}"))
            elif s.vehicle_fault and nav_ok and not hard:
                # the bridge re-armed the vehicle before this request reached the tick; z3 was kept frozen
                before = s.mode
                s = _enter(s, "rearm", now, inp.nav, transitions)
                replies.append((rid, True, f"{before} -> {s.mode}"))
            else:
                replies.append((rid, False, f"refused: {inp.vehicle.fault()}" if hard else f"refused: in FAILSAFE ({s.reason})"))  # type: ignore[union-attr]
            continue
        if cmd == "arm" and s.mode == modes.STANDBY and hard:
            replies.append((rid, False, f"refused: {inp.vehicle.fault()}"))  # type: ignore[union-attr]
            continue
        before = s.mode
        s = _enter(s, cmd, now, inp.nav, transitions)
        replies.append((rid, True, f"{before} -> {s.mode}"))
    return s


def _supervise(s: CoreState, inp: Inputs, w: WatchdogConfig, nav_fresh: bool, nav_ok: bool, transitions: list) -> CoreState:
    """The watchdog's events: nav lost or slow, overruns, the vehicle not ours -> FAILSAFE; all well for recovery_s -> HOLD."""
    now = inp.now
    vfault = _vehicle_fault(s, inp.vehicle, now, w.vehicle_grace_s)  # after the requests: an arm starts the grace
    if vfault is not None:
        s = replace(s, vehicle_bad_t=now)
    if s.mode in modes.ARMED:
        if not nav_ok:
            s = _enter(s, "nav_lost" if not nav_fresh else "nav_slow", now, inp.nav, transitions)
        elif s.overruns.fault(w.overrun_limit):
            s = _enter(s, "overruns", now, inp.nav, transitions)
        elif vfault is not None:
            s = _enter(s, "vehicle", now, inp.nav, transitions, why=vfault)
            s = replace(s, vehicle_latched=inp.vehicle.latching())  # type: ignore[union-attr]
    elif s.mode == modes.FAILSAFE and nav_ok and s.overruns.run == 0 and not s.runaway and not s.vehicle_latched:
        nav_back = min(inp.nav_fresh.fresh_for(now, w.nav_timeout_s), now - s.nav_slow_t) >= w.recovery_s
        if vfault is None and nav_back and now - s.vehicle_bad_t >= w.recovery_s:
            s = _enter(s, "recovered", now, inp.nav, transitions)
        elif vfault is not None and nav_back and not s.vehicle_fault:
            # nav is back but the vehicle is not ours (e.g. disarmed by a reboot while nav was lost): the fault is now
            # the vehicle's, so an operator's arm re-arms it (the "rearm" path) instead of waiting for nav forever
            transitions.append(modes.Transition(s.mode, s.mode, "vehicle", vfault, now))
            s = replace(s, reason=vfault, vehicle_fault=True, vehicle_latched=inp.vehicle.latching())  # type: ignore[union-attr]
    return s


def _take_setpoint(s: CoreState, inp: Inputs, transitions: list) -> CoreState:
    """A setpoint not seen before: while armed it becomes the goal, the path or the external reference (HOLD -> ACTIVE)."""
    sp = inp.setpoint
    if sp is None or (sp.env.src, sp.env.seq) == s.setpoint_id:
        return s
    recovering = s.hold_after_guidance_loss and isinstance(sp, ReferenceSample)  # waits for recovery_s in _guidance
    if s.mode in modes.ARMED and not recovering:
        if s.mode == modes.HOLD:  # ACTIVE just takes the new setpoint: no transition, no blend
            s = _enter(s, "setpoint", inp.now, inp.nav, transitions)
        if isinstance(sp, Goal):
            s = replace(s, goal=sp.eta, goal_speed=sp.speed, source="goal", path=None, hold_after_guidance_loss=False)
        elif isinstance(sp, Path):
            s = replace(s, goal=sp.points[0][1:], goal_speed=sp.speed, source="goal", path=sp.points, path_t0=inp.now,
                        hold_after_guidance_loss=False)
        else:
            s = replace(s, source="reference", hold_after_guidance_loss=False)
    return replace(s, setpoint_id=(sp.env.src, sp.env.seq))  # seen: acted on, or dropped while not armed


def _guidance(s: CoreState, inp: Inputs, w: WatchdogConfig, transitions: list) -> CoreState:
    """Streamed guidance: stale while tracking it -> HOLD; fresh again for recovery_s -> ACTIVE on it."""
    now = inp.now
    if s.mode == modes.ACTIVE and s.source == "reference" and not inp.guidance.fresh(now, w.guidance_timeout_s):
        s = _enter(s, "guidance_lost", now, inp.nav, transitions)
    elif s.mode == modes.HOLD and s.hold_after_guidance_loss and isinstance(inp.setpoint, ReferenceSample):
        if inp.guidance.fresh_for(now, w.guidance_timeout_s) >= w.recovery_s:
            s = _enter(s, "guidance_recovered", now, inp.nav, transitions)
            s = replace(s, source="reference", hold_after_guidance_loss=False)
    return s


def _operator(s: CoreState, inp: Inputs, cfg: CoreConfig, transitions: list) -> CoreState:
    """Without the shore for [operator] timeout_s while armed: on_loss, once per absence (a new goal after it is obeyed).

    continue: nothing changes (goals and paths never go stale); hold: HOLD where it is; surface (4-DOF): a goal
    at the envelope's depth_min_m (the shallowest it commands) above where it is, heading kept."""
    op = cfg.operator
    if inp.shore_gone_t is None:
        return replace(s, operator_lost=False) if s.operator_lost else s
    if s.operator_lost or s.mode not in modes.ARMED or inp.now - inp.shore_gone_t < op.timeout_s:
        return s
    s = replace(s, operator_lost=True)
    if op.on_loss == "hold":
        return _enter(s, "operator_lost", inp.now, inp.nav, transitions)
    if op.on_loss == "surface" and inp.nav is not None:
        eta = inp.nav.eta
        s = _enter(s, "operator_surface", inp.now, inp.nav, transitions)
        # eta = (N, E, D, psi) on a 4-DOF vehicle (config: surface needs heave, and a 4-DOF envelope a depth band)
        return replace(s, goal=(eta[0], eta[1], cfg.envelope.depth_min_m or 0.0, eta[3]), goal_speed=None, source="goal", path=None,
                       hold_after_guidance_loss=False)
    return s


def _distance(eta, target) -> float:
    """The distance (m) between two poses' positions: N, E and, in 4 DOF, D (heading not counted)."""
    return math.sqrt(sum((a - b) * (a - b) for a, b in zip(eta[:-1], target[:-1])))


def _too_fast(nu, env: Envelope, f: float) -> str | None:
    """Why the measured motion is beyond the envelope's speed limits times f, or None."""
    speed = math.hypot(nu[0], nu[1])
    if speed > env.v_max * f:
        return f"speed {speed:.2f} m/s over {env.v_max * f:.2f} m/s"
    if len(nu) == 4 and abs(nu[2]) > env.heave_v_max * f:  # type: ignore[operator]
        return f"heave rate {abs(nu[2]):.2f} m/s over {env.heave_v_max * f:.2f} m/s"  # type: ignore[operator]
    if abs(nu[-1]) > env.r_max * f:
        return f"yaw rate {math.degrees(abs(nu[-1])):.1f} deg/s over {math.degrees(env.r_max * f):.1f} deg/s"
    return None


def _oscillation(s: CoreState, nav: Nav, env: Envelope, rc: RunawayConfig, now: float) -> tuple[tuple, tuple, str | None]:
    """Reversals of the vehicle's velocity in any DOF (earth N, E, (D,) yaw rate) after a peak above the envelope's
    limit times oscillation_fraction: (swing, reversals, why) -> why once oscillation_count of them fall within
    oscillation_window_s. A goto has none (it arrives without overshoot at that speed); a loop driven beyond its
    certificate (a vehicle with 4x the thrust the gains are for) chatters at about 1 Hz and has several a second."""
    eta, nu = nav.eta, nav.nu
    c, sn = math.cos(eta[-1]), math.sin(eta[-1])
    vel = (c * nu[0] - sn * nu[1], sn * nu[0] + c * nu[1], *nu[2:])
    lims = (env.v_max, env.v_max, env.r_max) if len(nu) == 3 else (env.v_max, env.v_max, env.heave_v_max, env.r_max)
    swing = s.swing or ((0, 0.0),) * len(vel)
    out, reversals, why = [], s.reversals, None
    for i, (v, lim, (sign, peak)) in enumerate(zip(vel, lims, swing)):
        lim = lim * rc.oscillation_fraction  # type: ignore[operator]
        now_sign = 1 if v > 0.25 * lim else (-1 if v < -0.25 * lim else 0)  # a band: noise is not a reversal
        if now_sign and now_sign != sign:
            if sign and peak >= lim:
                reversals = (*reversals, now)
            out.append((now_sign, abs(v)))
        else:
            out.append((sign, max(peak, abs(v))))
    if reversals and now - reversals[0] > rc.oscillation_window_s:
        reversals = tuple(t for t in reversals if now - t <= rc.oscillation_window_s)
    if len(reversals) >= rc.oscillation_count:
        why = f"runaway: oscillating, {len(reversals)} reversals in {now - reversals[0]:.1f} s"
    return tuple(out), reversals, why


CLOSING_M_S = 0.02  # m/s: a vehicle closing on its goal faster than this is not going away, however far behind it lags


def _closing_speed(nav: Nav, target, d: float) -> float:
    """How fast (m/s) the vehicle's measured motion closes the distance d to target (N, E, (D)); negative: opening."""
    if d < 1e-9:
        return 0.0
    eta, nu = nav.eta, nav.nu
    c, sn = math.cos(eta[-1]), math.sin(eta[-1])
    v = [c * nu[0] - sn * nu[1], sn * nu[0] + c * nu[1]] + ([nu[2]] if len(nu) == 4 else [])
    return sum(vi * (ti - xi) for vi, ti, xi in zip(v, target[:-1], eta[:-1])) / d


def _runaway(s: CoreState, inp: Inputs, cfg: CoreConfig, transitions: list) -> CoreState:
    """The runaway monitor ([runaway]): the last line of defence, whatever the model, the gains and the certificate.

    While ACTIVE or HOLD: faster than the envelope's limits times speed_factor for speed_s; or farther from the goal
    than the law's reference is by more than away_m (from the reference itself, when streamed) and not closing on
    it, for away_s (a fast reference leads a vehicle that follows it by more than that); or
    saturated without a break for saturated_s -> FAILSAFE "runaway: ...", latched until an operator's arm, with the
    [runaway] action as the safe output (status `safe_action`: the bridge sets ArduSub's ALT_HOLD or SURFACE for
    hold, surface). The reference never moves away from the goal but to take up a vehicle that has stopped going
    away (_replanned), and brakes when the vehicle does: a vehicle behind it in distance to the goal is going away
    (past the goal, pushed off, or circling it), not slowing down for a new goal.
    """
    rc, nav, now = cfg.runaway, inp.nav, inp.now
    if rc is None or nav is None or s.mode not in modes.ARMED:
        return s
    fast = _too_fast(nav.nu, cfg.envelope, rc.speed_factor)
    fast_t0 = (now if s.fast_t0 == math.inf else s.fast_t0) if fast else math.inf
    ref = s.ref.pos if s.ref is not None else nav.eta
    target = ref if s.source == "reference" else _goal_of(s, nav, cfg.envelope)
    d = _distance(nav.eta, target)
    behind = d if s.source == "reference" else d - _distance(ref, target)
    away = behind > rc.away_m and _closing_speed(nav, target, d) < CLOSING_M_S
    away_t0 = (now if s.away_t0 == math.inf else s.away_t0) if away else math.inf
    swing, reversals, oscillating = _oscillation(s, nav, cfg.envelope, rc, now)
    s = replace(s, fast_t0=fast_t0, away_t0=away_t0, swing=swing, reversals=reversals)
    why = oscillating
    if why is not None:
        pass
    elif fast and now - fast_t0 >= rc.speed_s:
        why = f"runaway: {fast} for {rc.speed_s:g} s"
    elif away and now - away_t0 >= rc.away_s:
        why = (f"runaway: {behind:.2f} m from the reference" if s.source == "reference" else
               f"runaway: {behind:.2f} m farther from the goal than the reference") + f" for {rc.away_s:g} s"
    elif rc.saturated_s > 0.0 and s.saturated_run > 0 and now - s.saturated_t0 >= rc.saturated_s:
        why = f"runaway: saturated for {rc.saturated_s:g} s without a break"
    if why is None:
        return s
    s = _enter(s, "runaway", now, nav, transitions, why=why)
    return replace(s, runaway=True, safe_action=rc.action, fast_t0=math.inf, away_t0=math.inf, swing=(), reversals=())


def _extrapolated(sp: ReferenceSample, age: float) -> RefState:
    """An external reference sample (eta*, eta*', eta*'' of eqs 9-12) carried `age` seconds on at constant eta*''."""
    a = max(0.0, age)
    return RefState(
        tuple(p + v * a + 0.5 * c * a * a for p, v, c in zip(sp.eta, sp.eta_dot, sp.eta_ddot)),  # type: ignore[arg-type]
        tuple(v + c * a for v, c in zip(sp.eta_dot, sp.eta_ddot)),  # type: ignore[arg-type]
        sp.eta_ddot,
    )


def _path_goal(s: CoreState, now: float) -> CoreState:
    """The state with the goal set to the path's waypoint whose time has come."""
    elapsed = now - s.path_t0
    goal = s.path[0][1:]  # type: ignore[index]
    for p in s.path:  # type: ignore[union-attr]
        if p[0] > elapsed + 1e-9:
            break
        goal = p[1:]
    return s if goal == s.goal else replace(s, goal=goal)


def _elapsed(inp: Inputs, cfg: CoreConfig) -> float:
    """The time this tick integrates the reference and z3 over: its periods (1 + the deadlines the loop skipped) x dt.

    The vehicle moved on while the loop stalled, so a reference that advanced one dt per tick would fall
    behind real time (and the vehicle, held at the reference, arrive late); up to CATCH_UP_MAX_S, as the plant.
    """
    return cfg.dt if inp.periods <= 1 else min(inp.periods * cfg.dt, max(cfg.dt, CATCH_UP_MAX_S))


def _ref_steps(state: RefState, goal: Vec3, cfg: CoreConfig, elapsed: float, speed_cap: float | None,
               scale: float = 1.0) -> RefState:
    """The reference model (eqs 9-12) over `elapsed`: one step of dt on time, steps of <= REF_STEP_MAX_S after a stall."""
    if elapsed <= REF_STEP_MAX_S:
        return ref_step(state, goal, cfg.refm, elapsed, speed_cap, scale)
    n = math.ceil(elapsed / REF_STEP_MAX_S)
    for _ in range(n):
        state = ref_step(state, goal, cfg.refm, elapsed / n, speed_cap, scale)
    return state


def _goal_of(s: CoreState, nav: Nav, env: Envelope):
    """The goal the reference heads for: the goal, or the vehicle's pose without one, its depth within the envelope's
    [depth_min_m, depth_max_m] (4 DOF). Setpoints outside are refused, but a hold where the vehicle is (arming at the
    surface, a hold after a failsafe) is not a setpoint: the limits hold the vehicle, not only its goals."""
    goal = s.goal or nav.eta
    if len(goal) == 4 and env.depth_min_m is not None and not env.depth_min_m <= goal[2] <= env.depth_max_m:  # type: ignore[operator]
        goal = (goal[0], goal[1], min(max(goal[2], env.depth_min_m), env.depth_max_m), goal[3])  # type: ignore[type-var]
    return goal


def _modelled(s: CoreState, nav: Nav, cfg: CoreConfig, elapsed: float) -> RefState:
    """The reference model over `elapsed` towards the goal (eta*, eta*', eta*'' of eqs 9-12), its speed limits
    lowered by the governor (s.ref_scale)."""
    return _ref_steps(s.ref or RefState.at_rest(nav.eta), _goal_of(s, nav, cfg.envelope), cfg, elapsed, s.goal_speed,
                      s.ref_scale)


def _reference(s: CoreState, inp: Inputs, cfg: CoreConfig, elapsed: float) -> tuple[CoreState, RefState, RefState]:
    """The law's reference (eqs 9-12), within the envelope, and the goal's plan -> (state, ref, plan)."""
    sp = inp.setpoint
    if s.source == "reference" and isinstance(sp, ReferenceSample):
        ref = plan = _extrapolated(sp, inp.now - inp.setpoint_rx)
    else:
        if s.path is not None:
            s = _path_goal(s, inp.now)
        ref = plan = _modelled(s, inp.nav, cfg, elapsed)  # type: ignore[arg-type]
    ref = limit(ref, cfg.envelope)  # the law is never asked for more than the envelope
    return s, ref, ref


def _transfer_weight(s: CoreState, now: float, transfer_s: float) -> float:
    """The bumpless transfer's weight of the law's command, 0 -> 1 over transfer_s after a transition."""
    return 1.0 if transfer_s <= 0.0 else min(1.0, (now - s.transfer_t0) / transfer_s)


def _blend(tau_c: Vec3, transfer_from: Vec3, k: float) -> Vec3:
    """The demand: the law's tau_c (eqs 19, 26) weighted k against the wrench delivered before the transition."""
    return tau_c if k >= 1.0 else tuple(k * a + (1.0 - k) * b for a, b in zip(tau_c, transfer_from))


def _antiwindup(s: CoreState, inp: Inputs, cfg: CoreConfig, z3_dot: Vec3, alloc: Allocation, k: float,
                ref: RefState, plan: RefState, elapsed: float) -> tuple[CoreState, bool]:
    """Anti-windup: z3 += dt z3' (eq 23, forward Euler; dt the tick's elapsed time) only while the law is delivered;
    saturated, the governor slows the reference (its speed limits times ref_scale, down to 0 over slow_down_s)."""
    now = inp.now
    saturated = any(alloc.saturated)
    integrating = s.mode in modes.ARMED and (cfg.antiwindup == "none" or (k >= 1.0 and not saturated))  # the law delivered
    z3 = integrate_z3(s.z3, z3_dot, elapsed) if integrating else s.z3
    run = s.saturated_run + 1 if saturated else 0
    sat_t0 = (s.saturated_t0 if run > 1 else now) if saturated else math.inf
    scale = s.ref_scale
    if cfg.antiwindup == "freeze" and s.source == "goal" and s.mode in modes.ARMED:
        # The reference waits for the vehicle while the thrusters cannot follow it, so that the errors do not run
        # away, and goes on towards the goal once they can: it slows and stops on its way, within the reference
        # model's limits, and is taken to the vehicle only where the vehicle is not moving away from the goal
        # (_replanned). Not on a single saturated tick: a noisy measurement would kick it.
        if run >= cfg.condition_ticks:
            scale = max(0.0, scale - elapsed / cfg.slow_down_s)
            ref = plan = _replanned(inp.nav, ref, _goal_of(s, inp.nav, cfg.envelope), cfg.refm, scale)  # type: ignore[arg-type]
        elif scale < 1.0:
            scale = min(1.0, scale + elapsed / cfg.speed_up_s)
    return replace(s, ref=ref, plan=plan, z3=z3, last_tau=alloc.tau, saturated_run=run, saturated_t0=sat_t0,
                   ref_scale=scale), integrating


def _bleed(s: CoreState, nav: Nav, ref: RefState, p: LawParams) -> CoreState:
    """As the reference slows down, the part of z3 gained since it last rested shrinks in proportion to the model's
    drag at the reference's velocity, per DOF ([allocation] integral_bleed).

    Moving, z3 also takes up what the model's drag misses (a vehicle with 3x the file's drag needs 2x more force
    than the feedforward gives): a force that goes with the speed, not a current. Held as the reference stops, it
    pushes the vehicle past its goal (12 cm on a 10 m goto). Scaled with the drag it stands for, it is gone when
    the reference rests, and z3 is back at its value from before the move (the current; rotated with the heading,
    as an earth-fixed force): no overshoot, and a constant disturbance is still removed. On a constant-speed leg
    and at rest it does nothing, so the certificate's linearisations are untouched."""
    psi = nav.eta[-1]
    c, sn = math.cos(psi), math.sin(psi)
    rv = ref.vel
    nu_r = (c * rv[0] + sn * rv[1], -sn * rv[0] + c * rv[1], *rv[2:])  # nu* = J^T eta*'
    lin, spd = p.D_lin[0], p.D_spd[0]
    drag = tuple(a * abs(v) + b * v * v for a, b, v in zip(lin, spd, nu_r))
    g3 = [k * z for k, z in zip(p.K3, s.z3)]
    if max(map(abs, rv)) < 1e-3 and max(map(abs, ref.acc)) < 1e-3 or s.z3_rest is None:  # at rest: the floor
        rest = list(g3)
        rest[0], rest[1] = c * g3[0] - sn * g3[1], sn * g3[0] + c * g3[1]
        return replace(s, z3_rest=tuple(rest), drag_prev=drag)
    if not s.drag_prev or all(a >= b for a, b in zip(drag, s.drag_prev)):
        return replace(s, drag_prev=drag)
    e = s.z3_rest
    floor = [c * e[0] + sn * e[1], -sn * e[0] + c * e[1], *e[2:]]
    z3 = tuple((f + (g - f) * (d / dp if d < dp else 1.0)) / k if dp > 0.0 else z
               for f, g, d, dp, k, z in zip(floor, g3, drag, s.drag_prev, p.K3, s.z3))
    return replace(s, z3=z3, drag_prev=drag)


def _track(s: CoreState, inp: Inputs, cfg: CoreConfig, transitions: list):
    """ACTIVE/HOLD: reference (eqs 9-12), law (eqs 19, 22-26), blend, allocation, anti-windup (eq 23) -> (state, tau_c, hdz, alloc, pwm, integrating)."""
    nav = inp.nav
    elapsed = _elapsed(inp, cfg)  # once per tick: the reference and z3 integrate over the same time
    s, ref, plan = _reference(s, inp, cfg, elapsed)
    # tau_c = tau_r + tau_i (eqs 19, 24-26), z3' (eq 23) and Hdz (eq 22) at the measured motion
    o = tracking_law(nav.eta, nav.nu, ref.pos, ref.vel, ref.acc, s.z3, cfg.law)  # type: ignore[union-attr]
    tau_c, hdz = o.tau_c, o.hdz
    k = _transfer_weight(s, inp.now, cfg.watchdog.transfer_s)
    if all(map(_isfinite, tau_c)) and all(map(_isfinite, o.z3_dot)) and _isfinite(hdz):
        demand = _blend(tau_c, s.transfer_from, k)
    else:  # never command what the law could not compute: FAILSAFE, nothing demanded
        s = _enter(replace(s, ref=ref), "fault", inp.now, nav, transitions)
        tau_c, hdz, demand = cfg.zero, 0.0, cfg.zero
    alloc, pwm = _deliver(cfg, demand)
    s, integrating = _antiwindup(s, inp, cfg, o.z3_dot, alloc, k, ref, plan, elapsed)
    if cfg.integral_bleed and s.source == "goal":
        s = _bleed(s, nav, ref, cfg.law)  # type: ignore[arg-type]
    return s, tau_c, hdz, alloc, pwm, integrating


def _idle_output(s: CoreState, now: float, cfg: CoreConfig) -> tuple[CoreState, Allocation, tuple[int, ...] | None]:
    """Outside ACTIVE/HOLD: zero, or FAILSAFE's last command for failsafe_hold_s; neutral sticks unless in FAILSAFE."""
    w = cfg.watchdog
    held = (s.mode == modes.FAILSAFE and w.failsafe_output == "hold" and now - s.failsafe_t0 < w.failsafe_hold_s
            and not s.vehicle_fault and not s.runaway)  # not ours, or running away: neutral, never the last command
    alloc, pwm = _deliver(cfg, s.failsafe_tau if held else cfg.zero)
    if s.mode not in modes.ARMED and s.mode != modes.FAILSAFE and cfg.rc is not None:
        pwm = neutral()
    return replace(s, last_tau=alloc.tau), alloc, pwm


def tick(state: CoreState, inp: Inputs, cfg: CoreConfig) -> tuple[CoreState, Output]:
    """One control tick. Never raises on input; never returns a non-finite or out-of-limit command."""
    transitions: list[modes.Transition] = []
    replies: list[tuple[int, bool, str]] = []
    s, nav_fresh, nav_ok = _monitor(state, inp, cfg)
    if inp.requests:
        s = _requests(s, inp, cfg, nav_fresh, nav_ok, transitions, replies)
    s = _supervise(s, inp, cfg.watchdog, nav_fresh, nav_ok, transitions)
    s = _take_setpoint(s, inp, transitions)
    s = _guidance(s, inp, cfg.watchdog, transitions)
    if cfg.operator.timeout_s > 0.0:
        s = _operator(s, inp, cfg, transitions)
    s = _runaway(s, inp, cfg, transitions)
    if s.mode in modes.ARMED and inp.nav is not None:
        # the only event _track raises is "fault" (-> FAILSAFE): its RC output is never the neutral sticks
        s, tau_c, hdz, alloc, pwm, integrating = _track(s, inp, cfg, transitions)
    else:
        s, alloc, pwm = _idle_output(s, inp.now, cfg)
        tau_c, hdz, integrating = cfg.zero, 0.0, False
    return s, Output(tau_c, alloc, pwm, hdz, s.ref, s.plan or s.ref, tuple(transitions), tuple(replies), integrating)


def make_core_config(cfg, law: LawParams | None = None, min_nav_rate_hz: float = 0.0) -> CoreConfig:
    """The tick's configuration from a validated `service.config.DaemonConfig`.

    min_nav_rate_hz: the stability certificate's minimum rate for these gains (0: unchecked).
    """
    from service.allocation import make_allocator
    from service.law import make_params

    a = cfg.allocation
    r = cfg.reference_model
    return CoreConfig(
        dt=1.0 / cfg.controller.rate_hz,
        law=law or make_params(cfg.vehicle.model, cfg.controller.gains),
        allocator=make_allocator(cfg.vehicle.thrusters, a.mode, a.priority, cfg.vehicle.dof),
        refm=RefModelParams(r.omega, r.zeta, r.v_max, r.a_max, r.r_max, r.r_acc_max, r.heave_v_max, r.heave_a_max),
        watchdog=cfg.watchdog,
        antiwindup=a.antiwindup,
        condition_ticks=max(1, int(round(a.condition_after_s * cfg.controller.rate_hz))),
        rc=(make_rc_map(cfg.vehicle.thrusters, cfg.rc.frame, cfg.rc.motor_dead_zone_us, cfg.rc.thrust_scale, cfg.rc.reverse,
                        cfg.vehicle.dof)
            if cfg.output == "rc" else None),
        envelope=cfg.envelope,
        min_nav_rate_hz=min_nav_rate_hz,
        zero=(0.0,) * cfg.vehicle.n,
        operator=cfg.operator,
        runaway=cfg.runaway,
        slow_down_s=a.slow_down_s,
        integral_bleed=a.integral_bleed,
        speed_up_s=a.speed_up_s,
    )
