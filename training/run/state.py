"""What a run has done so far, as one record, and the free functions that advance it.

`RunState` is the part of a run that its checkpoint carries besides the learner and the replay
buffer (the counters, the commits of the sessions that trained it, the best policy) and what the
progress bar and the monitor read of it (the recent episodes), with this session's own counts
(steps beside the updates, updates in a stack) that go into summary.json. The training loop
(training.run.lockstep) advances it only through the functions here, and a resume builds a new
one from the checkpoint (`state_from_payload`): no other module writes its fields.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from training.io import read_csv
from training.run.best import BestPolicy
from training.run.episodes import EpisodeResult


@dataclass
class Counters:
    """The run's counts over all its sessions (in the checkpoint as a dict: `as_dict`)."""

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
class RunState:
    """A run's progress: counters, the recent training episodes (return, success), the best policy,
    the commit of every session that trained it, and this session's counts for summary.json."""

    window_episodes: int
    counters: Counters = field(default_factory=Counters)
    recent: deque[tuple[float, bool]] = field(init=False)
    best: BestPolicy = field(default_factory=BestPolicy)  # the paper's code's `best_` model (training.run.best)
    commits: list[str] = field(default_factory=list)  # in order; a resumed run may span several
    steps_beside_updates: int = 0  # this session's env steps that ran beside their updates
    updates_stacked: int = 0  # this session's gradient updates run in a stack of seeds

    def __post_init__(self) -> None:
        self.recent = deque(maxlen=self.window_episodes)


def state_from_payload(payload: dict[str, Any], window_episodes: int, train_csv: Path) -> RunState:
    """The state a checkpoint (training.run.checkpoint.run_payload's) left, with the recent episodes
    read back from the train.csv rows it counts (the rows beyond them are dropped by the caller)."""
    state = RunState(window_episodes, counters=Counters(**payload["counters"]))
    if payload.get("best_policy") is not None:  # checkpoints from before it was kept have none
        state.best.load_state_dict(payload["best_policy"])
    # checkpoints from before the list was kept: the sessions before this one are unknown
    state.commits = list(payload.get("git_commits", ["unknown (before git_commits were kept)"]))
    rows = read_csv(train_csv)[:state.counters.train_rows]
    kept = [r for r in rows if r["fault"] != "1"]
    for row in kept[-window_episodes:]:
        state.recent.append((float(row["return"]), row["success"] == "1"))
    return state


def note_commit(state: RunState, commit: str) -> None:
    """This session's code, once, after the sessions before it."""
    if not state.commits or state.commits[-1] != commit:
        state.commits.append(commit)


def count_step(state: RunState) -> None:
    """One good env step (a faulted step is none)."""
    state.counters.total_steps += 1


def roll_back_steps(state: RunState, total_steps: int) -> None:
    """The episode in flight is dropped (the rig gave up): the step count it started from."""
    state.counters.total_steps = int(total_steps)


def count_step_beside_updates(state: RunState) -> None:
    """This session's env steps whose updates ran beside them (summary.json)."""
    state.steps_beside_updates += 1


def count_stacked_updates(state: RunState, updates: int) -> None:
    """This session's gradient updates run in a stack of seeds (summary.json)."""
    state.updates_stacked += updates


def count_episode(state: RunState, res: EpisodeResult, wall_s: float) -> None:
    """A training episode ended (its train.csv row is the caller's to write, then `count_row`)."""
    c = state.counters
    c.episodes += 1
    c.wall_s = wall_s
    c.fault_episodes += int(res.fault)
    if not res.fault:
        state.recent.append((res.ret, res.success))


def count_row(state: RunState, log: str) -> None:
    """A row written to the run's "train" or "eval" log."""
    if log == "train":
        state.counters.train_rows += 1
    elif log == "eval":
        state.counters.eval_rows += 1
    else:
        raise ValueError(f"no log named {log!r}")


def count_evaluation(state: RunState) -> None:
    state.counters.evals += 1


def mark_training_done(state: RunState, total_steps: int) -> None:
    """At a checkpoint: whether the run has trained its `total_steps`."""
    state.counters.training_done = state.counters.total_steps >= total_steps


def set_wall_s(state: RunState, wall_s: float) -> None:
    state.counters.wall_s = wall_s


__all__ = ["Counters", "RunState", "state_from_payload", "note_commit", "count_step", "roll_back_steps",
           "count_step_beside_updates", "count_stacked_updates", "count_episode", "count_row", "count_evaluation", "mark_training_done", "set_wall_s"]
