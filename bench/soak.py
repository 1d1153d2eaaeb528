"""`phtrack bench soak --minutes N`: the daemon and the plant in real time for N minutes.

The shipped configs (configs/controller.toml at 1 kHz, configs/sim.toml) run as two
processes on loopback Zenoh; this process arms the controller and sends a new goal every
20 s (a 3 m square with heading changes), re-arming if it ever fails safe. Every 10 s it
samples the daemon's status (period error p50/p99/max over the last 5 s, missed
deadlines, compute) and the RSS of both processes from /proc. Printed: one row a minute,
then the RSS growth and its slope after a warm-up (the first 2 minutes, or a fifth of
the run if shorter) by least squares, the period-error trend (first vs last fifth) and
the mode changes. Verdict "no growth": RSS after warm-up grows < 512 KiB and its slope
stays < 5 KiB/min, in both processes.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from clients.launch import ROOT, controller, daemon_config, free_port, sim, sim_config, wait_for
from service import bus
from service.config import ZenohConfig
from service.transport import open_session

SAMPLE_S = 10.0
GOAL_S = 20.0
SQUARE = ((3.0, 0.0, 0.0), (3.0, 3.0, 90.0), (0.0, 3.0, 180.0), (0.0, 0.0, 270.0))
GROWTH_LIMIT_KIB, SLOPE_LIMIT_KIB_MIN = 512, 5.0  # below ~7 MiB a day


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return -1


def slope(xs, ys) -> float:
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    den = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / den if den > 0 else 0.0


def _cli(name: str, ctl: int, *args: str) -> int:
    return subprocess.run([sys.executable, "-m", "service.cli", "setpoint", args[0], "--vehicle", name,
                           "--connect", f"tcp/127.0.0.1:{ctl}", *args[1:]], cwd=ROOT, capture_output=True).returncode


def run(minutes: float, out=print) -> dict:
    name = f"soak{int(time.time()) % 10**6}"
    tmp = Path(tempfile.mkdtemp(prefix="phtrack-soak-"))
    ctl, plant_port = free_port(), free_port()
    d = controller(daemon_config(tmp, name, ctl, plant_port))
    p = sim(sim_config(tmp, name, plant_port, ctl))
    keys = bus.Keys(name)
    session = open_session(ZenohConfig(listen=(), connect=(f"tcp/127.0.0.1:{ctl}",), config_file=None))
    status: list[dict] = []
    sub = session.declare_subscriber(keys.status, lambda s: status.append(bus.decode_map(s.payload.to_bytes())))  # noqa: F841
    samples, modes, rearms = [], {}, 0
    try:
        wait_for(lambda: status and status[-1].get("nav_last_ms") is not None, 30, "the daemon to hear the plant")
        if _cli(name, ctl, "arm") != 0:
            raise RuntimeError("could not arm")
        t0 = time.monotonic()
        next_goal, next_sample, k = t0, t0 + SAMPLE_S, 0
        while time.monotonic() - t0 < minutes * 60.0:
            now = time.monotonic()
            if d.proc.poll() is not None or p.proc.poll() is not None:
                raise RuntimeError(f"a process died: daemon {d.proc.poll()}, plant {p.proc.poll()}")
            if now >= next_goal:
                if status and status[-1]["mode"] in ("STANDBY", "FAILSAFE"):
                    rearms += 1
                    _cli(name, ctl, "disarm")
                    _cli(name, ctl, "arm")
                n, e, psi = SQUARE[k % len(SQUARE)]
                _cli(name, ctl, "goto", str(n), str(e), str(psi))
                k += 1
                next_goal += GOAL_S
            if now >= next_sample:
                s = status[-1]
                modes[s["mode"]] = modes.get(s["mode"], 0) + 1
                row = {"t_min": (now - t0) / 60.0, "daemon_rss_kib": rss_kib(d.proc.pid), "plant_rss_kib": rss_kib(p.proc.pid),
                       "period_p50_us": s["period_error_us"]["p50"], "period_p99_us": s["period_error_us"]["p99"],
                       "period_max_us": s["period_error_us"]["max"], "compute_p99_us": s["compute_us"]["p99"],
                       "ticks": s["ticks"], "missed": s["missed_deadlines"], "mode": s["mode"]}
                samples.append(row)
                if len(samples) % max(1, int(60 / SAMPLE_S)) == 0:
                    out(f"{row['t_min']:6.1f} min  daemon {row['daemon_rss_kib'] / 1024:6.1f} MiB  plant "
                        f"{row['plant_rss_kib'] / 1024:6.1f} MiB  period p50/p99/max {row['period_p50_us']:.0f}/"
                        f"{row['period_p99_us']:.0f}/{row['period_max_us']:.0f} us  missed {row['missed']}  {row['mode']}")
                next_sample += SAMPLE_S
            time.sleep(0.05)
    finally:
        session.close()
        p.stop()
        d.stop()
    return summarise(samples, minutes, modes, rearms)


def summarise(samples: list[dict], minutes: float, modes: dict, rearms: int) -> dict:
    warm = min(2.0, minutes / 5.0)
    after = [r for r in samples if r["t_min"] >= warm] or samples
    fifth = max(1, len(samples) // 5)
    res = {"minutes": minutes, "samples": len(samples), "warmup_min": warm, "modes_sampled": modes, "rearms": rearms}
    for proc in ("daemon", "plant"):
        ys = [r[f"{proc}_rss_kib"] for r in after]
        res[f"{proc}_rss_kib"] = {"start": ys[0], "end": ys[-1], "max": max(ys), "growth": max(ys) - ys[0],
                                  "slope_kib_per_min": slope([r["t_min"] for r in after], ys)}
    res["period_p99_us"] = {"first_fifth_median": statistics.median(r["period_p99_us"] for r in samples[:fifth]),
                            "last_fifth_median": statistics.median(r["period_p99_us"] for r in samples[-fifth:]),
                            "worst": max(r["period_p99_us"] for r in samples)}
    res["period_max_us_worst"] = max(r["period_max_us"] for r in samples)
    ticks = samples[-1]["ticks"] - samples[0]["ticks"]
    res["missed_pct"] = 100.0 * (samples[-1]["missed"] - samples[0]["missed"]) / ticks if ticks else None
    res["no_growth"] = all(res[f"{p}_rss_kib"]["growth"] < GROWTH_LIMIT_KIB and
                           res[f"{p}_rss_kib"]["slope_kib_per_min"] < SLOPE_LIMIT_KIB_MIN for p in ("daemon", "plant"))
    return res


def main(minutes: float, json_out: bool = False) -> int:
    res = run(minutes, out=(lambda s: None) if json_out else (lambda s: print(s, flush=True)))
    if json_out:
        print(json.dumps(res))
        return 0 if res["no_growth"] else 1
    for proc in ("daemon", "plant"):
        r = res[f"{proc}_rss_kib"]
        print(f"{proc} RSS after {res['warmup_min']:.1f} min warm-up: {r['start'] / 1024:.1f} -> {r['end'] / 1024:.1f} MiB, "
              f"growth {r['growth']} KiB, slope {r['slope_kib_per_min']:+.1f} KiB/min")
    pe = res["period_p99_us"]
    print(f"period error p99 (5 s windows): first fifth {pe['first_fifth_median']:.0f} us, last fifth "
          f"{pe['last_fifth_median']:.0f} us, worst {pe['worst']:.0f} us; worst single period error "
          f"{res['period_max_us_worst']:.0f} us; missed {res['missed_pct']:.3f} %")
    print(f"modes sampled {res['modes_sampled']}, re-arms {res['rearms']}")
    print("verdict:", "no growth" if res["no_growth"] else "GROWTH")
    return 0 if res["no_growth"] else 1
