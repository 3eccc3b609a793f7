"""The run's best policy, kept as the paper's own code kept its `best_` model (training/run/best.py).

The rule (UoA-CARES/gripper_gym's training loop): after every good training step and its updates,
a running episode return above every earlier one keeps the actor as it is then. Checked here on a
whole run against the rewards in its replay buffer, on a stack of seeds (the lane's actor is read
from the stack, not from its agent's stale copy), and through `gripper-twin evaluate --policy best`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from test_train_loop import small_cfg, toy_factory

from training.algorithms.agents import make_agent
from training.algorithms.replay import Layout
from training.cli import main
from training.config import TrainConfig
from training.io import read_csv
from training.run import checkpoint as ckpt
from training.run.best import BestPolicy
from training.run.evaluate import evaluate_run
from training.algorithms.learner import make_learner
from training.run.lockstep import _note_best, _update, train
from training.run.loop import EpisodeResult, Trainer
from training.run.state import Counters, RunState

OBS, ACT = 19, 9
REWARD_COL = OBS + ACT  # the replay layout: observation, action, reward, ...


def test_a_record_must_beat_the_best_and_only_a_record_reads_the_policy() -> None:
    best, reads = BestPolicy(), []

    def policy() -> torch.Tensor:
        reads.append(1)
        return torch.full((3,), float(len(reads)))

    assert best.summary() is None
    assert best.offer(-1.0, 1, 1, policy) and best.steps == 1
    assert not best.offer(-1.0, 2, 1, policy)  # equal is no record (the code's `>`)
    assert not best.offer(-2.0, 3, 1, policy)
    assert best.offer(0.5, 60, 2, policy)
    assert len(reads) == 2 and torch.equal(best.policy, torch.full((3,), 2.0))
    assert best.summary() == {"return": 0.5, "steps": 60, "episode": 2}
    again = BestPolicy()
    again.load_state_dict(best.state_dict())
    assert again.summary() == best.summary() and torch.equal(again.policy, best.policy)


def _records(rewards: list[float], lengths: list[int]) -> tuple[float, int, int]:
    """The paper's rule replayed from a run's rewards: (return, step, episode) of the last record."""
    best, at, step = -math.inf, (None, None), 0
    for episode, n in enumerate(lengths, start=1):
        running = 0.0
        for _ in range(n):
            running += rewards[step]
            step += 1
            if running > best:
                best, at = running, (step, episode)
    return best, *at


def test_a_run_keeps_the_actor_of_its_best_running_return(tmp_path: Path) -> None:
    cfg = small_cfg(final_test_steps=0, paper_test_steps=0)
    assert train(Trainer(cfg, tmp_path / "run", progress=False, env_factory=toy_factory())) == 0
    payload, _ = ckpt.load(tmp_path / "run", {})
    best = payload["best_policy"]
    rewards = payload["buffer"]["rows"][: cfg.total_steps, REWARD_COL].tolist()
    lengths = [int(r["length"]) for r in read_csv(tmp_path / "run" / "train.csv")]
    ret, steps, episode = _records(rewards, lengths)
    assert steps > cfg.exploration_steps  # a record set by a learning policy, so the check below has teeth
    assert (best["steps"], best["episode"]) == (steps, episode)
    assert best["return"] == pytest.approx(ret, abs=1e-4)  # the buffer stores rewards in float32
    # the actor it kept is the one right after that step's updates: a run stopped at that step ends with it
    short = Trainer(cfg.replace(total_steps=steps), tmp_path / "short", progress=False,
                    env_factory=toy_factory())
    assert train(short) == 0
    assert torch.equal(best["policy"], short.agent.policy_fingerprint())
    assert not torch.equal(best["policy"], payload["agent"]["actor"])  # and not the last policy
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["best_policy"] == {"return": round(best["return"], 6), "steps": steps, "episode": episode}


def test_a_lane_of_a_stack_keeps_its_actor_from_the_stack() -> None:
    cfg = TrainConfig(algo="td3", hidden_sizes=(32, 32)).resolved()
    learner = make_learner([cfg.replace(seed=seed) for seed in (3, 4)], OBS, ACT)
    lanes = []
    for k in range(2):
        state = RunState(10, counters=Counters(total_steps=100, episodes=4))
        tr = SimpleNamespace(agent=learner.seed_agent(k), state=state, best=state.best, counters=state.counters)
        res = EpisodeResult(ret=2.5 + k, length=7)
        lanes.append(SimpleNamespace(tr=tr, res=res, fault=False, seed=k))
    rows = torch.randn(2, 7, 16, Layout(OBS, ACT).width, generator=torch.Generator().manual_seed(0))
    rows[..., -1] = 0.0
    before = [lane.tr.agent.policy_fingerprint() for lane in lanes]
    _update(learner, lanes, [rows[0], rows[1]])  # one update of the stack: each lane's agent is a view of its seed
    _note_best(lanes)
    stack = lanes[0].tr.agent.learner
    for k, (lane, old) in enumerate(zip(lanes, before)):
        kept = lane.tr.best.policy
        assert lane.tr.agent.learner is stack and lane.tr.agent.index == k and lane.tr.state.updates_stacked == 7
        assert torch.equal(kept, stack.seed_flat("actor", k))
        assert not torch.equal(kept, old)
        assert (lane.tr.best.steps, lane.tr.best.episode, lane.tr.best.return_) == (100, 5, lane.res.ret)
    assert not torch.equal(lanes[0].tr.best.policy, lanes[1].tr.best.policy)


@pytest.mark.heavy
def test_evaluate_tests_the_best_policy_and_says_when_a_run_has_none(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture) -> None:
    run = tmp_path / "run"
    cfg = TrainConfig(algo="td3", total_steps=120, exploration_steps=60, final_test_steps=50, paper_test_steps=50,
                      hidden_sizes=(32, 32), checkpoint_every_episodes=1, seed=5)
    assert train(Trainer(cfg, run, progress=False)) == 0
    best = ckpt.load(run, {})[0]["best_policy"]
    result = evaluate_run(run, steps=50, policy="best")
    assert result["policy"] == "best"
    assert result["best_policy"] == {"return": best["return"], "steps": best["steps"], "episode": best["episode"]}
    assert json.loads((run / "evaluate-sim-best.json").read_text())["episodes"] == 1
    assert len(read_csv(run / "evaluate-sim-best.csv")) == 1
    # a checkpoint from before best policies were kept: a clear error, not a KeyError
    payload, _ = ckpt.load(run, {})
    del payload["best_policy"]
    ckpt.save(run, payload)
    ckpt.save(run, payload)  # the fallback copy too
    assert main(["evaluate", str(run), "--steps", "50", "--policy", "best"]) == 2
    err = capsys.readouterr().err
    assert "keeps no best policy" in err and "--policy last" in err and "Traceback" not in err


@pytest.mark.parametrize("impl", ["fused", "torchrl"])
@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_a_loaded_policy_acts_as_the_one_it_came_from(impl: str, algo: str) -> None:
    cfg = TrainConfig(algo=algo, impl=impl, hidden_sizes=(32, 32)).resolved()
    agents = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        agents.append(make_agent(cfg.replace(seed=seed), OBS, ACT))
    obs = torch.randn(5, OBS, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(agents[0].policy(obs), agents[1].policy(obs))
    agents[1].load_policy(agents[0].policy_fingerprint())
    assert torch.equal(agents[0].policy(obs), agents[1].policy(obs))
    with pytest.raises(ValueError, match="does not fit"):
        agents[1].load_policy(torch.zeros(10))
