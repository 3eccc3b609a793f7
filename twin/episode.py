"""Episode logic shared by every front end (TorchRL, Gymnasium) and every backend (sim, real).

One episode: home the gripper, reset the valve to a random start angle in [0, 360), draw the goal
from the task, then up to `max_episode_steps` steps of "9 target joint angles -> move -> read".
Reaching the goal (as the task definition, twin.task_def, says) ends the episode as terminated; the
step limit or a hardware fault ends it as truncated. A failed reading is such a fault, whichever
sensor failed: a servo that did not answer, or, with `valve_sensor="camera"`, frames in which the
valve's marker was not found (twin.camera.MarkerNotFound).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from twin.backend import Backend, BackendClosedError, BackendFault, RigUnavailableError, StepReport
from twin.camera import CameraValveSensor, FrameSource
from twin.control import clip_action
from twin.env_config import DEFAULT_MAX_EPISODE_STEPS, EnvConfig  # noqa: F401 - DEFAULT_MAX_EPISODE_STEPS: its earlier home
from twin.observation import build_observation, pixels_from_frame
from twin.sensing import TouchReader, contact_fraction
from twin.rig import N_JOINTS, RigConfig
from twin.task_def import TaskDefinition
from twin.tasks import Task, get_task

log = logging.getLogger(__name__)


class TwinCannotRunError(ValueError):
    """The simulated rig cannot do what an episode needs (its parameters make it impossible): bad
    input, not an unavailable rig (a ValueError: the command line prints it alone, exit 2)."""
RESET_ATTEMPTS = 3  # resets that hit a fault are retried this often before the rig is given up


# The episode's settings are the env's (twin.env_config.EnvConfig): the earlier name stays for callers.
EpisodeConfig = EnvConfig


def steps_may_fault(backend: Backend | type[Backend], config: "EnvConfig | object") -> bool:
    """Whether a step can end its episode faulted: where the backend's steps can
    (`Backend.steps_may_fault`), and wherever the valve is read from the camera, whose frames may
    miss the marker (twin.camera.MarkerNotFound) on every backend. `config`: anything with a
    `valve_sensor` (an EnvConfig, a training config)."""
    return bool(backend.steps_may_fault) or getattr(config, "valve_sensor", "encoder") == "camera"


def action_to_targets_deg(action: ArrayLike, rig: RigConfig) -> NDArray[np.float64]:
    """Map an action in [-1, 1]^9 linearly onto the joint limits. Out of range is clamped; NaN is an error."""
    a = clip_action(action)
    lo, hi = rig.joint_min_deg, rig.joint_max_deg
    return lo + (a + 1.0) * 0.5 * (hi - lo)


def targets_deg_to_action(targets_deg: ArrayLike, rig: RigConfig) -> NDArray[np.float64]:
    """The inverse map (for scripted policies and tests)."""
    lo, hi = rig.joint_min_deg, rig.joint_max_deg
    return np.clip(2.0 * (np.asarray(targets_deg, dtype=np.float64) - lo) / (hi - lo) - 1.0, -1.0, 1.0)


@dataclass
class StepOutcome:
    observation: NDArray[np.float32]
    reward: float
    terminated: bool
    truncated: bool
    success: bool
    fault: bool
    valve_deg: float
    goal_deg: float
    info: dict = field(default_factory=dict)
    pixels: NDArray[np.uint8] | None = None  # with observe "pixels": the camera's picture (twin.observation)


class ValveEpisode:
    """The task's episode logic over any `Backend`."""

    def __init__(self, backend: Backend, config: EnvConfig, seed: int | None = None) -> None:
        self.backend = backend
        self.config = config
        self.task: Task = get_task(config.task)
        self.definition: TaskDefinition = config.definition
        self.backend.set_step_rule(self.definition.step_rule)
        self.rng = np.random.default_rng(seed)
        self.backend.seed(seed)
        self.steps = 0
        self.start_deg = 0.0
        self.goal_deg = 0.0
        self.valve_deg = 0.0
        self.joints_deg = np.zeros(N_JOINTS)
        self.loads: NDArray[np.int64] | None = None
        self.touch_n: NDArray[np.float64] | None = None
        self.touch: TouchReader | None = None
        if config.needs_touch:
            self.touch = backend.touch_reader()
            if self.touch is None:
                raise ValueError(
                    f"observe 'touch' (or reward_contact) needs fingertip touch sensors, and the "
                    f"{type(backend).__name__} has no reader for them. The twin (backend 'sim') has them; on the "
                    "real backend give --touch-port N (touch_port=N: a sensor server on 127.0.0.1, which "
                    "`gripper-twin virtual-rig --touch-port` runs for the virtual rig) or touch_reader=... (a "
                    "twin.sensing.TouchReader); a reader for the rig's own fingertip sensors is the next step (docs/rig.md)"
                )
        # The valve's reading: the backend's encoder, or the marker in the camera's frames.
        self.valve_camera: CameraValveSensor | None = None
        self._read_valve: Callable[[], float] = backend.read_valve_deg
        self.camera: FrameSource | None = None
        self.pixels: NDArray[np.uint8] | None = None
        if config.needs_camera:
            self.camera = source = backend.camera()
            if source is None:
                raise ValueError(
                    f"valve_sensor 'camera' and observe 'pixels' need the rig's camera, and the {type(backend).__name__} "
                    "has none. The twin "
                    "(backend 'sim') renders one; on the real backend give --camera DEVICE (camera=0 or "
                    "camera='/dev/video0': a USB camera) or --camera-port N (camera_port=N: frames served on 127.0.0.1, "
                    "which `gripper-twin virtual-rig --camera-port` runs for the virtual rig)"
                )
        if config.valve_sensor == "camera":
            self.valve_camera = CameraValveSensor.for_source(source)
            self._read_valve = self.valve_camera.read_valve_deg
        self._needs_reset = True
        self.closed = False

    @property
    def rig(self) -> RigConfig:
        return self.backend.rig

    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)
        self.backend.seed(seed)

    def observation(self) -> NDArray[np.float32]:
        return build_observation(self.joints_deg, self.valve_deg, self.goal_deg,
                                 self.loads if "load" in self.config.observe else None,
                                 self.touch_n if "touch" in self.config.observe else None)

    def _read(self) -> None:
        """The readings an observation is made of. The loads come first: on the rig their Sync Read
        also brings the positions of the same instant (hardware.backend.read_joint_loads)."""
        if "load" in self.config.observe:
            self.loads = self.backend.read_joint_loads()
        self.joints_deg = self.backend.read_joints_deg()
        self.valve_deg = self._read_valve()
        if self.touch is not None:
            self.touch_n = self.touch.read_touch_n()
        if "pixels" in self.config.observe:  # the valve's own frame where the camera read it: one frame a step
            frame = self.valve_camera.last_frame if self.valve_camera is not None else self.camera.read_frame()
            self.pixels = pixels_from_frame(frame.image)

    def close(self) -> None:
        """Close the backend (idempotent); reset() and step() refuse to run afterwards."""
        if not self.closed:
            self.closed = True
            self.backend.close()

    def _check_open(self) -> None:
        if self.closed:
            raise BackendClosedError(
                "this environment has been closed (its backend released the rig or the simulator); "
                "make a new one with twin.make_env(...)"
            )

    def reset(self) -> StepOutcome:
        self._check_open()
        target_deg = float(self.rng.uniform(0.0, 360.0))
        rotation_deg = self.task.sample_rotation_deg(self.rng, self.definition.whole_degree_rotations)
        self.backend.begin_episode()
        for attempt in range(1, RESET_ATTEMPTS + 1):
            try:
                self.backend.home()
                self.start_deg = self.backend.reset_valve(target_deg)
                self._read()
                break
            except BackendFault as fault:
                log.warning("episode reset failed (attempt %d of %d): %s", attempt, RESET_ATTEMPTS, fault)
                if attempt == RESET_ATTEMPTS:
                    if self.backend.simulates:  # no rig to wait for: the twin itself cannot do this
                        raise TwinCannotRunError(
                            f"the twin could not start an episode in {RESET_ATTEMPTS} attempts: {fault}"
                        ) from fault
                    raise RigUnavailableError(
                        f"could not reset the episode after {RESET_ATTEMPTS} attempts: {fault}"
                    ) from fault
        # The goal is relative to where the valve really is (on the rig the reset is not exact).
        self.goal_deg = float(np.mod(self.valve_deg + rotation_deg, 360.0))
        self.steps = 0
        self._needs_reset = False
        return StepOutcome(
            self.observation(), 0.0, False, False, False, False, self.valve_deg, self.goal_deg,
            {"start_deg": self.start_deg, "target_start_deg": target_deg}, self.pixels,
        )

    def step(self, action: ArrayLike) -> StepOutcome:
        self._check_open()
        if self._needs_reset:
            raise RuntimeError("the episode has ended (or never started): call reset() before step()")
        move = self._move(action)  # checked here: a bad action is refused before anything is read or moved
        before_deg = self.valve_deg
        if self.definition.reread_valve_before_step:  # the lab's code reads yaw_before afresh
            self.backend.begin_step()
            try:
                before_deg = self._read_valve()
            except BackendFault as fault:  # the backend has recovered: end the episode, flagged
                self.steps += 1
                return self._faulted(str(fault), 0.0)
        report = move()
        self.steps += 1
        if report.fault is not None:
            return self._faulted(report.fault, report.duration_s)
        try:
            self._read()  # with loads observed, a bus transaction of its own on the rig
        except BackendFault as fault:  # the backend has recovered: end the episode, flagged
            return self._faulted(str(fault), report.duration_s)
        r, success = self.definition.step_reward(before_deg, self.valve_deg, self.goal_deg)
        if self.config.reward_contact:
            r += self.config.reward_contact * contact_fraction(self.touch_n)
        truncated = (not success) and self.steps >= self.config.max_episode_steps
        self._needs_reset = success or truncated
        return StepOutcome(
            self.observation(), r, success, truncated, success, False, self.valve_deg, self.goal_deg,
            {"step_duration_s": report.duration_s, "converged": report.converged, "before_deg": before_deg},
            self.pixels,
        )

    def _move(self, action: ArrayLike) -> Callable[[], StepReport]:
        """The backend call an action makes under the control mode (twin.control)."""
        if self.config.control == "velocity":
            speeds = clip_action(action)
            return lambda: self.backend.move_velocity(speeds, self.config.velocity_period_s)
        targets_deg = action_to_targets_deg(action, self.rig)
        return lambda: self.backend.move_joints(targets_deg)

    def _faulted(self, fault: str, duration_s: float) -> StepOutcome:
        """A step a fault interrupted: the backend has recovered, but this episode's data is not
        trustworthy, so it ends here, flagged (its transitions stay out of the replay buffer)."""
        self._needs_reset = True
        try:
            self._read()
        except BackendFault:
            pass  # keep the last good reading; the transition is discarded anyway
        return StepOutcome(
            self.observation(), 0.0, False, True, False, True, self.valve_deg, self.goal_deg,
            {"fault": fault, "step_duration_s": duration_s}, self.pixels,
        )
