"""Parameter overlays: a partial models/gripper_params.toml applied to the loaded model in memory."""

import dataclasses
import json

import mujoco
import numpy as np
import pytest

import twin
from models import SCENE_XML
from twin.modelgen import generate
from twin.modelgen.params import GripperParams, ParamError
from twin.sim.overlay import RUNTIME_KEYS, ParamOverlay
from twin.sim.physics import VALVE_INDEX, ServoSim
from twin.units import xl320_torque_raw_to_fraction


def entry(value, unit):
    return {"value": value, "unit": unit}


def nominal_with(**changes):
    """GripperParams with some entries changed: "section__name" = value (in the file's unit)."""
    p = GripperParams.load()
    entries = {s: dict(e) for s, e in p.entries.items()}
    for key, value in changes.items():
        section, name = key.split("__")
        entries[section][name] = dataclasses.replace(entries[section][name], value=float(value))
    return GripperParams(entries, p.path)


def regenerated_model(tmp_path, params):
    """The model the generator writes for `params` (as a lab editing the file would get it)."""
    for rel, data in generate(params).files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    return mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml"))


def test_overlaid_gains_equal_those_of_a_regenerated_model(tmp_path):
    overlay = ParamOverlay.load({"xl320": {"kp": entry(3.5, "N m/rad"), "armature": entry(2e-3, "kg m^2"),
                                           "dampratio": entry(0.7, "1")},
                                 "xl330": {"kp": entry(1.6, "N m/rad")}})
    m = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    overlay.apply(m)
    ref = regenerated_model(tmp_path, nominal_with(xl320__kp=3.5, xl320__armature=2e-3, xl320__dampratio=0.7,
                                                   xl330__kp=1.6))
    np.testing.assert_allclose(m.actuator_gainprm[:10, 0], ref.actuator_gainprm[:10, 0], rtol=1e-12)
    np.testing.assert_allclose(m.actuator_biasprm[:10, :3], ref.actuator_biasprm[:10, :3], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(m.dof_armature, ref.dof_armature, rtol=1e-12)


def test_every_runtime_entry_reaches_the_model(tmp_path):
    nominal = ServoSim().model
    changes = {
        "xl320.stall_torque": (entry(0.312, "N m"),  # at the rig's torque limit register (200 of 1023)
                               lambda m: m.actuator_forcerange[0, 1] == pytest.approx(0.312 * xl320_torque_raw_to_fraction(200))),
        "xl320.no_load_speed": (entry(90, "rpm"), lambda m: m.dof_damping[0] == pytest.approx(0.002 + 0.39 / (90 * np.pi / 30))),
        "xl320.damping_passive": (entry(0.01, "N m s/rad"), lambda m: m.dof_damping[3] == pytest.approx(0.01 + 0.39 / (114 * np.pi / 30))),
        "xl320.frictionloss": (entry(0.02, "N m"), lambda m: (m.dof_frictionloss[:9] == 0.02).all()),
        "valve.frictionloss": (entry(0.015, "N m"), lambda m: m.dof_frictionloss[9] == 0.015),
        "valve.damping": (entry(0.004, "N m s/rad"), lambda m: m.dof_damping[9] == pytest.approx(0.004)),
        "material.friction_sliding": (entry(0.8, "1"), lambda m: m.geom(m.geom("finger1_fingertip").id).friction[0] == 0.8
                                      and m.geom("valve_prong2").friction[0] == 0.8 and m.geom("floor").friction[0] == 1.0),
        "finger.plate_height_above_prongs": (entry(149, "mm"), lambda m: m.body("base_plate").pos[2]
                                             == pytest.approx(nominal.body("base_plate").pos[2] + 0.005)),
    }
    for key, (value, check) in changes.items():
        section, name = key.split(".")
        sim = ServoSim(params={section: {name: value}})
        assert check(sim.model), key
        sim.close()
    assert set(RUNTIME_KEYS) >= set(changes)


def test_a_stiffer_valve_is_harder_to_turn():
    def turned_deg(params):
        sim = ServoSim(params=params)
        dof = sim.model.jnt_dofadr[sim.model.joint("valve").id]
        sim.data.qfrc_applied[dof] = 0.012  # N m on the valve, torque off
        start = sim.valve_angle_rad()
        sim.advance(0.5)
        sim.close()
        return np.degrees(sim.valve_angle_rad() - start)

    assert turned_deg(None) > 20.0  # nominal friction 0.006 N m: it spins
    assert abs(turned_deg({"valve": {"frictionloss": entry(0.024, "N m")}})) < 0.5  # x4: it holds


def test_reading_delay_makes_the_readings_lag():
    sim = ServoSim(params={"bus": {"reading_delay": entry(50, "ms")}})
    now = ServoSim()
    for s in (sim, now):
        s.set_goal_steps(np.array([700, 250, 750, 512, 250, 750, 512, 250, 750]))
        s.advance(0.05)
    assert sim.joint_steps()[0] == 512 < now.joint_steps()[0]  # 50 ms late: still where it started
    sim.advance(0.05)
    assert sim.joint_steps()[0] == pytest.approx(now.joint_steps()[0], abs=1)  # now it shows that moment
    sim.close(), now.close()


@pytest.mark.parametrize("table, message", [
    ({"valve": {"frictionlos": entry(0.01, "N m")}}, "no such entry"),
    ({"nonsense": {"x": entry(1, "1")}}, "no such entry"),
    ({"finger": {"base_to_middle": entry(42, "mm")}}, "geometry.*python -m twin.modelgen"),
    ({"valve": {"frictionloss": entry(0.01, "mm")}}, "not a unit of torque"),
    ({"valve": {"frictionloss": entry(5, "N m")}}, "outside what a build can have"),
    ({"valve": {"frictionloss": 0.01}}, "must be a table"),
    ({"valve": {"frictionloss": entry("much", "N m")}}, "finite number"),
])
def test_bad_overlays_name_the_entry_and_the_fix(table, message):
    with pytest.raises(ParamError, match=message):
        ParamOverlay.load(table)


def test_overlay_round_trips_through_toml(tmp_path):
    overlay = ParamOverlay.load({"valve": {"frictionloss": entry(0.015, "N m")}, "xl320": {"stall_torque": entry(0.31, "N m")}})
    path = tmp_path / "o.toml"
    path.write_text(overlay.to_toml())
    again = ParamOverlay.load(path)
    assert again.to_dict() == overlay.to_dict()


def test_make_env_train_and_the_virtual_rig_take_an_overlay(tmp_path, capsys):
    from hardware.virtual.rig import VirtualRig, make_world
    from training.cli import main

    table = {"valve": {"frictionloss": entry(0.015, "N m")}}
    env = twin.make_env("90", backend="sim", seed=1, params=table)
    assert env.backend.sim.model.dof_frictionloss[VALVE_INDEX] == 0.015
    env.close()
    with pytest.raises(ValueError, match="virtual-rig --params"):
        twin.make_env("90", backend="real", port="/dev/null", params=table)
    with VirtualRig(world=make_world("mujoco", params=table)) as rig:
        assert rig.world.model.dof_frictionloss[VALVE_INDEX] == 0.015
    # train --params: the overlay in force goes into config.json; with the real backend it is an error
    overlay = tmp_path / "rig.toml"
    overlay.write_text(ParamOverlay.load(table).to_toml())
    cfg = tmp_path / "small.toml"
    cfg.write_text("total_steps = 12\nexploration_steps = 12\nmax_episode_steps = 6\nfinal_test_steps = 0\npaper_test_steps = 0\n"
                   "hidden_sizes = [8, 8]\noverlap_env = false\n")
    code = main(["train", "--params", str(overlay), "--config", str(cfg), "--run-dir", str(tmp_path / "run"),
                 "--no-progress"])
    assert code == 0
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["config"]["params"]
    assert saved == {"valve": {"frictionloss": {"value": 0.015, "unit": "N m"}}}
    code = main(["train", "--backend", "real", "--params", str(overlay), "--run-dir", str(tmp_path / "r2")])
    assert code == 2 and "does not simulate" in capsys.readouterr().err
