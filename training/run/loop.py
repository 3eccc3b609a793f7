"""One training run: its folder, config, agent, replay buffer, logs, checkpoints and summary.

`Trainer` holds a run and everything around its training loop; the loop itself, for one seed or
several in lockstep, is training.run.lockstep's (act, step, store, G updates per env step, after the
1000 random exploration steps; the env beside the updates where that computes the same). Every
10 training episodes one 50-step evaluation episode with the frozen deterministic policy
(`evaluate_now`); a checkpoint every few episodes and at the end; a final test of 1000 steps
(20 episodes) with the last policy (`final_test`). The real rig steps in this process, one thing
after the other, since its steps can fault and a faulted step is followed by no updates.

Reproducibility: every episode starts with `env.set_seed(seed for (run seed, kind, index))`; in
sim that also restarts the physics from its connect state (SimBackend.seed), so episodes do not
depend on what ran before them: an evaluation does not shift the training stream, and a resumed
run replays exactly what an uninterrupted one does. The
agent, the replay buffer and the initial weights use their own seeded torch generators; all of
them are in the checkpoint.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import subprocess
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.algorithms.agents import Agent, make_agent
from training.algorithms.replay import ReplayBuffer
from training.config import TrainConfig, available_cores
from training.versions import lock_differences, package_versions
from training.io import (
    EVAL_COLUMNS,
    TEST_COLUMNS,
    TEST_STEP_COLUMNS,
    TRAIN_COLUMNS,
    CsvLog,
    atomic_write_text,
    prepare_output_dir,
    read_csv,
)
from training.run import checkpoint as ckpt
from training.run.best import BestPolicy
from training.run.run_lock import RunLock
from training.run.env_factory import default_env_factory
from training.timing import Timer
from twin.units import angular_distance_deg

log = logging.getLogger(__name__)


KIND_TRAIN, KIND_EVAL, KIND_TEST = 0, 1, 2
EXIT_RIG_UNAVAILABLE = 3


class RunExistsError(ValueError):
    """The run folder already holds a run and --resume was not given."""


def episode_seed(run_seed: int, kind: int, index: int) -> int:
    """A 32-bit env seed for episode `index` of `kind` (train / eval / test), independent of history."""
    return int(np.random.SeedSequence([int(run_seed), kind, int(index)]).generate_state(1)[0])


@dataclass
class EpisodeResult:
    ret: float = 0.0
    length: int = 0
    success: bool = False
    fault: bool = False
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
class Counters:
    total_steps: int = 0
    episodes: int = 0
    evals: int = 0
    train_rows: int = 0
    eval_rows: int = 0
    wall_s: float = 0.0
    fault_episodes: int = 0
    training_done: bool = False

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class RunPaths:
    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def train_csv(self) -> Path:
        return self.root / "train.csv"

    @property
    def eval_csv(self) -> Path:
        return self.root / "eval.csv"

    @property
    def test_csv(self) -> Path:
        return self.root / "final_test.csv"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    @property
    def curves(self) -> Path:
        return self.root / "learning_curves.png"

    @property
    def faults(self) -> Path:
        return self.root / "faults.csv"


def git_commit(path: Path) -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=path, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=path,
                               capture_output=True, text=True, timeout=10)
        commit = out.stdout.strip() or "unknown"
        return commit + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def identity_of(cfg: TrainConfig) -> dict[str, Any]:
    return {"algo": cfg.algo, "task": cfg.task, "backend": cfg.backend, "seed": cfg.seed, "impl": cfg.impl,
            "hidden_sizes": list(cfg.hidden_sizes), "buffer_size": cfg.buffer_size}


class Trainer:
    """Runs (or resumes) one training run in `run_dir`."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, resume: bool = False, progress: bool = True,
                 env_factory: Callable[[TrainConfig, Path | None], Any] | None = None) -> None:
        """`env_factory`: builds the env in this process instead of the default (the run's own env,
        in a worker process in sim). training.run.lockstep sets `lane_env` for a seed of a group."""
        self.cfg = cfg.resolved()
        self.paths = RunPaths(Path(run_dir))
        self.resume = resume
        self.progress = progress
        self.env_factory = env_factory or default_env_factory
        self.timer = Timer()
        self.counters = Counters()
        self.recent: deque[tuple[float, bool]] = deque(maxlen=self.cfg.rolling_window_episodes)
        self.env: Any = None
        self.final: dict[str, Any] | None = None
        self._episode_steps_in_flight: int | None = None  # total steps when the training episode began
        self._overlap = False  # env steps beside the updates (set in _build, see _make_env)
        self.update_threads = self.cfg.num_threads
        self._commit = "unknown"
        self._commits: list[str] = []  # the commit of every session that trained this run, in order
        self.steps_beside_updates = 0  # this session's env steps that ran beside their updates
        self.updates_stacked = 0  # this session's gradient updates run in a stack of seeds (training.algorithms.fused.stack_seeds)
        self.poll_log_dir = self.paths.root / "polls"  # --log-polls: one folder per episode
        self.lane_env: Any = None  # this run's env in a lockstep group's shared worker (training.run.lockstep)
        self.group_seeds: list[int] | None = None  # the seeds trained together with this one (training.run.lockstep)
        self._session = (0, 0, 0.0)  # steps and updates at this session's start, its wall-clock origin
        self.best = BestPolicy()  # the paper's code's `best_` model (training.run.best)
        self._lock: RunLock | None = None  # held from start() to close(): one writer per run folder

    # --- set-up -------------------------------------------------------------------------------
    def _prepare_dir(self) -> dict[str, Any] | None:
        """Lock the folder (one writer per run: training.run.run_lock), then check it and read the
        checkpoint to resume from; the lock is let go again if the checks refuse the run."""
        root = prepare_output_dir(self.paths.root)  # a clear error for a file in the way or no write access
        self._lock = RunLock(root).acquire("resume" if self.resume else "train")
        try:
            return self._check_dir(root)
        except BaseException:
            self._lock.release()
            raise

    def _check_dir(self, root: Path) -> dict[str, Any] | None:
        has_run = self.paths.config.exists() or self.paths.train_csv.exists() or (root / ckpt.CHECKPOINT_NAME).exists()
        if has_run and not self.resume:
            raise RunExistsError(
                f"{root} already holds a run; add --resume to continue it, or choose another --run-dir"
            )
        if self.resume and self.paths.config.exists():
            saved = TrainConfig.read(self.paths.config).resolved()
            mine = self.cfg.to_dict()
            theirs = saved.to_dict()
            # total_steps may grow on resume (to extend a run); threads, the port and the overlap of env
            # and updates are machine settings (the overlap computes the same)
            ignore = {"total_steps", "num_threads", "backend_options", "overlap_env", "log_polls"}
            diff = {k: (theirs[k], mine[k]) for k in mine if k not in ignore and mine[k] != theirs[k]}
            if diff:
                detail = ", ".join(f"{k}: run has {a!r}, asked {b!r}" for k, (a, b) in diff.items())
                raise ValueError(f"--resume with other settings than the run in {root} ({detail}); "
                                 "leave them out to continue the run as configured")
        if self.resume:
            try:
                payload, path = ckpt.load(root, identity_of(self.cfg))
                done = int(payload["counters"]["total_steps"])
                log.info("resuming from %s (episode %d, %d steps)", path, payload["counters"]["episodes"], done)
                if done > self.cfg.total_steps:
                    raise ValueError(
                        f"--steps {self.cfg.total_steps} is below the {done} steps the run in {root} has done "
                        f"already: give --steps {done} or more to extend it, or leave --steps out to finish it"
                    )
                return payload
            except FileNotFoundError:
                log.warning("no checkpoint in %s: starting the run from the beginning (logged rows are dropped)",
                            root)
        return None

    def _build(self, payload: dict[str, Any] | None) -> None:
        cfg = self.cfg
        torch.manual_seed(cfg.seed)  # initial weights (and TorchRL's own draws for impl=torchrl)
        self.env, self._overlap = self._make_env()
        self.update_threads = self._update_threads()
        torch.set_num_threads(self.update_threads)
        obs_dim = int(self.env.observation_spec["observation"].shape[-1])
        act_dim = int(self.env.action_spec.shape[-1])
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.agent: Agent = make_agent(cfg, obs_dim, act_dim, torch.Generator().manual_seed(cfg.seed))
        self.buffer = ReplayBuffer(cfg.buffer_size, obs_dim, act_dim, torch.Generator().manual_seed(cfg.seed + 1))
        cfg.write(self.paths.config)
        self.train_log = CsvLog(self.paths.train_csv, TRAIN_COLUMNS)
        self.eval_log = CsvLog(self.paths.eval_csv, EVAL_COLUMNS)
        if payload is not None:
            self._restore(payload)
        else:
            self.train_log.truncate_to(0)
            self.eval_log.truncate_to(0)

    def _make_env(self) -> tuple[Any, bool]:
        """The env, and whether its steps run beside the updates (training.run.env_worker): asked for
        (overlap_env), a second core to run on, the run's own env (the default factory) and a
        backend whose steps cannot fault, since a faulted step is followed by no updates and that is
        only known once it has ended."""
        cfg = self.cfg
        if self.lane_env is not None:
            return self.lane_env, True
        if cfg.overlap_env and cfg.log_polls:
            log.info("env steps and updates run one after the other: --log-polls records the env in this process")
        elif cfg.overlap_env and self.env_factory is default_env_factory and available_cores() >= 2:
            from twin.backend import load_backend_class

            if not load_backend_class(cfg.backend).steps_may_fault:
                from training.run.env_worker import EnvProcess

                return EnvProcess(cfg), True
            log.info("env steps and updates run one after the other: the %s backend's steps can fault",
                     cfg.backend)
        return self.env_factory(cfg, self.paths.faults), False

    def _update_threads(self) -> int:
        """Torch threads for the updates: num_threads, less the core the env worker steps on."""
        if not self._overlap:
            return self.cfg.num_threads
        return max(1, min(self.cfg.num_threads, available_cores() - 1))

    def _restore(self, payload: dict[str, Any]) -> None:
        self.agent.load_state_dict(payload["agent"])
        self.buffer.load_state_dict(payload["buffer"])
        torch.set_rng_state(payload["rng"]["torch"])
        self.counters = Counters(**payload["counters"])
        if payload.get("best_policy") is not None:  # checkpoints from before it was kept have none
            self.best.load_state_dict(payload["best_policy"])
        # checkpoints from before the list was kept: the sessions before this one are unknown
        self._commits = list(payload.get("git_commits", ["unknown (before git_commits were kept)"]))
        # rows written after this checkpoint belong to episodes that are re-run now
        self.train_log.truncate_to(self.counters.train_rows)
        self.eval_log.truncate_to(self.counters.eval_rows)
        kept = [r for r in read_csv(self.paths.train_csv) if r["fault"] != "1"]
        for row in kept[-self.recent.maxlen:]:
            self.recent.append((float(row["return"]), row["success"] == "1"))

    def _payload(self) -> dict[str, Any]:
        return {
            "identity": identity_of(self.cfg),
            "config": self.cfg.to_dict(),
            "agent": self.agent.state_dict(),
            "buffer": self.buffer.state_dict(),
            "rng": {"torch": torch.get_rng_state()},
            "counters": self.counters.as_dict(),
            "git_commits": list(self._commits),
            "best_policy": self.best.state_dict(),
        }

    def save_checkpoint(self) -> None:
        t0 = time.perf_counter()
        ckpt.save(self.paths.root, self._payload())
        self.timer.add("checkpoint", time.perf_counter() - t0)

    # --- episodes -----------------------------------------------------------------------------
    def _reset(self, kind: int, index: int) -> tuple[Any, Any]:
        """Seed and reset the env for episode `index` of `kind`; with --log-polls, the poll log
        starts between the two: the seed may rebuild the twin (a randomised episode), the homing
        and valve reset of the reset belong to the episode."""
        self.env.set_seed(episode_seed(self.cfg.seed, kind, index))
        recorder = self._start_poll_log()
        return self.env.reset(), recorder

    def run_episode(self, kind: int, index: int, explore: bool = False) -> EpisodeResult:
        """One episode without learning (an evaluation or a test): act, step, until it ends. The
        training episodes are training.run.lockstep's, which steps every seed of a run together."""
        cfg, agent, timer = self.cfg, self.agent, self.timer
        res = EpisodeResult()
        t0 = timer.now()
        td, recorder = self._reset(kind, index)
        res.add_reset(td)
        timer.add("env", timer.now() - t0)
        for _ in range(cfg.max_episode_steps):
            t0 = timer.now()
            td["action"] = agent.act(td["observation"], explore=explore)
            t1 = timer.now()
            timer.add("acting", t1 - t0)
            td = self.env.step(td)
            timer.add("env", timer.now() - t1)
            nxt = td["next"]
            if bool(nxt["fault"]):
                res.fault = True  # the step is no transition; the episode ends, flagged
                break
            res.add_step(nxt)
            if bool(nxt["done"]):
                break
            td = nxt
        if recorder is not None:
            self._save_poll_log(recorder, kind, index)
        return res

    def _start_poll_log(self) -> Any:
        """--log-polls: a PollRecorder on the env's backend for this episode (None otherwise)."""
        backend = getattr(self.env, "backend", None)
        if not self.cfg.log_polls or backend is None:
            return None
        from twin.recording import PollRecorder

        # only what the episode reads anyway: no extra valve or load reads on the rig's bus
        return PollRecorder(read_valve_each_poll=False, read_loads=False).attach(backend)

    def _save_poll_log(self, recorder: Any, kind: int, index: int) -> None:
        from twin.recording import recording_meta

        recorder.detach()
        backend = self.env.backend
        name = f"{('train', 'eval', 'test')[kind]}-{index:06d}"
        meta = recording_meta(backend, self.cfg.backend, "episode", self.cfg.params)
        recorder.recording(meta).save(self.poll_log_dir / name)

    def evaluate_now(self) -> None:
        """The paper's periodic evaluation: frozen deterministic policy, `eval_episodes` episodes."""
        t0 = time.perf_counter()
        for _ in range(self.cfg.eval_episodes):
            res = self.run_episode(KIND_EVAL, self.counters.evals)
            self.counters.evals += 1
            mean_r = res.ret / res.length if res.length else float("nan")
            self.eval_log.append((self.counters.episodes, self.counters.total_steps, f"{mean_r:.6g}",
                                  f"{res.ret:.6g}", int(res.success), res.length, int(res.fault)))
            self.counters.eval_rows += 1
        self.timer.add("evaluation", time.perf_counter() - t0)

    def final_test(self) -> dict[str, Any]:
        n = max(1, self.cfg.final_test_steps // self.cfg.max_episode_steps) if self.cfg.final_test_steps else 0
        return run_test(self, n, self.paths.test_csv)

    # --- the run ------------------------------------------------------------------------------
    def start(self) -> bool:
        """Resume checks and set-up; False (and closed) when the run has finished already."""
        payload = self._prepare_dir()
        self._commit = git_commit(Path(__file__).resolve().parent.parent)  # the code that runs, not the code at the end
        self._build(payload)
        if not self._commits or self._commits[-1] != self._commit:
            self._commits.append(self._commit)
        cfg, c = self.cfg, self.counters
        if c.training_done and c.total_steps >= cfg.total_steps and self.paths.summary.exists():
            log.info("%s has finished already (%d steps); nothing to do", self.paths.root, c.total_steps)
            self.close()
            return False
        return True

    def finish(self, train_wall_s: float) -> int:
        """After training: the final test, summary.json and the learning-curve plot; closes the run."""
        steps0, updates0, wall0 = self._session
        c = self.counters
        steps_done, updates_done = c.total_steps - steps0, self.agent.n_updates - updates0
        try:
            self.final = self.final_test()
        except _rig_unavailable() as exc:
            return self._stop_for_rig(exc, None)
        c.wall_s = time.perf_counter() - wall0
        self._write_summary(train_wall_s, steps_done, updates_done)
        from training.run.curves import plot_run

        plot_run(self.paths.root)
        self.close()
        return 0

    def _stop_for_rig(self, exc: BaseException, bar: Any) -> int:
        """The rig cannot go on: drop the episode in flight, save, and stop with a clear message."""
        if bar is not None:
            bar.close()
        if self._episode_steps_in_flight is not None:
            self.buffer.rollback_episode()
            self.counters.total_steps = self._episode_steps_in_flight
        self.save_checkpoint()
        self.close()
        print(
            f"gripper-twin train: the rig is unavailable ({exc}). Checkpoint saved at episode "
            f"{self.counters.episodes}, {self.counters.total_steps} steps; fix the rig, then rerun the "
            f"same command with --resume.",
            file=sys.stderr,
        )
        return EXIT_RIG_UNAVAILABLE

    def _write_summary(self, train_wall_s: float, steps: int, updates: int) -> None:
        from training.paper import paper_success

        cfg, c = self.cfg, self.counters
        breakdown = {**self.timer.as_dict(), **{f"update_{k}": v for k, v in self.agent.timer.as_dict().items()}}
        summary = {
            "algo": cfg.algo, "task": cfg.task, "backend": cfg.backend, "seed": cfg.seed, "impl": cfg.impl,
            "final_success_rate": self.final["success_rate"] if self.final else None,
            "final_test": self.final,
            "paper_real_rig_success_rate": paper_success(cfg.algo, cfg.task),
            "total_steps": c.total_steps, "episodes": c.episodes, "evaluations": c.evals,
            "fault_episodes": c.fault_episodes, "gradient_updates": self.agent.n_updates,
            "wall_s": round(c.wall_s, 3),
            "this_session": {
                "train_wall_s": round(train_wall_s, 3), "env_steps": steps, "gradient_updates": updates,
                "env_steps_per_s": round(steps / train_wall_s, 2) if train_wall_s > 0 else None,
                "gradient_updates_per_s": round(updates / train_wall_s, 1) if train_wall_s > 0 else None,
                "time_breakdown_s": {k: round(v, 3) for k, v in sorted(breakdown.items())},
                "num_threads": cfg.num_threads,
                "update_threads": self.update_threads,
                "env_beside_updates": self._overlap,
                "steps_beside_updates": self.steps_beside_updates,
                "updates_stacked": self.updates_stacked,
                "seeds_in_lockstep": self.group_seeds or [self.cfg.seed],
            },
            "env_steps_per_s": round(steps / train_wall_s, 2) if train_wall_s > 0 else None,
            "gradient_updates_per_s": round(updates / train_wall_s, 1) if train_wall_s > 0 else None,
            "best_policy": self.best.summary(),
            "critic": self._critic_check(),
            "rig_health": self._rig_health(),
            "versions": package_versions(),
            "versions_vs_lock": lock_differences(),  # the tested set (requirements.lock) and what differs
            "git_commit": self._commit,  # this session's code
            "git_commits": list(self._commits),  # every session's, in order: a resumed run may span several
            "host": {"platform": platform.platform(), "cpus": os.cpu_count()},
        }
        atomic_write_text(self.paths.summary, json.dumps(summary, indent=2) + "\n")

    def _critic_check(self) -> dict[str, Any] | None:
        """The final critic's Q1(s, pi(s)) over (up to 4096, evenly spaced) replay states, against
        the most any return can be (TaskDefinition.value_upper_bound); a warning when it is above.
        None where the agent has no such method (impl torchrl)."""
        from twin.task_def import get_task_def

        q_fn = getattr(self.agent, "q_of_policy", None)
        if q_fn is None or len(self.buffer) == 0:
            return None
        rows = self.buffer.rows()
        rows = rows[torch.linspace(0, len(rows) - 1, min(len(rows), 4096)).long()]  # no draw from any generator
        q = q_fn(rows[:, : self.obs_dim])
        bound = get_task_def(self.cfg.task_def).value_upper_bound(self.cfg.gamma)
        out = {"q_mean": round(float(q.mean()), 3), "q_min": round(float(q.min()), 3),
               "q_max": round(float(q.max()), 3), "q_upper_bound": round(bound, 3),
               "states": int(q.numel()), "overestimated": bool(float(q.max()) > bound)}
        if out["overestimated"]:
            log.warning("the critic values some states at %.0f, above the %.0f that any return can reach: it has "
                        "diverged (summary.json: critic)", out["q_max"], bound)
        return out

    def _rig_health(self) -> dict[str, Any]:
        """The backend's counts of retried packets, faults and recoveries this session ({} in sim)."""
        backend = getattr(self.env, "backend", None)
        return backend.health() if backend is not None else {}

    def close(self) -> None:
        if self._lock is not None:
            self._lock.release()
        for name in ("train_log", "eval_log"):
            logger = getattr(self, name, None)
            if logger is not None:
                logger.close()
        if self.env is not None:
            try:
                self.env.close()
            except Exception:  # noqa: BLE001 - closing twice or a dead rig must not hide the result
                pass
            self.env = None


def run_test(trainer: Trainer, n_episodes: int, csv_path: Path) -> dict[str, Any]:
    """Final test: `n_episodes` episodes with the deterministic policy, written to `csv_path`."""
    if n_episodes == 0:
        return {"episodes": 0, "success_rate": None}
    steps_path = csv_path.with_name(csv_path.stem + "_steps.csv")
    for path in (csv_path, steps_path):
        if path.exists():
            path.unlink()
    results = []
    with CsvLog(csv_path, TEST_COLUMNS) as out, CsvLog(steps_path, TEST_STEP_COLUMNS) as per_step:
        for k in range(n_episodes):
            res = trainer.run_episode(KIND_TEST, k)
            results.append(res)
            out.append((k, f"{res.ret:.6g}", int(res.success), res.length, int(res.fault), f"{res.final_error_deg:.3f}"))
            for step, valve in enumerate(res.valve_deg):  # step 0: the reading after the reset
                reward = f"{res.rewards[step - 1]:.6g}" if step else ""
                per_step.append((k, step, f"{valve:.4f}", f"{res.goal_deg:.4f}", reward))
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


def _rig_unavailable() -> type[BaseException]:
    from twin.backend import RigUnavailableError

    return RigUnavailableError


def load_agent_from_run(run_dir: Path, newest_only: bool = False) -> tuple[TrainConfig, Agent, dict[str, Any]]:
    """The config and the agent of the newest good checkpoint of a run (for `evaluate`; `newest_only`:
    checkpoint.pt or an error, never an older one). The payload's "loaded_from" names the file."""
    run_dir = Path(run_dir)
    paths = RunPaths(run_dir)
    if not paths.config.exists():
        raise FileNotFoundError(f"{run_dir} is not a training run (no config.json)")
    cfg = TrainConfig.read(paths.config).resolved()
    payload, path = ckpt.load(run_dir, identity_of(cfg), newest_only=newest_only)
    payload["loaded_from"] = path.name
    return cfg, payload_agent(cfg, payload), payload


def payload_agent(cfg: TrainConfig, payload: dict[str, Any]) -> Agent:
    layout = payload["buffer"]["layout"]
    agent = make_agent(cfg, int(layout[0]), int(layout[1]))
    agent.load_state_dict(payload["agent"])
    return agent


__all__ = ["Trainer", "episode_seed", "run_test", "load_agent_from_run", "TRAIN_COLUMNS", "EVAL_COLUMNS"]
