"""How much can K seeds in lockstep (one process, stacked networks) gain over K separate runs?

Issue 11 asks for K seeds trained in lockstep: the K agents' networks stacked so that one batched
kernel updates all of them, and the K twins stepped together. This script measures, in one run,
on one torch thread at the paper's batch 32, G = 7, 256x256, for one algorithm (`--algo`, TD3 by
default):

  1. per seed, G updates of K separate single-seed agents (training.algorithms.fused: one seed's cost)
     against the same K seeds in one stacked update (training.algorithms.fused: one learner of K seeds),
     K = 1, 2, 5, 10; rounds alternate between the two and each figure is the best of its rounds, so a load
     that comes and goes hits both alike;
  2. one env step of the twin under random actions, and the raw MuJoCo physics it contains (the
     same number of mj_step calls on the same model): the difference is the per-poll Python of the
     firmware emulation and the step rule, the part that stepping K twins together could share;

and prints the per-seed cost of one env step plus its G updates, today and in lockstep, between
two bounds for the env: as today (nothing shared) and physics only (all of its Python shared).
These are the bounds; benchmarks/seeds_speed.py measures the lockstep loop itself.

    .venv/bin/python benchmarks/lockstep_bound.py [--algo td3|ddpg|sac] [--rounds 5] [--repeats 20] [--env-steps 200]

Figures depend on the machine and its load; the ratios are measured in one run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from twin.servo_io import AfterWait

from training.algorithms.agents import make_agent
from training.algorithms.replay import Layout
from training.algorithms.fused import FusedSeeds
from training.config import TrainConfig

OBS_DIM, ACT_DIM, G, BATCH = 19, 9, 7, 32
PAPER_STEPS = 60_000


def _agents(algo: str, seeds: list[int], hidden: int = 256) -> list:
    out = []
    for seed in seeds:
        cfg = TrainConfig(algo=algo, hidden_sizes=(hidden, hidden), seed=seed).resolved()
        torch.manual_seed(seed)
        out.append(make_agent(cfg, OBS_DIM, ACT_DIM, torch.Generator().manual_seed(seed)))
    return out


def _rows(k: int) -> torch.Tensor:
    rows = torch.randn(k, G, BATCH, Layout(OBS_DIM, ACT_DIM).width, generator=torch.Generator().manual_seed(1))
    rows[..., -1] = 0.0  # not terminated
    return rows


def update_per_seed_s(algo: str, k: int, rounds: int, repeats: int) -> tuple[float, float]:
    """(K separate agents, one stack of K) seconds per seed for one call of G updates: best round."""
    separate = _agents(algo, list(range(k)))
    stacked = FusedSeeds.of_agents(_agents(algo, list(range(k))))
    rows = _rows(k)
    best_sep = best_stk = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(repeats):
            for agent, r in zip(separate, rows):
                agent.update(r)
        best_sep = min(best_sep, (time.perf_counter() - t0) / repeats / k)
        t0 = time.perf_counter()
        for _ in range(repeats):
            stacked.update(rows)
        best_stk = min(best_stk, (time.perf_counter() - t0) / repeats / k)
    return best_sep, best_stk


def env_step_s(steps: int) -> tuple[float, float]:
    """(env step, the raw physics inside it) seconds per env step, random actions, task 90."""
    import mujoco

    import twin

    env = twin.make_env("90", backend="sim", seed=0)
    rng = np.random.default_rng(0)
    calls = [0]
    sim = env.backend.sim

    def counting(duration_s: float) -> None:  # every wait of the step rule: one control tick here
        calls[0] += round(duration_s / sim.control_dt_s) or 1

    try:
        td = env.reset()
        env.backend.add_io_wrapper(lambda io: AfterWait(io, counting))  # a few % of overhead on top
        calls[0] = 0
        t0 = time.perf_counter()
        for _ in range(steps):
            td["action"] = torch.as_tensor(rng.uniform(-1, 1, 9), dtype=torch.float32)
            td = env.step(td)["next"]
            if bool(td["done"]):
                td = env.reset()
        env_s = (time.perf_counter() - t0) / steps
        model, substeps = sim.model, sim._substeps
    finally:
        env.close()
    data = mujoco.MjData(model)
    ctrl = rng.uniform(model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1], size=(calls[0], model.nu))
    t0 = time.perf_counter()
    for c in ctrl:
        data.ctrl[:] = c
        mujoco.mj_step(model, data, nstep=substeps)
    return env_s, (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algo", choices=("td3", "ddpg", "sac"), default="td3")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=20, help="G-update calls per round")
    ap.add_argument("--env-steps", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    env, physics = env_step_s(args.env_steps)
    print(f"env step (twin, random actions): {env * 1e3:.2f} ms, of which raw physics {physics * 1e3:.2f} ms "
          f"({physics / env:.0%}); the rest is the firmware emulation's and the step rule's Python")
    rows = [(k, *update_per_seed_s(args.algo, k, args.rounds, args.repeats)) for k in (1, 2, 5, 10)]
    today = rows[0][1] + env
    print(f"{args.algo}, one seed alone, per env step: {today * 1e3:.2f} ms of one core (G = {G} updates "
          f"{rows[0][1] * 1e3:.2f} ms + env); a 60,000-step run: {PAPER_STEPS * today / 60:.1f} core-minutes")
    print("\n  K | G updates per seed: K agents | stacked | ratio | lockstep per seed-step, env as today .. physics only"
          " | gain over today")
    for k, sep, stk in rows:
        hi, lo = stk + env, stk + physics
        print(f"{k:3d} | {sep * 1e3:23.2f} ms | {stk * 1e3:4.2f} ms | {sep / stk:5.2f} | "
              f"{hi * 1e3:26.2f} .. {lo * 1e3:5.2f} ms | {today / hi:.2f}x .. {today / lo:.2f}x")
    need = 5 * PAPER_STEPS * today / (2 * 1800)
    print(f"\nissue 11's 5-seed target (5 x 60,000 steps in 30 min on 2 cores) needs {need:.2f}x over today's "
          "per-seed cost with both cores fully used.")


if __name__ == "__main__":
    main()
