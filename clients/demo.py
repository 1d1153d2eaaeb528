"""`phtrack demo`: the paper's manoeuvre on the real processes, over Zenoh on loopback.

Starts the plant (`phtrack sim --lockstep`), the controller daemon (clock = "lockstep")
and a recorder as subprocesses; a scripted guidance client (`phtrack setpoint arm`, then
`phtrack setpoint path configs/demo_path.csv`) gives the manoeuvre; the plant is run to
120 s of simulated time while progress is shown; then the recording is turned into the
paper's seven figures, `summary.json` and the summary table. Every child is stopped on
success, failure and Ctrl-C.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from clients.launch import ROOT, Process, daemon_config, free_port, sim_config, wait_for
from clients.record import written_seqs
from plant_sim.config import load_sim
from service import bus
from service.config import ZenohConfig
from service.transport import open_session

PATH_FILE = ROOT / "configs" / "demo_path.csv"
DEMO_SKIP = ("truth", "cmd/thrusters")  # keys the demo's recording leaves out (see run_demo)


@dataclass(frozen=True)
class Scenario:
    """Which plant and controller files the demo runs, and at what rate."""

    controller: Path
    sim: Path
    rate_hz: float | None  # None: the sim file's nav rate (one tick per nav sample in lockstep)
    skip: tuple[str, ...]  # keys the recording leaves out
    overrides: tuple[tuple[str, str], ...] = ()  # controller file keys for the demo's run


# paper: the paper's ideal case (exact model, no noise, nav every tick), Appendix gains at 500 Hz; its
# nav has no noise, so truth is left out (the same numbers). realistic: noise, latency, 50 Hz nav, 20 %
# mismatch, varying current and waves (configs/sim*.realistic.toml), gains by `phtrack tune`; truth is
# recorded, and the errors are the truth's (clients/record.run_from_log).
SCENARIOS = {
    "paper": Scenario(ROOT / "configs" / "controller.toml", ROOT / "configs" / "sim.toml", 500.0, DEMO_SKIP),
    "realistic": Scenario(ROOT / "configs" / "controller.realistic.toml", ROOT / "configs" / "sim.realistic.toml", None,
                          ("cmd/thrusters",)),
    "bluerov2-realistic": Scenario(ROOT / "configs" / "controller.bluerov2.realistic.toml",
                                   ROOT / "configs" / "sim.bluerov2.realistic.toml", None, ("cmd/thrusters",),
                                   (("envelope.radius_m", "100.0"),)),  # the paper's path goes 62 m from home
}


def _cli(name: str, ports, *args: str) -> subprocess.CompletedProcess:
    connect = [x for p in ports for x in ("--connect", f"tcp/127.0.0.1:{p}")]
    return subprocess.run([sys.executable, "-m", "clients.cli", "setpoint", args[0], "--vehicle", name, *connect,
                           "--timeout", "10", *args[1:]], cwd=ROOT, capture_output=True, text=True, timeout=60)


def run_demo(out: Path, rate_hz: float | None, t_end: float, quiet: bool = False, scenario: str = "paper") -> dict:
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    sc = SCENARIOS[scenario]
    if rate_hz is None:
        rate_hz = sc.rate_hz if sc.rate_hz is not None else load_sim(sc.sim).nav.rate_hz
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="phtrack-demo-"))
    name = f"demo{int(time.time() * 1000) % 10**6}"
    ctl, plant, rec = free_port(), free_port(), free_port()
    rate = f"{rate_hz:.1f}"
    dcfg = daemon_config(work, name, ctl, plant, base=sc.controller, extra_connect=(rec,),
                         **{"controller.clock": '"lockstep"', "controller.rate_hz": rate,
                            "controller.nav_rate_hz": rate, "status.publish_reference": "true", **dict(sc.overrides)})
    scfg = sim_config(work, name, plant, ctl, base=sc.sim, extra_connect=(rec,), **{"nav.rate_hz": rate})
    log = out / "demo.mcap"
    children: list[Process] = []
    session = None
    t0 = time.monotonic()
    try:
        # the recorder first, listening: the daemon and the plant connect to it as they
        # start, so it hears the very first exchange
        # all but truth (the demo's nav has no noise: the same numbers) and cmd/thrusters (the wrench spread
        # over the thrusters): 40 % of the samples, and of the file
        recorder = Process(["record", str(log), "--vehicle", name, "--listen", f"tcp/127.0.0.1:{rec}",
                            "--connect", f"tcp/127.0.0.1:{ctl}", "--connect", f"tcp/127.0.0.1:{plant}",
                            *(a for k in sc.skip for a in ("--exclude", k))], prefix=("nice", "-n", "10"))
        children.append(recorder)
        wait_for(lambda: any("recording" in ln for ln in recorder.lines) or recorder.proc.poll() is not None, 30, "the recorder")
        daemon = Process(["controller", "--config", str(dcfg)])
        sim = Process(["sim", "--lockstep", "--config", str(scfg)])
        children += [daemon, sim]
        keys = bus.Keys(name)
        session = open_session(ZenohConfig(listen=(), connect=(f"tcp/127.0.0.1:{ctl}", f"tcp/127.0.0.1:{plant}"), config_file=None))
        status, sim_status = [], []
        session.declare_subscriber(keys.status, lambda s: status.append(bus.decode_map(s.payload.to_bytes())))
        session.declare_subscriber(keys.sim_status, lambda s: sim_status.append(bus.decode_map(s.payload.to_bytes())))
        # per recorded key, the newest sample this session heard (the recorder must have written as much): a ring
        # of one, kept by Zenoh itself, so no Python runs per sample (a callback per sample cost this process ~20 %
        # of a core, which the lockstep pair needs)
        last = {k: session.declare_subscriber(f"{keys.prefix}/{k}", zenoh.handlers.RingChannel(1))
                for k in ("nav", "cmd/wrench", "reference", "setpoint", "status", "sim/status", "truth") if k not in sc.skip}

        def alive():
            for c in children:
                if c.proc.poll() is not None:
                    raise RuntimeError(f"`phtrack {' '.join(c.proc.args[3:5])}` exited ({c.proc.returncode}):\n{c.output()[-2000:]}")
            return True

        say(f"demo ({scenario}: {sc.controller.name}, {sc.sim.name}): starting the plant, the controller "
            f"({rate_hz:g} Hz, lockstep) and a recorder on loopback Zenoh")
        wait_for(lambda: alive() and status and status[-1].get("nav_last_ms") is not None, 30, "the first nav at the controller")
        for args in (("arm",), ("path", str(PATH_FILE))):
            r = _cli(name, (ctl, plant), *args)
            if r.returncode != 0:
                raise RuntimeError(f"phtrack setpoint {' '.join(args)}: {r.stdout}{r.stderr}")
            say(f"guidance: phtrack setpoint {' '.join(args)}: {r.stdout.strip()}")
        reply = next(iter(session.get(keys.sim_control, payload=bus.pack({**bus.envelope("demo", 1, time.time()), "cmd": "run",
                                                                           "t_end": t_end}), timeout=5.0)))
        if reply.ok is None:
            raise RuntimeError("the plant did not take the run command")
        t_run = time.monotonic()
        last_print = 0.0
        while True:
            alive()
            s = sim_status[-1] if sim_status else {}
            if s.get("t_end") == t_end and s.get("done"):
                break
            if time.monotonic() - last_print > 2.0 and s:
                last_print = time.monotonic()
                wall = time.monotonic() - t_run
                mode = status[-1]["mode"] if status else "?"
                say(f"  t = {s['t_sim']:6.1f} / {t_end:g} s simulated   {wall:5.1f} s wall   "
                    f"speed-up {s['t_sim'] / max(wall, 1e-9):4.1f}x   {mode}")
            if time.monotonic() - t_run > 600:
                raise RuntimeError("the lockstep run did not finish in 10 minutes")
            time.sleep(0.05)
        run_wall = time.monotonic() - t_run
        final_status = status[-1]
        newest = {f"{keys.prefix}/{k}": smp.payload.to_bytes() for k, sub in last.items()
                  if (smp := sub.try_recv()) is not None}
        _wait_written(recorder, written_seqs(newest))
        recorder.stop()
        say(f"demo: {t_end:g} s simulated in {run_wall:.1f} s ({t_end / run_wall:.1f}x real time); plotting")
        from clients.record import plot

        summary = plot(log, out)
        summary.update({
            "wall_s": time.monotonic() - t0,
            "run_wall_s": run_wall,
            "speed_up": t_end / run_wall,
            "control_rate_hz": rate_hz,
            "clock": "lockstep",
            "scenario": scenario,
            **_saturation(log, name, rate_hz),
            "loop": {"compute_us": final_status.get("compute_us"), "compute_cpu_us": final_status.get("compute_cpu_us"),
                     "ticks": final_status.get("ticks")},
            "final_mode": final_status.get("mode"),
        })
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        c = summary["loop"]["compute_us"] or {}
        sat = ", ".join(f"{d} {p:.2f} %" for d, p in zip(summary["dof"], summary["saturated_pct"]))
        say(f"saturated for {summary['saturated_time_s']:.2f} s ({sat} of ticks); daemon compute per tick p50 {c.get('p50', 0):.0f} us, "
            f"p99 {c.get('p99', 0):.0f} us; {summary['wall_s']:.1f} s wall in all")
        say(f"wrote 7 figures, summary.json and demo.mcap to {out}")
        return summary
    finally:
        if session is not None:
            session.close()
        for c in children:
            c.stop()
        shutil.rmtree(work, ignore_errors=True)


def _wait_written(recorder: Process, heard: dict[str, int], timeout: float = 10.0) -> None:
    """Until the recorder says (SIGUSR1 -> a `written {...}` line) it has written, per key, a sample
    at least as new as the one this session heard last: the last nav and command are in the log."""
    def caught_up():  # the answer to the previous poll's question, then ask again
        said = [ln for ln in list(recorder.lines) if ln.startswith("written ")]
        if said and all(json.loads(said[-1][len("written "):]).get(k, -1) >= seq for k, seq in heard.items()):
            return True
        recorder.proc.send_signal(signal.SIGUSR1)
        return False

    wait_for(caught_up, timeout, "the recorder to write the run's last samples", interval=0.05)


def _saturation(log: Path, name: str, rate_hz: float) -> dict:
    """Time with any DOF saturated, and per DOF the share of ticks it was (cmd/wrench's flags)."""
    from clients.record import read_log

    _, samples = read_log(log, frozenset({"cmd/wrench"}))
    key = bus.Keys(name).cmd_wrench
    n, ticks, per = 0, 0, None
    for _, k, p in samples:
        if k == key:
            try:
                sat = bus.decode_wrench(p).saturated
            except bus.BusError:
                continue
            per = [0] * len(sat) if per is None else per
            ticks += 1
            n += any(sat)
            for i, x in enumerate(sat):
                per[i] += bool(x)
    return {"saturated_time_s": n / rate_hz, "saturated_pct": [100.0 * x / max(ticks, 1) for x in (per or [])]}


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="the paper's manoeuvre on the real processes over Zenoh, in lockstep")
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--scenario", choices=tuple(SCENARIOS), default="paper",
                   help="paper (default: the paper's ideal case, Appendix gains), realistic (noise, latency, 50 Hz nav, "
                        "mismatch, current and waves; tuned gains), bluerov2-realistic")
    p.add_argument("--rate", type=float, default=None,
                   help="control rate, Hz (default: 500 for paper, whose gains need >= 352; else the nav rate)")
    p.add_argument("--t-end", type=float, default=120.0, help="simulated seconds (default 120)")
    p.set_defaults(func=_main)


def _main(args) -> int:
    try:
        summary = run_demo(args.out, args.rate, args.t_end, scenario=args.scenario)
    except KeyboardInterrupt:
        print("demo: interrupted; children stopped", file=sys.stderr)
        return 130
    except (RuntimeError, AssertionError, ValueError) as e:
        print(f"demo: FAILED: {e}", file=sys.stderr)
        return 1
    return 1 if summary.get("diverged") else 0
