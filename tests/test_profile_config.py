"""--profile with a --config file that contradicts it (issue 45, item 8): the file's values would
train while config.json said the profile ran; it is an error naming both, before anything runs."""

from __future__ import annotations

from pathlib import Path

import pytest

from training.cli import main

COMMITTED_RUN = Path(__file__).resolve().parent.parent / "docs/results/lab-task/runs/td3-90-seed10/config.json"


def test_a_profile_and_a_file_that_contradicts_it_are_an_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["train", "--profile", "lab", "--config", str(COMMITTED_RUN), "--steps", "10",
                 "--run-dir", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "contradict" in err and "hidden_sizes: profile (1024, 1024), file (256, 256)" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()
    # a file that leaves the profile's settings alone is fine with it (checked here without training)
    from training.config import check_profile_against_file

    check_profile_against_file("lab", "td3", {"task_def": "strict", "exploration_steps": 10}, tmp_path / "s.toml")
    with pytest.raises(ValueError, match="hidden_sizes: profile"):
        check_profile_against_file("lab", "td3", {"hidden_sizes": [256, 256]}, tmp_path / "s.toml")
