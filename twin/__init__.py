"""gripper-twin: the MuJoCo twin and the TorchRL environment of the three-finger valve gripper.

    import twin
    env = twin.make_env("90")                      # TorchRL EnvBase over the MuJoCo twin
    env = twin.make_env("30-330", backend="real", port="/dev/ttyUSB0")   # the same env on the rig

Importing `twin` also registers the Gymnasium ids GripperTwin/Valve90-v0,
GripperTwin/Valve90_180_270-v0 and GripperTwin/Valve30_330-v0, and each with velocity control
(GripperTwin/Valve90Velocity-v0, ...); readings go in as options:
gymnasium.make("GripperTwin/Valve90-v0", observe=("load", "touch")).

The env's settings are one record, `twin.EnvConfig` (twin/env_config.py): `make_env` takes one
(`twin.make_env(twin.EnvConfig(task="90", control="velocity"))`) or its fields as keywords.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as _gym

from twin.backend import Backend, BackendFault, RigUnavailableError, backend_names, make_backend
from twin.control import CONTROL_MODES
from twin.env_config import ENV_FIELDS, EnvConfig, env_config
from twin.episode import EpisodeConfig
from twin.rig import RigConfig
from twin.task_def import TASK_DEFINITIONS, TaskDefinition, get_task_def
from twin.tasks import TASKS, get_task

__all__ = [
    "TASKS",
    "TASK_DEFINITIONS",
    "Backend",
    "BackendFault",
    "EnvConfig",
    "EpisodeConfig",
    "RigConfig",
    "RigUnavailableError",
    "TaskDefinition",
    "backend_names",
    "get_task",
    "get_task_def",
    "gym_id",
    "make_env",
]

# EnvConfig's overlay and randomisation: as keywords of make_env, the sim backend's options in any
# form it loads (a TOML path, "default", a mapping); in an EnvConfig, the tables a run records.
_BACKEND_TABLES = ("params", "randomize")


def _split_options(task: "str | EnvConfig", backend: str | None,
                   options: dict[str, Any]) -> tuple[EnvConfig, RigConfig | None, Path | None, dict[str, Any]]:
    """The env's settings (an EnvConfig given, or built from the keywords that name its fields), the
    rig config, the fault log, and the backend's own options."""
    options = dict(options)
    if isinstance(task, EnvConfig):
        named = sorted(k for k in options if k in ENV_FIELDS)
        if named:
            raise ValueError(f"make_env: {', '.join(named)} belong in the EnvConfig given; "
                             "dataclasses.replace(config, ...) makes a changed one")
        if backend is not None and backend != task.backend:
            raise ValueError(f"make_env: backend {backend!r}, but the EnvConfig given has backend {task.backend!r}")
        config = task
        options.update(config.backend_tables())
    else:
        settings = {k: options.pop(k) for k in ENV_FIELDS if k in options and k not in _BACKEND_TABLES}
        config = env_config(task=str(task), backend=backend or "sim", **settings)
    rig = options.pop("rig", None)
    if isinstance(rig, dict):
        rig = RigConfig.from_dict(rig)
    fault_log = options.pop("fault_log", None)
    return config, rig, (Path(fault_log) if fault_log is not None else None), options


def make_env(task: "str | EnvConfig", backend: str | None = None, seed: int | None = None, **options: Any):
    """The TorchRL environment for `task` ("90", "90-180-270" or "30-330") on `backend` (default
    "sim"), or for an `EnvConfig` (its task, backend and settings; then `options` are the
    backend's only).

    Options: EnvConfig's fields (twin/env_config.py): task_def (twin.task_def: "lab", the default,
    the lab's reward, success test and 5 s steps; "strict" or "strict-goal-first", this project's
    earlier ones), max_episode_steps (default 50), control ("position", the default, or
    "velocity": twin.control), observe (readings added to the observation: "load", "touch";
    twin.observation), reward_contact (a reward per fingertip in contact, default 0),
    velocity_period_s, valve_sensor ("encoder", the default, or "camera": the valve's ArUco marker
    in the rig camera's frames, twin.camera); params and randomize (the sim backend's overlay and
    randomisation: a TOML path, "default" or a mapping); rig (a RigConfig or dict of its fields),
    fault_log (path of faults.csv); anything else goes to the backend's constructor (e.g. port=...,
    baudrate=... for the real rig).
    """
    from twin.env import ValveRotationEnv

    config, rig, fault_log, backend_options = _split_options(task, backend, options)
    if config.backend not in backend_names():
        raise ValueError(f"unknown backend {config.backend!r}; valid backends: {', '.join(backend_names())}")
    be = make_backend(config.backend, rig=rig, **backend_options)
    if fault_log is not None:
        be.set_fault_log(fault_log)
    try:
        return ValveRotationEnv(be, config, seed=seed)
    except BaseException:
        be.close()  # e.g. observe=("touch",) on a backend without a reader: let go of the rig
        raise


def gym_id(task: str, control: str = "position") -> str:
    """The Gymnasium id of a task and control mode, e.g. GripperTwin/Valve90Velocity-v0."""
    base = get_task(task).gym_id
    if control == "position":
        return base
    name, _, version = base.rpartition("-")
    return f"{name}{control.capitalize()}-{version}"


def _register_gym_ids() -> None:
    for task in TASKS.values():
        for control in CONTROL_MODES:
            env_id = gym_id(task.name, control)
            if env_id not in _gym.registry:
                _gym.register(id=env_id, entry_point="twin.gym_env:ValveRotationGymEnv",
                              kwargs={"task": task.name, "control": control})


_register_gym_ids()
