"""`gripper-twin train | evaluate | benchmark | compare`: the training subcommands.

Each command imports what it runs when it runs (the loop, the grid, the evaluation): `gripper-twin
--help`, a mistyped flag and the rig's commands answer without loading torch, TorchRL and the env.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import typing
from pathlib import Path
from typing import Any

from training.config import (
    IMPLS, PROFILES, TEST_POLICIES, TEST_PROTOCOLS, TrainConfig, check_profile_against_file, load_overrides,
)
from twin.control import VELOCITY_PERIOD_S
from twin.env_config import EnvConfig, choices_of, params_table
from twin.task_def import TASK_DEFINITIONS, legacy_task_def

log = logging.getLogger(__name__)

# The env's flags of `gripper-twin train`, one per field of twin.env_config.EnvConfig with a `flag`
# in its metadata (its dest is the field's name): generated from those fields (`_add_env_args`),
# so a new env setting gets its flag with its field.
ENV_FLAGS: dict[str, str] = {f.name: f.metadata["flag"] for f in dataclasses.fields(EnvConfig) if "flag" in f.metadata}
# `gripper-twin train` flags that set a TrainConfig field directly: (argparse dest, field)
TRAIN_FLAGS = (("algo", "algo"), ("steps", "total_steps"), ("seed", "seed"), ("threads", "num_threads"),
               ("impl", "impl"), ("overlap", "overlap_env"), ("log_polls", "log_polls"), ("profile", "profile"),
               ("twin_monitor", "twin_monitor"), ("pixel_state", "pixel_state"), *((name, name) for name in ENV_FLAGS))
# the env's settings whose flag names a file, and what reads it (EnvConfig's `load`: --params, --randomize)
_ENV_LOADS = {f.name: f.metadata["load"] for f in dataclasses.fields(EnvConfig) if "load" in f.metadata}

# --- watching a run live (issue 42: training/monitor/): flags of `train` and `benchmark` ---------------
# (argparse dest, MonitorConfig field, the flag): not TrainConfig settings, never in config.json
MONITOR_FLAGS = (("loggers", "loggers", "--logger"), ("learner_every_updates", "learner_every_updates", "--learner-log-every"),
                 ("notify", "notify_url", "--notify"), ("notify_stall_min", "stall_minutes", "--notify-stall-min"))


def _add_monitor_args(p: argparse.ArgumentParser) -> None:
    from training.monitor.config import DEFAULT_LEARNER_EVERY_UPDATES, DEFAULT_STALL_MINUTES, LOGGERS

    p.add_argument("--logger", dest="loggers", action="append", choices=LOGGERS, default=None,
                   help="log the run live through TorchRL's logger (repeatable): csv, tensorboard (`tensorboard "
                        "--logdir runs/`), wandb, mlflow; into the run folder (docs/training.md, \"Watching a run\")")
    p.add_argument("--learner-log-every", dest="learner_every_updates", type=_count(1), default=None, metavar="N",
                   help=f"with --logger: the learner's losses and Q every N gradient updates (default "
                        f"{DEFAULT_LEARNER_EVERY_UPDATES})")
    p.add_argument("--notify", default=None, metavar="URL",
                   help="POST {\"text\": ...} to this chat webhook when the run finishes, waits for the operator, "
                        "stops on a fault or a full disk, stalls, or its critic passes the return bound")
    p.add_argument("--notify-stall-min", dest="notify_stall_min", type=float, default=None, metavar="M",
                   help=f"with --notify: a message after M minutes without an env step (default {DEFAULT_STALL_MINUTES:g})")


def monitor_config_from_args(args: argparse.Namespace) -> Any:
    """The run's MonitorConfig from the monitor flags (training.monitor.config)."""
    from pydantic import ValidationError

    from training.monitor.config import MonitorConfig

    values = {key: getattr(args, dest) for dest, key, _ in MONITOR_FLAGS if getattr(args, dest, None) is not None}
    if "loggers" in values:
        values["loggers"] = tuple(values["loggers"])
    try:
        return MonitorConfig(**values)
    except ValidationError as exc:  # one line per problem, not pydantic's report
        flags = {key: flag for _, key, flag in MONITOR_FLAGS}
        raise ValueError("; ".join(e["msg"].removeprefix("Value error, ") if e["type"] == "value_error" else
                                   f"{flags.get(str(e['loc'][0]) if e['loc'] else '', '?')} {e['msg'].lower()}"
                                   for e in exc.errors())) from None


def monitor_cli_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The monitor flags again, for the grid's `train` jobs (benchmark --logger ...)."""
    out: list[str] = []
    for dest, _, flag in MONITOR_FLAGS:
        value = getattr(args, dest, None)
        for v in (value if isinstance(value, list) else [] if value is None else [value]):
            out += [flag, str(v)]
    return tuple(out)


FULL_BENCHMARK_HINT = (
    "Full benchmark (the paper's grid, 60,000 steps per run, resumable):\n"
    "  gripper-twin benchmark --algos td3,ddpg,sac --tasks 90,90-180-270,30-330 --seeds 10,11,12 --out grid/\n"
    "One full run: gripper-twin train --algo td3 --task 90 --backend sim --run-dir runs/td3-90-seed10"
)


def _task_names() -> list[str]:
    from twin.tasks import TASKS

    return list(TASKS)


def _backend_options(args: argparse.Namespace) -> dict[str, Any]:
    options: dict[str, Any] = {}
    if getattr(args, "port", None) is not None:
        options["port"] = args.port
    if getattr(args, "baudrate", None) is not None:
        options["baudrate"] = args.baudrate
    if getattr(args, "touch_port", None) is not None:
        options["touch_port"] = args.touch_port
    if getattr(args, "camera", None) is not None:  # the rig's camera (hardware.camera)
        options["camera"] = args.camera
    if getattr(args, "camera_port", None) is not None:
        options["camera_port"] = args.camera_port
    if options and getattr(args, "backend", "sim") == "sim":
        raise ValueError("--port/--baudrate/--touch-port/--camera/--camera-port are options of the real rig; "
                         "add --backend real")
    return options


def _reward_rule(text: str) -> str:
    """--reward-rule, the flag from before task definitions: the strict definition it names."""
    try:
        return legacy_task_def(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected paper or goal-first, got {text!r}") from None


def _env_setting(name: str) -> Any:
    """An argparse type for EnvConfig's setting `name`: the flag's text in the field's type, checked
    by the field's own annotation (twin.env_config); its error is the field's `expected` words, or
    the check's own (argparse names the flag, exit 2)."""
    from pydantic import ConfigDict, TypeAdapter, ValidationError

    field = next(f for f in dataclasses.fields(EnvConfig) if f.name == name)
    hint = typing.get_type_hints(EnvConfig, include_extras=True)[name]
    base = typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint
    expected = field.metadata.get("expected")

    def parse(text: str) -> Any:
        try:
            if typing.get_origin(base) is tuple:  # a comma-separated list
                value: Any = tuple(x.strip() for x in text.split(",") if x.strip())
            else:
                value = base(text)
            return TypeAdapter(hint, config=ConfigDict(allow_inf_nan=False)).validate_python(value)
        except (ValueError, ValidationError) as exc:
            if expected is not None:
                raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
            errors = exc.errors() if isinstance(exc, ValidationError) else [{"msg": str(exc)}]
            raise argparse.ArgumentTypeError(errors[0]["msg"].removeprefix("Value error, ")) from None

    parse.__name__ = name
    return parse


def _add_env_args(p: argparse.ArgumentParser) -> None:
    """`train`'s env flags, generated from EnvConfig's fields (ENV_FLAGS): each field's help and
    metavar, its choices (a Literal's, or a registry's) or its parser (`_env_setting`); a field that
    names a file (`load`) takes the text, read in `_settings_from_args`. --backend is
    `_add_backend_args`'s (evaluate has it too); --task-def shares a group with the earlier --reward-rule."""
    for field in dataclasses.fields(EnvConfig):
        meta = field.metadata
        if "flag" not in meta or field.name == "backend":
            continue
        kwargs: dict[str, Any] = {"dest": field.name, "default": None, "help": meta["help"]}
        choices = choices_of(field.name)
        if choices is not None:
            kwargs["choices"] = list(choices)
        elif "load" not in meta:
            kwargs["type"] = _env_setting(field.name)
        if "metavar" in meta:
            kwargs["metavar"] = meta["metavar"]
        if field.name == "task_def":
            group = p.add_mutually_exclusive_group()
            group.add_argument(meta["flag"], **kwargs)
            group.add_argument("--reward-rule", dest="task_def", type=_reward_rule, default=None,
                               metavar="{paper,goal-first}",
                               help="the earlier flag: paper = --task-def strict, goal-first = --task-def strict-goal-first")
        else:
            p.add_argument(meta["flag"], **kwargs)


def _count(minimum: int) -> Any:
    """An argparse type: a whole number >= minimum (argparse names the flag in its error, exit 2)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    parse.__name__ = f"whole number >= {minimum}"
    return parse


def _names(text: str) -> tuple[str, ...]:
    """A comma-separated list of names ('none': empty)."""
    return () if text.strip() == "none" else tuple(n.strip() for n in text.split(",") if n.strip())


def _seed_list(text: str) -> tuple[int, ...]:
    """An argparse type: comma-separated whole numbers >= 0, each once."""
    parts = [x.strip() for x in text.split(",")]
    if "" in parts:
        raise argparse.ArgumentTypeError(f"an empty seed in {text!r}: give comma-separated whole numbers, e.g. 10,11,12")
    try:
        seeds = tuple(int(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers, got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected one or more seeds >= 0, got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"each seed once, got {text!r}")
    return seeds


def _add_backend_args(p: argparse.ArgumentParser, default: str | None = "sim",
                      default_help: str = "sim, or the run's own with --resume") -> None:
    """--backend and the real rig's options; `default_help`: what --backend defaults to, in words."""
    p.add_argument("--backend", default=default, help=f"sim or real (default: {default_help})")
    p.add_argument("--port", default=None, help="serial port of the rig, e.g. /dev/ttyUSB0 (backend real)")
    p.add_argument("--baudrate", type=int, default=None, help="bus baud rate, e.g. 1000000 (backend real)")
    p.add_argument("--touch-port", dest="touch_port", type=_count(1), default=None, metavar="N",
                   help="the fingertip touch sensors' server on 127.0.0.1:N, for --observe touch (backend real; "
                        "gripper-twin virtual-rig --touch-port serves the twin's)")
    p.add_argument("--camera", default=None, metavar="DEVICE",
                   help="the rig's USB camera, an OpenCV index (0) or a device path (/dev/video0), for --valve-sensor "
                        "camera (backend real)")
    p.add_argument("--camera-port", dest="camera_port", type=_count(1), default=None, metavar="N",
                   help="camera frames served on 127.0.0.1:N instead (backend real; gripper-twin virtual-rig "
                        "--camera-port serves the twin's)")


def register(subparsers: argparse._SubParsersAction) -> None:
    tasks = _task_names()
    p = subparsers.add_parser("train", help="train TD3, DDPG or SAC on a task (sim or real)",
                              description="Train one agent at the paper's settings. " + FULL_BENCHMARK_HINT,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", default=None, metavar="NAME",
                   help="td3 (default), ddpg, sac, or a learner another package declares (entry point "
                        "gripper_twin.learners, or package.module:Class; training/algorithms/learners.py)")
    _add_backend_args(p, default=None)
    p.add_argument("--steps", type=_count(1), default=None, help="training steps (default 60000, the paper's)")
    seed = p.add_mutually_exclusive_group()
    seed.add_argument("--seed", type=_count(0), default=None, help="seed (default 10, the paper's)")
    seed.add_argument("--seeds", type=_seed_list, default=None, metavar="S1,S2,...",
                      help="train these seeds together in lockstep, one process (sim): a run folder each, "
                           "RUN_DIR/<algo>-<task>-seed<S> as `benchmark` names them (RUN_DIR default runs/)")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="output folder (default runs/<algo>-<task>-seed<seed>); with --seeds, the folder of "
                        "the seeds' run folders")
    p.add_argument("--config", type=Path, default=None, help="a .json or .toml file of settings (see config.json of a run)")
    p.add_argument("--log-polls", dest="log_polls", action="store_const", const=True, default=None,
                   help="write every episode's poll log under RUN/polls/ (for gripper-twin calibrate)")
    p.add_argument("--twin-monitor", dest="twin_monitor", action="store_const", const=True, default=None,
                   help="replay each training episode in the run's twin: its prediction error goes into train.csv, "
                        "and a rig that drifts from the twin is warned of (on a virtual rig, use its --realtime)")
    _add_env_args(p)
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its last checkpoint")
    p.add_argument("--start-over", action="store_true",
                   help="start the run in --run-dir from the beginning, replacing its logs, result and checkpoints "
                        "(they are lost); without it a folder holding a run is refused, and --resume refuses one whose "
                        "logs have no checkpoint to continue from")
    p.add_argument("--threads", type=_count(1), default=None, help="torch threads for the updates (default: the cores available, at most 2; in sim "
                        "one core less, which the env worker steps on)")
    p.add_argument("--impl", choices=IMPLS, default=None, help="update path: fused (default) or torchrl")
    p.add_argument("--pixel-state", dest="pixel_state", type=_names, default=None, metavar="goal,joints",
                   help="--algo drqv2: what it reads beside the picture, of goal (the goal angle; the default) and "
                        "joints (the 9 joint angles); 'none' for the picture alone")
    p.add_argument("--profile", choices=list(PROFILES), default=None,
                   help="learner settings: standard (default: the algorithms' reference defaults) or lab (the paper's "
                        "lab's 1024x1024 BatchNorm networks, TD3 actor loss -min(Q1,Q2), SAC alpha 0.01, DDPG "
                        "without noise; TorchRL update path); flags and --config override single values")
    p.add_argument("--no-overlap", dest="overlap", action="store_const", const=False, default=None,
                   help="run each env step and its updates one after the other (the results are the same; "
                        "slower in sim)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs only)")
    _add_monitor_args(p)
    p.set_defaults(handler=cmd_train)

    p = subparsers.add_parser("evaluate", help="rerun the final test of a run's last (or best) policy on any backend")
    p.add_argument("run_dir", type=Path, help="a training run folder")
    p.add_argument("--steps", type=_count(1), default=1000,
                   help="test steps (default 1000: 20 episodes of 50; with --protocol paper the step budget)")
    _add_backend_args(p, default=None, default_help="the run's own")
    p.add_argument("--seed", type=_count(0), default=None, help="seed of the test episodes (default: the run's)")
    p.add_argument("--params", type=Path, default=None, metavar="FILE",
                   help="evaluate on a twin with this parameter overlay (default: the run's own twin)")
    p.add_argument("--log-polls", action="store_true",
                   help="write each test episode's poll log under RUN/polls/evaluate-<backend>/ (for calibrate)")
    p.add_argument("--allow-older-checkpoint", action="store_true",
                   help="if checkpoint.pt is damaged, test checkpoint.prev.pt (the output's \"checkpoint\" says "
                        "which); without it a damaged checkpoint.pt stops evaluate")
    p.add_argument("--task-def", choices=list(TASK_DEFINITIONS), default=None,
                   help="test under this task definition (default: the run's own; twin/task_def.py); another "
                        "one adds its name to the output files")
    p.add_argument("--video", type=Path, default=None, metavar="FILE.mp4",
                   help="render the test episodes headless (sim: the twin; a rig: the twin replaying its poll log)")
    p.add_argument("--video-seconds", type=float, default=120.0, metavar="S", help="length of the video (default 120)")
    p.add_argument("--protocol", choices=TEST_PROTOCOLS, default="deterministic",
                   help="deterministic: this project's final test (default); paper: the paper's own final test, "
                        "the lab's evaluate_at_end (the best policy acting as the lab's code acted, episodes until "
                        "1000 steps are used, success over the last <= 100 of them; every run writes it as "
                        "paper_test.csv); paper-acting: this project's 20 episodes, acting as the lab's code acted "
                        "(TD3 with decaying action noise 0.1, SAC sampling, DDPG deterministic)")
    p.add_argument("--policy", choices=TEST_POLICIES, default=None,
                   help="last: the run's last policy (the default, but for --protocol paper); best: the actor kept "
                        "where a training episode's running return beat every earlier one, as the paper's code kept "
                        "its best_ model (the default of --protocol paper)")
    p.set_defaults(handler=cmd_evaluate)

    p = subparsers.add_parser("benchmark", help="run the paper's grid (algorithms x tasks x seeds) and tabulate")
    p.add_argument("--algos", default="td3,ddpg,sac")
    p.add_argument("--tasks", default=",".join(tasks))
    p.add_argument("--seeds", default="10,11,12")
    p.add_argument("--steps", type=_count(1), default=None, help="training steps per run (default 60000)")
    p.add_argument("--profile", choices=list(PROFILES), default=None, help="learner settings of every run (train --profile)")
    p.add_argument("--jobs", type=_count(1), default=None, help="runs at a time (default: the number of CPU cores)")
    p.add_argument("--seeds-per-job", type=_count(1), default=1,
                   help="each job (a local process or a Ray task) trains up to this many seeds of a cell in "
                        "lockstep (train --seeds); default 1")
    p.add_argument("--backend", default="sim")
    p.add_argument("--config", type=Path, default=None, help="settings file passed to every run")
    p.add_argument("--out", type=Path, required=True, help="grid folder (one subfolder per run)")
    p.add_argument("--report-only", action="store_true", help="only rebuild the table and figures")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local: --jobs processes on this machine (default); ray: one Ray task per job")
    p.add_argument("--address", default=None,
                   help="with --executor ray: a running cluster (auto, or HOST:PORT of `ray start --head`); "
                        "default: start a local Ray instance")
    p.add_argument("--cpus-per-run", type=_count(1), default=2,
                   help="with --executor ray: CPUs each job asks for (default 2: the env worker and the updates)")
    p.add_argument("--memory-per-run-gb", type=float, default=2.0,
                   help="with --executor ray: memory each job asks for per seed (default 2 GB)")
    p.add_argument("--sync-every-s", type=float, default=60.0,
                   help="with --executor ray: ship a run's newest checkpoint back to --out at most this often")
    _add_monitor_args(p)
    p.set_defaults(handler=cmd_benchmark)

    p = subparsers.add_parser("watch", help="one terminal screen of a run's or a grid's progress, refreshing",
                              description="Every run's step, ETA, recent success, last evaluation, critic Q, rig "
                                          "faults and temperature, from the files the runs write (plain text).")
    p.add_argument("path", type=Path, metavar="RUN_OR_GRID", help="a run folder or a grid folder")
    p.add_argument("--once", action="store_true", help="print the screen once and exit")
    p.add_argument("--every", type=float, default=5.0, metavar="S", help="seconds between refreshes (default 5)")
    p.set_defaults(handler=cmd_watch)

    p = subparsers.add_parser("compare", help="overlay the learning curves of runs or grids (e.g. sim vs real)")
    p.add_argument("runs", nargs="+", type=Path, help="run folders or grid folders")
    p.add_argument("--out", type=Path, required=True,
                   help="the figure: FILE.png (or .pdf, .svg); a name without a suffix is a folder, to hold compare.png")
    p.add_argument("--window", type=_count(1), default=20, help="rolling-mean window in episodes (default 20)")
    p.set_defaults(handler=cmd_compare)


def _settings_from_args(args: argparse.Namespace, beneath: dict[str, Any]) -> dict[str, Any]:
    """`beneath` (a resumed run's settings, or none), then what --config sets, then each flag given:
    the flags of TRAIN_FLAGS, the env's files (--params, --randomize: read into their tables) and
    the rig's options (refused on sim)."""
    file_values = load_overrides(args.config)
    values = {**beneath, **file_values}
    check_profile_against_file(getattr(args, "profile", None), getattr(args, "algo", None) or values.get("algo", "td3"),
                                file_values, args.config)
    for arg, key in TRAIN_FLAGS:
        v = getattr(args, arg, None)
        if v is not None:
            values[key] = _ENV_LOADS[key](v) if key in _ENV_LOADS else v
    options = _backend_options(argparse.Namespace(port=args.port, baudrate=args.baudrate, touch_port=args.touch_port,
                                                  camera=args.camera, camera_port=args.camera_port,
                                                  backend=values.get("backend", "sim")))
    if options:
        values["backend_options"] = {**values.get("backend_options", {}), **options}
    return values


def config_from_args(args: argparse.Namespace, run_dir: Path | None = None, seed: int | None = None) -> TrainConfig:
    """The settings a `train` command line asks for: a new run's (`run_dir` None), or those of the
    run in `run_dir` resumed, its own config.json beneath what the command line names (an identity
    it names otherwise -- algorithm, task, backend, seed, profile -- is refused). `seed`: the seed of
    a lockstep group's run (`--seeds`), which is its identity there. The one merge of settings: a new
    run, a resumed one and each run of a group are made by this rule. (Trainer checks the whole
    identity again when it opens the folder: training.config.check_resumes.)"""
    if run_dir is None:
        return TrainConfig.from_dict(_settings_from_args(args, {}), origin="command line").resolved()
    saved = TrainConfig.read(run_dir / "config.json").to_dict()
    asked_identity = {"algo": args.algo, "task": args.task, "backend": args.backend,
                      "seed": seed if seed is not None else args.seed, "profile": args.profile}
    for key, asked in asked_identity.items():
        if asked is not None and asked != saved[key]:
            arg = "seeds" if key == "seed" and seed is not None else key
            raise ValueError(
                f"--resume continues the run in {run_dir} as it was made, and its {key} is {saved[key]!r}, "
                f"not {asked!r}: leave out --{arg} to resume it, or start the new run in another --run-dir"
            )
    values = _settings_from_args(args, saved)
    return TrainConfig.from_dict(values, origin=str(run_dir / "config.json")).resolved()


def default_run_dir(cfg: TrainConfig) -> Path:
    suffix = "" if cfg.backend == "sim" else f"-{cfg.backend}"
    return Path("runs") / f"{cfg.algo}-{cfg.task}-seed{cfg.seed}{suffix}"


def cmd_train(args: argparse.Namespace) -> int:
    from training.monitor.hook import make_monitor
    from training.run.lockstep import train
    from training.run.loop import Trainer

    monitor_cfg = monitor_config_from_args(args)
    if args.seeds is not None:
        return _train_seeds(args)
    run_dir = args.run_dir
    if args.resume and run_dir is not None and (run_dir / "config.json").exists():
        cfg = config_from_args(args, run_dir)
    else:
        cfg = config_from_args(args)
    run_dir = run_dir or default_run_dir(cfg)
    _warn_unused_velocity_period(cfg)
    print(f"training {cfg.algo.upper()} on task {cfg.task} ({cfg.backend}), {cfg.total_steps} steps, "
          f"seed {cfg.seed} -> {run_dir}", file=sys.stderr)
    trainer = Trainer(cfg, run_dir, resume=args.resume, progress=not args.no_progress, start_over=args.start_over,
                      monitor=make_monitor(monitor_cfg))
    code = train(trainer)
    if code == 0 and trainer.final is not None:
        rate = trainer.final.get("success_rate")
        from training.paper import paper_success

        ref = paper_success(cfg.algo, cfg.task)
        print(f"final test: success rate {rate if rate is None else f'{rate:.2f}'} over "
              f"{trainer.final.get('episodes')} episodes (paper, real rig: {ref})")
        print(f"outputs in {run_dir}/: config.json train.csv eval.csv final_test.csv summary.json "
              "learning_curves.png checkpoint.pt")
        print(FULL_BENCHMARK_HINT)
    return code


def _warn_unused_velocity_period(cfg: TrainConfig) -> None:
    """A velocity period under position control is recorded in config.json but moves nothing: said,
    so that a run is not taken for one whose steps lasted that long."""
    if cfg.control != "velocity" and cfg.velocity_period_s != VELOCITY_PERIOD_S:
        print(f"gripper-twin train: warning: velocity_period_s = {cfg.velocity_period_s:g} is read only with "
              f"--control velocity; under {cfg.control} control it does nothing (add --control velocity, or leave "
              "--velocity-period out)", file=sys.stderr)


def _train_seeds(args: argparse.Namespace) -> int:
    """`train --seeds`: the seeds in lockstep (training.run.lockstep), a run folder each."""
    from training.monitor.hook import make_monitor
    from training.grid.spec import run_name
    from training.run.lockstep import run_seeds
    from training.run.loop import Trainer

    monitor_cfg = monitor_config_from_args(args)
    base = config_from_args(args)
    _warn_unused_velocity_period(base)
    root = args.run_dir or Path("runs")
    trainers = []
    for seed in args.seeds:
        run_dir = root / run_name(base.algo, base.task, seed)
        if args.resume and (run_dir / "config.json").exists():  # as a single run resumes: from its own record
            cfg = config_from_args(args, run_dir, seed=seed)
        else:
            cfg = base.replace(seed=seed)
        trainers.append(Trainer(cfg, run_dir, resume=args.resume, progress=False, start_over=args.start_over,
                                monitor=make_monitor(monitor_cfg)))
    who = (f"seed {args.seeds[0]}" if len(args.seeds) == 1
           else f"seeds {','.join(map(str, args.seeds))} in lockstep")
    print(f"training {base.algo.upper()} on task {base.task} ({base.backend}), {trainers[0].cfg.total_steps} steps, "
          f"{who} -> {root}/", file=sys.stderr)
    code = run_seeds(trainers, progress=not args.no_progress)
    if code == 0:
        for tr in trainers:
            if tr.final is not None:
                rate = tr.final.get("success_rate")
                print(f"seed {tr.cfg.seed}: final test success rate {rate if rate is None else f'{rate:.2f}'} "
                      f"over {tr.final.get('episodes')} episodes -> {tr.folder.root}")
    return code


def _run_backend(run_dir: Path) -> str:
    """The backend a run trained on, from its config.json ("sim" where it has none: evaluate_run
    then says the folder is no run)."""
    path = Path(run_dir) / "config.json"
    return TrainConfig.read(path).backend if path.is_file() else "sim"


def cmd_evaluate(args: argparse.Namespace) -> int:
    from training.run.evaluate import evaluate_run
    from twin.backend import RigUnavailableError

    # the rig's options are refused on sim as `train` refuses them: the backend tested is --backend,
    # else the run's own (a run trained on the rig is tested there with --port and --touch-port)
    backend = args.backend or _run_backend(args.run_dir)
    options = _backend_options(argparse.Namespace(port=args.port, baudrate=args.baudrate, touch_port=args.touch_port,
                                                  camera=args.camera, camera_port=args.camera_port, backend=backend))
    try:
        result = evaluate_run(args.run_dir, steps=args.steps, backend=args.backend, seed=args.seed,
                              backend_options=options,
                              params=params_table(args.params) if args.params is not None else None,
                              label=args.params.stem if args.params is not None else None,
                              video=args.video, video_s=args.video_seconds, log_polls=args.log_polls,
                              protocol=args.protocol, policy=args.policy, task_def=args.task_def,
                              allow_older_checkpoint=args.allow_older_checkpoint)
    except RigUnavailableError as exc:
        print(f"gripper-twin evaluate: the rig is unavailable: {exc}", file=sys.stderr)
        return 3
    print(json.dumps(result, indent=2))
    return 0


def cmd_benchmark(args: argparse.Namespace) -> int:
    from training.grid.local import run_grid
    from training.grid.spec import GridSpec

    spec = GridSpec.parse(args.algos, args.tasks, args.seeds, steps=args.steps, backend=args.backend,
                          config=args.config, seeds_per_job=args.seeds_per_job, profile=args.profile,
                          monitor_args=monitor_cli_args(args))
    monitor_config_from_args(args)  # a bad monitor flag is refused before any job starts
    ray_options = None
    if args.executor == "ray":
        from training.grid.ray_executor import RayOptions

        ray_options = RayOptions(address=args.address, cpus_per_run=args.cpus_per_run,
                                 memory_per_run_gb=args.memory_per_run_gb, sync_every_s=args.sync_every_s)
        ray_options.check()
        if args.address not in (None, "auto") and not args.report_only:
            from training.grid.ray_executor import check_reachable

            check_reachable(args.address)  # before any run is listed as started
    elif args.address is not None:
        raise ValueError("--address names a Ray cluster: add --executor ray")
    return run_grid(spec, args.out, jobs=args.jobs, report_only=args.report_only, executor=args.executor,
                    ray_options=ray_options)


def cmd_compare(args: argparse.Namespace) -> int:
    from training.reports.grid import find_runs
    from training.reports.plots import plot_compare
    from training.run.curves import load_curves

    curves = []
    for path in args.runs:
        runs = find_runs(path)
        if not runs:
            raise FileNotFoundError(f"{path} holds no training run (no train.csv)")
        curves.extend(load_curves(r) for r in runs)
    out = plot_compare(curves, args.out, window=args.window)
    print(f"wrote {out} ({len(curves)} runs)")
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    from training.monitor.watch import watch

    if not args.every > 0:
        raise ValueError(f"--every takes seconds > 0, got {args.every}")
    return watch(args.path, once=args.once, every_s=args.every)
