"""Does a trained policy fail its final test for want of a nudge? The test again, with action noise.

The TD3 runs' noisy training episodes of the last 10,000 steps succeed more often (0.77 / 0.58 /
0.69 / 0.82 / 0.69, seeds 10-14, task 90) than their deterministic final test (0.60 / 0.45 / 0.50 /
0.65 / 0.70), and most failures end next to the goal (`failure_modes.py`). If the deterministic
policy stalls at a fixed point beside the goal, the same policy with a little Gaussian noise on its
actions should finish those episodes; if it has not learnt the task, noise should not help.

For each finished run (or every run of a grid folder) this replays the final test's 20 seeded
episodes (the same start angles and goals as `final_test.csv`) with the run's last checkpoint,
the action a = clip(pi(s) + sigma * N(0, 1), -1, 1) for each sigma of `--sigmas` (0: the final test
itself; TD3's exploration noise is 0.1), the noise drawn from a generator seeded by the run's seed,
sigma and episode, so a rerun repeats. Prints the success rate and mean length per sigma.

    .venv/bin/python benchmarks/noisy_test.py RUN_OR_GRID... [--sigmas 0,0.05,0.1,0.2] [--episodes 20]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from training.env_factory import default_env_factory
from training.grid import find_runs
from training.loop import KIND_TEST, episode_seed, load_agent_from_run
from twin.units import angular_distance_deg


def noisy_test(run_dir: Path, sigmas: list[float], episodes: int) -> dict:
    cfg, agent, _ = load_agent_from_run(run_dir)
    env = default_env_factory(cfg, None)
    out: dict = {"run": run_dir.name, "algo": cfg.algo, "task": cfg.task, "seed": cfg.seed, "by_sigma": {}}
    try:
        for sigma in sigmas:
            successes, lengths, errors = 0, [], []
            for k in range(episodes):
                gen = torch.Generator().manual_seed(hash((cfg.seed, round(sigma * 1e6), k)) % 2**63)
                env.set_seed(episode_seed(cfg.seed, KIND_TEST, k))
                td = env.reset()
                for t in range(cfg.max_episode_steps):
                    a = agent.act(td["observation"], explore=False)
                    if sigma > 0:
                        a = (a + sigma * torch.randn(a.shape, generator=gen)).clamp_(-1.0, 1.0)
                    td["action"] = a
                    td = env.step(td)
                    nxt = td["next"]
                    if bool(nxt["done"]):
                        break
                    td = nxt
                successes += int(bool(nxt["success"]))
                lengths.append(t + 1)
                errors.append(float(angular_distance_deg(float(nxt["valve_angle_deg"]), float(nxt["goal_angle_deg"]))))
            out["by_sigma"][sigma] = {"success_rate": successes / episodes, "mean_length": float(np.mean(lengths)),
                                      "final_error_deg": errors}
    finally:
        env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--sigmas", default="0,0.05,0.1,0.2", help="action noise levels (0: deterministic)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args()
    sigmas = [float(x) for x in args.sigmas.split(",")]
    if any(s < 0 for s in sigmas):
        raise SystemExit(f"--sigmas must be >= 0, got {args.sigmas}")
    found = [r for p in args.paths for r in find_runs(p)]
    runs = [r for r in found if (r / "summary.json").exists() and (r / "checkpoint.pt").exists()]
    for r in sorted(set(found) - set(runs)):
        print(f"skipped {r}: not finished (no summary.json), its checkpoint is not the final policy")
    if not runs:
        raise SystemExit("no finished run under " + ", ".join(map(str, args.paths)))
    print("| run | " + " | ".join(f"sigma {s:g}: success (mean length)" for s in sigmas) + " |")
    print("|---|" + "---|" * len(sigmas))
    rows = []
    for run in runs:
        r = noisy_test(run, sigmas, args.episodes)
        rows.append(r)
        cells = [f"{v['success_rate']:.2f} ({v['mean_length']:.1f})" for v in r["by_sigma"].values()]
        print(f"| {r['run']} | " + " | ".join(cells) + " |", flush=True)
    if len(rows) > 1:
        means = [np.mean([r["by_sigma"][s]["success_rate"] for r in rows]) for s in sigmas]
        print(f"| mean of {len(rows)} runs | " + " | ".join(f"{m:.2f}" for m in means) + " |")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
