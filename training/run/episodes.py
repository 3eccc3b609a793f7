"""Episodes without learning -- the periodic evaluations, the final test, `gripper-twin evaluate` --
as free functions of an env and a policy.

Every episode starts with `env.set_seed(episode_seed(run seed, kind, index))`; in sim that also
restarts the physics from its connect state (SimBackend.seed), so an episode does not depend on
what ran before it: an evaluation does not shift the training stream, and a resumed run replays
exactly what an uninterrupted one does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from training.io import TEST_COLUMNS, TEST_STEP_COLUMNS, CsvLog
from training.timing import Timer
from twin.recording import PollRecorder, recording_meta
from twin.units import angular_distance_deg

KIND_TRAIN, KIND_EVAL, KIND_TEST, KIND_PAPER_TEST = 0, 1, 2, 3
KIND_NAMES = ("train", "eval", "test", "paper-test")


class Policy(Protocol):
    def act(self, obs: torch.Tensor, explore: bool) -> torch.Tensor: ...


def policy_obs(td: Any) -> Any:
    """What a policy acts on in an env state `td`: its vector "observation", or, where the env gives
    pictures ("pixels", observe=("pixels",)), a TensorDict of the two (a pixel learner's input,
    training.algorithms.drqv2; the image replay stores it, training.algorithms.image_replay)."""
    if "pixels" in td.keys():
        return td.select("observation", "pixels")
    return td["observation"]


def episode_seed(run_seed: int, kind: int, index: int) -> int:
    """A 32-bit env seed for episode `index` of `kind` (train / eval / test), independent of history."""
    return int(np.random.SeedSequence([int(run_seed), kind, int(index)]).generate_state(1)[0])


@dataclass
class EpisodeResult:
    ret: float = 0.0
    length: int = 0
    success: bool = False
    fault: bool = False
    ended: bool = False  # the env said done (success, or its own end), not the caller's step limit
    final_error_deg: float = float("nan")
    goal_deg: float = float("nan")
    # the valve angle at the reset and after each good step, and each step's reward (for rescoring a
    # test under another task definition: training/reports/rescore.py)
    valve_deg: list[float] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)

    def add_reset(self, td: Any) -> None:
        if "valve_angle_deg" in td.keys():
            self.valve_deg.append(float(td["valve_angle_deg"]))
            self.goal_deg = float(td["goal_angle_deg"])

    def add_step(self, nxt: Any) -> None:
        """Count one good step of the episode: its reward, success and the valve's distance from
        the goal after it (twin.units.angular_distance_deg, where the env reports the angles)."""
        self.length += 1
        self.ret += float(nxt["reward"])
        self.success = bool(nxt["success"])
        self.rewards.append(float(nxt["reward"]))
        if "valve_angle_deg" in nxt.keys() and "goal_angle_deg" in nxt.keys():
            self.valve_deg.append(float(nxt["valve_angle_deg"]))
            self.final_error_deg = float(angular_distance_deg(float(nxt["valve_angle_deg"]),
                                                              float(nxt["goal_angle_deg"])))


@dataclass
class PollLogs:
    """--log-polls: each episode's poll log in `root/<kind>-<index>/` (gripper-twin calibrate reads them)."""

    root: Path
    backend: str  # the config's backend name, recorded in each log's meta.json
    params: dict[str, Any]

    def start(self, env: Any) -> Any:
        """A PollRecorder on the env's backend, recording only what the episode reads anyway (no
        extra valve or load reads on the rig's bus); None for an env without a backend."""
        backend = getattr(env, "backend", None)
        if backend is None:
            return None
        return PollRecorder(read_valve_each_poll=False, read_loads=False).attach(backend)

    def save(self, env: Any, recorder: Any, kind: int, index: int) -> None:
        recorder.detach()
        meta = recording_meta(env.backend, self.backend, "episode", self.params)
        recorder.recording(meta).save(self.root / f"{KIND_NAMES[kind]}-{index:06d}")


def start_episode(env: Any, seed: int, polls: PollLogs | None = None,
                  recorder_of: Any = None) -> tuple[Any, Any]:
    """Seed and reset the env; with poll logs (or `recorder_of(env)`, the twin monitor's), the
    recorder starts between the two: the seed may rebuild the twin (a randomised episode), the
    homing and valve reset belong to the episode. Returns (the reset's env state, the recorder or None)."""
    env.set_seed(seed)
    recorder = polls.start(env) if polls is not None else (recorder_of(env) if recorder_of is not None else None)
    return env.reset(), recorder


def run_episode(env: Any, policy: Policy, run_seed: int, kind: int, index: int, max_steps: int,
                explore: bool = False, timer: Timer | None = None, polls: PollLogs | None = None) -> EpisodeResult:
    """One episode without learning (an evaluation or a test): act, step, until it ends or a step
    faults (no transition; the episode ends, flagged). `timer` gets its env and acting seconds."""
    timer = timer if timer is not None else Timer()
    res = EpisodeResult()
    t0 = timer.now()
    td, recorder = start_episode(env, episode_seed(run_seed, kind, index), polls)
    res.add_reset(td)
    timer.add("env", timer.now() - t0)
    for _ in range(max_steps):
        t0 = timer.now()
        td["action"] = policy.act(policy_obs(td), explore=explore)
        t1 = timer.now()
        timer.add("acting", t1 - t0)
        td = env.step(td)
        timer.add("env", timer.now() - t1)
        nxt = td["next"]
        if bool(nxt["fault"]):
            res.fault = True
            break
        res.add_step(nxt)
        if bool(nxt["done"]):
            res.ended = True
            break
        td = nxt
    if recorder is not None:
        polls.save(env, recorder, kind, index)
    return res


class TestStepLog:
    """`<test>_steps.csv` beside a test's CSV: each episode's valve angle after the reset (step 0)
    and after every step, with the goal and the step's reward (training/reports/rescore.py reads it)."""

    def __init__(self, csv_path: Path) -> None:
        self.log = CsvLog.fresh(csv_path.with_name(csv_path.stem + "_steps.csv"), TEST_STEP_COLUMNS)

    def episode(self, k: int, res: EpisodeResult) -> None:
        self.log.append_rows([(k, step, f"{valve:.4f}", f"{res.goal_deg:.4f}",
                               f"{res.rewards[step - 1]:.6g}" if step else "")
                              for step, valve in enumerate(res.valve_deg)])

    def __enter__(self) -> "TestStepLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.log.close()


def run_test(env: Any, policy: Policy, run_seed: int, n_episodes: int, max_steps: int, csv_path: Path,
             timer: Timer | None = None, polls: PollLogs | None = None) -> dict[str, Any]:
    """A test: `n_episodes` test episodes with the deterministic policy, written to `csv_path` and
    its per-step valve angles to `<csv_path stem>_steps.csv`; returns the summary of it."""
    if n_episodes == 0:
        return {"episodes": 0, "success_rate": None}
    results = []
    with CsvLog.fresh(csv_path, TEST_COLUMNS) as out, TestStepLog(csv_path) as per_step:
        for k in range(n_episodes):
            res = run_episode(env, policy, run_seed, KIND_TEST, k, max_steps, timer=timer, polls=polls)
            results.append(res)
            out.append((k, f"{res.ret:.6g}", int(res.success), res.length, int(res.fault), f"{res.final_error_deg:.3f}"))
            per_step.episode(k, res)
    valid = [r for r in results if not r.fault]
    rate = sum(r.success for r in valid) / len(valid) if valid else None
    return {
        "episodes": n_episodes,
        "steps": sum(r.length for r in results),
        "fault_episodes": n_episodes - len(valid),
        "successes": sum(r.success for r in valid),
        "success_rate": rate,
        "mean_return": float(np.mean([r.ret for r in valid])) if valid else None,
        "mean_reward_per_step": float(np.mean([r.ret / r.length for r in valid if r.length])) if valid else None,
    }
