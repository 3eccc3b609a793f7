"""The grid's report: success_table.md/.csv (for the paper's test and for this project's final test,
the mean and interval over seeds of each cell's success rate in the paper's layout, algorithms x
tasks, with the paper's real-rig numbers beside), the learning curves and the performance profile;
and where a grid's finished runs are (`find_runs`, `finished_policies`). The grid itself runs in
training.grid.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from training.grid.spec import GridSpec, run_name
from training.io import atomic_write_text
from training.paper import ALGO_LABELS, ALGO_ORDER, TASK_ORDER, paper_success
from training.reports import stats
from training.reports.plots import plot_grid, plot_profiles
from training.run.curves import load_curves


# The grid's tests, the paper's first: it is the one the paper's table reports (training/run/paper_test.py)
TESTS = ("paper", "final")
TEST_TITLES = {
    "paper": "The paper's test: the lab's evaluate_at_end (the best policy acting as the lab's code acted, "
             "episodes until 1000 steps are used, success over the last <= 100 of them)",
    "final": "This project's final test: 20 deterministic episodes of 50 steps with the last policy",
}


@dataclass(frozen=True)
class SeedScore:
    """One run's score in one test: its rate, and the successes among the scored episodes it came
    from (None for a summary that predates the counts)."""

    seed: int
    rate: float
    successes: int | None = None
    scored: int | None = None


def seed_score(summary: dict[str, Any], seed: int, test: str) -> SeedScore | None:
    """The run's score in `test` ("paper" or "final") from its summary.json, None if it has none."""
    if test == "paper":
        paper = summary.get("paper_test") or {}
        if paper.get("success") is None:
            return None
        return SeedScore(seed, float(paper["success"]), int(paper["window_successes"]), int(paper["window_episodes"]))
    rate = summary.get("final_success_rate")
    if rate is None:
        return None
    final = summary.get("final_test") or {}
    if "successes" not in final or "episodes" not in final:
        return SeedScore(seed, float(rate))
    return SeedScore(seed, float(rate), int(final["successes"]), int(final["episodes"]) - int(final.get("fault_episodes") or 0))


def collect(spec: GridSpec, out: Path, test: str = "final") -> dict[tuple[str, str], list[SeedScore]]:
    results: dict[tuple[str, str], list[SeedScore]] = {}
    for a, t, s in spec.runs():
        path = out / run_name(a, t, s) / "summary.json"
        if not path.exists():
            continue
        score = seed_score(json.loads(path.read_text()), s, test)
        if score is not None:
            results.setdefault((a, t), []).append(score)
    return results


def cell_interval(scores: list[SeedScore]) -> tuple[tuple[float, float] | None, str]:
    """A cell's 95 % interval and what it counts: seeds and each test's episodes (stats.seed_episode_interval),
    or, for summaries without episode counts, the seeds alone (a percentile bootstrap)."""
    if all(sc.scored is not None for sc in scores):
        return stats.seed_episode_interval([(sc.successes, sc.scored) for sc in scores]), \
            ("seeds and episodes" if len(scores) > 1 else "1 seed: its episodes only")
    return stats.cell_interval([sc.rate for sc in scores]), "seeds only (no episode counts)"


def _test_section(test: str, results: dict[tuple[str, str], list[SeedScore]], algos: list[str],
                  tasks: list[str]) -> tuple[list[str], list[str], dict[str, dict[str, list[float]]]]:
    """The markdown and CSV rows of one test's table, and its scores by algorithm and task."""
    md = [f"## {TEST_TITLES[test]}", "", "| Algorithm | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    rows = []
    for a in algos:
        cells = []
        for t in tasks:
            scores = results.get((a, t), [])
            ref = paper_success(a, t)
            ref_txt = "n/a" if ref is None else f"{ref:.2f}"
            if not scores:
                cells.append(f"- (paper {ref_txt})")
                rows.append(f"{test},{a},{t},0,,,,,,,,,,{'' if ref is None else ref}")
                continue
            vals = [sc.rate for sc in scores]
            m, q = float(np.mean(vals)), stats.iqm(vals)
            ci, counts = cell_interval(scores)
            sd = float(np.std(vals, ddof=1)) if len(vals) > 1 else None
            per_seed = " / ".join(f"{v:.2f}" for v in vals)
            cells.append(f"{m:.2f} {stats.format_interval(ci)} ({per_seed}; IQM {q:.2f}; paper {ref_txt})")
            rows.append(f"{test},{a},{t},{len(vals)},{' '.join(str(sc.seed) for sc in scores)},{m:.4f},{q:.4f},"
                        f"{'' if ci is None else f'{ci[0]:.4f}'},{'' if ci is None else f'{ci[1]:.4f}'},{counts},"
                        f"{'' if sd is None else f'{sd:.4f}'},{min(vals):.4f},{max(vals):.4f},"
                        f"{'' if ref is None else ref}")
        md.append(f"| {ALGO_LABELS[a]} | " + " | ".join(cells) + " |")
    by_algo = {a: {t: [sc.rate for sc in results.get((a, t), [])] for t in tasks} for a in algos}
    present = [a for a in algos if any(by_algo[a].values())]
    if present:
        md += ["", "Over the tasks: IQM of all runs of all tasks, 95 % stratified-bootstrap interval over seeds "
               "(each task's seeds resampled on their own, as rliable does). An algorithm with a task missing is "
               "averaged over the tasks it ran, so its IQM is not comparable with a row over all of them: the "
               "last column names them.",
               "", "| Algorithm | IQM | 95 % interval | runs | tasks |", "|---|---|---|---|---|"]
        for a in present:
            point, ci = stats.stratified_bootstrap(by_algo[a])
            ran = [t for t in tasks if by_algo[a][t]]
            missing = [t for t in tasks if not by_algo[a][t]]
            covered = "all" if not missing else f"{', '.join(ran)} only (no run on {', '.join(missing)})"
            md.append(f"| {ALGO_LABELS[a]} | {point:.2f} | {stats.format_interval(ci)} | "
                      f"{sum(len(v) for v in by_algo[a].values())} | {covered} |")
        pairs = [(x, y) for i, x in enumerate(present) for y in present[i + 1:]]
        if pairs:
            md += ["", "Probability of improvement, P(X > Y) on a task averaged over the tasks both ran, 95 % "
                   "stratified-bootstrap interval (0.5: no difference on average; the last column says whether "
                   "that is alike on every task or ahead on one and behind on another).", "",
                   "| X | Y | P(X > Y) | 95 % interval | on each task |", "|---|---|---|---|---|"]
            for x, y in pairs:
                point, ci = stats.probability_of_improvement(by_algo[x], by_algo[y])
                if np.isnan(point):
                    md.append(f"| {ALGO_LABELS[x]} | {ALGO_LABELS[y]} | n/a (no task run by both) | | |")
                    continue
                by_task = stats.improvement_by_task(by_algo[x], by_algo[y])
                each = ", ".join(f"{t}: {p:.2f}" for t, p in by_task.items())
                interval = stats.format_interval(ci)
                if ci is not None and ci[0] == ci[1]:  # as for a cell whose seeds all scored alike
                    why = ("on each task every seed of one beats every seed of the other"
                           if all(p in (0.0, 1.0) for p in by_task.values()) else "every resample gives the same value")
                    interval = f"no spread over resamples ({why}): a few seeds cannot make it certain"
                md.append(f"| {ALGO_LABELS[x]} | {ALGO_LABELS[y]} | {point:.2f} | {interval} | {each} |")
    return md + [""], rows, by_algo


def write_report(spec: GridSpec, out: Path) -> None:
    """success_table.md/.csv, for each test (the paper's first, then this project's final test): per
    cell the mean over seeds, a 95 % interval counting the seeds and each test's episodes, the
    seeds' own values, the IQM and the paper's value; per algorithm over the tasks, the IQM with a
    stratified-bootstrap interval; the probability of improvement between algorithms. Learning
    curves and a performance profile (of the paper's test where the runs have it)."""
    algos = [a for a in ALGO_ORDER if a in spec.algos]
    tasks = [t for t in TASK_ORDER if t in spec.tasks]
    rows = ["test,algo,task,n_seeds,seeds,mean,iqm,ci95_low,ci95_high,interval_counts,std,min,max,paper_real_rig"]
    md = [
        "# Success rate of the final policies",
        "",
        "Per cell: mean over seeds [95 % interval] (each seed's value; interquartile mean; the paper's value). "
        "The interval counts both the seeds and each seed's own test (seeds resampled, each one's rate drawn "
        "from the Jeffreys posterior of its scored episodes: training/reports/stats.py, seed_episode_interval). "
        "The paper's value is one run per cell on the real rig (Cutler et al.), from the lab's evaluate_at_end: "
        "the paper's test is the like-for-like comparison. Empty: no finished run.",
        "",
    ]
    profiled = None
    for test in TESTS:
        results = collect(spec, out, test)
        if test == "paper" and not results:
            md += [f"## {TEST_TITLES[test]}", "", "No run of this grid has it (runs from before the paper's test "
                   "was written at the end of training: `gripper-twin evaluate RUN --protocol paper` adds it "
                   "to a run that keeps its checkpoint or policy.pt).", ""]
            continue
        section, csv_rows, by_algo = _test_section(test, results, algos, tasks)
        md += section
        rows += csv_rows
        if profiled is None and any(any(v.values()) for v in by_algo.values()):
            profiled = by_algo
    if profiled is not None:
        plot_profiles(profiled, out / "performance_profile.png")
    atomic_write_text(out / "success_table.md", "\n".join(md) + "\n")
    atomic_write_text(out / "success_table.csv", "\n".join(rows) + "\n")
    groups: dict[tuple[str, str], list] = {}
    for a, t, s in spec.runs():
        d = out / run_name(a, t, s)
        if (d / "train.csv").exists() and (d / "summary.json").exists():  # finished runs, as in the table
            c = load_curves(d)
            if c.train_steps.size >= 2:
                groups.setdefault((a, t), []).append(c)
    if groups:
        plot_grid(groups, out / "learning_curves_grid.png")
    print(f"wrote {out / 'success_table.md'}, {out / 'success_table.csv'}"
          + (f", {out / 'learning_curves_grid.png'}" if groups else ""), file=sys.stderr)


def find_runs(path: Path) -> list[Path]:
    """A run folder itself, or every run folder inside a grid folder."""
    path = Path(path)
    if (path / "train.csv").exists():
        return [path]
    return sorted(p.parent for p in path.glob("*/train.csv"))


def finished_policies(paths: list[Path]) -> tuple[list[Path], list[Path]]:
    """The finished runs under `paths` (each a run or a grid folder) whose checkpoint is the final
    policy (summary.json and checkpoint.pt present), and the runs skipped for want of either."""
    found = [r for p in paths for r in find_runs(p)]
    runs = [r for r in found if (r / "summary.json").exists() and (r / "checkpoint.pt").exists()]
    return runs, sorted(set(found) - set(runs))


def why_skipped(run: Path) -> str:
    """What `finished_policies` found missing in `run`, in words."""
    if not (run / "summary.json").exists():
        return "not finished (no summary.json): its checkpoint is not the final policy"
    return "no checkpoint.pt (a copy of a run's logs only, as docs/results keeps them): no policy to load"


__all__ = ["write_report", "collect", "seed_score", "find_runs", "finished_policies", "why_skipped"]
