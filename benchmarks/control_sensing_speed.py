"""Env steps per second of each control and observation mode on the twin, and the simulated seconds
a step covers (what the same step would take on the rig, in wall time).

Modes: position (the paper's), velocity, position + load, position + touch, position + load +
touch. Random actions, resets included, task 90, the lab's task definition. The modes are timed in
interleaved rounds (A B C D E, A B C D E, ...) and each mode's median over the rounds is reported,
so that a slow patch of a shared machine does not fall on one mode alone.

    .venv/bin/python benchmarks/control_sensing_speed.py [--steps 300] [--rounds 5] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import twin  # noqa: E402

MODES = {
    "position": {},
    "velocity": {"control": "velocity"},
    "position+load": {"observe": ("load",)},
    "position+touch": {"observe": ("touch",)},
    "position+load+touch": {"observe": ("load", "touch")},
}


def time_mode(options: dict, steps: int, seed: int) -> tuple[float, float]:
    """(env steps per wall second, simulated seconds per step) over `steps` steps of the episode API."""
    env = twin.make_env("90", seed=seed, **options)
    episode, sim = env.episode, env.backend.sim
    rng = np.random.default_rng(seed)
    episode.reset()
    sim_s = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        out = episode.step(rng.uniform(-1.0, 1.0, 9))
        sim_s += out.info.get("step_duration_s", 0.0)
        if out.terminated or out.truncated:
            episode.reset()
    wall_s = time.perf_counter() - t0
    env.close()
    return steps / wall_s, sim_s / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="env steps per mode and round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args()
    rates: dict[str, list[float]] = {m: [] for m in MODES}
    sim_step_s: dict[str, list[float]] = {m: [] for m in MODES}
    for r in range(args.rounds):
        for name, options in MODES.items():
            rate, step_s = time_mode(options, args.steps, seed=r)
            rates[name].append(rate)
            sim_step_s[name].append(step_s)
    rows = {}
    base = statistics.median(rates["position"])
    for name in MODES:
        med = statistics.median(rates[name])
        step_s = statistics.fmean(sim_step_s[name])
        rows[name] = {"env_steps_per_s": round(med, 1), "vs_position": round(med / base, 2),
                      "simulated_s_per_step": round(step_s, 3), "rounds": [round(x, 1) for x in rates[name]]}
        print(f"{name:22s} {med:8.1f} env steps/s  ({med / base:.2f}x position)  {step_s:.3f} simulated s per step")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc = {"command": " ".join(["benchmarks/control_sensing_speed.py", *sys.argv[1:]]),
               "steps_per_round": args.steps, "rounds": args.rounds, "modes": rows}
        args.json.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
