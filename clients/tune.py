"""`phtrack tune --vehicle V`: certified PH gains and reference limits for a real vehicle.

The shell around `service.tuning` (the method and its reasons are there and in
docs/tuning.md): reads the vehicle file (a shipped one or `phtrack identify`'s), the nav
noise (a sim file's [nav], or flags), writes a controller TOML from a base file with the
gains, the reference model's and the envelope's limits, the nav rate, delay and gain range
it was certified for, checks that file loads as the daemon would load it, and prints the
report. Exit 0 tuned; 1 the target cannot be met (the reason is printed); 2 bad input, or a
model no real vehicle has (service.tuning.implausible; --force tunes it anyway).
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
from pathlib import Path

import numpy as np

from service import validate
from service.config import ConfigError, load_daemon, load_vehicle, read_toml
from service.stability import SPEED_MARGIN
from service.tuning import NavNoise, TuneError, Tuning, TuneSpec, implausible, tune

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BASE = ROOT / "configs" / "controller.toml"
NOISE_KEYS = (("position_m", "position_std_m", 1.0), ("heading_rad", "heading_std_deg", math.pi / 180.0),
              ("velocity_m_s", "velocity_std_m_s", 1.0), ("yaw_rate_rad_s", "yaw_rate_std_deg_s", math.pi / 180.0),
              ("depth_m", "depth_std_m", 1.0), ("heave_velocity_m_s", "heave_velocity_std_m_s", 1.0))


def noise_from_file(path: Path) -> NavNoise:
    """The [nav] noise of a sim file (configs/sim*.toml): the sensors the plant simulates."""
    nav = read_toml(path).get("nav")
    if not isinstance(nav, dict):
        raise ConfigError(f"{path}: no [nav] section (--noise takes a sim file, e.g. configs/sim.realistic.toml)")
    values = {}
    for field, key, unit in NOISE_KEYS:
        v = nav.get(key, 0.0)
        problem = validate.in_range(v, 0.0, 1e3)
        if problem:
            raise ConfigError(f"{path}: [nav] {key} {problem}, got {v!r}")
        values[field] = float(v) * unit
    return NavNoise(**values)


# ----------------------------------------------------------------------------- the controller file


_HEADER = re.compile(r"^\s*\[\[?\s*[A-Za-z_][\w.\-\" ]*\]\]?\s*(#.*)?$", re.M)  # a table header, not an array row


def _value_span(text: str, start: int) -> int:
    """End of the TOML value starting at `start` (an array may span lines and hold comments and
    strings), before any comment after it."""
    if text[start] == "[":
        depth, i = 0, start
        while i < len(text):
            c = text[i]
            if c == "#":  # a comment inside the array: to the end of its line
                i = text.find("\n", i)
                i = len(text) if i < 0 else i
                continue
            if c in "\"'":
                j = text.find(c, i + 1)
                i = len(text) if j < 0 else j + 1
                continue
            depth += {"[": 1, "]": -1}.get(c, 0)
            if depth == 0:
                return i + 1
            i += 1
        return len(text)
    m = re.compile(r'"[^"\n]*"|[^\s#]+').match(text, start)
    return m.end() if m else start


def set_key(text: str, section: str, key: str, value: str, note: str | None = None) -> str:
    """`key = value` in `[section]` of a TOML text (the key must be there); the line's comment
    is kept, or replaced by `note` (the base's comment may describe the value replaced)."""
    head = next((h for h in _HEADER.finditer(text)
                 if h.group(0).split("#")[0].strip().strip("[]").strip() == section), None)
    if head is None:
        raise ConfigError(f"the base file has no [{section}]")
    nxt = _HEADER.search(text, head.end())
    end = nxt.start() if nxt else len(text)
    m = re.compile(rf"^[ \t]*{re.escape(key)}[ \t]*=[ \t]*", re.M).search(text, head.end(), end)
    if m is None:
        raise ConfigError(f"the base file has no [{section}] {key}")
    stop = _value_span(text, m.end())
    eol = text.find("\n", stop)
    eol = len(text) if eol < 0 else eol
    if note is None:
        return text[:m.end()] + value + text[stop:]
    # the old comment may continue on indented comment-only lines: they go with it
    cont = re.compile(r"\n[ \t]{8,}#[^\n]*")
    while (c := cont.match(text, eol)) is not None:
        eol = c.end()
    return text[:m.end()] + value + note + text[eol:]


def set_header_note(text: str, section: str, note: str) -> str:
    """The comment on a `[section]` header line, replaced."""
    # with the old comment's continuation lines (indented, comment only)
    return re.sub(rf"^\[{re.escape(section)}\][^\n]*(\n[ \t]{{8,}}#[^\n]*)*", lambda _: f"[{section}]".ljust(30) + note,
                  text, count=1, flags=re.M)


def _num(x: float) -> str:
    t = f"{x:.5g}"
    return t if any(c in t for c in ".en") else t + ".0"


def _vec(xs) -> str:
    return "[" + ", ".join(_num(float(x)) for x in xs) + "]"


def _mat(a: np.ndarray) -> str:
    return "[" + ", ".join(_vec(row) for row in a) + "]"


def controller_toml(base: Path, out: Path, vehicle_path: Path, name: str, t: Tuning, spec: TuneSpec,
                    rate_hz: float | None, command: str = "phtrack tune") -> str:
    """The base controller file with what tuning chose; every other key as the base has it
    (its opening comment, which describes its own gains, is replaced)."""
    text = re.sub(r"\A(#[^\n]*\n)+", "", base.read_text())
    doc = read_toml(base)
    g, r = t.gains, t.reference
    n = len(g.K2)
    rel = Path(os.path.relpath(vehicle_path.resolve(), out.resolve().parent)).as_posix()
    if rel.startswith("../../"):  # far from the file: say where it is
        rel = vehicle_path.resolve().as_posix()
    at_speed = ""
    if t.speed is not None:
        at_speed = (f",\n# at speed (steady motion up to {t.speed.horizontal:.3g} m/s"
                    + (f", heave {t.speed.heave:.3g} m/s" if n == 4 else "")
                    + f", yaw {math.degrees(t.speed.yaw_rate):.3g} deg/s: {spec.speed_margin:g} x the reference's limits)")
    stamp = (f"# The controller daemon for {name}: `phtrack controller --config {out.name}`. Every key is required.\n"
             f"# Written by `{command}`\n# from {base.name}, whose other keys it keeps.\n"
             f"# Gains by `phtrack tune` (service/tuning.py, docs/tuning.md): certified at {spec.nav_rate_hz:g} Hz nav with "
             f"{spec.delay_s * 1e3:g} ms delay\n# ({spec.delay_factor:g}x that with margin) over {spec.ranges()}{at_speed}, "
             f"drag_at = {t.drag_at};\n# worst spectral radius {t.spectral_radius:.4f}, delay margin "
             f"{(t.delay_margin_s or 0) * 1e3:.0f} ms; bandwidth {', '.join(f'{w:.3g}' for w in t.omega)} rad/s.\n")
    text = stamp + text
    ctl = doc.get("controller", {})
    rate = rate_hz if rate_hz is not None else max(float(ctl.get("rate_hz", spec.nav_rate_hz)), spec.nav_rate_hz)
    for key, value, note in (
            ("name", f'"{name}"', "bus prefix: phtrack/<name>/..."), ("vehicle", f'"{rel}"', "the vehicle file" if rel.startswith("/") else "relative to this file"),
            ("rate_hz", _num(rate), f"loop rate; the gains need >= {t.min_stable_rate_hz} Hz of nav"),
            ("nav_rate_hz", _num(spec.nav_rate_hz), "the nav rate the gains are certified at"),
            ("nav_delay_s", _num(spec.delay_s), "s, nav age at use plus the command path (certified)"),
            ("plant_gain", _vec(spec.gain_range), "delivered / commanded wrench: the range certified"),
            ("drag_range", _vec(spec.drag_range), "the vehicle's drag / the file's D(nu): the range certified"
             + ("" if t.speed is None else " (at speed)")),
            ("mass_range", _vec(spec.mass_range), "the vehicle's M / the file's: the range certified")):
        text = set_key(text, "controller", key, value, "    # " + note)
    text = set_header_note(text, "gains", "# by phtrack tune: a triple pole at -bandwidth per DOF (docs/tuning.md)")
    for key, value, note in (("K2", g.K2, "m w^2 / 2 (eq 22)"), ("K3", g.K3, "1 / m (eq 22)"),
                             ("D2", g.D2, "w / K2 (eqs 21, 24)"), ("D3", g.D3, "0: z3 integrates the position error (eq 23)")):
        text = set_key(text, "gains", key, _vec(value), "    # " + note)
    text = set_key(text, "gains", "drag_at", f'"{t.drag_at}"',
                   "    # eq (19)'s D(nu) nu at the measured nu (the paper) | the reference's nu* (docs/law.md)"
                   + ("" if t.drag_note is None else ": tune's choice, the measured form is not certified"))
    text = set_key(text, "gains.Dd", "linear", _mat(g.Dd.linear), "    # 2 m w" + (" - D_linear" if t.drag_at == "reference" else ""))
    text = set_key(text, "gains.Dd", "speed", _mat(np.zeros((n, n))))
    text = set_header_note(text, "reference_model", "# limits by phtrack tune: the fastest goto within the thrust share")
    wd = doc.get("watchdog", {})
    text = set_key(text, "watchdog", "nav_timeout_s", _num(max(float(wd.get("nav_timeout_s", 0.0)), 10.0 / spec.nav_rate_hz)),
                   "    # nav older than this -> FAILSAFE (at least 10 nav periods)")
    refm = {"omega": r.omega, "v_max": r.v_max, "a_max": r.a_max, "r_max_deg_s": math.degrees(r.r_max),
            "r_acc_max_deg_s2": math.degrees(r.r_acc_max)}
    if r.heave_v_max is not None:
        refm.update(heave_v_max=r.heave_v_max, heave_a_max=r.heave_a_max)
    env = doc.get("envelope", {})
    for key, value in refm.items():
        text = set_key(text, "reference_model", key, _num(value), "    # by tune" if key != "omega" else
                       "    # rad/s: the slowest horizontal loop's bandwidth")
        if key != "omega":  # the envelope must hold the reference (the daemon checks it)
            text = set_key(text, "envelope", key, _num(max(float(env.get(key, 0.0)), float(_num(value)))))
    return text


# ----------------------------------------------------------------------------- report


def report(vehicle, t: Tuning, spec: TuneSpec) -> str:
    dof = vehicle.dof
    lines = [f"{vehicle.name}: nav {spec.nav_rate_hz:g} Hz, delay {spec.delay_s * 1e3:g} ms, {spec.ranges()}, current "
             f"{spec.current_m_s:g} m/s" + ("" if not spec.robust else f", drag_at = {t.drag_at}"),
             "| DOF | bandwidth rad/s | closed-loop poles (near rest) | settling 2 % | limited by | K2 | K3 | D2 | D3 | Dd |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for i, d in enumerate(dof):
        poles = ", ".join(f"{z.real:.3g}" + (f"{z.imag:+.2g}j" if abs(z.imag) > 1e-3 * abs(z) else "") for z in t.poles[i])
        lines.append(f"| {d} | {t.omega[i]:.3g} | {poles} | {t.settling_s()[i]:.2f} s | {t.limited_by[i]} | "
                     f"{t.gains.K2[i]:.4g} | {t.gains.K3[i]:.4g} | {t.gains.D2[i]:.4g} | {t.gains.D3[i]:.4g} | "
                     f"{t.gains.Dd.linear[i, i]:.4g} |")
    dm = f"over {t.delay_margin_cap_s * 1e3:.0f} ms" if t.delay_margin_s is None else f"{t.delay_margin_s * 1e3:.0f} ms"
    where = f"gain {t.worst_gain:.3g}"
    if t.worst_motion is not None:
        where += (f", drag {t.worst_drag:.3g}, mass {t.worst_mass:.3g}, nu [" + ", ".join(f"{x:.3g}" for x in t.worst_motion)
                  + "]")
    if t.drag_note:
        lines.append(t.drag_note)
    if t.speed is not None:
        lines.append(f"certified at speed: steady motion up to {t.speed.horizontal:.3g} m/s"
                     + (f", heave {t.speed.heave:.3g} m/s" if vehicle.n == 4 else "")
                     + f", yaw {math.degrees(t.speed.yaw_rate):.3g} deg/s ({spec.speed_margin:g} x the reference's limits"
                     + ("" if t.speed_factors == (1.0, 1.0, 1.0) else
                        "; the limits lowered to " + ", ".join(f"{k} {100 * f:.0f} %" for k, f in
                                                              zip(("horizontal", "heave", "yaw"), t.speed_factors)
                                                              if f < 1.0) + " of the thrust's, to be certified")
                     + ")")
    lines += [f"certificate: worst spectral radius {t.spectral_radius:.4f} at {spec.nav_rate_hz:g} Hz ({where}); "
              f"{t.margin_radius:.5f} at {spec.delay_factor:g} x the delay; minimum stable rate "
              f"{t.min_stable_rate_hz if t.min_stable_rate_hz is not None else 'none'} Hz; delay margin {dm}",
              "command noise per thruster (std, from nav noise): " + ", ".join(
                  f"{th.name} {f:.3g} N ({p:.1f} %)" for th, f, p in zip(vehicle.thrusters, t.noise_n, t.noise_pct))
              + f"; bound {100 * spec.noise_fraction:g} % of each thruster's limit",
              "capacity per DOF (alone): " + ", ".join(f"{d} {c:.0f}" for d, c in zip(dof, t.capacity)),
              f"reference model: omega {t.reference.omega:.3g} rad/s, v_max {t.reference.v_max:.3g} m/s, a_max "
              f"{t.reference.a_max:.3g} m/s^2, r_max {math.degrees(t.reference.r_max):.3g} deg/s, r_acc_max "
              f"{math.degrees(t.reference.r_acc_max):.3g} deg/s^2"
              + ("" if t.reference.heave_v_max is None else
                 f", heave {t.reference.heave_v_max:.3g} m/s, {t.reference.heave_a_max:.3g} m/s^2")
              + f" ({100 * spec.share:g} % of capacity against the current)",
              f"fastest goto the limits allow: {spec.goto_m:g} m in {t.goto_s:.1f} s (reference within 5 cm), "
              f"a {spec.turn_deg:g} deg turn in {t.turn_s:.1f} s (within 1 deg)"]
    return "\n".join(lines)


def as_dict(vehicle, t: Tuning, spec: TuneSpec) -> dict:
    return {"vehicle": vehicle.name, "dof": list(vehicle.dof), "nav_rate_hz": spec.nav_rate_hz, "delay_s": spec.delay_s,
            "gain_range": list(spec.gain_range), "bandwidth": list(t.omega), "limited_by": list(t.limited_by),
            "settling_s": list(t.settling_s()),
            "gains": {"K2": t.gains.K2.tolist(), "K3": t.gains.K3.tolist(), "D2": t.gains.D2.tolist(),
                      "D3": t.gains.D3.tolist(), "Dd_linear": t.gains.Dd.linear.tolist()},
            "spectral_radius": t.spectral_radius, "margin_radius": t.margin_radius,
            "min_stable_rate_hz": t.min_stable_rate_hz, "delay_margin_s": t.delay_margin_s,
            "noise_n": list(t.noise_n), "noise_pct": list(t.noise_pct), "noise_bound_pct": 100 * spec.noise_fraction,
            "reference": {k: getattr(t.reference, k) for k in ("omega", "v_max", "a_max", "r_max", "r_acc_max",
                                                               "heave_v_max", "heave_a_max")},
            "goto_s": t.goto_s, "turn_s": t.turn_s, "drag_at": t.drag_at, "drag_note": t.drag_note,
            "drag_range": list(spec.drag_range), "mass_range": list(spec.mass_range),
            "speed": None if t.speed is None else t.speed.as_dict(), "speed_factors": list(t.speed_factors),
            "worst": {"gain": t.worst_gain, "drag": t.worst_drag, "mass": t.worst_mass,
                      "motion": None if t.worst_motion is None else list(t.worst_motion)}}


# ----------------------------------------------------------------------------- CLI


def _pos(what, lo, hi, unit="", lo_open=True):
    return validate.arg(lambda v: validate.in_range(v, lo, hi, unit, lo_open), what)


def add_parser(sub) -> None:
    p = sub.add_parser("tune", help="certified PH gains and reference limits for a vehicle, nav rate, delay and noise")
    p.add_argument("--vehicle", type=Path, required=True, help="vehicle TOML (configs/vehicles/, or phtrack identify's)")
    p.add_argument("--nav-rate", type=_pos("nav rate", 1.0, 10_000.0, " Hz"), default=50.0, metavar="HZ",
                   help="rate of new nav at the law, Hz (default 50, ArduSub's)")
    p.add_argument("--delay-ms", type=_pos("delay", 0.0, 1000.0, " ms", lo_open=False), default=60.0, metavar="D",
                   help="nav age at use plus the command path, ms (default 60)")
    p.add_argument("--gain-range", nargs=2, type=_pos("plant gain", 0.0, 10.0), default=(0.5, 2.0), metavar=("LO", "HI"),
                   help="delivered / commanded wrench, 0 < LO <= 1 <= HI <= 10 (default 0.5 2)")
    p.add_argument("--drag-range", nargs=2, type=_pos("drag scale", 0.0, 100.0), default=(0.1, 3.0), metavar=("LO", "HI"),
                   help="the vehicle's drag / the file's, certified: 0 < LO <= 1 <= HI (default 0.1 3)")
    p.add_argument("--mass-range", nargs=2, type=_pos("mass scale", 0.0, 100.0), default=(0.5, 2.0), metavar=("LO", "HI"),
                   help="the vehicle's mass matrix / the file's, certified: 0 < LO <= 1 <= HI (default 0.5 2)")
    p.add_argument("--speed-margin", type=_pos("speed margin", 0.0, 10.0, lo_open=False), default=SPEED_MARGIN, metavar="F",
                   help=f"certify steady motion up to the reference's speed limits times F (default {SPEED_MARGIN:g}; "
                        "0: about rest only)")
    p.add_argument("--drag-at", choices=("auto", "measured", "reference"), default="auto",
                   help="eq (19)'s drag term at the measured nu or the reference's (default auto: measured if it is "
                        "certified at the full speed limits, else reference)")
    p.add_argument("--force", action="store_true", help="tune a model outside the plausible bounds anyway")
    p.add_argument("--noise", type=Path, metavar="SIM_TOML", help="take the nav noise from a sim file's [nav]")
    p.add_argument("--position-std", type=_pos("std", 0.0, 100.0, " m", False), metavar="M", help="nav position noise, m")
    p.add_argument("--heading-std-deg", type=_pos("std", 0.0, 90.0, " deg", False), metavar="DEG")
    p.add_argument("--velocity-std", type=_pos("std", 0.0, 10.0, " m/s", False), metavar="M_S")
    p.add_argument("--yaw-rate-std-deg", type=_pos("std", 0.0, 90.0, " deg/s", False), metavar="DEG_S")
    p.add_argument("--depth-std", type=_pos("std", 0.0, 100.0, " m", False), metavar="M", help="4 DOF")
    p.add_argument("--heave-velocity-std", type=_pos("std", 0.0, 10.0, " m/s", False), metavar="M_S", help="4 DOF")
    p.add_argument("--current", type=_pos("current", 0.0, 5.0, " m/s", False), default=0.2, metavar="M_S",
                   help="design water current the reference limits leave thrust for, m/s (default 0.2)")
    target = p.add_mutually_exclusive_group()
    target.add_argument("--bandwidth", nargs="+", type=_pos("bandwidth", 0.0, 1000.0, " rad/s"), metavar="W",
                        help="closed-loop bandwidth, rad/s: one for every DOF or one per DOF (default: as fast as the "
                             "certificate and the noise bound allow)")
    target.add_argument("--settling", nargs="+", type=_pos("settling time", 0.0, 1e4, " s"), metavar="S",
                        help="2 %% settling time of the loop near rest, s: one, or one per DOF")
    p.add_argument("--noise-fraction", type=_pos("noise fraction", 0.0, 1.0), default=0.05, metavar="F",
                   help="noise-driven command std per thruster / its limit (default 0.05)")
    p.add_argument("--share", type=_pos("share", 0.0, 1.0), default=0.7, metavar="F",
                   help="of each DOF's thrust the reference may plan to use (default 0.7)")
    p.add_argument("--r-max-deg", type=_pos("yaw rate", 0.0, 360.0, " deg/s"), default=30.0, metavar="DEG_S",
                   help="cap on the reference's yaw rate, deg/s (default 30)")
    p.add_argument("--r-acc-max-deg", type=_pos("yaw acceleration", 0.0, 3600.0, " deg/s^2"), default=30.0, metavar="DEG_S2",
                   help="cap on the reference's yaw acceleration, deg/s^2 (default 30)")
    p.add_argument("--base", type=Path, default=DEFAULT_BASE, help="controller TOML to start from (default configs/controller.toml)")
    p.add_argument("--rate", type=_pos("rate", 1.0, 10_000.0, " Hz"), default=None,
                   help="the daemon's loop rate_hz (default: the base file's, at least the nav rate)")
    p.add_argument("--name", default=None, help="bus name of the vehicle (default: the vehicle file's name)")
    p.add_argument("--out", type=Path, default=None, help="controller TOML to write (default: print the report only)")
    p.add_argument("--json", action="store_true", help="the report as JSON")
    p.set_defaults(func=_main)


def _spec(args, vehicle) -> TuneSpec:
    lo, hi = args.gain_range
    if not lo <= 1.0 <= hi:
        raise ConfigError(f"--gain-range: must have LO <= 1 <= HI, got {lo:g} {hi:g}")
    for option, (a, b) in (("--drag-range", args.drag_range), ("--mass-range", args.mass_range)):
        if not a <= 1.0 <= b:
            raise ConfigError(f"{option}: must have LO <= 1 <= HI, got {a:g} {b:g}")
    noise = noise_from_file(args.noise) if args.noise else NavNoise()
    flags = {"position_m": args.position_std, "heading_rad": args.heading_std_deg and math.radians(args.heading_std_deg),
             "velocity_m_s": args.velocity_std, "yaw_rate_rad_s": args.yaw_rate_std_deg and math.radians(args.yaw_rate_std_deg),
             "depth_m": args.depth_std, "heave_velocity_m_s": args.heave_velocity_std}
    noise = NavNoise(**{k: (getattr(noise, k) if v is None else float(v)) for k, v in flags.items()})
    n = vehicle.n
    per = args.bandwidth or args.settling
    bandwidth = None
    if per is not None:
        if len(per) not in (1, n):
            raise ConfigError(f"--{'bandwidth' if args.bandwidth else 'settling'}: one value or {n} "
                              f"({', '.join(vehicle.dof)}), got {len(per)}")
        per = list(per) * (n if len(per) == 1 else 1)
        from service.tuning import SETTLE_X
        bandwidth = tuple(per) if args.bandwidth else tuple(SETTLE_X / s for s in per)
    return TuneSpec(nav_rate_hz=args.nav_rate, delay_s=args.delay_ms / 1e3, gain_range=(lo, hi), noise=noise,
                    current_m_s=args.current, bandwidth=bandwidth, noise_fraction=args.noise_fraction, share=args.share,
                    r_max=math.radians(args.r_max_deg), r_acc_max=math.radians(args.r_acc_max_deg),
                    drag_range=tuple(float(x) for x in args.drag_range), mass_range=tuple(float(x) for x in args.mass_range),
                    speed_margin=args.speed_margin or None, drag_at=None if args.drag_at == "auto" else args.drag_at)


def _main(args) -> int:
    try:
        vehicle = load_vehicle(args.vehicle)
        spec = _spec(args, vehicle)
        if args.out is not None and not args.base.is_file():
            raise ConfigError(f"--base {args.base}: no such file")
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    problems = implausible(vehicle)
    if problems and not args.force:
        for line in problems:
            print(f"error: implausible model: {line}", file=sys.stderr)
        print("tune: refusing a model no real vehicle has (docs/tuning.md, \"Plausible models\"); identify again "
              "(at depth: `phtrack identify --depth`), or --force", file=sys.stderr)
        return 2
    for line in problems:
        print(f"warning: implausible model (--force): {line}", file=sys.stderr)
    try:
        result = tune(vehicle, spec)
    except TuneError as e:
        print(f"tune: cannot meet the target: {e}", file=sys.stderr)
        return 1
    print(json.dumps(as_dict(vehicle, result, spec)) if args.json else report(vehicle, result, spec))
    if args.out is not None:
        command = "phtrack " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["tune"] else "phtrack tune"
        text = controller_toml(args.base, args.out, args.vehicle, args.name or vehicle.name, result, spec, args.rate, command)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(text)
        try:
            load_daemon(tmp)  # what the daemon will read: refuse to leave a file it would refuse
        except ConfigError as e:
            tmp.unlink()
            print(f"error: the tuned file would not load: {e}", file=sys.stderr)
            return 2
        tmp.replace(args.out)
        if not args.json:
            print(f"wrote {args.out}")
    return 0
