"""The rig's camera (issue 43): the twin's camera has the lab's intrinsics and marker, the valve read
from it the lab's way on both backends, a missing marker and a silent camera handled."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the first mujoco import

import math
import time

import numpy as np
import pytest
import torch

import twin
from hardware.camera import CameraClient, FrameServer, RigCamera, VideoCamera, call_with_timeout
from hardware.fault_log import read_fault_log
from hardware.operator import NoOperator
from hardware.virtual.rig import VirtualRig
from twin.camera import (CameraFault, CameraIntrinsics, CameraValveSensor, Frame, MarkerDetector, MarkerNotFound,
                         rotation_to_euler)
from twin.modelgen.params import GripperParams
from twin.sim.camera import SimCamera
from twin.sim.model import RIG_CAMERA
from twin.sim.physics import ServoSim
from twin.units import angular_distance_deg

FAST = dict(reboot_interval_s=0.01, boot_grace_s=0.01, boot_timeout_s=1.0, operator=NoOperator())
DARK = {"lighting": {"room": {"value": 0.0, "unit": "1"}, "ambient": {"value": 0.0, "unit": "1"},
                     "led_intensity": {"value": 0.01, "unit": "1"}}}


@pytest.fixture(scope="module")
def sim() -> ServoSim:
    s = ServoSim()
    yield s
    s.close()


def _true_deg(sim: ServoSim) -> float:
    return float(np.rad2deg(sim.valve_angle_rad()) % 360.0)


def test_the_rig_camera_has_the_labs_intrinsics(sim: ServoSim) -> None:
    """The model's camera projects as OpenCV's camera matrix of the lab's calibration says: the
    marker's four corners, found sub-pixel in the pinhole picture, land within 0.5 px of where
    K puts them."""
    import cv2

    intr = CameraIntrinsics.from_params()
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy) == (640, 480, 1587.28208, 1589.26253,
                                                                             319.967174, 240.462609)
    assert intr.distortion == (-0.752486472, 78.8262487, 0.0036954655, 0.00104285237, -1412.18345)
    m = sim.model
    cam = m.camera(RIG_CAMERA).id
    assert tuple(m.cam_resolution[cam]) == (640, 480)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    camera = SimCamera(lambda: sim)
    half = GripperParams.load()["marker"]["size"] / 2
    for angle in (0.0, 41.0, 200.0):
        sim.reset(valve_angle_rad=math.radians(angle))
        corners, ids, _ = detector.detectMarkers(camera.pinhole())
        assert ids is not None and ids.ravel().tolist() == [4]  # the lab's object_marker_id, not mirrored
        g = m.geom("valve_marker").id
        rot, centre = sim.data.geom_xmat[g].reshape(3, 3), sim.data.geom_xpos[g] + sim.data.geom_xmat[g].reshape(3, 3)[:, 2] * m.geom_size[g, 2]
        pos, cam_rot = sim.data.cam_xpos[cam], sim.data.cam_xmat[cam].reshape(3, 3)
        expected = []
        for x, y in ((-half, half), (half, half), (half, -half), (-half, -half)):  # ArUco's corner order
            rel = cam_rot.T @ (centre + rot @ [x, y, 0.0] - pos)  # MuJoCo camera: y up, looking along -z
            uvw = intr.matrix @ [rel[0], -rel[1], -rel[2]]
            expected.append(uvw[:2] / uvw[2])
        np.testing.assert_allclose(corners[0][0], expected, atol=0.5)


def test_the_labs_euler_angles_and_the_yaw_to_valve_calibration() -> None:
    """cares_lib's rotation_to_euler on a rotation about z; a camera looking down sees the valve's
    counter-clockwise turn as a clockwise yaw."""
    import cv2

    r, _ = cv2.Rodrigues(np.array([0.0, 0.0, math.radians(30.0)]))
    assert [round(math.degrees(a), 6) for a in rotation_to_euler(r)] == [0.0, 0.0, 30.0]
    sensor = CameraValveSensor(source=None, detector=None, marker_id=4, offset_deg=0.0)  # type: ignore[arg-type]
    assert sensor.valve_deg_from_yaw(330.0) == 30.0 and sensor.valve_deg_from_yaw(0.0) == 0.0


def test_the_camera_reads_the_valve_angle_of_the_twin(sim: ServoSim) -> None:
    camera = SimCamera(lambda: sim)
    camera.seed(0)
    sensor = CameraValveSensor.for_source(camera)
    errors = []
    for angle in np.linspace(3.0, 357.0, 9):
        sim.reset(valve_angle_rad=math.radians(angle))
        frame = camera.read_frame()
        assert frame.image.shape == (480, 640, 3) and frame.image.dtype == np.uint8
        assert frame.t_s == sim.time_s
        errors.append(float(angular_distance_deg(sensor.read_valve_deg(), _true_deg(sim))))
    assert max(errors) < 1.5, errors  # benchmarks/camera_accuracy.py: median ~0.2 deg


def test_rig_frames_skip_multisampling_and_leave_the_models_setting_alone(sim: ServoSim) -> None:
    # The rig camera's context is made with offsamples 0 (twin.sim.camera: ~2.5x cheaper in software,
    # the same readings); other pictures (videos) keep the model's multisampling.
    samples = sim.model.vis.quality.offsamples
    assert samples > 0
    sim.reset(valve_angle_rad=math.radians(20.0))
    plain = SimCamera(lambda: sim).pinhole()
    assert sim.model.vis.quality.offsamples == samples
    w, h = plain.shape[1], plain.shape[0]
    smooth = sim.camera.render(sim.data, w, h, RIG_CAMERA, reflection=False)
    again = sim.camera.render(sim.data, w, h, RIG_CAMERA, reflection=False, multisample=False)
    edges = (plain != smooth).any(axis=-1).mean()
    assert 0.001 < edges < 0.2, edges  # anti-aliased edges only, the picture otherwise the same
    assert np.array_equal(again, plain)


def test_no_marker_is_a_typed_reading_failure(sim: ServoSim) -> None:
    dark = ServoSim(params=DARK)
    try:
        camera = SimCamera(lambda: dark)
        with pytest.raises(MarkerNotFound, match="id 4.*5 frames"):
            CameraValveSensor.for_source(camera).read_valve_deg()
    finally:
        dark.close()


def test_lighting_is_a_runtime_entry_and_joins_the_randomisation() -> None:
    from twin.sim.randomize import Randomization
    from twin.sim.overlay import ParamOverlay

    dim = ServoSim(params={"lighting": {"led_intensity": {"value": 0.2, "unit": "1"},
                                        "led_tilt": {"value": 90.0 - 60.0, "unit": "deg"},
                                        "room": {"value": 0.5, "unit": "1"}, "ambient": {"value": 0.1, "unit": "1"}}})
    try:
        m = dim.model
        np.testing.assert_allclose(m.light_diffuse[m.light("led_ring").id], 0.2)
        np.testing.assert_allclose(m.light_dir[m.light("led_ring").id], [0.5, 0.0, -math.sqrt(3) / 2], atol=1e-9)
        np.testing.assert_allclose(m.light_diffuse[m.light("ceiling_light").id], 0.35)
        np.testing.assert_allclose(m.vis.headlight.ambient, 0.1)
        np.testing.assert_allclose(m.vis.headlight.diffuse, 0.3)
    finally:
        dim.close()
    rand = Randomization.load("default")
    drawn = {r.key for r in rand.ranges}
    assert {"lighting.led_intensity", "lighting.led_tilt", "lighting.ambient", "camera.noise_std"} <= drawn
    table = rand.draw(np.random.default_rng(1), ParamOverlay()).params
    assert "led_intensity" in table["lighting"] and "noise_std" in table["camera"]


def test_valve_sensor_camera_on_the_sim_backend() -> None:
    env = twin.make_env("90", seed=5, valve_sensor="camera", max_episode_steps=3)
    try:
        assert env.steps_may_fault  # a frame may miss the marker
        td = env.reset()
        sim = env.backend.sim
        assert angular_distance_deg(td["valve_angle_deg"].item(), _true_deg(sim)) < 1.5
        for _ in range(3):
            td["action"] = env.action_spec.rand()
            td = env.step(td)["next"]
            assert not td["fault"].item()
            assert angular_distance_deg(td["valve_angle_deg"].item(), _true_deg(sim)) < 1.5
    finally:
        env.close()
    with pytest.raises(ValueError, match="valve_sensor must be one of encoder, camera"):
        twin.make_env("90", valve_sensor="marker")


def test_a_step_whose_frames_miss_the_marker_ends_faulted_on_the_sim_backend() -> None:
    env = twin.make_env("90", seed=5, valve_sensor="camera", max_episode_steps=5)
    try:
        td = env.reset()
        env.backend.sim.model.light_diffuse[:] = 0.0  # the lights go out mid-episode
        env.backend.sim.model.vis.headlight.diffuse[:] = 0.0
        env.backend.sim.model.vis.headlight.ambient[:] = 0.0
        td["action"] = env.action_spec.rand()
        out = env.step(td)["next"]
        assert out["fault"].item() and out["truncated"].item() and out["done"].item()
        assert out["reward"].item() == 0.0
    finally:
        env.close()


def test_valve_sensor_camera_through_the_real_backend_on_the_virtual_rig(tmp_path) -> None:
    """The whole camera path of the rig: the twin's frames served on 127.0.0.1, the backend's
    CameraClient, RigCamera, the lab's reading, the episode."""
    with VirtualRig() as rig, FrameServer(rig.camera_source()) as frames:
        env = twin.make_env("90", backend="real", seed=3, port=rig.port, valve_sensor="camera",
                            camera_port=frames.port, fault_log=tmp_path, max_episode_steps=2, task_def="strict",
                            **FAST)
        try:
            td = env.reset()
            assert angular_distance_deg(td["valve_angle_deg"].item(), _true_deg(rig.world)) < 1.5
            td["action"] = env.action_spec.rand()
            td = env.step(td)["next"]
            assert not td["fault"].item()
            assert angular_distance_deg(td["valve_angle_deg"].item(), _true_deg(rig.world)) < 1.5
            encoder = env.backend.read_valve_deg()
            assert angular_distance_deg(td["valve_angle_deg"].item(), encoder) < 1.5
        finally:
            env.close()
    with pytest.raises(ValueError, match="--camera DEVICE.*--camera-port N"):
        with VirtualRig() as rig:
            twin.make_env("90", backend="real", port=rig.port, valve_sensor="camera", **FAST)


def test_a_silent_camera_is_a_logged_fault_never_a_hang(tmp_path) -> None:
    TIMEOUT_S = 1.5  # a frame of the twin takes ~0.1-0.5 s on a loaded 2-core machine
    with VirtualRig() as rig, FrameServer(rig.camera_source()) as frames:
        env = twin.make_env("90", backend="real", seed=3, port=rig.port, valve_sensor="camera",
                            camera_port=frames.port, camera_timeout_s=TIMEOUT_S, fault_log=tmp_path,
                            max_episode_steps=3, task_def="strict", **FAST)
        try:
            td = env.reset()
            frames.set_silent(True)
            td["action"] = env.action_spec.rand()
            t0 = time.monotonic()
            out = env.step(td)["next"]
            # the step's reading and the faulted step's last try, 3 reads of one time-out each
            assert time.monotonic() - t0 < 2 * 3 * TIMEOUT_S + 10.0
            assert out["fault"].item() and out["truncated"].item()
            frames.set_silent(False)  # the camera answers again: the next episode runs
            td = env.reset()
            assert not td["fault"].item()
        finally:
            env.close()
    rows = [r for r in read_fault_log(tmp_path / "faults.csv") if r["kind"] == "camera"]
    actions = [r["action"] for r in rows]
    assert actions[0] == "detected" and "given-up" in actions and "attempt-failed" in actions


def test_rig_camera_retries_then_recovers_and_logs_it() -> None:
    rows = []

    class Flaky:
        intrinsics = CameraIntrinsics.from_params()

        def __init__(self) -> None:
            self.reads = self.reopens = 0

        def read_frame(self) -> Frame:
            self.reads += 1
            if self.reads == 1:
                raise CameraFault("unplugged")
            return Frame(np.zeros((480, 640, 3), np.uint8), 1.0)

        def reopen(self) -> None:
            self.reopens += 1

    source = Flaky()
    camera = RigCamera(source, lambda *a, **k: rows.append(a[2]))
    assert camera.read_frame().t_s == 1.0 and source.reopens == 1
    assert rows == ["detected", "recovered"]


def test_a_blocked_camera_read_times_out() -> None:
    t0 = time.monotonic()
    with pytest.raises(CameraFault, match="no answer within 0.2 s"):
        call_with_timeout(lambda: time.sleep(5), 0.2, "read")
    assert time.monotonic() - t0 < 2.0


def test_video_camera_reads_frames_through_opencv_videocapture(tmp_path, sim: ServoSim) -> None:
    """The USB camera's code path on a video file (VideoCapture opens a path as it opens /dev/video0):
    640 x 480 RGB frames, timestamped, the marker readable."""
    import cv2

    sim.reset(valve_angle_rad=math.radians(60.0))
    camera = SimCamera(lambda: sim)
    frame = camera.read_frame().image
    path = tmp_path / "rig.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (640, 480))
    for _ in range(12):
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    video = VideoCamera(str(path), flush_frames=2)
    try:
        got = video.read_frame()
        assert got.image.shape == (480, 640, 3) and got.t_s <= time.monotonic()
        sensor = CameraValveSensor.for_source(video)
        assert angular_distance_deg(sensor.read_valve_deg(), 60.0) < 2.0
    finally:
        video.close()
    with pytest.raises(CameraFault, match="cannot open"):
        VideoCamera(str(tmp_path / "no-such-camera")).read_frame()


def test_the_detector_finds_nothing_in_an_empty_frame() -> None:
    detector = MarkerDetector(CameraIntrinsics.from_params(), 0.018)
    assert detector.poses(np.full((480, 640, 3), 128, np.uint8)) == {}


def test_rig_check_has_a_camera_row(capsys) -> None:
    from hardware.commands import main as hw_main

    with VirtualRig() as rig, FrameServer(rig.camera_source()) as frames:
        assert hw_main(["rig-check", "--port", rig.port, "--camera-port", str(frames.port)]) == 0
        out = capsys.readouterr().out
        assert "640 x 480" in out and "seen" in out and "fps" in out and "the camera sees the marker" in out
        frames.set_silent(True)
        assert hw_main(["rig-check", "--port", rig.port, "--camera-port", str(frames.port)]) == 1
        captured = capsys.readouterr()
        assert "no frames" in captured.out and "the camera is not ready" in captured.err


def test_train_takes_valve_sensor_and_refuses_camera_flags_on_sim(capsys) -> None:
    from training.cli import main
    from training.commands import TRAIN_FLAGS
    from training.config import TrainConfig

    assert ("valve_sensor", "valve_sensor") in TRAIN_FLAGS
    assert TrainConfig(valve_sensor="camera").resolved().valve_sensor == "camera"
    code = main(["train", "--valve-sensor", "camera", "--camera-port", "5000", "--steps", "10"])
    err = capsys.readouterr().err
    assert code == 2 and "--camera-port are options of the real rig" in err and "Traceback" not in err
    with pytest.raises(SystemExit):
        main(["train", "--valve-sensor", "marker"])


def test_pixels_in_the_torchrl_spec_and_the_gymnasium_space() -> None:
    import gymnasium as gym
    from torchrl.envs.utils import check_env_specs

    env = twin.make_env("90", seed=1, observe=("pixels",), max_episode_steps=2)
    try:
        check_env_specs(env)  # rolls out and checks every key against the spec
        td = env.reset()
        assert td["pixels"].shape == (84, 84, 3) and td["pixels"].dtype == torch.uint8
        assert td["observation"].shape == (19,)
        assert not env.steps_may_fault  # the twin's frames cannot fail: only a reading of the marker can
    finally:
        env.close()
    genv = gym.make("GripperTwin/Valve90-v0", observe=("pixels",))
    try:
        obs, _ = genv.reset(seed=0)
        assert genv.observation_space.contains(obs) and obs["pixels"].dtype == np.uint8
        assert obs["pixels"].std() > 10  # a picture, not a blank
    finally:
        genv.close()


@pytest.mark.heavy  # the everyday suite has the camera's real path in the valve-sensor test above
def test_pixels_through_the_real_backend_on_the_virtual_rig(tmp_path) -> None:
    with VirtualRig() as rig, FrameServer(rig.camera_source()) as frames:
        env = twin.make_env("90", backend="real", seed=3, port=rig.port, observe=("pixels",), valve_sensor="camera",
                            camera_port=frames.port, max_episode_steps=2, task_def="strict", **FAST)
        try:
            td = env.reset()
            assert td["pixels"].shape == (84, 84, 3) and td["pixels"].float().std() > 10
            td["action"] = env.action_spec.rand()
            assert env.step(td)["next", "pixels"].shape == (84, 84, 3)
        finally:
            env.close()


def test_train_refuses_pixels_for_a_learner_that_reads_vectors() -> None:
    from training.config import TrainConfig

    with pytest.raises(ValueError, match="trains a learner that reads pictures"):
        TrainConfig(observe=("pixels",)).resolved()
    assert TrainConfig(algo="drqv2", observe=("pixels",)).resolved().observe == ("pixels",)
