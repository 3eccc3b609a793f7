"""A run's summary.json: its result, this session's speed and where the time went, the critic's
check, the rig's health, and what ran it (versions, git commits, host)."""

from __future__ import annotations

import logging
import os
import platform
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from training.io import read_csv
from training.paper import paper_success
from training.versions import lock_differences, package_versions
from training.run.state import RunState
from twin.task_def import get_task_def

log = logging.getLogger(__name__)


def git_commit(path: Path) -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=path, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=path,
                               capture_output=True, text=True, timeout=10)
        commit = out.stdout.strip() or "unknown"
        return commit + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@dataclass
class Session:
    """What summary.json says of the session that wrote it."""

    train_wall_s: float  # the training loop's wall-clock seconds
    env_steps: int  # this session's env steps and gradient updates
    gradient_updates: int
    update_threads: int  # torch threads of the updates
    env_beside_updates: bool  # the env stepped beside the updates
    seeds_in_lockstep: list[int]  # the seeds trained together with this one
    commit: str  # this session's code


def run_summary(cfg: Any, state: RunState, session: Session, *, agent: Any, buffer: Any, obs_dim: int, env: Any,
                faults_csv: Path, timers: dict[str, float], final: dict[str, Any] | None,
                paper: dict[str, Any] | None, twin_monitor: Any = None) -> dict[str, Any]:
    """summary.json of a run after its training and final test (`final`, and `paper`: the paper's own
    final test, training/run/paper_test.py); `timers`: the run's seconds by section this session."""
    c, wall = state.counters, session.train_wall_s
    steps, updates = session.env_steps, session.gradient_updates
    breakdown = {**timers, **{f"update_{k}": v for k, v in agent.timer.as_dict().items()}}
    summary = {
        "algo": cfg.algo, "task": cfg.task, "backend": cfg.backend, "seed": cfg.seed, "impl": cfg.impl,
        "final_success_rate": final["success_rate"] if final else None,
        "final_test": final,
        "paper_test": paper,
        "paper_real_rig_success_rate": paper_success(cfg.algo, cfg.task),
        "total_steps": c.total_steps, "episodes": c.episodes, "evaluations": c.evals,
        "fault_episodes": c.fault_episodes, "gradient_updates": agent.n_updates,
        "wall_s": round(c.wall_s, 3),
        "this_session": {
            "train_wall_s": round(wall, 3), "env_steps": steps, "gradient_updates": updates,
            "env_steps_per_s": round(steps / wall, 2) if wall > 0 else None,
            "gradient_updates_per_s": round(updates / wall, 1) if wall > 0 else None,
            "time_breakdown_s": {k: round(v, 3) for k, v in sorted(breakdown.items())},
            "num_threads": cfg.num_threads,
            "update_threads": session.update_threads,
            "env_beside_updates": session.env_beside_updates,
            "steps_beside_updates": state.steps_beside_updates,
            "updates_stacked": state.updates_stacked,
            "seeds_in_lockstep": session.seeds_in_lockstep,
        },
        "env_steps_per_s": round(steps / wall, 2) if wall > 0 else None,
        "gradient_updates_per_s": round(updates / wall, 1) if wall > 0 else None,
        "best_policy": state.best.summary(),
        "critic": critic_check(agent, buffer, obs_dim, cfg.task_def, cfg.gamma, cfg.reward_contact),
        "rig_health": rig_health(env, faults_csv),
        "versions": package_versions(),
        "versions_vs_lock": lock_differences(),  # the tested set (requirements.lock) and what differs
        "git_commit": session.commit,  # this session's code
        "git_commits": list(state.commits),  # every session's, in order: a resumed run may span several
        "host": {"platform": platform.platform(), "cpus": os.cpu_count()},
    }
    if twin_monitor is not None:  # --twin-monitor: how far the twin's predictions of the episodes were
        summary["twin_monitor"] = twin_monitor.summary()
    return summary


def critic_check(agent: Any, buffer: Any, obs_dim: int, task_def: str, gamma: float,
                 reward_contact: float = 0.0) -> dict[str, Any] | None:
    """The final critic's Q1(s, pi(s)) over (up to 4096, evenly spaced) replay states, against
    the most any return can be (TaskDefinition.value_upper_bound, with the env's contact reward,
    at most `reward_contact` a step); a warning when it is above.
    None for an empty buffer or an agent without q_of_policy (a test's stand-in)."""
    q_fn = getattr(agent, "q_of_policy", None)
    if q_fn is None or len(buffer) == 0:
        return None
    q = q_fn(buffer.policy_inputs(4096))  # evenly spaced states: no draw from any generator
    bound = get_task_def(task_def).value_upper_bound(gamma, step_reward_extra=reward_contact)
    out = {"q_mean": round(float(q.mean()), 3), "q_min": round(float(q.min()), 3),
           "q_max": round(float(q.max()), 3), "q_upper_bound": round(bound, 3),
           "states": int(q.numel()), "overestimated": bool(float(q.max()) > bound)}
    if out["overestimated"]:
        log.warning("the critic values some states at %.0f, above the %.0f that any return can reach: it has "
                    "diverged (summary.json: critic)", out["q_max"], bound)
    return out


def rig_health(env: Any, faults_csv: Path) -> dict[str, Any]:
    """The backend's counts of retried packets, faults and recoveries this session ({} in sim), and
    under "whole_run" the faults.csv counts of every session of the run (a resumed run's earlier
    faults and give-ups included: the backend's own counts start again with each connect)."""
    backend = getattr(env, "backend", None)
    health = dict(backend.health()) if backend is not None else {}
    whole = fault_log_counts(faults_csv)
    if whole is not None:
        health["whole_run"] = whole
    return health


# faults.csv actions (hardware/fault_log.py) counted over a whole run, under the names rig_health uses
FAULT_LOG_ACTIONS = {"detected": "faults", "recovered": "recoveries", "given-up": "given_up",
                     "operator": "operator_answers", "manual": "operator_waits"}


def fault_log_counts(path: Path) -> dict[str, Any] | None:
    """Counts of a run's faults.csv over all its sessions: faults detected (a recovery's first
    detection, attempt 0), recoveries, give-ups, operator waits and answers, and the episodes that
    faulted; None where there is no faults.csv (sim). Read as CSV: training reads the file the
    real backend writes, not the backend's code (imports go training -> twin <- hardware)."""
    if not Path(path).is_file():
        return None
    rows = read_csv(path)
    counts: dict[str, Any] = {name: 0 for name in FAULT_LOG_ACTIONS.values()}
    for r in rows:
        name = FAULT_LOG_ACTIONS.get(r.get("action", ""))
        if name == "faults" and r.get("attempt") not in ("0", ""):
            continue  # a re-detection during its own recovery is the same fault
        if name is not None:
            counts[name] += 1
    summaries = [r for r in rows if r.get("action") == "episode-summary"]
    counts["episodes_logged"] = len(summaries)
    counts["episodes_faulted"] = sum(r.get("outcome") == "faulted" for r in summaries)
    return counts
