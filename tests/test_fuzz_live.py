"""Bad input that cannot hurt, live: while the daemon tracks in SITL (the real daemon and the
real plant, real time), `phtrack fuzz` floods every key the daemon listens on (nav,
setpoint, control, params) with invalid payloads for 30 s at 2000 per second.

Pass, all of it measured on the running processes:
- the loop keeps its rate (ticks per second within 2 % of 1 kHz, missed deadlines < 2 %,
  both widened by 1.5x the share of a CPU the host stole: sitl.rate_bounds);
- every command on the bus (cmd/wrench, cmd/thrusters) decodes, is finite and is within
  what the thrusters can give;
- the daemon never leaves ACTIVE/HOLD; the tracking error's p95 stays within twice (+3 mm)
  what it is in the 10 s before the fuzzer starts, and its maximum < 25 mm;
- the daemon's reject counters grow by exactly what the fuzzer sent, key by key;
- its heap does not grow by what a leak per payload would add: glibc's bytes in use (which hold
  Zenoh's buffers too) < 512 KiB and Python's allocated blocks < 4000 between 10 s in and the end
  (bench/memprobe, once a second). Not RSS: with mlockall (the shipped [realtime]) every page the
  heap ever touched stays resident, so a stall that fills the input rings raises it for good.
The generator itself is checked first, without a bus: each payload it makes is refused.
"""

from __future__ import annotations

import json
import math
import os
import random
import time

from bench import host
from bench.soak import PROBE_DIR, mem_kib
from clients.fuzz import payload_for
from clients.launch import Process, wait_for
from service import bus
from service.config import ConfigError, gains_with, load_daemon
from service.envelope import refusal
from sitl import TUNED_GAINS, System, rate_bounds

from conftest import ROOT

SECONDS = 30.0
BASELINE_S = 6.0
RATE = 2000.0




def test_every_generated_payload_is_refused():
    d = load_daemon(ROOT / "configs" / "controller.toml")
    rng = random.Random(7)
    decode = {"nav": bus.decode_nav, "setpoint": bus.decode_setpoint, "control": bus.decode_control,
              "params": bus.decode_params_request}
    kinds: dict[str, set] = {k: set() for k in decode}
    for i in range(20000):
        key = ("nav", "setpoint", "control", "params")[i % 4]
        now = 1000.0 + i * 1e-3
        payload, what = payload_for(key, rng, now, [])
        kinds[key].add(what)
        try:
            msg = decode[key](payload)
        except bus.BusError:
            continue
        # decoded: then the gate's age check, the DOF count (the daemon's vehicle's), the envelope or the gain checks refuse it
        age_ok = abs(now - msg.env.t) <= d.watchdog.max_sample_age_s
        if key in ("nav", "setpoint") and age_ok and _dof_count(msg) != d.vehicle.n:
            kinds[key].add("dof")
            continue
        if key == "setpoint" and age_ok:
            assert refusal(msg, d.envelope) is not None, payload
        elif key == "params" and age_ok:
            try:
                gains_with(d.controller.gains, msg.set)
            except ConfigError:
                continue
            raise AssertionError(f"valid params from the fuzzer: {msg}")
        else:
            assert not age_ok, (key, what, msg)
    assert {"bytes", "msgpack", "version", "timestamp", "src", "seq", "missing", "extra", "field"} <= kinds["nav"]
    assert "envelope" in kinds["setpoint"]


def _dof_count(msg) -> int:
    """The DOF a decoded nav sample or setpoint is for (3 or 4 entries; a path point also has t)."""
    return len(msg.points[0]) - 1 if isinstance(msg, bus.Path) else len(msg.eta)


def _wrench_bound(vehicle) -> tuple[float, float, float]:
    """|tau_i| no thruster set within its limits can exceed."""
    b = [0.0, 0.0, 0.0]
    for t in vehicle.thrusters:
        f = max(t.max_forward_n, t.max_reverse_n)
        c, s = math.cos(t.angle), math.sin(t.angle)
        for i, k in enumerate((c, s, t.x * s - t.y * c)):
            b[i] += abs(k) * f
    return tuple(x * (1 + 1e-9) for x in b)  # type: ignore[return-value]


def _rejected(status: dict) -> dict[str, int]:
    return {k: sum(v.values()) for k, v in status["rejected"].items()}


def test_live_fuzz_while_tracking(tmp_path):
    # realtime on, from the config files' [realtime] (the tick and step threads SCHED_FIFO 20, as on a vehicle):
    # the daemon and the plant hold 1 kHz while the fuzzer and the test take the CPU
    probe = tmp_path / "daemon-probe.jsonl"  # the daemon's heap from inside, once a second
    env = {"PYTHONPATH": os.pathsep.join(filter(None, (str(PROBE_DIR), os.environ.get("PYTHONPATH")))),
           "PHTRACK_MEMPROBE_OUT": str(probe), "PHTRACK_MEMPROBE_EVERY_S": "1", "PHTRACK_MEMPROBE_TYPES_EVERY": "0"}
    s = System(tmp_path, f"fz{int(time.monotonic() * 1000) % 10**6}", realtime=True, daemon_overrides=TUNED_GAINS, daemon_env=env)
    bound = _wrench_bound(load_daemon(s.daemon_cfg).vehicle)
    commands = {"wrench": 0, "thrusters": 0}
    per_second: dict[int, int] = {}  # wrench commands per whole second of the daemon's own stamp (wall clock)
    bad: list = []

    def on_wrench(sample):
        commands["wrench"] += 1
        try:
            w = bus.decode_wrench(sample.payload.to_bytes())
        except bus.BusError as e:
            bad.append(("wrench", str(e)))
            return
        if not all(abs(x) <= b for x, b in zip(w.tau, bound)):
            bad.append(("wrench out of range", w.tau))
        k = int(w.env.t)  # by when the daemon sent it: a stall of this test process only delays counting
        per_second[k] = per_second.get(k, 0) + 1

    def on_thrusters(sample):
        try:
            bus.decode_thrusters(sample.payload.to_bytes())  # finite and within [-1, 1], or it raises
        except bus.BusError as e:
            bad.append(("thrusters", str(e)))
        commands["thrusters"] += 1

    subs = [s.obs.session.declare_subscriber(s.obs.keys.cmd_wrench, on_wrench),
            s.obs.session.declare_subscriber(s.obs.keys.cmd_thrusters, on_thrusters)]
    fuzz = None
    try:
        assert s.cli("arm").returncode == 0
        assert s.cli("goto", "1", "0", "0", "--wait", "--tolerance", "0.05").returncode == 0
        assert s.cli("goto", "60", "3", "20").returncode == 0  # moving at 0.5 m/s for the whole run
        time.sleep(3.5)  # up to speed (the reference at 0.5 m/s in ~3 s)
        t_base = time.monotonic()
        time.sleep(BASELINE_S)  # the tracking error without the fuzzer, for comparison
        t_start, t_start_w = time.monotonic(), time.time()
        before = wait_for(lambda: next((st for t, st in s.obs.status if t > t_start), None), 2.0, "a status")
        if os.geteuid() == 0:  # root (CI): realtime granted to both, else this test measures normal scheduling
            sim_rt = wait_for(lambda: s.obs.sim and s.obs.sim[-1][1], 2.0, "a plant status")["realtime"]
            assert before["realtime"] is True and sim_rt is True, (before["realtime"], sim_rt)
        fuzz = Process(["fuzz", "--vehicle", s.name, "--connect", f"tcp/127.0.0.1:{s.ctl}",
                        "--seconds", str(SECONDS), "--rate", str(RATE), "--seed", "3"])
        cpu0 = host.snapshot()
        rss = []  # (s since start, KiB), sampled once a second while the fuzzer runs
        while fuzz.proc.poll() is None and time.monotonic() - t_start < SECONDS + 30:
            kib = mem_kib(s.daemon.proc.pid)["rss"]
            assert kib >= 0, "the daemon's VmRSS could not be read"
            rss.append((time.monotonic() - t_start, kib))
            time.sleep(1.0)
        assert fuzz.proc.wait(10) == 0, fuzz.output()
        summary = json.loads(fuzz.lines[-1])
        t_end, t_end_w = time.monotonic(), time.time()
        stolen = host.max_steal(cpu0, host.snapshot())
        after = wait_for(lambda: next((st for t, st in s.obs.status if t > t_end + 0.3), None), 3.0, "a status after")
    finally:
        if fuzz is not None:
            fuzz.stop()
        for sub in subs:
            sub.undeclare()
        s.close()

    during = [st for t, st in s.obs.status if t_start <= t <= t_end]
    assert {st["mode"] for st in during} <= {"ACTIVE", "HOLD"}, {(st["mode"], st["reason"]) for st in during}
    # the loop's rate
    span = after["uptime_s"] - before["uptime_s"]
    ticks = after["ticks"] - before["ticks"]
    missed = after["missed_deadlines"] - before["missed_deadlines"]
    low_hz, missed_max = rate_bounds(1000.0, stolen)
    assert low_hz < ticks / span < 1020.0 and missed / ticks < missed_max, (ticks / span, missed / ticks, stolen)
    # commands: counted over the flood only, second by second, so a silent stretch cannot hide in a total
    assert not bad, bad[:5]
    seconds = range(int(t_start_w) + 1, int(t_end_w))
    assert len(seconds) >= SECONDS - 2
    # every second of the flood carried at least half its 1000 commands (a stall of this loaded box costs ~10 %; CI saw 895)
    slow = {k - int(t_start_w): per_second.get(k, 0) for k in seconds if per_second.get(k, 0) < 500}
    assert not slow, slow
    # tracking
    # tracking: the error (nav pose - reference, at 5 Hz) as without the fuzzer. Its spikes are
    # the pose moving on (0.5 m/s) while a sample waits out a scheduling stall of this 2-core box.
    base = sorted(math.hypot(*st["error"][:2]) for t, st in s.obs.status if t_base <= t < t_start and st["error"])
    fuzzed = sorted(math.hypot(*st["error"][:2]) for st in during if st["error"])
    p95_base, p95, err = base[int(0.95 * len(base))], fuzzed[int(0.95 * len(fuzzed))], fuzzed[-1]
    # the fuzzer takes most of a core here, so samples wait longer: +3 mm is 6 ms more at 0.5 m/s
    # a failure names what the host did meanwhile: its steal, the loop's rate, the nav age the daemon saw
    age = sorted(st["nav_last_ms"] for st in during if st.get("nav_last_ms") is not None)
    assert p95 <= 2.0 * p95_base + 0.003 and err < 0.025, (
        f"p95 {p95 * 1e3:.1f} mm (without fuzz {p95_base * 1e3:.1f}), max {err * 1e3:.1f} mm; host steal {stolen:.1%}, "
        f"loop {ticks / span:.1f} Hz, missed {missed / ticks:.2%}; nav age at the status p50/p95/max "
        f"{age[len(age) // 2]:.1f}/{age[int(0.95 * len(age))]:.1f}/{age[-1]:.1f} ms; modes "
        f"{sorted({(st['mode'], st['reason']) for st in during})}" if age else "no nav age")
    # the counters account for every payload
    grew = {k: _rejected(after).get(k, 0) - _rejected(before).get(k, 0) for k in summary["sent_per_key"]}
    by_reason = {k: {r: n - before["rejected"].get(k, {}).get(r, 0) for r, n in after["rejected"].get(k, {}).items()
                     if n != before["rejected"].get(k, {}).get(r, 0)} for k in summary["sent_per_key"]}
    assert grew == summary["sent_per_key"], json.dumps({"counted": grew, "sent": summary["sent_per_key"], "counted_by_reason": by_reason,
                                                        "sent_by_kind": summary["sent"]})
    # memory: the soak measures a flat heap (README); the last 20 s of the flood must not add 512 KiB in use
    # (a per-payload leak of 16 bytes would: 40 000 payloads x 16 B = 625 KiB) nor 4000 Python blocks (one object
    # kept per payload: 40 000). Medians of three samples at each end, so that samples held in a ring across
    # a stall do not count as growth.
    rows = [json.loads(line) for line in probe.read_text().splitlines()]
    settled = [r for r in rows if t_start_w + 10.0 <= r["t"] <= t_end_w]
    assert len(settled) >= 10, f"{len(rows)} probe samples, {len(settled)} in the flood's last 20 s"

    def grown(f):
        first, last = sorted(map(f, settled[:3])), sorted(map(f, settled[-3:]))
        return last[1] - first[1]

    inuse, blocks = grown(lambda r: r["malloc"]["inuse_kib"]), grown(lambda r: r["blocks"])
    trace = " ".join(f"{r['t'] - t_start_w:.0f}s:{r['malloc']['inuse_kib']}/{r['blocks']}" for r in rows)
    assert inuse < 512 and blocks < 4000, f"in use +{inuse} KiB, blocks +{blocks} (s: KiB in use/blocks) {trace}"
    growth = max(kib for t, kib in rss if t >= 10.0) - next(kib for t, kib in rss if t >= 10.0)
    print(f"\nfuzz: {summary['payloads']} payloads in {summary['seconds']:.1f} s ({summary['rate_hz']:.0f}/s) "
          f"{summary['sent_per_key']}; commands {commands}, the slowest second {min(per_second.get(k, 0) for k in seconds)}; loop {ticks / span:.1f} Hz, missed {missed / ticks:.3%}; "
          f"host steal {stolen:.1%}; tracking error p95 {p95 * 1e3:.2f} mm (without fuzz {p95_base * 1e3:.2f}), max {err * 1e3:.2f} mm; daemon RSS {rss[0][1]} -> {rss[-1][1]} KiB "
          f"(+{growth} KiB after 10 s); heap in use {inuse:+d} KiB, Python blocks {blocks:+d} after 10 s")
