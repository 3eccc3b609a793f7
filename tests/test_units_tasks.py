import numpy as np
import pytest

from twin.episode import action_to_targets_deg, targets_deg_to_action
from twin.observation import OBS_DIM, build_observation, decode_angles_deg, prong_tips_xy
from twin.rig import RigConfig
from twin.tasks import TASKS, get_task
from twin.units import (
    angular_distance_deg,
    xl320_deg_to_step,
    xl320_speed_raw_to_rad_s,
    xl320_step_to_deg,
    xl330_deg_to_step,
    xl330_step_to_deg,
)


def test_xl320_conversions_match_the_datasheet():
    assert xl320_step_to_deg(511.5) == 0.0
    assert xl320_step_to_deg(0) == pytest.approx(-150.0, abs=0.01)
    assert xl320_step_to_deg(1023) == pytest.approx(150.0, abs=0.01)
    steps = np.arange(0, 1024)
    assert np.array_equal(xl320_deg_to_step(xl320_step_to_deg(steps)), steps)
    assert xl320_deg_to_step(1000.0) == 1023 and xl320_deg_to_step(-1000.0) == 0


def test_xl330_conversions_wrap():
    assert xl330_step_to_deg(1024) == 90.0
    assert xl330_step_to_deg(4096 + 2048) == 180.0
    assert xl330_step_to_deg(-1024) == 270.0
    assert xl330_deg_to_step(360.0) == 0
    assert xl330_deg_to_step(-90.0) == 3072


def test_speed_register():
    no_load = 114 * 2 * np.pi / 60
    assert xl320_speed_raw_to_rad_s(0, no_load) == no_load
    assert xl320_speed_raw_to_rad_s(200, no_load) == pytest.approx(200 * 0.111 * 2 * np.pi / 60)
    assert xl320_speed_raw_to_rad_s(2000, no_load) == no_load  # capped at the no-load speed


def test_angular_distance_is_the_short_way():
    assert angular_distance_deg(10, 350) == 20
    assert angular_distance_deg(0, 180) == 180
    assert angular_distance_deg(720, 90) == 90


def test_rig_clamps_and_rejects_nan():
    rig = RigConfig()
    steps = rig.targets_deg_to_steps(np.full(9, 500.0))
    assert np.array_equal(steps, rig.joint_max_step)
    steps = rig.targets_deg_to_steps(np.full(9, -500.0))
    assert np.array_equal(steps, rig.joint_min_step)
    with pytest.raises(ValueError, match="finite"):
        rig.targets_deg_to_steps(np.array([np.nan] + [0.0] * 8))
    with pytest.raises(ValueError, match="9 joint targets"):
        rig.targets_deg_to_steps(np.zeros(8))


def test_rig_config_validation_names_the_problem():
    with pytest.raises(ValueError, match="home_step"):
        RigConfig(home_step=(0,) * 9)
    with pytest.raises(ValueError, match="joint limits"):
        RigConfig(joint_min_step=(900,) * 9, joint_max_step=(100,) * 9, home_step=(500,) * 9)
    with pytest.raises(ValueError, match="unknown rig setting"):
        RigConfig.from_dict({"joint_limits": 3})
    rig = RigConfig.from_dict(RigConfig().to_dict())
    assert rig == RigConfig()


def test_action_maps_onto_the_limits():
    rig = RigConfig()
    assert np.allclose(action_to_targets_deg(-np.ones(9), rig), rig.joint_min_deg)
    assert np.allclose(action_to_targets_deg(np.ones(9), rig), rig.joint_max_deg)
    assert np.allclose(action_to_targets_deg(5 * np.ones(9), rig), rig.joint_max_deg)  # clamped
    a = np.linspace(-0.9, 0.9, 9)
    assert np.allclose(targets_deg_to_action(action_to_targets_deg(a, rig), rig), a)
    with pytest.raises(ValueError, match="NaN"):
        action_to_targets_deg(np.full(9, np.nan), rig)


def test_tasks_draw_goals_as_the_paper_says():
    rng = np.random.default_rng(0)
    assert get_task("90").sample_goal_deg(300.0, rng) == 30.0
    draws = {get_task("90-180-270").sample_rotation_deg(rng) for _ in range(200)}
    assert draws == {90.0, 180.0, 270.0}
    r = np.array([get_task("30-330").sample_rotation_deg(rng) for _ in range(2000)])
    assert r.min() >= 30 and r.max() <= 330 and r.std() > 60
    with pytest.raises(ValueError, match="valid tasks: 90, 90-180-270, 30-330"):
        get_task("180")
    assert len(TASKS) == 3


def test_observation_layout():
    joints = np.linspace(-150, 150, 9)
    obs = build_observation(joints, 90.0, 270.0)
    assert obs.shape == (OBS_DIM,) == (19,) and obs.dtype == np.float32
    assert np.allclose(obs[:9], joints / 150)
    # prong 0 points at the valve angle: (cos 90, sin 90) = (0, 1); prong 1 at 180 deg
    assert np.allclose(obs[9:11], [0, 1], atol=1e-6) and np.allclose(obs[11:13], [-1, 0], atol=1e-6)
    assert np.allclose(decode_angles_deg(obs), (90.0, 270.0), atol=1e-4)
    assert np.allclose(np.hypot(*prong_tips_xy(33.0).reshape(4, 2).T), 1.0)
