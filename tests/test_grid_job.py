"""A grid job runs from a written settings file (training.grid.spec.job_settings, JOB_FILE), not
from flags rebuilt from the grid's config: its `train --config JOB_FILE` gives each run the settings
the earlier flags gave it (the same merge, training.commands.config_from_args), new or resumed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from training.cli import build_parser
from training.commands import config_from_args
from training.config import TrainConfig
from training.grid.local import _command
from training.grid.spec import JOB_FILE, GridSpec, job_args, job_settings, job_text


def _train_args(*argv: str):
    return build_parser().parse_args(["train", *argv])


def _flags_of_before(spec: GridSpec, algo: str, task: str, seed: int, threads: int) -> list[str]:
    """The flags a job of the grid was given before it ran from a file (the code of main at 88dea9f)."""
    args = ["--algo", algo, "--task", task, "--seed", str(seed), "--backend", spec.backend, "--resume",
            "--no-progress", "--threads", str(threads)]
    if spec.steps is not None:
        args += ["--steps", str(spec.steps)]
    if spec.profile is not None:
        args += ["--profile", spec.profile]
    return args + (["--config", str(spec.config)] if spec.config is not None else [])


@pytest.mark.parametrize("profile", [None, "lab"])
def test_a_job_s_file_gives_its_run_the_settings_its_flags_gave(tmp_path: Path, profile: str | None) -> None:
    settings = tmp_path / "settings.toml"
    settings.write_text("exploration_steps = 100\neval_every_episodes = 2\nnum_threads = 4\n")
    spec = GridSpec.parse("td3,sac", "90", "10", steps=300, config=settings, profile=profile)
    for algo in spec.algos:
        job_file = tmp_path / f"{algo}-{JOB_FILE}"
        job_file.write_text(job_text(spec, algo, "90", (10,), threads=1))
        from_file = config_from_args(_train_args(*job_args(spec, (10,)), "--config", str(job_file)))
        from_flags = config_from_args(_train_args(*_flags_of_before(spec, algo, "90", 10, threads=1)))
        assert from_file == from_flags
        assert from_file.num_threads == 1 and from_file.total_steps == 300  # the grid's over the file's
        # resumed: the run's own config.json beneath, as before (a longer grid extends it)
        run = tmp_path / f"run-{algo}"
        run.mkdir()
        from_flags.write(run / "config.json")
        longer = GridSpec.parse("td3,sac", "90", "10", steps=600, config=settings, profile=profile)
        job_file.write_text(job_text(longer, algo, "90", (10,), threads=1))
        resumed = config_from_args(_train_args(*job_args(longer, (10,)), "--config", str(job_file)), run)
        assert resumed == config_from_args(_train_args(*_flags_of_before(longer, algo, "90", 10, threads=1)), run)
        assert resumed.total_steps == 600


def test_a_group_s_file_names_no_seed_and_its_command_reads_the_file(tmp_path: Path) -> None:
    spec = GridSpec.parse("td3", "90", "10,11", steps=100, seeds_per_job=2, monitor_args=("--logger", "csv"))
    assert "seed" not in job_settings(spec, "td3", "90", (10, 11), threads=1)  # each run's seed is its own
    cmd = _command(spec, "td3", "90", (10, 11), tmp_path, threads=1)
    job_file = tmp_path / "td3-90-seed10" / JOB_FILE
    assert json.loads(job_file.read_text()) == {"algo": "td3", "task": "90", "backend": "sim", "num_threads": 1,
                                                "total_steps": 100}
    at = cmd.index("train")
    assert cmd[at + 1:] == ["--resume", "--no-progress", "--seeds", "10,11", "--logger", "csv",
                            "--run-dir", str(tmp_path), "--config", str(job_file)]
    one = _command(spec, "td3", "90", (12,), tmp_path, threads=1)
    assert one[one.index("--run-dir") + 1] == str(tmp_path / "td3-90-seed12")
    assert TrainConfig.from_dict(job_settings(spec, "td3", "90", (12,), 1)).seed == 12


def test_a_profile_contradicting_the_grid_s_file_is_refused_before_any_job(tmp_path: Path) -> None:
    settings = tmp_path / "settings.toml"
    settings.write_text('impl = "fused"\n')  # the lab profile trains TorchRL's objectives
    with pytest.raises(ValueError, match="--profile lab and --config .* contradict each other"):
        GridSpec.parse("td3", "90", "10", config=settings, profile="lab")
