"""What the host took: CPU steal per CPU from /proc/stat, between two snapshots.

On a virtual machine the hypervisor can run other guests on our vCPUs ("steal", the 8th
field of each `cpuN` line of /proc/stat, in clock ticks). Nothing inside the guest runs
then, a SCHED_FIFO thread included: a 1 kHz loop loses about the stolen share of its ticks.
Timing figures and the tests that check a rate report it beside what they measured.
"""

from __future__ import annotations

from dataclasses import dataclass

STAT = "/proc/stat"


@dataclass(frozen=True)
class CpuTimes:
    """Per CPU (name -> (steal, total) in clock ticks) at one instant."""

    cpus: dict[str, tuple[int, int]]


def parse_stat(text: str) -> CpuTimes:
    """The `cpuN` lines of a /proc/stat text (the all-CPU `cpu` line left out)."""
    cpus = {}
    for line in text.splitlines():
        name, _, rest = line.partition(" ")
        if not name.startswith("cpu") or name == "cpu":
            continue
        f = [int(x) for x in rest.split()]
        # user nice system idle iowait irq softirq steal [guest guest_nice: already in user/nice]
        cpus[name] = (f[7] if len(f) > 7 else 0, sum(f[:8]))
    return CpuTimes(cpus)


def snapshot(path: str = STAT) -> CpuTimes:
    """/proc/stat now; empty where there is none (not Linux): then nothing was stolen."""
    try:
        with open(path) as f:
            return parse_stat(f.read())
    except OSError:
        return CpuTimes({})


def steal(before: CpuTimes, after: CpuTimes) -> dict[str, float]:
    """The share of each CPU's time stolen between the two snapshots, 0..1."""
    out = {}
    for name, (s1, t1) in after.cpus.items():
        s0, t0 = before.cpus.get(name, (s1, t1))
        out[name] = (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0
    return out


def max_steal(before: CpuTimes, after: CpuTimes) -> float:
    """The most any one CPU lost to the host between the snapshots (a thread may sit on it)."""
    return max(steal(before, after).values(), default=0.0)
