"""One seed's agent interface for TD3, DDPG and SAC, and the factory that builds it.

The loop drives a run's K seeds through a learner with a seed axis (training.algorithms.learner);
this is the single-seed interface each seed of it also has (evaluation, tests, checkpoints) and
all a learner brought by a lab needs to implement. Interface:
    act(obs (obs_dim,), explore: bool) -> action (act_dim,) in [-1, 1]
    random_action() -> action drawn uniformly (the exploration phase)
    policy(obs (B, obs_dim)) -> deterministic actions (B, act_dim)
    update(rows (G, B, width)) -> None: G gradient updates, one per batch, in sequence
    state_dict() / load_state_dict(state); n_updates; timer (losses / optimiser seconds)
    policy_fingerprint() -> the actor's weights, one flat copy; load_policy(flat) sets them again
        (the run's best policy: training.run.best)
"""

from __future__ import annotations

from typing import Any, Protocol

import torch

from training.algorithms.fused import fused_agent
from training.algorithms.learners import is_builtin, load_learner_class
from training.algorithms.torchrl_agents import TorchRLAgent
from training.config import TrainConfig
from training.timing import Timer


class Agent(Protocol):
    algo: str
    n_updates: int
    timer: Timer
    last_losses: dict[str, torch.Tensor]
    gen: torch.Generator  # exploration noise, random actions, SAC's samples
    exploration_std: float | None  # TD3 / DDPG: the std of the next exploring action's noise (the loop sets it)

    def act(self, obs: torch.Tensor, explore: bool) -> torch.Tensor: ...
    def random_action(self) -> torch.Tensor: ...
    def policy(self, obs: torch.Tensor) -> torch.Tensor: ...
    def q_of_policy(self, obs: torch.Tensor) -> torch.Tensor: ...  # Q1(s, pi(s)): the critic check
    def update(self, rows: torch.Tensor) -> None: ...
    def state_dict(self) -> dict[str, Any]: ...
    def load_state_dict(self, state: dict[str, Any]) -> None: ...
    def policy_fingerprint(self) -> torch.Tensor: ...
    def load_policy(self, flat: torch.Tensor) -> None: ...


def make_agent(cfg: TrainConfig, obs_dim: int, act_dim: int, generator: torch.Generator | None = None) -> Agent:
    """Build the agent of `cfg.algo` with `cfg.impl` ("fused" or "torchrl"), or the learner a lab
    brings under that name (training.algorithms.learners; `impl` does not apply to it).

    Initial weights come from the global torch RNG (seed it first); acting noise and target-policy
    noise come from `generator` (a fresh one seeded with cfg.seed if None).
    """
    cfg = cfg if cfg.policy_delay is not None else cfg.resolved()
    if generator is None:
        generator = torch.Generator().manual_seed(int(cfg.seed))
    if not is_builtin(cfg.algo):  # a learner a lab brings (training.algorithms.learners)
        return load_learner_class(cfg.algo)(cfg, obs_dim, act_dim, generator)
    if cfg.impl == "torchrl":
        return TorchRLAgent(cfg, obs_dim, act_dim, generator)
    return fused_agent(cfg, obs_dim, act_dim, generator)


class AgentWrapper:
    """An Agent that is `inner` with one or more of its methods wrapped (a subclass overrides them),
    as a Gymnasium wrapper wraps an env: every other attribute, read or set, is the inner agent's.
    The loop drives wrapped agents through training.algorithms.learner.SeedLoop, so that the wrapper
    sees every call; each updates alone, never in a stack of seeds."""

    def __init__(self, inner: Agent) -> None:
        object.__setattr__(self, "inner", inner)

    def update(self, rows: torch.Tensor) -> None:
        self.inner.update(rows)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self.inner, name, value)
