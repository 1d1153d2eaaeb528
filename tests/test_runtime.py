"""service/runtime.py: what every long-running process does at start."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import ROOT


def _limit(env_extra: dict) -> str:
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"} | env_extra
    r = subprocess.run([sys.executable, "-c", "from service.runtime import limit_malloc_arenas; print(limit_malloc_arenas())"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_malloc_arenas_are_capped_unless_the_environment_says_otherwise():
    assert _limit({}) == "True"  # glibc took the cap
    assert _limit({"MALLOC_ARENA_MAX": "4"}) == "False"  # the operator's setting wins


_BURST = """
import ctypes
from service.runtime import reserve_locked_heap
def rss():
    return next(int(line.split()[1]) for line in open('/proc/self/status') if line.startswith('VmRSS'))
r0 = rss()
n = reserve_locked_heap()
r1 = rss()
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
blocks = [libc.malloc(1000) for _ in range(4000)]  # a 4 MB burst of small allocations, touched
for b in blocks:
    ctypes.memset(b, 1, 1000)
print(n, r1 - r0, rss() - r1)
"""


def _burst(env_extra: dict) -> tuple[int, int, int]:
    env = {k: v for k, v in os.environ.items() if k not in ("MALLOC_TOP_PAD_", "MALLOC_ARENA_MAX")} | env_extra
    r = subprocess.run([sys.executable, "-c", _BURST], cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    n, reserved_kib, burst_kib = map(int, r.stdout.split())
    return n, reserved_kib, burst_kib


def test_the_heap_reserve_is_faulted_in_up_front_and_takes_a_burst_without_new_pages():
    from service.runtime import HEAP_RESERVE

    n, reserved_kib, burst_kib = _burst({})
    assert n == HEAP_RESERVE and reserved_kib >= 0.9 * HEAP_RESERVE / 1024, (n, reserved_kib)
    assert burst_kib < 512, burst_kib  # the 4 MB burst came out of pages already resident
    n, reserved_kib, burst_kib = _burst({"MALLOC_TOP_PAD_": "0"})  # the operator's setting wins: no reserve
    assert n == 0 and reserved_kib < 512 and burst_kib > 3500, (n, reserved_kib, burst_kib)
    assert _burst({"MALLOC_TOP_PAD_": str(1 << 20)})[0] == 1 << 20
