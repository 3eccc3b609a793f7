"""What a gradient update costs with the lab's learners (`--profile lab`) against today's defaults.

For each algorithm and thread count, in one run: the seconds of G = 7 updates (one env step's worth,
batch 32, synthetic rows) for
  standard / fused    256x256 MLPs, the lean update path (the default)
  standard / torchrl  256x256 MLPs, TorchRL's loss modules
  lab                 1024x1024 BatchNorm networks, TorchRL's loss modules (training/config.py PROFILES)
and the hours of updates a 60,000-step run needs at that rate (the env's time comes on top).

    .venv/bin/python benchmarks/lab_update_cost.py [--algos td3,ddpg,sac] [--threads 1,2] [--repeats 5]

Compare figures from one run only: the machine's cores are shared.
"""

from __future__ import annotations

import argparse
import time

import torch

from training.algorithms.agents import make_agent
from training.config import TrainConfig

OBS_DIM, ACT_DIM, STEPS = 20, 9, 60_000  # the env's observation (task 90) and action sizes
SETUPS = {
    "standard/fused": {},
    "standard/torchrl": {"impl": "torchrl"},
    "lab": {"profile": "lab"},
}


def seconds_per_env_step(algo: str, setup: dict, repeats: int) -> float:
    """The median over `repeats` of one env step's G updates."""
    cfg = TrainConfig.from_dict({"algo": algo, **setup}).resolved()
    torch.manual_seed(0)
    agent = make_agent(cfg, OBS_DIM, ACT_DIM)
    g = torch.Generator().manual_seed(1)
    rows = torch.randn(cfg.updates_per_step, cfg.batch_size, 2 * OBS_DIM + ACT_DIM + 2, generator=g)
    rows[..., -1] = 0.0
    agent.update(rows)  # warm-up: allocations, optimiser state
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        agent.update(rows)
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", default="td3,ddpg,sac")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"{'algo':5} {'threads':>7} {'setup':18} {'ms/update':>10} {'s/env step':>11} {'h of updates, 60k steps':>24}")
    for threads in (int(x) for x in args.threads.split(",")):
        torch.set_num_threads(threads)
        for algo in args.algos.split(","):
            base = None
            for name, setup in SETUPS.items():
                s = seconds_per_env_step(algo, setup, args.repeats)
                base = base or s
                g = TrainConfig.from_dict({"algo": algo}).updates_per_step
                print(f"{algo:5} {threads:>7} {name:18} {1000 * s / g:10.1f} {s:11.3f} {s * STEPS / 3600:17.1f}"
                      f"  ({s / base:.1f}x)")


if __name__ == "__main__":
    main()
