"""`gripper-twin evaluate RUN_DIR`: the final test (deterministic last policy) again, on any backend."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from training.io import atomic_write_text
from training.run.env_factory import default_env_factory
from training.run.loop import KIND_TEST, Trainer, load_agent_from_run, run_test


def evaluate_run(run_dir: Path, steps: int = 1000, backend: str | None = None, seed: int | None = None,
                 backend_options: dict[str, Any] | None = None,
                 params: dict[str, Any] | None = None, label: str | None = None,
                 video: Path | None = None, video_s: float = 120.0, log_polls: bool = False) -> dict[str, Any]:
    """Run `steps // max_episode_steps` test episodes with the run's newest checkpointed policy.

    In sim with the run's own seed this reproduces the run's final test episode for episode.
    Writes evaluate-<backend>[-<label>].csv and .json into the run folder and returns the summary
    (`label`: e.g. the name of the parameter overlay the twin was evaluated with). `video`: an .mp4
    of the first `video_s` seconds of the test, rendered headless: the twin itself in sim; on a rig,
    the twin replaying the poll log of the test (where sim and rig part ways is where they differ).
    """
    run_dir = Path(run_dir)
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    cfg, agent, payload = load_agent_from_run(run_dir)
    changes: dict[str, Any] = {}
    if backend is not None and backend != cfg.backend:
        changes["backend"] = backend
        changes["backend_options"] = dict(backend_options or {})
    elif backend_options:
        changes["backend_options"] = {**cfg.backend_options, **backend_options}
    if seed is not None:
        changes["seed"] = seed
    if params is not None:
        changes["params"] = params  # another build of the twin than the one the policy trained on
    elif "backend" in changes:
        changes["params"] = {}  # the run's overlay described its twin, not the other backend
    changes["randomize"] = {}  # a policy is tested on one twin (or rig), not on a randomised one
    changes["log_polls"] = bool(log_polls)
    eval_cfg = dataclasses.replace(cfg, **changes)
    eval_cfg.validate()
    trainer = Trainer(eval_cfg, run_dir, resume=True, progress=False)
    trainer.agent = agent
    trainer.env = default_env_factory(eval_cfg, None)
    n = max(1, steps // eval_cfg.max_episode_steps)
    name = f"evaluate-{eval_cfg.backend}" + (f"-{label}" if label else "")
    trainer.poll_log_dir = run_dir / "polls" / name  # --log-polls
    recorder = frames = None
    if video is not None:
        from twin.recording import PollRecorder, VideoWriter

        backend = trainer.env.backend
        if backend.simulates:
            frames = VideoWriter(video, max_s=video_s)
            wait, sim = backend._wait_s, backend.sim

            def wait_and_film(duration_s: float) -> None:
                wait(duration_s)
                frames.tick(sim)

            backend._wait_s = wait_and_film
        else:
            recorder = PollRecorder().attach(backend)
    try:
        result = run_test(trainer, n, run_dir / f"{name}.csv")
    finally:
        if frames is not None:
            frames.close()
        if recorder is not None:
            recorder.detach()
        trainer.close()
    if recorder is not None:
        from twin.recording import render_recording

        render_recording(recorder.recording({"rig": backend.rig.to_dict()}), video, max_s=video_s)
    result.update({
        "run_dir": str(run_dir), "backend": eval_cfg.backend, "seed": eval_cfg.seed, "algo": cfg.algo,
        "task": cfg.task, "checkpoint_steps": payload["counters"]["total_steps"], "episode_kind": KIND_TEST,
        "params": eval_cfg.params,
    })
    atomic_write_text(run_dir / f"{name}.json", json.dumps(result, indent=2) + "\n")
    return result
