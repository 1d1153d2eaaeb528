"""Real-time scheduling for the thread that keeps a fixed rate (the `[realtime]` section).

Why the thread sets its own priority: measured (issue 13), a 1 kHz loop beside two busy
processes missed 5 % of its deadlines at normal priority and 0.2 % under SCHED_FIFO; but
a whole process under `chrt -f 20` puts every thread at the tick's priority, where the
tick cannot preempt them (FIFO among equals; measured 1.0 % missed against 0.4-1.1 % with
the tick one above the rest, docs/daemon.md "Real time"). So the tick thread takes
`priority` itself, above the rest of its process: on Linux
`sched_setscheduler(0, ...)` and `sched_setaffinity(0, ...)` act on the calling thread
(pid 0 = the caller's task), while `mlockall` is process-wide (no major page fault).

The process's other threads (Zenoh's, asyncio's) run at the same policy one priority
below (`apply_process`): measured, they need it (the GIL, and nav delivery; see there).

What a process needs (sched(7), setrlimit(2), mlock(2)):
- SCHED_FIFO / SCHED_RR at priority p: RLIMIT_RTPRIO >= p, or CAP_SYS_NICE.
- mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT): CAP_IPC_LOCK, or RLIMIT_MEMLOCK
  unlimited. A finite limit is refused here even when it would hold today's mappings: with
  MCL_FUTURE every later allocation past it fails (malloc returns NULL, thread creation
  fails), far from here. MCL_ONFAULT (Linux 4.4) locks pages as they are first touched
  instead of populating every mapping at once: measured, the daemon's RSS stays 55 MB instead
  of 247 MB (8 MiB stacks of every thread, Zenoh's and glibc's reserved arenas), and what the
  loop has touched is never paged out (no major faults); a new page costs one minor fault.
- CPU affinity: only CPUs the process may use (its cgroup cpuset, `taskset`).
- CPU wake-up latency (`cpu_latency_us`, >= 0): write access to /dev/cpu_dma_latency (root,
  or a udev rule). The process holds the kernel's PM QoS request open for as long as it runs
  (closing it, or exiting, withdraws it), as cyclictest does: no idle CPU enters an idle state
  slower to leave than that. Measured (issue 13) on a 2-vCPU KVM guest whose idle is haltpoll:
  `service.core.tick` after a 0.9 ms sleep costs 69-80 us, 37-48 us with 0 held (a halted vCPU
  wakes with cold caches); in the daemon's tick the gain is within the host's run-to-run spread
  (docs/daemon.md). Under a load of one busy process per core no CPU idles,
  and it changes nothing. It costs idle power: an idle CPU polls instead of halting.

Without them the thread runs at normal priority after one warning that names what is
missing; `required = true` refuses to start instead. `missing` is a pure function of the
rights (`Rights`) so it is tested without privileges; `read_rights` reads them.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import logging
import os
import resource
from dataclasses import dataclass

log = logging.getLogger("phtrack.realtime")

POLICIES = ("fifo", "rr", "other")
CAP_IPC_LOCK = 14  # linux/capability.h
CAP_SYS_NICE = 23
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
PR_SET_NAME = 15
CPU_SETSIZE = 1024  # glibc's cpu_set_t
CPU_LATENCY_DEV = "/dev/cpu_dma_latency"  # the PM QoS CPU latency request (Documentation/power/pm_qos_interface.rst)
CPU_LATENCY_MAX_US = 2_000_000_000  # the kernel's PM_QOS_CPU_LATENCY_DEFAULT_VALUE (2000 s): no constraint


@dataclass(frozen=True)
class RealtimeConfig:
    policy: str  # "fifo" | "rr" | "other"
    priority: int  # 1..99 with fifo/rr, 0 with other
    lock_memory: bool  # mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT), the whole process
    cpus: tuple[int, ...]  # the real-time thread's CPU affinity; () = any
    required: bool  # refuse to start when any of it cannot be had
    cpu_latency_us: int = -1  # PM QoS CPU wake-up latency held while the process runs, us; -1 = the system's as it is

    @property
    def realtime_policy(self) -> bool:
        return self.policy != "other"

    def describe(self) -> str:
        parts = [f"SCHED_{self.policy.upper()} priority {self.priority}" if self.realtime_policy else "SCHED_OTHER"]
        if self.lock_memory:
            parts.append("mlockall")
        if self.cpus:
            parts.append(f"CPUs {','.join(map(str, self.cpus))}")
        if self.cpu_latency_us >= 0:
            parts.append(f"CPU wake-up latency <= {self.cpu_latency_us} us")
        return ", ".join(parts)


@dataclass(frozen=True)
class Rights:
    """What the process may do, as the kernel will judge it."""

    rtprio: int  # RLIMIT_RTPRIO soft limit (RLIM_INFINITY as a large number)
    memlock: int  # RLIMIT_MEMLOCK soft limit, bytes; resource.RLIM_INFINITY (-1) for unlimited
    cap_sys_nice: bool
    cap_ipc_lock: bool
    allowed_cpus: frozenset[int]
    cpu_latency_writable: bool = False  # /dev/cpu_dma_latency may be opened for writing


@dataclass(frozen=True)
class Result:
    granted: bool  # everything asked was had
    missing: str  # what was not, "" when granted
    realtime: bool  # the thread runs under fifo/rr and everything asked was had (status `realtime`)
    latency_fd: int | None = None  # the open PM QoS request (cpu_latency_us): held, never closed, until the process exits


def _limit(v: int) -> str:
    return "unlimited" if v == resource.RLIM_INFINITY else str(v)


def _bytes(v: int) -> str:
    if v == resource.RLIM_INFINITY:
        return "unlimited"
    return f"{v // 1024} KiB" if v < 1 << 20 else f"{v / (1 << 20):g} MiB"


def missing(cfg: RealtimeConfig, rights: Rights) -> list[str]:
    """What `cfg` asks that `rights` do not allow, one phrase each (pure: tests need no privileges)."""
    out = []
    if cfg.realtime_policy and not rights.cap_sys_nice and not (
            rights.rtprio == resource.RLIM_INFINITY or rights.rtprio >= cfg.priority):
        out.append(f"SCHED_{cfg.policy.upper()} priority {cfg.priority} refused: RLIMIT_RTPRIO is "
                   f"{_limit(rights.rtprio)} and no CAP_SYS_NICE")
    if cfg.lock_memory and not rights.cap_ipc_lock and rights.memlock != resource.RLIM_INFINITY:
        out.append(f"mlockall refused: RLIMIT_MEMLOCK is {_bytes(rights.memlock)} (must be unlimited: MCL_FUTURE "
                   f"would fail every allocation past it) and no CAP_IPC_LOCK")
    outside = sorted(set(cfg.cpus) - rights.allowed_cpus)
    if outside:
        out.append(f"CPUs {','.join(map(str, outside))} not allowed (the process may use "
                   f"{','.join(map(str, sorted(rights.allowed_cpus)))})")
    if cfg.cpu_latency_us >= 0 and not rights.cpu_latency_writable:
        out.append(f"cpu_latency_us = {cfg.cpu_latency_us} refused: {CPU_LATENCY_DEV} is not writable "
                   f"(root, or a udev rule giving this user write access)")
    return out


def capabilities(status_text: str) -> int:
    """The effective capability mask (CapEff) from the text of /proc/self/status."""
    for line in status_text.splitlines():
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
    return 0


def read_rights() -> Rights:
    try:
        with open("/proc/self/status") as f:
            caps = capabilities(f.read())
    except OSError:
        caps = 0
    return Rights(rtprio=resource.getrlimit(resource.RLIMIT_RTPRIO)[0],
                  memlock=resource.getrlimit(resource.RLIMIT_MEMLOCK)[0],
                  cap_sys_nice=bool(caps >> CAP_SYS_NICE & 1), cap_ipc_lock=bool(caps >> CAP_IPC_LOCK & 1),
                  allowed_cpus=frozenset(os.sched_getaffinity(0)),
                  cpu_latency_writable=os.access(CPU_LATENCY_DEV, os.W_OK))


def refusal(cfg: RealtimeConfig, where: str, rights: Rights | None = None) -> str | None:
    """With `required`, why the process must not start (checked before anything opens), else None."""
    if not cfg.required:
        return None
    problems = missing(cfg, rights if rights is not None else read_rights())
    return f"{where}: [realtime] required = true: {'; '.join(problems)}" if problems else None


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def set_thread_name(name: str) -> None:
    """The OS name of the calling thread (15 bytes; `top -H`, /proc/<pid>/task/<tid>/comm).
    Python 3.11's threading names stay inside Python."""
    try:
        _libc().prctl(PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


def others_priority(cfg: RealtimeConfig) -> int:
    """The priority of the process's other threads: just below the real-time thread's."""
    return max(1, cfg.priority - 1)


def _policy(cfg: RealtimeConfig) -> int:
    return os.SCHED_FIFO if cfg.policy == "fifo" else os.SCHED_RR


def apply_process(cfg: RealtimeConfig, what: str = "realtime") -> Result:
    """The process's part, applied once before the real-time thread starts: every thread at
    `others_priority` (and every thread started later, which inherits its creator's policy:
    Zenoh's), and mlockall. Warns once, naming what is missing; nothing is attempted that
    the rights do not allow, and a kernel refusal despite them is named too.

    Why the other threads too (measured, docs/daemon.md "Real time"): a SCHED_OTHER thread
    preempted by the load while it holds the GIL stalls the FIFO tick thread until it runs
    again (priority inversion: 47 % of 1 kHz deadlines missed beside two busy processes with
    a GIL-holding thread at normal priority, 0.7 % with it at FIFO 19); and Zenoh's threads
    at normal priority deliver nav late enough to fail safe (nav age p99 400 ms).
    """
    problems = missing(cfg, read_rights())
    sched_ok = cfg.realtime_policy and not any(p.startswith("SCHED_") for p in problems)
    if sched_ok:
        try:
            for tid in os.listdir("/proc/self/task"):
                try:
                    os.sched_setscheduler(int(tid), _policy(cfg), os.sched_param(others_priority(cfg)))
                except ProcessLookupError:  # a thread that has just ended
                    pass
        except OSError as e:
            problems.append(f"SCHED_{cfg.policy.upper()} priority {cfg.priority} refused by the kernel: "
                            f"{os.strerror(e.errno)} (a cgroup without an RT budget, cpu.rt_runtime_us?)")
            sched_ok = False
    if cfg.lock_memory and not any(p.startswith("mlockall") for p in problems):
        libc = _libc()
        ok = libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0
        if not ok and ctypes.get_errno() == errno.EINVAL:  # a kernel before 4.4: no MCL_ONFAULT
            ok = libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0
        if not ok:
            problems.append(f"mlockall refused by the kernel: {os.strerror(ctypes.get_errno())}")
        else:  # every page touched from here stays: touch the heap's headroom now, not in a burst after a stall
            from service.runtime import reserve_locked_heap

            reserve_locked_heap()
    latency_fd = None
    if cfg.cpu_latency_us >= 0 and not any(p.startswith("cpu_latency_us") for p in problems):
        try:
            latency_fd = hold_cpu_latency(cfg.cpu_latency_us)
        except OSError as e:
            problems.append(f"cpu_latency_us = {cfg.cpu_latency_us} refused by the kernel: {os.strerror(e.errno or 0)}")
    text = "; ".join(problems)
    if problems:
        fallback = "running at normal priority" if cfg.realtime_policy and not sched_ok else "running without it"
        log.warning("%s: %s; %s", what, text, fallback)
    else:
        others = f", the other threads at {others_priority(cfg)}" if cfg.realtime_policy else ""
        log.info("%s: %s%s", what, cfg.describe(), others)
    # realtime (status) is the scheduling and the memory lock: a refused wake-up latency is warned of, not fatal to it
    sched_problems = [p for p in problems if not p.startswith("cpu_latency_us")]
    return Result(granted=not problems, missing=text, realtime=cfg.realtime_policy and not sched_problems,
                  latency_fd=latency_fd)


def hold_cpu_latency(us: int) -> int:
    """Open the PM QoS CPU latency request at `us` microseconds; the returned fd holds it until closed.

    The kernel takes a binary 32-bit integer (an ASCII hex string is also accepted); reading the
    device gives the current system-wide target, the smallest request held."""
    fd = os.open(CPU_LATENCY_DEV, os.O_RDWR | os.O_CLOEXEC)
    try:
        os.write(fd, us.to_bytes(4, "little", signed=True))
    except OSError:
        os.close(fd)
        raise
    return fd


def cpu_latency_target_us() -> int | None:
    """The system-wide PM QoS CPU latency target now (us), or None if it cannot be read."""
    try:
        fd = os.open(CPU_LATENCY_DEV, os.O_RDONLY)
    except OSError:
        return None
    try:
        return int.from_bytes(os.read(fd, 4), "little", signed=True)
    finally:
        os.close(fd)


def apply_thread(cfg: RealtimeConfig, process: Result, what: str = "realtime") -> Result:
    """The real-time thread's own part, applied by it as it starts (pid 0: the calling thread):
    `priority` and the CPU affinity, where the process's part had the rights for them."""
    problems = [process.missing] if process.missing else []
    if cfg.realtime_policy and "SCHED_" not in process.missing:
        try:
            os.sched_setscheduler(0, _policy(cfg), os.sched_param(cfg.priority))
        except OSError as e:
            problems.append(f"SCHED_{cfg.policy.upper()} priority {cfg.priority} refused by the kernel: {os.strerror(e.errno)}")
            log.warning("%s: %s", what, problems[-1])
    if cfg.cpus and "CPUs" not in process.missing:
        try:
            os.sched_setaffinity(0, cfg.cpus)
        except OSError as e:
            problems.append(f"CPUs {','.join(map(str, cfg.cpus))} refused: {os.strerror(e.errno)}")
            log.warning("%s: %s", what, problems[-1])
    text = "; ".join(problems)
    own = problems[1:] if process.missing else problems  # this thread's own refusals
    return Result(granted=not problems, missing=text, realtime=process.realtime and not own, latency_fd=process.latency_fd)
