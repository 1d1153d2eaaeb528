"""The fixed-rate loop: a dedicated thread that wakes on absolute deadlines.

Chosen by measurement (docs/daemon.md): asyncio's timers have 1 ms granularity and miss
about a tenth of 1 kHz deadlines; a thread sleeping to absolute deadlines t0 + k T
misses far fewer, and never drifts. It sleeps to just before the deadline and spins the
last `SPIN_S` (the kernel wakes it ~60-100 us late otherwise). When a deadline is missed
by more than a period, the missed ticks are counted and skipped (no burst of catch-up
ticks), keeping the phase of the grid; the next tick is told how many it skipped, so that
what integrates over time (the reference, z3) advances by the time that passed.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

from service import realtime as rt
from service.config import ConfigError
from service.stats import Window

SPIN_S = 80e-6


class TickLoop:
    """Calls `on_tick(start, skipped)` on every deadline: `skipped` the deadlines missed before it (0: on time)."""

    def __init__(self, rate_hz: float, on_tick: Callable[[float, int], None], window: int = 5000,
                 clock: Callable[[], float] = time.monotonic, realtime: rt.RealtimeConfig | None = None,
                 name: str = "phtrack-tick", where: str = ""):
        self.period = 1.0 / rate_hz
        self.on_tick = on_tick
        self.clock = clock
        self.period_error = Window(window)  # |actual start - deadline|, s
        self.compute = Window(window)  # tick duration, wall clock, s
        self.compute_cpu = Window(window)  # the tick thread's CPU time per tick, s (wall minus preemption and GIL waits)
        self.ticks = 0
        self.missed = 0  # deadlines skipped because a tick started more than a period late
        self.overruns = 0  # ticks that started more than a period late
        self.last_tick = 0.0  # monotonic time the last tick finished
        self._stop = threading.Event()
        self.name, self.where = name, where or name
        self.rt_config = realtime
        why = rt.refusal(realtime, self.where) if realtime is not None else None
        if why is not None:
            raise ConfigError(why)
        self.realtime = False  # the thread runs as [realtime] asks (set by the thread as it starts)
        self.realtime_missing = ""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.error: BaseException | None = None

    def start(self) -> None:
        if self.rt_config is not None:  # the process's part, before the thread: it inherits the policy
            self._rt_process = rt.apply_process(self.rt_config, f"realtime ({self.name})")
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        rt.set_thread_name(self.name)
        if self.rt_config is not None:
            r = rt.apply_thread(self.rt_config, self._rt_process, f"realtime ({self.name})")
            self.realtime, self.realtime_missing = r.realtime, r.missing
            if not r.granted and self.rt_config.required:  # the rights were there at start-up, the kernel said no
                self.error = ConfigError(f"{self.where}: [realtime] required = true: {r.missing}")
                return
        T = self.period
        clock = self.clock
        t0 = clock()
        k = 0
        try:
            while not self._stop.is_set():
                k += 1
                deadline = t0 + k * T
                remaining = deadline - clock()
                if remaining > SPIN_S:
                    time.sleep(remaining - SPIN_S)
                while clock() < deadline:
                    pass
                start = clock()
                cpu0 = time.thread_time()
                late = start - deadline
                skipped = int(late / T) if late > T else 0  # > 0: an overrun
                if skipped:
                    self.missed += skipped
                    self.overruns += 1
                    k += skipped
                self.period_error.add(late)
                self.on_tick(start, skipped)
                end = clock()
                self.compute.add(end - start)
                self.compute_cpu.add(time.thread_time() - cpu0)
                self.ticks += 1
                self.last_tick = end
        except BaseException as e:  # surfaced by the supervisor; the daemon then fails safe
            self.error = e
