"""How much the environment adds on top of the physics it runs.

Runs N environment steps of random actions (resets included) on the MuJoCo backend, records the
simulated time they covered, then times raw MuJoCo physics (mj_step on a fresh copy of the same
model, random controls across every ctrlrange) for exactly that many physics steps. Prints both,
their ratio (target >= 0.7: the env adds at most 30 %), and simulated seconds per wall second.

    .venv/bin/python benchmarks/env_speed.py [--steps 1000] [--task 90] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch

import twin


def run_env(task: str, n_steps: int, seed: int) -> tuple[float, float, int, mujoco.MjModel]:
    env = twin.make_env(task, seed=seed)
    sim = env.backend.sim
    torch.manual_seed(seed)
    td = env.reset()
    t_sim0 = sim.time_s
    t0 = time.perf_counter()
    steps = 0
    while steps < n_steps:
        td["action"] = env.action_spec.rand()
        td = env.step(td)
        steps += 1
        td = env.step_mdp(td)
        if td["done"].item():
            td = env.reset()
    wall_s = time.perf_counter() - t0
    sim_s = sim.time_s - t_sim0
    return wall_s, sim_s, steps, sim.model


def run_physics(model: mujoco.MjModel, n_physics_steps: int, seed: int) -> float:
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    chunk = 40  # new random targets every 40 physics steps (0.1 s), like a control step
    t0 = time.perf_counter()
    done = 0
    while done < n_physics_steps:
        data.ctrl[:] = rng.uniform(lo, hi)
        k = min(chunk, n_physics_steps - done)
        mujoco.mj_step(model, data, nstep=k)
        done += k
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="environment steps to time")
    parser.add_argument("--task", default="90")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    env_wall_s, sim_s, steps, model = run_env(args.task, args.steps, args.seed)
    n_physics = int(round(sim_s / model.opt.timestep))
    phys_wall_s = run_physics(model, n_physics, args.seed)

    env_sps = steps / env_wall_s
    physics_sps = n_physics / phys_wall_s
    # The physics alone would cover the same simulated time in phys_wall_s; the env needs env_wall_s.
    ratio = phys_wall_s / env_wall_s
    print(f"task {args.task}, {steps} env steps, {sim_s:.1f} simulated s ({sim_s / steps * 1000:.0f} ms per env step)")
    print(f"raw MuJoCo physics : {n_physics} mj_steps in {phys_wall_s:.2f} s = {physics_sps:,.0f} physics steps/s "
          f"({sim_s / phys_wall_s:.1f} sim s per wall s)")
    print(f"TorchRL environment: {steps} steps in {env_wall_s:.2f} s = {env_sps:,.1f} env steps/s "
          f"({sim_s / env_wall_s:.1f} sim s per wall s)")
    print(f"ratio (env speed / physics speed for the same simulated time): {ratio:.2f}  (target >= 0.70)")


if __name__ == "__main__":
    main()
