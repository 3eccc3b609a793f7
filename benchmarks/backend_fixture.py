"""A behaviour fixture for refactors of the backends: what a few fixed-seed runs write, as digests.

Runs, each with `gripper-twin train` in a fresh folder under --out:
  sim            TD3, task 90, seed 10, 300 steps (100 random), the nominal twin
  sim-randomize  the same with --randomize default (reading noise, action latency, drawn builds)
  sim-polls      the same with --log-polls (the poll recorder on every episode)
  virtual-rig    the real backend on a virtual rig with the README's fault spec, 300 steps
and writes fixture.json: each sim run's train.csv / eval.csv / final_test.csv (less wall time) and
poll logs as SHA-256 digests; the virtual-rig run's transition count and its faults.csv rows (servo,
kind, action, attempt, outcome). Compare two fixtures (before and after a change, same machine):

    .venv/bin/python benchmarks/backend_fixture.py --out /tmp/fx-before
    ... change the code ...
    .venv/bin/python benchmarks/backend_fixture.py --out /tmp/fx-after --compare /tmp/fx-before
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hardware.virtual.process import RigProcess  # noqa: E402

FAULT_SPEC = "seed=1,drop=0.01,overload=5@40,vanish=7@80:2"  # the README's example
BASE = ["--algo", "td3", "--task", "90", "--seed", "10", "--steps", "300", "--no-progress"]
SIM_RUNS = {"sim": [], "sim-randomize": ["--randomize", "default"], "sim-polls": ["--log-polls"]}
SETTINGS = 'exploration_steps = 100\neval_every_episodes = 2\nfinal_test_steps = 100\n'


def csv_digest(path: Path, drop: tuple[str, ...] = ("wall_s",)) -> str:
    if not path.is_file():
        return "missing"
    with path.open(newline="") as f:
        rows = [[v for k, v in r.items() if k not in drop] for r in csv.DictReader(f)]
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()[:16]


def _tree_digest(root: Path) -> str:
    """Every file under `root`; a poll log's meta.json less the wall-clock time it was written."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")) if root.is_dir() else []:
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            if p.name == "meta.json":
                meta = json.loads(p.read_text())
                meta.pop("recorded_utc", None)
                h.update(json.dumps(meta, sort_keys=True).encode())
            else:
                h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _train(out: Path, name: str, extra: list[str]) -> Path:
    run = out / name
    cmd = [sys.executable, "-m", "training.cli", "train", *BASE, *extra, "--config", str(out / "settings.toml"),
           "--run-dir", str(run)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=(out / f"{name}.log").open("w"))
    return run


def run_fixture(out: Path) -> None:
    """The four runs, into `out` (a new folder)."""
    out.mkdir(parents=True, exist_ok=False)
    (out / "settings.toml").write_text(SETTINGS)
    for name, extra in SIM_RUNS.items():
        _train(out, name, extra)
    with RigProcess.start(["--faults", FAULT_SPEC]) as rig:
        _train(out, "virtual-rig", ["--backend", "real", "--port", rig.port])


def digest(out: Path) -> dict:
    """fixture.json of the runs in `out`. The virtual rig's fault rows are compared by servo, kind,
    action, attempt and outcome: their times and durations, and the per-episode counts of retried
    packets (a late answer on a loaded machine is a lost packet too), depend on the machine's load."""
    fixture: dict = {}
    for name in SIM_RUNS:
        run = out / name
        fixture[name] = {f: csv_digest(run / f) for f in ("train.csv", "eval.csv", "final_test.csv")}
        fixture[name]["polls"] = _tree_digest(run / "polls")
    run = out / "virtual-rig"
    with (run / "train.csv").open(newline="") as f:
        steps = int(list(csv.DictReader(f))[-1]["total_steps"])
    with (run / "faults.csv").open(newline="") as f:
        faults = [[r["servo_id"], r["kind"], r["action"], r["attempt"], r["outcome"]]
                  for r in csv.DictReader(f) if r["action"] != "episode-summary"]
    fixture["virtual-rig"] = {"transitions": steps, "fault_rows": faults}
    (out / "fixture.json").write_text(json.dumps(fixture, indent=1) + "\n")
    return fixture


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="a new folder for the runs and fixture.json")
    ap.add_argument("--compare", type=Path, default=None, help="an earlier --out folder to compare with")
    ap.add_argument("--digest-only", action="store_true", help="recompute --out's fixture.json from its runs")
    args = ap.parse_args()
    if not args.digest_only:
        run_fixture(args.out)
    mine = digest(args.out)
    if args.compare is None:
        print(json.dumps(mine, indent=1))
        return 0
    theirs = digest(args.compare)
    same = True
    for name in mine:
        equal = mine[name] == theirs.get(name)
        same &= equal
        print(f"{name:14} {'identical' if equal else 'DIFFERS'}")
        if not equal:
            print(f"  before: {json.dumps(theirs.get(name))[:400]}\n  after:  {json.dumps(mine[name])[:400]}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
