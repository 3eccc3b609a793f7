"""ServoSim: the servos' firmware emulation and the physics the RL task depends on."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the first mujoco import

import mujoco
import numpy as np
import pytest

from twin.rig import JOINT_NAMES, RigConfig
from twin.sim.physics import N_SERVOS, VALVE_INDEX, ServoSim
from twin.units import (
    xl320_deg_to_step,
    xl320_rad_to_step,
    xl320_speed_raw_to_rad_s,
    xl320_step_to_rad,
    xl330_deg_to_step,
    xl330_step_to_deg,
)

XL320_NO_LOAD_RAD_S = 114 * 2 * np.pi / 60  # datasheet (docs/sources.md)
XL320_STALL_NM = 0.39
BASE = 0  # finger 1 base joint: at home, gravity exerts no torque about its (horizontal, radial) axis


@pytest.fixture(scope="module")
def shared_sim() -> ServoSim:
    return ServoSim()


@pytest.fixture()
def sim(shared_sim: ServoSim) -> ServoSim:
    shared_sim.reset()
    return shared_sim


def _dof(sim: ServoSim, i: int) -> int:
    name = JOINT_NAMES[i] if i < VALVE_INDEX else "valve"
    return int(sim.model.jnt_dofadr[sim.model.joint(name).id])


def _run_until_rest(sim: ServoSim, timeout_s: float = 2.0) -> None:
    t0 = sim.time_s
    while sim.time_s - t0 < timeout_s and not sim.at_rest():
        sim.advance(0.01)


def test_reset_state_is_the_rigs_connect_state(sim: ServoSim) -> None:
    rig = sim.rig
    np.testing.assert_array_equal(sim.joint_steps(), rig.home_step)
    assert sim.valve_step() == 0 and sim.time_s == 0.0
    assert [sim.torque_enabled(i) for i in range(N_SERVOS)] == [True] * 9 + [False]
    np.testing.assert_allclose(sim.model.actuator_forcerange[:9, 1], XL320_STALL_NM * rig.torque_limit_raw / 1023)
    assert sim.at_rest()
    sim.advance(1.0)  # at home and at rest: nothing moves
    assert np.max(np.abs(sim.joint_steps() - np.asarray(rig.home_step))) <= 1
    sim.reset(valve_angle_rad=np.deg2rad(100.0))
    assert sim.valve_step() == int(xl330_deg_to_step(100.0))


def _check_quantisation(sim: ServoSim, lo_rad: np.ndarray, hi_rad: np.ndarray) -> None:
    rng = np.random.default_rng(1)
    q = sim.data.qpos[sim.model.jnt_qposadr[0] : sim.model.jnt_qposadr[0] + 9]
    for angles in [*rng.uniform(lo_rad, hi_rad, size=(3000, 9)), lo_rad, hi_rad]:
        q[:] = angles
        np.testing.assert_array_equal(sim.joint_steps(), xl320_rad_to_step(angles))


def test_joint_steps_are_twin_units_quantisation(sim: ServoSim) -> None:
    # Everywhere a joint can be: its limits plus far more than a limit constraint ever yields.
    margin = np.deg2rad(8.0)
    lo = xl320_step_to_rad(sim.rig.joint_min_step) - margin
    hi = xl320_step_to_rad(sim.rig.joint_max_step) + margin
    _check_quantisation(sim, lo, hi)
    # A rig whose limits reach the ends of the XL-320's range: readings clip to 0..1023.
    wide = ServoSim(rig=RigConfig(joint_min_step=(0,) * 9, joint_max_step=(1023,) * 9))
    _check_quantisation(wide, np.full(9, -3.5), np.full(9, 3.5))


def _step_60_deg(sim: ServoSim, torque_raw: int, speed_raw: int) -> tuple[float, float]:
    """Command finger 1's base 60 deg from home; return (top speed rad/s, time to reach s)."""
    sim.set_torque_limit_raw(BASE, torque_raw)
    sim.set_speed_limit_raw(BASE, speed_raw)
    goal = np.asarray(sim.rig.home_step)
    goal[BASE] = int(xl320_deg_to_step(60.0 + sim.rig.home_deg[BASE]))
    sim.set_goal_steps(goal)
    top, reached = 0.0, None
    while sim.time_s < 2.0:
        sim.advance(0.01)
        top = max(top, abs(sim.velocities_rad_s()[BASE]))
        if reached is None and abs(sim.joint_steps()[BASE] - goal[BASE]) <= sim.rig.goal_tolerance_step:
            reached = sim.time_s
    assert reached is not None, "the servo never reached its goal"
    return top, reached


def test_a_60_degree_step_is_not_faster_than_the_no_load_speed(sim: ServoSim) -> None:
    top, reached = _step_60_deg(sim, torque_raw=1023, speed_raw=0)  # full torque, no speed limit
    assert top <= XL320_NO_LOAD_RAD_S
    assert reached >= np.deg2rad(60.0 - 3.0) / XL320_NO_LOAD_RAD_S
    assert top > 0.5 * XL320_NO_LOAD_RAD_S, "an unloaded servo should get near its no-load speed"


@pytest.mark.parametrize("speed_raw", [100, 200])
def test_the_speed_limit_register_caps_the_speed(sim: ServoSim, speed_raw: int) -> None:
    cap = xl320_speed_raw_to_rad_s(speed_raw, XL320_NO_LOAD_RAD_S)  # 0.111 rpm per unit
    top, reached = _step_60_deg(sim, torque_raw=1023, speed_raw=speed_raw)
    assert top <= cap * 1.05
    assert top >= cap * 0.8
    assert reached >= np.deg2rad(60.0 - 3.0) / cap


@pytest.fixture(scope="module")
def weightless_sim() -> ServoSim:
    """Gravity off, so that the only load on a joint is the one a test applies."""
    sim = ServoSim()
    sim.model.opt.gravity[:] = 0.0
    return sim


@pytest.mark.parametrize(("torque_raw", "stall_nm"), [(1023, XL320_STALL_NM), (200, XL320_STALL_NM * 200 / 1023)])
def test_a_held_position_yields_only_above_stall(weightless_sim: ServoSim, torque_raw: int, stall_nm: float) -> None:
    sim = weightless_sim
    moved, speed = {}, {}
    for factor in (0.7, 1.3):
        sim.reset()
        sim.set_torque_limit_raw(BASE, torque_raw)
        sim.data.qfrc_applied[_dof(sim, BASE)] = factor * stall_nm
        sim.advance(0.4)
        moved[factor] = abs(sim.joint_angles_rad()[BASE] - np.deg2rad(sim.rig.home_deg[BASE]))
        speed[factor] = abs(sim.velocities_rad_s()[BASE])
    kp = sim.model.actuator_gainprm[BASE, 0]
    # Below stall it holds: a P-controller's deflection, then no motion.
    assert moved[0.7] <= 0.7 * stall_nm / kp * 1.05 + 0.005
    assert speed[0.7] < 0.01
    # Above stall it is back-driven and keeps going, as fast as its back-EMF damping allows.
    assert speed[1.3] > 0.1
    assert moved[1.3] > 3 * moved[0.7]


def test_torque_off_joint_has_only_passive_losses(sim: ServoSim) -> None:
    dof = _dof(sim, BASE)
    damping_on = sim.model.dof_damping[dof]
    sim.set_torque_enabled(BASE, False)
    assert sim.model.dof_damping[dof] < damping_on
    sim.data.qfrc_applied[dof] = 0.05  # far below stall: a powered servo would hold
    sim.advance(0.5)
    assert sim.torques_nm()[BASE] == 0.0
    assert abs(sim.joint_angles_rad()[BASE]) > 0.3
    sim.set_torque_enabled(BASE, True)  # holds where it is now, not where the old goal was
    held = sim.joint_steps()[BASE]
    sim.data.qfrc_applied[dof] = 0.0
    sim.advance(0.5)
    assert abs(sim.joint_steps()[BASE] - held) <= 3


def test_the_valve_turns_when_pushed_and_coasts_to_a_stop(sim: ServoSim) -> None:
    dof = _dof(sim, VALVE_INDEX)
    friction = sim.model.dof_frictionloss[dof]
    sim.data.qfrc_applied[dof] = 0.8 * friction  # below the gearbox friction: stays put
    sim.advance(0.5)
    assert abs(sim.valve_angle_rad()) < np.deg2rad(0.1)
    sim.data.qfrc_applied[dof] = 0.03  # a finger's push
    sim.advance(0.1)
    pushed_to, speed = sim.valve_angle_rad(), sim.velocities_rad_s()[VALVE_INDEX]
    assert pushed_to > np.deg2rad(20) and speed > 1.0
    sim.data.qfrc_applied[dof] = 0.0
    sim.advance(0.5)
    stopped_at = sim.valve_angle_rad()
    assert stopped_at > pushed_to, "it coasts after the push"
    assert abs(sim.velocities_rad_s()[VALVE_INDEX]) < 1e-3, "friction and damping stop it"
    sim.advance(0.5)
    assert sim.valve_angle_rad() == pytest.approx(stopped_at, abs=1e-6)
    assert sim.at_rest()


def test_the_valve_turns_through_any_number_of_turns(sim: ServoSim) -> None:
    sim.data.qfrc_applied[_dof(sim, VALVE_INDEX)] = 0.1
    sim.advance(1.5)
    assert sim.valve_angle_rad() > 4 * np.pi
    assert 0 <= sim.valve_step() < 4096


@pytest.mark.parametrize(("start_deg", "goal_deg"), [(0.0, 90.0), (350.0, 10.0), (10.0, 350.0), (720.0 + 45, 200.0)])
def test_torque_on_valve_servo_reaches_a_commanded_angle(sim: ServoSim, start_deg: float, goal_deg: float) -> None:
    sim.reset(valve_angle_rad=np.deg2rad(start_deg))
    sim.set_torque_enabled(VALVE_INDEX, True)
    sim.set_goal_step(VALVE_INDEX, int(xl330_deg_to_step(goal_deg)))
    sim.advance(1.0)
    reading = float(xl330_step_to_deg(sim.valve_step()))
    assert abs((reading - goal_deg + 180) % 360 - 180) < 1.0
    assert sim.at_rest()
    # It holds against a push below its stall torque...
    sim.data.qfrc_applied[_dof(sim, VALVE_INDEX)] = 0.1
    sim.advance(0.3)
    assert abs((float(xl330_step_to_deg(sim.valve_step())) - goal_deg + 180) % 360 - 180) < 8.0
    # ...and turns freely once torque is off.
    held = sim.valve_angle_rad()
    sim.set_torque_enabled(VALVE_INDEX, False)
    sim.advance(0.1)
    assert sim.torques_nm()[VALVE_INDEX] == 0.0
    assert sim.valve_angle_rad() - held > np.deg2rad(90.0)


def test_register_values_are_checked(sim: ServoSim) -> None:
    with pytest.raises(ValueError, match="0..1023"):
        sim.set_torque_limit_raw(0, 2000)
    with pytest.raises(ValueError, match="no torque-limit"):
        sim.set_torque_limit_raw(VALVE_INDEX, 100)
    with pytest.raises(ValueError, match="servo index"):
        sim.set_goal_step(10, 0)
    with pytest.raises(ValueError, match="0..4095"):
        sim.set_goal_step(VALVE_INDEX, 4096)
    with pytest.raises(ValueError, match="9 joint goals"):
        sim.set_goal_steps([512] * 8)
    # Goals outside the rig's limits are clamped, as the servos' angle-limit registers do.
    sim.set_goal_steps([0] * 9)
    _run_until_rest(sim)
    assert np.all(sim.joint_steps() >= np.asarray(sim.rig.joint_min_step) - sim.rig.goal_tolerance_step)


def test_at_rest_waits_for_the_profile_and_the_motion(sim: ServoSim) -> None:
    assert sim.at_rest()
    goal = np.asarray(sim.rig.home_step)
    goal[BASE] += 100
    sim.set_goal_steps(goal)
    assert not sim.at_rest()  # the profile has not started
    sim.advance(0.05)
    assert not sim.at_rest()
    _run_until_rest(sim)
    assert sim.at_rest()
    assert abs(sim.joint_steps()[BASE] - goal[BASE]) <= 3


def test_rig_limits_replace_the_models(tmp_path) -> None:
    rig = RigConfig(joint_min_step=(300,) + RigConfig().joint_min_step[1:])
    sim = ServoSim(rig=rig)
    assert sim.model.actuator_ctrlrange[0, 0] == pytest.approx(np.deg2rad((300 - 511.5) / 3.41))
    sim.set_goal_steps([100] + list(rig.home_step[1:]))
    _run_until_rest(sim)
    assert sim.joint_steps()[0] >= 300 - rig.goal_tolerance_step


def test_a_scripted_finger_turns_the_valve(sim: ServoSim) -> None:
    """The RL task is physically solvable: within the rig's limits finger 1 lowers its fingertip
    between two prongs and swings its base joint, pushing a prong round by well over 10 deg."""
    sim.reset(valve_angle_rad=np.deg2rad(45.0))  # prongs at 45 and -45 deg either side of finger 1
    home = np.asarray(sim.rig.home_step)
    lowered = home.copy()
    lowered[1:3] = xl320_deg_to_step([-18.0, 60.0])  # middle at its limit, tip flexed in
    sim.set_goal_steps(lowered)
    _run_until_rest(sim)
    start = sim.valve_angle_rad()
    tip_z = sim.data.site("finger1_fingertip").xpos[2]
    valve_z = sim.data.xpos[sim.model.body("valve").id][2]
    assert abs(tip_z - valve_z) < 0.01, "the fingertip is down at the prongs' height"
    contacts = 0
    for base_deg in (10.0, 20.0):
        goal = lowered.copy()
        goal[BASE] = int(xl320_deg_to_step(base_deg))
        sim.set_goal_steps(goal)
        t0 = sim.time_s
        while sim.time_s - t0 < 1.0 and not sim.at_rest():
            sim.advance(0.01)
            contacts += sum(
                1 for c in sim.data.contact[: sim.data.ncon]
                if {sim.model.geom(c.geom1).name, sim.model.geom(c.geom2).name} & {"finger1_fingertip"}
                and any(sim.model.geom(g).name.startswith("valve_prong") for g in (c.geom1, c.geom2))
            )
    turned_deg = np.rad2deg(sim.valve_angle_rad() - start)
    assert contacts > 0, "the fingertip touched a prong"
    assert turned_deg > 10.0, f"the valve turned only {turned_deg:.1f} deg"
    assert [w.number for w in sim.data.warning] == [0] * len(sim.data.warning)


def test_render_draws_the_rig(sim: ServoSim) -> None:
    try:
        rgb = sim.render(160, 120)
    except Exception as exc:  # pragma: no cover - depends on the machine's OpenGL
        pytest.skip(f"no OpenGL context for rendering: {exc}")
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8
    assert rgb.std() > 10  # not a blank frame
    with pytest.raises(ValueError, match="no camera"):
        sim.render(160, 120, camera="nope")


def test_model_modifications_do_not_leak_between_resets(sim: ServoSim) -> None:
    sim.set_torque_enabled(3, False)
    sim.set_torque_limit_raw(4, 1023)
    sim.reset()
    assert sim.torque_enabled(3)
    ref = ServoSim()
    np.testing.assert_array_equal(sim.model.actuator_forcerange, ref.model.actuator_forcerange)
    np.testing.assert_array_equal(sim.model.actuator_gainprm, ref.model.actuator_gainprm)
    np.testing.assert_array_equal(sim.model.dof_damping, ref.model.dof_damping)
    assert mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_ACTUATOR, "valve_servo") == VALVE_INDEX
