"""`phtrack sim`: the plant as a process on the bus, standing in for the vehicle.

Real time: a fixed-rate thread (service/loop.py) integrates the vehicle at `step_hz`,
applies the newest command from the daemon (wrench or thrusters) through the thruster
lag and limits, publishes nav (with noise and latency) and ground truth at the nav rate.
A command older than `command_timeout_s` is replaced by zero thrust: the plant fails
safe on its own when the daemon dies. Liveliness token `alive/sim`.

Lockstep (`--lockstep`, with the daemon's `clock = "lockstep"` and `command = "wrench"`):
no clock at all. The plant publishes nav for step k, waits for the wrench computed from
it (matched by `nav_seq`), integrates one nav period with it, and publishes nav for step
k + 1. It starts paused after the first exchange (so arming and setpoints land at a
defined time) and runs to a simulated time on `sim/control` {"cmd": "run", "t_end": s}.
Everything is then a function of the inputs and the seed: runs are bit-identical, and
faster than real time. Nav latency is simulated in lockstep too: the nav of step k is the
measurement of the state `latency_s` earlier (whole steps), its truth the state now.

DOF from the vehicle file: nav, truth and the applied wrench carry n-vectors (3, or 4 with
depth D and heave rate w, heading last); the state x of the status (and of the ArduSub
face's `state_fn`) is (eta, nu), 2n long. A 4-DOF plant sinks or rises under its net
buoyancy when no thrust holds it; with `[sim] surface = true` a buoyant one floats at the
surface as ArduSub SITL's vehicle does (plant_sim/dynamics.py `Surface`). `[sim] thrust_scale`
scales every thruster's delivered force, behind the face too.
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import logging
import math
import random
import sys
import threading
import time
import uuid

import zenoh

from plant_sim.config import SimConfig, load_sim
from plant_sim.dynamics import plant_params
from plant_sim.sim import initial, measure, step, truth
from plant_sim.thrusters import targets_from_normalised, targets_from_wrench, thruster_model
from service import bus
from service.config import ConfigError
from service.loop import TickLoop
from service.runtime import configure_logging, limit_malloc_arenas, stop_on_signals
from service.transport import open_session
from service.validate import mavlink_url

log = logging.getLogger("phtrack.sim")
STATUS_PERIOD_S = 0.2
# A late step tick integrates the time it missed (the water does not wait for a busy computer),
# up to this much; a longer stall is lost time, counted in status "stalled_s"
MAX_CATCH_UP_S = 0.1


def axis_capacity(tm) -> tuple[float, ...]:
    """The largest surge force, sway force, (heave force,) yaw moment the thrusters give, each alone."""
    caps = []
    for i in range(len(tm.B)):
        lim = math.inf
        for row, hi, lo in zip(tm.spread, tm.f_max, tm.f_min):
            if row[i] > 0:
                lim = min(lim, hi / row[i])
            elif row[i] < 0:
                lim = min(lim, lo / row[i])
        caps.append(lim)
    return tuple(caps)  # type: ignore[return-value]


class Plant:
    def __init__(self, cfg: SimConfig, lockstep: bool = False, mavlink: list[str] | None = None, face_params: dict | None = None):
        self.cfg = cfg
        self.lockstep = lockstep
        self.mavlink = list(mavlink or ())
        self.face_params = face_params
        self.face = None
        self._lock = threading.Lock()
        self.awaiting: int | None = None  # lockstep: seq of the nav whose command we wait for
        self.t_end = 0.0  # lockstep: run until this simulated time (paused at start)
        self.exchanges = 0
        self.keys = bus.Keys(cfg.name)
        self.pp = plant_params(cfg.vehicle, cfg.mass_scale, cfg.damping_scale, cfg.surface)
        self.n = cfg.vehicle.n
        # thrust_scale acts in the thrusters' lag, after every command path (wrench, normalised, the face's motors)
        self.tm = thruster_model(cfg.vehicle.thrusters, cfg.thruster_tau_s, self.n, cfg.thrust_scale)
        self.rng = random.Random(cfg.seed)
        self.state = initial(cfg.start, len(cfg.vehicle.thrusters))
        self.dt = 1.0 / cfg.step_hz
        self.nav_every = max(1, round(cfg.step_hz / cfg.nav.rate_hz))
        # lockstep: the states of the last latency_s (whole steps), oldest first, for the delayed nav
        lag = round(cfg.nav.latency_s * cfg.step_hz) if lockstep else 0
        self.past: collections.deque = collections.deque([self.state.x] * (lag + 1), maxlen=lag + 1)
        self.k = 0
        self.t_origin: float | None = None  # real time: monotonic time of step 0 (sim time t = k dt after it)
        self.stalled_s = 0.0  # real time not simulated: stalls longer than MAX_CATCH_UP_S
        self.targets = (0.0,) * len(cfg.vehicle.thrusters)
        self.held = self.targets  # the thrust targets of the last step (a late tick's missed steps keep them)
        self.cmd_rx = -math.inf
        self.gate = bus.Gate()
        self.rejected: collections.Counter = collections.Counter()
        self.pending: collections.deque = collections.deque()  # (release time, nav payload, truth payload)
        self.src = f"sim-{uuid.uuid4().hex[:8]}"
        self.seq = itertools.count(1)  # shared by two threads: next() is atomic
        self.tau = (0.0,) * self.n
        # lockstep has no clock and no step thread: [realtime] does not apply
        self.loop = TickLoop(cfg.step_hz, self._on_step, realtime=None if lockstep else cfg.realtime,
                             name="phtrack-step", where=str(cfg.path))

    def _next_env(self) -> bus.Envelope:
        return bus.Envelope(self.src, next(self.seq), time.time())

    def _take_command(self, sample, now: float) -> None:
        try:
            raw = sample.payload.to_bytes()
            cmd = bus.decode_wrench(raw) if self.cfg.command == "wrench" else bus.decode_thrusters(raw)
        except bus.BusError as e:
            self.rejected[e.reason] += 1
            return
        ok, why, gate = self.gate.admit(cmd.env, time.time(), bus.MAX_COMMAND_AGE_S)
        if not ok:
            self.rejected[why] += 1
            return
        self.gate = gate
        if self.cfg.command == "wrench":
            if len(cmd.tau) != self.n:  # a wrench of another DOF count is not this vehicle's
                self.rejected["range"] += 1
                return
            self.targets = targets_from_wrench(self.tm, cmd.tau)
        else:
            if len(cmd.u) != len(self.targets):
                self.rejected["range"] += 1
                return
            self.targets = targets_from_normalised(self.tm, cmd.u)
        self.cmd_rx = now

    def _steps_due(self, now: float) -> int:
        """Steps that bring sim time to `now`: 1 on time, more after a stall (up to MAX_CATCH_UP_S),
        0 when a late tick's catch-up left sim time ahead of a tick on time."""
        if self.t_origin is None:
            self.t_origin = now - self.k * self.dt
        due = round((now - self.t_origin) / self.dt) + 1 - self.k
        cap = max(1, round(MAX_CATCH_UP_S / self.dt))
        if due > cap:
            self.stalled_s += (due - cap) * self.dt
            self.t_origin += (due - cap) * self.dt
            due = cap
        return max(0, due)

    def _on_step(self, now: float, skipped: int) -> None:
        if self.face is not None:  # ArduSub face: its motors' thrust (mixing, curve) drives the thrusters
            targets = self.face.thruster_targets(now)
        else:
            for _ in range(64):
                sample = self.cmd_sub.try_recv()
                if sample is None:
                    break
                self._take_command(sample, now)
            fresh = now - self.cmd_rx <= self.cfg.command_timeout_s
            targets = self.targets if fresh else (0.0,) * len(self.targets)
        k0 = self.k
        n = self._steps_due(now)
        for i in range(n):  # the time missed with the thrust held then: an input read now acts from now
            held = targets if i == n - 1 else self.held
            self.state, self.tau = step(self.state, held, self.dt, self.pp, self.tm, self.cfg.disturbance, self.rng)
            self.k += 1
        self.held = targets
        if self.k // self.nav_every != k0 // self.nav_every:  # one sample, of now, for a tick that caught up
            eta, nu = self._measure()
            nav = bus.encode_nav(self._next_env(), eta, nu)
            true = bus.encode_nav(self._next_env(), *truth(self.state.x))
            self.pending.append((now + self.cfg.nav.latency_s, nav, true))
        while self.pending and self.pending[0][0] <= now:
            _, nav, true = self.pending.popleft()
            if self.face is None:  # with an ArduSub face the MAVLink bridge is the writer of nav
                self.pub_nav.put(nav)
            self.pub_truth.put(true)

    def _measure(self, x=None):
        n = self.cfg.nav
        return measure(self.state.x if x is None else x, n.position_std_m, n.heading_std_rad, n.velocity_std, n.yaw_rate_std, self.rng,
                       n.depth_std_m, n.heave_velocity_std)

    # ------------------------------------------------------------------ lockstep

    def _publish_nav_now(self) -> None:
        eta, nu = self._measure(self.past[0])  # measured latency_s ago
        env = self._next_env()
        self.awaiting = env.seq
        self.pub_truth.put(bus.encode_nav(self._next_env(), *truth(self.state.x)))
        self.pub_nav.put(bus.encode_nav(env, eta, nu))

    def _advance(self) -> None:
        """One nav period with the held targets, then nav for the next exchange (lock held)."""
        for _ in range(self.nav_every):
            self.state, self.tau = step(self.state, self.targets, self.dt, self.pp, self.tm, self.cfg.disturbance, self.rng)
            self.k += 1
            self.past.append(self.state.x)
        self._publish_nav_now()

    def _cmd_lockstep(self, sample) -> None:
        try:
            cmd = bus.decode_wrench(sample.payload.to_bytes())
        except bus.BusError as e:
            self.rejected[e.reason] += 1
            return
        with self._lock:
            if self.awaiting is None or cmd.nav_seq != self.awaiting:
                return  # not the answer to the nav we published (a zero-length tick's, or late)
            if len(cmd.tau) != self.n:
                self.rejected["range"] += 1
                return
            self.awaiting = None
            self.exchanges += 1
            self.targets = targets_from_wrench(self.tm, cmd.tau)
            self.cmd_rx = time.monotonic()
            if self.state.t < self.t_end - 1e-9:
                self._advance()

    def on_control(self, query) -> None:
        try:
            req = bus.decode_map(query.payload.to_bytes() if query.payload is not None else b"")
            cmd = req.get("cmd")
            if cmd not in ("run", "pause") or (cmd == "run" and not isinstance(req.get("t_end"), (int, float))):
                raise ValueError("expected {cmd: run, t_end: seconds} or {cmd: pause}")
        except (bus.BusError, ValueError) as e:
            query.reply(query.key_expr, bus.pack({**bus.envelope(self.src, next(self.seq), time.time()), "ok": False,
                                                  "reason": str(e)}))
            return
        with self._lock:
            self.t_end = float(req["t_end"]) if cmd == "run" else self.state.t
            if cmd == "run" and self.awaiting is None and self.state.t < self.t_end - 1e-9 and self.exchanges > 0:
                self._advance()
        query.reply(query.key_expr, bus.pack({**bus.envelope(self.src, next(self.seq), time.time()), "ok": True,
                                              "reason": f"{cmd}: t_sim {self.state.t:.3f} s, t_end {self.t_end:g} s"}))

    async def _start_lockstep(self) -> None:
        """Wait for the controller, then make the first exchange (nav 0)."""
        while True:
            replies = await asyncio.get_running_loop().run_in_executor(
                None, lambda: list(self.session.liveliness().get(self.keys.alive("controller"), timeout=0.5)))
            if any(r.ok is not None for r in replies):
                break
            await asyncio.sleep(0.1)
        with self._lock:
            self._publish_nav_now()

    def publish_status(self) -> None:
        now = time.monotonic()
        st = self.state
        self.pub_status.put(bus.pack({
            **bus.envelope(self.src, next(self.seq), time.time()),
            "t_sim": st.t,
            "tau": list(self.tau),
            "forces": list(st.forces),
            "command_age_ms": (now - self.cmd_rx) * 1e3 if self.cmd_rx > -math.inf else None,
            "command_fresh": now - self.cmd_rx <= self.cfg.command_timeout_s,
            "rejected": dict(self.rejected),
            "steps": self.k,
            "missed_deadlines": self.loop.missed,  # ticks skipped; their time was integrated up to MAX_CATCH_UP_S
            "stalled_s": self.stalled_s,
            "realtime": self.loop.realtime,  # the step thread runs as [realtime] asks (false in lockstep)
            "lockstep": self.lockstep,
            "exchanges": self.exchanges,
            "t_end": self.t_end if self.lockstep else None,
            "done": self.lockstep and self.awaiting is None and self.exchanges > 0 and self.state.t >= self.t_end - 1e-9,
            "x": list(self.state.x),
        }))

    def open(self) -> None:
        self.session = open_session(self.cfg.zenoh, f"{self.cfg.path}: [zenoh]")
        k = self.keys
        self.pub_nav = self.session.declare_publisher(k.nav)
        self.pub_truth = self.session.declare_publisher(k.truth)
        self.pub_status = self.session.declare_publisher(k.sim_status)
        key = k.cmd_wrench if self.cfg.command == "wrench" else k.cmd_thrusters
        if self.lockstep:
            self.cmd_sub = self.session.declare_subscriber(key, self._cmd_lockstep)
            self.control = self.session.declare_queryable(k.sim_control, self.on_control)
        else:
            self.cmd_sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(64))
        self.token = self.session.liveliness().declare_token(k.alive("sim"))

    async def run(self) -> int:
        stop = stop_on_signals()
        self.open()
        if self.mavlink:
            from plant_sim.ardusub_face import ArduSubFace

            try:
                self.face = ArduSubFace(self.mavlink, lambda: (self.state.t, self.state.x), self.cfg.vehicle.thrusters,
                                        self.face_params)
            except OSError as e:  # e.g. the MAVLink port is taken: the open session would keep the process alive
                self.token.undeclare()
                self.session.close()
                raise ConfigError(f"--mavlink {', '.join(self.mavlink)}: cannot open: {e}") from None
            log.info("ArduSub face on %s (vectored frame, quadratic thrust; parameters %s)", ", ".join(self.mavlink),
                     " ".join(f"{k}={v}" for k, v in sorted(self.face.p.items())))
        if self.lockstep:
            starter = asyncio.create_task(self._start_lockstep())
        else:
            self.loop.start()
        log.info("plant %s running %s at %g Hz, nav at %g Hz, commands from %s%s%s", self.cfg.name,
                 "in lockstep" if self.lockstep else "in real time", self.cfg.step_hz, self.cfg.nav.rate_hz, self.cfg.command,
                 f", thrust x{self.cfg.thrust_scale:g}" if self.cfg.thrust_scale != 1.0 else "",
                 f", a surface at D = 0 (hull {self.cfg.surface.height_m:g} m)" if self.cfg.surface else "")
        last_report = time.monotonic()
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), timeout=STATUS_PERIOD_S)
            except asyncio.TimeoutError:
                pass
            self.publish_status()
            if not self.lockstep and not self.loop.alive:
                log.error("step thread died: %r", self.loop.error)
                break
            if self.rejected and time.monotonic() - last_report > 5.0:
                last_report = time.monotonic()
                log.warning("rejected commands so far: %s", dict(self.rejected))
        if self.lockstep:
            starter.cancel()
        else:
            self.loop.stop()
        if self.face is not None:
            self.face.close()
        self.token.undeclare()
        self.session.close()
        return 0 if self.loop.error is None else 1


def main(config_path: str, lockstep: bool = False, mavlink: list[str] | str | None = None, prearm_failure: str | None = None,
         params: list[str] | None = None) -> int:
    limit_malloc_arenas()  # before any Zenoh thread exists
    configure_logging()
    try:
        cfg = load_sim(config_path)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if lockstep and cfg.command != "wrench":
        print(f"error: {cfg.path}: [sim] command: lockstep needs \"wrench\" (it carries nav_seq)", file=sys.stderr)
        return 2
    sys.setswitchinterval(0.0002)
    if lockstep and mavlink:
        print("error: --lockstep and --mavlink do not go together (ArduSub runs in real time)", file=sys.stderr)
        return 2
    urls = [mavlink] if isinstance(mavlink, str) else list(mavlink or ())
    for url in urls:
        problem = mavlink_url(url)
        if problem is not None:
            print(f"error: --mavlink {url} {problem}", file=sys.stderr)
            return 2
    face_params = None
    if urls:
        from plant_sim.ardusub_face import output_signs, parse_params

        try:
            face_params = parse_params([*cfg.face_params, *([f"SIM_PREARM_FAIL={prearm_failure}"] if prearm_failure else []),
                                        *(params or [])])
            output_signs(cfg.vehicle.thrusters)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    elif params:
        print("error: --param sets the ArduSub face's parameters: it needs --mavlink", file=sys.stderr)
        return 2
    try:
        return asyncio.run(Plant(cfg, lockstep, urls, face_params).run())
    except ConfigError as e:  # the session or a MAVLink link cannot open as configured (e.g. a port is taken)
        print(f"error: {e}", file=sys.stderr)
        return 2
