"""`evaluate` tests the checkpoint it names, or stops; an older one only when asked, and recorded."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from training.cli import main
from training.run import checkpoint as ckpt


def test_a_truncated_checkpoint_stops_evaluate_unless_an_older_one_is_allowed(tmp_path: Path,
                                                                             capsys: pytest.CaptureFixture) -> None:
    cfg = tmp_path / "small.toml"
    cfg.write_text("exploration_steps = 12\nmax_episode_steps = 6\nfinal_test_steps = 6\npaper_test_steps = 6\nhidden_sizes = [8, 8]\n"
                   "checkpoint_every_episodes = 1\neval_every_episodes = 100\noverlap_env = false\n")
    run = tmp_path / "run"
    assert main(["train", "--steps", "18", "--config", str(cfg), "--run-dir", str(run), "--no-progress"]) == 0
    newest = ckpt.load(run, {})[0]["counters"]["total_steps"]
    data = (run / ckpt.CHECKPOINT_NAME).read_bytes()
    (run / ckpt.CHECKPOINT_NAME).write_bytes(data[: len(data) // 2])
    capsys.readouterr()
    assert main(["evaluate", str(run), "--steps", "6"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint.pt is corrupt or truncated" in err and "--allow-older-checkpoint" in err
    assert not (run / "evaluate-sim.json").exists()
    assert main(["evaluate", str(run), "--steps", "6", "--allow-older-checkpoint"]) == 0
    out = json.loads((run / "evaluate-sim.json").read_text())
    assert out["checkpoint"] == ckpt.PREVIOUS_NAME and out["checkpoint_steps"] < newest


def test_tests_that_differ_in_steps_or_seed_get_their_own_files(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """issue 45, item 6: a second evaluate silently replaced evaluate-sim.{csv,json}, whose name held
    neither the steps nor the seed. The run's own test again keeps the name evaluate-sim."""
    cfg = tmp_path / "small.toml"
    cfg.write_text("total_steps = 12\nexploration_steps = 12\nmax_episode_steps = 6\nfinal_test_steps = 6\n"
                   "paper_test_steps = 6\nhidden_sizes = [8, 8]\neval_every_episodes = 100\noverlap_env = false\n")
    run = tmp_path / "run"
    assert main(["train", "--seed", "4", "--config", str(cfg), "--run-dir", str(run), "--no-progress"]) == 0
    assert main(["evaluate", str(run), "--steps", "6"]) == 0
    assert main(["evaluate", str(run), "--steps", "12"]) == 0
    assert main(["evaluate", str(run), "--steps", "6", "--seed", "3"]) == 0
    assert main(["evaluate", str(run), "--steps", "6", "--seed", "4"]) == 0  # the run's own seed: its own test
    found = {name: json.loads((run / f"{name}.json").read_text()) for name in
             ("evaluate-sim", "evaluate-sim-12steps", "evaluate-sim-seed3")}
    assert [(r["episodes"], r["seed"]) for r in found.values()] == [(1, 4), (2, 4), (1, 3)]
    assert all((run / f"{name}.csv").is_file() for name in found)
    assert "replacing the earlier evaluate-sim.json" in caplog.text  # the same test again: said
    assert "evaluate-sim-12steps.json" not in caplog.text
