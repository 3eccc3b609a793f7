"""Domain randomisation: per seeded episode, parameters from ranges, reading noise, action latency."""

import json

import numpy as np
import pytest

import twin
from twin.modelgen.params import ParamError
from twin.sim.backend import SimBackend
from twin.sim.overlay import ParamOverlay
from twin.sim.physics import VALVE_INDEX
from twin.sim.randomize import DEFAULT_RANDOMIZE_TOML, Randomization

TARGET = np.array([10.0, -40.0, 40.0, -10.0, -40.0, 40.0, 5.0, -40.0, 40.0])
FRICTION = {"ranges": {"valve.frictionloss": {"scale": [0.5, 2.0], "distribution": "log-uniform"}}}


def valve_friction(be):
    return float(be.sim.model.dof_frictionloss[VALVE_INDEX])


def test_a_seed_draws_the_same_twin_and_other_seeds_draw_others():
    be = SimBackend(randomize=FRICTION)
    drawn = []
    for seed in (1, 2, 3, 1):
        be.seed(seed)
        drawn.append(valve_friction(be))
        be.move_joints(TARGET)
    assert drawn[0] == drawn[3] and len(set(drawn[:3])) == 3
    assert all(0.003 <= f <= 0.012 for f in drawn)  # x0.5 .. x2 of the nominal 0.006 N m
    # the same seed, the same trajectory, whatever ran before
    be.seed(7)
    a = be.move_joints(TARGET), be.read_joints_deg()
    be.seed(8), be.move_joints(TARGET * 0.5)
    be.seed(7)
    b = be.move_joints(TARGET), be.read_joints_deg()
    assert a[0] == b[0] and np.array_equal(a[1], b[1])
    be.close()


def test_ranges_are_drawn_around_the_runs_overlay():
    base = {"valve": {"frictionloss": {"value": 0.015, "unit": "N m"}}}
    be = SimBackend(params=base, randomize={"ranges": {"valve.frictionloss": {"scale": [1.0, 1.0]},
                                                       "finger.plate_height_above_prongs": {"offset": [2, 2], "unit": "mm"}}})
    be.seed(5)
    assert valve_friction(be) == pytest.approx(0.015)
    assert be.draw.params["finger"]["plate_height_above_prongs"]["value"] == pytest.approx(146.0)
    be.close()


def test_reading_noise_and_action_latency():
    quiet = SimBackend()
    noisy = SimBackend(randomize={"observation": {"joint_noise_step": 1, "valve_noise_step": 2}})
    noisy.seed(3), quiet.seed(3)
    diffs = np.array([noisy.io.read_joint_steps() - quiet.io.read_joint_steps() for _ in range(50)])
    assert np.abs(diffs).max() == 1 and (diffs != 0).mean() > 0.3  # +-1 step, most readings off
    late = SimBackend(randomize={"action": {"latency_polls": [1]}})
    late.seed(3)
    goal = np.asarray(late.rig.home_step) + 40
    for be in (late, quiet):
        be.io.write_goal_steps(goal)
        be.io.wait_s(be.rig.poll_interval_s)
    assert late.sim.firmware.setpoint[0] == pytest.approx(late.sim._home_rad[0])  # not yet moving: one poll late
    assert quiet.sim.firmware.setpoint[0] != pytest.approx(quiet.sim._home_rad[0])
    late.io.wait_s(late.rig.poll_interval_s)
    assert late.sim.firmware.setpoint[0] != pytest.approx(late.sim._home_rad[0])  # now it is
    for be in (quiet, noisy, late):
        be.close()


def test_the_default_file_loads_with_a_reason_for_every_range():
    r = Randomization.load("default")
    assert DEFAULT_RANDOMIZE_TOML.is_file() and len(r.ranges) >= 6 and all(x.reason for x in r.ranges)
    assert r.latency_polls == (0, 1) and r.joint_noise_step == 1
    assert Randomization.load(r.to_dict()).to_dict() == r.to_dict()  # what config.json keeps reads back
    draw = r.draw(np.random.default_rng(0), ParamOverlay())
    ParamOverlay.load(draw.params)  # every draw is a valid overlay


@pytest.mark.parametrize("table, message", [
    ({"ranges": {"finger.base_to_middle": {"scale": [0.9, 1.1]}}}, "cannot randomise"),
    ({"ranges": {"valve.damping": {"scale": [0.9, 1.1], "range": [0.001, 0.002]}}}, "exactly one of"),
    ({"ranges": {"valve.damping": {"scale": [2, 1]}}}, "lo > hi"),
    ({"ranges": {"valve.damping": {"range": [0, 0.01], "unit": "N m s/rad", "distribution": "log-uniform"}}}, "lo > 0"),
    ({"ranges": {"valve.frictionloss": {"range": [1, 2], "unit": "mm"}}}, "not a unit of torque"),
    ({"ranges": {"valve.frictionloss": {"range": [0.1, 2.0], "unit": "N m"}}}, "leaves what a build can have"),
    ({"ranges": {"valve.damping": {"scale": [0.9, 1.1], "distribution": "normal"}}}, "distribution"),
    ({"noise": {}}, "unknown table"),
    ({"action": {"latency_polls": [0.5]}}, "whole number"),
])
def test_bad_randomisations_are_named(table, message):
    with pytest.raises(ParamError, match=message):
        Randomization.load(table)


@pytest.mark.heavy
def test_train_with_randomize_records_its_ranges_and_the_rig_refuses_it(tmp_path, capsys):
    from training.cli import main

    with pytest.raises(ValueError, match="train on the sim backend with --randomize"):
        twin.make_env("90", backend="real", port="/dev/null", randomize="default")
    cfg = tmp_path / "small.toml"
    cfg.write_text("total_steps = 12\nexploration_steps = 12\nmax_episode_steps = 6\nfinal_test_steps = 0\npaper_test_steps = 0\n"
                   "hidden_sizes = [8, 8]\n")
    code = main(["train", "--randomize", "default", "--config", str(cfg), "--run-dir", str(tmp_path / "run"),
                 "--no-progress"])
    assert code == 0
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["config"]["randomize"]
    assert saved == Randomization.load("default").to_dict()
    code = main(["train", "--backend", "real", "--randomize", "default", "--run-dir", str(tmp_path / "r2")])
    assert code == 2 and "does not simulate" in capsys.readouterr().err
