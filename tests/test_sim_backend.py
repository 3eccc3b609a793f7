"""SimBackend: the rig's step semantics, homing and valve resets over the MuJoCo twin."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the first mujoco import

import argparse
from pathlib import Path

import numpy as np
import pytest

from models import MODELS_DIR
from twin import commands
from twin.backend import BackendFault, make_backend
from twin.rig import RigConfig
from twin.sim.backend import SimBackend
from twin.units import angular_distance_deg, xl320_deg_to_step


@pytest.fixture(scope="module")
def shared_backend() -> SimBackend:
    return SimBackend()


@pytest.fixture()
def backend(shared_backend: SimBackend) -> SimBackend:
    shared_backend.reset_state()
    return shared_backend


def test_make_backend_by_name() -> None:
    be = make_backend("sim")
    assert isinstance(be, SimBackend)
    with pytest.raises(ValueError, match="unknown sim backend option"):
        SimBackend(frobnicate=1)


def test_readings_are_at_servo_resolution(backend: SimBackend) -> None:
    joints = backend.read_joints_deg()
    np.testing.assert_allclose(joints * 3.41 + 511.5, np.rint(joints * 3.41 + 511.5), atol=1e-9)
    np.testing.assert_array_equal(np.rint(joints * 3.41 + 511.5), backend.rig.home_step)
    valve = backend.read_valve_deg()
    assert valve * 4096 / 360 == pytest.approx(round(valve * 4096 / 360), abs=1e-9)


def test_move_joints_converges_within_tolerance(backend: SimBackend) -> None:
    target = backend.rig.home_deg.copy()
    target[[0, 3, 6]] = [30.0, -40.0, 20.0]
    target[[1, 4, 7]] = -40.0
    report = backend.move_joints(target)
    assert report.converged and report.fault is None
    assert 0.1 < report.duration_s < backend.step_rule.step_timeout_s
    steps = xl320_deg_to_step(backend.read_joints_deg())
    assert np.all(np.abs(steps - np.asarray(report.goal_step)) <= backend.rig.goal_tolerance_step)
    assert backend.sim.time_s == pytest.approx(report.duration_s, abs=0.02)


def test_targets_are_clamped_to_the_limits(backend: SimBackend) -> None:
    report = backend.move_joints(np.full(9, 1000.0))
    np.testing.assert_array_equal(report.goal_step, backend.rig.joint_max_step)
    with pytest.raises(ValueError, match="finite"):
        backend.move_joints([np.nan] * 9)


def test_a_blocked_move_reports_and_ends_at_the_timeout_or_at_rest(backend: SimBackend) -> None:
    """Finger 1 swung into the base plate cannot reach its goal: the step ends unconverged at
    the step rule's timeout, or earlier once nothing moves any more."""
    target = backend.rig.home_deg.copy()
    target[0] = backend.rig.joint_max_deg[0]  # 113 deg sideways: the finger meets the plate
    target[1] = backend.rig.joint_max_deg[1]
    target[2] = 0.0
    report = backend.move_joints(target)
    assert not report.converged
    assert report.duration_s <= backend.step_rule.step_timeout_s + backend.rig.poll_interval_s + 1e-9
    if report.duration_s < backend.step_rule.step_timeout_s:
        # Ended early (at rest or stalled): waiting the rest of the timeout would change nothing.
        before = backend.sim.joint_steps()
        backend.sim.advance(backend.step_rule.step_timeout_s - report.duration_s)
        assert np.abs(backend.sim.joint_steps() - before).max() <= 2


def test_random_moves_raise_no_simulator_warning(backend: SimBackend) -> None:
    rng = np.random.default_rng(3)
    converged = 0
    for _ in range(8):
        converged += backend.move_joints(rng.uniform(backend.rig.joint_min_deg, backend.rig.joint_max_deg)).converged
    assert converged >= 3
    assert [w.number for w in backend.sim.data.warning] == [0] * len(backend.sim.data.warning)


@pytest.mark.parametrize("angle_deg", [0.0, 90.0, 180.0, 270.0, 359.5, 0.3, 725.0, -30.0])
def test_reset_valve_to_start_angles(backend: SimBackend, angle_deg: float) -> None:
    backend.home()
    reading = backend.reset_valve(angle_deg)
    assert 0.0 <= reading < 360.0
    assert angular_distance_deg(reading, angle_deg % 360.0) <= backend.rig.valve_reset_tolerance_deg
    assert not backend.sim.torque_enabled(backend.sim.VALVE_INDEX)  # released for the fingers
    assert backend.read_valve_deg() == reading


def test_reset_valve_in_sequence_including_the_wrap(backend: SimBackend) -> None:
    backend.home()
    for angle in (350.0, 10.0, 355.0, 5.0, 180.0, 0.0):
        reading = backend.reset_valve(angle)
        assert angular_distance_deg(reading, angle) <= backend.rig.valve_reset_tolerance_deg


def test_home_clears_a_finger_between_the_prongs_so_the_reset_works(backend: SimBackend) -> None:
    backend.home()
    backend.reset_valve(45.0)
    target = backend.rig.home_deg.copy()
    target[1:3] = [-18.0, 60.0]  # finger 1's fingertip down between two prongs
    backend.move_joints(target)
    target[0] = 10.0
    backend.move_joints(target)
    report = backend.home()
    assert report.converged
    np.testing.assert_array_less(np.abs(xl320_deg_to_step(backend.read_joints_deg()) - backend.rig.home_step),
                                 backend.rig.goal_tolerance_step + 1)
    for angle in (100.0, 300.0):
        reading = backend.reset_valve(angle)
        assert angular_distance_deg(reading, angle) <= backend.rig.valve_reset_tolerance_deg


def test_a_valve_that_cannot_reach_its_start_angle_is_a_fault(backend: SimBackend) -> None:
    """A jammed valve (here: friction above the XL330's stall torque) fails the reset check. (A
    torque-limited finger in the way does not jam it: the XL330 pushes the finger aside.)"""
    backend.home()
    backend.reset_valve(45.0)
    model = backend.sim.model
    dof = model.jnt_dofadr[model.joint("valve").id]
    friction = model.dof_frictionloss[dof]
    model.dof_frictionloss[dof] = 0.3  # N m, above the XL330's 0.215 N m stall torque
    try:
        with pytest.raises(BackendFault, match="cannot turn the valve against its parameters"):
            backend.reset_valve(200.0)
    finally:
        model.dof_frictionloss[dof] = friction
    assert angular_distance_deg(backend.read_valve_deg(), 45.0) < 20.0  # jammed (soft friction creeps a little)
    assert not backend.sim.torque_enabled(backend.sim.VALVE_INDEX)  # released even on a fault


def _episode_like_calls(be: SimBackend, seed: int) -> list[tuple]:
    rng = np.random.default_rng(seed)
    out = []
    for start in (30.0, 250.0):
        be.home()
        out.append(("reset", be.reset_valve(start), be.sim.time_s))
        for _ in range(4):
            r = be.move_joints(rng.uniform(be.rig.joint_min_deg, be.rig.joint_max_deg))
            out.append((r, tuple(be.read_joints_deg()), be.read_valve_deg(), be.sim.time_s))
    return out


def test_same_calls_give_identical_readings() -> None:
    a, b = SimBackend(), SimBackend()
    a.seed(10)
    b.seed(10)
    assert _episode_like_calls(a, 7) == _episode_like_calls(b, 7)


def test_reset_state_repeats_a_trajectory(backend: SimBackend) -> None:
    first = _episode_like_calls(backend, 11)
    backend.reset_state()
    assert _episode_like_calls(backend, 11) == first


def test_seeding_restarts_the_twin(backend: SimBackend) -> None:
    backend.seed(5)
    first = _episode_like_calls(backend, 12)
    backend.seed(None)  # no seed: the state is left alone
    assert backend.sim.time_s > 0
    backend.seed(5)
    assert backend.sim.time_s == 0.0
    assert _episode_like_calls(backend, 12) == first


def test_custom_rig_limits_reach_the_simulation() -> None:
    rig = RigConfig(joint_max_step=(700,) + RigConfig().joint_max_step[1:])
    be = SimBackend(rig=rig)
    report = be.move_joints(np.r_[100.0, rig.home_deg[1:]])
    assert report.goal_step[0] == 700
    assert abs(xl320_deg_to_step(be.read_joints_deg())[0] - 700) <= rig.goal_tolerance_step


# --- commands ----------------------------------------------------------------------------------------
def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    commands.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.handler(args)


def test_export_valve_stl_writes_the_committed_print_file(tmp_path: Path) -> None:
    out = tmp_path / "valve.stl"
    assert _run(["export-valve-stl", str(out)]) == 0
    assert out.read_bytes() == (MODELS_DIR / "assets" / "valve.stl").read_bytes()
    with pytest.raises(ValueError, match=r"\.stl"):
        _run(["export-valve-stl", str(tmp_path / "valve.obj")])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        _run(["export-valve-stl", str(tmp_path / "missing" / "valve.stl")])


def test_render_writes_a_png(tmp_path: Path) -> None:
    out = tmp_path / "rig.png"
    try:
        assert _run(["render", "--out", str(out), "--width", "160", "--height", "120"]) == 0
    except Exception as exc:  # pragma: no cover - depends on the machine's OpenGL
        if "OpenGL" in str(exc) or "EGL" in str(exc) or "gl" in type(exc).__name__.lower():
            pytest.skip(f"no OpenGL context for rendering: {exc}")
        raise
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    img = matplotlib.image.imread(out)
    assert img.shape[:2] == (120, 160) and img[..., :3].std() > 0.05
    with pytest.raises(ValueError, match="--width"):
        _run(["render", "--out", str(out), "--width", "0"])
