"""A behaviour fixture for refactors of training: what short fixed-seed runs write, as digests.

Runs, each with `gripper-twin train` on the nominal twin (task 90, 300 steps, 100 of them random,
an evaluation every 2 episodes, a 100-step final test), in a fresh folder under --out:
  td3-k1, ddpg-k1, sac-k1     one seed (10)
  td3-k2, ddpg-k2, sac-k2     a group of two seeds (10, 11) in one process
  lab-td3-k1, lab-td3-k2,     `--profile lab` (the lab's BatchNorm networks, TorchRL's objectives),
  lab-sac-k1, lab-sac-k2      seed 10, and seeds 10, 11 in one process
  td3-resumed                 TD3 seed 10 stopped at 200 steps (a copy kept as td3-at200), then
                              `--resume` to 300
and writes fixture.json: every run's train.csv / eval.csv / final_test.csv (less wall time) and
its final checkpoint's agent state (parameters, targets, optimiser moments, generator) as SHA-256
digests. With --compare BEFORE, the current code also resumes BEFORE's td3-at200 (a checkpoint the
earlier code wrote) to 300 steps as `td3-from-before`, which must equal BEFORE's td3-resumed.

    .venv/bin/python benchmarks/train_fixture.py --out /tmp/tfx-before
    ... change the code ...
    .venv/bin/python benchmarks/train_fixture.py --out /tmp/tfx-after --compare /tmp/tfx-before

`--train-args` adds flags to every `train` command, e.g. `--train-args "--logger csv --logger
tensorboard --learner-log-every 50"`: a run watched live must compute what an unwatched one does.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from backend_fixture import csv_digest  # noqa: E402 - the same digest of a log less its wall times
from training.run import checkpoint as ckpt  # noqa: E402

EXTRA_ARGS: list[str] = []  # --train-args
SETTINGS = "exploration_steps = 100\neval_every_episodes = 2\nfinal_test_steps = 100\n"
GROUPS = ((1, "10"), (2, "10,11"))
RUNS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    **{f"{algo}-k{k}": (algo, seeds, ()) for algo in ("td3", "ddpg", "sac") for k, seeds in GROUPS},
    **{f"lab-{algo}-k{k}": (algo, seeds, ("--profile", "lab")) for algo in ("td3", "sac") for k, seeds in GROUPS},
}
CSVS = ("train.csv", "eval.csv", "final_test.csv")


def _train(out: Path, run: Path, algo: str, seeds: str, steps: int, *extra: str) -> None:
    cmd = [sys.executable, "-m", "training.cli", "train", "--algo", algo, "--task", "90", "--seeds", seeds,
           "--steps", str(steps), "--no-progress", "--config", str(out / "settings.toml"), "--run-dir", str(run), *extra, *EXTRA_ARGS]
    with (out / f"{run.name}.log").open("a") as log:
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=log)


def run_fixture(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=False)
    (out / "settings.toml").write_text(SETTINGS)
    for name, (algo, seeds, extra) in RUNS.items():
        _train(out, out / name, algo, seeds, 300, *extra)
    _train(out, out / "td3-resumed", "td3", "10", 200)
    shutil.copytree(out / "td3-resumed", out / "td3-at200")
    _train(out, out / "td3-resumed", "td3", "10", 300, "--resume")


def _tensor_digest(value: Any, h: "hashlib._Hash", key: str = "") -> None:
    """Every tensor and number in `value`, in key order, into `h`."""
    if isinstance(value, dict):
        for k in sorted(value, key=str):
            _tensor_digest(value[k], h, f"{key}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _tensor_digest(v, h, f"{key}[{i}]")
    elif isinstance(value, torch.Tensor):
        h.update(key.encode())
        h.update(value.detach().contiguous().cpu().numpy().tobytes())
    else:
        h.update(f"{key}={value!r}".encode())


def _seed_dirs(run: Path) -> list[Path]:
    """The run folder of each seed: the folder itself (one seed) or its <algo>-90-seedN folders."""
    return [run] if (run / "train.csv").is_file() else sorted(p for p in run.iterdir() if (p / "train.csv").is_file())


def _digest_run(run: Path) -> dict[str, dict[str, str]]:
    out = {}
    for seed_dir in _seed_dirs(run):
        entry = {f: csv_digest(seed_dir / f) for f in CSVS}
        payload = ckpt.decode((seed_dir / "checkpoint.pt").read_bytes(), str(seed_dir))
        h = hashlib.sha256()
        _tensor_digest(payload["agent"], h)
        entry["agent"] = h.hexdigest()[:16]
        out[seed_dir.name] = entry
    return out


def digest(out: Path) -> dict:
    names = [*RUNS, "td3-resumed"] + (["td3-from-before"] if (out / "td3-from-before").is_dir() else [])
    fixture = {name: _digest_run(out / name) for name in names}
    (out / "fixture.json").write_text(json.dumps(fixture, indent=1) + "\n")
    return fixture


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="a new folder for the runs and fixture.json")
    ap.add_argument("--compare", type=Path, default=None, help="an earlier --out folder to compare with")
    ap.add_argument("--train-args", default="", help="flags added to every train command (quoted, split on spaces)")
    args = ap.parse_args()
    EXTRA_ARGS.extend(args.train_args.split())
    run_fixture(args.out)
    if args.compare is not None:  # the current code continues a checkpoint the earlier code wrote
        shutil.copytree(args.compare / "td3-at200", args.out / "td3-from-before")
        _train(args.out, args.out / "td3-from-before", "td3", "10", 300, "--resume")
    mine = digest(args.out)
    if args.compare is None:
        print(json.dumps(mine, indent=1))
        return 0
    theirs = json.loads((args.compare / "fixture.json").read_text())
    theirs["td3-from-before"] = theirs["td3-resumed"]
    same = True
    for name, entry in mine.items():
        equal = entry == theirs.get(name)
        same &= equal
        print(f"{name:16} {'identical' if equal else 'DIFFERS'}")
        if not equal:
            print(f"  before: {json.dumps(theirs.get(name))}\n  after:  {json.dumps(entry)}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
