"""Training configuration: the paper's table, each algorithm's standard defaults, one resolved record.

The paper (Cutler et al., "Benchmarking Reinforcement Learning Methods for Dexterous Robotic
Manipulation with a Three-Fingered Gripper", table "Hyperparameters for all algorithms") fixes:
actor lr 1e-4, critic lr 1e-3, batch 32, buffer 1e6, G = 7 gradient updates per environment step,
seed 10, 50 steps per episode, 1000 random exploration steps, 60,000 training steps, one 50-step
evaluation episode every 10 training episodes, a 1000-step final test.

What the paper leaves open takes each algorithm's standard default (`ALGO_DEFAULTS`, sources in
`SOURCES`); `TrainConfig.resolved()` fills them in and the run writes every value to config.json.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import types
import typing
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

from pydantic import Field, ValidationError
from pydantic.dataclasses import dataclass as pydantic_dataclass

from training.algorithms.learners import is_builtin, learner_defaults, reads_pixels
from training.io import atomic_write_text
from twin.backend import load_backend_class
from twin.env_config import STRICT, Count, EnvConfig, NonNegative, one_line
from twin.machine import available_cores
from twin.task_def import get_task_def, legacy_task_def

ALGOS = ("td3", "ddpg", "sac")
Impl = Literal["fused", "torchrl"]
IMPLS = get_args(Impl)
# How `gripper-twin evaluate` tests (training/run/evaluate.py): this project's final test
# (deterministic episodes), the paper's own final test (paper: its best policy, its acting, 1000 steps,
# success over the last <= 100 episodes; training/run/paper_test.py), or this project's final test
# with the paper's acting (paper-acting)
TEST_PROTOCOLS = ("deterministic", "paper", "paper-acting")
# Which of a run's policies `gripper-twin evaluate` tests: the last one, or the best one kept as the
# paper's own code kept its `best_` model (training/run/best.py)
TEST_POLICIES = ("last", "best")
CriticLoss = Literal["l2", "smooth_l1"]
CRITIC_LOSSES = get_args(CriticLoss)

# Values the paper leaves open, per algorithm. TD3/DDPG: Fujimoto et al. 2018's reference
# implementation (github.com/sfujim/TD3, TD3.py and OurDDPG.py): 256x256 ReLU MLPs, gamma 0.99,
# tau 0.005, Gaussian exploration noise 0.1, MSE critic loss, target actor and target critic;
# TD3 adds target policy noise 0.2 clipped at 0.5 and a policy delay of 2.
# SAC: Haarnoja et al. 2018b ("Soft Actor-Critic Algorithms and Applications", Table 1): 256x256,
# gamma 0.99, tau 0.005, automatic entropy tuning with target entropy -|A| = -9, alpha lr 3e-4,
# initial alpha 1 (TorchRL's SACLoss default), MSE critic loss, target critics only, tanh-squashed
# Gaussian with TorchRL's default scale mapping (NormalParamExtractor: biased softplus, bias 1.0).
# Learner profiles: "standard" is the defaults above; "lab" the learners of the paper's lab's code
# (UoA-CARES/gripper_gym b379990 scripts/networks/, cares_reinforcement_learning 4e7fdcd
# algorithm/policy/; quoted in docs/sources.md). A profile's values sit under the ones a config file
# or flag gives (TrainConfig.from_dict), and config.json records them all with the profile's name.
PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "standard": {"all": {}},
    "lab": {
        # 1024x1024, Linear -> ReLU -> BatchNorm1d (training/algorithms/networks.py); BatchNorm nets
        # train on the TorchRL path
        "all": {"hidden_sizes": (1024, 1024), "network": "lab-bn", "impl": "torchrl"},
        # TD3: orthogonal weights, zero biases (weight_bias_init.py); actor loss -min(Q1, Q2)
        "td3": {"weight_init": "orthogonal", "td3_actor_loss": "min"},
        # DDPG: select_action_from_policy adds no noise
        "ddpg": {"exploration_noise": 0.0},
        # SAC: init_temperature 0.01, Adam([log_alpha], lr=1e-3), log_std clamped to [-20, 2],
        # the critics step before the actor's loss is taken
        "sac": {"alpha_init": 0.01, "alpha_lr": 1e-3, "sac_scale_mapping": "clamp_exp", "sac_update": "critic-first"},
    },
}
# The learner's choices, as the types of AlgorithmConfig's fields (a bad value is named when a config is
# built); the tuples are for flags and messages.
SacUpdate = Literal["joint", "critic-first"]
Network = Literal["mlp", "lab-bn"]  # training.algorithms.networks builds them
WeightInit = Literal["torch", "orthogonal"]
TD3ActorLoss = Literal["q1", "min"]  # min: training.algorithms.losses.MinQTD3Loss
SAC_UPDATES, NETWORKS = get_args(SacUpdate), get_args(Network)
# What a pixel learner may take beside the picture: the joint angles (the rig knows them from its
# servos), the goal (not in the picture)
PixelStatePart = Literal["joints", "goal"]
PIXEL_STATE_PARTS = get_args(PixelStatePart)
WEIGHT_INITS, TD3_ACTOR_LOSSES = get_args(WeightInit), get_args(TD3ActorLoss)
CLAMPED_EXP = "clamp_exp"  # sac_scale_mapping: scale = exp(clamp(x)), the lab's SAC head


def algo_defaults(algo: str) -> dict[str, Any]:
    """The algorithm-specific settings of `algo` (ALGO_DEFAULTS' keys): a built-in's from
    ALGO_DEFAULTS, a brought learner's from its class's `defaults` (training.algorithms.learners);
    None: the setting does not apply to it. A ValueError names the valid learners."""
    if is_builtin(algo):
        return ALGO_DEFAULTS[algo]
    given = learner_defaults(algo)
    unknown = sorted(set(given) - set(ALGO_DEFAULTS["td3"]))
    if unknown:
        raise ValueError(f"learner {algo!r}: defaults {unknown} are not algorithm settings; valid: "
                         f"{', '.join(ALGO_DEFAULTS['td3'])}")
    return {key: given.get(key) for key in ALGO_DEFAULTS["td3"]}


def profile_values(profile: str, algo: str) -> dict[str, Any]:
    """The settings `profile` gives `algo` (a ValueError naming the valid profiles)."""
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; valid: {', '.join(PROFILES)}")
    return {**PROFILES[profile]["all"], **PROFILES[profile].get(algo, {})}


MAX_DEFAULT_THREADS = 2  # 256-wide layers at batch 32 gain little beyond two (benchmarks/train_speed.py)


def default_num_threads() -> int:
    """Torch threads for one run: the cores this process may use, at most MAX_DEFAULT_THREADS."""
    return min(MAX_DEFAULT_THREADS, available_cores())


ALGO_DEFAULTS: dict[str, dict[str, Any]] = {
    "td3": {
        "exploration_noise": 0.1,
        "policy_noise": 0.2,
        "noise_clip": 0.5,
        "policy_delay": 2,
        "target_actor": True,
        "alpha_init": None,
        "alpha_lr": None,
        "target_entropy": None,
    },
    "ddpg": {
        "exploration_noise": 0.1,
        "policy_noise": None,
        "noise_clip": None,
        "policy_delay": 1,
        "target_actor": True,
        "alpha_init": None,
        "alpha_lr": None,
        "target_entropy": None,
    },
    "sac": {
        "exploration_noise": None,  # SAC explores by sampling its own stochastic policy
        "policy_noise": None,
        "noise_clip": None,
        "policy_delay": 1,
        "target_actor": False,
        "alpha_init": 1.0,
        "alpha_lr": 3e-4,
        "target_entropy": -9.0,  # -|A|, the action has 9 values
    },
}

SOURCES: dict[str, str] = {
    "actor_lr": "paper, Table 'Hyperparameters for all algorithms'",
    "critic_lr": "paper",
    "batch_size": "paper",
    "buffer_size": "paper",
    "updates_per_step": "paper (G)",
    "seed": "paper",
    "max_episode_steps": "paper",
    "exploration_steps": "paper",
    "total_steps": "paper (training steps)",
    "eval_every_episodes": "paper: 1 evaluation episode of 50 steps every 10 training episodes",
    "final_test_steps": "this project's final test: 1000 // 50 = 20 episodes of up to 50 steps with the last "
                        "policy, deterministic; the paper's final test is a different protocol (--protocol paper)",
    "paper_test_steps": "the paper's lab's code, gripper_gym b379990 evaluate_at_end: max_steps_evaluation = 1000 "
                        "(training/run/paper_test.py)",
    "task_def": "the paper's lab's code, UoA-CARES/gripper_gym b379990 (lab: success within 10 deg, +10 added, "
                "5 s steps); strict / strict-goal-first: this project's earlier definitions (twin/task_def.py; "
                "config.json's task_definition has every value)",
    "hidden_sizes": "Fujimoto et al. TD3 reference / Haarnoja et al. SAC (256x256)",
    "gamma": "standard default (TD3 reference, SAC paper)",
    "tau": "standard default (TD3 reference, SAC paper)",
    "exploration_noise": "TD3 reference (Gaussian, std 0.1 of the action range)",
    "exploration_noise_decay": "TD3 reference: 1.0 (constant noise); the paper's code: 0.9999 per step "
                               "(docs/sources.md, \"The paper's code\")",
    "exploration_noise_min": "TD3 reference: none (0.0); the paper's code: 0.01",
    "policy_noise": "TD3 reference",
    "noise_clip": "TD3 reference",
    "policy_delay": "TD3 reference (2); DDPG and SAC update the actor every step",
    "target_actor": "TD3/DDPG reference use a target actor; SAC does not",
    "critic_loss": "MSE, as in the TD3 reference and the SAC paper (TorchRL 'l2')",
    "alpha_init": "TorchRL SACLoss default",
    "alpha_lr": "SAC paper (3e-4)",
    "target_entropy": "SAC paper: -|A|",
    "sac_scale_mapping": "TorchRL NormalParamExtractor default",
    "profile": "standard: the defaults of this file's algorithm sources; lab: the paper's lab's learners "
               "(PROFILES; docs/sources.md, \"The paper's code\")",
    "network": "mlp: the references' plain MLPs; lab-bn: the lab's BatchNorm networks (training/algorithms/networks.py)",
    "weight_init": "torch: nn.Linear's default; orthogonal: the lab's TD3 (weight_bias_init.py)",
    "td3_actor_loss": "q1: -Q1 (TD3 paper, TorchRL TD3Loss); min: -min(Q1, Q2), the lab's TD3 until 2023-10-31",
    "sac_update": "joint: TorchRL SACLoss's one backward of all losses; critic-first: the lab's SAC.train_policy order",
    "pixel_state": "drqv2's input beside the picture: goal (the goal angle, which the picture does not show); "
                   "joints adds the 9 joint angles (training/algorithms/drqv2.py)",
    "impl": "'fused': lean update path proven equal to TorchRL's loss modules (tests/test_train_agents.py)",
    "num_threads": "the cores available, at most 2 (benchmarks/train_speed.py --threads 1,2 on 2 cores); "
                   "with the env beside the updates, one core less (summary.json: update_threads)",
    "params": "parameter overlay of the twin (models/gripper_params.toml schema); empty: the nominal twin",
    "randomize": "domain randomisation per episode (twin/sim/randomize.py; models/randomize.toml); empty: none",
    "control": "position: the paper's; velocity: its future work, in joint mode for 0.5 s per step, the lab's "
               "SLEEP_TIME (twin/control.py; docs/sources.md, \"Velocity control\")",
    "observe": "empty: the paper's 19 values; load: + the 9 joints' Present Load, touch: + 3 fingertip forces "
               "(twin/observation.py)",
    "valve_sensor": "encoder: the XL330's (the paper's rig); camera: the ArUco marker in the rig camera's frames, the "
                    "lab's first rig (twin/camera.py; docs/twin.md, \"The rig's camera\")",
    "reward_contact": "0: off (the paper's reward); W: + W x the fraction of fingertips touching (twin/sensing.py)",
    "velocity_period_s": "0.5 s: the lab's SLEEP_TIME between velocity commands (gripper_gym b379990; twin/control.py); "
                         "read only under control = velocity",
    "twin_monitor": "the twin replays each training episode and train.csv gets its prediction error; a rig that "
                    "drifts from the twin is warned of once (training/run/twin_monitor.py); the env then steps in "
                    "the trainer's process",
    "log_polls": "every episode's poll log in <run>/polls/KIND-NNNNNN/ (gripper-twin calibrate reads them); "
                 "the env then steps in the trainer's process",
    "overlap_env": "run each env step beside the previous data's updates where that computes the same "
                   "(a step that cannot fault, no sampled row is the new one); results are bit-identical",
}


# --- the settings, in four sections --------------------------------------------------------------------
# Each section is a pydantic dataclass: types and ranges are checked from its annotations when a
# config is built (strict: "300" is no whole number, 1 no boolean; floats finite). What needs
# several fields or a registry (a task's name, a profile, the learner's combinations) is `validate`'s.
# The env section is the env's own record, twin.env_config.EnvConfig: its settings are defined there
# once, for make_env, the env worker and the command line's flags alike.
Amount = Annotated[int, Field(ge=0)]
Rate = Annotated[float, Field(gt=0)]


@pydantic_dataclass(config=STRICT)
class AlgorithmConfig:
    """The learner: algorithm, networks, hyperparameters, update path. Identity."""

    algo: str = "td3"
    actor_lr: Rate = 1e-4
    critic_lr: Rate = 1e-3
    batch_size: Count = 32
    buffer_size: Count = 1_000_000
    updates_per_step: Count = 7
    hidden_sizes: Annotated[tuple[Count, ...], Field(min_length=1, strict=False)] = (256, 256)
    gamma: Annotated[float, Field(ge=0, le=1)] = 0.99
    tau: Annotated[float, Field(gt=0, le=1)] = 0.005
    critic_loss: CriticLoss = "l2"
    exploration_noise: NonNegative | None = None
    # The exploration noise's std on the n-th learning step (n = 1 on the first after the random
    # steps): max(exploration_noise_min, exploration_noise * exploration_noise_decay ** n).
    exploration_noise_decay: Annotated[float, Field(gt=0, le=1)] = 1.0
    exploration_noise_min: NonNegative = 0.0
    policy_noise: NonNegative | None = None
    noise_clip: NonNegative | None = None
    policy_delay: Count | None = None
    target_actor: bool | None = None
    alpha_init: Rate | None = None
    alpha_lr: Rate | None = None
    target_entropy: float | None = None
    sac_scale_mapping: str = "biased_softplus_1.0"
    sac_scale_lb: Rate = 1e-4
    profile: str = "standard"  # PROFILES: what from_dict fills in beneath the given settings
    network: Network = "mlp"
    weight_init: WeightInit = "torch"
    td3_actor_loss: TD3ActorLoss = "q1"
    sac_update: SacUpdate = "joint"
    impl: Impl = "fused"
    # a pixel learner's (drqv2) input beside the picture: parts of the vector observation
    # (training.algorithms.drqv2.STATE_PARTS slices them); the others read the whole vector
    pixel_state: Annotated[tuple[PixelStatePart, ...], Field(strict=False)] = ("goal",)


@pydantic_dataclass(config=STRICT)
class ScheduleConfig:
    """How long and what when: the seed, the steps, evaluations, the final test, checkpoints.
    Identity, but for total_steps, which a resumed run may raise to extend it."""

    seed: Amount = 10
    total_steps: Count = 60_000
    exploration_steps: Amount = 1_000
    eval_every_episodes: Count = 10
    eval_episodes: Amount = 1
    final_test_steps: Amount = 1_000
    paper_test_steps: Amount = 1_000  # the paper's own final test (training/run/paper_test.py); 0: none
    checkpoint_every_episodes: Count = 5
    rolling_window_episodes: Count = 20
    twin_monitor: bool = False  # the twin predicts each training episode (training.run.twin_monitor)


@pydantic_dataclass(config=STRICT)
class MachineConfig:
    """Where and how it runs, which computes the same: threads, the env beside the updates, poll
    logs, the backend's port. May change when a run is resumed."""

    num_threads: Count = field(default_factory=default_num_threads)
    overlap_env: bool = True
    log_polls: bool = False  # write every episode's poll log (twin.recording) under <run>/polls/
    backend_options: dict[str, Any] = field(default_factory=dict)


SECTIONS: dict[str, type] = {"env": EnvConfig, "algorithm": AlgorithmConfig, "schedule": ScheduleConfig,
                             "machine": MachineConfig}
IDENTITY_SECTIONS = ("env", "algorithm", "schedule")
GROWS_ON_RESUME = ("total_steps",)  # identity settings a resumed run may change
# Each setting's section, from the sections' own fields (config.json lists them section by section).
FIELD_SECTION: dict[str, str] = {f.name: section for section, cls in SECTIONS.items() for f in dataclasses.fields(cls)}


class TrainConfig:
    """Every setting of one training run, in four sections (`env`, `algorithm`, `schedule`,
    `machine`); each setting reads flat too (`cfg.batch_size` is `cfg.algorithm.batch_size`), and
    files hold the flat table. Built from flat settings (`TrainConfig(algo="sac", seed=3)`) or from
    sections; immutable: `replace(**settings)` makes a changed copy. `resolved()` fills the
    per-algorithm defaults and validates."""

    __slots__ = tuple(SECTIONS)

    def __init__(self, env: EnvConfig | None = None, algorithm: AlgorithmConfig | None = None,
                 schedule: ScheduleConfig | None = None, machine: MachineConfig | None = None, *,
                 origin: str = "config", **settings: Any) -> None:
        given = {"env": env, "algorithm": algorithm, "schedule": schedule, "machine": machine}
        unknown = sorted(set(settings) - set(FIELD_SECTION))
        if unknown:
            raise ValueError(f"{origin}: unknown setting(s) {', '.join(unknown)}; "
                             f"valid settings: {', '.join(sorted(FIELD_SECTION))}")
        for name, cls in SECTIONS.items():
            mine = {k: v for k, v in settings.items() if FIELD_SECTION[k] == name}
            if given[name] is not None:
                mine = {**dataclasses.asdict(given[name]), **mine}
            try:
                section = cls(**mine)
            except ValidationError as exc:
                raise ValueError(one_line(exc, mine, origin, _OWN_WORDS)) from None
            object.__setattr__(self, name, section)

    def __getattr__(self, name: str) -> Any:
        section = FIELD_SECTION.get(name)
        if section is None:
            raise AttributeError(f"TrainConfig has no setting {name!r}")
        return getattr(object.__getattribute__(self, section), name)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"a TrainConfig is immutable: cfg.replace({name}=...) makes a changed copy")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, TrainConfig) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return f"TrainConfig({', '.join(f'{k}={v!r}' for k, v in self.to_dict().items())})"

    def __reduce__(self) -> tuple:  # pickling (Ray tasks, subprocesses): rebuilt from the flat table
        return (_from_flat, (self.to_dict(),))

    def replace(self, **settings: Any) -> "TrainConfig":
        """A copy with the given settings changed (flat names)."""
        return TrainConfig(**{**self.to_dict(), **settings})

    def identity(self) -> dict[str, Any]:
        """What makes the run the run: the env, algorithm and schedule sections (less what may
        grow on resume). A resumed run must have the same; the machine may differ."""
        return {k: v for k, v in self.to_dict().items()
                if FIELD_SECTION[k] in IDENTITY_SECTIONS and k not in GROWS_ON_RESUME}

    def resolved(self) -> "TrainConfig":
        """A copy with every open value filled from the algorithm's defaults, then validated."""
        values = self.to_dict()
        for key, default in algo_defaults(self.algo).items():
            if values[key] is None:
                values[key] = default
            elif default is None:
                raise ValueError(f"{key} does not apply to {self.algo}; leave it out of the config")
        cfg = TrainConfig(**values)
        cfg.validate()
        return cfg

    def exploration_noise_at(self, steps_done: int) -> float | None:
        """The exploration noise's std for the step that follows `steps_done` training steps (None
        for SAC, which samples its policy instead). Constant unless exploration_noise_decay < 1. A
        closed form of the step count, so a resumed run needs no state for it (the paper-acting test,
        training.run.evaluate.PaperActingPolicy, multiplies step by step as the paper's code did)."""
        if self.exploration_noise is None:
            return None
        n = max(0, int(steps_done) - self.exploration_steps + 1)
        return max(self.exploration_noise_min, self.exploration_noise * self.exploration_noise_decay**n)

    def validate(self) -> None:
        """What the sections' types cannot say: names from registries, and settings that depend on
        each other (ValueErrors naming the setting and the valid choices)."""
        self.env.check_names()  # the task and the task definition (ValueErrors naming the valid ones)
        self._validate_learner()
        self._validate_pixels()
        if self.params or self.randomize:
            # twin.sim loads MuJoCo: only a config that changes the twin needs it here
            from twin.sim.overlay import ParamOverlay
            from twin.sim.randomize import Randomization

            ParamOverlay.from_table(self.params, "params")  # names a bad key, unit or value
            Randomization.from_table(self.randomize, "randomize")
            if not load_backend_class(self.backend).simulates:
                which = "params (a parameter overlay)" if self.params else "randomize (domain randomisation)"
                raise ValueError(
                    f"{which} changes a simulated twin, and the {self.backend} backend does not simulate: leave "
                    "--params/--randomize out (for a virtual rig, give --params to `gripper-twin virtual-rig`)"
                )
        if self.buffer_size < self.batch_size:
            raise ValueError(f"buffer_size ({self.buffer_size}) must hold at least one batch ({self.batch_size})")

    def _validate_pixels(self) -> None:
        """Pictures observed and a learner that reads them go together (training.algorithms.drqv2)."""
        pictures, reader = "pixels" in self.observe, reads_pixels(self.algo)
        if pictures and not reader:
            raise ValueError(f"observe 'pixels' trains a learner that reads pictures (--algo drqv2); {self.algo} "
                             "reads the vector observation: leave pixels out of --observe, or give --algo drqv2")
        if reader and not pictures:
            raise ValueError(f"--algo {self.algo} learns from the rig camera's pictures: add --observe pixels")

    def _validate_learner(self) -> None:
        profile_values(self.profile, self.algo)
        if self.td3_actor_loss != "q1" and self.algo != "td3":
            raise ValueError(f"td3_actor_loss is TD3's; leave it out for {self.algo}")
        if self.sac_update != "joint" and self.algo != "sac":
            raise ValueError(f"sac_update is SAC's; leave it out for {self.algo}")
        fused_has = {"network": "mlp", "weight_init": "torch", "td3_actor_loss": "q1", "sac_update": "joint"}
        needs = [f"{k} = {getattr(self, k)!r}" for k, v in fused_has.items() if getattr(self, k) != v]
        if self.sac_scale_mapping == CLAMPED_EXP:
            needs.append(f"sac_scale_mapping = {CLAMPED_EXP!r}")
        if needs and self.impl != "torchrl":
            raise ValueError(f"{', '.join(needs)} trains on the TorchRL update path only: add impl = \"torchrl\" "
                             "(--impl torchrl; --profile lab sets it), or leave those settings out")

    # --- files --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The flat table of every setting, in config.json's order (hidden_sizes a list)."""
        d = {name: getattr(getattr(self, section), name) for name, section in FIELD_SECTION.items()}
        d["hidden_sizes"] = list(d["hidden_sizes"])
        d["observe"] = list(d["observe"])
        d["pixel_state"] = list(d["pixel_state"])
        return d

    def write(self, path: Path) -> None:
        """config.json: every value used, and where each came from."""
        doc = {"config": self.to_dict(), "task_definition": get_task_def(self.task_def).to_dict(), "sources": SOURCES}
        atomic_write_text(Path(path), json.dumps(doc, indent=2, sort_keys=False) + "\n")

    @classmethod
    def from_dict(cls, values: dict[str, Any], origin: str = "config") -> "TrainConfig":
        """From a flat table of settings (a file's), the profile's values beneath the given ones."""
        values = _from_before_task_defs(values, origin)
        unknown = sorted(set(values) - set(FIELD_SECTION))
        if unknown:
            raise ValueError(f"{origin}: unknown setting(s) {', '.join(unknown)}; "
                             f"valid settings: {', '.join(sorted(FIELD_SECTION))}")
        try:
            beneath = profile_values(str(values.get("profile", "standard")), str(values.get("algo", "td3")))
        except ValueError as exc:
            raise ValueError(f"{origin}: {exc}") from None
        values = {**beneath, **values}
        values = {k: _normalise(v, _FIELD_TYPES[k]) for k, v in values.items()}
        return cls(origin=origin, **values)

    @classmethod
    def read(cls, path: Path) -> "TrainConfig":
        """Read a .json (a run's config.json, or a flat dict) or .toml file of settings."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file {path} does not exist")
        return cls.from_dict(read_settings(path), origin=str(path))


def check_resumes(saved: TrainConfig, cfg: TrainConfig, root: Path) -> None:
    """The rule of resuming, in one place: `cfg` may continue the run in `root`, recorded as `saved`,
    where its identity is the same (the machine section may differ, and total_steps grow); a
    ValueError naming each difference otherwise. (The command line builds such a `cfg` from the
    run's own config.json: training.commands.config_from_args.)"""
    have, mine = saved.resolved().identity(), cfg.identity()
    diff = {k: (have[k], mine[k]) for k in mine if mine[k] != have[k]}
    if diff:
        detail = ", ".join(f"{k}: run has {a!r}, asked {b!r}" for k, (a, b) in diff.items())
        raise ValueError(f"--resume with other settings than the run in {root} ({detail}); "
                         "leave them out to continue the run as configured")


def _from_flat(values: dict[str, Any]) -> TrainConfig:
    return TrainConfig(**{k: _normalise(v, _FIELD_TYPES[k]) for k, v in values.items()})


def read_settings(path: Path) -> dict[str, Any]:
    """The table of settings in a .json or .toml file (a run's config.json: its "config" table).
    A file that does not parse, or holds anything but a table, is a ValueError naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    if path.suffix not in (".toml", ".json"):
        raise ValueError(f"config file {path}: use a .json or .toml file")
    try:
        text = path.read_text(encoding="utf-8")
        values = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"config file {path} is not valid {path.suffix[1:].upper()} ({exc}): fix or replace it") from exc
    if isinstance(values, dict) and isinstance(values.get("config"), dict):
        values = values["config"]  # a run's config.json
    if not isinstance(values, dict):
        raise ValueError(f"config file {path} must hold a table of settings (name = value), "
                         f"not a {type(values).__name__}")
    return values


def load_overrides(path: Path | None) -> dict[str, Any]:
    """The settings a --config file sets (validated names and types), as a plain dict. A file from
    before task definitions (an older run's config.json, `eps_deg` / `reward_rule`) is read as
    `--resume` reads it (`_from_before_task_defs`): it sets the task_def those named."""
    if path is None:
        return {}
    raw = _from_before_task_defs(read_settings(path), str(path))
    cfg = TrainConfig.from_dict(raw, origin=str(path))
    return {k: getattr(cfg, k) for k in raw}


def check_profile_against_file(profile: str | None, algo: str, file_values: dict[str, Any], path: Path | None) -> None:
    """--profile P with a --config file that sets P's own settings otherwise: the file wins (a run's
    config.json fixes every learner value), so the run would be recorded as P and train the file's
    learner. An error naming both; single flags still override a profile on purpose."""
    if profile is None or not file_values:
        return
    mine = profile_values(profile, algo)
    clash = {k: (mine[k], file_values[k]) for k in mine if k in file_values and file_values[k] != mine[k]}
    if clash:
        detail = ", ".join(f"{k}: profile {a!r}, file {b!r}" for k, (a, b) in sorted(clash.items()))
        raise ValueError(f"--profile {profile} and --config {path} contradict each other ({detail}): the file's values "
                         f"would train and the record would say {profile}; leave out --profile to train the file's "
                         "learner, or remove those settings from the file")


_FIELD_TYPES: dict[str, Any] = {name: hint for cls in SECTIONS.values()
                                 for name, hint in typing.get_type_hints(cls).items()}


def _from_before_task_defs(values: dict[str, Any], origin: str) -> dict[str, Any]:
    """Settings written before task definitions existed (`eps_deg`, `reward_rule`; every such run's
    config.json has both) name the definition they ran under: "strict" or "strict-goal-first"."""
    if "eps_deg" not in values and "reward_rule" not in values:
        return values
    values = dict(values)
    eps, rule = values.pop("eps_deg", 5.0), values.pop("reward_rule", "paper")
    if eps != 5.0:
        raise ValueError(f"{origin}: eps_deg = {eps} has no task definition (the strict ones use 5 deg); "
                         "choose one with task_def (twin/task_def.py)")
    try:
        legacy = legacy_task_def(str(rule))
    except ValueError as exc:
        raise ValueError(f"{origin}: {exc}") from None
    if values.setdefault("task_def", legacy) != legacy:
        raise ValueError(f"{origin}: reward_rule = {rule!r} is the definition {legacy!r}, but task_def is "
                         f"{values['task_def']!r}: give only task_def")
    return values


def _normalise(value: Any, hint: Any) -> Any:
    """File values in the field's Python form: JSON's 6e4 for an int, a list for hidden_sizes."""
    base = _base_type(hint)
    if base is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if typing.get_origin(base) is tuple and isinstance(value, list):
        return tuple(value)
    return value


def _base_type(hint: Any) -> Any:
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0]
    return hint


# a setting's own words where pydantic's would mislead (twin.env_config.one_line)
_OWN_WORDS = {"hidden_sizes": "must be a list of whole numbers, e.g. [256, 256]"}
