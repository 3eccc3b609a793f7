"""`gripper-twin evaluate RUN_DIR`: the final test (deterministic last policy) again, on any backend.

`--protocol paper-acting` tests the same policy acting the way the paper's own code acted in its
final 1000-step evaluation (UoA-CARES/gripper_gym, `GripperTrainer.evaluate_at_end`, September
2023, with UoA-CARES/cares_reinforcement_learning of that month; docs/sources.md, "The paper's
code"): TD3 with Gaussian action noise whose scale keeps decaying (`PaperActingNoise`), SAC
sampling its stochastic policy, DDPG deterministic. This project's final test is deterministic for
all three. The paper's table of final success rates came from the noisy way of acting.

That code tested the policy saved at the step where a training episode's running return beat every
earlier one (its `best_` model), not the last policy: `--policy best` tests the one a run kept in
the same way (training/run/best.py; runs trained before it was kept have none).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from training.config import TEST_POLICIES, TEST_PROTOCOLS
from training.io import atomic_write_text
from training.run.env_factory import default_env_factory
from training.run.episodes import KIND_TEST, PollLogs, run_test
from training.run.loop import load_agent_from_run
from training.run.run_lock import RunLock
from twin.recording import PollRecorder, VideoWriter, render_recording
from twin.servo_io import AfterWait


@dataclass(frozen=True)
class PaperActingNoise:
    """TD3's action noise in the paper's code, final evaluation included: before each action the
    scale becomes max(min_noise, scale * noise_decay), starting from noise_scale (so the first
    action already has 0.1 * 0.9999). The values are the lab's example learning configuration
    (gripper_gym `scripts/config_examples/learning_config_example.json`); the paper prints none."""

    noise_scale: float = 0.1
    noise_decay: float = 0.9999
    min_noise: float = 0.01


class PaperActingPolicy:
    """Acts as the paper's code acted in its final evaluation (see the module docstring): TD3 the
    deterministic action plus N(0, sigma_t) noise, clipped to [-1, 1], sigma_t decaying over the
    whole test and not reset between episodes; SAC a sample of its policy; DDPG its deterministic
    action. Seeded, so a rerun repeats."""

    def __init__(self, agent: Any, algo: str, seed: int, noise: PaperActingNoise = PaperActingNoise()) -> None:
        self.agent, self.algo, self.noise = agent, algo, noise
        self.sigma = noise.noise_scale
        self.gen = torch.Generator().manual_seed(int(seed))
        if algo == "sac":
            agent.gen.manual_seed(int(seed))  # SAC's samples come from its own generator

    def act(self, obs: torch.Tensor, explore: bool = False) -> torch.Tensor:
        if self.algo == "sac":
            return self.agent.act(obs, explore=True)
        a = self.agent.act(obs, explore=False)
        if self.algo != "td3":
            return a
        # step by step, as the paper's code did (TrainConfig.exploration_noise_at is the closed form
        # training needs for resume; the two differ in the last bits)
        self.sigma = max(self.noise.min_noise, self.sigma * self.noise.noise_decay)
        return (a + self.sigma * torch.randn(a.shape, generator=self.gen)).clamp_(-1.0, 1.0)


def evaluate_run(run_dir: Path, steps: int = 1000, backend: str | None = None, seed: int | None = None,
                 backend_options: dict[str, Any] | None = None,
                 params: dict[str, Any] | None = None, label: str | None = None,
                 video: Path | None = None, video_s: float = 120.0, log_polls: bool = False,
                 protocol: str = "deterministic", policy: str = "last", task_def: str | None = None,
                 allow_older_checkpoint: bool = False) -> dict[str, Any]:
    """Run `steps // max_episode_steps` test episodes with the run's newest checkpointed policy
    (`policy` "last"), or with the best policy that checkpoint kept ("best").

    In sim with the run's own seed this reproduces the run's final test episode for episode.
    Writes evaluate-<backend>[-<label>].csv and .json into the run folder and returns the summary
    (`label`: e.g. the name of the parameter overlay the twin was evaluated with; a `protocol` other
    than "deterministic" adds its name to the file names; so does a `task_def` other than the run's,
    twin.task_def, the reward, success test and step rule the test runs under). It tests the run's
    checkpoint.pt, or stops if that is damaged; `allow_older_checkpoint` lets it test
    checkpoint.prev.pt instead, and the output names the file it tested. `video`: an .mp4
    of the first `video_s` seconds of the test, rendered headless: the twin itself in sim; on a rig,
    the twin replaying the poll log of the test (where sim and rig part ways is where they differ).
    """
    run_dir = Path(run_dir)
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    if protocol not in TEST_PROTOCOLS:
        raise ValueError(f"unknown test protocol {protocol!r}: use one of {', '.join(TEST_PROTOCOLS)}")
    if policy not in TEST_POLICIES:
        raise ValueError(f"unknown policy {policy!r}: use one of {', '.join(TEST_POLICIES)}")
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"{run_dir} is not a training run (no config.json)")
    with RunLock(run_dir).acquire("evaluate"):  # one writer per run folder (a training there is refused)
        return _evaluate(run_dir, steps, backend, seed, backend_options, params, label, video, video_s,
                         log_polls, protocol, policy, task_def, allow_older_checkpoint)


def _evaluate(run_dir: Path, steps: int, backend: str | None, seed: int | None,
              backend_options: dict[str, Any] | None, params: dict[str, Any] | None, label: str | None,
              video: Path | None, video_s: float, log_polls: bool, protocol: str, policy: str,
              task_def: str | None, allow_older_checkpoint: bool) -> dict[str, Any]:
    cfg, agent, payload = load_agent_from_run(run_dir, newest_only=not allow_older_checkpoint)
    best = None
    if policy == "best":
        best = payload.get("best_policy")
        if best is None or best.get("policy") is None:
            raise ValueError(f"{run_dir} keeps no best policy: its checkpoint predates them (they are kept since "
                             "training.run.best) or no training step has run; test its last one (--policy last)")
        agent.load_policy(best["policy"])
    changes: dict[str, Any] = {}
    if backend is not None and backend != cfg.backend:
        changes["backend"] = backend
        changes["backend_options"] = dict(backend_options or {})
    elif backend_options:
        changes["backend_options"] = {**cfg.backend_options, **backend_options}
    if seed is not None:
        changes["seed"] = seed
    if task_def is not None and task_def != cfg.task_def:
        changes["task_def"] = task_def
    if params is not None:
        changes["params"] = params  # another build of the twin than the one the policy trained on
    elif "backend" in changes:
        changes["params"] = {}  # the run's overlay described its twin, not the other backend
    changes["randomize"] = {}  # a policy is tested on one twin (or rig), not on a randomised one
    changes["log_polls"] = bool(log_polls)
    eval_cfg = cfg.replace(**changes)
    eval_cfg.validate()
    acting = agent if protocol == "deterministic" else PaperActingPolicy(agent, cfg.algo, eval_cfg.seed)
    env = default_env_factory(eval_cfg, None)
    n = max(1, steps // eval_cfg.max_episode_steps)
    name = f"evaluate-{eval_cfg.backend}" + (f"-{label}" if label else "")
    name += f"-{eval_cfg.task_def}" if "task_def" in changes else ""
    name += f"-{protocol}" if protocol != "deterministic" else ""
    name += "-best" if policy == "best" else ""
    polls = PollLogs(run_dir / "polls" / name, eval_cfg.backend, eval_cfg.params) if log_polls else None
    recorder = frames = None
    if video is not None:
        backend = env.backend
        if backend.simulates:
            frames = VideoWriter(video, max_s=video_s)
            film = backend.add_io_wrapper(lambda io: AfterWait(io, lambda _s: frames.tick(backend.sim)))
        else:
            recorder = PollRecorder().attach(backend)
    try:
        result = run_test(env, acting, eval_cfg.seed, n, eval_cfg.max_episode_steps, run_dir / f"{name}.csv",
                          polls=polls)
    finally:
        if frames is not None:
            backend.remove_io_wrapper(film)
            frames.close()
        if recorder is not None:
            recorder.detach()
        env.close()
    if recorder is not None:
        render_recording(recorder.recording({"rig": backend.rig.to_dict()}), video, max_s=video_s)
    result.update({
        "run_dir": str(run_dir), "backend": eval_cfg.backend, "seed": eval_cfg.seed, "algo": cfg.algo,
        "task": cfg.task, "checkpoint_steps": payload["counters"]["total_steps"],
        "checkpoint": payload["loaded_from"], "episode_kind": KIND_TEST,
        "params": eval_cfg.params, "protocol": protocol, "policy": policy, "task_def": eval_cfg.task_def,
    })
    if best is not None:
        result["best_policy"] = {"return": best["return"], "steps": best["steps"], "episode": best["episode"]}
    atomic_write_text(run_dir / f"{name}.json", json.dumps(result, indent=2) + "\n")
    return result
