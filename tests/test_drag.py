"""Where eq (19)'s drag term is evaluated (`[gains] drag_at`): the paper's measured nu, or the reference's nu*.

Issue 22: with a model that over-estimates the vehicle's drag, the measured form pushes along the vehicle's own
velocity, and above ~1 m/s that push outgrows the law's damping (a runaway through a real ArduSub SITL). At the
reference the term is feedforward: it cannot push on the vehicle's own motion. Pure: no bus, no process.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.config import load_controller, load_vehicle
from service.law import make_params, tracking_law
from service.law_reference import tracking_law_numpy

ROOT = Path(__file__).resolve().parents[1]
BLUEROV2_4DOF = ROOT / "configs" / "vehicles" / "bluerov2_heavy_4dof.toml"
BLUEROV2_4DOF_CONTROLLER = ROOT / "configs" / "controller.bluerov2_4dof.toml"

finite = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False, allow_infinity=False)
vec4 = st.tuples(finite, finite, finite, finite)
angle = st.floats(min_value=-4.0, max_value=4.0, allow_nan=False)


def _setup(drag_at: str):
    v = load_vehicle(BLUEROV2_4DOF)
    g = dataclasses.replace(load_controller(BLUEROV2_4DOF_CONTROLLER).gains, drag_at=drag_at)
    return v.model, g, make_params(v.model, g)


@settings(max_examples=150, deadline=None)
@given(eta=st.tuples(finite, finite, finite, angle), nu=vec4, ref_pos=st.tuples(finite, finite, finite, angle),
       ref_vel=vec4, ref_acc=vec4, z3=vec4)
def test_the_hot_path_matches_the_transcription_for_both_forms(eta, nu, ref_pos, ref_vel, ref_acc, z3):
    for drag_at in ("measured", "reference"):
        model, gains, p = _setup(drag_at)
        o = tracking_law(eta, nu, ref_pos, ref_vel, ref_acc, z3, p)
        tau, z3_dot, hdz = tracking_law_numpy(eta, nu, ref_pos, ref_vel, ref_acc, z3, model, gains)
        np.testing.assert_allclose(o.tau_c, tau, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(tau).max()))
        np.testing.assert_allclose(o.z3_dot, z3_dot, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(z3_dot).max()))


@settings(max_examples=100, deadline=None)
@given(eta=st.tuples(finite, finite, finite, angle), nu=vec4, ref_vel=vec4, z3=vec4)
def test_the_two_forms_differ_by_the_drag_at_the_two_velocities(eta, nu, ref_vel, z3):
    """tau(measured) - tau(reference) = D(nu) nu - D(nu*) nu*, nu* = J^T eta*': nothing else changes."""
    model, _, pm = _setup("measured")
    _, _, pr = _setup("reference")
    ref_pos = (0.0, 0.0, 0.0, 0.0)
    a = tracking_law(eta, nu, ref_pos, ref_vel, (0.0,) * 4, z3, pm)
    b = tracking_law(eta, nu, ref_pos, ref_vel, (0.0,) * 4, z3, pr)
    c, s = math.cos(eta[3]), math.sin(eta[3])
    nu_star = np.array([c * ref_vel[0] + s * ref_vel[1], -s * ref_vel[0] + c * ref_vel[1], ref_vel[2], ref_vel[3]])
    nu = np.asarray(nu)
    want = model.D.matrix(nu) @ nu - model.D.matrix(nu_star) @ nu_star
    np.testing.assert_allclose(np.subtract(a.tau_c, b.tau_c), want, rtol=1e-9, atol=1e-9)
    assert a.z3_dot == b.z3_dot


def test_at_a_reference_at_rest_the_reference_form_brakes_at_any_speed():
    """The latch of issue 22: the reference at the vehicle, at rest; the vehicle moving. The paper's form pushes along
    the motion above ~1 m/s with the BlueROV2 file's 141 v|v| of surge drag; the reference form always brakes."""
    _, _, pm = _setup("measured")
    _, _, pr = _setup("reference")
    zero = (0.0,) * 4
    pushes = []
    for u in np.linspace(0.05, 3.0, 60):
        for axis in range(4):
            nu = [0.0] * 4
            nu[axis] = float(u)
            brake = tracking_law(zero, nu, zero, zero, zero, zero, pr).tau_c[axis]
            assert brake < 0.0, (axis, u, brake)
            if tracking_law(zero, nu, zero, zero, zero, zero, pm).tau_c[axis] > 0.0:
                pushes.append((axis, float(u)))
    # the measured form does push (surge above ~1 m/s): the test tells the two apart
    assert any(axis == 0 and u < 1.5 for axis, u in pushes), pushes
