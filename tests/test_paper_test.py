"""The paper's own final test (training/run/paper_test.py), the lab's `evaluate_at_end`: episodes
until 1000 steps are used, each ending at success or after 50 steps, the one cut off by the end of
the budget never scored, success over the last <= 100 scored episodes.

The cases are worked by hand: a scripted env says at which step of each episode the goal is
reached (or a step faults), and the expected score is counted from that script with the lab's
rule, in the comments beside it.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from training.io import read_csv
from training.run.paper_test import PaperEpisode, paper_success_rate, read_paper_test, run_paper_test

HORIZON = 50


class ScriptedEnv:
    """Episode k reaches the goal at step `script[k]` ("S3": success on step 3), never ("F": the
    episode runs to the horizon), or faults at a step ("X2": step 2 faults). Every reset starts
    the next episode of the script."""

    def __init__(self, script: list[str]) -> None:
        self.script, self.episode, self.t, self.seeds = script, -1, 0, []

    def set_seed(self, seed: int) -> None:
        self.seeds.append(seed)

    def reset(self) -> TensorDict:
        self.episode += 1
        self.t = 0
        return self._td(reward=0.0, success=False, done=False, fault=False)

    def _td(self, **flags) -> TensorDict:
        values = {k: torch.tensor(v) for k, v in flags.items()}
        return TensorDict({"observation": torch.zeros(19), "valve_angle_deg": torch.tensor(float(self.t)),
                           "goal_angle_deg": torch.tensor(90.0), **values}, [])

    def step(self, td: TensorDict) -> TensorDict:
        self.t += 1
        plan = self.script[self.episode]
        at = int(plan[1:]) if plan[0] in "SX" else None
        fault = plan[0] == "X" and self.t == at
        success = plan[0] == "S" and self.t == at
        done = success or self.t >= HORIZON  # the env's own end: the goal, or its 50 steps
        td = td.clone()
        td["next"] = self._td(reward=10.0 if success else -1.0, success=success, done=done, fault=fault)
        return td


class ZeroPolicy:
    def act(self, obs: torch.Tensor, explore: bool = False) -> torch.Tensor:
        return torch.zeros(9)


def run(script: list[str], tmp_path: Path, budget: int = 1000) -> tuple[dict, list[PaperEpisode], ScriptedEnv]:
    env = ScriptedEnv(script + ["F"] * 2000)  # the script, then failures, if the budget outlasts it
    result = run_paper_test(env, ZeroPolicy(), 10, tmp_path / "paper_test.csv", budget, HORIZON)
    return result, read_paper_test(tmp_path / "paper_test.csv"), env


def test_episodes_of_mixed_lengths(tmp_path: Path) -> None:
    # S3 (3 steps), F (50), S10 (10), S50 (50: success on the horizon step), F (50) = 163 steps; then
    # the budget's last 37 steps: an F cut at 37, unscored. Scored: S F S S F -> 3/5.
    result, episodes, _ = run(["S3", "F", "S10", "S50", "F"], tmp_path, budget=200)
    assert [e.steps for e in episodes] == [3, 50, 10, 50, 50, 37]
    assert [e.complete for e in episodes] == [True] * 5 + [False]
    assert result["success"] == pytest.approx(3 / 5)
    assert (result["episodes"], result["scored_episodes"], result["cut_episodes"]) == (6, 5, 1)
    assert result["steps"] == 200 and sum(e.steps for e in episodes) == 200


def test_more_than_100_episodes_scores_the_last_100(tmp_path: Path) -> None:
    # 500 one-step successes (500 steps), 9 failures (450), 50 one-step successes (50) = 1000 steps,
    # 559 episodes. The last 100: 41 + 50 successes and the 9 failures -> 0.91 (all 559: 550/559;
    # the first 100: 1.00).
    result, episodes, _ = run(["S1"] * 500 + ["F"] * 9 + ["S1"] * 50, tmp_path)
    assert len(episodes) == 559 and all(e.complete for e in episodes)
    assert result["success"] == pytest.approx(0.91)
    assert result["window_episodes"] == 100 and result["window_successes"] == 91


def test_a_last_episode_cut_at_step_1000_is_not_scored(tmp_path: Path) -> None:
    # S30 (30 steps), 19 failures (950) = 980; the last episode would succeed on its step 25 but
    # the budget ends after its 20th: unscored. 1 success in 20 scored episodes.
    result, episodes, _ = run(["S30"] + ["F"] * 19 + ["S25"], tmp_path)
    assert episodes[-1] == PaperEpisode(steps=20, success=False, complete=False)
    assert result["success"] == pytest.approx(1 / 20)
    # the same, but the last one succeeds on the budget's very last step: scored, 2 in 21
    result, episodes, _ = run(["S30"] + ["F"] * 19 + ["S20"], tmp_path)
    assert episodes[-1] == PaperEpisode(steps=20, success=True, complete=True)
    assert result["success"] == pytest.approx(2 / 21)


def test_a_success_on_the_first_step(tmp_path: Path) -> None:
    # the lab's task succeeds on a step that starts within tolerance: a one-step episode, scored
    result, episodes, _ = run(["S1", "F"], tmp_path, budget=51)
    assert episodes == [PaperEpisode(1, True, True), PaperEpisode(50, False, True)]
    assert result["success"] == pytest.approx(0.5)


def test_a_faulted_episode_uses_its_steps_but_is_not_scored(tmp_path: Path) -> None:
    # X3: two good steps and the faulted third use 3 steps of the budget; S5 (5), F (50) = 58
    result, episodes, _ = run(["X3", "S5", "F"], tmp_path, budget=58)
    assert episodes[0] == PaperEpisode(steps=3, success=False, complete=False, fault=True)
    assert result["success"] == pytest.approx(1 / 2) and result["fault_episodes"] == 1


def test_the_counting_alone_on_recorded_episodes() -> None:
    assert paper_success_rate([]) is None
    assert paper_success_rate([PaperEpisode(20, False, False)]) is None  # only a cut one: nothing scored
    eps = [PaperEpisode(1, True, True)] * 3 + [PaperEpisode(50, False, True)] * 2
    assert paper_success_rate(eps) == pytest.approx(0.6)
    assert paper_success_rate(eps, window_episodes=2) == 0.0


def test_rows_and_per_step_log(tmp_path: Path) -> None:
    result, _, env = run(["S2", "F"], tmp_path, budget=60)
    rows = read_csv(tmp_path / "paper_test.csv")
    assert [(r["test_episode"], r["steps"], r["success"], r["complete"]) for r in rows] == \
        [("0", "2", "1", "1"), ("1", "50", "0", "1"), ("2", "8", "0", "0")]
    steps = read_csv(tmp_path / "paper_test_steps.csv")
    assert len(steps) == (2 + 1) + (50 + 1) + (8 + 1)  # the reading after the reset, then one a step
    assert len(set(env.seeds)) == 3  # every episode its own seed
    run(["S2"], tmp_path, budget=2)  # written again: the old rows are gone
    assert len(read_csv(tmp_path / "paper_test.csv")) == 1
