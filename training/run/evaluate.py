"""`gripper-twin evaluate RUN_DIR`: the final test (deterministic last policy) again, on any backend.

`--protocol paper` is the paper's own final test instead (training/run/paper_test.py: the lab's
`evaluate_at_end`, the best policy acting as the lab's code acted, 1000 steps, success over the
last <= 100 episodes), the one every run also writes as paper_test.csv.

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
import logging
from pathlib import Path
from typing import Any


from training.config import TEST_POLICIES, TEST_PROTOCOLS, TrainConfig
from training.io import atomic_write_text
from training.run.env_factory import default_env_factory
from training.run.episodes import KIND_TEST, PollLogs, run_test
from training.run.loop import load_agent_from_run
from training.run.paper_test import (  # noqa: F401 - PaperActingNoise: evaluate's name for it too
    PAPER_TEST_POLICY, PaperActingNoise, PaperActingPolicy, run_paper_test,
)
from training.run.run_lock import RunLock
from twin.recording import PollRecorder, VideoWriter, render_recording
from twin.servo_io import AfterWait

log = logging.getLogger(__name__)


def evaluate_stem(run_cfg: TrainConfig, backend: str, steps: int, seed: int | None = None, label: str | None = None,
                  task_def: str | None = None, protocol: str = "deterministic", policy: str | None = None) -> str:
    """The file stem of an evaluation of the run configured by `run_cfg`:
    evaluate-<backend>[-<label>][-<task_def>][-<protocol>][-best|-last][-<steps>steps][-seed<seed>].
    Each part is there only where the test differs from the run's own test (its task definition,
    the deterministic protocol of the last policy, or the paper's of the best one, its test's
    steps: final_test_steps, paper_test_steps for the paper protocol, and its seed), so two tests
    that differ never share a file, and the run's own test again is evaluate-<backend>.csv."""
    policy = policy or (PAPER_TEST_POLICY if protocol == "paper" else "last")
    name = f"evaluate-{backend}" + (f"-{label}" if label else "")
    name += f"-{task_def}" if task_def is not None and task_def != run_cfg.task_def else ""
    name += f"-{protocol}" if protocol != "deterministic" else ""
    if protocol == "paper":  # the paper's test is of the best policy; say so only when it is not
        name += "-last" if policy != PAPER_TEST_POLICY else ""
    else:
        name += "-best" if policy == "best" else ""
    own_steps = run_cfg.paper_test_steps if protocol == "paper" else run_cfg.final_test_steps
    name += f"-{steps}steps" if steps != own_steps else ""
    name += f"-seed{seed}" if seed is not None and seed != run_cfg.seed else ""
    return name


def evaluate_run(run_dir: Path, steps: int = 1000, backend: str | None = None, seed: int | None = None,
                 backend_options: dict[str, Any] | None = None,
                 params: dict[str, Any] | None = None, label: str | None = None,
                 video: Path | None = None, video_s: float = 120.0, log_polls: bool = False,
                 protocol: str = "deterministic", policy: str | None = None, task_def: str | None = None,
                 allow_older_checkpoint: bool = False) -> dict[str, Any]:
    """Run `steps // max_episode_steps` test episodes with the run's newest checkpointed policy
    (`policy` "last", the default but for the paper protocol), or with the best policy that
    checkpoint kept ("best", the paper protocol's default); the paper protocol plays episodes until
    `steps` steps are used (training/run/paper_test.py). A run without a checkpoint is tested from
    its policy.pt (training/run/policy_file.py).

    In sim with the run's own seed this reproduces the run's final test episode for episode.
    Writes evaluate-<backend>[-<label>].csv and .json into the run folder and returns the summary
    (`label`: e.g. the name of the parameter overlay the twin was evaluated with; a `protocol` other
    than "deterministic" adds its name to the file names; so does a `task_def` other than the run's,
    twin.task_def, the reward, success test and step rule the test runs under, and `steps` or a
    `seed` other than the run's own test's: `evaluate_stem`; a result of the same test is replaced,
    said in the log). It tests the run's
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
    if policy is None:
        policy = PAPER_TEST_POLICY if protocol == "paper" else "last"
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
    name = evaluate_stem(cfg, eval_cfg.backend, steps, seed=eval_cfg.seed, label=label,
                         task_def=eval_cfg.task_def, protocol=protocol, policy=policy)
    if (run_dir / f"{name}.json").exists():  # never silently: the same test's earlier result goes
        log.warning("%s: replacing the earlier %s.json/.csv, a test of the same policy, steps and seed "
                    "(in sim it repeats episode for episode; on a rig it is a new measurement)", run_dir, name)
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
        if protocol == "paper":
            result = run_paper_test(env, acting, eval_cfg.seed, run_dir / f"{name}.csv", steps,
                                    eval_cfg.max_episode_steps, polls=polls)
        else:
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
