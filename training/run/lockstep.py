"""The training loop, for one seed or K seeds in lockstep (`gripper-twin train --seeds 10,11,12`).

Each seed is a lane: a `training.run.loop.Trainer` with its own run folder, config, replay buffer,
agent, generators, logs and checkpoints, in the single-seed format. Every tick, each lane that is
still training makes one environment step, in the TD3 reference's order:

    act -> step the env -> store the transition -> G gradient updates (after the random steps)

Lanes start, end, evaluate and checkpoint their episodes on their own: a lane whose episode ends
logs it, runs its evaluation episode when one is due (the other lanes wait; no updates run
meanwhile) and starts its next episode in the next tick. What the lanes share is the work of a
tick: their updates run as one stacked computation where the agents allow it
(training.algorithms.fused.stack_seeds: the fused TD3 / DDPG / SAC lanes, once their update counts
agree, are the seeds of one learner; any other agent updates lane by lane), and their envs step in one worker process, beside the updates, while
the rows those updates read are none that this tick writes (see `_Overlap`). A lane's results do
not depend on its companions beyond float rounding: its episodes are seeded from its own seed
alone, its draws come from its own generators, and stacked updates equal single-seed ones to float
rounding (tests/test_train_stacked.py, tests/test_train_lockstep.py). One seed is the K = 1 case:
its one lane updates its learner of one seed.

Why the K twins are K `twin.make_env` envs stepped one after the other in the worker, and not one
`mujoco.batch.Batch`: the firmware emulation and the step rule run in Python between every 10 ms
control tick, and the step rule is the rig's own code (`twin/backend.py`, shared line for line
with the real backend), so a batch would step one tick of K simulations at a time; on that
pattern a batch gains only from a second thread (`benchmarks/batch_physics.py`), and on two cores
the second core is the updates'. Vectorising the step rule over K lanes would be a second, sim-only implementation of
the rig's step semantics; the env is not the bottleneck here anyway (the updates are).
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from training.run.loop import EXIT_RIG_UNAVAILABLE, KIND_TRAIN, EpisodeResult, Trainer

log = logging.getLogger(__name__)


@dataclass
class _Lane:
    """The per-tick state of one seed's training episode."""

    tr: Trainer
    td: Any = None  # the env state the next action is for
    res: EpisodeResult | None = None  # the episode in flight (None: start one)
    recorder: Any = None  # --log-polls
    action: torch.Tensor | None = None
    idx: torch.Tensor | None = None  # rows drawn ahead for this tick's updates
    due: bool = False  # this tick's step is followed by updates
    beside: bool = False  # its updates ran while its env stepped
    fault: bool = False

    @property
    def done(self) -> bool:
        return self.tr.counters.total_steps >= self.tr.cfg.total_steps and self.res is None


# --- the updates of a tick ---------------------------------------------------------------------------------
class _Separate:
    """Lanes whose agents update one after the other (one lane; impl torchrl; seeds not yet level)."""

    def __init__(self, lanes: list[_Lane]) -> None:
        self.lanes = lanes

    def update(self, rows: list[torch.Tensor]) -> None:
        for lane, r in zip(self.lanes, rows):
            lane.tr.agent.update(r)


class _Stacked:
    """Lanes whose seeds are one fused learner (training.algorithms.fused.stack_seeds): one update."""

    def __init__(self, lanes: list[_Lane]) -> None:
        from training.algorithms.fused import stack_seeds

        self.lanes = lanes
        self.learner = stack_seeds([lane.tr.agent for lane in lanes])

    def update(self, rows: list[torch.Tensor]) -> None:
        self.learner.update(torch.stack(rows))
        for lane, r in zip(self.lanes, rows):
            lane.tr.updates_stacked += r.shape[0]


class _Updates:
    """Which lanes update together. The fused lanes become one stack, once, at the first tick where
    all of them learn with the same number of updates done (seeds started together: their first
    update; seeds resumed from checkpoints made at different steps: when `_level` has brought them
    level). Until then, and for any other agent (impl torchrl, a wrapped agent), lane by lane."""

    def __init__(self, lanes: list[_Lane]) -> None:
        from training.algorithms.fused import stackable

        self.fused = [lane for lane in lanes if stackable(lane.tr.agent)] if len(lanes) > 1 else []
        self.stack: _Stacked | None = None

    def groups(self, learners: list[_Lane]) -> list[_Separate | _Stacked]:
        learning = {id(lane) for lane in learners}
        if self.stack is None and len(self.fused) > 1 and all(id(lane) in learning for lane in self.fused) \
                and len({lane.tr.agent.n_updates for lane in self.fused}) == 1:
            self.stack = _Stacked(self.fused)
        if self.stack is None:
            return [_Separate(learners)]
        stacked = {id(lane) for lane in self.stack.lanes}
        if not stacked <= learning:
            raise RuntimeError("a stacked seed's lane skipped a tick its companions learn in: the lanes of a "
                               "stack step and update together")
        rest = [lane for lane in learners if id(lane) not in stacked]
        return [self.stack] + ([_Separate(rest)] if rest else [])


# --- the env steps of a tick ------------------------------------------------------------------------------
class _Overlap:
    """Steps the lanes' envs, with the groups' updates beside the steps where that is exact.

    A group's updates run while its lanes' envs step when every lane of it drew rows ahead and
    none of them drew the row its step will write: then the updates read the same data, in the
    same order, with the same generators, as when they follow the step. Otherwise they follow it.
    """

    def __init__(self, lanes: list[_Lane]) -> None:
        self.worker = getattr(lanes[0].tr.env, "worker", None)  # lanes of one shared EnvProcess
        self.beside = lanes[0].tr._overlap

    def step(self, stepping: list[_Lane], groups: list[tuple[Any, list[_Lane]]]) -> list[tuple[Any, list[_Lane]]]:
        """Step every lane in `stepping`; returns the groups whose updates are still to run."""
        timer0 = stepping[0].tr.timer
        t0 = timer0.now()
        ahead, after = [], []
        for group, lanes in groups:
            exact = self.beside and all(lane.idx is not None and not bool((lane.idx == lane.tr.buffer.next_row).any())
                                        for lane in lanes)
            (ahead if exact else after).append((group, lanes))
        rows_ahead = [[lane.tr.buffer.gather(lane.idx, lane.tr.cfg.updates_per_step) for lane in lanes]
                      for _, lanes in ahead]
        t1 = timer0.now()
        for lane in stepping:
            lane.td["action"] = lane.action
        if not ahead:
            env_s = self._step_now(stepping)
            self._account(stepping, sampling=t1 - t0, env=env_s)
            return after
        self._send(stepping)
        for (group, lanes), rows in zip(ahead, rows_ahead):
            group.update(rows)
        t2 = timer0.now()
        env_s = self._recv(stepping)
        t3 = timer0.now()
        self._account(stepping, sampling=t1 - t0, env=env_s, updates=t2 - t1, wait=t3 - t2)
        for _, lanes in ahead:
            for lane in lanes:
                lane.beside = True
                lane.tr.steps_beside_updates += 1
        return after

    def _send(self, lanes: list[_Lane]) -> None:
        if self.worker is not None:
            self.worker.steps_send([(lane.tr.env.k, lane.td) for lane in lanes])
        else:
            lanes[0].tr.env.step_send(lanes[0].td)  # one lane with an env process of its own

    def _recv(self, lanes: list[_Lane]) -> float:
        if self.worker is not None:
            return sum(self.worker.steps_recv())
        lane = lanes[0]
        lane.td = lane.tr.env.step_recv()
        return lane.tr.env.last_step_s

    def _step_now(self, lanes: list[_Lane]) -> float:
        t0 = time.perf_counter()
        if self.worker is not None:
            self.worker.steps_send([(lane.tr.env.k, lane.td) for lane in lanes])
            self.worker.steps_recv()
        else:
            for lane in lanes:
                lane.td = lane.tr.env.step(lane.td)
        return time.perf_counter() - t0

    @staticmethod
    def _account(lanes: list[_Lane], sampling: float, env: float, updates: float = 0.0, wait: float = 0.0) -> None:
        """The tick's times, shared: every lane's timer gets the whole tick's figures."""
        for lane in lanes:
            t = lane.tr.timer
            t.add("sampling", sampling)
            t.add("env", env)
            if updates:
                t.add("updates", updates)
                t.add("env_beside_updates", env)
                t.add("env_wait", wait)


# --- the loop ----------------------------------------------------------------------------------------------
@dataclass
class _Progress:
    bar: Any
    shown: int = 0  # steps the bar shows
    start: int = 0  # steps done before this session


def train_lanes(trainers: list[Trainer], progress: bool = True) -> int:
    """Train every run of `trainers` (built, not finished) to its total steps in lockstep; then
    each run's final test, summary and plot. Returns 0, or EXIT_RIG_UNAVAILABLE from a lane whose
    rig gave up (a single-seed run on the real rig)."""
    lanes = [_Lane(tr) for tr in trainers]
    bar = _progress(trainers, progress)
    updates = _Updates(lanes)
    overlap = _Overlap(lanes)
    t_start = time.perf_counter()
    for tr in trainers:
        tr._session = (tr.counters.total_steps, tr.agent.n_updates, time.perf_counter() - tr.counters.wall_s)
    code = 0
    try:
        while True:
            active = _level([lane for lane in lanes if not lane.done])
            if not active:
                break
            for lane in active:
                if lane.res is None:
                    _start_episode(lane)
            _tick(active, updates, overlap)
            ended = False
            for lane in active:
                if lane.res is not None and _episode_over(lane):
                    _end_episode(lane)
                    ended = True
            if bar is not None:
                total = sum(tr.counters.total_steps for tr in trainers)
                bar.bar.update(total - bar.shown)
                bar.shown = total
                if ended:
                    bar.bar.set_postfix(_postfix(trainers, total - bar.start, time.perf_counter() - t_start),
                                        refresh=False)
    except _rig_unavailable() as exc:
        if bar is not None:
            bar.bar.close()
        return max(tr._stop_for_rig(exc, None) for tr in trainers)
    except KeyboardInterrupt:
        c = trainers[0].counters
        print(f"\nstopped at episode {c.episodes}; `--resume` continues from the last checkpoint "
              f"(every {trainers[0].cfg.checkpoint_every_episodes} episodes)", file=sys.stderr)
        raise
    finally:
        if bar is not None:
            bar.bar.close()
    train_wall = time.perf_counter() - t_start
    for tr in trainers:
        code = max(code, tr.finish(train_wall))
    return code


def _level(lanes: list[_Lane]) -> list[_Lane]:
    """The lanes that step this tick: those with the fewest steps. Lanes started together stay
    level (one step each per tick). Lanes resumed from checkpoints made at different steps do not:
    the ones ahead wait until the others have caught up, and from then on the group updates as one
    stack (`_stack_key`) instead of lane by lane. A lane's run does not depend on when it steps."""
    if not lanes:
        return lanes
    fewest = min(lane.tr.counters.total_steps for lane in lanes)
    return [lane for lane in lanes if lane.tr.counters.total_steps == fewest]


def _start_episode(lane: _Lane) -> None:
    tr = lane.tr
    tr._episode_steps_in_flight = tr.counters.total_steps
    t0 = tr.timer.now()
    lane.td, lane.recorder = tr._reset(KIND_TRAIN, tr.counters.episodes)
    tr.timer.add("env", tr.timer.now() - t0)
    lane.res = EpisodeResult()
    tr.buffer.begin_episode()


def _tick(active: list[_Lane], updates: _Updates, overlap: _Overlap) -> None:
    """One step of every active lane: act, step, store, update."""
    t0 = time.perf_counter()
    learners = []
    for lane in active:
        tr = lane.tr
        lane.due = tr.counters.total_steps >= tr.cfg.exploration_steps
        lane.idx, lane.fault, lane.beside = None, False, False
        if lane.due:
            tr.agent.exploration_std = tr.cfg.exploration_noise_at(tr.counters.total_steps)
            lane.action = tr.agent.act(lane.td["observation"], explore=True)
            learners.append(lane)
        else:
            lane.action = tr.agent.random_action()
    update_groups = updates.groups(learners) if learners else []
    acting_s = time.perf_counter() - t0
    for lane in active:
        lane.tr.timer.add("acting", acting_s)
        if lane.due and overlap.beside:
            lane.idx = lane.tr.buffer.draw(lane.tr.cfg.updates_per_step * lane.tr.cfg.batch_size, ahead=1)
    after = overlap.step(active, [(g, g.lanes) for g in update_groups])
    for lane in active:
        _store(lane)
    for group, lanes in after:
        kept = [lane for lane in lanes if not lane.fault]
        if not kept:
            continue
        if len(kept) != len(lanes):
            raise RuntimeError("a step faulted in a lockstep group: only backends whose steps cannot fault train "
                               "several seeds at once")
        t3 = time.perf_counter()
        rows = [(lane.tr.buffer.gather(lane.idx, lane.tr.cfg.updates_per_step) if lane.idx is not None
                 else lane.tr.buffer.sample(lane.tr.cfg.updates_per_step, lane.tr.cfg.batch_size)) for lane in kept]
        t4 = time.perf_counter()
        group.update(rows)
        t5 = time.perf_counter()
        for lane in kept:
            lane.tr.timer.add("sampling", t4 - t3)
            lane.tr.timer.add("updates", t5 - t4)
    _note_best(active)


def _note_best(active: list[_Lane]) -> None:
    """After the tick's updates: a lane whose episode's return so far beats its run's best keeps
    its actor as the run's best policy (training.run.best, the paper's code's `best_` model)."""
    for lane in active:
        if lane.fault:  # a faulted step is no transition (every active lane has an episode in flight)
            continue
        tr = lane.tr
        tr.best.offer(lane.res.ret, tr.counters.total_steps, tr.counters.episodes + 1, tr.agent.policy_fingerprint)


def _store(lane: _Lane) -> None:
    """The step's transition into the lane's buffer and episode; a faulted step is none."""
    tr, res = lane.tr, lane.res
    nxt = lane.td["next"]
    if bool(nxt["fault"]):
        # A fault interrupted this step: it is no transition (no reward, no count towards --steps,
        # no updates after it). The steps before it were whole, verified steps, so their
        # transitions stay in the buffer; the episode ends, flagged, as truncated.
        if lane.beside:
            raise RuntimeError("a step faulted on a backend that declares steps_may_fault = False; "
                               "its updates have run: set steps_may_fault = True on that backend")
        res.fault = lane.fault = True
        log.warning("hardware fault: episode %d ended after %d good steps (kept); the faulted step is dropped",
                    tr.counters.episodes + 1, res.length)
        return
    res.add_step(nxt)
    tr.counters.total_steps += 1
    tr.buffer.add(lane.td["observation"], lane.action, float(nxt["reward"]), nxt["observation"],
                  bool(nxt["terminated"]))


def _episode_over(lane: _Lane) -> bool:
    nxt = lane.td["next"]
    over = lane.fault or bool(nxt["done"]) or lane.tr.counters.total_steps >= lane.tr.cfg.total_steps
    if not over:
        lane.td = nxt
    return over


def _end_episode(lane: _Lane) -> None:
    """Log the lane's episode; its evaluation and checkpoint when due."""
    tr, res, c, cfg = lane.tr, lane.res, lane.tr.counters, lane.tr.cfg
    tr.buffer.end_episode()
    tr._episode_steps_in_flight = None
    if lane.recorder is not None:
        tr._save_poll_log(lane.recorder, KIND_TRAIN, c.episodes)
    lane.res, lane.recorder = None, None
    c.episodes += 1
    c.wall_s = time.perf_counter() - tr._session[2]
    c.fault_episodes += int(res.fault)
    tr.train_log.append((c.episodes, c.total_steps, f"{res.ret:.6g}", int(res.success), res.length,
                         f"{c.wall_s:.3f}", int(res.fault)))
    c.train_rows += 1
    if not res.fault:
        tr.recent.append((res.ret, res.success))
    eval_due = c.episodes % cfg.eval_every_episodes == 0
    ckpt_due = c.episodes % cfg.checkpoint_every_episodes == 0 or c.total_steps >= cfg.total_steps
    if eval_due:
        tr.evaluate_now()
    if ckpt_due:
        c.training_done = c.total_steps >= cfg.total_steps
        tr.save_checkpoint()


def _rig_unavailable() -> type[BaseException]:
    from twin.backend import RigUnavailableError

    return RigUnavailableError


def _progress(trainers: list[Trainer], enabled: bool) -> _Progress | None:
    if not enabled:
        return None
    from tqdm import tqdm

    cfg = trainers[0].cfg
    seeds = ",".join(str(tr.cfg.seed) for tr in trainers)
    label = "seed" if len(trainers) == 1 else "seeds"
    total = sum(tr.cfg.total_steps for tr in trainers)
    done = sum(tr.counters.total_steps for tr in trainers)
    bar = tqdm(total=total, initial=done, unit="step", dynamic_ncols=True, mininterval=0.5, smoothing=0.05,
               desc=f"{cfg.algo} {cfg.task} {cfg.backend} {label} {seeds}")
    return _Progress(bar, shown=done, start=done)


def _postfix(trainers: list[Trainer], steps: int, seconds: float) -> dict[str, Any]:
    """Episodes, and the mean return and success over the recent episodes of every seed."""
    recent = [r for tr in trainers for r in tr.recent]
    n = len(recent)
    return {
        "ep": sum(tr.counters.episodes for tr in trainers),
        "ret": f"{sum(r for r, _ in recent) / n:.2f}" if n else "-",
        "succ": f"{sum(s for _, s in recent) / n:.2f}" if n else "-",
        "sps": f"{steps / seconds:.1f}" if seconds > 0 else "-",
    }


def train(trainer: Trainer) -> int:
    """Train (or resume) one run to its total steps, then its final test, summary and plot: the
    loop with this run as its one seed. 0, or EXIT_RIG_UNAVAILABLE."""
    return run_seeds([trainer], progress=trainer.progress)


def run_seeds(trainers: list[Trainer], progress: bool = True) -> int:
    """Start every run of `trainers` (resume checks, set-up), then train the unfinished ones
    together. One trainer: its own env (a worker process in sim, the rig in this process);
    several: one env worker process with a lane per seed."""
    worker = None
    for tr in trainers:
        tr.group_seeds = [t.cfg.seed for t in trainers]
    if len(trainers) > 1:
        _check_group(trainers)
        from training.run.env_worker import EnvProcess

        worker = EnvProcess([tr.cfg for tr in trainers])
        for k, tr in enumerate(trainers):
            tr.lane_env = worker.lane(k)
    try:
        started = []
        for tr in trainers:
            try:
                if tr.start():
                    started.append(tr)
            except _rig_unavailable() as exc:
                tr.close()
                print(f"gripper-twin train: cannot start on the {tr.cfg.backend} backend: {exc}", file=sys.stderr)
                return EXIT_RIG_UNAVAILABLE
        return train_lanes(started, progress=progress) if started else 0
    finally:
        for tr in trainers:
            tr.close()
        if worker is not None:
            worker.close()


def _check_group(trainers: list[Trainer]) -> None:
    from twin.backend import load_backend_class

    first = trainers[0].cfg
    seeds = [tr.cfg.seed for tr in trainers]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds must name each seed once, got {seeds}")
    if load_backend_class(first.backend).steps_may_fault:
        raise ValueError(f"--seeds trains several seeds at once on a backend whose steps cannot fault (sim); the "
                         f"{first.backend} backend is one rig: train one --seed at a time on it")
    if not first.overlap_env or first.log_polls:
        raise ValueError("--seeds steps the seeds' envs in one worker process: leave out --no-overlap and "
                         "--log-polls (or train one --seed at a time)")
    dirs = [Path(tr.paths.root).resolve() for tr in trainers]
    if len(set(dirs)) != len(dirs):
        raise ValueError("each seed of --seeds needs its own run folder")


__all__ = ["run_seeds", "train_lanes"]
