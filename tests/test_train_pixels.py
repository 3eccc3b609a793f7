"""`gripper-twin train --algo drqv2 --observe pixels` in the twin: the loop stores each picture once
(training.algorithms.image_replay), and a run stopped and resumed equals an uninterrupted one (the
pixel learner's and the image replay's checkpoints through the loop). Rendering is software here
(MUJOCO_GL=egl, ~2-4 steps/s): a few dozen steps."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from training.algorithms.image_replay import ImageReplay
from training.config import TrainConfig
from training.io import read_csv
from training.run import checkpoint as ckpt
from training.run.lockstep import train
from training.run.loop import Trainer


def pixel_cfg(total_steps: int) -> TrainConfig:
    return TrainConfig(algo="drqv2", observe=("pixels",), pixel_state=("joints", "goal"), total_steps=total_steps,
                       max_episode_steps=10, exploration_steps=10, updates_per_step=1, batch_size=8,
                       hidden_sizes=(32, 32), eval_every_episodes=2, checkpoint_every_episodes=1,
                       final_test_steps=10, paper_test_steps=10, num_threads=1)


def rows_without_wall(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_csv(path)]


def agent_state(run: Path) -> dict:
    payload, _ = ckpt.load(run, ckpt.identity_of(pixel_cfg(40)))
    return payload


@pytest.mark.heavy
def test_drqv2_trains_on_pixels_stores_frames_once_and_resumes_exactly(tmp_path: Path) -> None:
    whole = Trainer(pixel_cfg(40), tmp_path / "whole", progress=False)
    assert train(whole) == 0
    assert isinstance(whole.buffer, ImageReplay)
    assert len(whole.buffer) == 40 and whole.buffer.size == 40 + 4  # 4 episodes: a reset frame each, a frame a step
    assert whole.buffer.total_added == 40
    summary = (tmp_path / "whole" / "summary.json").read_text()
    assert '"states": 40' in summary  # the critic check valued the replay's states

    assert train(Trainer(pixel_cfg(20), tmp_path / "split", progress=False)) == 0
    assert train(Trainer(pixel_cfg(40), tmp_path / "split", resume=True, progress=False)) == 0
    for name in ("train.csv", "eval.csv", "final_test.csv"):
        assert rows_without_wall(tmp_path / "whole" / name) == rows_without_wall(tmp_path / "split" / name), name
    a, b = agent_state(tmp_path / "whole"), agent_state(tmp_path / "split")
    for key in ("encoder", "loss"):
        assert all(torch.equal(a["agent"][key][k], b["agent"][key][k]) for k in a["agent"][key]), key
    assert all(torch.equal(a["buffer"]["slots"][k], b["buffer"]["slots"][k]) for k in a["buffer"]["slots"])
    # the frames are in the run folder's frame log, each once, not in the checkpoint
    assert "frame" not in a["buffer"]["slots"] and a["buffer"]["frame_log"]["frames"] == 44
    assert (tmp_path / "whole" / "frames.u8").stat().st_size == 44 * whole.buffer.log.frame_bytes
    assert (tmp_path / "whole" / "frames.u8").read_bytes() == (tmp_path / "split" / "frames.u8").read_bytes()
