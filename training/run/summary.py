"""A run's summary.json: its result, this session's speed and where the time went, the critic's
check, the rig's health, and what ran it (versions, git commits, host)."""

from __future__ import annotations

import logging
import os
import platform
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Any

from training.io import read_csv
from training.paper import paper_success
from training.versions import lock_differences, package_versions
from twin.task_def import get_task_def

if TYPE_CHECKING:
    from training.run.loop import Trainer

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


def run_summary(tr: Trainer, train_wall_s: float, steps: int, updates: int) -> dict[str, Any]:
    """summary.json of a run after its training and final test; `steps`, `updates`: this session's."""
    cfg, c = tr.cfg, tr.counters
    breakdown = {**tr.timer.as_dict(), **{f"update_{k}": v for k, v in tr.agent.timer.as_dict().items()}}
    summary = {
        "algo": cfg.algo, "task": cfg.task, "backend": cfg.backend, "seed": cfg.seed, "impl": cfg.impl,
        "final_success_rate": tr.final["success_rate"] if tr.final else None,
        "final_test": tr.final,
        "paper_test": tr.paper,  # the paper's own final test (training/run/paper_test.py)
        "paper_real_rig_success_rate": paper_success(cfg.algo, cfg.task),
        "total_steps": c.total_steps, "episodes": c.episodes, "evaluations": c.evals,
        "fault_episodes": c.fault_episodes, "gradient_updates": tr.agent.n_updates,
        "wall_s": round(c.wall_s, 3),
        "this_session": {
            "train_wall_s": round(train_wall_s, 3), "env_steps": steps, "gradient_updates": updates,
            "env_steps_per_s": round(steps / train_wall_s, 2) if train_wall_s > 0 else None,
            "gradient_updates_per_s": round(updates / train_wall_s, 1) if train_wall_s > 0 else None,
            "time_breakdown_s": {k: round(v, 3) for k, v in sorted(breakdown.items())},
            "num_threads": cfg.num_threads,
            "update_threads": tr.update_threads,
            "env_beside_updates": tr.overlap,
            "steps_beside_updates": tr.steps_beside_updates,
            "updates_stacked": tr.updates_stacked,
            "seeds_in_lockstep": tr.group_seeds,
        },
        "env_steps_per_s": round(steps / train_wall_s, 2) if train_wall_s > 0 else None,
        "gradient_updates_per_s": round(updates / train_wall_s, 1) if train_wall_s > 0 else None,
        "best_policy": tr.best.summary(),
        "critic": critic_check(tr.agent, tr.buffer, tr.obs_dim, cfg.task_def, cfg.gamma, cfg.reward_contact),
        "rig_health": rig_health(tr),
        "versions": package_versions(),
        "versions_vs_lock": lock_differences(),  # the tested set (requirements.lock) and what differs
        "git_commit": tr.commit,  # this session's code
        "git_commits": list(tr.commits),  # every session's, in order: a resumed run may span several
        "host": {"platform": platform.platform(), "cpus": os.cpu_count()},
    }
    if tr.twin_monitor is not None:  # --twin-monitor: how far the twin's predictions of the episodes were
        summary["twin_monitor"] = tr.twin_monitor.summary()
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


def rig_health(tr: Trainer) -> dict[str, Any]:
    """The backend's counts of retried packets, faults and recoveries this session ({} in sim), and
    under "whole_run" the faults.csv counts of every session of the run (a resumed run's earlier
    faults and give-ups included: the backend's own counts start again with each connect)."""
    backend = getattr(tr.env, "backend", None)
    health = dict(backend.health()) if backend is not None else {}
    whole = fault_log_counts(tr.paths.faults)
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
