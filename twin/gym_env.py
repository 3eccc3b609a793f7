"""Gymnasium front end over the same episode logic and backends (for Stable-Baselines3, CleanRL)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from twin.env_config import EnvConfig
from twin.episode import StepOutcome, ValveEpisode
from twin.observation import PIXELS_SIDE, observation_dim
from twin.rig import N_JOINTS


class ValveRotationGymEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: "str | EnvConfig" = "90", backend: str | None = None, render_mode: str | None = None,
                 **options: Any) -> None:
        from twin import _split_options  # local: twin/__init__ imports this module
        from twin.backend import make_backend

        episode_config, rig, fault_log, backend_options = _split_options(task, backend, options)
        self.backend = make_backend(episode_config.backend, rig=rig, **backend_options)
        if fault_log is not None:
            self.backend.set_fault_log(fault_log)
        try:
            self.episode = ValveEpisode(self.backend, episode_config)
        except BaseException:
            self.backend.close()  # let go of the rig (or the simulator) this env will never use
            raise
        self.render_mode = render_mode
        vector = gym.spaces.Box(-1.0, 1.0, shape=(observation_dim(episode_config.observe),), dtype=np.float32)
        self._pixels = "pixels" in episode_config.observe
        # with the camera's picture, a Dict of the vector and the picture (Gymnasium's own image space)
        self.observation_space = vector if not self._pixels else gym.spaces.Dict({
            "observation": vector,
            "pixels": gym.spaces.Box(0, 255, shape=(PIXELS_SIDE, PIXELS_SIDE, 3), dtype=np.uint8)})
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(N_JOINTS,), dtype=np.float32)

    @staticmethod
    def _info(out: StepOutcome) -> dict[str, Any]:
        return {
            "success": out.success,
            "fault": out.fault,
            "valve_angle_deg": out.valve_deg,
            "goal_angle_deg": out.goal_deg,
            **out.info,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.episode.seed(seed)
        out = self.episode.reset()
        return self._obs(out), self._info(out)

    def _obs(self, out: StepOutcome) -> Any:
        return {"observation": out.observation, "pixels": out.pixels} if self._pixels else out.observation

    def step(self, action):
        out = self.episode.step(action)
        return self._obs(out), out.reward, out.terminated, out.truncated, self._info(out)

    def render(self):
        """An RGB frame of the twin when made with render_mode="rgb_array" (None otherwise)."""
        if self.render_mode != "rgb_array":
            return None
        sim = getattr(self.backend, "sim", None)
        if sim is None:
            raise NotImplementedError("render() draws the twin's overview and needs the sim backend; the rig's own "
                                      "camera frames come as observe=('pixels',)")
        return sim.render()

    def close(self) -> None:
        self.episode.close()
