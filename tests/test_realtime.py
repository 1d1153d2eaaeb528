"""[realtime]: the section's validation, which right is missing, and the real thing.

The decision (`service.realtime.missing`) is a pure function of the rights, tested with
fake rlimits and capabilities; the subprocess tests run the daemon (and the plant) without
the rights (dropped with setpriv: a non-root user, no capabilities) and with them (root):
then the loop's thread runs SCHED_FIFO at `priority`, every other thread one below.
"""

from __future__ import annotations

import os
import re
import resource
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import pytest

from clients.bridge import load_bridge
from clients.launch import Process, configure, daemon_config, free_port, sim_config, wait_for
from conftest import PHTRACK, ROOT, skip_unless_ci
from plant_sim.config import load_sim
from service import realtime as rt
from service.config import ConfigError, load_daemon
from service.loop import TickLoop
from sitl import Observer

SHIPPED = rt.RealtimeConfig(policy="fifo", priority=20, lock_memory=True, cpus=(), required=False)
NONE = rt.Rights(rtprio=0, memlock=8 << 20, cap_sys_nice=False, cap_ipc_lock=False, allowed_cpus=frozenset({0, 1}))
INF = resource.RLIM_INFINITY
DROP = ("setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups")  # no capabilities, RLIMIT_RTPRIO 0


# ----------------------------------------------------------------------------- the section


@pytest.mark.parametrize("base,load", [("controller.toml", load_daemon), ("controller.bluerov2_4dof.toml", load_daemon),
                                       ("sim.toml", load_sim), ("sim.paper_4dof.toml", load_sim),
                                       ("bridge.toml", load_bridge), ("bridge.bluerov2_4dof.toml", load_bridge)])
def test_shipped_files_ask_for_fifo_20_on_their_thread(base, load):
    assert load(ROOT / "configs" / base).realtime == SHIPPED


def _daemon_with(tmp_path, **overrides):
    return load_daemon(configure(ROOT / "configs" / "controller.toml", tmp_path, "rt", 7447, (7448,), **overrides))


@pytest.mark.parametrize("key,value,message", [
    ("policy", '"deadline"', "[realtime] policy: must be one of fifo, rr, other, got 'deadline'"),
    ("priority", "0", "[realtime] priority: must be a whole number in [1, 99] with policy = 'fifo', got 0"),
    ("priority", "100", "[realtime] priority: must be a whole number in [1, 99] with policy = 'fifo', got 100"),
    ("priority", "20.0", "[realtime] priority: must be a whole number in [1, 99] with policy = 'fifo', got 20.0"),
    ("priority", "true", "[realtime] priority: must be a whole number in [1, 99]"),
    ("lock_memory", '"yes"', "[realtime] lock_memory: must be true or false, got 'yes'"),
    ("required", "1", "[realtime] required: must be true or false, got 1"),
    ("cpus", "[0, 0]", "[realtime] cpus: must be a list of distinct CPU numbers in [0, 1023] ([] = any CPU), got [0, 0]"),
    ("cpus", "[-1]", "[realtime] cpus: must be a list of distinct CPU numbers in [0, 1023]"),
    ("cpus", "[1024]", "[realtime] cpus: must be a list of distinct CPU numbers in [0, 1023]"),
    ("cpus", "1", "[realtime] cpus: must be a list of distinct CPU numbers"),
    ("cpus", '["1"]', "[realtime] cpus: must be a list of distinct CPU numbers"),
    ("cpu_latency_us", "-2", "[realtime] cpu_latency_us: must be -1 (leave the system's) or a whole number of us in "
                             "[0, 2000000000], got -2"),
    ("cpu_latency_us", "2000000001", "[realtime] cpu_latency_us: must be -1 (leave the system's) or a whole number"),
    ("cpu_latency_us", "0.5", "[realtime] cpu_latency_us: must be -1 (leave the system's) or a whole number"),
    ("cpu_latency_us", "false", "[realtime] cpu_latency_us: must be -1 (leave the system's) or a whole number"),
])
def test_bad_values_are_refused_naming_file_key_and_range(tmp_path, key, value, message):
    with pytest.raises(ConfigError) as e:
        _daemon_with(tmp_path, **{f"realtime.{key}": value})
    assert str(e.value).startswith(str(tmp_path)) and message in str(e.value), str(e.value)


def test_policy_other_takes_priority_0_only(tmp_path):
    cfg = _daemon_with(tmp_path, **{"realtime.policy": '"other"', "realtime.priority": "0"}).realtime
    assert cfg.policy == "other" and cfg.priority == 0 and not cfg.realtime_policy
    with pytest.raises(ConfigError, match=r'priority: must be 0 with policy = "other" \(SCHED_OTHER has no static priority\), got 20'):
        _daemon_with(tmp_path, **{"realtime.policy": '"other"'})
    assert _daemon_with(tmp_path, **{"realtime.policy": '"rr"', "realtime.priority": "99",
                                     "realtime.cpus": "[1, 0]"}).realtime.cpus == (1, 0)


@pytest.mark.parametrize("base", ["controller.toml", "sim.toml", "bridge.toml"])
def test_the_section_is_required_and_closed(tmp_path, base):
    loader = {"controller.toml": load_daemon, "sim.toml": load_sim, "bridge.toml": load_bridge}[base]
    copy = configure(ROOT / "configs" / base, tmp_path, "rt", 7447, (7448,))
    head, _, rest = copy.read_text().partition("[realtime]")
    section, nxt, after = rest.partition("\n[")  # the [realtime] section alone (a section may follow it)
    copy.write_text(head + (nxt.lstrip("\n") + after if nxt else ""))
    with pytest.raises(ConfigError, match=re.escape(f"{copy}: realtime: missing: add a [realtime] section")):
        loader(copy)
    copy.write_text(copy.read_text() + "\n[realtime]" + section + "\nnice = -5\n")
    with pytest.raises(ConfigError, match=re.escape("[realtime] nice: unknown key (allowed: cpu_latency_us, cpus, "
                                                    "lock_memory, policy, priority, required)")):
        loader(copy)


# ----------------------------------------------------------------------------- what is missing


def test_nothing_missing_with_the_capabilities_or_the_rlimits():
    caps = rt.Rights(rtprio=0, memlock=0, cap_sys_nice=True, cap_ipc_lock=True, allowed_cpus=frozenset({0, 1}))
    assert rt.missing(SHIPPED, caps) == []
    limits = rt.Rights(rtprio=20, memlock=INF, cap_sys_nice=False, cap_ipc_lock=False, allowed_cpus=frozenset({0}))
    assert rt.missing(SHIPPED, limits) == []
    assert rt.missing(SHIPPED, rt.Rights(INF, INF, False, False, frozenset({0}))) == []
    other = rt.RealtimeConfig("other", 0, False, (), True)
    assert rt.missing(other, NONE) == []  # nothing asked


def test_each_missing_right_is_named():
    assert rt.missing(SHIPPED, NONE) == [
        "SCHED_FIFO priority 20 refused: RLIMIT_RTPRIO is 0 and no CAP_SYS_NICE",
        "mlockall refused: RLIMIT_MEMLOCK is 8 MiB (must be unlimited: MCL_FUTURE would fail every allocation past it) "
        "and no CAP_IPC_LOCK"]
    rr = rt.RealtimeConfig("rr", 30, False, (1, 3), False)
    assert rt.missing(rr, rt.Rights(29, INF, False, False, frozenset({0, 1}))) == [
        "SCHED_RR priority 30 refused: RLIMIT_RTPRIO is 29 and no CAP_SYS_NICE",
        "CPUs 3 not allowed (the process may use 0,1)"]
    lock_only = rt.RealtimeConfig("other", 0, True, (), False)
    assert rt.missing(lock_only, rt.Rights(99, 64 << 10, True, False, frozenset({0}))) == [
        "mlockall refused: RLIMIT_MEMLOCK is 64 KiB (must be unlimited: MCL_FUTURE would fail every allocation past it) "
        "and no CAP_IPC_LOCK"]


def test_a_cpu_latency_needs_the_device_and_minus_one_asks_nothing():
    lat = rt.RealtimeConfig("other", 0, False, (), True, cpu_latency_us=0)
    assert rt.missing(lat, NONE) == ["cpu_latency_us = 0 refused: /dev/cpu_dma_latency is not writable "
                                     "(root, or a udev rule giving this user write access)"]
    assert rt.missing(lat, rt.Rights(0, 0, False, False, frozenset({0}), cpu_latency_writable=True)) == []
    assert rt.refusal(lat, "f.toml", NONE).startswith("f.toml: [realtime] required = true: cpu_latency_us = 0 refused")
    assert rt.missing(rt.RealtimeConfig("other", 0, False, (), True, cpu_latency_us=-1), NONE) == []


def test_refusal_only_when_required():
    assert rt.refusal(SHIPPED, "f.toml", NONE) is None
    req = rt.RealtimeConfig("fifo", 20, False, (), True)
    assert rt.refusal(req, "f.toml", NONE) == ("f.toml: [realtime] required = true: SCHED_FIFO priority 20 refused: "
                                               "RLIMIT_RTPRIO is 0 and no CAP_SYS_NICE")
    assert rt.refusal(req, "f.toml", rt.Rights(20, 0, False, False, frozenset({0}))) is None


def test_capabilities_from_proc_status():
    text = "Name:\tpython\nCapInh:\t0000000000000000\nCapEff:\t0000000000804000\n"
    caps = rt.capabilities(text)
    assert caps >> rt.CAP_SYS_NICE & 1 and caps >> rt.CAP_IPC_LOCK & 1 and not caps & 1
    assert rt.capabilities("Name:\tx\n") == 0


def _tick_thread(loop: TickLoop):
    loop.start()
    wait_for(lambda: loop.ticks > 3, 5, "ticks")


def test_the_tick_thread_names_itself_and_reports_normal_scheduling():
    loop = TickLoop(200.0, lambda now, overrun: None, realtime=rt.RealtimeConfig("other", 0, False, (), False))
    try:
        _tick_thread(loop)
        names = {Path(f"/proc/self/task/{t}/comm").read_text().strip() for t in os.listdir("/proc/self/task")}
        assert "phtrack-tick" in names
        assert loop.realtime is False and loop.realtime_missing == ""
    finally:
        loop.stop()


def test_required_refuses_at_construction_without_the_rights(monkeypatch):
    monkeypatch.setattr(rt, "read_rights", lambda: NONE)
    with pytest.raises(ConfigError, match=r"^x.toml: \[realtime\] required = true: SCHED_FIFO priority 20 refused"):
        TickLoop(100.0, lambda now, overrun: None, realtime=rt.RealtimeConfig("fifo", 20, False, (), True), where="x.toml")
    loop = TickLoop(100.0, lambda now, overrun: None, realtime=SHIPPED)  # not required: constructed, warns when it runs
    assert loop.realtime is False


def test_a_missing_right_warns_once_and_runs(monkeypatch, caplog):
    monkeypatch.setattr(rt, "read_rights", lambda: NONE)
    ran = threading.Event()
    loop = TickLoop(200.0, lambda now, overrun: ran.set(), realtime=SHIPPED)
    try:
        _tick_thread(loop)
    finally:
        loop.stop()
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert warnings == ["realtime (phtrack-tick): SCHED_FIFO priority 20 refused: RLIMIT_RTPRIO is 0 and no CAP_SYS_NICE; "
                        "mlockall refused: RLIMIT_MEMLOCK is 8 MiB (must be unlimited: MCL_FUTURE would fail every "
                        "allocation past it) and no CAP_IPC_LOCK; running at normal priority"]
    assert ran.is_set() and loop.realtime is False and "RLIMIT_RTPRIO is 0" in loop.realtime_missing


# ----------------------------------------------------------------------------- the daemon, for real


def _need_root():
    if os.geteuid() != 0:
        skip_unless_ci("needs root (to drop to an unprivileged user, and to grant SCHED_FIFO)")
    if shutil.which("setpriv") is None:
        skip_unless_ci("setpriv (util-linux) not installed")


@pytest.fixture
def shared_dir():
    """A directory the unprivileged user can read (pytest's tmp_path is root's, mode 0700)."""
    d = Path(tempfile.mkdtemp(prefix="phtrack-rt-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _threads(pid: int) -> dict[str, list[tuple[int, int]]]:
    """OS thread name -> (policy, priority) of each of the process's threads of that name."""
    out: dict[str, list[tuple[int, int]]] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            out.setdefault(name, []).append((os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority))
        except (OSError, ProcessLookupError):
            pass
    return out


def _config(shared_dir, name, **overrides):
    ctl = free_port()
    p = daemon_config(shared_dir, name, ctl, free_port(), **overrides)
    p.chmod(0o644)
    return ctl, p


def test_without_rights_the_daemon_warns_once_and_reports_realtime_false(shared_dir):
    _need_root()
    name = f"rtn{os.getpid() % 10**5}"
    ctl, cfg = _config(shared_dir, name)
    d = Process(["controller", "--config", str(cfg)], prefix=DROP)
    obs = Observer(name, (f"tcp/127.0.0.1:{ctl}",))
    try:
        wait_for(lambda: obs.status or d.proc.poll() is not None, 30, "the daemon's status")
        assert d.proc.poll() is None, d.output()
        assert obs.status[-1][1]["realtime"] is False
        assert set(sum(_threads(d.proc.pid).values(), [])) == {(os.SCHED_OTHER, 0)}
    finally:
        obs.close()
        d.stop()
    warnings = [ln for ln in d.lines if "WARNING" in ln]
    assert len(warnings) == 1, d.output()
    assert ("realtime (phtrack-tick): SCHED_FIFO priority 20 refused: RLIMIT_RTPRIO is 0 and no CAP_SYS_NICE; "
            "mlockall refused: RLIMIT_MEMLOCK is") in warnings[0] and warnings[0].endswith("running at normal priority")


def test_without_rights_required_refuses_to_start_in_one_line(shared_dir):
    _need_root()
    _, cfg = _config(shared_dir, "rtreq", **{"realtime.required": "true", "realtime.lock_memory": "false"})
    r = subprocess.run([*DROP, *PHTRACK, "controller", "--config", str(cfg)], cwd=ROOT, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines() == [
        f"error: {cfg}: [realtime] required = true: SCHED_FIFO priority 20 refused: RLIMIT_RTPRIO is 0 and no CAP_SYS_NICE"]


def test_as_root_the_tick_and_step_threads_run_fifo_above_their_processes(shared_dir):
    _need_root()
    name = f"rtr{os.getpid() % 10**5}"
    ctl, plant_port = free_port(), free_port()
    d = Process(["controller", "--config", str(daemon_config(shared_dir, name, ctl, plant_port,
                                                             **{"realtime.required": "true"}))])
    s = Process(["sim", "--config", str(sim_config(shared_dir, name, plant_port, ctl))])
    obs = Observer(name, (f"tcp/127.0.0.1:{ctl}", f"tcp/127.0.0.1:{plant_port}"))
    try:
        wait_for(lambda: (obs.status and obs.sim) or d.proc.poll() is not None or s.proc.poll() is not None, 30,
                 "daemon and plant status")
        assert d.proc.poll() is None and s.proc.poll() is None, d.output() + s.output()
        time.sleep(0.5)
        assert obs.status[-1][1]["realtime"] is True and obs.sim[-1][1]["realtime"] is True
        for proc, thread in ((d, "phtrack-tick"), (s, "phtrack-step")):
            threads = _threads(proc.proc.pid)
            assert threads.pop(thread) == [(os.SCHED_FIFO, 20)], threads
            assert len(threads["python"]) >= 1 and any(n != "python" for n in threads), threads  # asyncio's, Zenoh's
            assert set(sum(threads.values(), [])) == {(os.SCHED_FIFO, 19)}, threads  # one below the loop
            status = Path(f"/proc/{proc.proc.pid}/status").read_text()
            assert int(re.search(r"VmLck:\s+(\d+)", status).group(1)) > 0  # mlockall
    finally:
        obs.close()
        s.stop()
        d.stop()
    assert not [ln for ln in d.lines + s.lines if "WARNING" in ln], d.output() + s.output()


def test_as_root_cpu_latency_is_held_while_the_daemon_runs_and_withdrawn_when_it_stops(shared_dir):
    """cpu_latency_us = 0: the kernel's PM QoS target reads 0 while the daemon runs (its request
    is an open fd on the device) and returns to what it was once the daemon has exited."""
    _need_root()
    before = rt.cpu_latency_target_us()
    assert before is not None and before > 0, before  # nothing else here holds a request
    name = f"rtl{os.getpid() % 10**5}"
    ctl, cfg = _config(shared_dir, name, **{"realtime.cpu_latency_us": "0", "realtime.required": "true"})
    d = Process(["controller", "--config", str(cfg)])
    obs = Observer(name, (f"tcp/127.0.0.1:{ctl}",))
    try:
        wait_for(lambda: obs.status or d.proc.poll() is not None, 30, "the daemon's status")
        assert d.proc.poll() is None, d.output()
        assert rt.cpu_latency_target_us() == 0
        fds = [os.readlink(f"/proc/{d.proc.pid}/fd/{f}") for f in os.listdir(f"/proc/{d.proc.pid}/fd")]
        assert fds.count(rt.CPU_LATENCY_DEV) == 1, fds
        assert obs.status[-1][1]["realtime"] is True
    finally:
        obs.close()
        d.stop()
    assert rt.cpu_latency_target_us() == before
    assert not [ln for ln in d.lines if "WARNING" in ln], d.output()
