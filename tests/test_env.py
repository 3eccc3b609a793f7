"""The TorchRL and Gymnasium environments over the MuJoCo twin."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import twin
from twin.observation import OBS_DIM
from twin.units import angular_distance_deg


@pytest.fixture(scope="module")
def env90():
    env = twin.make_env("90", seed=1)
    yield env
    env.close()


@pytest.mark.parametrize("task", list(twin.TASKS))
def test_check_env_specs(task):
    env = twin.make_env(task, seed=0)
    check_env_specs(env, seed=0)
    env.close()


def test_wrong_task_and_backend_name_the_valid_ones():
    with pytest.raises(ValueError, match="valid tasks: 90, 90-180-270, 30-330"):
        twin.make_env("45")
    with pytest.raises(ValueError, match="valid backends"):
        twin.make_env("90", backend="gazebo")


def test_specs_declare_every_key(env90):
    assert env90.observation_spec["observation"].shape == (OBS_DIM,)
    assert env90.action_spec.shape == (9,)
    assert set(env90.done_keys) == {"done", "terminated", "truncated"}
    assert "success" in env90.observation_spec.keys() and "fault" in env90.observation_spec.keys()


def test_episode_is_50_steps_and_truncated(env90):
    # Holding the home pose never turns the valve: 50 steps of -1, then truncated.
    home_action = twin.episode.targets_deg_to_action(env90.backend.rig.home_deg, env90.backend.rig)
    policy_action = torch.tensor(home_action, dtype=torch.float32)
    rollout = env90.rollout(100, policy=lambda td: td.set("action", policy_action.clone()), break_when_any_done=True)
    assert rollout.shape == (50,)
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "terminated"].any()
    assert torch.all(rollout["next", "reward"] == -1.0)
    assert not rollout["next", "success"].any() and not rollout["next", "fault"].any()


def test_start_angles_are_random_and_goals_follow_the_task(env90):
    starts, goals = [], []
    for _ in range(8):
        td = env90.reset()
        starts.append(td["valve_angle_deg"].item())
        goals.append(td["goal_angle_deg"].item())
    starts, goals = np.array(starts), np.array(goals)
    assert np.ptp(starts) > 60  # spread over the circle
    assert np.allclose(angular_distance_deg(goals, starts + 90.0), 0.0, atol=1e-3)


def test_out_of_range_action_is_clamped_and_nan_rejected(env90):
    td = env90.reset()
    td["action"] = torch.full((9,), 7.0)
    td = env90.step(td)
    joints_deg = td["next", "observation"][:9].numpy() * 150.0
    rig = env90.backend.rig
    # every joint is at (within tolerance of) its upper limit, never beyond it
    assert np.all(joints_deg <= rig.joint_max_deg + 3.0)
    td = env90.reset()
    td["action"] = torch.full((9,), float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        env90.step(td)


def test_same_seed_same_trajectory():
    def run(seed):
        env = twin.make_env("30-330", seed=seed)
        torch.manual_seed(123)
        r = env.rollout(30, break_when_any_done=False)
        env.close()
        return r

    a, b, c = run(5), run(5), run(6)
    for key in ["observation", "reward"]:
        assert torch.equal(a["next", key], b["next", key])
    assert not torch.equal(a["observation"][0], c["observation"][0])


def test_gymnasium_ids_pass_the_checker():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    for task in twin.TASKS.values():
        env = gym.make(task.gym_id)
        check_env(env.unwrapped)
        obs, info = env.reset(seed=3)
        assert obs.shape == (19,) and "goal_angle_deg" in info
        env.close()


def test_gymnasium_rgb_array_render():
    import gymnasium as gym

    env = gym.make("GripperTwin/Valve90-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 5  # a picture, not a blank
    env.close()
