"""Learners by name: the built-in TD3, DDPG and SAC, and any a lab brings.

A learner from another package trains by name, as a backend does (twin.backend): declare it in
that package's `pyproject.toml`,

    [project.entry-points."gripper_twin.learners"]
    my-td3 = "my_lab.learners:MyTD3"

and `gripper-twin train --algo my-td3`. For a quick try without packaging, `--algo
my_lab.learners:MyTD3` (a module on the import path and a class in it) works too.

The class implements the agent interface (training.algorithms.agents.Agent) and is built as
`cls(cfg, obs_dim, act_dim, generator)`: `cfg` the run's TrainConfig (its shared settings: gamma,
tau, batch_size, updates_per_step, learning rates, hidden_sizes, ...), `generator` the torch
generator its acting noise and random actions draw from. Its class attribute `defaults` gives
the algorithm-specific settings it takes (keys of training.config.ALGO_DEFAULTS; e.g.
{"exploration_noise": 0.1} to act with the loop's decaying Gaussian noise std in
`exploration_std`); those it leaves out do not apply to it. `training/algorithms/example_learner.py`
is one written in plain torch; `training/algorithms/lab_adapter.py` wraps classes written to the
lab's interface (cares_reinforcement_learning's `select_action_from_policy` / `train_policy`).
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

GROUP = "gripper_twin.learners"
BUILTIN_LEARNERS = ("td3", "ddpg", "sac")  # training.algorithms.agents.make_agent builds these


def learner_names() -> tuple[str, ...]:
    """The built-in learners, then those other packages declare (entry points)."""
    return BUILTIN_LEARNERS + tuple(sorted(ep.name for ep in entry_points(group=GROUP)))


def is_builtin(name: str) -> bool:
    return name in BUILTIN_LEARNERS


def load_learner_class(name: str) -> type:
    """The class of a brought learner: an entry point of `gripper_twin.learners`, or "module:Class"."""
    eps = {ep.name: ep for ep in entry_points(group=GROUP)}
    if name in eps:
        return eps[name].load()
    module_name, sep, attr = name.partition(":")
    if sep and module_name and attr:
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise ValueError(f"learner {name!r}: cannot import module {module_name!r} ({exc}); put it on the "
                             "import path or declare the learner as a gripper_twin.learners entry point") from None
        if not hasattr(module, attr):
            raise ValueError(f"learner {name!r}: module {module_name!r} has no {attr!r}")
        return getattr(module, attr)
    raise ValueError(f"unknown algorithm {name!r}; valid: {', '.join(learner_names())} (or a brought learner "
                     "as package.module:Class; training/algorithms/learners.py says how to declare one)")


def reads_pixels(name: str) -> bool:
    """Whether a learner acts on pictures (its class's `reads_pixels`, e.g. drqv2): its observations
    are TensorDicts of "pixels" and "observation" (training.run.episodes.policy_obs), its replay the
    image replay (training.algorithms.image_replay.replay_for). The built-in learners read vectors."""
    return not is_builtin(name) and bool(getattr(load_learner_class(name), "reads_pixels", False))


def learner_defaults(name: str) -> dict[str, Any]:
    """The algorithm-specific settings a brought learner takes (its class's `defaults`)."""
    defaults = getattr(load_learner_class(name), "defaults", {})
    if not isinstance(defaults, dict):
        raise ValueError(f"learner {name!r}: its `defaults` must be a dict of settings, got {type(defaults).__name__}")
    return dict(defaults)
