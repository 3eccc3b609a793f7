"""The training loop, for one seed or K seeds in lockstep (`gripper-twin train --seeds 10,11,12`).

Each seed is a lane: a `training.run.loop.Trainer` with its own run folder, config, replay buffer,
agent, generators, logs and checkpoints, in the single-seed format. Every tick, each lane that is
still training makes one environment step, in the TD3 reference's order:

    act -> step the env -> store the transition -> G gradient updates (after the random steps)

Lanes start, end, evaluate and checkpoint their episodes on their own: a lane whose episode ends
logs it, runs its evaluation episode when one is due (the other lanes wait; no updates run
meanwhile) and starts its next episode in the next tick. What the lanes share is the work of a
tick: the lanes are the seeds of one learner (training.algorithms.learner: built once, before the
first step; the fused TD3 / DDPG / SAC update as one stacked computation, any other learner seed by
seed inside it), and their envs step in one worker process, beside the updates, while
the rows those updates read are none that this tick writes (see `_rows_ahead`; the envs are one
vector env, training.run.vector_env). A lane's results do
not depend on its companions beyond float rounding: its episodes are seeded from its own seed
alone, its draws come from its own generators, and stacked updates equal single-seed ones to float
rounding (tests/test_train_stacked.py, tests/test_train_lockstep.py). One seed is the K = 1 case:
its one lane updates its learner of one seed. The loop is one function, `run_loop`; lanes resumed
from checkpoints made at different steps are levelled before it by `catch_up` (the same loop over
the lanes behind). A lane's run state changes only through training.run.state's functions and its
Trainer's own methods (an episode's end: `Trainer.end_training_episode`).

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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from training.algorithms.learner import Learner, learner_of, make_learner
from training.io import DiskFullError
from training.run.env_worker import EnvProcess
from training.run.episodes import EpisodeResult, policy_obs
from training.run.loop import EXIT_RIG_UNAVAILABLE, Trainer
from training.run.state import count_step, count_stacked_updates, count_step_beside_updates
from training.run.vector_env import VectorEnv
from training.timing import Timers
from twin.backend import RigUnavailableError, load_backend_class
from twin.episode import steps_may_fault

log = logging.getLogger(__name__)


@dataclass
class _Lane:
    """One seed's training episode in flight, between the loop's ticks."""

    tr: Trainer
    k: int  # its env's index in the lanes' vector env
    seed: int  # its seed's index in the lanes' learner
    td: Any = None  # the env state the next action is for
    nxt: Any = None  # the state after this tick's step
    res: EpisodeResult | None = None  # the episode in flight (None: start one)
    recorder: Any = None  # --log-polls
    action: torch.Tensor | None = None
    idx: torch.Tensor | None = None  # rows drawn ahead for this tick's updates
    beside: bool = False  # its updates ran while its env stepped
    fault: bool = False

    @property
    def steps(self) -> int:
        return self.tr.counters.total_steps

    @property
    def done(self) -> bool:
        return self.steps >= self.tr.cfg.total_steps and self.res is None


# --- the loop ----------------------------------------------------------------------------------------------
@dataclass
class _Progress:
    bar: Any
    shown: int = 0  # steps the bar shows
    start: int = 0  # steps done before this session
    episodes: int = 0  # episodes when the figures were last shown


def train_lanes(trainers: list[Trainer], progress: bool = True, learner: Learner | None = None,
                seeds: list[int] | None = None) -> int:
    """Train every run of `trainers` (started, not finished) to its total steps in lockstep; then
    each run's final test, summary and plot. `learner`: the runs' learner (make_learner), each
    trainer's agent its seed `seeds[i]` (default i); without it, or where a trainer's agent is not
    its seed's agent (a wrapped one), the agents are driven seed by seed (learner.SeedLoop).
    Returns 0, or EXIT_RIG_UNAVAILABLE from a lane whose rig gave up (a single-seed run on the
    real rig). Lanes resumed at different steps catch up first (`catch_up`), then `run_loop`
    steps them all together."""
    learner, index = learner_of([tr.agent for tr in trainers], learner,
                                list(range(len(trainers))) if seeds is None else seeds)
    envs = trainers[0].vector_env
    if any(tr.vector_env is not envs for tr in trainers):
        raise ValueError("the runs of a lockstep group step in one vector env: give each its lane of it (Trainer.open)")
    lanes = [_Lane(tr, tr.lane, index[k]) for k, tr in enumerate(trainers)]
    for tr in trainers:
        tr.begin_session()
    bar = _progress(trainers, progress)
    t_start = time.perf_counter()
    shown = (lambda: _show(bar, trainers, t_start)) if bar is not None else None
    try:
        catch_up(lanes, learner, envs, shown)
        run_loop(lanes, learner, envs, shown)
    except RigUnavailableError as exc:
        if bar is not None:
            bar.bar.close()
        return max(tr.stop_for_rig(exc) for tr in trainers)
    except DiskFullError as exc:
        for tr in trainers:
            tr.monitor.stopped(tr, "disk-full", str(exc))
        raise
    except KeyboardInterrupt:
        c = trainers[0].counters
        print(f"\nstopped at episode {c.episodes}; `--resume` continues from the last checkpoint "
              f"(every {trainers[0].cfg.checkpoint_every_episodes} episodes)", file=sys.stderr)
        raise
    finally:
        if bar is not None:
            bar.bar.close()
    train_wall = time.perf_counter() - t_start
    return max(tr.finish(train_wall) for tr in trainers)


def catch_up(lanes: list[_Lane], learner: Learner, envs: VectorEnv, on_tick: Callable[[], None] | None = None) -> None:
    """Lanes resumed from checkpoints made at different steps, level: the lanes with the fewest
    steps run alone (`run_loop`) until they reach the next lanes' steps, then with those, until all
    unfinished lanes have the same steps. Lanes started together are level already (nothing runs).
    A lane's run does not depend on when it steps; from here on the learner updates the lanes together
    (training.algorithms.fused.FusedSeeds: as one stack)."""
    while len(counts := sorted({lane.steps for lane in lanes if not lane.done})) > 1:
        run_loop([lane for lane in lanes if not lane.done and lane.steps == counts[0]], learner, envs, on_tick,
                 until_steps=counts[1])


def run_loop(lanes: list[_Lane], learner: Learner, envs: VectorEnv, on_tick: Callable[[], None] | None = None,
             until_steps: int | None = None) -> None:
    """The training loop over level lanes, in the TD3 reference's order, every tick one env step of
    each lane that is still training (or, with `until_steps`, below that many steps):

        act -> step the envs -> store the transitions -> G gradient updates each -> log

    The updates run beside the step (the one `if` below) where that computes the same: the envs step
    in a worker process and none of the rows the updates read is one that this step writes (the
    rows are drawn before the step, `_rows_ahead`); else they follow it, on the same rows. A lane whose
    episode ends logs it, with its evaluation and checkpoint when due (training.run.loop.Trainer)."""
    while active := [lane for lane in lanes if not lane.done and (until_steps is None or lane.steps < until_steps)]:
        clock = Timers([lane.tr.timer for lane in active])
        for lane in active:  # a lane whose episode ended last tick starts its next one
            if lane.res is None:
                t0 = lane.tr.timer.now()
                lane.td, lane.recorder = lane.tr.begin_training_episode()
                lane.tr.timer.add("env", lane.tr.timer.now() - t0)
                lane.res = EpisodeResult()
                lane.tr.buffer.begin_episode()
        # act: random actions in the exploration steps, the policy's with exploration noise after them
        with clock.section("acting"):
            learning = _act(active, learner)
        # step the envs, the updates beside the step where their rows allow it
        with clock.section("sampling"):
            rows = _rows_ahead(learning) if envs.background and learning else None
        envs.step_async([lane.k for lane in active], torch.stack([lane.action for lane in active]))
        if rows is not None:
            with clock.section("updates"):
                _update(learner, learning, rows)
        for lane, nxt in zip(active, envs.step_wait()):
            lane.nxt = nxt
        if rows is None:  # the step's seconds: all "env"; beside the updates, its worker's, and the wait
            clock.add("env", envs.wait_s)
        else:
            clock.add("env", envs.step_s)
            clock.add("env_beside_updates", envs.step_s)
            clock.add("env_wait", envs.wait_s)
        # store the transitions
        for lane in active:
            _store(lane)
        # the updates that follow the step (a faulted step is no transition and is followed by none)
        if learning and rows is None:
            _update_after(learner, learning, clock)
        # log: the best policy, the monitor, and the episodes that ended
        _note_best(active)
        for lane in learning:
            lane.tr.monitor.updates(lane.tr)
        for lane in active:
            if not (lane.fault or bool(lane.nxt["done"]) or lane.steps >= lane.tr.cfg.total_steps):
                lane.td = lane.nxt
                continue
            lane.tr.buffer.end_episode()
            lane.tr.end_training_episode(lane.res, lane.recorder)
            lane.res, lane.recorder = None, None
        if on_tick is not None:
            on_tick()


def _act(active: list[_Lane], learner: Learner) -> list[_Lane]:
    """The lanes' actions for this tick into their env states, one learner call per kind: random
    ones during the exploration steps, the policy's with exploration noise after them. Returns
    the lanes whose updates follow the step."""
    learning, exploring = [], []
    for lane in active:
        lane.idx, lane.fault, lane.beside = None, False, False
        (learning if lane.steps >= lane.tr.cfg.exploration_steps else exploring).append(lane)
    if exploring:
        for lane, a in zip(exploring, learner.random_actions([lane.seed for lane in exploring])):
            lane.action = a
    by_std: dict[float | None, list[_Lane]] = {}  # lanes level in steps share it
    for lane in learning:
        by_std.setdefault(lane.tr.cfg.exploration_noise_at(lane.steps), []).append(lane)
    for std, lanes in by_std.items():
        obs = torch.stack([policy_obs(lane.td) for lane in lanes])
        for lane, a in zip(lanes, learner.act(obs, explore=True, std=std, seeds=[lane.seed for lane in lanes])):
            lane.action = a
    return learning


def _rows_ahead(learners: list[_Lane]) -> list[torch.Tensor] | None:
    """Each learning lane's rows for this tick's updates, drawn before its step (over the buffer
    and the row the step will write): the rows, when the updates can run beside the step (no lane
    drew that row), else None (they follow it, on the same rows). Beside or after, the updates
    read the same data, in the same order, with the same generators."""
    if not all(lane.tr.buffer.draws_ahead for lane in learners):  # the image replay: the updates follow the step
        return None
    for lane in learners:
        lane.idx = lane.tr.buffer.draw(lane.tr.cfg.updates_per_step * lane.tr.cfg.batch_size, ahead=1)
    if any(bool((lane.idx == lane.tr.buffer.next_row).any()) for lane in learners):
        return None
    for lane in learners:
        lane.beside = True
        count_step_beside_updates(lane.tr.state)
    return [lane.tr.buffer.gather(lane.idx, lane.tr.cfg.updates_per_step) for lane in learners]


def _update(learner: Learner, lanes: list[_Lane], rows: list[torch.Tensor]) -> None:
    """The lanes' G updates each, one learner call."""
    learner.update(torch.stack(rows), [lane.seed for lane in lanes])
    for lane, r in zip(lanes, rows):
        if learner.in_stack(lane.seed):
            count_stacked_updates(lane.tr.state, r.shape[0])


def _update_after(learner: Learner, lanes: list[_Lane], clock: Timers) -> None:
    """The updates after the step (rows drawn ahead, or sampled now): a faulted step is no
    transition and is followed by none."""
    kept = [lane for lane in lanes if not lane.fault]
    if not kept:
        return
    if len(kept) != len(lanes):
        raise RuntimeError("a step faulted in a lockstep group: only backends whose steps cannot fault train "
                           "several seeds at once")
    with clock.section("sampling"):
        rows = [(lane.tr.buffer.gather(lane.idx, lane.tr.cfg.updates_per_step) if lane.idx is not None
                 else lane.tr.buffer.sample(lane.tr.cfg.updates_per_step, lane.tr.cfg.batch_size)) for lane in kept]
    with clock.section("updates"):
        _update(learner, kept, rows)


def _show(bar: _Progress, trainers: list[Trainer], t_start: float) -> None:
    """The steps done; the recent episodes' figures whenever an episode has ended."""
    total = sum(tr.counters.total_steps for tr in trainers)
    bar.bar.update(total - bar.shown)
    bar.shown = total
    episodes = sum(tr.counters.episodes for tr in trainers)
    if episodes != bar.episodes:
        bar.episodes = episodes
        bar.bar.set_postfix(_postfix(trainers, total - bar.start, time.perf_counter() - t_start), refresh=False)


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
    tr, res, nxt = lane.tr, lane.res, lane.nxt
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
    count_step(tr.state)
    tr.buffer.add(policy_obs(lane.td), lane.action, float(nxt["reward"]), policy_obs(nxt),
                  bool(nxt["terminated"]))


def _progress(trainers: list[Trainer], enabled: bool) -> _Progress | None:
    if not enabled:
        return None
    cfg = trainers[0].cfg
    seeds = ",".join(str(tr.cfg.seed) for tr in trainers)
    label = "seed" if len(trainers) == 1 else "seeds"
    total = sum(tr.cfg.total_steps for tr in trainers)
    done = sum(tr.counters.total_steps for tr in trainers)
    bar = tqdm(total=total, initial=done, unit="step", dynamic_ncols=True, mininterval=0.5, smoothing=0.05,
               desc=f"{cfg.algo} {cfg.task} {cfg.backend} {label} {seeds}")
    return _Progress(bar, shown=done, start=done, episodes=sum(tr.counters.episodes for tr in trainers))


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
    several: one env worker process with a lane per seed, which steps them one after the other
    (K worker processes, measured, were no faster on 2 cores: docs/results/training-redesign/)."""
    worker = None
    seeds = [tr.cfg.seed for tr in trainers]
    if len(trainers) > 1:
        _check_group(trainers)
        worker = EnvProcess([tr.cfg for tr in trainers])
    try:
        for k, tr in enumerate(trainers):
            existed = tr.folder.root.exists()
            try:
                tr.open(vector_env=worker, lane=k, group_seeds=seeds)
            except RigUnavailableError as exc:
                tr.close()
                tr.folder.remove_unstarted(made_folder=not existed)
                print(f"gripper-twin train: cannot start on the {tr.cfg.backend} backend: {exc}", file=sys.stderr)
                return EXIT_RIG_UNAVAILABLE
        # the one learner of the run's seeds, built once; each seed's run restores its checkpoint into it
        learner = make_learner([tr.cfg for tr in trainers], trainers[0].obs_dim, trainers[0].act_dim)
        started = [k for k, tr in enumerate(trainers) if tr.start(learner.seed_agent(k))]
        if not started:
            return 0
        return train_lanes([trainers[k] for k in started], progress=progress, learner=learner, seeds=started)
    finally:
        for tr in trainers:
            tr.close()
        if worker is not None:
            worker.close()


def _check_group(trainers: list[Trainer]) -> None:
    first = trainers[0].cfg
    seeds = [tr.cfg.seed for tr in trainers]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds must name each seed once, got {seeds}")
    if steps_may_fault(load_backend_class(first.backend), first):
        if first.valve_sensor == "camera" and not load_backend_class(first.backend).steps_may_fault:
            raise ValueError("--seeds trains several seeds at once only where no step can fault; with --valve-sensor "
                             "camera a step faults when no frame shows the marker: train one --seed at a time")
        raise ValueError(f"--seeds trains several seeds at once on a backend whose steps cannot fault (sim); the "
                         f"{first.backend} backend is one rig: train one --seed at a time on it")
    if not first.overlap_env or first.log_polls or first.twin_monitor:
        raise ValueError("--seeds steps the seeds' envs in one worker process: leave out --no-overlap, "
                         "--log-polls and --twin-monitor (or train one --seed at a time)")
    dirs = [Path(tr.folder.root).resolve() for tr in trainers]
    if len(set(dirs)) != len(dirs):
        raise ValueError("each seed of --seeds needs its own run folder")


__all__ = ["run_seeds", "train_lanes", "catch_up", "run_loop"]
