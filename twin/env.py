"""The TorchRL environment: the paper's valve-rotation tasks over any backend.

Keys (all declared in the specs):
    observation        float32 (19 + 9 with "load" + 3 with "touch",)  twin.observation: order, scaling
    pixels             uint8   (84, 84, 3) with "pixels": the rig camera's picture, RGB (twin.observation)
    valve_angle_deg    float32 (1,)   the valve angle, unnormalised (for logging and analysis)
    goal_angle_deg     float32 (1,)   the episode's goal angle
    success            bool    (1,)   the valve reached the goal (the task definition's success test)
    fault              bool    (1,)   a hardware fault ended this episode: do not learn from it
    action             float32 (9,)   in [-1, 1]: each joint's target within its limits (control
                                      "position") or its signed speed (control "velocity"; twin.control)
    reward             float32 (1,)   the task definition's step_reward (twin.task_def)
    done/terminated/truncated bool (1,)  terminated = goal reached; truncated = step limit or fault
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from twin.backend import Backend
from twin.env_config import EnvConfig
from twin.episode import StepOutcome, ValveEpisode, steps_may_fault
from twin.observation import PIXELS_SIDE, observation_dim
from twin.rig import N_JOINTS


def _flag(value: bool) -> torch.Tensor:
    return torch.tensor([value], dtype=torch.bool)


class ValveRotationEnv(EnvBase):
    """In-hand valve rotation with the three-finger gripper (batch size [], CPU)."""

    def __init__(self, backend: Backend, config: EnvConfig, seed: int | None = None) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.backend = backend
        self.config = config
        self.episode = ValveEpisode(backend, config, seed=seed)
        f32, bool_ = torch.float32, torch.bool
        self.observation_spec = Composite(
            observation=Bounded(-1.0, 1.0, shape=(observation_dim(config.observe),), dtype=f32),
            valve_angle_deg=Bounded(0.0, 360.0, shape=(1,), dtype=f32),
            goal_angle_deg=Bounded(0.0, 360.0, shape=(1,), dtype=f32),
            success=Binary(n=1, shape=(1,), dtype=bool_),
            fault=Binary(n=1, shape=(1,), dtype=bool_),
        )
        if "pixels" in config.observe:  # the rig camera's picture (twin.observation.pixels_from_frame)
            self.observation_spec["pixels"] = Bounded(0, 255, shape=(PIXELS_SIDE, PIXELS_SIDE, 3), dtype=torch.uint8)
        self.action_spec = Bounded(-1.0, 1.0, shape=(N_JOINTS,), dtype=f32)
        self.reward_spec = Unbounded(shape=(1,), dtype=f32)
        self.done_spec = Composite(
            done=Binary(n=1, shape=(1,), dtype=bool_),
            terminated=Binary(n=1, shape=(1,), dtype=bool_),
            truncated=Binary(n=1, shape=(1,), dtype=bool_),
        )

    @property
    def task(self) -> str:
        return self.config.task

    @property
    def steps_may_fault(self) -> bool:
        """Whether a step can end its episode faulted (twin.episode.steps_may_fault: the backend's
        `steps_may_fault`, or a valve read from the camera)."""
        return steps_may_fault(self.backend, self.config)

    def _outcome_td(self, out: StepOutcome, with_reward: bool) -> TensorDictBase:
        data: dict[str, Any] = {
            "observation": torch.from_numpy(out.observation),
            "valve_angle_deg": torch.tensor([out.valve_deg], dtype=torch.float32),
            "goal_angle_deg": torch.tensor([out.goal_deg], dtype=torch.float32),
            "success": _flag(out.success),
            "fault": _flag(out.fault),
            "done": _flag(out.terminated or out.truncated),
            "terminated": _flag(out.terminated),
            "truncated": _flag(out.truncated),
        }
        if out.pixels is not None:
            data["pixels"] = torch.from_numpy(out.pixels)
        if with_reward:
            data["reward"] = torch.tensor([out.reward], dtype=torch.float32)
        return TensorDict(data, batch_size=())

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        return self._outcome_td(self.episode.reset(), with_reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy()
        return self._outcome_td(self.episode.step(action), with_reward=True)

    def _set_seed(self, seed: int | None) -> None:
        self.episode.seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Release the backend (the rig is left safe: see its close()); reset/step raise afterwards."""
        self.episode.close()
        super().close(raise_if_closed=raise_if_closed)
