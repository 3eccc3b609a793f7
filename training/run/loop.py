"""One training run: its folder, config, agent, replay buffer, logs, checkpoints and summary.

`Trainer` holds a run and everything around its training loop; the loop itself, for one seed or
several in lockstep, is training.run.lockstep's (act, step, store, G updates per env step, after the
1000 random exploration steps; the env beside the updates where that computes the same). Every
10 training episodes one 50-step evaluation episode with the frozen deterministic policy
(`evaluate_now`); a checkpoint every few episodes and at the end; a final test of 1000 steps
(20 episodes) with the last policy (`final_test`), and the paper's own final test, 1000 steps of the
best policy acting as the lab's code acted (`paper_test`, training/run/paper_test.py); the actors
of both in `policy.pt` (training/run/policy_file.py). The real rig steps in this process, one thing
after the other, since its steps can fault and a faulted step is followed by no updates.

Reproducibility: every episode starts with `env.set_seed(seed for (run seed, kind, index))`; in
sim that also restarts the physics from its connect state (SimBackend.seed), so episodes do not
depend on what ran before them: an evaluation does not shift the training stream, and a resumed
run replays exactly what an uninterrupted one does. The
agent, the replay buffer and the initial weights use their own seeded torch generators; all of
them are in the checkpoint.
"""

from __future__ import annotations

import logging
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from training.algorithms.agents import Agent, make_agent
from training.algorithms.image_replay import replay_for
from training.config import TrainConfig
from training.io import EVAL_COLUMNS, TRAIN_COLUMNS, CsvLog, read_csv
from training.run import checkpoint as ckpt
from training.run.best import BestPolicy
from training.run.checkpoint import identity_of, restore_learning, run_payload
from training.run.curves import plot_run
from training.monitor.hook import NullMonitor
from training.run.env_worker import EnvProcess
from training.run.episodes import (  # noqa: F401 - EpisodeResult, episode_seed: the loop's names for them
    KIND_EVAL, KIND_TEST, KIND_TRAIN, EpisodeResult, PollLogs, episode_seed, run_episode, run_test, start_episode,
)
from training.run.folder import RESULT_FILES, RunExistsError, RunFolder  # noqa: F401 - callers import them here
from training.run.state import (
    Counters, RunState, count_episode, count_evaluation, count_row, mark_training_done, note_commit, roll_back_steps,
    set_wall_s, state_from_payload,
)
from training.run.summary import Session, git_commit, run_summary
from training.run.env_factory import default_env_factory
from training.run.paper_test import PAPER_TEST_POLICY, PaperActingPolicy, policy_swapped, run_paper_test
from training.run.policy_file import read_policy_file, write_policy_file
from training.run.twin_monitor import COLUMNS as TWIN_MONITOR_COLUMNS, TwinMonitor
from training.run.vector_env import InProcessEnvs, VectorEnv
from training.timing import Timer
from twin.backend import RigUnavailableError, load_backend_class
from twin.episode import steps_may_fault
from twin.machine import available_cores

log = logging.getLogger(__name__)


EXIT_RIG_UNAVAILABLE = 3


@dataclass
class RunHooks:
    """Seams for tests and benchmarks, handed in (no subclass of Trainer, no patched module):
    `wrap_agent`: the agent the loop drives, built around the learner's seed and given the trainer
    (a timer, a kill: training.algorithms.agents.AgentWrapper);
    `started`: called with the trainer once it is set up, before its first step (to fill its
    buffer, to reset its timers); `evaluating`: before each periodic evaluation (a test's kill
    there); `training_ended`: when the training loop ends, before the final
    test; `commit`: this session's code (default: git's HEAD of the checkout);
    `env_worker`: builds the vector env of the run's configs (one lane each) whose steps run beside
    the updates (default training.run.env_worker.EnvProcess)."""

    wrap_agent: Callable[[Agent, Trainer], Agent] | None = None
    started: Callable[[Trainer], None] | None = None
    evaluating: Callable[[Trainer], None] | None = None
    training_ended: Callable[[Trainer], None] | None = None
    commit: str | None = None
    env_worker: Callable[[list[TrainConfig]], VectorEnv] | None = None


class Trainer:
    """Runs (or resumes) one training run in `run_dir`: its folder (training.run.folder.RunFolder),
    its state (training.run.state.RunState), its env, its seed of the learner, buffer and logs."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, resume: bool = False, progress: bool = True,
                 env_factory: Callable[[TrainConfig, Path | None], Any] | None = None, start_over: bool = False,
                 monitor: Any = None, hooks: RunHooks | None = None) -> None:
        """`env_factory`: builds the env in this process instead of the default (the run's own env,
        in a worker process in sim); a seed of a lockstep group gets its env in `start`.
        `start_over`: the run starts from the beginning, replacing whatever the folder holds (logs,
        result, checkpoints); without it a folder with a run's logs and no checkpoint is refused.
        `monitor`: what watches the run live (training.monitor.hook.RunMonitor: --logger, --notify);
        None watches nothing. `hooks`: RunHooks."""
        self.cfg = cfg.resolved()
        self.folder = RunFolder(Path(run_dir))
        self.resume = resume
        self.start_over = start_over
        self.progress = progress
        self.env_factory = env_factory or default_env_factory
        self.hooks = hooks or RunHooks()
        self.timer = Timer()
        self.state = RunState(self.cfg.rolling_window_episodes)
        self.env: Any = None  # lane `lane` of `vector_env`: the run's episodes go through it (LaneView)
        self.vector_env: VectorEnv | None = None
        self.lane = 0
        self._owns_vector_env = False  # the run's own (one seed), not a group's
        self._env_closed = False
        self.final: dict[str, Any] | None = None
        self.paper: dict[str, Any] | None = None  # the paper's final test (paper_test)
        self._episode_steps_in_flight: int | None = None  # total steps when the training episode began
        self.update_threads = self.cfg.num_threads
        self.commit = "unknown"
        self.polls = PollLogs(self.folder.polls, self.cfg.backend, self.cfg.params) if self.cfg.log_polls else None
        self.twin_monitor = TwinMonitor(self.cfg.params) if self.cfg.twin_monitor else None  # --twin-monitor
        self.group_seeds: list[int] = [self.cfg.seed]  # the seeds trained together with this one (start)
        self._session = (0, 0, 0.0)  # steps and updates at this session's start, its wall-clock origin (begin_session)
        self._payload: dict[str, Any] | None = None  # the checkpoint read in open(), restored in start()
        self.agent: Agent | None = None  # this run's seed of the learner (start)
        self.monitor = monitor if monitor is not None else NullMonitor()

    # --- the run's record, read ---------------------------------------------------------------
    @property
    def counters(self) -> Counters:
        return self.state.counters

    @property
    def recent(self) -> deque[tuple[float, bool]]:
        return self.state.recent

    @property
    def best(self) -> BestPolicy:
        return self.state.best

    @property
    def commits(self) -> list[str]:
        return self.state.commits

    @property
    def overlap(self) -> bool:
        """The env steps beside the updates: its vector env steps in another process."""
        return self.vector_env is not None and self.vector_env.background

    @property
    def steps_beside_updates(self) -> int:
        return self.state.steps_beside_updates

    @property
    def updates_stacked(self) -> int:
        return self.state.updates_stacked

    # --- set-up -------------------------------------------------------------------------------
    def _open_env(self) -> None:
        """The run's env, the torch threads for its updates, and the dimensions its learner needs."""
        cfg = self.cfg
        torch.manual_seed(cfg.seed)  # an env built in this process draws from it as it always did
        if self.vector_env is None:
            self.vector_env, self._owns_vector_env = self._make_env(), True
        self.env = self.vector_env.lane(self.lane)
        self.update_threads = self._update_threads()
        torch.set_num_threads(self.update_threads)
        self.obs_dim = int(self.env.observation_spec["observation"].shape[-1])
        self.act_dim = int(self.env.action_spec.shape[-1])

    def _build(self, payload: dict[str, Any] | None) -> None:
        """Everything of the run around its agent (set by `start`): the replay buffer, config.json,
        the logs, and the checkpoint's state restored (the agent's seed loads its own)."""
        cfg = self.cfg
        obs_dim, act_dim = self.obs_dim, self.act_dim
        self.buffer = replay_for(cfg, obs_dim, act_dim, torch.Generator().manual_seed(cfg.seed + 1),
                                 frame_log=self.folder.frames)
        cfg.write(self.folder.config)
        self.train_log = CsvLog(self.folder.train_csv, TRAIN_COLUMNS + (TWIN_MONITOR_COLUMNS if self.twin_monitor else ()))
        self.eval_log = CsvLog(self.folder.eval_csv, EVAL_COLUMNS)
        if payload is not None:
            # rows the logs hold beyond the checkpoint belong to episodes that are run again: dropped
            restore_learning(payload, self.agent, self.buffer)
            self.train_log.truncate_to(int(payload["counters"]["train_rows"]))
            self.eval_log.truncate_to(int(payload["counters"]["eval_rows"]))
            self.state = state_from_payload(payload, cfg.rolling_window_episodes, self.folder.train_csv)
            if self.twin_monitor is not None:
                self.twin_monitor.restore(read_csv(self.folder.train_csv))
        else:  # a run from its beginning: no rows and no result yet (RunFolder.open allowed replacing them)
            self.train_log.truncate_to(0)
            self.eval_log.truncate_to(0)
            self.folder.clear_result()

    def _make_env(self) -> VectorEnv:
        """The run's vector env of one lane: in a worker process, its steps beside the updates
        (training.run.env_worker), where that is asked for (overlap_env) and there is a second core
        to run on, the env is the run's own (the default factory) and its backend's steps cannot
        fault, since a faulted step is followed by no updates and that is only known once it has
        ended; else in this process."""
        cfg = self.cfg
        if cfg.overlap_env and (cfg.log_polls or cfg.twin_monitor):
            log.info("env steps and updates run one after the other: %s records the env in this process",
                     "--log-polls" if cfg.log_polls else "--twin-monitor")
        elif cfg.overlap_env and self.env_factory is default_env_factory and available_cores() >= 2:
            if not steps_may_fault(load_backend_class(cfg.backend), cfg):
                return (self.hooks.env_worker or EnvProcess)([cfg])
            log.info("env steps and updates run one after the other: the %s backend's steps can fault%s",
                     cfg.backend, " (the valve is read from the camera)" if cfg.valve_sensor == "camera" else "")
        return InProcessEnvs([self.env_factory(cfg, self.folder.faults)])

    def _update_threads(self) -> int:
        """Torch threads for the updates: num_threads, less the core the env worker steps on."""
        if not self.overlap:
            return self.cfg.num_threads
        return max(1, min(self.cfg.num_threads, available_cores() - 1))

    def save_checkpoint(self) -> None:
        """The run's checkpoint (training.run.checkpoint.run_payload) into its folder."""
        t0 = time.perf_counter()
        self.folder.save_checkpoint(run_payload(self.cfg, self.agent, self.buffer, self.state))
        self.timer.add("checkpoint", time.perf_counter() - t0)
        self.monitor.checkpoint(self)

    # --- episodes -----------------------------------------------------------------------------
    def begin_session(self) -> None:
        """This session's origin: its steps, updates and wall-clock time start here (summary.json)."""
        self._session = (self.counters.total_steps, self.agent.n_updates, time.perf_counter() - self.counters.wall_s)

    def session_wall_s(self) -> float:
        """The run's wall-clock seconds so far, over every session."""
        return time.perf_counter() - self._session[2]

    def begin_training_episode(self) -> tuple[Any, Any]:
        """Seed and reset the env for the next training episode: (env state, poll recorder or None).
        A rig that gives up during it rolls the episode back to here (`stop_for_rig`)."""
        self._episode_steps_in_flight = self.counters.total_steps
        return start_episode(self.env, episode_seed(self.cfg.seed, KIND_TRAIN, self.counters.episodes), self.polls,
                             self.twin_monitor.recorder if self.twin_monitor is not None else None)

    def end_training_episode(self, res: EpisodeResult, recorder: Any) -> None:
        """The training episode `res` has ended: its poll log saved (--log-polls) and its twin
        prediction made (--twin-monitor, extra train.csv columns), its train.csv row, then its
        evaluation and the checkpoint when they are due."""
        cfg, c = self.cfg, self.counters
        self._episode_steps_in_flight = None
        if recorder is not None and self.polls is not None:
            self.polls.save(self.env, recorder, KIND_TRAIN, c.episodes)
        monitored = self.twin_monitor.end_episode(self.env, recorder, res.fault) if self.twin_monitor is not None else ()
        count_episode(self.state, res, self.session_wall_s())
        self.train_log.append((c.episodes, c.total_steps, f"{res.ret:.6g}", int(res.success), res.length,
                               f"{c.wall_s:.3f}", int(res.fault), *monitored))
        count_row(self.state, "train")
        self.monitor.episode(self, res)
        eval_due = c.episodes % cfg.eval_every_episodes == 0
        ckpt_due = c.episodes % cfg.checkpoint_every_episodes == 0 or c.total_steps >= cfg.total_steps
        if eval_due:
            self.evaluate_now()
        if ckpt_due:
            mark_training_done(self.state, cfg.total_steps)
            self.save_checkpoint()

    def run_episode(self, kind: int, index: int, explore: bool = False) -> EpisodeResult:
        """One episode of this run without learning (training.run.episodes.run_episode)."""
        return run_episode(self.env, self.agent, self.cfg.seed, kind, index, self.cfg.max_episode_steps,
                           explore=explore, timer=self.timer, polls=self.polls)

    def evaluate_now(self) -> None:
        """The paper's periodic evaluation: frozen deterministic policy, `eval_episodes` episodes."""
        if self.hooks.evaluating is not None:
            self.hooks.evaluating(self)
        t0 = time.perf_counter()
        for _ in range(self.cfg.eval_episodes):
            res = self.run_episode(KIND_EVAL, self.counters.evals)
            count_evaluation(self.state)
            mean_r = res.ret / res.length if res.length else float("nan")
            self.eval_log.append((self.counters.episodes, self.counters.total_steps, f"{mean_r:.6g}",
                                  f"{res.ret:.6g}", int(res.success), res.length, int(res.fault)))
            count_row(self.state, "eval")
            self.monitor.evaluation(self, res)
        self.timer.add("evaluation", time.perf_counter() - t0)

    def final_test(self) -> dict[str, Any]:
        cfg = self.cfg
        n = max(1, cfg.final_test_steps // cfg.max_episode_steps) if cfg.final_test_steps else 0
        return run_test(self.env, self.agent, cfg.seed, n, cfg.max_episode_steps, self.folder.test_csv,
                        timer=self.timer, polls=self.polls)

    def paper_test(self) -> dict[str, Any] | None:
        """The paper's own final test (training/run/paper_test.py) of the best policy; the agent is
        the last one again afterwards, its generator as it was."""
        cfg = self.cfg
        if not cfg.paper_test_steps:
            return None
        if self.best.policy is None:
            return {"success": None, "episodes": 0, "steps": cfg.paper_test_steps, "policy": PAPER_TEST_POLICY,
                    "protocol": "paper", "note": "no best policy: no training step has run"}
        with policy_swapped(self.agent, self.best.policy):
            acting = PaperActingPolicy(self.agent, cfg.algo, cfg.seed)
            result = run_paper_test(self.env, acting, cfg.seed, self.folder.paper_test_csv, cfg.paper_test_steps,
                                    cfg.max_episode_steps, timer=self.timer, polls=self.polls)
        return {**result, "policy": PAPER_TEST_POLICY, "best_policy": self.best.summary()}

    # --- the run ------------------------------------------------------------------------------
    def open(self, vector_env: VectorEnv | None = None, lane: int = 0, group_seeds: list[int] | None = None) -> None:
        """Resume checks and the run's env: what comes before its learner (built for all seeds of
        the run at once, training.algorithms.learner.make_learner, from `obs_dim` / `act_dim`). A
        seed of a lockstep group (training.run.lockstep) is given the group's vector env and its
        lane in it (the group closes it) and the group's seeds (`group_seeds`, for summary.json)."""
        if vector_env is not None:
            self.vector_env, self.lane, self._owns_vector_env = vector_env, lane, False
        self.group_seeds = list(group_seeds) if group_seeds else [self.cfg.seed]
        self._payload = self.folder.open(self.cfg, self.resume, self.start_over)
        # the code that runs, not the code at the end
        self.commit = self.hooks.commit or git_commit(Path(__file__).resolve().parent.parent)
        self._open_env()

    def start(self, agent: Agent) -> bool:
        """The rest of the set-up with `agent`, this run's seed of the learner (after `open`); its
        checkpoint restored on resume. False (and closed) when the run has finished already."""
        self.agent = agent
        payload, self._payload = self._payload, None
        self._build(payload)
        if self.hooks.wrap_agent is not None:  # around the seed, its checkpoint restored
            self.agent = self.hooks.wrap_agent(self.agent, self)
        note_commit(self.state, self.commit)
        cfg, c = self.cfg, self.counters
        if c.training_done and c.total_steps >= cfg.total_steps and self.folder.summary.exists():
            log.info("%s has finished already (%d steps); nothing to do", self.folder.root, c.total_steps)
            self.close()
            return False
        if c.training_done and c.total_steps < cfg.total_steps:
            self.folder.set_aside_result(c.total_steps)
        self.monitor.open(self, resumed=payload is not None)
        if self.hooks.started is not None:
            self.hooks.started(self)
        return True

    def finish(self, train_wall_s: float) -> int:
        """After training: the final test, summary.json and the learning-curve plot; closes the run."""
        if self.hooks.training_ended is not None:
            self.hooks.training_ended(self)
        steps0, updates0, wall0 = self._session
        c = self.counters
        steps_done, updates_done = c.total_steps - steps0, self.agent.n_updates - updates0
        try:
            self.final = self.final_test()
            self.monitor.test(self, "final", self.final)
            self.paper = self.paper_test()
            self.monitor.test(self, "paper", self.paper)
        except RigUnavailableError as exc:
            return self.stop_for_rig(exc)
        set_wall_s(self.state, time.perf_counter() - wall0)
        write_policy_file(self.folder.root, self.cfg, self.agent, self.best, c.total_steps, self.obs_dim, self.act_dim)
        # The env (the rig: homed, then relaxed) is closed before the record is written: a fault on
        # that last move is the run's too, and summary.json's rig_health counts it as faults.csv does.
        self._close_env()
        self._write_summary(train_wall_s, steps_done, updates_done)
        plot_run(self.folder.root)
        self.monitor.finished(self)
        self.close()
        return 0

    def stop_for_rig(self, exc: BaseException) -> int:
        """The rig cannot go on: drop the episode in flight, save, and stop with a clear message."""
        if self._episode_steps_in_flight is not None:
            self.buffer.rollback_episode()
            roll_back_steps(self.state, self._episode_steps_in_flight)
        self.save_checkpoint()
        self.monitor.stopped(self, "fault", f"the rig is unavailable ({exc})")
        self.close()
        print(
            f"gripper-twin train: the rig is unavailable ({exc}). Checkpoint saved at episode "
            f"{self.counters.episodes}, {self.counters.total_steps} steps; fix the rig, then rerun the "
            f"same command with --resume.",
            file=sys.stderr,
        )
        return EXIT_RIG_UNAVAILABLE

    def _write_summary(self, train_wall_s: float, steps: int, updates: int) -> None:
        session = Session(train_wall_s, steps, updates, self.update_threads, self.overlap, self.group_seeds, self.commit)
        self.folder.write_summary(run_summary(
            self.cfg, self.state, session, agent=self.agent, buffer=self.buffer, obs_dim=self.obs_dim, env=self.env,
            faults_csv=self.folder.faults, timers=self.timer.as_dict(), final=self.final, paper=self.paper,
            twin_monitor=self.twin_monitor))

    def close(self) -> None:
        self.monitor.close()
        buffer = getattr(self, "buffer", None)  # none before the run was built
        if buffer is not None:
            buffer.close()
        self.folder.close()
        for name in ("train_log", "eval_log"):
            logger = getattr(self, name, None)
            if logger is not None:
                logger.close()
        self._close_env()
        self.env = None

    def _close_env(self) -> None:
        """Close the run's env once; the object stays until close(), so that summary.json can still
        read the backend's counts after the rig is let go."""
        if self.vector_env is not None and self._owns_vector_env and not self._env_closed:
            self._env_closed = True
            try:
                self.vector_env.close()
            except Exception:  # noqa: BLE001 - closing twice or a dead rig must not hide the result
                pass


def load_agent_from_run(run_dir: Path, newest_only: bool = False) -> tuple[TrainConfig, Agent, dict[str, Any]]:
    """The config and the agent of the newest good checkpoint of a run (for `evaluate`; `newest_only`:
    checkpoint.pt or an error, never an older one), or, where the run keeps no checkpoint (a
    committed results run), of its policy.pt: the last and best actors, all a test needs. The
    payload's "loaded_from" names the file."""
    run_dir = Path(run_dir)
    paths = RunFolder(run_dir)
    if not paths.config.exists():
        raise FileNotFoundError(f"{run_dir} is not a training run (no config.json)")
    cfg = TrainConfig.read(paths.config).resolved()
    try:
        payload, path = ckpt.load(run_dir, identity_of(cfg), newest_only=newest_only)
    except FileNotFoundError:
        policies = read_policy_file(run_dir, identity_of(cfg))
        if policies is None:
            raise FileNotFoundError(f"{run_dir} has neither a checkpoint nor a policy.pt: nothing to test") from None
        torch.manual_seed(cfg.seed)
        agent = make_agent(cfg, policies["obs_dim"], policies["act_dim"])
        agent.load_policy(policies["last"])
        return cfg, agent, {**policies, "loaded_from": "policy.pt"}
    payload["loaded_from"] = path.name
    return cfg, payload_agent(cfg, payload), payload


def payload_agent(cfg: TrainConfig, payload: dict[str, Any]) -> Agent:
    layout = payload["buffer"]["layout"]
    agent = make_agent(cfg, int(layout[0]), int(layout[1]))
    agent.load_state_dict(payload["agent"])
    return agent


__all__ = ["Trainer", "RunHooks", "load_agent_from_run", "TRAIN_COLUMNS", "EVAL_COLUMNS"]
