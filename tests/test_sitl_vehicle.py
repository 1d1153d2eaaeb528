"""ArduSub SITL's own vehicle (configs/vehicles/ardusub_sitl*.toml, configs/sim.ardusub_sitl*.toml) against
SIM_Submarine's formulas, re-coded here from the C++ (ArduPilot master of 2025-07-21:
libraries/SITL/SIM_Submarine.{h,cpp}, SIM_Aircraft.cpp update_dynamics, libraries/AP_Motors/AP_Motors6DOF.cpp,
ArduSub/mode_manual.cpp), not from the TOML files: for RC stick PWMs, the face's mixing and curve and the plant's
thrusters give the forces, and the plant's accelerations are the ones SIM_Submarine integrates; the surface and its
floating depth; [sim] thrust_scale. Pure and fast: no process, no bus."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from plant_sim import ardusub_face as face
from plant_sim.config import load_sim
from plant_sim.dynamics import derivatives, floating_depth, heave_static_force, plant_params, rk4_step
from plant_sim.process import Plant
from plant_sim.sim import initial, step
from plant_sim.thrusters import lag, targets_from_normalised, targets_from_wrench, thruster_model, wrench
from service.config import ConfigError

from conftest import ROOT

SIM4 = ROOT / "configs" / "sim.ardusub_sitl_4dof.toml"
SIM3 = ROOT / "configs" / "sim.ardusub_sitl.toml"

# ---------------------------------------------------------------- SIM_Submarine, re-coded from the C++

GRAVITY_MSS = 9.80665  # AP_Math/definitions.h
WATER_DENSITY = 1023.6  # kg/m^3, Submarine::water_density
WEIGHT = 10.5  # kg, frame_property.weight: every translational force / this
THRUST = 51.48  # N, frame_property.thrust
MOUNT_RADIUS = 0.25  # m, thruster_mount_radius
HEIGHT = 0.254  # m, frame_property.height
SPHERE_R = 0.2  # m, equivalent_sphere_radius
VOLUME = 4 * math.pi * SPHERE_R ** 3 / 3
MASS = VOLUME * 500.0  # density 500 kg/m^3: 16.75 kg, for rotation and buoyancy
INERTIA = 2 * (MASS * SPHERE_R ** 2 / 5)
AREA = math.pi / 4 * (VOLUME * 3.0 / 4.0) ** (2.0 / 3.0)  # equivalent_sphere_area, as the code computes it
LINEAR_CD = (1.4, 1.8, 2.0)
ANGULAR_CD = 1.05
SIM_BUOYANCY = 1.0  # N, SITL.cpp: AP_GROUPINFO_FRAME("BUOYANCY", ..., 1, AP_PARAM_FRAME_SUB)
# (roll, pitch, yaw, throttle, forward, lateral) per motor: SIM_Submarine.cpp vectored_thrusters / vectored_6dof_thrusters,
# the same as AP_Motors6DOF::setup_motors' SUB_FRAME_VECTORED / SUB_FRAME_VECTORED_6DOF
FACTORS = {
    "vectored": ((0, 0, 1, 0, -1, 1), (0, 0, -1, 0, -1, -1), (0, 0, -1, 0, 1, 1), (0, 0, 1, 0, 1, -1),
                 (1, 0, 0, -1, 0, 0), (-1, 0, 0, -1, 0, 0)),
    "vectored_6dof": ((0, 0, 1, 0, -1, 1), (0, 0, -1, 0, -1, -1), (0, 0, -1, 0, 1, 1), (0, 0, 1, 0, 1, -1),
                      (1, -1, 0, -1, 0, 0), (-1, -1, 0, -1, 0, 0), (1, 1, 0, -1, 0, 0), (-1, 1, 0, -1, 0, 0)),
}


def c_norm_input(pwm: int) -> float:
    """RC_Channel::norm_input with RCn_MIN/TRIM/MAX 1100/1500/1900 (MANUAL: no dead zone)."""
    v = (pwm - 1500) / (1500 - 1100) if pwm < 1500 else (pwm - 1500) / (1900 - 1500)
    return max(-1.0, min(1.0, v))


def c_motor_pwms(rc: dict[str, int], frame: str) -> list[int]:
    """ModeManual::run -> AP_Motors6DOF output_armed_stabilizing_vectored(_6dof) -> calc_thrust_to_pwm (MOT_PWM 1100-1900,
    the float -> int16_t conversion truncating), every MOT_n_DIRECTION 1, roll and pitch sticks neutral."""
    yaw, fwd, lat = (c_norm_input(rc.get(k, 1500)) for k in ("yaw", "forward", "lateral"))
    thr = 2.0 * ((c_norm_input(rc.get("throttle", 1500)) + 1.0) / 2.0 - 0.5)  # get_throttle_bidirectional
    fac = FACTORS[frame]
    if frame == "vectored_6dof":
        rpt = [thr * f[3] for f in fac]
        yfl = [yaw * f[2] + fwd * f[4] + lat * f[5] for f in fac]
        rpt_max = max([1.0] + [abs(x) for x in rpt])
        yfl_max = max([1.0] + [abs(x) for x in yfl])
        out = [max(-1.0, min(1.0, a / rpt_max + b / yfl_max)) for a, b in zip(rpt, yfl)]
    else:
        limit = max(0.0, 1.0 - 1.0 * abs(thr))  # MOT_FV_CPLNG_K 1.0
        direction = (-1, -1, 1, 1, 0, 0)
        out = []
        for f, d in zip(fac, direction):
            fl = fwd
            if fwd != 0.0 and d != 0 and (fwd < 0) == (d < 0):
                fl = max(-limit, min(limit, fwd))
            out.append(max(-1.0, min(1.0, yaw * f[2] + thr * f[3] + fl * f[4] + lat * f[5])))
    return [int(1500 + o * 400) for o in out]  # int16_t(1500 + thrust_in * range): truncated toward zero


def c_thrust(pwm: int) -> float:
    """Submarine::calculate_forces: output (pwm - 1500) / 400 if 1000 < pwm < 2000 and not 1475 <= pwm <= 1525."""
    output = (pwm - 1500) / 400.0 if (1000 < pwm < 2000 and (pwm < 1475 or pwm > 1525)) else 0.0
    return output * abs(output) * THRUST


def c_thruster_wrench(pwms: list[int], frame: str) -> tuple[np.ndarray, np.ndarray]:
    """(body force N, body torque N m) of the thrusters: linear = (forward, lateral, -throttle) * T,
    rotational = (roll, pitch, yaw) * T * thruster_mount_radius (calculate_forces, times weight and inertia)."""
    force, torque = np.zeros(3), np.zeros(3)
    for f, pwm in zip(FACTORS[frame], pwms):
        t = c_thrust(pwm)
        force += np.array([f[4], f[5], -f[3]]) * t
        torque += np.array([f[0], f[1], f[2]]) * t * MOUNT_RADIUS
    return force, torque


def c_buoyancy_acceleration(z: float) -> float:
    """Submarine::calculate_buoyancy_acceleration (m/s^2, up) at position.z (down)."""
    below = z - HEIGHT / 2
    if below < 0:
        return 0.0
    if below > HEIGHT / 2:
        return GRAVITY_MSS + SIM_BUOYANCY / MASS
    return GRAVITY_MSS + (SIM_BUOYANCY * below / HEIGHT) / MASS


def c_body_accel(z: float, uvw, r: float, pwms: list[int], frame: str) -> tuple[np.ndarray, float]:
    """Level vehicle: (body acceleration with gravity added as update_dynamics does, yaw acceleration)."""
    force, torque = c_thruster_wrench(pwms, frame)
    v2 = np.array([abs(x) * x for x in uvw])
    drag = v2 * WATER_DENSITY * AREA / 2.0 * np.array(LINEAR_CD)  # calculate_drag_force
    accel = np.array([0.0, 0.0, -c_buoyancy_acceleration(z)]) + force / WEIGHT - drag / WEIGHT
    accel[2] += GRAVITY_MSS  # accel_earth += (0, 0, g), the vehicle level
    yaw_drag = abs(r) * r * ANGULAR_CD * AREA * 1000 / 2 * SPHERE_R  # calculate_angular_drag_torque
    return accel, (torque[2] - yaw_drag) / INERTIA


# ---------------------------------------------------------------- the face and the plant

STICKS = {"forward": face.CH_FORWARD, "lateral": face.CH_LATERAL, "yaw": face.CH_YAW, "throttle": face.CH_THROTTLE}
# each stick alone: full range, both ends of the dead zone's neighbourhood (not 1475 / 1525 themselves: see below)
PWMS = (1100, 1150, 1250, 1333, 1400, 1450, 1474, 1476, 1490, 1500, 1510, 1524, 1526, 1550, 1600, 1667, 1750, 1850, 1900)


def face_thruster_forces(rc: dict[str, int], thrusters, frame: str) -> tuple[float, ...]:
    """The face in MANUAL, armed: its sticks -> mixing -> motor PWM -> curve, composed as ArduSubFace._motors does."""
    radio = [1500] * 16
    for k, v in rc.items():
        radio[STICKS[k]] = v
    yaw, fwd, lat = (face.norm_input(radio[c]) for c in (face.CH_YAW, face.CH_FORWARD, face.CH_LATERAL))
    thr = face.throttle_bidirectional(radio[face.CH_THROTTLE])
    outputs = face.motor_outputs(yaw, fwd, lat, frame, thr) + face.vertical_outputs(thr, 0.0, 0.0, frame)
    pwm = tuple(face.motor_pwm(o) for o in outputs)
    return face.thruster_forces(pwm[:len(thrusters)], thrusters, face.output_signs(thrusters, frame))


def plant_wrench(cfg, forces) -> tuple[float, ...]:
    """The body wrench the plant's thrusters apply for the face's per-thruster forces (lag settled)."""
    tm = thruster_model(cfg.vehicle.thrusters, cfg.thruster_tau_s, cfg.vehicle.n, cfg.thrust_scale)
    return wrench(tm, lag(tm, (0.0,) * len(forces), forces, 1e-3))


def _cases():
    for name in STICKS:
        for pwm in PWMS:
            yield {name: pwm}
    # two sticks together: within range (no normalisation) and beyond it (the 6dof frame scales, vectored clamps)
    yield from ({"forward": 1700, "yaw": 1600}, {"forward": 1300, "lateral": 1700}, {"lateral": 1200, "yaw": 1800},
                {"forward": 1900, "yaw": 1700}, {"forward": 1900, "lateral": 1900, "yaw": 1100},
                {"forward": 1700, "throttle": 1300}, {"lateral": 1600, "throttle": 1800})


CASES = list(_cases())


@pytest.fixture(scope="module")
def sitl4():
    return load_sim(SIM4)


@pytest.fixture(scope="module")
def sitl3():
    return load_sim(SIM3)


def _tolerance(rc: dict[str, int], frame: str) -> float:
    """N (or N m): exact but for float rounding, unless a motor's output maps to a PWM that is not whole (the 6dof
    frame scaling two sticks down together): AP_Motors6DOF's calc_thrust_to_pwm truncates it, the face rounds, up to
    1 us apart, which moves one motor's thrust by at most 51.48 * (2 |o| + 1/400) / 400 < 0.26 N."""
    yaw, fwd, lat = (c_norm_input(rc.get(k, 1500)) for k in ("yaw", "forward", "lateral"))
    raw = [f[2] * yaw + f[4] * fwd + f[5] * lat for f in FACTORS[frame][:4]]
    peak = max([1.0] + [abs(x) for x in raw])
    whole = all(abs(400 * x / peak - round(400 * x / peak)) < 1e-9 for x in raw)
    return 1e-6 if whole else 0.5


@pytest.mark.parametrize("rc", CASES, ids=lambda rc: ",".join(f"{k}{v}" for k, v in rc.items()))
def test_face_and_plant_give_sim_submarines_thrust_4dof(sitl4, rc):
    frame = "vectored_6dof"
    assert face.frame_for(sitl4.vehicle.thrusters) == frame
    tau = plant_wrench(sitl4, face_thruster_forces(rc, sitl4.vehicle.thrusters, frame))
    force, torque = c_thruster_wrench(c_motor_pwms(rc, frame), frame)
    tol = _tolerance(rc, frame)
    np.testing.assert_allclose(tau, (force[0], force[1], force[2], torque[2]), rtol=1e-5, atol=tol)
    # the roll and pitch torques SIM_Submarine gives these sticks: none (the level plant has none to give)
    assert abs(torque[0]) < 1e-9 and abs(torque[1]) < 1e-9


@pytest.mark.parametrize("rc", [rc for rc in CASES if "throttle" not in rc],
                         ids=lambda rc: ",".join(f"{k}{v}" for k, v in rc.items()))
def test_face_and_plant_give_sim_submarines_thrust_3dof(sitl3, rc):
    frame = "vectored"
    assert face.frame_for(sitl3.vehicle.thrusters) == frame
    tau = plant_wrench(sitl3, face_thruster_forces(rc, sitl3.vehicle.thrusters, frame))
    force, torque = c_thruster_wrench(c_motor_pwms(rc, frame), frame)
    np.testing.assert_allclose(tau, (force[0], force[1], torque[2]), rtol=1e-5, atol=1e-6)  # clamped, never scaled


def test_full_sticks_in_numbers(sitl4):
    # the figures docs/sim.md quotes: 4 x 51.48 N of surge, sway and heave, 4 x 51.48 x 0.25 N m of yaw
    for stick, index, want in (("forward", 0, 205.92), ("lateral", 1, 205.92), ("throttle", 2, -205.92), ("yaw", 3, 51.48)):
        tau = plant_wrench(sitl4, face_thruster_forces({stick: 1900}, sitl4.vehicle.thrusters, "vectored_6dof"))
        assert tau[index] == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("pwm", (1475, 1525))
def test_dead_zone_ends_give_no_thrust(sitl4, pwm):
    tau = plant_wrench(sitl4, face_thruster_forces({"forward": pwm}, sitl4.vehicle.thrusters, "vectored_6dof"))
    assert c_thruster_wrench(c_motor_pwms({"forward": pwm}, "vectored_6dof"), "vectored_6dof")[0][0] == 0.0
    assert tau[0] == 0.0


STATES = (  # D (m), (u, v, w) m/s, r rad/s: above the water, in the fade, at the step, deep; at rest and moving
    (0.0, (0.0, 0.0, 0.0), 0.0), (0.1, (0.3, -0.2, 0.5), 0.4), (0.127, (0.0, 0.0, 0.0), 0.0),
    (0.15, (-0.8, 0.1, -0.3), -1.2), (0.254, (0.0, 0.0, 0.0), 0.0), (0.26, (1.5, 0.0, 0.0), 0.0),
    (3.0, (0.7, -0.6, 0.9), 0.8), (10.0, (-2.0, 1.4, -1.7), -2.5),
)


@pytest.mark.parametrize("state", STATES, ids=lambda s: f"D{s[0]}")
@pytest.mark.parametrize("rc", ({}, {"forward": 1800, "yaw": 1350}, {"lateral": 1250, "throttle": 1700}),
                         ids=("neutral", "forward-yaw", "lateral-up"))
def test_plant_accelerations_are_sim_submarines(sitl4, state, rc):
    # the plant's body accelerations with the SITL file and its surface are those SIM_Submarine integrates: thrust,
    # drag, buoyancy and gravity over 10.5 kg, yaw over 2 m r^2 / 5; its body-axis u' = a_x + r v, v' = a_y - r u
    # (velocity integrated in earth axes), so a_body = (u' - r v, v' + r u)
    depth, (u, v, w), r = state
    pp = plant_params(sitl4.vehicle, surface=sitl4.surface)
    tau = plant_wrench(sitl4, face_thruster_forces(rc, sitl4.vehicle.thrusters, "vectored_6dof"))
    psi = 0.7
    d = derivatives((1.0, -2.0, depth, psi, u, v, w, r), tau, (0.0,) * 4, pp)
    a, r_dot = c_body_accel(depth, (u, v, w), r, c_motor_pwms(rc, "vectored_6dof"), "vectored_6dof")
    got = (d[4] - r * v, d[5] + r * u, d[6])
    tol = max(_tolerance(rc, "vectored_6dof"), 1e-4)  # N: a truncated motor PWM (forward-yaw is scaled down)
    np.testing.assert_allclose(got, a, rtol=1e-5, atol=tol / WEIGHT)
    assert d[7] == pytest.approx(r_dot, rel=1e-5, abs=tol * MOUNT_RADIUS / INERTIA)
    assert d[2] == w and d[3] == r  # level: D' = w, psi' = r


def test_floating_depth_and_the_surface(sitl4):
    pp = plant_params(sitl4.vehicle, surface=sitl4.surface)
    assert floating_depth(pp) == pytest.approx(HEIGHT / 2)
    # the static heave force as SIM_Submarine's buoyancy gives it on the 10.5 kg body
    for depth in (-1.0, 0.0, 0.126, 0.127, 0.2, 0.254, 0.2541, 5.0):
        assert heave_static_force(depth, pp) == pytest.approx(WEIGHT * (GRAVITY_MSS - c_buoyancy_acceleration(depth)),
                                                              rel=1e-5, abs=1e-6)
    # no surface: the vehicle file's constant net buoyancy, D = 0 nothing special (the BlueROV2 and paper files)
    bare = plant_params(sitl4.vehicle)
    assert heave_static_force(-3.0, bare) == heave_static_force(3.0, bare) == sitl4.vehicle.net_buoyancy_n
    assert floating_depth(bare) is None


def _settle(cfg, start_depth: float, up_thrust_n: float, t_end: float, dt: float = 0.004):
    """Depths of a free run from rest at start_depth with a constant upward thrust (RK4 at 250 Hz: fast, and the step
    at the surface is the only thing it does not resolve exactly)."""
    pp = plant_params(cfg.vehicle, surface=cfg.surface)
    x = (0.0, 0.0, start_depth, 0.0, 0.0, 0.0, 0.0, 0.0)
    tau, out = (0.0, 0.0, -up_thrust_n, 0.0), []
    for _ in range(int(t_end / dt)):
        x = rk4_step(x, tau, (0.0,) * 4, dt, pp)
        out.append(x[2])
    return np.array(out)


def test_buoyant_vehicle_rises_to_the_surface_and_floats_there(sitl4):
    # from 2 m down it rises (0.627 N up, drag 69 w|w|: terminal 0.095 m/s), reaches the surface and bounces off
    # it, never more than a few mm above D = 0.127 m: out of the water it falls at g
    d = _settle(sitl4, 2.0, 0.0, 60.0)
    assert d.min() > HEIGHT / 2 - 0.005
    assert d[-2500:].mean() == pytest.approx(HEIGHT / 2, abs=0.02)
    # dropped in at D = 0 as SITL starts: falls 0.127 m at g, plunges, comes back up to float
    d = _settle(sitl4, 0.0, 0.0, 60.0)
    assert d.max() > 0.3 and d[-2500:].min() > HEIGHT / 2 - 0.005 and d[-2500:].mean() < HEIGHT / 2 + 0.03


def test_thrust_up_less_than_the_weight_cannot_lift_it_out(sitl4):
    # 80 N up (full throttle gives 206 N, the weight is 103 N): held at the surface, not above it
    d = _settle(sitl4, 0.5, 80.0, 8.0)
    assert d[-500:].min() > HEIGHT / 2 - 0.01 and d[-500:].max() < HEIGHT / 2 + 0.01


def test_without_a_surface_it_rises_through_zero(sitl4):
    cfg = dataclasses.replace(load_sim(SIM4), surface=None)
    assert _settle(cfg, 0.3, 0.0, 10.0)[-1] < 0.0


# ---------------------------------------------------------------- thrust_scale


def _copy(tmp_path, base, **overrides) -> object:
    """A copy of a sim file in tmp with [sim] keys replaced (added when the file lacks them), its vehicle path absolute."""
    text = base.read_text()
    text = re.sub(r'^vehicle = "(.*)"', lambda m: f'vehicle = "{(base.parent / m.group(1)).resolve()}"', text, flags=re.M)
    for key, value in overrides.items():
        if re.search(rf"^{key} = ", text, flags=re.M):
            text = re.sub(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
        else:
            text = text.replace("[sim]\n", f"[sim]\n{key} = {value}\n", 1)
    p = tmp_path / f"sim-{len(list(tmp_path.iterdir()))}.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("scale", (0.5, 2.0, 4.0))
def test_thrust_scale_scales_every_thruster_behind_the_face(tmp_path, sitl4, scale):
    cfg = load_sim(_copy(tmp_path, SIM4, thrust_scale=scale))
    assert cfg.thrust_scale == scale
    plant = Plant(cfg)  # as `phtrack sim` builds it (no bus opened)
    for rc in ({"forward": 1800}, {"lateral": 1300}, {"yaw": 1650}, {"throttle": 1750}):
        forces = face_thruster_forces(rc, cfg.vehicle.thrusters, "vectored_6dof")
        s, tau = step(initial(cfg.start, len(forces)), forces, plant.dt, plant.pp, plant.tm, cfg.disturbance, plant.rng)
        np.testing.assert_allclose(tau, scale * np.array(plant_wrench(sitl4, forces)), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s.forces, scale * np.array(forces), rtol=1e-12)  # status "forces": what is applied


def test_thrust_scale_on_every_command_path(sitl3):
    # wrench and normalised commands of the daemon (no face) are scaled as the face's motors are
    tm1 = thruster_model(sitl3.vehicle.thrusters, 0.0, 3)
    tm2 = thruster_model(sitl3.vehicle.thrusters, 0.0, 3, gain=2.0)
    for targets in (targets_from_wrench(tm1, (40.0, -20.0, 5.0)), targets_from_normalised(tm1, (0.5, -1.0, 0.2, 1.0))):
        one = wrench(tm1, lag(tm1, (0.0,) * 4, targets, 1e-3))
        two = wrench(tm2, lag(tm2, (0.0,) * 4, targets, 1e-3))
        np.testing.assert_allclose(two, 2.0 * np.array(one), rtol=1e-12)
    with pytest.raises(ValueError, match="thrust gain"):
        thruster_model(sitl3.vehicle.thrusters, 0.0, 3, gain=0.0)


def test_thrust_scale_speed(sitl4):
    # steady surge speed under full forward stick: sqrt(scale * 205.92 N / 48.28 N/(m/s)^2), 2.065 m/s at 1x
    speeds = []
    for scale in (0.5, 1.0, 4.0):
        tm = thruster_model(sitl4.vehicle.thrusters, 0.0, 4, scale)
        pp = plant_params(sitl4.vehicle)
        forces = face_thruster_forces({"forward": 1900}, sitl4.vehicle.thrusters, "vectored_6dof")
        tau = wrench(tm, lag(tm, (0.0,) * 8, forces, 1e-3))
        x = (0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        for _ in range(500):  # 5 s, tau = 10.5 / (48.3 * 2 m/s) ~ 0.1 s: settled
            x = rk4_step(x, (tau[0], 0.0, 0.0, 0.0), (0.0,) * 4, 0.01, pp)
        speeds.append(x[4])
    cd = WATER_DENSITY * AREA / 2.0 * LINEAR_CD[0]
    np.testing.assert_allclose(speeds, [math.sqrt(k * 4 * THRUST / cd) for k in (0.5, 1.0, 4.0)], rtol=1e-4)


# ---------------------------------------------------------------- the [sim] keys


def test_the_new_keys_default_to_the_old_behaviour():
    for name in ("sim.toml", "sim.bluerov2.toml", "sim.bluerov2_4dof.toml", "sim.paper_4dof.toml", "sim.realistic.toml"):
        cfg = load_sim(ROOT / "configs" / name)
        assert cfg.thrust_scale == 1.0 and cfg.surface is None, name
    cfg = load_sim(SIM4)
    assert (cfg.surface.height_m, cfg.surface.weight_n) == (0.254, pytest.approx(WEIGHT * GRAVITY_MSS, rel=1e-6))
    assert cfg.thruster_tau_s == 0.0 and cfg.start == (0.0, 0.0, 0.0, 0.0)
    assert all(x == 0.0 for x in cfg.disturbance.current)


@pytest.mark.parametrize("base,overrides,key,says", [
    (SIM4, {"thrust_scale": "0.05"}, "thrust_scale", "[0.1, 10]"),
    (SIM4, {"thrust_scale": "11.0"}, "thrust_scale", "[0.1, 10]"),
    (SIM4, {"thrust_scale": "nan"}, "thrust_scale", "[0.1, 10]"),
    (SIM4, {"thrust_scale": '"2"'}, "thrust_scale", "finite number"),
    (SIM4, {"surface": '"yes"'}, "surface", "true or false"),
    (SIM4, {"hull_height_m": "0.0"}, "hull_height_m", "(0, 10]"),
    (SIM4, {"hull_height_m": "-0.1", "surface": "false"}, "hull_height_m", "(0, 10]"),
    (SIM4, {"weight_in_air_n": "-1.0"}, "weight_in_air_n", "(0, 1e+06]"),
    (SIM4, {"weight_in_air_n": "inf"}, "weight_in_air_n", "(0, 1e+06]"),
    (SIM3, {"surface": "true", "hull_height_m": "0.254", "weight_in_air_n": "103.0"}, "surface", "only for a 4-DOF"),
    (SIM3, {"thrust_scale": "0.0"}, "thrust_scale", "[0.1, 10]"),
])
def test_bad_values_name_file_key_and_range(tmp_path, base, overrides, key, says):
    path = _copy(tmp_path, base, **overrides)
    with pytest.raises(ConfigError) as e:
        load_sim(path)
    assert str(path) in str(e.value) and f"[sim] {key}:" in str(e.value) and says in str(e.value)


@pytest.mark.parametrize("missing", ("hull_height_m", "weight_in_air_n"))
def test_a_surface_needs_its_height_and_weight(tmp_path, missing):
    text = re.sub(rf"^{missing} = .*$", "", SIM4.read_text(), flags=re.M)
    text = re.sub(r'^vehicle = "(.*)"', lambda m: f'vehicle = "{(SIM4.parent / m.group(1)).resolve()}"', text, flags=re.M)
    p = tmp_path / "sim.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=rf"\[sim\] {missing}: missing: surface = true needs it"):
        load_sim(p)
    p.write_text(text.replace("surface = true", "surface = false"))
    assert load_sim(p).surface is None  # without a surface it is not needed
