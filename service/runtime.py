"""What every long-running phtrack process does the same way: logging, malloc arenas, and stopping on a signal."""

from __future__ import annotations

import asyncio
import ctypes
import logging
import os
import signal
import sys

M_TRIM_THRESHOLD, M_TOP_PAD, M_ARENA_MAX = -1, -2, -8  # <malloc.h>
# one heap for every thread, so that the reserve below serves Zenoh's threads too (bench/soak.py: 2 arenas
# gave +1.5-5.8 KiB/min in the daemon; 1 arena with the reserve's padding, flat until a host stall)
MALLOC_ARENAS = 1
HEAP_RESERVE = 8 << 20  # bytes of heap faulted in at start under mlockall; a soak's stall burst touched ~1 MiB
_RESERVE_CHUNK = 64 << 10  # below glibc's smallest mmap threshold (128 KiB): the reserve comes from the heap


def limit_malloc_arenas(n: int = MALLOC_ARENAS) -> bool:
    """Cap glibc's malloc arenas at `n` (mallopt(M_ARENA_MAX)); call before the first Zenoh session.

    By default every thread that allocates gets an arena of its own (up to 8 per core): Zenoh's
    runtime threads make 10-13 of them, each keeping its own free memory, and RSS crept
    ~15 KiB/min (worse under mlockall, where freed pages stay resident). MALLOC_ARENA_MAX in the
    environment wins (then this does nothing and returns False), and so does a libc without mallopt.
    """
    if "MALLOC_ARENA_MAX" in os.environ or not sys.platform.startswith("linux"):
        return False
    try:
        return bool(ctypes.CDLL(None).mallopt(M_ARENA_MAX, n))
    except (OSError, AttributeError):  # not glibc
        return False


def reserve_locked_heap(nbytes: int = HEAP_RESERVE) -> int:
    """Fault in `nbytes` of malloc heap and keep it; call once mlockall holds every page the process touches.

    Under mlockall a page the heap has touched stays resident: malloc_trim cannot release locked
    pages (measured: 40 MB freed, 0.1 MB returned locked, 39 MB unlocked). So a burst of allocations
    after a stall (samples queued in the input rings, decoded at once) raised RSS for good: +1 MiB of
    [heap] in one host stall of a soak, with the bytes in use flat. Touched up front and never trimmed
    (M_TOP_PAD, M_TRIM_THRESHOLD), the reserve takes such bursts without new pages. MALLOC_TOP_PAD_ in
    the environment wins: its value is the reserve. Returns the bytes reserved (0: not glibc, or refused).
    """
    env = os.environ.get("MALLOC_TOP_PAD_")
    if env is not None:
        nbytes = int(env) if env.isdigit() else 0
    if nbytes <= 0 or not sys.platform.startswith("linux"):
        return 0
    try:
        libc = ctypes.CDLL(None)
        malloc, free, mallopt = libc.malloc, libc.free, libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return 0
    malloc.restype, malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    free.restype, free.argtypes = None, [ctypes.c_void_p]
    # keep what is freed at the top up to the reserve (and trim only beyond twice it): the pages stay ours
    if not (mallopt(M_TOP_PAD, nbytes) and mallopt(M_TRIM_THRESHOLD, 2 * nbytes + _RESERVE_CHUNK)):
        return 0
    blocks = []
    for _ in range(nbytes // _RESERVE_CHUNK):
        ptr = malloc(_RESERVE_CHUNK)
        if not ptr:
            break
        ctypes.memset(ptr, 0, _RESERVE_CHUNK)  # faulted in (and, under mlockall, locked)
        blocks.append(ptr)
    for ptr in blocks:  # back to the heap's top, where the next allocations come from
        free(ptr)
    return len(blocks) * _RESERVE_CHUNK


def configure_logging() -> None:
    """Log to stderr at $PHTRACK_LOG (default INFO): journald picks it up under systemd."""
    logging.basicConfig(level=os.environ.get("PHTRACK_LOG", "INFO"), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def stop_on_signals() -> asyncio.Event:
    """An event set by SIGTERM or SIGINT (call from inside the running asyncio loop)."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    return stop
