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

`--noise-on joints` puts the noise on what the policy reads instead: sigma degrees of Gaussian noise
on each of the 9 joint angles of its observation (an XL-320 step is 0.29 deg), the env and its
physics unchanged. It asks whether reading noise of the real servos' size would nudge a stalled
policy as action noise does (the paper's rig reached 1.00 with the deterministic policy).

`--noise-on goals` puts sigma degrees of Gaussian noise on each of the 9 goal angles the servos are
sent (the action's target angle, before the env rounds it to XL-320 steps and the joint limits
clip it): a servo that ends a move a little off where it was told, from backlash or from its own
position error. It is `--noise-on action` measured in degrees instead of in action units, so the
same sigma can be held against the reading noise of `--noise-on joints`.

    .venv/bin/python benchmarks/noisy_test.py RUN_OR_GRID... [--sigmas 0,0.05,0.1,0.2] [--episodes 20]
        [--noise-on action|joints|goals]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from training.reports.grid import finished_policies, why_skipped
from training.run.env_factory import default_env_factory
from training.run.episodes import KIND_TEST, run_episode
from training.run.loop import load_agent_from_run
from twin.observation import JOINT_ANGLE_SCALE_DEG, JOINTS
from twin.rig import RigConfig

NOISE_ON = ("action", "joints", "goals")


class NoisyPolicy:
    """An agent's deterministic action with Gaussian noise of std `sigma`: on the action, clipped
    to [-1, 1] (`on="action"`), on the 9 joint angles it reads, sigma in degrees (`on="joints"`),
    or on the 9 goal angles the action sends, sigma in degrees (`on="goals"`; `rig`'s joint limits
    convert degrees to action units, as `twin.episode.action_to_targets_deg` maps them). What
    `run_episode` acts with here; `reseed` before each episode makes a rerun repeat."""

    def __init__(self, agent, sigma: float, on: str = "action", rig: RigConfig | None = None) -> None:
        if on not in NOISE_ON:
            raise ValueError(f"noise goes on one of {NOISE_ON}, got {on!r}")
        self.agent, self.sigma, self.on, self.gen = agent, sigma, on, torch.Generator()
        # action units per degree of goal, per joint: a spans [-1, 1] over [joint_min, joint_max]
        rig = rig or RigConfig()
        self.action_per_deg = torch.as_tensor(2.0 / (rig.joint_max_deg - rig.joint_min_deg), dtype=torch.float32)

    def reseed(self, seed: int) -> None:
        self.gen.manual_seed(seed)

    def act(self, obs: torch.Tensor, explore: bool = False) -> torch.Tensor:
        if self.sigma > 0 and self.on == "joints":
            obs = obs.clone()
            n = obs[JOINTS].shape
            obs[JOINTS] += (self.sigma / JOINT_ANGLE_SCALE_DEG) * torch.randn(n, generator=self.gen)
        a = self.agent.act(obs, explore=False)
        if self.sigma > 0 and self.on in ("action", "goals"):
            scale = self.sigma * self.action_per_deg if self.on == "goals" else self.sigma
            a = (a + scale * torch.randn(a.shape, generator=self.gen)).clamp_(-1.0, 1.0)
        return a


def noisy_test(run_dir: Path, sigmas: list[float], episodes: int, on: str = "action") -> dict:
    """The run's final test episodes (training.run.episodes.run_episode, as `gripper-twin evaluate`
    runs them, in the run's own env) for each noise level, the noise on `on` (see NoisyPolicy)."""
    cfg, agent, _ = load_agent_from_run(run_dir)
    env = default_env_factory(cfg, None)
    out: dict = {"run": run_dir.name, "algo": cfg.algo, "task": cfg.task, "seed": cfg.seed, "noise_on": on,
                 "by_sigma": {}}
    try:
        for sigma in sigmas:
            policy = NoisyPolicy(agent, sigma, on, env.backend.rig)
            results = []
            for k in range(episodes):
                policy.reseed(hash((cfg.seed, round(sigma * 1e6), k)) % 2**63)
                results.append(run_episode(env, policy, cfg.seed, KIND_TEST, k, cfg.max_episode_steps))
            out["by_sigma"][sigma] = {"success_rate": sum(r.success for r in results) / episodes,
                                      "mean_length": float(np.mean([r.length for r in results])),
                                      "final_error_deg": [r.final_error_deg for r in results]}
    finally:
        env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--sigmas", default="0,0.05,0.1,0.2",
                    help="noise levels (0: deterministic): action units, or degrees with --noise-on joints|goals")
    ap.add_argument("--noise-on", choices=NOISE_ON, default="action",
                    help="the action, the joint angles read, or the goal angles sent")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args()
    sigmas = [float(x) for x in args.sigmas.split(",")]
    if any(s < 0 for s in sigmas):
        raise SystemExit(f"--sigmas must be >= 0, got {args.sigmas}")
    runs, skipped = finished_policies(args.paths)
    for r in skipped:
        print(f"skipped {r}: {why_skipped(r)}")
    if not runs:
        raise SystemExit("no finished run under " + ", ".join(map(str, args.paths)))
    print("| run | " + " | ".join(f"sigma {s:g}: success (mean length)" for s in sigmas) + " |")
    print("|---|" + "---|" * len(sigmas))
    rows = []
    for run in runs:
        r = noisy_test(run, sigmas, args.episodes, args.noise_on)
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
