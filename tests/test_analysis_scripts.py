"""The analysis scripts of benchmarks/ on a small finished run: they replay what the run did."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from training.algorithms.agents import AgentWrapper
from training.config import TrainConfig
from training.io import read_csv
from training.run.lockstep import train
from training.run.loop import Trainer

REPO = Path(__file__).resolve().parent.parent


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.heavy
def test_noisy_test_at_sigma_zero_is_the_final_test(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = tmp_path / "run"
    cfg = TrainConfig(algo="td3", total_steps=150, exploration_steps=100, hidden_sizes=(32, 32),
                      eval_every_episodes=10, checkpoint_every_episodes=1, final_test_steps=150, paper_test_steps=150)
    assert train(Trainer(cfg, run, progress=False)) == 0
    final = read_csv(run / "final_test.csv")
    noisy = _script("noisy_test").noisy_test(run, [0.0, 0.5], episodes=len(final))
    at_zero = noisy["by_sigma"][0.0]
    assert at_zero["success_rate"] == json.loads((run / "summary.json").read_text())["final_success_rate"]
    assert at_zero["mean_length"] == sum(int(r["length"]) for r in final) / len(final)
    assert [f"{e:.3f}" for e in at_zero["final_error_deg"]] == [r["final_error_deg"] for r in final]  # the same episodes
    assert noisy["by_sigma"][0.5]["final_error_deg"] != at_zero["final_error_deg"]  # noise changes them
    again = _script("noisy_test").noisy_test(run, [0.5], episodes=len(final))
    assert again["by_sigma"][0.5] == noisy["by_sigma"][0.5]  # the noise is seeded: a rerun repeats
    # noise on the joint readings instead: none is the final test again; some reaches the policy's
    # first observation of each episode in the joint angles only (the episodes start alike)
    script = _script("noisy_test")
    load = script.load_agent_from_run
    seen: list[torch.Tensor] = []

    class Spy(AgentWrapper):
        def act(self, obs: torch.Tensor, explore: bool) -> torch.Tensor:
            seen.append(obs.clone())
            return self.inner.act(obs, explore)

    def load_and_spy(run_dir):
        cfg, agent, info = load(run_dir)
        return cfg, Spy(agent), info

    monkeypatch.setattr(script, "load_agent_from_run", load_and_spy)
    read = script.noisy_test(run, [0.0, 3.0], episodes=len(final), on="joints")
    assert read["by_sigma"][0.0] == at_zero and read["noise_on"] == "joints"
    steps = int(50 * len(final))
    assert len(seen) == 2 * steps  # every episode ran its 50 steps
    plain, noisy_obs = seen[:steps:50], seen[steps::50]  # each episode's first observation
    for a, b in zip(plain, noisy_obs):
        assert bool((a[:9] != b[:9]).all()) and torch.equal(a[9:], b[9:])


class ZeroAgent:
    """Acts 0 on every joint and keeps every observation it was given."""

    def __init__(self) -> None:
        self.seen: list[torch.Tensor] = []

    def act(self, obs: torch.Tensor, explore: bool) -> torch.Tensor:
        self.seen.append(obs)
        return torch.zeros(9)


def test_reading_noise_goes_on_the_joint_angles_only() -> None:
    agent = ZeroAgent()
    seen = agent.seen

    obs = torch.linspace(-0.9, 0.9, 19)
    policy = _script("noisy_test").NoisyPolicy(agent, 1.5, on="joints")
    policy.reseed(1)
    assert torch.equal(policy.act(obs), torch.zeros(9))  # the action itself untouched
    moved = (seen[0] - obs).abs()
    assert bool((moved[:9] > 0).all()) and bool((moved[9:] == 0).all())
    assert float(moved[:9].max()) < 6 * 1.5 / 150  # degrees, in the observation's scale (deg / 150)
    assert torch.equal(obs, torch.linspace(-0.9, 0.9, 19))  # the caller's observation is not changed
    with pytest.raises(ValueError, match="action"):
        _script("noisy_test").NoisyPolicy(agent, 1.0, on="valve")


def test_goal_noise_is_in_degrees_of_each_joints_goal() -> None:
    agent = ZeroAgent()
    seen = agent.seen

    rig = _script("noisy_test").RigConfig()
    half_range_deg = torch.as_tensor((rig.joint_max_deg - rig.joint_min_deg) / 2, dtype=torch.float32)
    policy = _script("noisy_test").NoisyPolicy(agent, 2.0, on="goals", rig=rig)
    policy.reseed(4)
    obs = torch.linspace(-0.9, 0.9, 19)
    goals_deg = torch.stack([policy.act(obs) for _ in range(4000)]) * half_range_deg  # off the middle goal
    assert all(torch.equal(o, obs) for o in seen)  # the policy reads the observation unchanged
    std_deg = goals_deg.std(dim=0)
    assert bool(((std_deg > 1.9) & (std_deg < 2.1)).all()), std_deg  # 2 deg on every joint, whatever its range
    assert bool((goals_deg.mean(dim=0).abs() < 0.15).all())


def test_paper_acting_table_pairs_each_runs_two_tests() -> None:
    table = _script("paper_acting").table
    rows = [("td3", "90", 0.60, 0.80), ("td3", "90", 0.70, 0.70), ("td3", "90", 0.50, 0.75),
            ("sac", "30-330", 0.70, 0.55), ("ddpg", "90", 0.0, 0.0), ("ddpg", "90", 0.0, 0.0)]
    lines = table(rows).splitlines()
    assert len(lines) == 5  # header, rule, one row per cell, in the paper's order (TD3, DDPG, SAC)
    td3, ddpg, sac = lines[2], lines[3], lines[4]
    assert ddpg.startswith("| DDPG | 90 | 2 | 0.00 (all 2 the same: no spread) | 0.00 (all 2 the same: no spread) "
                           "| +0.00 (all 2 the same: no spread) | 0 / 0 / 2 |")
    assert td3.startswith("| TD3 | 90 | 3 | 0.60 [") and "| 0.75 [" in td3
    assert "| +0.15 [" in td3  # the mean of the paired changes +0.20, 0.00, +0.25
    assert "| 2 / 0 / 1 |" in td3 and td3.endswith("| 1.00 |")
    assert sac.startswith("| SAC | 30-330 | 1 | 0.70 n/a (1 seed) | 0.55 n/a (1 seed) | -0.15 n/a (1 seed) | 0 / 1 / 0 |")


def test_paper_acting_best_table_has_the_four_tests_and_where_the_best_was_kept() -> None:
    table_best = _script("paper_acting").table_best
    rows = [("td3", "90", 0.60, 0.80, 0.70, 0.95, 20_000), ("td3", "90", 0.50, 0.75, 0.40, 0.85, 40_000),
            ("td3", "90", 0.70, 0.85, 0.90, 1.00, 30_000), ("ddpg", "90", 0.0, 0.0, 0.65, 0.65, 45_000)]
    lines = table_best(rows).splitlines()
    assert len(lines) == 4 and lines[1].count("|") == lines[0].count("|")
    td3, ddpg = lines[2], lines[3]
    cells = [c.strip() for c in td3.strip("|").split("|")]
    assert cells[:3] == ["TD3", "90", "3"]
    assert [c.split()[0] for c in cells[3:8]] == ["0.60", "0.80", "0.67", "0.93", "+0.33"]
    assert cells[8] == "3 / 0 / 0" and cells[9].split()[0] == "+0.13"  # the best's paper-acting gains
    assert cells[10] == "30,000 (20,000-40,000)" and cells[11] == "1.00"
    assert "| +0.65 n/a (1 seed) | 1 / 0 / 0 | +0.65 n/a (1 seed) | 45,000 (45,000-45,000) | 0.87 |" in ddpg


def _write_rows(path: Path, header: str, rows: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join([header, *rows]) + "\n")


def test_variants_report_reads_learning_milestones_and_compares_at_the_common_horizon(tmp_path: Path) -> None:
    """Two variants, two seeds each: one finished (final test), one still running; the report's
    milestones come from the logs as hand-counted here."""
    train_head, eval_head = "episode,total_steps,return,success,length,wall_s,fault", \
        "episode,total_steps,mean_reward,return,success,length,fault"
    for variant, last_step in (("done", 3000), ("running", 2000)):
        for seed in (10, 11):
            run = tmp_path / variant / f"td3-90-seed{seed}"
            _write_rows(run / "train.csv", train_head,
                        [f"{i},{i * 50},-40,{int(i == 3 + seed - 10)},50,{i}.0,0" for i in range(1, last_step // 50 + 1)])
            # evaluations every 100 steps; successes from step 1000 on (seed 10) or 1500 on (seed 11)
            first_win = 1000 if seed == 10 else 1500
            _write_rows(run / "eval.csv", eval_head,
                        [f"{i},{i * 100},-1,-50,{int(i * 100 >= first_win)},50,0" for i in range(1, last_step // 100 + 1)])
            if variant == "done":
                _write_rows(run / "final_test.csv", "episode,success", [f"{i},{int(i <= 3 * (seed - 9))}" for i in range(1, 11)])
    lines, table = _script("variants_report").build_report({"done": tmp_path / "done", "running": tmp_path / "running"},
                                                           seeds=(10, 11))
    assert table["horizon_steps"] == 2000  # the fewest steps any run has done
    done, running = table["modes"]["done"]["seeds"], table["modes"]["running"]["seeds"]
    assert [done[s]["first_train_success"] for s in (10, 11)] == [150, 200]
    assert [done[s]["first_eval_success"] for s in (10, 11)] == [1000, 1500]
    # learnt: the first evaluation where 5 of the last 10 succeeded (the 10th eval at 1000 is too few wins)
    assert [done[s]["learnt"] for s in (10, 11)] == [1400, 1900]
    assert [done[s]["final_test"] for s in (10, 11)] == [0.3, 0.6]
    assert [running[s]["final_test"] for s in (10, 11)] == [None, None]
    # at the horizon (evaluations up to step 2000, the last 10): 10 and 6 wins of 10
    assert [running[s]["eval_success_at_horizon"] for s in (10, 11)] == [1.0, 0.6]
    assert [done[s]["eval_success_at_horizon"] for s in (10, 11)] == [1.0, 0.6]
    rows = [line for line in lines if line.startswith("| done") or line.startswith("| running")]
    assert "| 0.45, IQM 0.45, [0.30, 0.60] (0.30 / 0.60) |" in rows[0] and "| running |" in rows[1]
    assert "env steps/s" not in lines[2]  # no speed file, no speed columns
    with pytest.raises(FileNotFoundError, match="td3-90-seed12"):
        _script("variants_report").build_report({"done": tmp_path / "done"})


def test_critic_check_reads_summarys_figures_from_the_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = tmp_path / "lab"
    cfg = TrainConfig.from_dict(dict(algo="td3", profile="lab", hidden_sizes=[32, 32], total_steps=120,
                                     exploration_steps=60, max_episode_steps=20, eval_every_episodes=3,
                                     checkpoint_every_episodes=2, final_test_steps=20, paper_test_steps=20, batch_size=16))
    assert train(Trainer(cfg, run, progress=False)) == 0
    script = _script("critic_check")
    got = script.critic_of_run(run)
    assert got["steps"] == 120
    assert got["critic"] == json.loads((run / "summary.json").read_text())["critic"]
    assert script.main([str(tmp_path / "nothing")]) == 2
    assert "no config.json" in capsys.readouterr().err
    # a bad folder among several is named, and the runs after it are checked still
    assert script.main([str(tmp_path / "nothing"), str(run), str(tmp_path / "neither")]) == 2
    out, err = capsys.readouterr()
    assert [json.loads(line)["run"] for line in out.splitlines()] == [str(run)]
    assert "nothing" in err and "neither" in err and "2 of 3 folder(s)" in err
