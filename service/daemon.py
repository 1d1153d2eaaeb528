"""`phtrack controller`: the imperative shell around the tick.

Threads and what they touch:
- Nav and setpoints arrive in Zenoh ring channels; the tick thread drains them at the
  start of each tick, decodes and validates each sample (service/bus.py), passes it
  through the order/age gate, and keeps the newest. Control and params queries are
  answered on Zenoh's threads (a control request waits for the next tick's verdict).
- The tick thread (service/loop.py) reads the slots, runs `service.core.tick`, publishes
  the commands, and pings systemd's watchdog while ticks are on time.
- The asyncio loop (main thread) publishes status at a few hertz, supervises the tick
  thread, and handles SIGTERM/SIGINT: zero commands, STOPPING, close, exit 0.
Shared values are single references replaced whole, so no thread sees half an update.
"""

from __future__ import annotations

import asyncio
import gc
import itertools
import logging
import math
import queue
import sys
import threading
import time
import uuid
from collections import defaultdict
from dataclasses import replace

import zenoh

from service import bus, modes
from service.config import ConfigError, DaemonConfig, gains_as_table, gains_with
from service.core import Inputs, initial_state, make_core_config, pose_error, tick
from service.envelope import refusal
from service.law import make_params
from service.loop import TickLoop
from service.sdnotify import Notifier
from service.allocation import make_allocator
from service.stability import SPEED_MARGIN, certified_speed, certify, reach_of
from service.stats import Window
from service.runtime import configure_logging, limit_malloc_arenas, stop_on_signals
from service.transport import open_session
from service.watchdog import Freshness, RateWindow
from service.rc_channels import NEUTRAL8

log = logging.getLogger("phtrack.controller")
LOG_BURST_S = 5.0  # a rejected-input reason is logged at most once per this period
STOP_ZERO_REPEATS = 3  # zero commands published on the way out
# samples kept per input between two ticks, older ones dropped uncounted: a 0.1 s stall (the catch-up bound) at
# 2.5 kHz, so that 1 kHz nav beside a flood of bad samples is still counted whole (64 lost some on a stalling host)
INPUT_RING = 256


class LockstepTicks:
    """The loop's statistics when ticks are driven by nav samples (clock = "lockstep")."""

    def __init__(self, window: int = 5000):
        self.period_error = Window(window)  # stays empty: there are no deadlines
        self.compute = Window(window)
        self.compute_cpu = Window(window)
        self.ticks = self.missed = self.overruns = 0
        self.alive, self.error = True, None
        self.realtime = False  # ticks run on Zenoh's callback thread: [realtime] does not apply

    def start(self) -> None:
        pass

    def stop(self, timeout: float = 1.0) -> None:
        pass

    def measure(self, fn) -> None:
        t0, c0 = time.monotonic(), time.thread_time()
        fn()
        self.compute.add(time.monotonic() - t0)
        self.compute_cpu.add(time.thread_time() - c0)
        self.ticks += 1


class StartupError(RuntimeError):
    """The configuration is refused (e.g. the loop rate is below the stable minimum)."""


def check_stability(cfg: DaemonConfig, gains=None) -> tuple[str, int]:
    """Certify the sampled loop at the control rate and at the nav rate if slower.

    Returns a one-line summary and the minimum stable rate (the nav rate the watchdog
    demands); raises StartupError naming the minimum stable rate.
    """
    gains = gains if gains is not None else cfg.controller.gains
    nav_rate = min(cfg.controller.rate_hz, cfg.nav_rate_hz)
    rates = sorted({cfg.controller.rate_hz, nav_rate})
    parts, min_hz = [], 0
    ctl = cfg.controller
    loop = f"{ctl.nav_delay_s * 1e3:g} ms nav delay, plant gain {ctl.plant_gain[0]:g}-{ctl.plant_gain[1]:g}"
    ranged = ctl.drag_range != (1.0, 1.0) or ctl.mass_range != (1.0, 1.0)
    for rate in rates:
        # at the nav rate, what the file says it is certified for: its drag and mass ranges, at speed up to the
        # reference's limits x SPEED_MARGIN (as tune certified it); the control rate about rest (at 200 Hz the
        # delay line makes the ranges costly, and the nav rate binds)
        robust = dict(drag_range=ctl.drag_range, mass_range=ctl.mass_range,
                      speed=certified_speed(cfg.reference_model, SPEED_MARGIN),
                      reach=reach_of(make_allocator(cfg.vehicle.thrusters, dof=cfg.vehicle.dof))) if ranged and rate == nav_rate else {}
        c = certify(cfg.vehicle.model, gains, rate, delay_s=ctl.nav_delay_s, gain_range=ctl.plant_gain, **robust)
        if not c.stable:
            fmin = "no rate" if c.min_stable_rate_hz is None else f"{c.min_stable_rate_hz} Hz"
            where = (f", drag {c.worst_drag:.3g}x, mass {c.worst_mass:.3g}x, nu {list(c.worst_motion)}"
                     if robust and c.worst_motion is not None else "")
            raise StartupError(
                f"{cfg.path}: unstable at {rate:g} Hz with {loop}{', drag ' + str(list(ctl.drag_range)) + ', mass ' + str(list(ctl.mass_range)) if robust else ''} "
                f"(worst spectral radius {c.spectral_radius:.4f} at gain {c.worst_gain:.3g}{where}); these gains need at least "
                f"{fmin} for the control and nav rates")
        parts.append(f"{rate:g} Hz, {loop}: rho {c.spectral_radius:.5f}, min {c.min_stable_rate_hz} Hz")
        if rate == nav_rate:  # the watchdog holds the nav stream to the nav rate's certificate (with its ranges)
            min_hz = c.min_stable_rate_hz or 0
    return "; ".join(parts), min_hz


class Controller:
    def __init__(self, cfg: DaemonConfig, notifier: Notifier | None = None):
        self.cfg = cfg
        self.keys = bus.Keys(cfg.name)
        self.notifier = notifier or Notifier()
        self.core_cfg = make_core_config(cfg, min_nav_rate_hz=check_stability(cfg)[1])
        self.gains = cfg.controller.gains
        self.state = initial_state(self.core_cfg)
        self.out = None
        self.src = f"controller-{uuid.uuid4().hex[:8]}"
        self.seq = itertools.count()
        self.started = time.monotonic()
        self.last_transition = (time.monotonic(), modes.STANDBY, "started")
        # input state, owned by the tick thread
        self.nav: bus.Nav | None = None
        self.nav_fresh = Freshness()
        self.nav_rate = RateWindow.over(cfg.watchdog.nav_rate_window_s)
        self.nav_gate = bus.Gate()
        self.setpoint = None
        self.setpoint_rx = -math.inf
        self.guidance = Freshness()
        self.sp_gate = bus.Gate()
        self.vehicle: bus.VehicleState | None = None  # from the MAVLink bridge's status (output = "rc")
        self.vehicle_gate = bus.Gate()
        # [operator]: the shore's presence (a liveliness token), set by Zenoh's thread, turned into a time by the tick
        self.watch_shore = cfg.operator.timeout_s > 0.0
        self.shore_present = False  # its liveliness token
        self.shore_rx = -math.inf  # monotonic arrival of its last heartbeat
        self.shore_gone_t: float | None = None
        self.shore_changes = 0
        self.setpoint_refused: tuple[str, int, str] | None = None  # (src, seq, reason) of the last refused
        self.rejected: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self._rejected_lock = threading.Lock()
        self.request_gates = {"control": bus.Gate(), "params": bus.Gate()}  # stale or replayed queries are refused
        self._request_lock = threading.Lock()
        self._last_log: dict[tuple[str, str], float] = {}
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._pending: dict[int, list] = {}
        self._rid = itertools.count(1)
        self.nav_age = Window(5000)
        self.stopping = False
        self.first_tick = threading.Event()
        self._last_watchdog = 0.0
        # lockstep: one tick per nav sample, on the Zenoh callback thread, at virtual times
        # k T; requests and setpoints between ticks are applied by a zero-length tick
        self.lockstep = cfg.clock == "lockstep"
        self.vnow = 0.0
        self._tick_lock = threading.Lock()
        self.loop = LockstepTicks() if self.lockstep else TickLoop(cfg.controller.rate_hz, self._on_tick,
                                                                   realtime=cfg.realtime, where=str(cfg.path))

    # ------------------------------------------------------------------ input callbacks

    def _reject(self, topic: str, reason: str, detail: str) -> None:
        with self._rejected_lock:  # the tick thread and Zenoh's query threads both count
            self.rejected[topic][reason] += 1
        now = time.monotonic()
        if now - self._last_log.get((topic, reason), -math.inf) >= LOG_BURST_S:
            self._last_log[(topic, reason)] = now
            log.warning("rejected %s (%s): %s [%d so far]", topic, reason, detail, self.rejected[topic][reason])

    def _admit(self, topic: str, decode, sample, gate: bus.Gate):
        """(message, new gate) if the sample decodes and passes the order/age gate, else (None, gate)."""
        try:
            msg = decode(sample.payload.to_bytes())
        except bus.BusError as e:
            self._reject(topic, e.reason, e.detail)
            if topic == "setpoint":
                self._refuse_undecoded(sample, gate, e)
            return None, gate
        ok, why, new_gate = gate.admit(msg.env, time.time(), self.cfg.watchdog.max_sample_age_s)
        if not ok:
            self._reject(topic, why, f"seq {msg.env.seq} from {msg.env.src}")
            return None, gate
        return msg, new_gate

    def _refuse_undecoded(self, sample, gate: bus.Gate, e: bus.BusError) -> None:
        """A setpoint that does not decode (e.g. a path with speed 0) but carries a valid
        envelope is refused by name in the status, so its sender learns why instead of
        waiting for an acknowledgement; a stale or replayed one is only counted."""
        try:
            raw = bus.decode_map(sample.payload.to_bytes())
            src, seq, t = raw.get("src"), raw.get("seq"), raw.get("t")
        except bus.BusError:
            return
        if not (isinstance(src, str) and 1 <= len(src) <= 64 and type(seq) is int and 0 <= seq < 2**63
                and type(t) in (int, float) and math.isfinite(t)):
            return
        ok, _, _ = gate.admit(bus.Envelope(src, seq, float(t)), time.time(), self.cfg.watchdog.max_sample_age_s)
        if ok:
            self.setpoint_refused = (src, seq, e.detail)

    def _admit_request(self, topic: str, env: bus.Envelope) -> str:
        """The order/age gate for a control or params query ('' if it passes); Zenoh's threads call this."""
        with self._request_lock:
            ok, why, gate = self.request_gates[topic].admit(env, time.time(), self.cfg.watchdog.max_sample_age_s)
            if ok:
                self.request_gates[topic] = gate
                return ""
        self._reject(topic, why, f"seq {env.seq} from {env.src}")
        return f"{why} request (seq {env.seq} from {env.src})"

    def _dof_mismatch(self, n: int) -> str | None:
        """Why an n-vector message does not fit the vehicle, or None."""
        v = self.cfg.vehicle
        if n == v.n:
            return None
        return f"{n} DOF, the vehicle {v.name} has {v.n} ({', '.join(v.dof)})"

    def on_nav(self, sample, t_rx: float) -> bool:
        nav, self.nav_gate = self._admit("nav", bus.decode_nav, sample, self.nav_gate)
        if nav is None:
            return False
        why = self._dof_mismatch(len(nav.eta))
        if why is not None:  # after the gate, which has advanced: a wrong-length sample is still spent
            self._reject("nav", "dof", f"eta and nu of {why}")
            return False
        self.nav = nav
        self.nav_fresh = self.nav_fresh.received(t_rx, self.cfg.watchdog.nav_timeout_s)
        self.nav_rate = self.nav_rate.received(t_rx)
        return True

    def on_setpoint(self, sample, t_rx: float) -> None:
        sp, self.sp_gate = self._admit("setpoint", bus.decode_setpoint, sample, self.sp_gate)
        if sp is not None:
            n = len(sp.points[0]) - 1 if isinstance(sp, bus.Path) else len(sp.eta)
            dof = self._dof_mismatch(n)
            if dof is not None:
                why = f"a {type(sp).__name__.lower()} of {dof}"
                self.setpoint_refused = (sp.env.src, sp.env.seq, why)
                self._reject("setpoint", "dof", why)
                return
            why = refusal(sp, self.cfg.envelope)
            v = self.vehicle
            if why is None and v is not None and self.state.mode not in modes.ARMED and v.fault() is not None:
                why = f"{v.fault()}: arm first"  # a goal for a vehicle phtrack cannot drive now
            if why is not None:  # refused whole: nothing changes, the reason goes out in the status
                self.setpoint_refused = (sp.env.src, sp.env.seq, why)
                self._reject("setpoint", "envelope", why)
                return
            self.setpoint, self.setpoint_rx = sp, t_rx
            if isinstance(sp, bus.ReferenceSample):
                self.guidance = self.guidance.received(t_rx, self.cfg.watchdog.guidance_timeout_s)

    def on_bridge_status(self, sample) -> None:
        """The vehicle's state as the MAVLink bridge sees it (Zenoh's thread; one reference swap)."""
        try:
            v = bus.decode_vehicle_state(sample.payload.to_bytes())
        except bus.BusError as e:
            return self._reject("bridge_status", e.reason, e.detail)
        ok, why, gate = self.vehicle_gate.admit(v.env, time.time(), self.cfg.watchdog.max_sample_age_s)
        if not ok:
            return self._reject("bridge_status", why, f"seq {v.env.seq} from {v.env.src}")
        self.vehicle_gate, self.vehicle = gate, v

    def _reply(self, query, msg: dict) -> None:
        try:
            query.reply(query.key_expr, bus.pack({**bus.envelope(self.src, next(self.seq), time.time()), **msg}))
        except Exception as e:  # the querier may be gone
            log.debug("reply failed: %s", e)

    def on_control(self, query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = bus.decode_control(payload)
        except bus.BusError as e:
            self._reject("control", e.reason, e.detail)
            return self._reply(query, {"ok": False, "reason": f"rejected: {e}", "mode": self.state.mode})
        why = self._admit_request("control", req.env)
        if why:
            return self._reply(query, {"ok": False, "reason": f"rejected: {why}", "mode": self.state.mode})
        st = self.state
        # the tick would not take this arm (already armed, or a FAILSAFE arming cannot end): leave the vehicle alone
        futile = req.cmd == "arm" and (st.mode in modes.ARMED or (st.mode == modes.FAILSAFE and not (st.vehicle_fault or st.runaway)))
        if req.cmd in ("arm", "disarm") and self.core_cfg.rc is not None and not futile:
            # a vehicle behind a MAVLink bridge arms first; its refusal is ours
            verdict = self._ask_bridge(req.cmd)
            if verdict is not None and not verdict[0]:
                return self._reply(query, {"ok": False, "reason": f"refused by the vehicle: {verdict[1]}", "mode": self.state.mode})
        rid = next(self._rid)
        slot = [threading.Event(), None]
        self._pending[rid] = slot
        self._requests.put((rid, req.cmd))
        if self.lockstep:
            self._instant_tick()
        if not slot[0].wait(0.5):
            self._pending.pop(rid, None)
            return self._reply(query, {"ok": False, "reason": "no tick answered within 0.5 s", "mode": self.state.mode})
        ok, reason = slot[1]
        self._reply(query, {"ok": ok, "reason": reason, "mode": self.state.mode})

    def _ask_bridge(self, cmd: str) -> tuple[bool, str] | None:
        """(ok, reason) from the MAVLink bridge, or None when no bridge is on the bus."""
        alive = [r for r in self.session.liveliness().get(self.keys.alive("bridge"), timeout=0.5) if r.ok is not None]
        if not alive:
            return None
        for r in self.session.get(self.keys.bridge_control, payload=bus.pack({**bus.envelope(self.src, next(self.seq), time.time()),
                                                                               "cmd": cmd}), timeout=8.0):
            if r.ok is not None:
                m = bus.decode_map(r.ok.payload.to_bytes())
                return bool(m.get("ok")), str(m.get("reason"))
        return False, "the MAVLink bridge did not answer"

    def on_params(self, query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        if payload:
            try:
                req = bus.decode_params_request(payload)
            except bus.BusError as e:
                self._reject("params", e.reason, e.detail)
                return self._reply(query, {"ok": False, "reason": f"rejected: {e}", "gains": gains_as_table(self.gains)})
            why = self._admit_request("params", req.env)
            if why:
                return self._reply(query, {"ok": False, "reason": f"rejected: {why}", "gains": gains_as_table(self.gains)})
            if req.set is not None:
                try:
                    new = gains_with(self.gains, req.set)
                    summary, min_hz = check_stability(self.cfg, new)
                except (ConfigError, StartupError) as e:
                    self._reject("params", "refused", str(e))
                    return self._reply(query, {"ok": False, "reason": str(e), "gains": gains_as_table(self.gains)})
                # one reference swap: the next tick runs entirely on the new gains
                self.core_cfg = replace(self.core_cfg, law=make_params(self.cfg.vehicle.model, new), min_nav_rate_hz=min_hz)
                self.gains = new
                log.info("gains changed: %s (%s)", req.set, summary)
                return self._reply(query, {"ok": True, "reason": f"applied; {summary}", "gains": gains_as_table(new)})
        self._reply(query, {"ok": True, "reason": "current gains", "gains": gains_as_table(self.gains)})

    # ------------------------------------------------------------------ the tick

    def _drain_inputs(self, now: float) -> None:
        """Decode and gate every sample that arrived since the last tick (newest wins)."""
        for sub, take in ((self.nav_sub, self.on_nav), (self.sp_sub, self.on_setpoint)):
            for _ in range(INPUT_RING):
                sample = sub.try_recv()
                if sample is None:
                    break
                take(sample, now)

    def _on_tick(self, now: float, skipped: int) -> None:
        self._drain_inputs(now)
        self._step(now, skipped, self.core_cfg)

    def _nav_lockstep(self, sample) -> None:
        with self._tick_lock:
            now = self.vnow
            if not self.on_nav(sample, now):
                return  # rejected: no tick, time does not advance
            self.loop.measure(lambda: self._step(now, 0, self.core_cfg))
            self.vnow = now + self.core_cfg.dt

    def _setpoint_lockstep(self, sample) -> None:
        with self._tick_lock:
            self.on_setpoint(sample, self.vnow)
        self._instant_tick()

    def _instant_tick(self) -> None:
        """A zero-length tick at the current virtual time: applies requests and setpoints, integrates nothing."""
        with self._tick_lock:
            self._step(self.vnow, 0, replace(self.core_cfg, dt=0.0))

    def _step(self, now: float, skipped: int, cfg) -> None:
        """One tick at `now`, `skipped` deadlines after the last (the loop's; 0 on time)."""
        overrun = skipped > 0
        reqs = []
        while not self._requests.empty():  # cheaper than raising queue.Empty every tick
            try:
                reqs.append(self._requests.get_nowait())
            except queue.Empty:
                break
        if self.watch_shore and self.shore_present and time.monotonic() - self.shore_rx < self.cfg.operator.shore_timeout_s:
            self.shore_gone_t = None
        elif self.shore_gone_t is None:
            self.shore_gone_t = now  # in the tick's time base (virtual in lockstep)
        inp = Inputs(now, self.nav, self.nav_fresh, self.setpoint, self.setpoint_rx, self.guidance, tuple(reqs), overrun,
                     self.nav_rate.rate(now), self.vehicle, self.shore_gone_t if self.watch_shore else None, 1 + skipped)
        state, out = tick(self.state, inp, cfg)
        self.state, self.out = state, out
        nav_seq = inp.nav.env.seq if inp.nav is not None else -1
        self._publish_commands(out, state.mode, nav_seq)
        if self.cfg.publish_reference and out.ref is not None and cfg.dt > 0.0:
            self.pub_ref.put(bus.encode_tracked(bus.Envelope(self.src, next(self.seq), time.time()), now, out.ref, nav_seq))
        for rid, ok, reason in out.replies:
            slot = self._pending.pop(rid, None)
            if slot is not None:
                slot[1] = (ok, reason)
                slot[0].set()
        for tr in out.transitions:
            # monotonic, not the tick's time: in lockstep that is virtual
            self.last_transition = (time.monotonic(), tr.new, tr.reason)
            log.info("%s -> %s: %s", tr.old, tr.new, tr.reason)
            self.publish_status()
        if inp.nav is not None:
            # age of the sample used: publisher's stamp to this tick (includes transport;
            # across hosts it also includes their clock offset)
            self.nav_age.add(time.time() - inp.nav.env.t)
        if not self.first_tick.is_set():  # Event.set takes a lock and notifies: once, not every tick
            self.first_tick.set()
        self._watchdog(now, overrun)

    def _publish_commands(self, out, mode: str, nav_seq: int) -> None:
        t = time.time()
        a = out.alloc
        self.pub_wrench.put(bus.encode_wrench(bus.Envelope(self.src, next(self.seq), t), a.tau, mode, a.min_fraction,
                                              a.saturated, nav_seq))
        self.pub_thrusters.put(bus.encode_thrusters(bus.Envelope(self.src, next(self.seq), t), a.u, mode))
        if out.pwm is not None:
            self.pub_rc.put(bus.encode_rc(bus.Envelope(self.src, next(self.seq), t), out.pwm, mode))

    def _watchdog(self, now: float, overrun: bool) -> None:
        """WATCHDOG=1 from the loop itself, only while ticks are on time."""
        n = self.notifier
        if n.watchdog_interval_s is None or overrun or self.state.overruns.run > 0:
            return
        if now - self._last_watchdog >= n.watchdog_interval_s:
            self._last_watchdog = now
            n.watchdog()

    # ------------------------------------------------------------------ status

    def status(self) -> dict:
        now = time.monotonic()
        s, out = self.state, self.out
        lp = self.loop
        err = track = None
        if out is not None and out.ref is not None and self.nav is not None:
            err = pose_error(self.nav.eta, out.plan.pos)
            track = pose_error(self.nav.eta, out.ref.pos)
        return {
            **bus.envelope(self.src, next(self.seq), time.time()),
            "mode": s.mode,
            "reason": s.reason,
            "safe_action": s.safe_action if s.mode == modes.FAILSAFE else None,  # a runaway's [runaway] action (the bridge's)
            "governor": s.ref_scale,  # the reference's speed limits times this: < 1 while saturation slows it
            "since_s": now - self.last_transition[0],
            "rate_hz": self.cfg.controller.rate_hz,
            "clock": self.cfg.clock,
            "t_virtual": self.vnow if self.lockstep else None,
            "uptime_s": now - self.started,
            "period_error_us": lp.period_error.summary(1e6),
            "compute_us": lp.compute.summary(1e6),
            "compute_cpu_us": lp.compute_cpu.summary(1e6),
            "ticks": lp.ticks,
            "missed_deadlines": lp.missed,
            "overruns": lp.overruns,
            "realtime": lp.realtime,  # the tick thread runs as [realtime] asks (fifo/rr, and mlockall, cpus if asked)
            "nav_age_ms": self.nav_age.summary(1e3),
            "nav_last_ms": (now - self.nav_fresh.last_rx) * 1e3 if self.nav is not None else None,
            "setpoint_age_ms": (now - self.setpoint_rx) * 1e3 if self.setpoint is not None else None,
            "rejected": self._rejected_snapshot(),
            "hdz": out.hdz if out else 0.0,
            "dof": list(self.cfg.vehicle.dof),  # names of the entries of every vector below
            "tau_c": list(out.tau_c) if out else list(self.core_cfg.zero),
            "tau": list(out.alloc.tau) if out else list(self.core_cfg.zero),
            "fraction": out.alloc.min_fraction if out else 1.0,
            "saturated": list(out.alloc.saturated) if out else [False] * self.core_cfg.n,
            "z3": list(s.z3),
            "error": err,
            "tracking_error": track,
            "vehicle": ({"armed": self.vehicle.armed, "mode": self.vehicle.mode_name, "fault": self.vehicle.fault()}
                        if self.vehicle is not None else None),
            "eta": list(self.nav.eta) if self.nav is not None else None,
            "source": s.source,
            "goal": list(s.goal) if s.goal is not None else None,
            "setpoint_id": list(s.setpoint_id) if s.setpoint_id is not None else None,
            "setpoint_refused": ({"id": list(self.setpoint_refused[:2]), "reason": self.setpoint_refused[2]}
                                 if self.setpoint_refused is not None else None),
            "nav_rate_hz": self.nav_rate.rate(self.vnow if self.lockstep else now),
            "nav_rate_min_hz": self.core_cfg.min_nav_rate_hz,
            "nav_delay_certified_ms": self.cfg.controller.nav_delay_s * 1e3,  # nav_age_ms p99 above it: outside the certificate
            "operator": ({"shore": self.shore_present and now - self.shore_rx < self.cfg.operator.shore_timeout_s,
                          "token": self.shore_present, "heartbeat_age_s": now - self.shore_rx if self.shore_rx > -math.inf else None,
                          "on_loss": self.cfg.operator.on_loss, "timeout_s": self.cfg.operator.timeout_s,
                          "lost": s.operator_lost, "changes": self.shore_changes} if self.watch_shore else None),
        }

    def _rejected_snapshot(self) -> dict:
        with self._rejected_lock:
            return {k: dict(v) for k, v in self.rejected.items()}

    def publish_status(self) -> None:
        try:
            self.pub_status.put(bus.pack(self.status()))
        except Exception as e:
            log.warning("status publish failed: %s", e)

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        self.session = open_session(self.cfg.zenoh, f"{self.cfg.path}: [zenoh]")
        k = self.keys
        self.pub_wrench = self.session.declare_publisher(k.cmd_wrench)
        self.pub_thrusters = self.session.declare_publisher(k.cmd_thrusters)
        self.pub_rc = self.session.declare_publisher(k.cmd_rc)
        self.pub_status = self.session.declare_publisher(k.status)
        self.pub_ref = self.session.declare_publisher(k.reference)
        # Real time: ring channels, drained by the tick thread, so Zenoh's threads never
        # need the GIL and cannot delay a tick (measured: callbacks tripled the tick's p50).
        # Lockstep: the nav callback is the tick.
        if self.lockstep:
            self.nav_sub = self.session.declare_subscriber(k.nav, self._nav_lockstep)
            self.sp_sub = self.session.declare_subscriber(k.setpoint, self._setpoint_lockstep)
        else:
            self.nav_sub = self.session.declare_subscriber(k.nav, zenoh.handlers.RingChannel(INPUT_RING))
            self.sp_sub = self.session.declare_subscriber(k.setpoint, zenoh.handlers.RingChannel(INPUT_RING))
        if self.core_cfg.rc is not None:  # a vehicle behind the MAVLink bridge: follow its state
            self.bridge_sub = self.session.declare_subscriber(k.bridge_status, self.on_bridge_status)
        self.queryables = [self.session.declare_queryable(k.control, self.on_control),
                           self.session.declare_queryable(k.params, self.on_params)]
        self.token = self.session.liveliness().declare_token(k.alive("controller"))
        if self.watch_shore:
            self.shore_sub = self.session.liveliness().declare_subscriber(k.alive("shore"), self.on_shore, history=True)
            self.shore_hb = self.session.declare_subscriber(k.shore, self.on_shore_heartbeat)

    def on_shore_heartbeat(self, sample) -> None:
        """The shore router's heartbeat: data, so a link Zenoh has not yet found dead still shows as silence."""
        try:
            bus.decode_map(sample.payload.to_bytes())
        except bus.BusError as e:
            self._reject("shore", e.reason, str(e))
            return
        self.shore_rx = time.monotonic()

    def on_shore(self, sample) -> None:
        """The shore's presence token appeared (PUT) or went (DELETE: its router gone, or the link to it cut)."""
        present = sample.kind == zenoh.SampleKind.PUT
        if present != self.shore_present:
            self.shore_present = present
            self.shore_changes += 1
            log.warning("shore %s (%s)", "present" if present else "gone", sample.key_expr)

    async def run(self, certificate: str | None = None) -> int:
        loop = asyncio.get_running_loop()
        stop = stop_on_signals()
        self.open()
        if certificate is not None:  # logged once the session is open: a start-up failure stays one line
            log.info("stability certificate: %s", certificate)
        # start-up's objects (modules, config, Zenoh, numpy) into the permanent generation,
        # before the tick thread runs: a later full collection walks only what came after
        gc.collect()
        gc.freeze()
        self.loop.start()
        if not self.lockstep:
            await loop.run_in_executor(None, self.first_tick.wait, 5.0)
        self.notifier.ready(f"ticking at {self.cfg.controller.rate_hz:g} Hz ({self.cfg.clock}), {self.state.mode}")
        log.info("ready: %s at %g Hz on %s", self.cfg.name, self.cfg.controller.rate_hz, self.keys.prefix)
        period = 1.0 / self.cfg.status_rate_hz
        code = 0
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), timeout=period)
            except asyncio.TimeoutError:
                pass
            if self.loop.error is not None or not self.loop.alive:
                log.error("tick thread died: %r", self.loop.error)
                code = 1
                break
            self.publish_status()
            self.notifier.status(f"{self.state.mode}: {self.state.reason}")
        await self.shutdown()
        return code

    async def shutdown(self) -> None:
        self.notifier.stopping()
        self.stopping = True
        self._requests.put((0, "stop"))
        if self.lockstep:
            self._instant_tick()
        deadline = time.monotonic() + 0.3
        while self.state.mode != modes.STOPPING and time.monotonic() < deadline and self.loop.alive:
            await asyncio.sleep(0.005)
        self.loop.stop()
        # zero commands, whatever state the tick thread was left in
        n = len(self.cfg.vehicle.thrusters)
        for _ in range(STOP_ZERO_REPEATS):
            t = time.time()
            self.pub_wrench.put(bus.encode_wrench(bus.Envelope(self.src, next(self.seq), t), self.core_cfg.zero,
                                                  modes.STOPPING, 1.0, (False,) * self.core_cfg.n))
            self.pub_thrusters.put(bus.encode_thrusters(bus.Envelope(self.src, next(self.seq), t), (0.0,) * n, modes.STOPPING))
            if self.core_cfg.rc is not None:
                self.pub_rc.put(bus.encode_rc(bus.Envelope(self.src, next(self.seq), t), NEUTRAL8, modes.STOPPING))
        self.state = replace(self.state, mode=modes.STOPPING, reason="shutting down")
        self.publish_status()
        self.token.undeclare()
        self.session.close()
        log.info("stopped")


def main(config_path: str) -> int:
    from service.config import load_daemon

    limit_malloc_arenas()  # before any Zenoh thread exists
    configure_logging()
    try:
        cfg = load_daemon(config_path)
        summary, _ = check_stability(cfg)
    except (ConfigError, StartupError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    sys.setswitchinterval(0.0002)  # hand the GIL to the tick thread quickly
    try:
        return asyncio.run(Controller(cfg).run(certificate=summary))
    except ConfigError as e:  # the session cannot open as configured (e.g. the listen port is taken)
        print(f"error: {e}", file=sys.stderr)
        return 2
