"""Helpers for tests that run the real daemon as a subprocess over a real Zenoh bus.

Each test gets its own loopback ports and vehicle name, so runs never cross-talk.
"""

from __future__ import annotations

import gc
import os
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

from clients.launch import Process, daemon_config, free_port, sim_config, wait_for
from plant_sim.dynamics import plant_params, rk4_step
from service import bus
from service.config import ZenohConfig, load_vehicle
from service.transport import open_session

ROOT = Path(__file__).resolve().parents[1]


class Daemon(Process):
    """`phtrack controller` as a subprocess."""

    def __init__(self, config: Path, env: dict | None = None):
        super().__init__(["controller", "--config", str(config)], env)


class Bus:
    """The test's own Zenoh session: it plays the plant's node (listening on the peer port)."""

    def __init__(self, name: str, ctl_port: int, peer_port: int, extra: tuple[str, ...] = ()):
        self.keys = bus.Keys(name)
        self.session = open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{peer_port}",),
                                                connect=(f"tcp/127.0.0.1:{ctl_port}",), config_file=None))
        self.src = f"test-{os.getpid()}-{time.monotonic_ns() % 10**6}"
        self._seq = 0
        self.status: list[dict] = []
        self.wrench: list[bus.WrenchCmd] = []
        self.thrusters: list[bus.ThrusterCmd] = []
        self.rc: list[bus.RcCmd] = []
        self.wrench_rx: list[float] = []  # monotonic arrival time of each wrench
        self._subs = [
            self.session.declare_subscriber(self.keys.status, lambda s: self.status.append(bus.decode_map(s.payload.to_bytes()))),
            self.session.declare_subscriber(self.keys.cmd_wrench, self._on_wrench),
        ]
        # the other command streams only when a test asks: decoding them costs CPU the daemon needs
        if "thrusters" in extra:
            self._subs.append(self.session.declare_subscriber(
                self.keys.cmd_thrusters, lambda s: self.thrusters.append(bus.decode_thrusters(s.payload.to_bytes()))))
        if "rc" in extra:
            self._subs.append(self.session.declare_subscriber(
                self.keys.cmd_rc, lambda s: self.rc.append(bus.decode_rc(s.payload.to_bytes()))))
        self.pub_nav = self.session.declare_publisher(self.keys.nav)
        self.pub_sp = self.session.declare_publisher(self.keys.setpoint)

    def _on_wrench(self, sample) -> None:
        self.wrench.append(bus.decode_wrench(sample.payload.to_bytes()))
        self.wrench_rx.append(time.monotonic())

    def put_raw(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def env(self) -> bus.Envelope:
        self._seq += 1
        return bus.Envelope(self.src, self._seq, time.time())

    def nav(self, eta, nu) -> None:
        self.pub_nav.put(bus.encode_nav(self.env(), eta, nu))

    def goal(self, eta, speed=None) -> None:
        self.pub_sp.put(bus.encode_goal(self.env(), eta, speed))

    def query(self, key: str, payload: bytes | None, timeout: float = 2.0) -> dict:
        replies = list(self.session.get(key, payload=payload, timeout=timeout))
        for r in replies:
            if r.ok is not None:
                return bus.decode_map(r.ok.payload.to_bytes())
        raise AssertionError(f"no reply from {key}")

    def control(self, cmd: str) -> dict:
        return self.query(self.keys.control, bus.encode_control(self.env(), cmd))

    def params(self, set_: dict | None = None) -> dict:
        return self.query(self.keys.params, bus.encode_params_request(self.env(), set_))

    def last_status(self) -> dict | None:
        return self.status[-1] if self.status else None

    def wait_mode(self, mode: str, timeout: float = 5.0, since: int = 0) -> dict:
        """The first status in `mode` at or after index `since` of the statuses received."""
        return wait_for(lambda: next((s for s in self.status[since:] if s["mode"] == mode), None), timeout, f"mode {mode}")

    def close(self):
        self.session.close()


class ScriptedPlant:
    """A nav source in the test process that follows the commanded wrench (RK4 at 1 kHz).

    Not the plant process of plant_sim: a scripted stand-in so the daemon's tests need no
    other phtrack process. Publishes nav every `nav_period` (may be changed while it runs)
    while `publishing` is set.
    """

    def __init__(self, b: Bus, nav_period: float = 0.001, current=(0.0, 0.0, 0.0)):
        self.b = b
        self.pp = plant_params(load_vehicle(ROOT / "configs" / "vehicles" / "paper_rov.toml"))
        self.x = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.nav_period = nav_period
        self.current = current
        self.publishing = threading.Event()
        self.publishing.set()
        self._stop = threading.Event()
        # A full collection of this test process's heap (every earlier test's objects) holds the GIL
        # for tens of ms, and this thread with it: the daemon saw nav stale (CI, 2 runs in 4). Frozen,
        # the collector skips them while this nav source runs, as the daemon's own gc.freeze does.
        gc.collect()
        gc.freeze()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        # this test process's nav source holds its rate like the plant process would: FIFO 10 when root,
        # below the daemon's 19/20 (at normal priority a loaded CI box stalled it past the nav timeout)
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        except (PermissionError, OSError):
            pass
        dt = self.nav_period
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            if self.nav_period != dt:  # the rate was changed: a new schedule from now
                dt, t0, k = self.nav_period, time.monotonic(), 0
            k += 1
            d = t0 + k * dt - time.monotonic()
            if d > 0:
                time.sleep(d)
            tau = self.b.wrench[-1].tau if self.b.wrench else (0.0, 0.0, 0.0)
            self.x = rk4_step(self.x, tau, self.current, dt, self.pp)
            if self.publishing.is_set():
                self.b.nav(self.x[0:3], self.x[3:6])

    def stop(self):
        self._stop.set()
        self._thread.join(2)
        gc.unfreeze()


NAV_TIMEOUT = 0.1  # s: the SITL tests' nav timeout (a busy test machine can stall a Python plant for tens of ms)
# s: the SITL tests count nav over 1 s: on a loaded 2-core CI box the Python plant's 1 kHz fell below the
# certified 352 Hz over the shipped 0.2 s window (CI, test_plant_driven_by_thruster_commands); the rate
# watchdog itself is tested with its own window (test_faults, test_envelope)
NAV_RATE_WINDOW = 1.0


class Observer:
    """The test's own session: reads daemon status and plant status (and, when asked, the plant's
    ground truth: the newest sample, and one in `truth_every` kept with its arrival time)."""

    def __init__(self, name: str, endpoints: tuple[str, ...], truth_every: int | None = None):
        self.keys = bus.Keys(name)
        self.session = open_session(ZenohConfig(listen=(), connect=endpoints, config_file=None))
        self.status: list[tuple[float, dict]] = []
        self.sim: list[tuple[float, dict]] = []
        self.truth: list[tuple[float, bus.Nav]] = []
        self._subs = [
            self.session.declare_subscriber(self.keys.status, lambda s: self.status.append((time.monotonic(), bus.decode_map(s.payload.to_bytes())))),
            self.session.declare_subscriber(self.keys.sim_status, lambda s: self.sim.append((time.monotonic(), bus.decode_map(s.payload.to_bytes())))),
        ]
        if truth_every is not None:
            self._n = 0

            def on_truth(sample):
                self._n += 1
                if self._n % truth_every == 0:
                    self.truth.append((time.monotonic(), bus.decode_nav(sample.payload.to_bytes())))
            self._subs.append(self.session.declare_subscriber(self.keys.truth, on_truth))

    def mode_after(self, mode: str, t0: float, timeout: float) -> tuple[float, dict]:
        try:
            return wait_for(lambda: next(((t, s) for t, s in list(self.status) if t >= t0 and s["mode"] == mode), None),
                            timeout, f"mode {mode}")
        except AssertionError as e:  # say what it was doing instead
            last = self.status[-1][1] if self.status else {}
            seen = sorted({(s["mode"], s["reason"]) for t, s in list(self.status) if t >= t0})
            raise AssertionError(f"{e}; modes since: {seen}; last: nav_rate_hz {last.get('nav_rate_hz')} (min "
                                 f"{last.get('nav_rate_min_hz')}), nav_last_ms {last.get('nav_last_ms')}") from None

    def close(self):
        self.session.close()


# a stolen vCPU runs nothing, a SCHED_FIFO thread included: a 1 kHz loop loses about the stolen share
# of its ticks (CI: 15 % steal, 868 Hz, 15 % missed). The rate tests allow 1.5x what the busiest CPU lost
STEAL_FACTOR = 1.5


def rate_bounds(rate_hz: float, stolen: float, rate_tol: float = 0.02, missed_max: float = 0.02) -> tuple[float, float]:
    """(the lowest loop rate, the highest missed share) a loop keeps when `stolen` (0..1, bench.host.max_steal)
    of its CPU went to the host: the quiet figures less STEAL_FACTOR x the steal, never below half the rate
    (the tuned gains' certified minimum is far below; a host that steals that much cannot run the loop)."""
    extra = STEAL_FACTOR * stolen
    return max(0.5 * rate_hz, rate_hz * (1.0 - rate_tol - extra)), min(0.5, missed_max + extra)


def _tuned_gains() -> dict[str, str]:
    """The gains of configs/controller.realistic.toml (by phtrack tune, delay margin 162 ms), as daemon overrides.

    The Appendix gains need >= 352 Hz: on this shared 2-core VM a few-ms stall of the 1 kHz loop (host steal
    of up to 15 % of a core was measured) saturated all three DOF and left the vehicle 0.1-0.5 m off its
    reference for a second, with or without the fuzzer (2 of 9 baselines had a p95 of 120-198 mm). The test
    measures what the fuzzer does to the loop, so it flies gains a stall does not upset."""
    g = tomllib.loads((ROOT / "configs" / "controller.realistic.toml").read_text())["gains"]
    out = {f"gains.{k}": repr(list(g[k])) for k in ("K2", "K3", "D2", "D3")}
    out.update({f"gains.Dd.{k}": repr([list(r) for r in g["Dd"][k]]) for k in ("linear", "speed")})
    return out


TUNED_GAINS = _tuned_gains()

# [realtime] overrides for normal scheduling (clients.launch.configure syntax)
NO_REALTIME = {"realtime.policy": '"other"', "realtime.priority": "0", "realtime.lock_memory": "false"}


class System:
    """The real daemon and plant over loopback (the paper ROV, or the 4-DOF one with `four_dof`)."""

    def __init__(self, tmp_path, name: str, sim_overrides: dict | None = None, realtime: bool = True,
                 four_dof: bool = False, daemon_overrides: dict | None = None, truth_every: int | None = None,
                 daemon_env: dict | None = None):
        sim_overrides = sim_overrides or {}
        self.name, self.tmp = name, tmp_path
        self.ctl, self.plant_port = free_port(), free_port()
        bases = ({"base": ROOT / "configs" / "controller.paper_4dof.toml"}, {"base": ROOT / "configs" / "sim.paper_4dof.toml"}) \
            if four_dof else ({}, {})
        # realtime: the shipped [realtime] (SCHED_FIFO 20 for the tick and step threads only, as on a vehicle;
        # granted as root, e.g. in CI, else a warning and normal priority); False: normal scheduling
        rt = {} if realtime else NO_REALTIME
        self.daemon_cfg = daemon_config(tmp_path, name, self.ctl, self.plant_port, **bases[0], **{
            "reference_model.omega": "1.5", "watchdog.nav_timeout_s": str(NAV_TIMEOUT),
            "watchdog.nav_rate_window_s": str(NAV_RATE_WINDOW), **rt, **(daemon_overrides or {})})
        self.sim_cfg = sim_config(tmp_path, name, self.plant_port, self.ctl, **bases[1], **{
            "disturbance.current_on_s": "0.0", "sim.command_timeout_s": "0.1", **rt, **sim_overrides})
        self.daemon = Process(["controller", "--config", str(self.daemon_cfg)], daemon_env)
        self.plant = Process(["sim", "--config", str(self.sim_cfg)])
        self.obs = None
        try:
            self.obs = Observer(name, (f"tcp/127.0.0.1:{self.ctl}", f"tcp/127.0.0.1:{self.plant_port}"), truth_every)
            wait_for(lambda: self.obs.status and self.obs.status[-1][1].get("nav_last_ms") is not None, 30,
                     "the daemon to hear the plant")
        except BaseException:
            # no test holds this System to close it: stop the processes here, or they outlive the run (at
            # SCHED_FIFO, a few left behind take the whole real-time budget of a 2-core box)
            self.close()
            raise

    def cli(self, *args, timeout=60):
        return subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", args[0], "--vehicle", self.name,
                               "--connect", f"tcp/127.0.0.1:{self.ctl}", "--connect", f"tcp/127.0.0.1:{self.plant_port}",
                               *args[1:]], cwd=ROOT, capture_output=True, text=True, timeout=timeout)

    def close(self):
        self.plant.stop()
        self.daemon.stop()
        if self.obs is not None:
            self.obs.close()
