"""summary.json's critic check (training.run.summary.critic_check), read from a run's newest checkpoint.

Q1(s, pi(s)) of the final critic over up to 4096 evenly spaced replay states, against the most any
return can be under the run's task definition: for a run still training, whose summary.json does
not exist yet, or a finished one whose summary predates the check (TorchRL-path runs before
TorchRLAgent.q_of_policy). On a finished run it gives summary.json's figures.

    .venv/bin/python benchmarks/critic_check.py RUN [RUN ...]

Prints one JSON line per run: the folder, its steps so far and the check. A folder that cannot be
checked is named on stderr and the others are checked still; the exit code is then 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import torch

from training.algorithms.replay import ReplayBuffer
from training.run.loop import load_agent_from_run
from training.run.summary import critic_check


def critic_of_run(run_dir: Path) -> dict[str, Any]:
    """The run's steps so far and its critic check, from its newest good checkpoint."""
    cfg, agent, payload = load_agent_from_run(Path(run_dir))
    obs_dim, act_dim = (int(n) for n in payload["buffer"]["layout"][:2])
    buffer = ReplayBuffer(cfg.buffer_size, obs_dim, act_dim, torch.Generator())
    buffer.load_state_dict(payload["buffer"])
    return {"run": str(run_dir), "steps": int(payload["counters"]["total_steps"]),
            "critic": critic_check(agent, buffer, obs_dim, cfg.task_def, cfg.gamma, cfg.reward_contact)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (each with config.json and a checkpoint)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    failed = 0  # a bad folder is named and skipped: the runs after it are still checked
    for run in args.runs:
        try:
            print(json.dumps(critic_of_run(run)), flush=True)
        except (FileNotFoundError, ValueError) as exc:
            print(f"critic_check: {run}: {exc}", file=sys.stderr)
            failed += 1
    if failed:
        print(f"critic_check: {failed} of {len(args.runs)} folder(s) could not be checked", file=sys.stderr)
    return 2 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
