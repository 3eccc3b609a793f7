"""A finished run is never wiped and never reports a stale result (issue 45, items 1-4): a folder
with a run's logs but no checkpoint is refused unless --start-over says so; a finished lockstep
group resumes from each run's own config.json, as a single run does; an extension in progress has
no final result until it finishes again."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
from test_train_loop import small_cfg, toy_factory

from training.cli import main
from training.io import read_csv
from training.run.lockstep import train
from training.run.loop import RunExistsError, Trainer

SMALL = ("exploration_steps = 40\nfinal_test_steps = 20\npaper_test_steps = 20\nhidden_sizes = [16, 16]\n"
         "max_episode_steps = 10\neval_every_episodes = 2\ncheckpoint_every_episodes = 2\n")


def test_resume_without_a_checkpoint_never_replaces_a_runs_logs(tmp_path: Path, caplog) -> None:
    run = tmp_path / "run"
    cfg = small_cfg()
    assert train(Trainer(cfg, run, progress=False, env_factory=toy_factory())) == 0
    for path in run.glob("checkpoint*.pt"):
        path.unlink()
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"}
    rows = len(read_csv(run / "train.csv"))
    with pytest.raises(RunExistsError) as err:
        train(Trainer(cfg.replace(total_steps=60), run, resume=True, progress=False, env_factory=toy_factory()))
    msg = str(err.value)
    assert f"{rows} train.csv rows" in msg and "summary.json" in msg and "--start-over" in msg
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name in before} == before
    # asked for explicitly, it starts over: the old result goes with the old logs
    short = cfg.replace(total_steps=60, final_test_steps=0, paper_test_steps=0)
    assert train(Trainer(short, run, resume=True, start_over=True, progress=False, env_factory=toy_factory())) == 0
    assert int(read_csv(run / "train.csv")[-1]["total_steps"]) == 60
    assert not (run / "final_test.csv").exists() and json.loads((run / "summary.json").read_text())["total_steps"] == 60
    # a folder that does not exist yet (make train on a fresh clone) is no cause for a warning
    caplog.set_level(logging.INFO)
    assert train(Trainer(cfg.replace(total_steps=60), tmp_path / "new", resume=True, progress=False,
                         env_factory=toy_factory())) == 0
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING and "checkpoint" in r.getMessage()]


def test_an_extension_in_progress_has_no_final_result(tmp_path: Path) -> None:
    run = tmp_path / "run"
    cfg = small_cfg()
    assert train(Trainer(cfg, run, progress=False, env_factory=toy_factory())) == 0
    old = (run / "summary.json").read_text()
    # extended, and the rig is lost half-way: the old result is set aside, none stands at the top
    longer = cfg.replace(total_steps=cfg.total_steps + 200)
    assert train(Trainer(longer, run, resume=True, progress=False, env_factory=toy_factory(unavailable_step=100))) == 3
    aside = run / f"result-at-{cfg.total_steps}"
    assert not (run / "summary.json").exists() and not (run / "final_test.csv").exists()
    assert (aside / "summary.json").read_text() == old and (aside / "final_test.csv").exists()
    assert train(Trainer(longer, run, resume=True, progress=False, env_factory=toy_factory())) == 0
    assert json.loads((run / "summary.json").read_text())["total_steps"] == longer.total_steps


@pytest.mark.heavy
def test_a_lockstep_group_resumes_from_each_runs_own_settings(tmp_path: Path, capsys) -> None:
    (tmp_path / "small.toml").write_text(SMALL)
    group = tmp_path / "g"
    base = ["train", "--seeds", "10,11", "--run-dir", str(group), "--no-progress"]
    assert main([*base, "--steps", "60", "--config", str(tmp_path / "small.toml")]) == 0
    configs = {s: (group / f"td3-90-seed{s}" / "config.json").read_text() for s in (10, 11)}
    # finished and resumed without --steps: nothing to do, its records untouched (not 60,000 steps)
    assert main([*base, "--resume"]) == 0
    assert {s: (group / f"td3-90-seed{s}" / "config.json").read_text() for s in (10, 11)} == configs
    # extended with --steps only: each run's own settings (its 16x16 networks), not the defaults
    assert main([*base, "--resume", "--steps", "80"]) == 0
    for s in (10, 11):
        saved = json.loads((group / f"td3-90-seed{s}" / "config.json").read_text())["config"]
        assert saved["total_steps"] == 80 and saved["hidden_sizes"] == [16, 16] and saved["seed"] == s
        assert json.loads((group / f"td3-90-seed{s}" / "summary.json").read_text())["total_steps"] == 80
    # a changed identity is refused, naming it, as for a single run
    capsys.readouterr()
    assert main([*base, "--resume", "--profile", "lab"]) == 2
    assert "its profile is 'standard'" in capsys.readouterr().err


def test_a_fault_log_left_by_a_failed_start_is_not_the_new_runs(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "faults.csv").write_text("time_utc,monotonic_s,servo_id,kind,action,attempt,outcome,detail\n"
                                    "t,1.0,,port,reopen-port,1,failed,no such port\n")
    cfg = small_cfg(total_steps=60, final_test_steps=0, paper_test_steps=0)
    assert train(Trainer(cfg, run, resume=True, progress=False, env_factory=toy_factory())) == 0
    assert not (run / "faults.csv").exists()  # the toy backend logs nothing: what was there is gone
