"""The learner interface with the seed axis: what the training loop drives, for K >= 1 seeds.

A run of K seeds (`gripper-twin train --seeds 10,11`; one seed is K = 1) has one learner, built once,
before its first step, from the seeds' configs; resumed seeds then load their checkpoints into it
(`load_seed`). The loop speaks to it with a leading seed axis:

    act(obs (K', O), explore, std, seeds) -> actions (K', A)   the seeds `seeds` (default all K)
    random_actions(seeds) -> (K', A)                           the exploration steps' uniform actions
    update(rows (K', G, B, W), seeds)                          G updates of each of those seeds
    state_of(k) / load_seed(k, state)                          seed k's checkpoint state (the single-seed format)
    q_of_policy(k, obs (B, O)) -> (B,)                         seed k's Q1(s, pi(s)) (summary.json's critic check)
    seed_agent(k) -> Agent                                     seed k alone (training.algorithms.agents.Agent):
                                                               evaluation, tests, checkpoints, best policy
    in_stack(k) -> bool                                        whether seed k's updates ran in one computation
                                                               with other seeds' (summary.json's updates_stacked)

Each seed's results are its own: its draws come from its own generators, and its updates equal its
updates alone (bit for bit where the same kernels run; tests/test_train_stacked.py).

Two implementations: training.algorithms.fused.FusedSeeds (the fused TD3 / DDPG / SAC, K seeds
in one stacked computation) and `SeedLoop` here, the adapter over K single-seed agents that loops
over them (the TorchRL objectives of `impl = "torchrl"` and `--profile lab`, the learners a lab
brings, an agent a test or benchmark wraps): a learner with only the single-seed interface gets the
seed axis by composition, and the loop has one code path.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase

from training.algorithms.agents import Agent, make_agent
from training.algorithms.fused import FusedSeeds
from training.algorithms.learners import is_builtin


class Learner(Protocol):
    algo: str
    k: int  # seeds

    def act(self, obs: torch.Tensor, explore: bool, std: float | None = None,
            seeds: Sequence[int] | None = None) -> torch.Tensor: ...
    def random_actions(self, seeds: Sequence[int] | None = None) -> torch.Tensor: ...
    def update(self, rows: torch.Tensor, seeds: Sequence[int] | None = None) -> None: ...
    def state_of(self, k: int) -> dict[str, Any]: ...
    def load_seed(self, k: int, state: dict[str, Any]) -> None: ...
    def q_of_policy(self, k: int, obs: torch.Tensor) -> torch.Tensor: ...
    def seed_agent(self, k: int) -> Agent: ...
    def in_stack(self, k: int) -> bool: ...


class SeedLoop:
    """The Learner over K single-seed agents (the Agent interface), seed after seed: the seed axis
    for a learner that has only the single-seed interface. Seed k's work is agent k's alone, in
    the order of `seeds`, so each seed computes what it computes in a run of its own."""

    def __init__(self, agents: Sequence[Agent]) -> None:
        if not agents:
            raise ValueError("a learner needs at least one seed's agent")
        self.agents = list(agents)
        self.k = len(self.agents)
        self.algo = self.agents[0].algo

    def _seeds(self, seeds: Sequence[int] | None) -> list[int]:
        return list(range(self.k)) if seeds is None else list(seeds)

    def act(self, obs: torch.Tensor, explore: bool, std: float | None = None,
            seeds: Sequence[int] | None = None) -> torch.Tensor:
        """Each seed's agent acts on its row of `obs`; `std` (TD3 / DDPG's decaying exploration
        noise) is set as the agent's `exploration_std` first, as the Agent interface says."""
        out = []
        for j, s in enumerate(self._seeds(seeds)):
            agent = self.agents[s]
            if std is not None:
                agent.exploration_std = std
            out.append(agent.act(obs[j], explore))
        return torch.stack(out)

    def random_actions(self, seeds: Sequence[int] | None = None) -> torch.Tensor:
        return torch.stack([self.agents[s].random_action() for s in self._seeds(seeds)])

    def update(self, rows: torch.Tensor | TensorDictBase, seeds: Sequence[int] | None = None) -> None:
        """Each seed's G updates on its rows: a tensor (K, G, B, W) of the vector replay's rows, or a
        TensorDict (K, G, B) of the image replay's transitions (training.algorithms.image_replay)."""
        seeds = self._seeds(seeds)
        batch_dims = rows.batch_dims if isinstance(rows, TensorDictBase) else rows.dim() - 1
        if batch_dims != 3 or rows.shape[0] != len(seeds):
            raise ValueError(f"rows must hold {len(seeds)} seeds' batches (K, G, B, W), got shape {tuple(rows.shape)}")
        for j, s in enumerate(seeds):
            self.agents[s].update(rows[j])

    def state_of(self, k: int) -> dict[str, Any]:
        return self.agents[k].state_dict()

    def load_seed(self, k: int, state: dict[str, Any]) -> None:
        self.agents[k].load_state_dict(state)

    def q_of_policy(self, k: int, obs: torch.Tensor) -> torch.Tensor:
        return self.agents[k].q_of_policy(obs)

    def seed_agent(self, k: int) -> Agent:
        return self.agents[k]

    def in_stack(self, k: int) -> bool:
        return False


def make_learner(cfgs: Sequence[Any], obs_dim: int, act_dim: int) -> Learner:
    """The learner of a run's seeds (one config each, equal but for the seed), built at once. Seed
    k's initial weights are drawn after seeding torch's global RNG with its seed, and its generator
    (acting noise, random actions, the updates' draws) is seeded with it: what the seed's run draws
    alone. The fused TD3 / DDPG / SAC are one FusedSeeds; any other learner (impl torchrl, --profile
    lab, a brought learner) is built seed by seed, in seed order, inside a SeedLoop."""
    cfgs = [c if c.policy_delay is not None else c.resolved() for c in cfgs]
    gens = [torch.Generator().manual_seed(int(c.seed)) for c in cfgs]
    if is_builtin(cfgs[0].algo) and cfgs[0].impl == "fused":
        return FusedSeeds(cfgs, obs_dim, act_dim, gens, reseed=True)
    agents = []
    for cfg, gen in zip(cfgs, gens):
        torch.manual_seed(int(cfg.seed))
        agents.append(make_agent(cfg, obs_dim, act_dim, gen))
    return SeedLoop(agents)


def learner_of(agents: Sequence[Agent], learner: Learner | None, seeds: Sequence[int]) -> tuple[Learner, list[int]]:
    """What the loop updates for these agents: `learner` with the agents' seed indices `seeds` when
    each agent is that seed's agent of it, else (an agent wrapped by a test or benchmark) a SeedLoop
    over the agents themselves, so that what wraps them sees every call."""
    if learner is not None and all(a is learner.seed_agent(s) for a, s in zip(agents, seeds)):
        return learner, list(seeds)
    return SeedLoop(agents), list(range(len(agents)))


__all__ = ["Learner", "SeedLoop", "learner_of", "make_learner"]
