"""`phtrack bench ardusub`: gotos on the ArduSub chain, measured against the plant's truth.

The real processes: the daemon (`configs/controller.bluerov2.toml`, RC output), the plant's
ArduSub face (`phtrack sim --mavlink`, `configs/sim.bluerov2.toml`) and the MAVLink bridge
(`configs/bridge.toml`), on loopback, each on its own ports. For each goto (default: 2 m
and 10 m north, heading kept) it reports, from the plant's ground truth (`truth`, 1 kHz):
time to within 10 cm and 5 cm of the goal (first entry), overshoot along the move,
largest cross-track distance from the straight line, the RMS position and heading error
over a hold after arrival, peak speed, and the share of status samples with a saturated
DOF (after the first second). The figures of ArduSub's own GUIDED position controller on
the same vehicle (real ArduSub SITL, issue 10) are printed beside them.
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from pathlib import Path

from clients.launch import ROOT, Process, configure, free_port, wait_for
from service import bus
from service.config import ZenohConfig
from service.law import wrap_angle
from service.transport import open_session

# ArduSub 4.7.0-dev GUIDED on the BlueROV2 (real SITL, measured in issue 10)
GUIDED = {2.0: {"t_5cm_s": 4.7, "overshoot_m": 0.09, "hold_rms_m": 0.037, "heading_rms_deg": 0.25, "peak_speed_m_s": 0.78},
          10.0: {"t_10cm_s": 15.6, "overshoot_m": 0.197}}
# ArduSub on the real SITL, issue 11: ALT_HOLD holds depth to +-1 cm but its yaw stick is a rate demand; MANUAL does not
# hold depth (rose 5.84 m in 60 s after a goto from 10 m)
ARDUSUB_DEPTH = {"ALT_HOLD": {"depth_max_m": 0.01, "heading_rms_deg": 2.9, "heading_max_deg": 4.5},
                 "MANUAL": {"depth_max_m": None, "heading_rms_deg": 0.8, "heading_max_deg": 1.6}}
FOUR_DOF = {"daemon": "configs/controller.bluerov2_4dof.toml", "sim": "configs/sim.bluerov2_4dof.toml",
            "vehicle": "configs/vehicles/bluerov2_heavy_4dof.toml"}
# s of the 4-DOF face's clock at which its current (5 N, -3 N, 0.5 N m of yaw) comes on, instead of the shipped file's
# 5 s. The plant's clock starts with the chain, and the chain's start-up plus arming takes 2-4 s of it: a slow start
# (3 runs in ~21) armed after the current had turned the unheld vehicle, so the dive began off its heading. At 10 s the
# vehicle is armed first by a wide margin, and the current still comes on during a dive from the surface (a 5 m dive
# takes ~9 s to 5 cm, 10 m ~17 s). ArduSubChain.arm_before_the_current checks a run kept that order.
FOUR_DOF_CURRENT_ON_S = 10.0


class ArduSubChain:
    """daemon -> bridge -> MAVLink -> face -> MAVLink -> bridge -> daemon, and an observer session."""

    def __init__(self, tmp: Path, name: str, plant_args: tuple[str, ...] = (), bridge_overrides: dict | None = None,
                 daemon_overrides: dict | None = None, sim_overrides: dict | None = None, four_dof: bool = False,
                 daemon_base: Path | None = None, sim_base: Path | None = None, vehicle: Path | None = None):
        self.name, self.tmp, self.plant_args = name, Path(tmp), tuple(plant_args)
        self.four_dof = four_dof  # the BlueROV2 Heavy in 4 DOF (FOUR_DOF files), else the 3-DOF shipped files
        self.ctl, self.zp, self.bp, self.mp = free_port(), free_port(), free_port(), free_port()
        # daemon_base: another controller file (e.g. one `phtrack tune` wrote), else the shipped one; sim_base and
        # vehicle (the bridge's: the controller's vehicle file) another plant file and vehicle (ArduSub SITL's)
        daemon_base = daemon_base or ROOT / (FOUR_DOF["daemon"] if four_dof else "configs/controller.bluerov2.toml")
        sim_base = sim_base or ROOT / (FOUR_DOF["sim"] if four_dof else "configs/sim.bluerov2.toml")
        if four_dof:
            bridge_overrides = {"bridge.vehicle": f'"{vehicle or ROOT / FOUR_DOF["vehicle"]}"', **(bridge_overrides or {})}
            sim_overrides = {"disturbance.current_on_s": str(FOUR_DOF_CURRENT_ON_S), **(sim_overrides or {})}
        self.daemon_cfg = configure(daemon_base, self.tmp, name, self.ctl, (self.zp, self.bp), **(daemon_overrides or {}))
        self.sim_cfg = configure(sim_base, self.tmp, name, self.zp, (self.ctl,), **(sim_overrides or {}))
        self.bridge_cfg = configure(ROOT / "configs/bridge.toml", self.tmp, name, self.bp, (self.ctl,), **(bridge_overrides or {}))
        self.current_on_s = float(tomllib.loads(self.sim_cfg.read_text())["disturbance"]["current_on_s"])  # the plant's clock
        self.keys = bus.Keys(name)
        self.src, self.seq = f"bench-{free_port()}", 0  # setpoints published by the measurement itself
        self.status: list[tuple[float, dict]] = []
        self.bridge_status: list[tuple[float, dict]] = []
        self.sim: list[tuple[float, dict]] = []
        self.truth: list[tuple[float, tuple, tuple]] = []  # (monotonic, eta, nu)
        self.daemon = self.plant = self.bridge = None
        self.session = None
        try:
            self.daemon = Process(["controller", "--config", str(self.daemon_cfg)])
            self.plant = self.start_plant()
            self.bridge = self.start_bridge()
            self.session = open_session(ZenohConfig(listen=(), connect=tuple(f"tcp/127.0.0.1:{p}" for p in (self.ctl, self.zp, self.bp)),
                                                    config_file=None))
            for key, out in ((self.keys.status, self.status), (self.keys.bridge_status, self.bridge_status),
                             (self.keys.sim_status, self.sim)):
                self.session.declare_subscriber(key, lambda s, out=out: out.append((time.monotonic(), bus.decode_map(s.payload.to_bytes()))))
            self.session.declare_subscriber(self.keys.truth, self._on_truth)
            wait_for(lambda: self.status and self.status[-1][1].get("nav_last_ms") is not None, 60, "nav from the bridge at the daemon")
        except BaseException:
            self.close()
            raise

    def plant_time(self) -> float | None:
        """The plant's clock (s since it started) in its newest status."""
        return self.sim[-1][1]["t_sim"] if self.sim else None

    def arm_before_the_current(self) -> None:
        """`setpoint arm`, and check the face's current was not on yet (it turns an unheld vehicle)."""
        r = self.cli("arm")
        if r.returncode != 0:
            raise RuntimeError(f"arm refused: {r.stdout} {r.stderr}")
        t = wait_for(self.plant_time, 5, "the plant's status")
        if t >= self.current_on_s:
            raise AssertionError(f"armed at {t:.1f} s of the plant's clock, after its current came on ({self.current_on_s:g} s): "
                                 "the chain started too slowly, and the current moved the vehicle before it was held")

    def _on_truth(self, sample) -> None:
        n = bus.decode_nav(sample.payload.to_bytes())
        self.truth.append((time.monotonic(), n.eta, n.nu))

    def start_plant(self, *extra: str) -> Process:
        return Process(["sim", "--mavlink", f"tcpin:127.0.0.1:{self.mp}", "--config", str(self.sim_cfg), *self.plant_args, *extra])

    def start_bridge(self) -> Process:
        return Process(["bridge", "--mavlink", f"tcp:127.0.0.1:{self.mp}", "--config", str(self.bridge_cfg)])

    def cli(self, *args, timeout: float = 120.0):
        import subprocess
        import sys

        return subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", args[0], "--vehicle", self.name,
                               "--connect", f"tcp/127.0.0.1:{self.ctl}", *args[1:]], cwd=ROOT, capture_output=True, text=True,
                              timeout=timeout)

    def close(self) -> None:
        for p in (self.bridge, self.daemon, self.plant):
            if p is not None:
                p.stop()
        if self.session is not None:
            self.session.close()


def measure_goto(chain: ArduSubChain, north: float, east: float, yaw_deg: float = 0.0, hold_s: float = 15.0,
                 timeout_s: float = 90.0, depth: float | None = None) -> dict:
    """Send a goto and measure it from the truth until `hold_s` after it is within 5 cm (in 3-D with a depth).

    With `depth` (a 4-DOF chain) the goal is (N, E, D, psi) and the record adds the depth error
    D - depth over the move (from the goal on) and over the hold (mean, RMS, max |.|), and the
    heading's largest error over the move."""
    start = chain.truth[-1][1]
    four = depth is not None
    goal = (north, east, depth, math.radians(yaw_deg)) if four else (north, east, math.radians(yaw_deg))
    # the goal is published from here, so that t0 is when it went on the bus (the CLI's start-up is not in the times)
    chain.seq += 1
    env = bus.Envelope(chain.src, chain.seq, time.time())
    t0 = time.monotonic()
    chain.session.put(chain.keys.setpoint, bus.encode_goal(env, goal))
    _, st = wait_for(lambda: next(((t, s) for t, s in list(chain.status) if t >= t0 and (
        s.get("setpoint_id") == [env.src, env.seq] or (s.get("setpoint_refused") or {}).get("id") == [env.src, env.seq])), None),
        5, "the controller to take the goal")
    if st.get("setpoint_id") != [env.src, env.seq] or st["mode"] != "ACTIVE":
        raise RuntimeError(f"goto not taken: {st['mode']}: {(st.get('setpoint_refused') or {}).get('reason') or st['reason']}")
    pos = (lambda eta: (eta[0], eta[1], eta[2])) if four else (lambda eta: (eta[0], eta[1], 0.0))  # noqa: E731
    target = pos(goal)
    dist = lambda eta: math.dist(pos(eta), target)  # noqa: E731
    try:
        t5 = wait_for(lambda: next((t for t, eta, _ in reversed(chain.truth) if t > t0 and dist(eta) < 0.05), None),
                      timeout_s, "the vehicle within 5 cm of the goal")
    except AssertionError:
        st = chain.status[-1][1] if chain.status else {}
        modes = sorted({(s["mode"], s["reason"]) for t, s in chain.status if t >= t0})
        b = chain.bridge_status[-1][1] if chain.bridge_status else {}
        raise AssertionError(f"not within 5 cm of {goal} after {timeout_s:g} s: truth {chain.truth[-1][1]}, modes {modes}, "
                             f"last status error {st.get('error')} saturated {st.get('saturated')}, bridge "
                             f"{ {k: b.get(k) for k in ('vehicle_armed', 'vehicle_mode_name', 'other_pilot', 'failsafe', 'pilot_input')} }, "
                             f"bridge events {b.get('events')}") from None
    deadline = time.monotonic() + hold_s
    while time.monotonic() < deadline:
        time.sleep(0.05)
    samples = [(t, eta, nu) for t, eta, nu in list(chain.truth) if t >= t0]
    s0 = pos(start)
    d = [g - a for g, a in zip(target, s0)]
    length = math.hypot(*d) or 1.0
    u = [x / length for x in d]
    rel = [[a - b for a, b in zip(pos(eta), s0)] for _, eta, _ in samples]
    along = [sum(r * x for r, x in zip(p, u)) for p in rel]
    cross = [math.dist(p, [a * x for x in u]) for p, a in zip(rel, along)]
    first = lambda tol: next((t - t0 for t, eta, _ in samples if dist(eta) < tol), None)  # noqa: E731
    t5_first = first(0.05)
    hold = [(eta, nu) for t, eta, nu in samples if t >= t0 + t5_first + 2.0] if t5_first is not None else []
    sat_status = [s for t, s in chain.status if t >= t0 + 1.0 and t <= samples[-1][0] and s.get("mode") == "ACTIVE"]
    heading = lambda eta: math.degrees(abs(wrap_angle(eta[-1] - goal[-1])))  # noqa: E731
    out = {
        "distance_m": length,
        "t_10cm_s": first(0.10),
        "t_5cm_s": t5_first,
        "overshoot_m": max(0.0, max(along) - length),
        "cross_track_max_m": max(cross),
        "hold_rms_m": math.sqrt(sum(dist(e) ** 2 for e, _ in hold) / len(hold)) if hold else None,
        "heading_rms_deg": math.sqrt(sum(heading(e) ** 2 for e, _ in hold) / len(hold)) if hold else None,
        "heading_max_deg": max(heading(e) for e, _ in hold) if hold else None,
        "heading_move_max_deg": max(heading(eta) for _, eta, _ in samples),
        "peak_speed_m_s": max(math.hypot(nu[0], nu[1]) for _, _, nu in samples),
        "saturated_share": (sum(1 for s in sat_status if any(s.get("saturated", []))) / len(sat_status)) if sat_status else 0.0,
        "status_samples": len(sat_status),
        "min_fraction": min((s.get("fraction", 1.0) for s in sat_status), default=1.0),  # of the wrench delivered
        "t_5cm_entry_s": t5 - t0,
    }
    if four:
        for label, part in (("move", [eta for _, eta, _ in samples]), ("hold", [e for e, _ in hold])):
            err = [eta[2] - depth for eta in part]
            out[f"depth_{label}_mean_m"] = sum(err) / len(err) if err else None
            out[f"depth_{label}_rms_m"] = math.sqrt(sum(e * e for e in err) / len(err)) if err else None
            out[f"depth_{label}_max_m"] = max(abs(e) for e in err) if err else None
        out["peak_heave_m_s"] = max(abs(nu[2]) for _, _, nu in samples)
    return out


def _fmt(x, unit: str, scale: float = 1.0, digits: int = 3) -> str:
    return "-" if x is None else f"{x * scale:.{digits}g} {unit}"


GOTOS = ((2.0, 0.0), (10.0, 0.0), (0.0, 10.0))  # (north, east) m from the origin, heading 0: surge 2 m, surge 10 m, sway 10 m


DEPTH_GOTOS = ((0.0, 0.0, 10.0), (10.0, 0.0, 10.0))  # (north, east, depth): the dive 0 -> 10 m, then 10 m north at 10 m


def run_depth(gotos=DEPTH_GOTOS, hold_s: float = 15.0) -> dict:
    """The 4-DOF chain (the Heavy, phtrack holding depth in MANUAL): each goto measured in turn, from where the last ended."""
    import tempfile

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        chain = ArduSubChain(Path(tmp), f"bench{free_port()}", four_dof=True)
        try:
            chain.arm_before_the_current()
            wait_for(lambda: chain.truth, 10, "truth from the plant")
            for north, east, depth in gotos:
                results[(north, east, depth)] = measure_goto(chain, north, east, 0.0, hold_s, depth=depth)
        finally:
            chain.close()
    return results


def print_depth(results: dict) -> None:
    print("| 4 DOF (the Heavy) | who | to 5 cm | depth err move mean / RMS / max | depth err hold mean / RMS / max | "
          "heading hold RMS / max | heading move max | peak heave | saturated |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (n, e, d), m in results.items():
        what = f"dive to {d:g} m" if n == 0 and e == 0 else f"{math.hypot(n, e):g} m north at {d:g} m"
        mm = lambda k: _fmt(m[k], "mm", 1000, 2)  # noqa: E731
        print(f"| {what} | phtrack MANUAL | {_fmt(m['t_5cm_s'], 's')} | {mm('depth_move_mean_m')} / {mm('depth_move_rms_m')} / "
              f"{mm('depth_move_max_m')} | {mm('depth_hold_mean_m')} / {mm('depth_hold_rms_m')} / {mm('depth_hold_max_m')} | "
              f"{_fmt(m['heading_rms_deg'], 'deg')} / {_fmt(m['heading_max_deg'], 'deg')} | {_fmt(m['heading_move_max_deg'], 'deg')} | "
              f"{_fmt(m['peak_heave_m_s'], 'm/s')} | {100 * m['saturated_share']:.0f} % |")
    for mode, f in ARDUSUB_DEPTH.items():
        depth = "not held (rose 5.84 m in 60 s)" if f["depth_max_m"] is None else f"+-{f['depth_max_m'] * 1000:g} mm"
        print(f"| 10 m goto from 10 m (real SITL) | ArduSub {mode} | - | {depth} | - | {f['heading_rms_deg']:g} deg / "
              f"{f['heading_max_deg']:g} deg | - | - | - |")


def run(gotos=GOTOS, hold_s: float = 15.0, as_json: bool = False, depth: bool = True) -> int:
    import tempfile

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        chain = ArduSubChain(Path(tmp), f"bench{free_port()}")
        try:
            r = chain.cli("arm")
            if r.returncode != 0:
                raise RuntimeError(f"arm refused: {r.stdout} {r.stderr}")
            wait_for(lambda: chain.truth, 10, "truth from the plant")
            for north, east in gotos:
                chain.cli("goto", "0", "0", "0", "--wait", "--wait-timeout", "90")
                results[(north, east)] = measure_goto(chain, north, east, 0.0, hold_s)
        finally:
            chain.close()
    depth_results = run_depth(hold_s=hold_s) if depth else {}
    if as_json:
        print(json.dumps({**{f"{n:g},{e:g}": v for (n, e), v in results.items()},
                          **{f"{n:g},{e:g},depth {d:g}": v for (n, e, d), v in depth_results.items()}}, indent=1))
        return 0
    print("| goto | who | to 10 cm | to 5 cm | overshoot | cross-track max | hold RMS | heading RMS | peak speed | saturated |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (n, e), m in results.items():
        d = math.hypot(n, e)
        what = f"{d:g} m {'north (surge)' if e == 0 else 'east (sway)' if n == 0 else ''}"
        print(f"| {what} | phtrack | {_fmt(m['t_10cm_s'], 's')} | {_fmt(m['t_5cm_s'], 's')} | {_fmt(m['overshoot_m'], 'mm', 1000, 2)} | "
              f"{_fmt(m['cross_track_max_m'], 'mm', 1000, 2)} | {_fmt(m['hold_rms_m'], 'mm', 1000)} | {_fmt(m['heading_rms_deg'], 'deg')} | "
              f"{_fmt(m['peak_speed_m_s'], 'm/s')} | {100 * m['saturated_share']:.0f} % |")
        g = GUIDED.get(d, {}) if e == 0 else {}
        if g:
            print(f"| {d:g} m | ArduSub GUIDED | {_fmt(g.get('t_10cm_s'), 's')} | {_fmt(g.get('t_5cm_s'), 's')} | "
                  f"{_fmt(g.get('overshoot_m'), 'mm', 1000)} | - | {_fmt(g.get('hold_rms_m'), 'mm', 1000)} | "
                  f"{_fmt(g.get('heading_rms_deg'), 'deg')} | {_fmt(g.get('peak_speed_m_s'), 'm/s')} | - |")
    if depth_results:
        print()
        print_depth(depth_results)
    return 0
