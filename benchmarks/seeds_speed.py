"""Seeds x env steps per second: K seeds in lockstep against single-seed runs, on this machine.

Issue 11 asks how fast K seeds train in one process (`gripper-twin train --seeds`, training.run.lockstep)
against today's way of running several seeds (`gripper-twin benchmark --jobs J`: one single-seed
run per process, J at a time). Each configuration below trains TD3 on task 90 in the twin for
`--steps` env steps per seed (`--exploration` of them random, no evaluations, no final test), as
`gripper-twin train` subprocesses, and reads each run's summary.json:

  single          one seed, one process (the K = 1 case of the same loop)
  jobs 2          two single-seed runs at once, two processes (what `benchmark --jobs 2` does)
  lockstep K      K seeds in one process (K = 2, 5, 10 by default)
  2 x lockstep K  two such processes at once (`benchmark --jobs 2 --seeds-per-job K`)

and prints seed-steps per second over the training loop (summary's train_wall_s: the set-up and
the final test left out; the few random steps at the start are in it, alike for all) and the ratio
to `jobs 2`, the best of today's ways on 2 cores.

    .venv/bin/python benchmarks/seeds_speed.py [--steps 1500] [--exploration 100] [--ks 2,5,10]

Figures depend on the machine and its load; the ratios are measured in one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path


def _train(out: Path, seeds: list[int], steps: int, config: Path) -> subprocess.Popen:
    flag = ["--seeds", ",".join(map(str, seeds))] if len(seeds) > 1 else ["--seed", str(seeds[0])]
    run_dir = out if len(seeds) > 1 else out / f"td3-90-seed{seeds[0]}"  # the seeds' folders under out
    cmd = [sys.executable, "-m", "training.cli", "train", "--algo", "td3", "--task", "90", *flag,
           "--steps", str(steps), "--config", str(config), "--run-dir", str(run_dir), "--no-progress"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _wait(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        _, err = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"a training run failed (exit {p.returncode}):\n{err[-2000:]}")


def _rate(out: Path) -> tuple[float, int, float]:
    """Seed-steps per second over the training loops (the longest train_wall_s of the processes
    that ran at once: no set-up, no final test), and the number of seeds."""
    summaries = [json.loads(p.read_text()) for p in out.glob("*/summary.json")]
    wall = max(s["this_session"]["train_wall_s"] for s in summaries)
    steps = sum(s["this_session"]["env_steps"] for s in summaries)
    beside = sum(s["this_session"]["steps_beside_updates"] for s in summaries) / steps
    return steps / wall, len(summaries), beside


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=1500, help="env steps per seed")
    ap.add_argument("--exploration", type=int, default=100, help="random steps per seed (before any update)")
    ap.add_argument("--ks", default="2,5,10", help="lockstep group sizes")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    args = ap.parse_args()
    ks = [int(k) for k in args.ks.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        config = root / "bench.toml"
        config.write_text(f"exploration_steps = {args.exploration}\nfinal_test_steps = 0\n"
                          "eval_every_episodes = 100000\ncheckpoint_every_episodes = 100000\n")
        configs: list[tuple[str, list[list[int]]]] = [("single", [[10]]), ("jobs 2", [[10], [11]])]
        configs += [(f"lockstep {k}", [list(range(10, 10 + k))]) for k in ks]
        configs += [(f"2 x lockstep {k}", [list(range(10, 10 + k)), list(range(30, 30 + k))]) for k in ks if k <= 5]
        results: dict[str, tuple[float, int, float]] = {}
        for name, groups in configs:
            out = root / name.replace(" ", "_")
            _wait([_train(out, seeds, args.steps, config) for seeds in groups])
            results[name] = _rate(out)
    base = results["jobs 2"][0]
    print(f"TD3, task 90, {args.steps} steps per seed, {args.exploration} of them random (G = 7, batch 32, 256x256)")
    print(f"{'configuration':16s} | seeds | seed-steps/s | vs jobs 2 | steps beside updates | "
          "60,000 steps x 5 seeds at this rate")
    for name, (rate, n, beside) in results.items():
        print(f"{name:16s} | {n:5d} | {rate:12.1f} | {rate / base:8.2f}x | {beside:20.0%} | "
              f"{5 * 60_000 / rate / 60:6.1f} min")
    print("A group's updates run beside its env steps only where no seed drew the row its step writes; in a "
          "short run's small buffer that is rare for a group, in a 60,000-step run it is ~90 % of the steps.")
    figures = {name: {"seed_steps_per_s": rate, "seeds": n, "steps_beside_updates": beside}
               for name, (rate, n, beside) in results.items()}
    if "lockstep 2" in results:
        # K = 2 in one process against two single-seed runs one after the other: time for the same seed-steps
        figures["k2_time_vs_two_single_runs"] = results["single"][0] / results["lockstep 2"][0]
        print(f"2 seeds in one process take {figures['k2_time_vs_two_single_runs']:.2f}x the time of two "
              "single-seed runs one after the other")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
