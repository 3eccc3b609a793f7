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

from training.reports.grid import finished_policies
from training.run.env_factory import default_env_factory
from training.run.loop import KIND_TEST, Trainer, load_agent_from_run


class NoisyPolicy:
    """An agent's deterministic action plus Gaussian noise of std `sigma`, clipped to [-1, 1]:
    what `Trainer.run_episode` acts with here. `reseed` before each episode makes a rerun repeat."""

    def __init__(self, agent, sigma: float) -> None:
        self.agent, self.sigma, self.gen = agent, sigma, torch.Generator()

    def reseed(self, seed: int) -> None:
        self.gen.manual_seed(seed)

    def act(self, obs: torch.Tensor, explore: bool = False) -> torch.Tensor:
        a = self.agent.act(obs, explore=False)
        if self.sigma > 0:
            a = (a + self.sigma * torch.randn(a.shape, generator=self.gen)).clamp_(-1.0, 1.0)
        return a


def noisy_test(run_dir: Path, sigmas: list[float], episodes: int) -> dict:
    """The run's final test episodes (`Trainer.run_episode`, as `gripper-twin evaluate` runs them,
    in the run's own env) for each noise level."""
    cfg, agent, _ = load_agent_from_run(run_dir)
    trainer = Trainer(cfg, run_dir, resume=True, progress=False)
    trainer.env = default_env_factory(trainer.cfg, None)
    out: dict = {"run": run_dir.name, "algo": cfg.algo, "task": cfg.task, "seed": cfg.seed, "by_sigma": {}}
    try:
        for sigma in sigmas:
            policy = trainer.agent = NoisyPolicy(agent, sigma)
            results = []
            for k in range(episodes):
                policy.reseed(hash((cfg.seed, round(sigma * 1e6), k)) % 2**63)
                results.append(trainer.run_episode(KIND_TEST, k))
            out["by_sigma"][sigma] = {"success_rate": sum(r.success for r in results) / episodes,
                                      "mean_length": float(np.mean([r.length for r in results])),
                                      "final_error_deg": [r.final_error_deg for r in results]}
    finally:
        trainer.close()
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
    runs, skipped = finished_policies(args.paths)
    for r in skipped:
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
