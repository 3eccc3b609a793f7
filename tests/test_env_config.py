"""The env's settings are defined once (twin.env_config.EnvConfig): make_env, the training config,
the env worker and `gripper-twin train`'s flags read that one record; a new run and a resumed one
are merged by one function (training.commands.config_from_args)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

import twin
from training.cli import build_parser
from training.commands import ENV_FLAGS, TRAIN_FLAGS, config_from_args
from training.config import SECTIONS, TrainConfig, check_resumes
from twin.camera import VALVE_SENSORS
from twin.control import CONTROL_MODES
from twin.env_config import EnvConfig, choices_of, env_config


def _train_args(*argv: str):
    return build_parser().parse_args(["train", *argv])


def test_the_training_config_s_env_section_is_twin_s_env_config() -> None:
    assert SECTIONS["env"] is EnvConfig and twin.EnvConfig is EnvConfig and twin.EpisodeConfig is EnvConfig
    cfg = TrainConfig(control="velocity", observe=["touch", "load"]).resolved()
    assert isinstance(cfg.env, EnvConfig) and cfg.env.observe == ("load", "touch")
    # config.json's env settings come first, in the field order of EnvConfig
    fields = [f.name for f in dataclasses.fields(EnvConfig)]
    assert list(cfg.to_dict())[:len(fields)] == fields


def test_choices_are_the_literals_and_refused_in_one_line() -> None:
    assert choices_of("control") == CONTROL_MODES == ("position", "velocity")
    assert choices_of("valve_sensor") == VALVE_SENSORS == ("encoder", "camera")
    assert choices_of("task") == tuple(twin.TASKS) and choices_of("reward_contact") is None
    for make in (lambda: twin.make_env("90", control="torque"), lambda: env_config(control="torque"),
                 lambda: TrainConfig(control="torque")):
        with pytest.raises(ValueError) as exc:
            make()
        assert "control must be one of position, velocity, got 'torque'" in str(exc.value)
        assert "\n" not in str(exc.value)
    with pytest.raises(ValueError, match="unknown task '45'; valid tasks: 90"):
        env_config(task="45")


def test_make_env_takes_an_env_config_or_its_fields() -> None:
    config = EnvConfig(task="30-330", control="velocity", observe=("load",), max_episode_steps=3)
    env = twin.make_env(config, seed=1)
    try:
        assert env.config == config
    finally:
        env.close()
    env = twin.make_env("30-330", seed=1, control="velocity", observe=("load",), max_episode_steps=3)
    try:
        assert env.config == config
    finally:
        env.close()
    with pytest.raises(ValueError, match="control belong in the EnvConfig given"):
        twin.make_env(config, control="position")
    with pytest.raises(ValueError, match="backend 'real', but the EnvConfig given has backend 'sim'"):
        twin.make_env(config, backend="real")


def test_every_env_setting_with_a_flag_is_a_train_flag_that_sets_it() -> None:
    """The flags are generated from EnvConfig's fields: each one parses into its setting."""
    given = {"task": ("--task", "30-330", "30-330"), "task_def": ("--task-def", "strict", "strict"),
             "control": ("--control", "velocity", "velocity"), "observe": ("--observe", "touch,load", ("load", "touch")),
             "reward_contact": ("--reward-contact", "0.5", 0.5), "valve_sensor": ("--valve-sensor", "camera", "camera"),
             "velocity_period_s": ("--velocity-period", "0.25", 0.25), "backend": ("--backend", "sim", "sim")}
    flagged = {f.name for f in dataclasses.fields(EnvConfig) if "flag" in f.metadata}
    assert set(ENV_FLAGS) == flagged and {"params", "randomize"} <= flagged
    assert all((name, name) in TRAIN_FLAGS for name in ENV_FLAGS)
    for name, (flag, text, value) in given.items():
        assert ENV_FLAGS[name] == flag
        assert getattr(config_from_args(_train_args(flag, text)), name) == value, name
    help_text = build_parser()._subparsers._group_actions[0].choices["train"].format_help()
    assert all(flag in help_text for flag in ENV_FLAGS.values())


def test_a_flag_s_bad_value_is_named_by_argparse(capsys) -> None:
    for argv, words in ((["--observe", "smell"], "argument --observe: cannot observe 'smell'"),
                        (["--reward-contact", "nan"], "argument --reward-contact: expected a number >= 0, got 'nan'"),
                        (["--control", "torque"], "argument --control: invalid choice: 'torque'")):
        with pytest.raises(SystemExit) as exc:
            _train_args(*argv)
        assert exc.value.code == 2 and words in capsys.readouterr().err


def test_a_new_run_and_a_resumed_one_merge_by_one_rule(tmp_path: Path) -> None:
    """Beneath: the resumed run's config.json (none for a new run); then --config; then the flags."""
    (tmp_path / "s.toml").write_text("reward_contact = 1.0\nexploration_steps = 7\n")
    new = config_from_args(_train_args("--config", str(tmp_path / "s.toml"), "--reward-contact", "2"))
    assert new.reward_contact == 2.0 and new.exploration_steps == 7  # the flag over the file
    run = tmp_path / "run"
    run.mkdir()
    TrainConfig(total_steps=100).resolved().write(run / "config.json")
    resumed = config_from_args(_train_args("--config", str(tmp_path / "s.toml"), "--reward-contact", "2",
                                           "--steps", "200"), run)
    assert resumed.reward_contact == 2.0 and resumed.exploration_steps == 7 and resumed.total_steps == 200
    assert config_from_args(_train_args(), run) == TrainConfig.read(run / "config.json")
    with pytest.raises(ValueError, match="its task is '90', not '30-330': leave out --task"):
        config_from_args(_train_args("--task", "30-330"), run)


def test_the_identity_rule_of_resuming_names_each_difference(tmp_path: Path) -> None:
    saved = TrainConfig(total_steps=100).resolved()
    check_resumes(saved, saved.replace(total_steps=500, num_threads=1), tmp_path)  # may grow; machine may differ
    with pytest.raises(ValueError, match=r"control: run has 'position', asked 'velocity'"):
        check_resumes(saved, saved.replace(control="velocity"), tmp_path)


def test_an_old_run_s_config_json_still_reads(tmp_path: Path) -> None:
    """A config.json written before task definitions (eps_deg, reward_rule) resumes as it did."""
    values = TrainConfig().resolved().to_dict()
    del values["task_def"]
    values.update(eps_deg=5.0, reward_rule="goal-first")
    (tmp_path / "config.json").write_text(json.dumps({"config": values}))
    assert config_from_args(_train_args(), tmp_path).task_def == "strict-goal-first"
