"""One writer per run folder (training.run.run_lock)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from training.run.run_lock import RunBusyError, RunLock

REPO = Path(__file__).resolve().parents[1]


def test_a_second_writer_is_refused_with_who_holds_the_folder(tmp_path: Path) -> None:
    first = RunLock(tmp_path).acquire("train")
    with pytest.raises(RunBusyError, match=rf"being written by PID {os.getpid()} \(train: .*another --run-dir"):
        RunLock(tmp_path).acquire("resume")
    # evaluate has no --run-dir to choose another (issue 45, item 18)
    with pytest.raises(RunBusyError, match=r"wait for it to finish \(or stop it\), then evaluate again$"):
        RunLock(tmp_path).acquire("evaluate")
    first.release()
    with RunLock(tmp_path).acquire("resume"):  # free again once let go
        pass


def test_evaluate_refuses_a_folder_a_training_holds(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from training.cli import main

    cfg = tmp_path / "small.toml"
    cfg.write_text("total_steps = 12\nexploration_steps = 12\nmax_episode_steps = 6\nfinal_test_steps = 6\npaper_test_steps = 6\n"
                   "hidden_sizes = [8, 8]\noverlap_env = false\n")
    run = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--run-dir", str(run), "--no-progress"]) == 0
    with RunLock(run).acquire("train"):  # as a training process in its run would hold it
        assert main(["evaluate", str(run), "--steps", "6"]) == 2
        assert "is being written by" in capsys.readouterr().err
        assert main(["train", "--config", str(cfg), "--run-dir", str(run), "--resume", "--no-progress"]) == 2
        assert "another --run-dir" in capsys.readouterr().err
    assert main(["evaluate", str(run), "--steps", "6"]) == 0


@pytest.mark.heavy
def test_two_trainings_started_at_the_same_instant_on_one_folder(tmp_path: Path) -> None:
    cfg = tmp_path / "small.toml"
    cfg.write_text("exploration_steps = 40\nmax_episode_steps = 10\nfinal_test_steps = 20\npaper_test_steps = 20\nhidden_sizes = [16, 16]\n")
    run = tmp_path / "run"
    cmds = [[sys.executable, "-m", "training.cli", "train", "--algo", algo, "--seed", seed, "--steps", "200",
             "--config", str(cfg), "--run-dir", str(run), "--no-progress"] for algo, seed in (("td3", "10"), ("ddpg", "11"))]
    procs = [subprocess.Popen(c, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in cmds]
    outs = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], [o[1][-2000:] for o in outs]
    loser = outs[[p.returncode for p in procs].index(2)][1]
    assert "is being written by PID" in loser
    import json

    winner = ["td3", "ddpg"][[p.returncode for p in procs].index(0)]
    config = json.loads((run / "config.json").read_text())["config"]
    summary = json.loads((run / "summary.json").read_text())
    assert config["algo"] == winner and summary["total_steps"] == 200  # the folder is one run's, whole
