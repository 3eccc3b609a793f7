"""A single-seed agent's update and acting cost, without the env: what a redesign of the learner
can change, measured in seconds small enough to compare two trees in a minute.

Per algorithm (the fused path, the paper's batch 32, G = 7, 256x256, one torch thread): the best
of 7 rounds of 20 calls of G updates on fixed random rows, in ms per update, and the best of 5
rounds of 500 exploring actions, in us per action.

    .venv/bin/python benchmarks/update_speed.py [--json FILE]
    .venv/bin/python benchmarks/compare_trees.py --before OLD --after . --out F.json -- benchmarks/update_speed.py
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from training.algorithms.agents import make_agent
from training.config import TrainConfig

OBS_DIM, ACT_DIM, G, BATCH = 19, 9, 7, 32


def measure(algo: str) -> dict[str, float]:
    torch.manual_seed(0)
    agent = make_agent(TrainConfig(algo=algo).resolved(), OBS_DIM, ACT_DIM, torch.Generator().manual_seed(0))
    rows = torch.randn(G, BATCH, 2 * OBS_DIM + ACT_DIM + 2, generator=torch.Generator().manual_seed(1))
    rows[..., -1] = 0.0
    agent.update(rows)  # warm-up
    update_s = act_s = float("inf")
    for _ in range(7):
        t0 = time.perf_counter()
        for _ in range(20):
            agent.update(rows)
        update_s = min(update_s, (time.perf_counter() - t0) / (20 * G))
    obs = torch.rand(OBS_DIM, generator=torch.Generator().manual_seed(2)) * 2 - 1
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(500):
            agent.act(obs, explore=True)
        act_s = min(act_s, (time.perf_counter() - t0) / 500)
    return {"update_ms": update_s * 1e3, "act_us": act_s * 1e6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = {algo: measure(algo) for algo in ("td3", "ddpg", "sac")}
    for algo, f in out.items():
        print(f"{algo:5s} update {f['update_ms']:.3f} ms   act {f['act_us']:.1f} us")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
