"""Rescore finished runs' test episodes under another task definition (training/reports/rescore.py).

    .venv/bin/python benchmarks/rescore.py RUN_OR_GRID... --task-def lab [--test final_test] [--json OUT]

A grid folder stands for each of its runs. Runs with a per-step log (<test>_steps.csv) are rescored
exactly; older runs give a lower bound from each episode's final error ("exact" column).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from training.reports.rescore import rescore
from twin.task_def import TASK_DEFINITIONS


def run_dirs(paths: list[Path]) -> list[Path]:
    out = []
    for p in paths:
        if (p / "config.json").is_file():
            out.append(p)
        elif p.is_dir():
            out.extend(sorted(d for d in p.iterdir() if (d / "config.json").is_file()))
        else:
            raise SystemExit(f"rescore: {p} is neither a run folder nor a grid folder")
    return out


def _rate(rate: float | None) -> str:
    """A success rate as the table prints it: n/a for a test of no fault-free episode."""
    return "n/a" if rate is None else f"{rate:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--task-def", required=True, choices=list(TASK_DEFINITIONS))
    ap.add_argument("--test", default="final_test", help="the test's file stem (default final_test)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    rows = []
    for run in run_dirs(args.paths):
        try:
            rows.append(rescore(run, args.task_def, args.test).as_dict())
        except (FileNotFoundError, ValueError) as exc:
            print(f"rescore: {run}: {exc}", file=sys.stderr)
    print(f"| run | tested under | success | under {args.task_def} | exact | cut short |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        bound = "" if r["exact"] else " (at least)"
        print(f"| {r['run']} | {r['task_def_run']} | {_rate(r['success_rate_run'])} | {_rate(r['success_rate'])}{bound} | "
              f"{'yes' if r['exact'] else 'final error only'} | {r['cut_short']} |")
    if args.json is not None:
        try:  # a folder that does not exist yet is made, as --out folders are
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rows, indent=2) + "\n")
        except OSError as exc:
            print(f"rescore: cannot write --json {args.json} ({exc.strerror or exc}): choose a file you can write",
                  file=sys.stderr)
            return 2
    return 0 if rows else 2


if __name__ == "__main__":
    raise SystemExit(main())
