"""Where do a trained policy's test episodes fail, and what does its critic believe there?

For each run folder (or every run of a grid folder) this replays the final test with the run's
last checkpoint (the same 20 seeded episodes as `final_test.csv`, deterministic policy, the run's
own env settings) step by step, and sorts every failed episode by how it ended:

  stalled near the goal  it came within twice the success tolerance of the goal and ended there,
                         the valve no longer moving by the no-progress band per step (-1 a step)
  near, then lost        it came within twice the success tolerance and ended farther away
  never near             it never came within twice the success tolerance of the goal

(the run's task definition's tolerances, twin/task_def.py). It counts the joint moves that end on
the step rule's timeout (`StepRule.step_timeout_s`: 5 s for "lab", 2 s for "strict") and, for
those, whether the joint farthest from its goal was still travelling in the last 0.5 s (a long move
at the speed limit) or had stopped or jittered (a finger blocked, contact chatter).

It also prints the critic's value of the policy's action, Q(s, pi(s)) (TD3 and SAC: the first
critic; DDPG: its only one), at the first state of each episode and over all visited states, next
to the range the paper's rewards allow: a step earns at most +10 and at least -1, so with gamma =
0.99 any Q above 10 or below -100 is over- or underestimated (a critic running away: DDPG).

    .venv/bin/python benchmarks/failure_modes.py RUN_OR_GRID... [--episodes 20]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from training.reports.grid import finished_policies, why_skipped
from training.run.env_factory import default_env_factory
from training.run.loop import KIND_TEST, episode_seed, load_agent_from_run
from twin.servo_io import ServoIOWrapper
from twin.units import angular_distance_deg
from twin.task_def import get_task_def


def q_value(agent, obs: torch.Tensor) -> float:
    """Q1(s, pi(s)) of a fused agent (TD3/DDPG/SAC: the first critic, the deterministic action)."""
    return float(agent.q_of_policy(obs.reshape(1, -1))[0])


class MoveLog(ServoIOWrapper):
    """Around a ServoBackend's I/O (add_io_wrapper): per move (a goal write and the polls until the
    next) its duration, and at a timeout whether the joint farthest from its goal kept travelling
    over the last 0.5 s (net motion >= 80 % of its path length there, more than 10 raw steps)."""

    def __init__(self, inner, backend) -> None:
        super().__init__(inner)
        self.backend, self.polls, self.moves, self.timeouts, self.travelling = backend, [], 0, 0, 0
        self._goal, self._t0 = None, 0.0

    def write_goal_steps(self, goal_step) -> None:
        self.finish()
        self.inner.write_goal_steps(goal_step)
        self._goal, self._t0, self.polls = np.asarray(goal_step), self.inner.now_s(), []
        self.moves += 1

    def read_joint_steps(self):
        steps = self.inner.read_joint_steps()
        self.polls.append((self.inner.now_s(), steps.copy()))
        return steps

    def finish(self) -> None:
        """Account for the move in flight (the next goal write does this too)."""
        goal, self._goal = self._goal, None
        if goal is None or len(self.polls) <= 2:
            return
        if self.polls[-1][0] - self._t0 >= self.backend.step_rule.step_timeout_s - 1e-6:
            self.timeouts += 1
            arr = np.array([steps for _, steps in self.polls])
            j = int(np.abs(goal - arr[-1]).argmax())
            window = max(2, int(0.5 / self.backend.rig.poll_interval_s))
            tail = arr[-window:, j].astype(float)
            path = float(np.abs(np.diff(tail)).sum())
            self.travelling += int(path > 10 and abs(tail[-1] - tail[0]) >= 0.8 * path)


def trace_run(run_dir: Path, episodes: int) -> dict:
    cfg, agent, _ = load_agent_from_run(run_dir)
    env = default_env_factory(cfg, None)
    logs: list[MoveLog] = []
    env.backend.add_io_wrapper(lambda io: logs.append(MoveLog(io, env.backend)) or logs[-1])
    definition = get_task_def(cfg.task_def)
    near_deg = 2.0 * definition.success_tolerance_deg
    kinds = {"success": 0, "stalled near the goal": 0, "near, then lost": 0, "never near": 0}
    q_first, q_all, lengths, final_err = [], [], [], []
    try:
        for k in range(episodes):
            env.set_seed(episode_seed(cfg.seed, KIND_TEST, k))
            td = env.reset()
            obs = td["observation"]
            q_first.append(q_value(agent, obs))
            dist, moved = [], []
            for _ in range(cfg.max_episode_steps):
                q_all.append(q_value(agent, obs))
                td["action"] = agent.act(obs, explore=False)
                td = env.step(td)
                nxt = td["next"]
                d = float(angular_distance_deg(float(nxt["goal_angle_deg"]), float(nxt["valve_angle_deg"])))
                moved.append(abs(d - dist[-1]) >= definition.noise_tolerance_deg if dist else True)
                dist.append(d)
                if bool(nxt["done"]):
                    break
                td, obs = nxt, nxt["observation"]
            lengths.append(len(dist))
            final_err.append(dist[-1])
            if bool(nxt["success"]):
                kinds["success"] += 1
            elif min(dist) >= near_deg:
                kinds["never near"] += 1
            elif dist[-1] < near_deg and not any(moved[-5:]):
                kinds["stalled near the goal"] += 1
            else:
                kinds["near, then lost"] += 1
    finally:
        env.close()
    for log in logs:
        log.finish()
    n_moves, n_timeouts = sum(log.moves for log in logs), sum(log.timeouts for log in logs)
    n_travelling = sum(log.travelling for log in logs)
    return {"run": run_dir.name, "algo": cfg.algo, "task_def": cfg.task_def,
            "episodes": episodes, **kinds, "q_first_mean": float(np.mean(q_first)),
            "q_visited_min": float(np.min(q_all)), "q_visited_max": float(np.max(q_all)),
            "mean_length": float(np.mean(lengths)), "moves": n_moves,
            "timeout_share": n_timeouts / max(1, n_moves),
            "timeouts_still_travelling": n_travelling / max(1, n_timeouts)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args()
    runs, skipped = finished_policies(args.paths)
    for r in skipped:
        print(f"skipped {r}: {why_skipped(r)}")
    if not runs:
        raise SystemExit("no finished run under " + ", ".join(map(str, args.paths)))
    rows = []
    print("| run | task definition | success | stalled near the goal | near, then lost | never near | mean length | "
          "Q(s0, pi) mean | Q visited min..max | moves on the 2 s timeout | of those, still travelling |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for run in runs:
        r = trace_run(run, args.episodes)
        rows.append(r)
        print(f"| {r['run']} | {r['task_def']} | {r['success']}/{r['episodes']} | {r['stalled near the goal']} | "
              f"{r['near, then lost']} | {r['never near']} | {r['mean_length']:.1f} | {r['q_first_mean']:.1f} | "
              f"{r['q_visited_min']:.1f}..{r['q_visited_max']:.1f} | {r['timeout_share']:.0%} | "
              f"{r['timeouts_still_travelling']:.0%} |", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
