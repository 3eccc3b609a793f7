"""The task definitions (twin.task_def) against cases worked by hand from the lab's `reward_function`
(UoA-CARES/gripper_gym b379990, scripts/environments/RotationEnvironment.py; docs/sources.md).

Each lab row was worked from the lab's lines: yaw_before and yaw_after rounded with round();
d = the short way round; d_before <= 10 -> (10, done); delta = d_before - d_after; -5 <= delta <= 5
-> -1, else delta / d_before clipped to [-50, 10]; d_after <= 10 -> reward += 10, done.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from twin.task_def import LAB, STRICT, STRICT_GOAL_FIRST, TASK_DEFINITIONS, get_task_def, legacy_task_def

# (before, after, goal, reward, success, what the row checks)
LAB_CASES = [
    (0.0, 50.0, 100.0, 0.5, False, "progress ratio"),
    (0.0, 3.0, 100.0, -1.0, False, "inside the no-progress band"),
    (0.0, 5.0, 100.0, -1.0, False, "the band is inclusive: delta = 5 earns -1"),
    (0.0, 355.0, 100.0, -1.0, False, "inclusive on the other side: delta = -5"),
    (0.0, 6.0, 100.0, 0.06, False, "just outside the band"),
    (0.0, 5.4, 100.0, -1.0, False, "after rounds to 5: in the band"),
    (0.0, 5.6, 100.0, 0.06, False, "after rounds to 6"),
    (0.0, 4.5, 100.0, -1.0, False, "round() halves to even: 4.5 -> 4"),
    (0.0, 5.5, 100.0, 0.06, False, "5.5 -> 6"),
    (0.4, 6.5, 100.0, 0.06, False, "0.4 -> 0 and 6.5 -> 6 (half to even): delta 6"),
    (80.0, 92.0, 100.0, 10.6, True, "goal step: the ratio 12/20 plus 10"),
    (88.0, 91.0, 100.0, 9.0, True, "goal step inside the band: -1 plus 10"),
    (80.0, 90.0, 100.0, 10.5, True, "d_after = 10 is success (inclusive)"),
    (80.0, 89.6, 100.0, 10.5, True, "89.6 rounds to 90: d_after 10"),
    (80.0, 89.4, 100.0, 0.45, False, "89.4 rounds to 89: d_after 11, no bonus"),
    (95.0, 50.0, 100.0, 10.0, True, "a step that starts within 10 deg earns a flat 10 and ends"),
    (90.0, 200.0, 100.0, 10.0, True, "... whatever the step then did"),
    (300.0, 358.0, 5.0, 58.0 / 65.0 + 10.0, True, "the short way round across 0"),
    (300.0, 359.6, 355.2, 50.4 / 55.2 + 10.0, True, "359.6 rounds to 360, 4.8 from the unrounded goal 355.2"),
    (80.0, 50.0, 100.0, -1.5, False, "away from the goal: negative ratio"),
]


@pytest.mark.parametrize("before, after, goal, want, success, why", LAB_CASES, ids=[c[-1] for c in LAB_CASES])
def test_the_lab_definition_is_the_labs_reward_function(before, after, goal, want, success, why) -> None:
    r, done = LAB.step_reward(before, after, goal)
    assert done is success, why
    assert r == pytest.approx(want, abs=1e-12), why


STRICT_CASES = [  # the project's earlier reward (twin/reward.py before task definitions), by hand
    (0.0, 50.0, 100.0, 0.5, 0.5, False),
    (0.0, 5.0, 100.0, 0.05, 0.05, False),  # |progress| = 5 is not < 5: a ratio, not -1
    (0.0, 4.9, 100.0, -1.0, -1.0, False),
    (0.0, 96.0, 100.0, 10.0, 10.0, True),  # within < 5: the bonus alone
    (0.0, 95.0, 100.0, 0.95, 0.95, False),  # d_after = 5 is not a success
    (98.0, 99.0, 100.0, -1.0, 10.0, True),  # the goal reached by less than 5 deg: -1, or 10 goal-first
    (96.0, 50.0, 100.0, -11.5, -11.5, False),  # starting within 5 deg is no special case
]


@pytest.mark.parametrize("before, after, goal, paper, goal_first, success", STRICT_CASES)
def test_the_strict_definitions_keep_the_earlier_reward(before, after, goal, paper, goal_first, success) -> None:
    assert STRICT.step_reward(before, after, goal) == (pytest.approx(paper), success)
    assert STRICT_GOAL_FIRST.step_reward(before, after, goal) == (pytest.approx(goal_first), success)


def test_the_definitions_differ_where_the_issue_says() -> None:
    assert get_task_def("lab") is LAB and get_task_def(STRICT) is STRICT
    assert LAB.step_rule.step_timeout_s == 5.0 and LAB.step_rule.stall_window_s == 0.0
    assert STRICT.step_rule.step_timeout_s == 2.0 and STRICT.step_rule.stall_window_s == 0.05
    assert LAB.reached(90.0, 100.0) and not STRICT.reached(90.0, 100.0)
    assert STRICT.reached(95.1, 100.0) and not STRICT.reached(95.0, 100.0)
    with pytest.raises(ValueError, match="valid: lab, strict, strict-goal-first"):
        get_task_def("lab2")
    assert legacy_task_def("paper") == "strict" and legacy_task_def("goal-first") == "strict-goal-first"
    with pytest.raises(ValueError, match="bonus_mode"):
        dataclasses.replace(LAB, bonus_mode="double")
    for d in TASK_DEFINITIONS.values():  # a record that round-trips: every field is plain data
        assert d.to_dict()["name"] == d.name and isinstance(d.to_dict()["step_rule"], dict)


def test_no_return_exceeds_the_value_bound() -> None:
    rng = np.random.default_rng(0)
    for d in TASK_DEFINITIONS.values():
        for _ in range(2000):
            goal, a, b = rng.uniform(0, 360, 3)
            r, done = d.step_reward(a, b, goal)
            assert r <= 1.0 + d.goal_bonus and (done or r <= 1.0)


def test_the_definition_reaches_the_episode_and_the_step_rule_the_backend() -> None:
    import twin

    for name, timeout_s in (("lab", 5.0), ("strict", 2.0)):
        env = twin.make_env("90", backend="sim", seed=1, **({} if name == "lab" else {"task_def": name}))
        try:
            assert env.episode.definition.name == name
            assert env.backend.step_rule.step_timeout_s == timeout_s
        finally:
            env.close()
    with pytest.raises(ValueError, match="unknown task definition"):
        twin.make_env("90", task_def="paper")


def test_whole_degree_rotations_on_the_any_angle_task() -> None:
    from twin.tasks import get_task

    rng = np.random.default_rng(0)
    whole = [get_task("30-330").sample_rotation_deg(rng, whole_degrees=True) for _ in range(2000)]
    assert all(float(r).is_integer() for r in whole) and min(whole) == 30 and max(whole) == 329
    assert not all(float(get_task("30-330").sample_rotation_deg(rng)).is_integer() for _ in range(5))


def test_the_flags_choose_a_definition_and_config_json_records_it_whole(tmp_path) -> None:
    import json

    from training.cli import build_parser
    from training.commands import config_from_args
    from training.config import TrainConfig

    parser = build_parser()
    assert config_from_args(parser.parse_args(["train"])).task_def == "lab"  # the default: the lab's
    assert config_from_args(parser.parse_args(["train", "--task-def", "strict"])).task_def == "strict"
    cfg = config_from_args(parser.parse_args(["train", "--reward-rule", "goal-first"]))  # the earlier flag
    assert cfg.task_def == "strict-goal-first"
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--task-def", "lab", "--reward-rule", "paper"])
    cfg.resolved().write(tmp_path / "config.json")
    doc = json.loads((tmp_path / "config.json").read_text())
    assert doc["task_definition"] == STRICT_GOAL_FIRST.to_dict()
    assert doc["task_definition"]["step_rule"]["step_timeout_s"] == 2.0


def test_a_config_from_before_task_definitions_reads_as_the_strict_one(tmp_path) -> None:
    import json

    from training.config import TrainConfig

    old = TrainConfig().to_dict()
    old.pop("task_def")
    for rule, name in (("paper", "strict"), ("goal-first", "strict-goal-first")):
        (tmp_path / "config.json").write_text(json.dumps({"config": {**old, "eps_deg": 5.0, "reward_rule": rule}}))
        assert TrainConfig.read(tmp_path / "config.json").task_def == name
    (tmp_path / "config.json").write_text(json.dumps({"config": {**old, "eps_deg": 3.0, "reward_rule": "paper"}}))
    with pytest.raises(ValueError, match="eps_deg = 3.0 has no task definition"):
        TrainConfig.read(tmp_path / "config.json")
    with pytest.raises(ValueError, match="give only task_def"):
        TrainConfig.from_dict({"reward_rule": "paper", "task_def": "lab"})
