"""Real time under load (issue 13): the real daemon and the real plant track a goal while
every core of the machine is busy (os.cpu_count() processes spinning at normal priority),
both with the shipped `[realtime]` (their tick and step threads SCHED_FIFO 20, mlockall).

Pass, measured on the running processes over the LOAD_S seconds under load:
- the daemon never leaves ACTIVE (every status the observer received);
- the daemon keeps its 1 kHz: ticks per second of its own uptime within 2 %, missed
  deadlines < MISSED_MAX; the plant's missed steps < MISSED_MAX too. Less what the host
  took: on a VM whose vCPUs are stolen (/proc/stat, the busiest CPU) both bounds widen by
  1.5x the steal (sitl.rate_bounds; CI once saw 15 % steal, 868 Hz, 12-15 % missed);
- both report `realtime: true` (else this test would measure nothing).
Needs root (SCHED_FIFO); under CI=true it fails instead of skipping.

Measured (realtime on): 6 of 6 runs passed on this machine with a soak of two more
daemon/plant pairs at nice 10 beside it (daemon 994.5-995.6 Hz, missed 0.44-0.56 %; plant
missed 0.36-0.59 %). Earlier, 3 of 7 runs failed with ~100 ms nav gaps, at a time when other
FIFO daemon/plant pairs (a soak) ran beside them, the likely cause but not proven; a lone FIFO
thread beside two busy processes never waited more than 11 ms (/proc: kernel and VM are not it).
"""

from __future__ import annotations

import os
import time

from bench import host
from bench.daemon import busy_load
from clients.launch import wait_for
from sitl import System, rate_bounds

from conftest import skip_unless_ci

LOAD_S = 20.0
RATE_HZ = 1000.0
# missed deadlines (ticks, steps) under the load, measured on this 2-core box (with other work beside it):
# realtime on 0.3-0.7 % (daemon), ~0.5 % (plant); off 6-27 % (785 Hz) and FAILSAFE ("run of deadline overruns",
# "navigation stale"). 2 %: well clear of both (the live fuzz test's bound too)
MISSED_MAX = 0.02


def _first_after(samples, t0: float, what: str, timeout: float = 3.0) -> dict:
    return wait_for(lambda: next((st for t, st in list(samples) if t > t0), None), timeout, what)


def test_tracking_holds_its_rate_while_every_core_is_busy(tmp_path):
    if os.geteuid() != 0:
        skip_unless_ci("SCHED_FIFO needs root (or CAP_SYS_NICE and RLIMIT_RTPRIO >= 20)")
    n = os.cpu_count() or 1
    s = System(tmp_path, f"ld{int(time.monotonic() * 1000) % 10**6}", realtime=True)
    try:
        assert s.cli("arm").returncode == 0
        t_goal = time.monotonic()
        assert s.cli("goto", "60", "3", "20").returncode == 0  # 0.5 m/s, under way for the whole run
        t_active, _ = s.obs.mode_after("ACTIVE", t_goal, 5.0)
        with busy_load(n):
            t_start = time.monotonic()
            before = _first_after(s.obs.status, t_start, "a daemon status under load")
            sim_before = _first_after(s.obs.sim, t_start, "a plant status under load")
            cpu0 = host.snapshot()
            time.sleep(LOAD_S)
            t_end = time.monotonic()
            stolen = host.max_steal(cpu0, host.snapshot())
            after = _first_after(s.obs.status, t_end, "a daemon status at the end")
            sim_after = _first_after(s.obs.sim, t_end, "a plant status at the end")
            t_after = time.monotonic()
    finally:
        s.close()

    during = [st for t, st in s.obs.status if t_active <= t <= t_after]
    modes = sorted({(st["mode"], st["reason"]) for st in during})
    span = after["uptime_s"] - before["uptime_s"]
    ticks = after["ticks"] - before["ticks"]
    missed = after["missed_deadlines"] - before["missed_deadlines"]
    steps = sim_after["steps"] - sim_before["steps"]
    sim_missed = sim_after["missed_deadlines"] - sim_before["missed_deadlines"]
    low_hz, missed_max = rate_bounds(RATE_HZ, stolen, 0.02, MISSED_MAX)
    print(f"\nload: {n} busy processes, {span:.1f} s: daemon {ticks / span:.1f} Hz, missed {missed / ticks:.3%}; "
          f"plant {steps} steps, missed {sim_missed / max(1, steps):.3%}; modes {modes}; "
          f"host steal {stolen:.1%} (bounds {low_hz:.0f} Hz, missed {missed_max:.1%})")
    assert before["realtime"] is True and sim_before["realtime"] is True, (before["realtime"], sim_before["realtime"])
    assert len(during) >= 0.8 * LOAD_S * 5, len(during)  # the status at 5 Hz: the observer heard the whole run
    assert {st["mode"] for st in during} == {"ACTIVE"}, modes
    assert low_hz < ticks / span < 1.02 * RATE_HZ and missed / ticks < missed_max, (ticks / span, missed / ticks, stolen)
    assert sim_missed / steps < missed_max, (steps, sim_missed, stolen)
