"""The analysis scripts of benchmarks/ on a small finished run: they replay what the run did."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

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


def test_noisy_test_at_sigma_zero_is_the_final_test(tmp_path: Path) -> None:
    run = tmp_path / "run"
    cfg = TrainConfig(algo="td3", total_steps=150, exploration_steps=100, hidden_sizes=(32, 32),
                      eval_every_episodes=10, checkpoint_every_episodes=1, final_test_steps=150)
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
