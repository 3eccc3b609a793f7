"""A full disk is one line naming the folder, exit 2, and the run resumes once space is back."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

import training.io as tio
from training.cli import main
from training.run import checkpoint as ckpt

SMALL = ("exploration_steps = 20\nmax_episode_steps = 10\nfinal_test_steps = 10\npaper_test_steps = 10\nhidden_sizes = [8, 8]\n"
         "checkpoint_every_episodes = 1\neval_every_episodes = 100\noverlap_env = false\n")


@pytest.mark.heavy
def test_a_full_disk_is_a_message_and_resume_after_freeing_space_finishes(tmp_path: Path, monkeypatch,
                                                                          capsys: pytest.CaptureFixture) -> None:
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL)
    run = tmp_path / "run"
    real_fsync, calls = os.fsync, [0]

    def fsync_until_full(fd: int) -> None:
        calls[0] += 1
        if calls[0] > 15:  # some rows and checkpoints were written; then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(tio.os, "fsync", fsync_until_full)
    args = ["train", "--steps", "80", "--config", str(cfg), "--run-dir", str(run), "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("gripper-twin train: error: no space left on the device of ") and str(run) in err
    assert "--resume" in err
    payload, _ = ckpt.load(run, {})  # an earlier checkpoint is whole
    assert 0 < payload["counters"]["total_steps"] < 80
    assert not list(run.glob("*.tmp")) and not list(run.glob(".*.tmp"))  # no half-written file left
    monkeypatch.setattr(tio.os, "fsync", real_fsync)  # space is back
    assert main(args + ["--resume"]) == 0
    assert ckpt.load(run, {})[0]["counters"]["total_steps"] == 80
    assert len(tio.read_csv(run / "final_test.csv")) == 1
