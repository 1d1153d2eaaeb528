"""Issue 16, first part: `phtrack router` (a Zenoh router in a zenoh-python session) and `phtrack fleet`.

Real routers as subprocesses on loopback: a "vehicle" router and a "shore" router linked to
it; a node on the vehicle side (a peer that listens, as the daemon does) and a client on the
shore side see each other's samples through both routers; `phtrack fleet` on shore lists the
vehicles whose controller token is alive, with their newest status, and sees one leave.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import zenoh

from clients.launch import Process, free_port, wait_for
from clients.router import router_config
from service import bus
from service.config import ZenohConfig
from service.transport import open_session

from conftest import ROOT


def test_router_config_is_a_router_on_the_given_endpoints():
    c = router_config(("tcp/127.0.0.1:1",), ("tcp/127.0.0.1:2", "tcp/127.0.0.1:3"), 500)
    assert json.loads(c.get_json("mode")) == "router"
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:2", "tcp/127.0.0.1:3"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("transport/link/tx/lease")) == 500


def test_router_refuses_bad_arguments():
    def run(*args):
        return subprocess.run([sys.executable, "-m", "clients.cli", "router", *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=30)
    r = run()
    assert r.returncode == 2 and "--listen" in r.stderr, r.stderr
    r = run("--listen", "tcp/127.0.0.1:notaport")
    assert r.returncode == 2 and "notaport" in r.stderr, r.stderr
    r = run("--listen", "tcp/127.0.0.1:1", "--lease-ms", "5")
    assert r.returncode == 2 and "100-60000" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "clients.cli", "fleet", "--connect", "tcp/127.0.0.1"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--connect 'tcp/127.0.0.1' has no port" in r.stderr, r.stderr


def _status(name: str, seq: int, mode: str, eta: list[float]) -> bytes:
    return bus.pack({"v": bus.SCHEMA_VERSION, "src": f"{name}-test", "seq": seq, "t": time.time(), "mode": mode,
                     "reason": "test", "eta": eta})


def test_two_routers_carry_samples_and_fleet_lists_the_vehicle(tmp_path):
    node_port, vehicle_port, shore_port = free_port(), free_port(), free_port()
    vehicle = Process(["router", "--listen", f"tcp/127.0.0.1:{vehicle_port}", "--connect", f"tcp/127.0.0.1:{node_port}"])
    shore = Process(["router", "--listen", f"tcp/127.0.0.1:{shore_port}", "--connect", f"tcp/127.0.0.1:{vehicle_port}"])
    # the vehicle's node: a peer listening on its own port, as the daemon on its mesh
    node = open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{node_port}",), connect=(), config_file=None))
    # on shore: a client-side session that connects to the shore router only
    watcher = open_session(ZenohConfig(listen=(), connect=(f"tcp/127.0.0.1:{shore_port}",), config_file=None))
    got: list[bytes] = []
    token = None
    try:
        wait_for(lambda: any("routers linked: 1" in ln for ln in shore.lines), 15, "the shore router linked to the vehicle's")
        sub = watcher.declare_subscriber("phtrack/rov_a/status", lambda s: got.append(s.payload.to_bytes()))
        token = node.liveliness().declare_token("phtrack/rov_a/alive/controller")
        pub = node.declare_publisher("phtrack/rov_a/status")
        seq = 0

        def publish():
            nonlocal seq
            seq += 1
            pub.put(_status("rov_a", seq, "HOLD", [1.5, -2.0, 0.25]))
            return got

        wait_for(publish, 15, "a vehicle sample on shore through two routers")
        # fleet, on shore, while the node keeps publishing at 5 Hz as a daemon does
        stop = False

        def keep_publishing():
            while not stop:
                publish()
                time.sleep(0.2)

        import threading
        t = threading.Thread(target=keep_publishing, daemon=True)
        t.start()
        try:
            r = subprocess.run([sys.executable, "-m", "clients.cli", "fleet", "--connect", f"tcp/127.0.0.1:{shore_port}",
                                "--json"], cwd=ROOT, capture_output=True, text=True, timeout=30)
            assert r.returncode == 0, r.stderr
            rows = json.loads(r.stdout)["vehicles"]
            assert [row["vehicle"] for row in rows] == ["rov_a"], rows
            assert rows[0]["mode"] == "HOLD" and rows[0]["eta"] == [1.5, -2.0, 0.25], rows
            assert 0 <= rows[0]["age_s"] < 1.0, rows
            text = subprocess.run([sys.executable, "-m", "clients.cli", "fleet", "--connect", f"tcp/127.0.0.1:{shore_port}"],
                                  cwd=ROOT, capture_output=True, text=True, timeout=30).stdout
            assert "rov_a" in text and "HOLD" in text and "14.3 deg" in text, text
        finally:
            stop = True
            t.join(2)
        # the vehicle's controller leaves: shore's liveliness no longer has it
        token.undeclare()
        token = None
        gone = lambda: not list(watcher.liveliness().get("phtrack/*/alive/controller", timeout=0.5))  # noqa: E731
        wait_for(gone, 10, "the vehicle gone on shore")
        sub.undeclare()
    finally:
        if token is not None:
            token.undeclare()
        watcher.close()
        node.close()
        assert shore.stop() == 0, shore.output()
        assert vehicle.stop() == 0, vehicle.output()


def test_zenoh_session_in_router_mode_is_available():
    """The eclipse-zenoh wheel routes in a Python session (no zenohd on PyPI): a router opens."""
    port = free_port()
    s = zenoh.open(router_config((f"tcp/127.0.0.1:{port}",), (), 1000))
    try:
        assert str(s.info.zid())
    finally:
        s.close()
