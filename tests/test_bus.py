"""The bus schema: codecs round-trip, and no payload whatever makes a decoder misbehave."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service import bus

ENV = bus.Envelope("node-1", 7, 1.7e9)
DECODERS = [bus.decode_nav, bus.decode_setpoint, bus.decode_wrench, bus.decode_thrusters, bus.decode_rc,
            bus.decode_control, bus.decode_params_request, bus.decode_bridge_control, bus.decode_map]


def test_round_trips():
    n = bus.decode_nav(bus.encode_nav(ENV, (1.0, 2.0, 0.5), (0.1, 0.0, -0.2)))
    assert n == bus.Nav(ENV, (1.0, 2.0, 0.5), (0.1, 0.0, -0.2))
    g = bus.decode_setpoint(bus.encode_goal(ENV, (1.0, 2.0, 0.5), speed=0.3))
    assert isinstance(g, bus.Goal) and g.speed == 0.3 and g.eta == (1.0, 2.0, 0.5)
    r = bus.decode_setpoint(bus.encode_reference(ENV, (1, 2, 3), (0.1, 0.2, 0.3), (0, 0, 0)))
    assert isinstance(r, bus.ReferenceSample) and r.eta_dot == (0.1, 0.2, 0.3)
    w = bus.decode_wrench(bus.encode_wrench(ENV, (1.0, -2.0, 3.0), "ACTIVE", 0.5, (True, False, False), 41))
    assert w.tau == (1.0, -2.0, 3.0) and w.fraction == 0.5 and w.saturated == (True, False, False) and w.nav_seq == 41
    assert bus.decode_thrusters(bus.encode_thrusters(ENV, (0.5, -1.0), "HOLD")).u == (0.5, -1.0)
    assert bus.decode_rc(bus.encode_rc(ENV, (1500,) * 8, "STANDBY")).pwm == (1500,) * 8
    assert bus.decode_control(bus.encode_control(ENV, "arm")).cmd == "arm"
    assert bus.decode_params_request(bus.encode_params_request(ENV, {"K2": [1, 2, 3]})).set == {"K2": [1, 2, 3]}
    assert bus.decode_params_request(bus.encode_params_request(ENV)).set is None


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\xc1", "malformed"),
        (msgpack.packb("nav"), "malformed"),
        (b"x" * 5000, "oversize"),
        (msgpack.packb({"v": 2, "src": "a", "seq": 1, "t": 1.0, "eta": [0, 0, 0], "nu": [0, 0, 0]}), "version"),
        (msgpack.packb({"v": True, "src": "a", "seq": 1, "t": 1.0, "eta": [0, 0, 0], "nu": [0, 0, 0]}), "version"),
        (msgpack.packb({"v": 1, "src": "a", "seq": 1, "t": 1.0, "eta": [0, 0, 0]}), "fields"),
        (msgpack.packb({"v": 1, "src": "a", "seq": -1, "t": 1.0, "eta": [0, 0, 0], "nu": [0, 0, 0]}), "type"),
        (msgpack.packb({"v": 1, "src": "a", "seq": 1, "t": 1.0, "eta": [0, 0, "0"], "nu": [0, 0, 0]}), "type"),
        (msgpack.packb({"v": 1, "src": "a", "seq": 1, "t": math.nan, "eta": [0, 0, 0], "nu": [0, 0, 0]}), "nonfinite"),
        (msgpack.packb({"v": 1, "src": "a", "seq": 1, "t": 1.0, "eta": [0, 0, 0], "nu": [1e3, 0, 0]}), "range"),
    ],
)
def test_nav_rejections(payload, reason):
    with pytest.raises(bus.BusError) as e:
        bus.decode_nav(payload)
    assert e.value.reason == reason


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1) | st.floats() | st.text(max_size=20) | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=6),
    max_leaves=20,
)
near_valid = st.fixed_dictionaries(
    {"v": st.sampled_from([1, 1, 2, 1.0, "1"]), "src": st.text(max_size=70), "seq": st.integers(-5, 2**64 - 1) | st.floats(),
     "t": st.floats(), "eta": st.lists(st.floats(), max_size=4), "nu": st.lists(st.floats() | st.integers(-(2**63), 2**63 - 1), max_size=4),
     "kind": st.sampled_from(["goal", "reference", "x"]), "cmd": st.sampled_from(["arm", "disarm", "hold", "fly"])},
    optional={"speed": st.floats(), "eta_dot": st.lists(st.floats(), max_size=4), "extra": msgpack_values},
)


@settings(max_examples=500, deadline=None)
@given(value=msgpack_values | near_valid)
def test_decoders_only_ever_raise_bus_error(value):
    payload = msgpack.packb(value, use_bin_type=True)
    for decode in DECODERS:
        try:
            msg = decode(payload)
        except bus.BusError:
            continue
        # whatever gets through is finite
        for field in ("eta", "nu", "tau", "u", "eta_dot", "eta_ddot"):
            if hasattr(msg, field):
                assert all(math.isfinite(x) for x in getattr(msg, field))


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=300))
def test_arbitrary_bytes(data):
    for decode in DECODERS:
        try:
            decode(data)
        except bus.BusError:
            pass


def test_gate_order_age_and_restart():
    g = bus.Gate()
    ok, _, g = g.admit(bus.Envelope("a", 5, 100.0), 100.1, 0.5)
    assert ok
    assert g.admit(bus.Envelope("a", 5, 100.2), 100.2, 0.5)[:2] == (False, "out_of_order")
    assert g.admit(bus.Envelope("a", 4, 100.2), 100.2, 0.5)[:2] == (False, "out_of_order")
    assert g.admit(bus.Envelope("a", 6, 99.0), 100.2, 0.5)[:2] == (False, "stale")
    assert g.admit(bus.Envelope("a", 6, 101.0), 100.2, 0.5)[:2] == (False, "future")
    ok, _, g2 = g.admit(bus.Envelope("b", 0, 100.2), 100.2, 0.5)  # a restarted publisher
    assert ok and g2.marks == (("b", 0), ("a", 5))
    assert g.marks == (("a", 5),)  # the gate itself is unchanged: pure
    # a replay of the earlier instance is still out of order; its new samples are not
    assert g2.admit(bus.Envelope("a", 5, 100.2), 100.2, 0.5)[:2] == (False, "out_of_order")
    ok, _, g3 = g2.admit(bus.Envelope("a", 6, 100.2), 100.2, 0.5)
    assert ok and g3.marks == (("a", 6), ("b", 0))


def test_gate_remembers_a_bounded_number_of_sources():
    g = bus.Gate()
    for i in range(3 * bus.GATE_SOURCES):
        ok, _, g = g.admit(bus.Envelope(f"cli-{i}", 1, 100.0), 100.0, 0.5)
        assert ok
    assert len(g.marks) == bus.GATE_SOURCES and g.marks[0] == (f"cli-{3 * bus.GATE_SOURCES - 1}", 1)
    assert g.admit(bus.Envelope(f"cli-{3 * bus.GATE_SOURCES - 2}", 1, 100.0), 100.0, 0.5)[:2] == (False, "out_of_order")


def test_keys():
    k = bus.Keys("rov-1")
    assert k.nav == "phtrack/rov-1/nav" and k.cmd_rc == "phtrack/rov-1/cmd/rc" and k.alive("sim") == "phtrack/rov-1/alive/sim"
    with pytest.raises(ValueError):
        bus.Keys("a/b")
