"""Every run ends with both tests (this project's final test and the paper's, training/run/paper_test.py)
and keeps its last and best actors in policy.pt (training/run/policy_file.py); `evaluate` from that
file, with the checkpoints gone, gives exactly what it gives from the checkpoint, in every protocol."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from training.cli import main
from training.config import TrainConfig
from training.io import read_csv
from training.run import checkpoint as ckpt
from training.run.evaluate import evaluate_run
from training.run.lockstep import train
from training.run.loop import Trainer
from training.run.paper_test import paper_success_rate, read_paper_test
from training.run.policy_file import POLICY_FILE, read_policy_file

PROTOCOLS = (("deterministic", "evaluate-sim"), ("paper", "evaluate-sim-paper"),
             ("paper-acting", "evaluate-sim-paper-acting"))


def _train(run: Path, **kw) -> TrainConfig:
    cfg = TrainConfig.from_dict({**dict(algo="td3", total_steps=96, exploration_steps=48, max_episode_steps=8,
                                final_test_steps=16, paper_test_steps=40, hidden_sizes=[32, 32],
                                eval_every_episodes=100, checkpoint_every_episodes=2, seed=5), **kw})
    assert train(Trainer(cfg, run, progress=False)) == 0
    return cfg


def _outputs(run: Path, name: str) -> tuple[str, str, dict]:
    result = json.loads((run / f"{name}.json").read_text())
    return (run / f"{name}.csv").read_text(), (run / f"{name}_steps.csv").read_text(), result


def _check(run: Path) -> None:
    summary = json.loads((run / "summary.json").read_text())
    paper = summary["paper_test"]
    episodes = read_paper_test(run / "paper_test.csv")
    assert paper["policy"] == "best" and paper["steps"] == 40 and paper["episodes"] == len(episodes) >= 5
    assert sum(e.steps for e in episodes) == 40
    assert paper["success"] == paper_success_rate(episodes)
    assert summary["final_test"]["episodes"] == 2
    # `evaluate --protocol paper` is the run's own paper test again, episode for episode
    assert main(["evaluate", str(run), "--protocol", "paper", "--steps", "40"]) == 0
    assert (run / "evaluate-sim-paper.csv").read_text() == (run / "paper_test.csv").read_text()
    assert (run / "evaluate-sim-paper_steps.csv").read_text() == (run / "paper_test_steps.csv").read_text()
    # the best policy tested is not the last one: the file holds both
    record = read_policy_file(run, {})
    assert not torch.equal(record["last"], record["best_policy"]["policy"])
    from_checkpoint = {}
    for protocol, name in PROTOCOLS:
        evaluate_run(run, steps=16 if protocol != "paper" else 40, protocol=protocol)
        from_checkpoint[name] = _outputs(run, name)
    for path in run.glob("checkpoint*.pt"):
        path.unlink()
    for protocol, name in PROTOCOLS:
        evaluate_run(run, steps=16 if protocol != "paper" else 40, protocol=protocol)
        csv, steps, result = _outputs(run, name)
        old_csv, old_steps, old = from_checkpoint[name]
        assert (csv, steps) == (old_csv, old_steps), name
        assert result["checkpoint"] == POLICY_FILE and old["checkpoint"] == ckpt.CHECKPOINT_NAME
        assert {k: v for k, v in result.items() if k != "checkpoint"} == \
            {k: v for k, v in old.items() if k != "checkpoint"}
    # the deterministic test from the file is the run's own final test too
    assert [r["success"] for r in read_csv(run / "evaluate-sim.csv")] == \
        [r["success"] for r in read_csv(run / "final_test.csv")]


def test_td3_run_writes_both_tests_and_retests_from_its_policy_file(tmp_path: Path) -> None:
    _train(tmp_path / "run")
    _check(tmp_path / "run")


@pytest.mark.heavy
def test_sac_lab_profile_retests_from_its_policy_file(tmp_path: Path) -> None:
    # the TorchRL path with the lab's BatchNorm networks: SAC samples (its generator), BN in eval mode
    _train(tmp_path / "run", algo="sac", profile="lab", batch_size=16)
    _check(tmp_path / "run")


def test_a_policy_file_of_another_run_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    _train(a, total_steps=60, exploration_steps=40, paper_test_steps=8, final_test_steps=8)
    _train(b, total_steps=60, exploration_steps=40, paper_test_steps=8, final_test_steps=8, seed=6)
    for path in b.glob("checkpoint*.pt"):
        path.unlink()
    (b / POLICY_FILE).write_bytes((a / POLICY_FILE).read_bytes())
    capsys.readouterr()
    assert main(["evaluate", str(b), "--steps", "8"]) == 2
    err = capsys.readouterr().err
    assert "belongs to another run" in err and "seed" in err and "Traceback" not in err
    (b / POLICY_FILE).unlink()
    assert main(["evaluate", str(b), "--steps", "8"]) == 2
    assert "neither a checkpoint nor a policy.pt" in capsys.readouterr().err
