"""The committed model is what the generator writes from the parameter file, and the printed
valve is the simulated one."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the first mujoco import

from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh

from models import MODELS_DIR, PARAMS_TOML
from twin.modelgen import meshes, valve_stl_bytes
from twin.modelgen.export import generate, stale
from twin.modelgen.params import STATUSES, GripperParams, ParamError


@pytest.fixture(scope="module")
def params() -> GripperParams:
    return GripperParams.load()


@pytest.fixture(scope="module")
def generated():
    return generate()


def test_committed_files_equal_generator_output(generated) -> None:
    assert {"scene.xml", "gripper.xml", "assets/valve.obj", "assets/fingertip.obj", "assets/valve.stl"} <= set(
        generated.files
    )
    diff = stale(generated)
    assert not diff, f"models/ is stale for {diff}: run `python -m twin.modelgen` and commit the result"


def test_generator_is_deterministic(generated) -> None:
    again = generate()
    assert again.files == generated.files


def test_every_parameter_is_marked_and_sourced(params: GripperParams) -> None:
    n = 0
    for section in params.entries.values():
        for p in section.values():
            assert p.status in STATUSES
            assert p.source.strip()
            n += 1
    assert n > 40
    # The datasheet numbers the physics rests on are marked measured.
    assert params.entries["xl320"]["stall_torque"].status == "measured"
    assert params["xl320"]["stall_torque"] == pytest.approx(0.39)
    assert params["xl320"]["no_load_speed"] == pytest.approx(114 * 2 * np.pi / 60)
    assert params["xl330"]["stall_torque"] == pytest.approx(0.215)


def test_joint_limits_are_not_in_the_parameter_file() -> None:
    text = PARAMS_TOML.read_text()
    for word in ("range", "limit", "home"):
        assert not any(line.split("=")[0].strip().endswith(word) for line in text.splitlines() if "=" in line)


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ('x = { value = 1, unit = "mm", status = "guessed", source = "s" }', "status"),
        ('x = { value = 1, unit = "furlong", status = "estimated", source = "s" }', "unknown unit"),
        ('x = { value = 1, unit = "mm", status = "estimated" }', "lacks source"),
        ('x = { value = "1", unit = "mm", status = "estimated", source = "s" }', "finite number"),
        ("x = 3", "must be a table"),
    ],
)
def test_bad_parameter_entries_are_named(tmp_path: Path, entry: str, message: str) -> None:
    path = tmp_path / "p.toml"
    path.write_text(f"[finger]\n{entry}\n")
    with pytest.raises(ParamError, match=message):
        GripperParams.load(path)


def test_missing_parameter_names_the_fix(tmp_path: Path) -> None:
    path = tmp_path / "p.toml"
    path.write_text('[finger]\nx = { value = 1, unit = "mm", status = "estimated", source = "s" }\n')
    p = GripperParams.load(path)
    assert p["finger"]["x"] == pytest.approx(1e-3)
    with pytest.raises(ParamError, match="mount_radius"):
        p["finger"]["mount_radius"]


def test_a_different_print_changes_the_model(tmp_path: Path, generated) -> None:
    """A lab edits one number in the parameter file: the valve mesh and XML follow."""
    text = PARAMS_TOML.read_text().replace(
        'prong_reach = { value = 45,', 'prong_reach = { value = 50,'
    )
    assert "value = 50," in text
    path = tmp_path / "p.toml"
    path.write_text(text)
    other = generate(GripperParams.load(path))
    assert other.files["assets/valve.obj"] != generated.files["assets/valve.obj"]
    assert b'fromto="0 0 0 0.044 0 0"' in other.files["gripper.xml"]


def test_valve_stl_is_the_simulated_valve_in_mm(params: GripperParams) -> None:
    stl = trimesh.load(trimesh.util.wrap_as_stream(valve_stl_bytes(params)), file_type="stl")
    obj = trimesh.load(MODELS_DIR / "assets" / "valve.obj", process=False)
    assert stl.is_watertight
    assert stl.volume == pytest.approx(obj.volume * 1e9, rel=1e-4)
    assert np.allclose(stl.bounds, obj.bounds * 1000.0, atol=1e-3)
    assert stl.bounds[1][0] == pytest.approx(1000 * params["valve"]["prong_reach"], abs=0.01)
    assert (MODELS_DIR / "assets" / "valve.stl").read_bytes() == valve_stl_bytes(params)


def test_valve_inertia_matches_mujoco_reading_the_obj(params: GripperParams) -> None:
    """The explicit inertial comes from the mesh; MuJoCo computing it from the OBJ agrees
    (the reason meshes are stored as OBJ, not STL)."""
    rho = params["material"]["pla_density"] * params["material"]["print_fill_fraction"]
    xml = f"""<mujoco><compiler meshdir="{MODELS_DIR / 'assets'}"/>
      <asset><mesh name="v" file="valve.obj" inertia="exact"/></asset>
      <worldbody><body name="b"><freejoint/><geom type="mesh" mesh="v" density="{rho}"/></body></worldbody></mujoco>"""
    m_obj = mujoco.MjModel.from_xml_string(xml)
    m_scene = mujoco.MjModel.from_xml_path(str(MODELS_DIR / "scene.xml"))
    valve = m_scene.body("valve").id
    assert m_obj.body_mass[1] == pytest.approx(m_scene.body_mass[valve], rel=1e-6)
    assert np.sort(m_obj.body_inertia[1]) == pytest.approx(np.sort(m_scene.body_inertia[valve]), rel=1e-5)
    mp = meshes.MassProps.of(meshes.valve_mesh(params), density=rho)
    assert mp.mass == pytest.approx(m_scene.body_mass[valve], rel=1e-6)


def test_meshes_are_watertight_and_match_their_primitives(params: GripperParams) -> None:
    v, f = params["valve"], params["finger"]
    valve = meshes.valve_mesh(params)
    tip = meshes.fingertip_mesh(params)
    assert valve.is_watertight and tip.is_watertight
    # The collision capsules and hub lie inside the visual valve's outline.
    assert valve.bounds[1][2] == pytest.approx(v["hub_height"] / 2)
    assert np.max(np.abs(valve.bounds[:, :2])) == pytest.approx(v["prong_reach"])
    # Half sphere below, neck above.
    assert tip.bounds[0][2] == pytest.approx(-f["fingertip_radius"], rel=1e-3)
    assert tip.bounds[1][2] == pytest.approx(f["fingertip_neck"])
    half_sphere = 2 / 3 * np.pi * f["fingertip_radius"] ** 3
    neck = np.pi * f["fingertip_radius"] ** 2 * f["fingertip_neck"]
    assert tip.volume == pytest.approx(half_sphere + neck, rel=0.02)
