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
