"""Starting phtrack processes for SITL runs, benchmarks and tests: configs, ports, waits."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DAEMON_CONFIG = ROOT / "configs" / "controller.toml"
SIM_CONFIG = ROOT / "configs" / "sim.toml"


PR_SET_PDEATHSIG = 1


def _die_with_launcher() -> None:
    """In the child, before exec: SIGTERM (the process's safe stop) when the launcher dies, so a
    bench or test killed by SIGKILL leaves no daemon behind (at SCHED_FIFO one takes a core)."""
    import ctypes

    ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def free_port() -> int:
    """A loopback TCP port nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout: float, what: str, interval: float = 0.005):
    """Poll `pred` until it returns a truthy value (returned) or the deadline passes (AssertionError)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def configure(base: Path, out_dir: Path, name: str, listen_port: int, connect_ports: tuple[int, ...], **overrides) -> Path:
    """A copy of a phtrack config file (daemon or plant) with this run's name, ports and overrides.

    overrides: {"section.key": "toml value"}, e.g. {"controller.rate_hz": "500.0"}.
    The vehicle path is made absolute so the copy can live anywhere.
    """
    text = Path(base).read_text()
    connect = ", ".join(f'"tcp/127.0.0.1:{p}"' for p in connect_ports)
    text = re.sub(r'^name = ".*"', f'name = "{name}"', text, flags=re.M)
    text = re.sub(r'^vehicle = "(.*)"', lambda m: f'vehicle = "{(Path(base).parent / m.group(1)).resolve()}"', text, flags=re.M)
    text = re.sub(r'^listen = \[.*\]', f'listen = ["tcp/127.0.0.1:{listen_port}"]', text, flags=re.M)
    text = re.sub(r'^connect = \[.*\]', f'connect = [{connect}]', text, flags=re.M)
    from service.config import set_keys  # here: this module stays light for the processes that only launch

    text, missing = set_keys(text, overrides)
    if missing:
        raise KeyError(f"no such keys in {base}: {', '.join(sorted(missing))}")
    p = Path(out_dir) / f"{name}-{Path(base).stem}.toml"
    p.write_text(text)
    return p


def daemon_config(out_dir: Path, name: str, ctl_port: int, peer_port: int, base: Path = DAEMON_CONFIG,
                  extra_connect: tuple[int, ...] = (), **overrides) -> Path:
    """The daemon's config for a run: it listens on ctl_port and connects to peer_port (and extra_connect)."""
    return configure(base, out_dir, name, ctl_port, (peer_port, *extra_connect), **overrides)


def sim_config(out_dir: Path, name: str, sim_port: int, ctl_port: int, base: Path = SIM_CONFIG,
               extra_connect: tuple[int, ...] = (), **overrides) -> Path:
    """The plant's config for a run: it listens on sim_port and connects to ctl_port (and extra_connect)."""
    return configure(base, out_dir, name, sim_port, (ctl_port, *extra_connect), **overrides)


class Process:
    """A phtrack subcommand as a child process, its output collected in the background."""

    def __init__(self, args: list[str], env: dict | None = None, prefix: tuple[str, ...] = ()):
        # prefix: e.g. ("ip", "netns", "exec", NS), which execs the command (same pid)
        # the parent-death signal follows the thread that forks: only the main thread's children get it
        on_main = threading.current_thread() is threading.main_thread()
        self.proc = subprocess.Popen([*prefix, sys.executable, "-m", "clients.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env={**os.environ, **(env or {})},
                                     preexec_fn=_die_with_launcher if on_main else None)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def output(self) -> str:
        return "\n".join(self.lines)

    def stop(self, timeout: float = 5.0) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def controller(config: Path, env: dict | None = None) -> Process:
    return Process(["controller", "--config", str(config)], env)


def sim(config: Path, env: dict | None = None) -> Process:
    return Process(["sim", "--config", str(config)], env)
