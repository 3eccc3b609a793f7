"""The paper's own final test, as its lab's code ran it: `evaluate_at_end` of UoA-CARES/gripper_gym
b379990 (`scripts/GripperTrainer.py`; quoted in docs/sources.md, "The paper's final test").

- **The policy**: the `best_` model, the actor kept where a training episode's running return beat
  every earlier one (training/run/best.py), not the last one.
- **The acting** (`PaperActingPolicy`): TD3 its deterministic action plus Gaussian noise whose scale
  is multiplied by the decay before every action (from the configured 0.1, in a fresh process as the
  lab's `evaluation_loop.py` ran it), SAC a sample of its policy, DDPG its deterministic action.
- **The budget**: `for total_step_counter in range(1000)`: 1000 steps, in episodes that end when the
  goal is reached (`done`) or after 50 steps (`episode_horizont_evaluation`); the episode in flight
  when the budget runs out is never scored.
- **The score**: after every episode `rolling_success_rate.append(1 if done else 0)` into a
  `deque(maxlen=100)`; the test's result is the last `sum(rolling_success_rate) /
  len(rolling_success_rate)`: the share of successes among the last <= 100 scored episodes. A good
  policy plays far more than 20 episodes in 1000 steps, so the paper's cells are not multiples of 1/20.

Two departures, both where the lab's code counts what did not happen: its `reward_function` returns
`done = True` when an encoder reading is None, which the trainer then scores as a success; here a
failed reading is a faulted step (twin.backend's step rule), and an episode that faults is not
scored (its steps, the faulted one included, still use the budget, as the lab's loop counted every
step it tried). This is this project's final test's rule for a faulted episode too.

`paper_success_rate` is the counting alone, on recorded episodes, so that its hand-made cases
(tests/test_paper_test.py) and a rescoring read the same rule.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.io import PAPER_TEST_COLUMNS, CsvLog
from training.run.episodes import KIND_PAPER_TEST, Policy, TestStepLog, run_episode
from training.timing import Timer

PAPER_TEST_STEPS = 1000  # evaluate_at_end: max_steps_evaluation = 1000
PAPER_SUCCESS_WINDOW_EPISODES = 100  # evaluate_at_end: success_window_size = 100 # episodes
PAPER_TEST_POLICY = "best"  # evaluate_at_end: model_name = f"best_{...}"


@dataclass(frozen=True)
class PaperActingNoise:
    """TD3's action noise in the paper's code, final evaluation included: before each action the
    scale becomes max(min_noise, scale * noise_decay), starting from noise_scale (so the first
    action already has 0.1 * 0.9999). The values are the lab's example learning configuration
    (gripper_gym `scripts/config_examples/learning_config_example.json`); the paper prints none."""

    noise_scale: float = 0.1
    noise_decay: float = 0.9999
    min_noise: float = 0.01


class PaperActingPolicy:
    """Acts as the paper's code acted in its final evaluation: TD3 the deterministic action plus
    N(0, sigma_t) noise, clipped to [-1, 1], sigma_t decaying over the whole test and not reset
    between episodes; SAC a sample of its policy; DDPG its deterministic action. Seeded, so a rerun
    repeats: SAC's samples come from the agent's own generator, which this seeds (a caller that
    goes on training afterwards saves and restores it: `Trainer.paper_test`)."""

    def __init__(self, agent: Any, algo: str, seed: int, noise: PaperActingNoise = PaperActingNoise()) -> None:
        self.agent, self.algo, self.noise = agent, algo, noise
        self.sigma = noise.noise_scale
        self.gen = torch.Generator().manual_seed(int(seed))
        if algo == "sac":
            agent.gen.manual_seed(int(seed))

    def act(self, obs: torch.Tensor, explore: bool = False) -> torch.Tensor:
        if self.algo == "sac":
            return self.agent.act(obs, explore=True)
        a = self.agent.act(obs, explore=False)
        if self.algo != "td3":
            return a
        # step by step, as the paper's code did (TrainConfig.exploration_noise_at is the closed form
        # training needs for resume; the two differ in the last bits)
        self.sigma = max(self.noise.min_noise, self.sigma * self.noise.noise_decay)
        return (a + self.sigma * torch.randn(a.shape, generator=self.gen)).clamp_(-1.0, 1.0)


@contextmanager
def policy_swapped(agent: Any, policy: torch.Tensor) -> Iterator[Any]:
    """`agent` acting with the actor `policy` (`Agent.policy_fingerprint()` layout) inside the block;
    afterwards its own actor and its generator's state again (a SAC test draws from it)."""
    own, gen_state = agent.policy_fingerprint(), agent.gen.get_state()
    agent.load_policy(policy)
    try:
        yield agent
    finally:
        agent.load_policy(own)
        agent.gen.set_state(gen_state)


@dataclass(frozen=True)
class PaperEpisode:
    """One episode of the paper's test as the counting sees it."""

    steps: int  # steps of the budget it used (a faulted step included)
    success: bool  # the goal was reached (the lab's `done`)
    complete: bool  # ended by success or the horizon; False: cut off by the end of the budget
    fault: bool = False  # a step faulted: the episode ended there, unscored


def paper_success_rate(episodes: Sequence[PaperEpisode],
                       window_episodes: int = PAPER_SUCCESS_WINDOW_EPISODES) -> float | None:
    """The share of successes among the last `window_episodes` scored episodes (complete, not
    faulted), as the lab's `deque(maxlen=100)`; None when no episode was scored."""
    scored = [e for e in episodes if e.complete and not e.fault][-window_episodes:]
    return sum(e.success for e in scored) / len(scored) if scored else None


def run_paper_test(env: Any, policy: Policy, run_seed: int, csv_path: Path, budget_steps: int = PAPER_TEST_STEPS,
                   max_episode_steps: int = 50, timer: Timer | None = None, polls: Any = None) -> dict[str, Any]:
    """The paper's test of `policy` (already the run's best, acting as the lab's code acted) on `env`:
    episodes until `budget_steps` steps are used, one row each in `csv_path` (PAPER_TEST_COLUMNS),
    the valve after the reset and after every step in `<stem>_steps.csv`; returns its summary (the
    `paper_test` of summary.json). Episode k starts from the seed of (run seed, paper test, k)."""
    if budget_steps < 1:
        return {"success": None, "episodes": 0, "steps": 0, "protocol": "paper"}
    episodes: list[PaperEpisode] = []
    returns: list[float] = []
    remaining = budget_steps
    with CsvLog.fresh(csv_path, PAPER_TEST_COLUMNS) as out, TestStepLog(csv_path) as per_step:
        while remaining > 0:
            k = len(episodes)
            horizon = min(max_episode_steps, remaining)
            res = run_episode(env, policy, run_seed, KIND_PAPER_TEST, k, horizon, timer=timer, polls=polls)
            used = res.length + int(res.fault)
            remaining -= used
            ep = PaperEpisode(steps=used, success=res.success and not res.fault, fault=res.fault,
                              complete=not res.fault and (res.ended or res.length >= max_episode_steps))
            episodes.append(ep)
            returns.append(res.ret)
            out.append((k, ep.steps, int(ep.success), int(ep.complete), int(ep.fault), f"{res.ret:.6g}",
                        f"{res.final_error_deg:.3f}"))
            per_step.episode(k, res)
    scored = [e for e in episodes if e.complete and not e.fault]
    window = scored[-PAPER_SUCCESS_WINDOW_EPISODES:]
    return {
        "success": paper_success_rate(episodes),
        "episodes": len(episodes),
        "scored_episodes": len(scored),
        "window_episodes": len(window),
        "window_successes": sum(e.success for e in window),
        "cut_episodes": sum(not e.complete and not e.fault for e in episodes),
        "fault_episodes": sum(e.fault for e in episodes),
        "steps": budget_steps,
        "mean_episode_steps": float(np.mean([e.steps for e in scored])) if scored else None,
        "mean_return": float(np.mean([r for r, e in zip(returns, episodes) if e.complete and not e.fault]))
        if scored else None,
        "protocol": "paper",
    }


def read_paper_test(csv_path: Path) -> list[PaperEpisode]:
    """The episodes of a written paper test (paper_test.csv), for rescoring and reports."""
    from training.io import read_csv

    return [PaperEpisode(steps=int(r["steps"]), success=bool(int(r["success"])), complete=bool(int(r["complete"])),
                         fault=bool(int(r["fault"]))) for r in read_csv(csv_path)]


__all__ = ["policy_swapped", "PAPER_TEST_STEPS", "PAPER_SUCCESS_WINDOW_EPISODES", "PAPER_TEST_POLICY", "PaperActingNoise",
           "PaperActingPolicy", "PaperEpisode", "paper_success_rate", "run_paper_test", "read_paper_test"]
