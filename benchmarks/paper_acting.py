"""The grid's policies acting as the paper's own code acted in its final test, beside this project's test.

This project's final test is deterministic: every algorithm acts with its mean action. The paper's
code acted otherwise in its final 1000-step evaluation (UoA-CARES/gripper_gym, September 2023; see
`training/run/evaluate.py` and docs/sources.md, "The paper's code"): TD3 with Gaussian action noise
of scale ~0.1, SAC sampling its stochastic policy, DDPG deterministic. Its table of final success
rates, the numbers this project compares against, came from that way of acting, and from the
policy kept where a training episode's running return beat every earlier one (its `best_` model).

For every finished run under the given paths (runs or grid folders whose runs keep their
checkpoints) this runs `gripper-twin evaluate RUN --protocol paper-acting` (the final test's 20 seeded
episodes, same start angles and goals), which writes `evaluate-sim-paper-acting.json` and `.csv` into
the run; a DDPG run's final test already is that test (DDPG acted deterministically there too).
With `--report-only` it reads those files instead (so the copies in docs/results, which keep no
checkpoints, rebuild the table). Prints one row per cell: both protocols' mean over seeds with 95 %
percentile-bootstrap intervals, the paired change, and the paper's value.

`--policy best` tests each run's best policy too (`evaluate --policy best`, both protocols; runs
trained before best policies were kept are skipped) and tabulates the four tests per cell: the last
and the best policy, each deterministic and acting as the paper's code did. The last of the four is
the paper's final test as its code ran it; the paired change is against this project's final test.

    .venv/bin/python benchmarks/paper_acting.py GRID_OR_RUN... [--policy best] [--report-only] [--markdown FILE]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from training.paper import ALGO_LABELS, ALGO_ORDER, TASK_ORDER, paper_success
from training.reports.grid import find_runs, finished_policies, why_skipped
from training.reports.stats import cell_interval, format_interval
from training.run.evaluate import evaluate_run

RESULT = "evaluate-sim-paper-acting.json"
BEST_RESULTS = {"deterministic": "evaluate-sim-best.json", "paper-acting": "evaluate-sim-paper-acting-best.json"}


def acts_deterministically(run: Path, summary: dict | None = None) -> bool:
    """DDPG: the paper's code acted deterministically too, so its paper-acting test is the final
    test itself, episode for episode (tests/test_paper_acting.py checks that); it is not rerun."""
    summary = summary if summary is not None else json.loads((run / "summary.json").read_text())
    return summary["algo"] == "ddpg"


def evaluated(run: Path) -> tuple[str, str, float, float]:
    """(algo, task, deterministic final test, paper-acting test) of one run, from its files."""
    summary = json.loads((run / "summary.json").read_text())
    if acts_deterministically(run, summary):
        rate = float(summary["final_success_rate"])
        return summary["algo"], summary["task"], rate, rate
    paper = json.loads((run / RESULT).read_text())
    if paper["seed"] != summary["seed"]:
        raise SystemExit(f"{run / RESULT} tested other episodes (seed {paper['seed']}) than the final test")
    return summary["algo"], summary["task"], float(summary["final_success_rate"]), float(paper["success_rate"])


def has_best(run: Path) -> bool:
    """Whether the run's checkpoint keeps a best policy (runs from before they were kept do not)."""
    from training.run import checkpoint as ckpt

    return ckpt.load(run, {})[0].get("best_policy") is not None


def evaluated_best(run: Path) -> tuple[str, str, float, float, float, float, int]:
    """(algo, task, last deterministic, last paper-acting, best deterministic, best paper-acting, the step
    count where the best was kept) of one run, from its files."""
    algo, task, last_det, last_paper = evaluated(run)
    summary = json.loads((run / "summary.json").read_text())
    seed = summary["seed"]
    best = {}
    for protocol, name in BEST_RESULTS.items():
        if protocol == "paper-acting" and acts_deterministically(run, summary):
            best[protocol] = best["deterministic"]
            continue
        result = json.loads((run / name).read_text())
        if result["seed"] != seed:
            raise SystemExit(f"{run / name} tested other episodes (seed {result['seed']}) than the final test")
        best[protocol] = result
    return (algo, task, last_det, last_paper, float(best["deterministic"]["success_rate"]),
            float(best["paper-acting"]["success_rate"]), int(best["deterministic"]["best_policy"]["steps"]))


def interval(values: np.ndarray) -> str:
    """The 95 % interval of the mean, or, where every run has the same value, that it has none to show
    (as the grid's success table says it): a bootstrap over identical values claims a certainty that a
    few seeds cannot give."""
    if len(values) > 1 and np.all(values == values[0]):
        return f"(all {len(values)} the same: no spread)"
    return format_interval(cell_interval(values))


def table(rows: list[tuple[str, str, float, float]]) -> str:
    cells: dict[tuple[str, str], list[tuple[float, float]]] = defaultdict(list)
    for algo, task, det, paper in rows:
        cells[(algo, task)].append((det, paper))
    out = ["| algorithm | task | seeds | deterministic (this project's final test) | paper-acting protocol "
           "| paired change | runs better / worse / same | paper (real rig, 1 run) |",
           "|---|---|---|---|---|---|---|---|"]
    for algo in ALGO_ORDER:
        for task in TASK_ORDER:
            if (algo, task) not in cells:
                continue
            v = np.array(cells[(algo, task)])
            d = v[:, 1] - v[:, 0]
            paper = paper_success(algo, task)
            out.append(
                f"| {ALGO_LABELS[algo]} | {task} | {len(v)} | {v[:, 0].mean():.2f} {interval(v[:, 0])} "
                f"| {v[:, 1].mean():.2f} {interval(v[:, 1])} | {d.mean():+.2f} {interval(d)} "
                f"| {(d > 0).sum()} / {(d < 0).sum()} / {(d == 0).sum()} "
                f"| {'' if paper is None else f'{paper:.2f}'} |")
    return "\n".join(out)


def table_best(rows: list[tuple[str, str, float, float, float, float, int]]) -> str:
    cells: dict[tuple[str, str], list[tuple]] = defaultdict(list)
    for algo, task, *values in rows:
        cells[(algo, task)].append(values)
    out = ["| algorithm | task | seeds | last policy, deterministic (this project's final test) | last, paper-acting "
           "| best policy, deterministic | best, paper-acting (the paper's final test) | paired change, "
           "best paper-acting - last deterministic | runs better / worse / same | paired change, best - last, "
           "both paper-acting | best kept at step (median, range) | paper (real rig, 1 run) |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for algo in ALGO_ORDER:
        for task in TASK_ORDER:
            if (algo, task) not in cells:
                continue
            v = np.array(cells[(algo, task)], dtype=float)
            d = v[:, 3] - v[:, 0]
            steps = v[:, 4]
            paper = paper_success(algo, task)
            tests = " | ".join(f"{v[:, i].mean():.2f} {interval(v[:, i])}" for i in range(4))
            out.append(
                f"| {ALGO_LABELS[algo]} | {task} | {len(v)} | {tests} | {d.mean():+.2f} {interval(d)} "
                f"| {(d > 0).sum()} / {(d < 0).sum()} / {(d == 0).sum()} "
                f"| {(v[:, 3] - v[:, 1]).mean():+.2f} {interval(v[:, 3] - v[:, 1])} "
                f"| {np.median(steps):,.0f} ({steps.min():,.0f}-{steps.max():,.0f}) "
                f"| {'' if paper is None else f'{paper:.2f}'} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--report-only", action="store_true", help=f"read each run's {RESULT} instead of testing")
    ap.add_argument("--policy", choices=("last", "best"), default="last",
                    help="best: also test each run's best policy, both protocols, and tabulate all four tests")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    best = args.policy == "best"
    if args.report_only:
        runs = [r for p in args.paths for r in find_runs(p)
                if (r / "summary.json").exists() and (acts_deterministically(r) or (r / RESULT).exists())
                and (not best or (r / BEST_RESULTS["deterministic"]).exists())]
    else:
        runs, skipped = finished_policies(args.paths)
        for r in skipped:
            print(f"skipped {r}: {why_skipped(r)}")
        if best:
            kept = {r: has_best(r) for r in runs}  # one checkpoint load per run
            for r in [r for r in runs if not kept[r]]:
                print(f"skipped {r}: its checkpoint keeps no best policy (trained before they were kept)")
            runs = [r for r in runs if kept[r]]
        for run in runs:
            deterministic = acts_deterministically(run)
            if not deterministic and not (best and (run / RESULT).exists()):
                res = evaluate_run(run, protocol="paper-acting")
                print(f"{run.name}: paper-acting {res['success_rate']:.2f}", flush=True)
            if best:
                for protocol in ("deterministic",) if deterministic else ("deterministic", "paper-acting"):
                    res = evaluate_run(run, protocol=protocol, policy="best")
                    print(f"{run.name}: best policy, {protocol} {res['success_rate']:.2f}", flush=True)
    if not runs:
        raise SystemExit("no run to tabulate under " + ", ".join(map(str, args.paths)))
    text = table_best([evaluated_best(r) for r in runs]) if best else table([evaluated(r) for r in runs])
    print(text)
    if args.markdown is not None:
        args.markdown.write_text(text + "\n")


if __name__ == "__main__":
    main()
