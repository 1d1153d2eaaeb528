"""`phtrack bench daemon`: the controller daemon's timing, measured from outside and inside.

For each rate (100, 500, 1000 Hz; 30 s each by default) a real daemon runs on loopback
Zenoh; this process publishes nav at the same rate (a vehicle at rest, armed and holding)
and receives the commands. Reported: period error (p50/p99/max), missed deadlines,
compute per tick, the age of the nav sample each tick used (all from the daemon's
status; p50 the median of the 5 s windows, p99/max the worst window), and the
nav-publish -> command-receive latency over Zenoh (p50/p99, matched by the command's
nav_seq), beside the bare zenoh-python round trip measured in the same run with an echo
process. The daemon's path has two transport legs plus the wait for the next tick, so the
ratio is e2e p50 / (bare round trip p50 + half a period).

Below the Appendix gains' minimum stable rate (352 Hz) the daemon refuses them, so the
100 Hz run uses softer gains (K2 = [100, 100, 60], stable from 52 Hz): the loop timing
does not depend on the gains.

With `--load N` (`phtrack bench daemon --load 2`) N busy processes (`while True: pass`,
SCHED_OTHER, nice 0) run beside the loop for the whole bench, and every rate runs twice,
realtime on (the daemon's `[realtime] policy = "fifo"`, priority 20, lock_memory) and off
(`policy = "other"`, no mlockall), same rate and duration, printed side by side with whether the daemon was
granted real time (its status field `realtime`). The bare round trip is then measured
before the load starts: the ratio says what the load costs the daemon's path against a
quiet transport. The bench's own threads (the nav publisher and its Zenoh threads; not its
main thread, which starts the daemons) run SCHED_FIFO at priority 10 under --load when
the process may, in both columns alike, so the load delays the daemon and not the
instrument; priority 10 is below the daemon's 20, so the bench never preempts its tick.

Every run also reports the host's steal over its window (bench/host.py: the busiest CPU's
share of time the hypervisor gave to others, when nothing in the guest runs): on a VM a
missed-deadline figure means little without it.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench import host
from clients.launch import controller, daemon_config, free_port, wait_for
from service import bus, validate
from service.config import ZenohConfig
from service.transport import open_session

TARGETS = {"missed_pct": 0.5, "period_p99_us": 300.0, "compute_p99_us": 100.0, "latency_ratio": 1.5}
SOFT_GAINS = {"gains.K2": "[100.0, 100.0, 60.0]"}
# at 1 kHz under a load of one busy process per core, realtime on (issue 13)
LOAD_TARGETS = {"missed_pct": 0.5, "period_p99_us": 300.0, "latency_ratio": 1.5}
# realtime on: the tick thread SCHED_FIFO 20 and mlockall (as configs/controller.toml ships); off: neither
REALTIME = {"on": {"realtime.policy": '"fifo"', "realtime.priority": "20", "realtime.lock_memory": "true"},
            "off": {"realtime.policy": '"other"', "realtime.priority": "0", "realtime.lock_memory": "false"}}
BENCH_FIFO_PRIORITY = 10  # the bench's own threads under --load: below the daemon's 20
MAX_LOAD = 256
DEFAULT_RATES = (100.0, 500.0, 1000.0)

# one busy process: normal priority whatever the parent runs at (a bench under `chrt -f`
# must not hand its load SCHED_FIFO), and it dies with its parent (PR_SET_PDEATHSIG), so
# a bench killed by a signal that skips its `finally` leaves no spinning process behind
BUSY = """\
import ctypes, os, signal, sys
os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
try:
    os.setpriority(os.PRIO_PROCESS, 0, 0)
except OSError:
    pass
ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)
if os.getppid() != int(sys.argv[1]):
    sys.exit(0)
while True:
    pass
"""


def load_count(n) -> str | None:
    """--load: a whole number of busy processes, 0 (no load) to MAX_LOAD; None if acceptable."""
    if isinstance(n, bool) or not isinstance(n, int):
        return f"must be in [0, {MAX_LOAD}] and a whole number"
    return validate.in_range(n, 0, MAX_LOAD)


def rate_problem(v) -> str | None:
    """--rate: a loop rate the bench can run (the soft gains are stable from 52 Hz); None if acceptable."""
    return validate.in_range(v, 60.0, 5000.0, " Hz")


@contextlib.contextmanager
def busy_load(n: int):
    """n busy processes at normal priority while the block runs; killed when it ends, however it ends."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(n):
            procs.append(subprocess.Popen([sys.executable, "-c", BUSY, str(os.getpid())], stdin=subprocess.DEVNULL))
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def fifo_threads(priority: int) -> bool:
    """SCHED_FIFO at `priority` for every thread of this process but the main one (which
    starts the daemons: a child inherits its creator's policy). Threads started later by a
    FIFO thread inherit it. False where the process may not (no CAP_SYS_NICE / RLIMIT_RTPRIO)."""
    main, ok = threading.main_thread().native_id, True
    for tid in os.listdir("/proc/self/task"):
        if int(tid) == main:
            continue
        try:
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:
            pass
        except PermissionError:
            ok = False
    return ok


def bare_round_trip(n: int = 2000, rate_hz: float = 500.0) -> np.ndarray:
    """Round-trip times (s) of a small payload to an echo process and back."""
    a, b = free_port(), free_port()
    echo = subprocess.Popen([sys.executable, "-m", "bench.echo", f"tcp/127.0.0.1:{b}", f"tcp/127.0.0.1:{a}", "60"],
                            stdout=subprocess.PIPE, text=True)
    s = open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{a}",), connect=(f"tcp/127.0.0.1:{b}",), config_file=None))
    got = {}
    done = threading.Event()

    def on_pong(sample):
        k = int.from_bytes(sample.payload.to_bytes()[:4], "little")
        got[k] = time.perf_counter()
        done.set()

    sub = s.declare_subscriber("bench/pong", on_pong)  # noqa: F841
    pub = s.declare_publisher("bench/ping")
    try:
        echo.stdout.readline()
        wait_for(lambda: (pub.put((0).to_bytes(4, "little") + b"x" * 80), time.sleep(0.05), 0 in got)[-1], 10, "the echo")
        sent = {}
        for k in range(1, n + 1):
            sent[k] = time.perf_counter()
            pub.put(k.to_bytes(4, "little") + b"x" * 80)
            time.sleep(1.0 / rate_hz)
        time.sleep(0.2)
        return np.array([got[k] - sent[k] for k in sent if k in got])
    finally:
        s.close()
        echo.kill()
        echo.wait()


def run_rate(rate_hz: float, seconds: float, realtime: str | None = None, bench_fifo: bool = False) -> dict:
    """One daemon at rate_hz for `seconds`. realtime: "on" | "off" overrides the daemon's
    [realtime] policy (None: the config as shipped); bench_fifo: this process's threads FIFO."""
    tmp = Path(tempfile.mkdtemp(prefix="phtrack-bench-"))
    ctl, peer = free_port(), free_port()
    name = f"bench{int(rate_hz)}"
    overrides = {"controller.rate_hz": f"{rate_hz:.1f}", "controller.nav_rate_hz": f"{rate_hz:.1f}"}
    if rate_hz < 352:
        overrides.update(SOFT_GAINS)
    if realtime is not None:
        overrides.update(REALTIME[realtime])
    d = controller(daemon_config(tmp, name, ctl, peer, **overrides))
    keys = bus.Keys(name)
    s = open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{peer}",), connect=(f"tcp/127.0.0.1:{ctl}",), config_file=None))
    statuses: list[dict] = []
    first_cmd: dict[int, float] = {}
    pub_t: dict[int, float] = {}

    def on_wrench(sample):
        t = time.perf_counter()
        w = bus.decode_wrench(sample.payload.to_bytes())
        if w.nav_seq >= 0 and w.nav_seq not in first_cmd:
            first_cmd[w.nav_seq] = t

    subs = [s.declare_subscriber(keys.cmd_wrench, on_wrench),  # noqa: F841
            s.declare_subscriber(keys.status, lambda smp: statuses.append(bus.decode_map(smp.payload.to_bytes())))]
    nav_pub = s.declare_publisher(keys.nav)
    src = f"bench-{time.monotonic_ns() % 10**9}"
    stop = threading.Event()
    th = None

    def publish_nav():
        # 0.5 % off the tick rate, as two unsynchronised clocks are: the phase between a
        # nav sample and the next tick sweeps the whole period during the run
        T = 1.0 / (rate_hz * 0.995)
        t0 = time.perf_counter()
        k = 0
        while not stop.is_set():
            k += 1
            delay = t0 + k * T - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            payload = bus.encode_nav(bus.Envelope(src, k, time.time()), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            pub_t[k] = time.perf_counter()
            nav_pub.put(payload)

    try:
        wait_for(lambda: statuses or d.proc.poll() is not None, 30, "the daemon's first status")
        if d.proc.poll() is not None:
            raise RuntimeError(d.output())
        th = threading.Thread(target=publish_nav, daemon=True)
        th.start()
        wait_for(lambda: statuses and statuses[-1].get("nav_last_ms") is not None, 5, "nav at the daemon")
        # after the session, its subscribers and the publisher thread exist (Zenoh's runtimes start lazily)
        fifo = fifo_threads(BENCH_FIFO_PRIORITY) if bench_fifo else None
        armed, reason = _arm(s, keys, src, 10.0 if bench_fifo else 0.0)
        if not armed and not bench_fifo:
            raise RuntimeError(f"the daemon refused to arm: {reason}")
        n0 = len(statuses)
        cpu0 = host.snapshot()
        time.sleep(seconds)
        stolen = host.max_steal(cpu0, host.snapshot())  # what the hypervisor took meanwhile: nothing in the guest ran
        stop.set()
        th.join(1)
        window = [x for x in statuses[n0:] if x["period_error_us"]["n"] > 0]
        last = window[-1]
        lat = np.array([first_cmd[k] - pub_t[k] for k in list(pub_t) if k in first_cmd])

        def agg(field):
            return {"p50": statistics.median(w[field]["p50"] for w in window),
                    "p99": max(w[field]["p99"] for w in window), "max": max(w[field]["max"] for w in window)}

        ticks = last["ticks"] - window[0]["ticks"]
        missed = last["missed_deadlines"] - window[0]["missed_deadlines"]
        return {
            "rate_hz": rate_hz,
            "seconds": seconds,
            "realtime": realtime,
            # the daemon's status field `realtime` (None: a daemon without it)
            "realtime_granted": last.get("realtime"),
            "bench_fifo": fifo,
            "armed": armed,
            "arm_reason": reason,
            "mode": last["mode"],
            "modes": sorted({w["mode"] for w in statuses[n0:]}),
            "ticks": ticks,
            "missed_deadlines": missed,
            "missed_pct": 100.0 * missed / max(1, ticks + missed),
            "period_error_us": agg("period_error_us"),
            "compute_us": agg("compute_us"),
            "compute_cpu_us": agg("compute_cpu_us"),
            "nav_age_ms": agg("nav_age_ms"),
            "latency_us": {"p50": float(np.percentile(lat, 50) * 1e6), "p99": float(np.percentile(lat, 99) * 1e6), "n": int(len(lat))},
            "gains": "soft (K2 = 100, 100, 60)" if rate_hz < 352 else "Appendix I",
            "steal_pct": 100.0 * stolen,  # the busiest CPU's share stolen by the host over the window (bench/host.py)
        }
    finally:
        stop.set()
        if th is not None:
            th.join(1)  # before the session closes under its put
        s.close()
        d.stop()


def _arm(s, keys, src: str, retry_s: float) -> tuple[bool, str]:
    """Arm the daemon; under load (retry_s > 0) again until it takes (a daemon without real time can be in
    FAILSAFE from a late nav sample when asked). (armed, the daemon's last reason)."""
    deadline, seq = time.monotonic() + retry_s, 0
    while True:
        seq += 1
        replies = list(s.get(keys.control, payload=bus.encode_control(bus.Envelope(src, seq, time.time()), "arm"), timeout=2.0))
        ans = next((bus.decode_map(r.ok.payload.to_bytes()) for r in replies if r.ok is not None), {"ok": False, "reason": "no reply"})
        if ans["ok"] or time.monotonic() >= deadline:
            return bool(ans["ok"]), str(ans.get("reason"))
        time.sleep(0.2)


def measure(rates=DEFAULT_RATES, seconds: float = 30.0, load: int | None = None) -> dict:
    """The bench. load None: the daemon as configured, one run per rate; load N (0 too): N busy
    processes beside it and two runs per rate, realtime on then off."""
    rtt = bare_round_trip()  # quiet: before any load
    bare = {"rtt_p50_us": float(np.percentile(rtt, 50) * 1e6), "rtt_p99_us": float(np.percentile(rtt, 99) * 1e6),
            "one_way_p50_us": float(np.percentile(rtt, 50) * 1e6 / 2)}
    runs = []
    with busy_load(load or 0):
        for r in rates:
            for rt in ((None,) if load is None else ("on", "off")):
                res = run_rate(r, seconds, realtime=rt, bench_fifo=load is not None)
                res["latency_ratio"] = res["latency_us"]["p50"] / (bare["rtt_p50_us"] + 0.5e6 / r)
                runs.append(res)
    out = {"bare_zenoh": bare, "runs": runs, "targets": TARGETS}
    if load is not None:
        out.update(load=load, cpus=os.cpu_count(), load_targets=LOAD_TARGETS)
    return out


def _granted(x: dict) -> str:
    g = x["realtime_granted"]
    return "?" if g is None else "yes" if g else "NO" if x["realtime"] == "on" else "no"


def _print_load(r: dict) -> None:
    b = r["bare_zenoh"]
    print(f"load: {r['load']} busy process{'es' if r['load'] != 1 else ''} at normal priority on {r['cpus']} cores; "
          f"bare zenoh-python round trip (quiet, before the load): p50 {b['rtt_p50_us']:.0f} us, p99 {b['rtt_p99_us']:.0f} us")
    fifo = {x["bench_fifo"] for x in r["runs"]}
    if fifo != {True}:
        print("note: the bench's own threads could not get SCHED_FIFO (not root?): the load also delays the "
              "bench's nav publisher and its e2e timestamps")
    print("| rate | realtime | granted | missed | period error us p50/p99/max | compute us p50/p99 | "
          "e2e us p50/p99 | ratio | host steal | modes |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for x in r["runs"]:
        pe, cp, lt = x["period_error_us"], x["compute_us"], x["latency_us"]
        print(f"| {x['rate_hz']:.0f} Hz | {x['realtime']} | {_granted(x)} | {x['missed_pct']:.2f} % | "
              f"{pe['p50']:.0f} / {pe['p99']:.0f} / {pe['max']:.0f} | {cp['p50']:.0f} / {cp['p99']:.0f} | "
              f"{lt['p50']:.0f} / {lt['p99']:.0f} | {x['latency_ratio']:.2f} | {x['steal_pct']:.1f} % | {', '.join(x['modes'])}"
              f"{'' if x['armed'] else ' (arm refused: ' + x['arm_reason'] + ')'} |")
    t = r["load_targets"]
    per_core = "" if r["load"] == r["cpus"] else f" (stated for one busy process per core, {r['cpus']}; this run: {r['load']})"
    on = next((x for x in r["runs"] if x["rate_hz"] == 1000.0 and x["realtime"] == "on"), None)
    if on is None:
        print(f"targets at 1 kHz under load, realtime on{per_core}: missed < {t['missed_pct']} %, period p99 < "
              f"{t['period_p99_us']:g} us, e2e ratio <= {t['latency_ratio']} (no 1 kHz run here)")
        return

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    pe99 = on["period_error_us"]["p99"]
    print(f"targets at 1 kHz under load, realtime on{per_core}: "
          f"missed < {t['missed_pct']} % ({on['missed_pct']:.2f} %: {verdict(on['missed_pct'] < t['missed_pct'])}), "
          f"period p99 < {t['period_p99_us']:g} us ({pe99:.0f}: {verdict(pe99 < t['period_p99_us'])}), "
          f"e2e ratio <= {t['latency_ratio']} ({on['latency_ratio']:.2f}: {verdict(on['latency_ratio'] <= t['latency_ratio'])})"
          + ("" if on["realtime_granted"] else "; the daemon was NOT granted real time" if on["realtime_granted"] is False
             else "; the daemon does not report whether it was granted real time"))


def main(json_out: bool = False, seconds: float = 30.0, load: int | None = None, rates=DEFAULT_RATES) -> int:
    # before any daemon or busy process is started
    problem = validate.duration(seconds)
    if problem is not None:
        print(f"error: bench daemon: --seconds {problem}, got {seconds!r}", file=sys.stderr)
        return 2
    problem = None if load is None else load_count(load)
    if problem is not None:
        print(f"error: bench daemon: --load {problem}, got {load!r}", file=sys.stderr)
        return 2
    for rate in rates:
        problem = rate_problem(rate)
        if problem is not None:
            print(f"error: bench daemon: --rate {problem}, got {rate!r}", file=sys.stderr)
            return 2
    r = measure(rates=tuple(rates), seconds=seconds, load=load)
    if json_out:
        print(json.dumps(r))
        return 0
    if load is not None:
        _print_load(r)
        return 0
    b = r["bare_zenoh"]
    print(f"bare zenoh-python round trip on loopback: p50 {b['rtt_p50_us']:.0f} us, p99 {b['rtt_p99_us']:.0f} us "
          f"(one way ~{b['one_way_p50_us']:.0f} us)")
    print(f"{'rate':>6} {'missed':>8} {'period err us p50/p99/max':>27} {'compute us p50/p99/max':>24} "
          f"{'cpu us p50/p99':>15} {'nav age ms p50/p99':>19} {'e2e us p50/p99':>16} {'ratio':>6} {'steal':>6}")
    for x in r["runs"]:
        pe, cp, cc, na, lt = x["period_error_us"], x["compute_us"], x["compute_cpu_us"], x["nav_age_ms"], x["latency_us"]
        print(f"{x['rate_hz']:>6.0f} {x['missed_pct']:>7.2f}% {pe['p50']:>8.0f}/{pe['p99']:>6.0f}/{pe['max']:>7.0f}   "
              f"{cp['p50']:>7.0f}/{cp['p99']:>5.0f}/{cp['max']:>6.0f}   {cc['p50']:>6.0f}/{cc['p99']:>6.0f}   "
              f"{na['p50']:>8.2f}/{na['p99']:>6.2f}   {lt['p50']:>7.0f}/{lt['p99']:>6.0f} {x['latency_ratio']:>6.2f} "
              f"{x['steal_pct']:>5.1f}%")
    t = r["targets"]
    print(f"targets at 1 kHz: missed < {t['missed_pct']} %, period p99 < {t['period_p99_us']:g} us, "
          f"compute p99 < {t['compute_p99_us']:g} us, e2e ratio <= {t['latency_ratio']}")
    return 0
