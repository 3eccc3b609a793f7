"""`evaluate --protocol paper-acting`: the final test as the paper's own code ran it (TD3 with
decaying action noise, SAC sampling its policy, DDPG deterministic)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from training.cli import main
from training.io import read_csv
from training.run import evaluate as evaluate_module
from training.run.evaluate import PaperActingNoise, PaperActingPolicy


class FixedAgent:
    """Acts 0.5 on every component deterministically, -0.5 when asked to explore (a stand-in for
    SAC's sample), so a test sees which of the two a policy asked for."""

    def __init__(self) -> None:
        self.gen = torch.Generator().manual_seed(123)
        self.calls: list[bool] = []

    def act(self, obs: torch.Tensor, explore: bool = False) -> torch.Tensor:
        self.calls.append(explore)
        return torch.full((9,), -0.5 if explore else 0.5)


def test_td3_noise_decays_before_each_action_and_stops_at_its_floor() -> None:
    agent, noise = FixedAgent(), PaperActingNoise()
    policy = PaperActingPolicy(agent, "td3", seed=7)
    reference = torch.Generator().manual_seed(7)
    obs = torch.zeros(19)
    for t in range(1, 4):
        a = policy.act(obs)
        sigma = noise.noise_scale * noise.noise_decay**t
        assert policy.sigma == pytest.approx(sigma, rel=1e-12)
        expected = (0.5 + sigma * torch.randn(9, generator=reference)).clamp(-1.0, 1.0)
        assert torch.allclose(a, expected)
    assert agent.calls == [False, False, False]  # the deterministic action, the noise added on top
    for _ in range(30_000):  # 0.1 * 0.9999**23,000 < 0.01
        policy.act(obs)
    assert policy.sigma == noise.min_noise
    assert math.log(noise.min_noise / noise.noise_scale) / math.log(noise.noise_decay) < 30_003


def test_sac_samples_its_policy_and_ddpg_acts_deterministically() -> None:
    sac_agent = FixedAgent()
    sac_agent.gen.manual_seed(999)
    sac = PaperActingPolicy(sac_agent, "sac", seed=5)
    assert torch.equal(sac.act(torch.zeros(19)), torch.full((9,), -0.5)) and sac_agent.calls == [True]
    assert torch.equal(sac_agent.gen.get_state(), torch.Generator().manual_seed(5).get_state())  # reseeded: repeatable
    ddpg_agent = FixedAgent()
    ddpg = PaperActingPolicy(ddpg_agent, "ddpg", seed=5)
    assert torch.equal(ddpg.act(torch.zeros(19)), torch.full((9,), 0.5)) and ddpg_agent.calls == [False]


def _tiny_run(tmp_path: Path, algo: str) -> Path:
    cfg = tmp_path / f"{algo}.toml"
    cfg.write_text("total_steps = 30\nexploration_steps = 10\nmax_episode_steps = 6\nfinal_test_steps = 12\npaper_test_steps = 12\n"
                   "hidden_sizes = [8, 8]\neval_every_episodes = 100\noverlap_env = false\n")
    run = tmp_path / algo
    assert main(["train", "--algo", algo, "--config", str(cfg), "--run-dir", str(run), "--no-progress"]) == 0
    return run


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_evaluate_paper_code_protocol_writes_its_own_files(tmp_path: Path, algo: str, monkeypatch) -> None:
    run = _tiny_run(tmp_path, algo)
    policies: list[PaperActingPolicy] = []

    class Recorded(PaperActingPolicy):
        def __init__(self, *args, **kw) -> None:
            super().__init__(*args, **kw)
            policies.append(self)

    monkeypatch.setattr(evaluate_module, "PaperActingPolicy", Recorded)
    assert main(["evaluate", str(run), "--steps", "12"]) == 0
    assert not policies  # the default protocol acts with the agent itself
    assert main(["evaluate", str(run), "--steps", "12", "--protocol", "paper-acting"]) == 0
    result = json.loads((run / "evaluate-sim-paper-acting.json").read_text())
    assert result["protocol"] == "paper-acting" and result["episodes"] == 2
    deterministic, paper = read_csv(run / "evaluate-sim.csv"), read_csv(run / "evaluate-sim-paper-acting.csv")
    assert deterministic == read_csv(run / "final_test.csv")  # the default protocol is the final test
    if algo == "ddpg":  # DDPG acted deterministically in the paper's code too: the same episodes
        assert paper == deterministic
    steps = sum(int(r["length"]) for r in paper)
    assert len(policies) == 1 and policies[0].algo == algo
    # one noise scale over the whole test, decayed once per action, not reset between episodes
    expected_sigma = PaperActingNoise().noise_scale * PaperActingNoise().noise_decay ** (steps if algo == "td3" else 0)
    assert policies[0].sigma == pytest.approx(expected_sigma, rel=1e-12)
    assert main(["evaluate", str(run), "--steps", "12", "--protocol", "paper-acting"]) == 0
    assert read_csv(run / "evaluate-sim-paper-acting.csv") == paper  # seeded: a rerun repeats
