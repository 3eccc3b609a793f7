"""One `gripper-twin train` command on two source trees, alternately (A / B / B / A ...): wall and CPU.

The speed check of a redesign (issue 41): the same training run on the tree before and the tree
after, in the order that cancels a drift in the machine's load. For each run: `train_wall_s` from
its summary.json, the CPU seconds of the main process (acting, updates, the loop) and of its
children (the env worker: the physics), and, for the pair, the first training episode whose return
differs between the trees. Where the runs part, they no longer do the same work (another policy
stalls on the valve for longer, or ends episodes early), so a wall-clock ratio past that episode
compares behaviour as well as code: read the ratio together with that episode.

    .venv/bin/python benchmarks/train_pair.py --a /work/old --b . --runs 4 --out F.json \\
        --a-args "" --b-args "--task-def strict" -- --algo td3 --task 90 --seed 10 --steps 3000

Each tree runs with its own `.venv/bin/python` (made by its `make venv`) from its own folder.
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import subprocess
import tempfile
from pathlib import Path
from typing import Any

# Run inside each tree's interpreter: the CLI, then the CPU seconds of this process and of the
# children it has waited for (the env worker).
_RUNNER = """
import json, resource, sys
from training.cli import main
rc = main(sys.argv[1:])
me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
print("CPU " + json.dumps({"rc": rc, "main_cpu_s": me.ru_utime + me.ru_stime,
                           "worker_cpu_s": kids.ru_utime + kids.ru_stime}))
"""


def _run(tree: Path, args: list[str], run_dir: Path) -> dict[str, Any]:
    cmd = [str(tree / ".venv" / "bin" / "python"), "-c", _RUNNER, "train", *args, "--run-dir", str(run_dir),
           "--no-progress"]
    out = subprocess.run(cmd, cwd=tree, capture_output=True, text=True)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("CPU ")]
    if out.returncode != 0 or not lines:
        raise SystemExit(f"train_pair: the run in {tree} failed (rc {out.returncode}):\n{out.stderr[-2000:]}")
    cpu = json.loads(lines[-1][4:])
    session = json.loads((run_dir / "summary.json").read_text())["this_session"]
    return {"train_wall_s": session["train_wall_s"], "main_cpu_s": round(cpu["main_cpu_s"], 2),
            "worker_cpu_s": round(cpu["worker_cpu_s"], 2)}


def _returns(run_dir: Path) -> list[str]:
    with open(run_dir / "train.csv", newline="") as f:
        return [row["return"] for row in csv.DictReader(f)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--a", type=Path, required=True, help="the tree before (a checkout with its .venv)")
    ap.add_argument("--b", type=Path, required=True, help="the tree after")
    ap.add_argument("--a-args", default="", help="extra train flags for tree A only")
    ap.add_argument("--b-args", default="", help="extra train flags for tree B only")
    ap.add_argument("--runs", type=int, default=4, help="runs in all, alternating A B B A A B ... (even)")
    ap.add_argument("--out", type=Path, default=None, help="also write every figure to this JSON file")
    ap.add_argument("train_args", nargs=argparse.REMAINDER, help="-- then the train flags both trees run")
    args = ap.parse_args()
    common = [a for a in args.train_args if a != "--"]
    order = ["a", "b", "b", "a"] * (args.runs // 4) + ["a", "b"][: args.runs % 4]
    trees = {"a": args.a.resolve(), "b": args.b.resolve()}
    extra = {"a": shlex.split(args.a_args), "b": shlex.split(args.b_args)}
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, name in enumerate(order):
            run_dir = Path(tmp) / f"{i}-{name}"
            fig = {"tree": name, **_run(trees[name], [*common, *extra[name]], run_dir)}
            fig["returns"] = _returns(run_dir)
            runs.append(fig)
            print(f"[{i + 1}/{len(order)}] {name}: train_wall_s {fig['train_wall_s']:.1f}  main CPU "
                  f"{fig['main_cpu_s']:.1f} s  worker CPU {fig['worker_cpu_s']:.1f} s", flush=True)
    first_a = next(r["returns"] for r in runs if r["tree"] == "a")
    first_b = next(r["returns"] for r in runs if r["tree"] == "b")
    parted = next((i + 1 for i, (x, y) in enumerate(zip(first_a, first_b)) if x != y), None)
    mean = {name: {k: sum(r[k] for r in runs if r["tree"] == name) / order.count(name)
                   for k in ("train_wall_s", "main_cpu_s", "worker_cpu_s")} for name in ("a", "b")}
    print(f"the trees' training episodes part at episode {parted} (of {len(first_a)} / {len(first_b)})")
    for k in ("train_wall_s", "main_cpu_s", "worker_cpu_s"):
        print(f"{k:14s} A {mean['a'][k]:7.1f}   B {mean['b'][k]:7.1f}   B/A {mean['b'][k] / mean['a'][k]:.3f}")
    if args.out is not None:
        doc = {"a": str(trees["a"]), "b": str(trees["b"]), "train_args": common, "a_args": extra["a"],
               "b_args": extra["b"], "episodes_part_at": parted, "mean": mean,
               "runs": [{k: v for k, v in r.items() if k != "returns"} for r in runs]}
        args.out.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
