"""Two grids (or variants of one setting) side by side, cell by cell, with how sure the difference is.

For every (algorithm, task) cell present in both grid folders: the seeds, the mean and IQM of the
final success rate with 95 % bootstrap intervals (training.reports.stats), and the probability that a run
of grid A beats a run of grid B, P(A > B), with its 95 % stratified-bootstrap interval (0.5: no
difference; Agarwal et al. 2021). Prints a Markdown table.

    .venv/bin/python benchmarks/compare_grids.py runs/grid-goal-first runs/grid --labels goal-first,paper
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from training.reports import stats
from training.reports.grid import find_runs


def success_by_cell(grid: Path) -> dict[tuple[str, str], list[tuple[int, float]]]:
    cells: dict[tuple[str, str], list[tuple[int, float]]] = {}
    for run in find_runs(grid):
        path = run / "summary.json"
        if not path.exists():
            continue
        s = json.loads(path.read_text())
        if s.get("final_success_rate") is not None:
            cells.setdefault((s["algo"], s["task"]), []).append((int(s["seed"]), float(s["final_success_rate"])))
    return {k: sorted(v) for k, v in cells.items()}


def describe(values: list[float]) -> str:
    ci = stats.cell_interval(values)
    return (f"{np.mean(values):.2f} (IQM {stats.iqm(values):.2f}, 95 % {stats.format_interval(ci)}, "
            f"n={len(values)})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--labels", default="A,B", help="names of the two grids, comma-separated")
    args = ap.parse_args()
    la, lb = args.labels.split(",")
    a, b = success_by_cell(args.a), success_by_cell(args.b)
    shared = sorted(set(a) & set(b))
    if not shared:
        raise SystemExit(f"no (algorithm, task) cell has finished runs in both {args.a} and {args.b}")
    print(f"| cell | {la}: seeds | {la} | {lb}: seeds | {lb} | P({la} > {lb}) |")
    print("|---|---|---|---|---|---|")
    for cell in shared:
        va, vb = [v for _, v in a[cell]], [v for _, v in b[cell]]
        point, ci = stats.probability_of_improvement({cell[1]: va}, {cell[1]: vb})
        print(f"| {cell[0]} {cell[1]} | {' '.join(str(s) for s, _ in a[cell])}: "
              f"{' '.join(f'{v:.2f}' for v in va)} | {describe(va)} | "
              f"{' '.join(str(s) for s, _ in b[cell])}: {' '.join(f'{v:.2f}' for v in vb)} | {describe(vb)} | "
              f"{point:.2f} (95 % {stats.format_interval(ci)}) |")


if __name__ == "__main__":
    main()
