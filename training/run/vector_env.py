"""The envs of a run's K lanes (its seeds) as one vector env: batched actions in, each lane's next state out.

The shape is Gymnasium's vector env (`gymnasium.vector.VectorEnv`, `AsyncVectorEnv`): `reset`,
`step_async(actions[K, A])`, `step_wait()`. Two implementations:

- `training.run.env_worker.EnvProcess`: the lanes' envs in one worker process (sim). `step_async`
  sends the actions and returns at once; the caller's work (the gradient updates) runs while the
  envs step; `step_wait` collects the next states (`background` is True).
- `InProcessEnvs`: the envs in this process (the real rig, whose steps can fault and whose operator
  prompts and serial port are here; `--log-polls` and `--twin-monitor`, which record the backend;
  `--no-overlap`). `step_wait` steps them one after the other and nothing runs beside them.

It is not Gymnasium's class itself: the envs are TorchRL envs (TensorDicts in and out, the specs
the learners are built from), and lanes start, end and evaluate their episodes on their own (a lane
whose episode ends runs its evaluation while the others wait), so resets name their lanes instead of
an autoreset. An episode that is not a training step of every lane -- an evaluation, the final test,
the paper's test -- runs through the same object, one lane at a time: `lane(k)` is lane k's env with
the calls an episode makes (`set_seed`, `reset`, `step`), for training.run.episodes.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase


class VectorEnv(Protocol):
    """K lanes' envs. `background`: `step_async` returns before the steps are done (they run in
    another process). `step_s`: the last step's env seconds (where the envs ran); `wait_s`: of which
    `step_wait` waited. `steps_may_fault`: a step can fault (the rig): a faulted step is no transition."""

    n_lanes: int
    observation_spec: Any
    action_spec: Any
    steps_may_fault: bool
    background: bool
    step_s: float
    wait_s: float

    def seed(self, lanes: Sequence[int], seeds: Sequence[int | None]) -> None:
        """The seed each lane's next reset uses (an episode's seed, training.run.episodes.episode_seed)."""

    def reset(self, lanes: Sequence[int]) -> list[TensorDictBase]:
        """Reset each lane of `lanes`; their first states, in that order."""

    def step_async(self, lanes: Sequence[int], actions: torch.Tensor) -> None:
        """Start a step of each lane of `lanes` with its row of `actions` ([len(lanes), A])."""

    def step_wait(self) -> list[TensorDictBase]:
        """The stepped lanes' next states (observation, reward, done, terminated, fault, ...), in
        `step_async`'s order: one TensorDict a lane, not one stacked [K] (the lanes that step are a
        subset while others evaluate or catch up, and the loop stacks only what a learner call reads)."""

    def backend_of(self, lane: int) -> Any:
        """Lane's backend object where it lives in this process (poll logs, the twin monitor, rig health), else None."""

    def close(self) -> None: ...


def check_step(in_flight: bool, lanes: Sequence[int], actions: torch.Tensor) -> None:
    """What both implementations' `step_async` refuse: a second step before `step_wait`, and a row
    count of `actions` that is not the number of lanes."""
    if in_flight:
        raise RuntimeError("steps are in flight already: step_wait() for them first")
    if len(lanes) != actions.shape[0]:
        raise ValueError(f"{len(lanes)} lanes and {actions.shape[0]} actions")


class LaneView:
    """Lane k of a vector env as one env, with the calls an episode makes (`set_seed`, `reset`,
    `step`): an evaluation, a test, or a training episode's reset. The vector env is its owner's to
    close (the run of one seed, or the group of seeds), not the lane's."""

    def __init__(self, envs: VectorEnv, k: int) -> None:
        self.envs, self.k = envs, k
        self.observation_spec, self.action_spec = envs.observation_spec, envs.action_spec
        self.steps_may_fault = envs.steps_may_fault

    @property
    def backend(self) -> Any:
        return self.envs.backend_of(self.k)

    def set_seed(self, seed: int | None) -> None:
        self.envs.seed([self.k], [seed])

    def reset(self) -> TensorDictBase:
        return self.envs.reset([self.k])[0]

    def step(self, td: TensorDictBase) -> TensorDictBase:
        """td (the lane's state, with its "action") with its "next" entry, as a TorchRL env's step."""
        self.envs.step_async([self.k], td.get("action").unsqueeze(0))
        td.set("next", self.envs.step_wait()[0])
        return td


class InProcessEnvs:
    """K envs (TorchRL envs, `twin.make_env`'s) in this process, stepped one after the other in
    `step_wait`. Each lane's state is kept here, between its reset and its steps."""

    background = False

    def __init__(self, envs: Sequence[Any]) -> None:
        self.envs = list(envs)
        self.n_lanes = len(self.envs)
        self.observation_spec, self.action_spec = self.envs[0].observation_spec, self.envs[0].action_spec
        self.steps_may_fault = any(bool(getattr(env, "steps_may_fault", True)) for env in self.envs)
        self._states: list[TensorDictBase | None] = [None] * self.n_lanes
        self._in_flight: tuple[list[int], torch.Tensor] | None = None
        self.step_s = self.wait_s = 0.0

    def lane(self, k: int) -> LaneView:
        return LaneView(self, k)

    def backend_of(self, lane: int) -> Any:
        return getattr(self.envs[lane], "backend", None)

    def seed(self, lanes: Sequence[int], seeds: Sequence[int | None]) -> None:
        # now, not at the reset: the seed may rebuild the twin (a randomised episode), and a poll
        # recorder attaches to the backend between the two (training.run.episodes.start_episode)
        for k, seed in zip(lanes, seeds):
            self.envs[k].set_seed(seed)

    def reset(self, lanes: Sequence[int]) -> list[TensorDictBase]:
        for k in lanes:
            self._states[k] = self.envs[k].reset()
        return [self._states[k] for k in lanes]

    def step_async(self, lanes: Sequence[int], actions: torch.Tensor) -> None:
        check_step(self._in_flight is not None, lanes, actions)
        self._in_flight = (list(lanes), actions)

    def step_wait(self) -> list[TensorDictBase]:
        if self._in_flight is None:
            raise RuntimeError("no steps in flight: step_async() first")
        (lanes, actions), self._in_flight = self._in_flight, None
        t0 = time.perf_counter()
        out = []
        for k, action in zip(lanes, actions):
            state = self._states[k]
            if state is None:
                raise RuntimeError(f"step before reset (lane {k})")
            state.set("action", action)
            self._states[k] = nxt = self.envs[k].step(state).get("next")
            out.append(nxt)
        self.step_s = self.wait_s = time.perf_counter() - t0
        return out

    def close(self) -> None:
        for env in self.envs:
            env.close()


__all__ = ["VectorEnv", "LaneView", "InProcessEnvs", "check_step"]
