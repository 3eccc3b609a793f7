"""The env's settings, defined once: `EnvConfig`.

One record of what an episode is made of (the task, its definition, the control mode, the readings
observed, ...) and which twin it runs on (the backend, a parameter overlay, a randomisation). Every
user reads this one class: `twin.make_env(EnvConfig(...))` builds the env from it, `ValveEpisode`
runs it, a training run keeps it as the `env` section of its config (training/config.py; config.json
lists its fields in this order), the training's env worker builds its envs from it, and
`gripper-twin train`'s env flags are generated from its fields (training/commands.py: a field with
a `flag` in its metadata gets one, its choices from its `Literal`, its check from its type). Adding
an env setting is one field here.

Types and ranges are checked when an EnvConfig is built (pydantic, strict: "3" is no whole number,
floats finite); `env_config(...)` builds one with a one-line ValueError for bad input. Choices are
`Literal`s (twin.control.ControlMode, twin.camera.ValveSensor); tasks, task definitions and backends
are registries (twin.tasks, twin.task_def, the `gripper_twin.backends` entry points), looked up by
name (`check_names`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Annotated, Any, Literal, get_args, get_origin

from pydantic import AfterValidator, ConfigDict, Field, ValidationError
from pydantic.dataclasses import dataclass as pydantic_dataclass

from twin.camera import ValveSensor
from twin.control import VELOCITY_PERIOD_MAX_S, VELOCITY_PERIOD_S, ControlMode, check_velocity_period_s
from twin.observation import canonical_observe
from twin.task_def import DEFAULT_TASK_DEF, TASK_DEFINITIONS, TaskDefinition, get_task_def
from twin.tasks import TASKS, get_task

DEFAULT_MAX_EPISODE_STEPS = 50  # the paper's

# strict: "300" is no whole number, 1 no boolean; no inf or NaN; no unknown names
STRICT = ConfigDict(strict=True, allow_inf_nan=False, extra="forbid")
Count = Annotated[int, Field(ge=1)]
NonNegative = Annotated[float, Field(ge=0)]


def params_table(source: str) -> dict[str, Any]:
    """A parameter overlay file (twin.sim.overlay) as the table `EnvConfig.params` holds."""
    from pathlib import Path

    from twin.sim.overlay import ParamOverlay  # MuJoCo: only when an overlay is asked for

    return ParamOverlay.load(Path(source)).to_dict()


def randomize_table(source: str) -> dict[str, Any]:
    """A randomisation (a TOML file, or "default": models/randomize.toml) as `EnvConfig.randomize`'s table."""
    from twin.sim.randomize import Randomization

    return Randomization.load(source).to_dict()


def setting(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING,
            flag: str | None = None, help: str = "", metavar: str | None = None, expected: str | None = None,
            choices: tuple[str, ...] | None = None, load: Callable[[str], Any] | None = None) -> Any:
    """A field of EnvConfig and what its command-line flag needs (read by training/commands.py):
    `flag` (none: a config file's setting only), `help`, `metavar`; `expected`, the words of the
    flag's error ("expected {expected}, got 'x'"); `choices` of a registry (a Literal's are its own);
    `load`, what turns the flag's text (a file) into the setting's value."""
    meta = {"flag": flag, "help": help, "metavar": metavar, "expected": expected, "choices": choices, "load": load}
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata={k: v for k, v in meta.items() if v is not None})


@pydantic_dataclass(config=STRICT, frozen=True)
class EnvConfig:
    """What the agent acts in: the task, the backend and its twin, the task definition, the control
    mode, the readings. Immutable; `dataclasses.replace(cfg, ...)` makes a changed copy."""

    task: str = setting("90", flag="--task", choices=tuple(TASKS), help="90 (default), 90-180-270 or 30-330")
    # a backend's name (twin.backend: "sim", "real", or one another package declares)
    backend: str = setting("sim", flag="--backend")
    max_episode_steps: Count = setting(DEFAULT_MAX_EPISODE_STEPS)  # the paper's 50
    # twin.task_def.TASK_DEFINITIONS: the reward, the success test and the step rule
    task_def: str = setting(
        DEFAULT_TASK_DEF, flag="--task-def", choices=tuple(TASK_DEFINITIONS),
        help="the task's reward, success test and step rule (twin/task_def.py): lab (default), the paper's lab's "
             "code (success within 10 deg, +10 added, 5 s steps); strict, strict-goal-first: this project's earlier "
             "definitions (success within < 5 deg, 2 s)")
    # A parameter overlay of the twin (twin.sim.overlay's table; {} = the nominal twin), for sim backends.
    params: dict[str, Any] = setting(
        default_factory=dict, flag="--params", metavar="FILE", load=params_table,
        help="parameter overlay of the twin (TOML in the schema of models/gripper_params.toml, any subset of its "
             "run-time entries); written to config.json")
    # Domain randomisation per episode (twin.sim.randomize's table; {} = none), for sim backends.
    randomize: dict[str, Any] = setting(
        default_factory=dict, flag="--randomize", metavar="FILE", load=randomize_table,
        help="domain randomisation per episode: a TOML file of ranges, or 'default' (models/randomize.toml); the "
             "ranges go into config.json")
    # twin.control: the action is each joint's target ("position", the paper's) or its speed ("velocity")
    control: ControlMode = setting(
        "position", flag="--control",
        help="position (default, the paper's): the action is each joint's target; velocity: each joint's speed for "
             "--velocity-period seconds per step (twin/control.py)")
    # Readings added to the observation (twin.observation.OBSERVABLES), kept in their canonical order.
    observe: Annotated[tuple[str, ...], Field(strict=False), AfterValidator(canonical_observe)] = setting(
        (), flag="--observe", metavar="load,touch",
        help="readings added to the paper's 19-value observation: load (the 9 servos' Present Load), touch "
             "(3 fingertip forces; the twin and the virtual rig have them); pixels is the env's (the camera's "
             "picture), which no learner of train reads yet")
    # + this x the fraction of fingertips touching, on every step's reward (twin.sensing)
    reward_contact: NonNegative = setting(
        0.0, flag="--reward-contact", metavar="W", expected="a number >= 0",
        help="add W x the fraction of fingertips touching to every step's reward (default 0: off)")
    # Where the valve's angle comes from (twin.camera): "encoder", the XL330's (the paper's), or
    # "camera", the ArUco marker in the rig camera's frames (the lab's first rig).
    valve_sensor: ValveSensor = setting(
        "encoder", flag="--valve-sensor",
        help="where the valve's angle comes from: encoder (default, the XL330's) or camera (the ArUco marker in the "
             "rig camera's frames, the lab's first rig; on the real backend with --camera or --camera-port)")
    # How long a velocity action runs (control "velocity"), at most twin.control.VELOCITY_PERIOD_MAX_S.
    velocity_period_s: Annotated[float, AfterValidator(check_velocity_period_s)] = setting(
        VELOCITY_PERIOD_S, flag="--velocity-period", metavar="S",
        expected=f"seconds > 0 and <= {VELOCITY_PERIOD_MAX_S:g}",
        help="with --control velocity: seconds each action's speeds run before the joints hold (default 0.5, the "
             f"lab's SLEEP_TIME; at most {VELOCITY_PERIOD_MAX_S:g})")

    def check_names(self) -> None:
        """The task and the task definition are registered ones (a ValueError naming the valid ones);
        the backend is checked where it is made (twin.backend.make_backend)."""
        get_task(self.task)
        get_task_def(self.task_def)

    @property
    def needs_camera(self) -> bool:
        return self.valve_sensor == "camera" or "pixels" in self.observe

    @property
    def needs_touch(self) -> bool:
        return "touch" in self.observe or self.reward_contact > 0

    @property
    def definition(self) -> TaskDefinition:
        return get_task_def(self.task_def)

    def backend_tables(self) -> dict[str, Any]:
        """The overlay and the randomisation as the sim backend's options (only those given)."""
        return {name: getattr(self, name) for name in ("params", "randomize") if getattr(self, name)}


ENV_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(EnvConfig))


def env_config(origin: str | None = None, **values: Any) -> EnvConfig:
    """An EnvConfig from `values`, its task and definition checked too; bad input is one ValueError
    line naming each setting (prefixed `origin: ` where given)."""
    try:
        config = EnvConfig(**values)
    except ValidationError as exc:
        raise ValueError(one_line(exc, values, origin)) from None
    config.check_names()
    return config


def choices_of(name: str) -> tuple[str, ...] | None:
    """The valid values of EnvConfig's setting `name`: its Literal's, a registry's, or None (any value of its type)."""
    field = next(f for f in dataclasses.fields(EnvConfig) if f.name == name)
    hint = EnvConfig.__pydantic_fields__[name].annotation
    if get_origin(hint) is Literal:
        return get_args(hint)
    return field.metadata.get("choices")


def _error_line(err: Mapping[str, Any], value: Any) -> str:
    """One pydantic error as "name must be ..., got value"."""
    name = ".".join(str(x) for x in err["loc"][:1]) or "?"
    if err["type"] == "literal_error":  # a Literal's choices, in the words of the rest of the project
        expected = [x.strip().strip("'") for x in err["ctx"]["expected"].replace(" or ", ", ").split(",")]
        return f"{name} must be one of {', '.join(expected)}, got {value!r}"
    if err["type"] == "value_error":  # a check of this project's (twin.control, twin.observation): its own words
        msg = err["msg"].removeprefix("Value error, ")
        return msg if msg.startswith(name) else f"{name}: {msg}"
    msg = err["msg"].replace("Input should be", "must be").replace("Tuple should have", "must have")
    return f"{name} {msg}, got {value!r}"


def one_line(exc: ValidationError, values: Mapping[str, Any], origin: str | None = None,
             overrides: Mapping[str, str] | None = None) -> str:
    """A config section's validation errors as one line naming each setting, what it must be and its
    value; `overrides`: a setting's own words where pydantic's would mislead (e.g. a list's shape)."""
    parts = []
    for err in exc.errors():
        name = str(err["loc"][0]) if err["loc"] else "?"
        if overrides and name in overrides and err["type"] in ("too_short", "tuple_type"):
            parts.append(f"{name} {overrides[name]}, got {values.get(name)!r}")
        else:
            parts.append(_error_line(err, values.get(name)))
    line = "; ".join(dict.fromkeys(parts))
    return f"{origin}: {line}" if origin else line


__all__ = ["DEFAULT_MAX_EPISODE_STEPS", "ENV_FIELDS", "EnvConfig", "choices_of", "env_config", "one_line",
           "params_table", "randomize_table", "setting"]
