"""The `phtrack` command: one entry point, one subcommand per job.

The outermost shell: it dispatches to the daemon (service), the plant (plant_sim), the
clients and the benches, importing each only when its subcommand runs; nothing imports it.

Exit codes: 0 success; 1 the check failed (mismatch, unstable rate); 2 bad input or usage.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from service import validate
from service.config import CONFIG_DIR, PAPER_CONTROLLER, PAPER_VEHICLE


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (what is wrong and where to look), exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _number_in(what: str, lo: float, hi: float, unit: str = "", lo_open: bool = False):
    """An argparse type: a number in [lo, hi] (or (lo, hi]), else a one-line error naming the range."""
    return validate.arg(lambda v: validate.in_range(v, lo, hi, unit, lo_open), what)


_minutes = _number_in("minutes", 0.0, 10_000.0, lo_open=True)
_positive_rate = validate.arg(validate.rate, "rate")
_delay_ms = _number_in("delay", 0.0, 1000.0, " ms")
_plant_gain = _number_in("plant gain", 0.0, 10.0, lo_open=True)


class _GainRange(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        lo, hi = values
        if lo > hi:
            parser.error(f"{option_string}: LO must not exceed HI, got {lo:g} {hi:g}")
        setattr(namespace, self.dest, (lo, hi))


def _add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicle", type=Path, default=PAPER_VEHICLE, help="vehicle TOML (default: the paper ROV)")
    p.add_argument("--controller", type=Path, default=PAPER_CONTROLLER, help="controller TOML (default: Appendix I gains)")


def cmd_law_check(args) -> int:
    from service.config import load_controller, load_vehicle
    from service.law import make_params
    from service.lawcheck import check, load_cases

    from service.config import ConfigError

    vehicle, ctl = load_vehicle(args.vehicle), load_controller(args.controller)
    cases = load_cases(args.file, vehicle.n)
    try:
        params = make_params(vehicle.model, ctl.gains)
    except ValueError as e:
        raise ConfigError(f"{args.controller}: [gains]: {e} ({vehicle.n} DOF: {', '.join(vehicle.dof)}, {args.vehicle})") from None
    results = check(cases, params)
    if args.emit:
        for r in results:
            print(json.dumps({"case": r.index, "tau_c": list(r.tau_c), "z3_dot": list(r.z3_dot)}))
        return 0
    compared = [r for r in results if r.rel_error]
    if not compared:
        print(f"{args.file}: no case carries tau_c or z3_dot; nothing to compare (use --emit)", file=sys.stderr)
        return 1
    worst = max(compared, key=lambda r: max(r.rel_error.values()))
    worst_err = max(worst.rel_error.values())
    worst_key = max(worst.rel_error, key=worst.rel_error.get)
    if worst_err > args.tolerance:
        bad = sum(1 for r in compared if max(r.rel_error.values()) > args.tolerance)
        print(
            f"FAIL: {bad} of {len(compared)} cases exceed relative error {args.tolerance:g}; "
            f"worst case {worst.index} ({worst_key}): {worst_err:.3e}",
            file=sys.stderr,
        )
        return 1
    print(f"ok: {len(compared)} cases match, worst relative error {worst_err:.3e} (case {worst.index}, {worst_key})")
    return 0


def cmd_stability(args) -> int:
    import math

    from service.allocation import make_allocator
    from service.config import load_controller, load_vehicle
    from service.stability import Speeds, certify, reach_of

    vehicle, ctl = load_vehicle(args.vehicle), load_controller(args.controller)
    rate = args.rate if args.rate is not None else ctl.rate_hz
    delay_s = args.delay_ms / 1e3
    lo, hi = args.gain_range
    speed = None
    if args.speed is not None:
        heave = (args.speed if args.heave_speed is None else args.heave_speed) if vehicle.n == 4 else 0.0
        speed = Speeds(horizontal=args.speed, heave=heave, yaw_rate=math.radians(args.yaw_rate_deg))
    # at speed, a motion the thrusters cannot hold is saturation's, not the linear loop's: left out
    reach = reach_of(make_allocator(vehicle.thrusters, dof=vehicle.dof)) if speed is not None else None
    cert = certify(vehicle.model, ctl.gains, rate, delay_s=delay_s, gain_range=(lo, hi), drag_range=args.drag_range,
                   mass_range=args.mass_range, speed=speed, reach=reach, with_delay_margin=True)
    if args.json:
        print(json.dumps(cert.as_dict()))
    else:
        verdict = "stable" if cert.stable else "UNSTABLE"
        loop = f"{args.delay_ms:g} ms nav delay, plant gain {lo:g}" + ("" if lo == hi else f"-{hi:g}")
        for what, (a, b) in (("drag", args.drag_range), ("mass", args.mass_range)):
            if (a, b) != (1.0, 1.0):
                loop += f", {what} {a:g}" + ("" if a == b else f"-{b:g}")
        if speed is not None:
            loop += (f", steady motion up to {speed.horizontal:g} m/s" + (f", heave {speed.heave:g} m/s" if vehicle.n == 4 else "")
                     + f", yaw {args.yaw_rate_deg:g} deg/s ({ctl.gains.drag_at} drag)")
        where = f"gain {cert.worst_gain:.3g}"
        if cert.robust:
            where += (f", drag {cert.worst_drag:.3g}, mass {cert.worst_mass:.3g}, nu ["
                      + ", ".join(f"{x:.3g}" for x in cert.worst_motion) + "]")
        none = "none (the continuous-time loop is not stable)" if delay_s == 0.0 else "none (no rate is stable with this delay)"
        fmin = none if cert.min_stable_rate_hz is None else f"{cert.min_stable_rate_hz} Hz"
        print(f"{vehicle.name} with {ctl.path.name}: at {rate:g} Hz, {loop}: worst spectral radius "
              f"{cert.spectral_radius:.6f} at {where} ({verdict}, margin {cert.margin:.4f})")
        same = "" if delay_s == 0.0 and lo == hi == 1.0 and not cert.robust else (
            " (same delay and gain range)" if not cert.robust else " (same delay and gain range, at the worst drag, mass and motion)")
        print(f"minimum stable rate: {fmin}{same}")
        dm = cert.delay_margin_s
        dm_text = "over 1000 ms" if dm is None else "none (unstable without delay)" if dm == 0.0 else f"{dm * 1e3:.1f} ms"
        print(f"delay margin at {rate:g} Hz (worst gain of the range{'' if not cert.robust else ', drag, mass and motion'}): "
              f"{dm_text}")
        if (delay_s, (lo, hi)) != (ctl.nav_delay_s, ctl.plant_gain):
            print(f"note: {ctl.path.name} states nav_delay_s = {ctl.nav_delay_s:g}, plant_gain = "
                  f"[{ctl.plant_gain[0]:g}, {ctl.plant_gain[1]:g}] (the daemon certifies those; "
                  f"--delay-ms and --gain-range set them here)")
        if (tuple(args.drag_range), tuple(args.mass_range)) != (tuple(ctl.drag_range), tuple(ctl.mass_range)):
            print(f"note: {ctl.path.name} states drag_range = [{ctl.drag_range[0]:g}, {ctl.drag_range[1]:g}], mass_range = "
                  f"[{ctl.mass_range[0]:g}, {ctl.mass_range[1]:g}] (--drag-range and --mass-range set them here)")
    return 0 if cert.stable else 1


def cmd_paper(args) -> int:
    import numpy as np

    from clients.figures import write_figures
    from service.casestudy import format_table, run_case_study, summarise
    from service.config import load_controller, load_vehicle
    from service.stability import certify

    vehicle, ctl = load_vehicle(args.vehicle), load_controller(args.controller)
    cert = certify(vehicle.model, ctl.gains, args.rate)
    if not cert.stable:
        print(
            f"warning: {args.rate:g} Hz is below the minimum stable rate ({cert.min_stable_rate_hz} Hz) "
            f"of these gains (spectral radius {cert.spectral_radius:.4f}); expect divergence",
            file=sys.stderr,
        )
    t0 = time.perf_counter()
    run = run_case_study(vehicle, ctl, args.rate)
    wall = time.perf_counter() - t0
    summary = summarise(run)
    summary["wall_s"] = wall
    summary["stability"] = cert.as_dict()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savetxt(out / "timeseries.csv", run.data, delimiter=",", fmt="%.10g", header=",".join(run.columns), comments="")
    figures = write_figures(run, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"paper case study: {vehicle.name}, control {run.control_rate_hz:g} Hz, plant RK4 {run.plant_rate_hz:g} Hz, "
          f"120 s simulated in {wall:.2f} s wall")
    print(format_table(summary))
    print(f"wrote {len(figures)} figures, timeseries.csv and summary.json to {out}")
    return 1 if summary["diverged"] else 0


def cmd_controller(args) -> int:
    from service.daemon import main as daemon_main

    return daemon_main(args.config)


def cmd_sim(args) -> int:
    from plant_sim.process import main as sim_main

    return sim_main(args.config, lockstep=args.lockstep, mavlink=args.mavlink, prearm_failure=args.prearm_failure,
                    params=args.param)


def cmd_bridge(args) -> int:
    from clients.bridge import main as bridge_main

    return bridge_main(args.mavlink, str(args.config))


def cmd_bench(args) -> int:
    if args.what == "core":
        from bench import core

        return core.main(json_out=args.json)
    if args.what == "soak":
        from bench import soak

        return soak.main(args.minutes, json_out=args.json)
    if args.what == "ardusub":
        from bench import ardusub

        return ardusub.run(as_json=args.json)
    from bench import daemon

    return daemon.main(json_out=args.json, seconds=args.seconds, load=args.load, rates=args.rate or daemon.DEFAULT_RATES)


def _load_count(text: str) -> int:
    """bench --load: a whole number of busy processes (bench.daemon.load_count says which)."""
    from bench.daemon import load_count

    try:
        n = int(text)
    except ValueError:
        n = text
    problem = load_count(n)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"{problem}, got {text}")
    return n


def _bench_rate(text: str) -> float:
    from bench.daemon import rate_problem

    return validate.arg(rate_problem, "rate")(text)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="phtrack", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("law-check", help="check the law against golden vectors")
    p.add_argument("file", type=Path)
    p.add_argument("--emit", action="store_true", help="print tau_c and z3_dot of every case as JSON lines")
    p.add_argument("--tolerance", type=validate.arg(validate.tolerance), default=1e-9,
                   help="max relative error, 0-1 (default 1e-9)")
    _add_model_args(p)
    p.set_defaults(func=cmd_law_check)

    p = sub.add_parser("stability", help="stability certificate of the sampled loop")
    _add_model_args(p)
    p.add_argument("--rate", type=_positive_rate, default=None, help="loop rate in Hz (default: the controller file's rate_hz)")
    p.add_argument("--delay-ms", type=_delay_ms, default=0.0, metavar="D",
                   help="nav (measurement) delay in ms, 0-1000 (default 0)")
    p.add_argument("--gain-range", nargs=2, type=_plant_gain, default=(1.0, 1.0), metavar=("LO", "HI"), action=_GainRange,
                   help="plant gain range certified: delivered / commanded wrench, 0 < LO <= HI <= 10 (default 1 1)")
    p.add_argument("--drag-range", nargs=2, type=_number_in("drag scale", 0.0, 100.0, lo_open=True), default=(1.0, 1.0),
                   metavar=("LO", "HI"), action=_GainRange,
                   help="the vehicle's drag / the file's D(nu), certified: 0 < LO <= HI <= 100 (default 1 1)")
    p.add_argument("--mass-range", nargs=2, type=_number_in("mass scale", 0.0, 100.0, lo_open=True), default=(1.0, 1.0),
                   metavar=("LO", "HI"), action=_GainRange,
                   help="the vehicle's mass matrix / the file's, certified: 0 < LO <= HI <= 100 (default 1 1)")
    p.add_argument("--speed", type=_number_in("speed", 0.0, 100.0, " m/s"), default=None, metavar="V",
                   help="also certify steady straight motion up to V m/s in each horizontal direction, with the reference "
                        "moving with it (default: about rest only)")
    p.add_argument("--heave-speed", type=_number_in("heave speed", 0.0, 100.0, " m/s"), default=None, metavar="W",
                   help="with --speed, 4 DOF: steady heave up to W m/s (default V)")
    p.add_argument("--yaw-rate-deg", type=_number_in("yaw rate", 0.0, 3600.0, " deg/s"), default=0.0, metavar="R",
                   help="with --speed: steady turns up to R deg/s, on the spot and at V (default 0)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_stability)

    p = sub.add_parser("paper", help="reproduce the paper's case study (Section VI) in-process")
    _add_model_args(p)
    p.add_argument("--out", default="out/paper", help="output folder (default out/paper)")
    p.add_argument("--rate", type=_positive_rate, default=1000.0, help="control rate in Hz (default 1000)")
    p.set_defaults(func=cmd_paper)

    p = sub.add_parser("controller", help="run the controller daemon")
    p.add_argument("--config", type=Path, default=CONFIG_DIR / "controller.toml", help="daemon TOML (default configs/controller.toml)")
    p.set_defaults(func=cmd_controller)

    p = sub.add_parser("sim", help="run the software-in-the-loop plant")
    p.add_argument("--config", type=Path, default=CONFIG_DIR / "sim.toml", help="plant TOML (default configs/sim.toml)")
    p.add_argument("--lockstep", action="store_true", help="advance in step with a lockstep controller (deterministic)")
    p.add_argument("--mavlink", default=None, action="append", metavar="URL",
                   help="speak MAVLink as an ArduSub vehicle on URL (e.g. tcpin:127.0.0.1:5760) instead of the phtrack bus; "
                        "repeat for more links (docs/ardusub_face.md)")
    p.add_argument("--param", default=None, action="append", metavar="NAME=VALUE",
                   help="with --mavlink: an ArduSub parameter of the face (FS_PILOT_INPUT, FS_GCS_TIMEOUT, SIM_NAV_DELAY_MS, ...)")
    p.add_argument("--prearm-failure", default=None, metavar="TEXT",
                   help="with --mavlink: refuse arming as a failing pre-arm check (= --param SIM_PREARM_FAIL=TEXT)")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("bridge", help="drive an ArduSub vehicle over MAVLink")
    p.add_argument("--mavlink", required=True, metavar="URL", help="pymavlink connection, e.g. tcp:127.0.0.1:5760")
    p.add_argument("--config", type=Path, default=CONFIG_DIR / "bridge.toml")
    p.set_defaults(func=cmd_bridge)

    from clients.setpoint import add_parser as add_setpoint

    add_setpoint(sub)
    from clients.record import add_parsers as add_record
    from clients.demo import add_parser as add_demo

    add_record(sub)
    add_demo(sub)
    from clients.replay import add_parser as add_replay

    add_replay(sub)
    from clients.view import add_parser as add_view

    add_view(sub)
    from clients.identify import add_parser as add_identify

    add_identify(sub)
    from clients.tune import add_parser as add_tune

    add_tune(sub)
    from clients.fuzz import add_parser as add_fuzz

    add_fuzz(sub)
    from clients.router import add_router

    add_router(sub)
    from clients.fleet import add_parser as add_fleet

    add_fleet(sub)
    from clients.fleet_config import add_parser as add_fleet_config

    add_fleet_config(sub)

    p = sub.add_parser("bench", help="benchmarks")
    p.add_argument("what", choices=["core", "daemon", "soak", "ardusub"])
    p.add_argument("--json", action="store_true")
    p.add_argument("--seconds", type=validate.arg(validate.duration), default=30.0,
                   help="daemon: seconds per rate (default 30)")
    p.add_argument("--load", type=_load_count, default=None, metavar="N",
                   help="daemon: N busy processes beside the loop, each rate run with realtime on and off "
                        "(0: no load; default: neither, the config as shipped)")
    p.add_argument("--rate", type=_bench_rate, action="append", default=None, metavar="HZ",
                   help="daemon: a loop rate to run, 60-5000 Hz; repeat for more (default 100, 500, 1000)")
    p.add_argument("--minutes", type=_minutes, default=30.0, help="soak: minutes to run (default 30)")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    from service.config import ConfigError
    from service.lawcheck import VectorFileError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, VectorFileError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
