"""One benchmark on two source trees, interleaved in one run: before and after a change.

Runs `python SCRIPT ARGS --json FILE` four times, with the package imported from --before, then
--after, --after, --before (each tree on PYTHONPATH and as the working directory, so that the
subprocesses a benchmark starts run the same tree), and prints every figure of the JSON both
trees wrote, as the mean of each tree's two runs and the ratio after / before. The order cancels a
drift in the machine's load; the script itself is the same file for both trees.

    .venv/bin/python benchmarks/compare_trees.py --before /path/to/old/checkout --after . \\
        --out docs/results/x/speed.json -- benchmarks/seeds_speed.py --ks 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


def _leaves(doc: Any, prefix: str = "") -> dict[str, float]:
    if isinstance(doc, dict):
        out: dict[str, float] = {}
        for k, v in doc.items():
            out.update(_leaves(v, f"{prefix}/{k}" if prefix else str(k)))
        return out
    if isinstance(doc, (int, float)) and not isinstance(doc, bool):
        return {prefix: float(doc)}
    return {}


def _run(tree: Path, script: Path, args: list[str], out: Path) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    subprocess.run([sys.executable, str(script), *args, "--json", str(out)], cwd=tree, env=env, check=True)
    return _leaves(json.loads(out.read_text()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", type=Path, required=True, help="the tree before the change")
    ap.add_argument("--after", type=Path, required=True, help="the tree after it")
    ap.add_argument("--out", type=Path, required=True, help="write every run's figures and the ratios here")
    ap.add_argument("bench", nargs=argparse.REMAINDER, help="-- SCRIPT ARGS (the script must take --json FILE)")
    args = ap.parse_args()
    bench = args.bench[1:] if args.bench[:1] == ["--"] else args.bench
    if not bench:
        ap.error("give the benchmark after --: -- benchmarks/NAME.py ARGS")
    script = Path(bench[0]).resolve()
    runs: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i, which in enumerate(("before", "after", "after", "before")):
            tree = (args.before if which == "before" else args.after).resolve()
            print(f"[{i + 1}/4] {which}: {tree}", file=sys.stderr, flush=True)
            runs[which].append(_run(tree, script, bench[1:], Path(tmp) / f"{i}.json"))
    keys = sorted(set(runs["before"][0]) & set(runs["after"][0]))
    table = {}
    print(f"{'figure':60s} {'before':>12s} {'after':>12s} {'after/before':>13s}")
    for key in keys:
        b = sum(r[key] for r in runs["before"]) / 2
        a = sum(r[key] for r in runs["after"]) / 2
        table[key] = {"before": b, "after": a, "ratio": a / b if b else None,
                      "runs_before": [r[key] for r in runs["before"]], "runs_after": [r[key] for r in runs["after"]]}
        ratio = f"{a / b:13.3f}" if b else f"{'-':>13s}"
        print(f"{key:60s} {b:12.4g} {a:12.4g} {ratio}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"command": bench, "before": str(args.before), "after": str(args.after),
                                    "figures": table}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
