"""Figures over many runs: grid panels with interval bands, performance profiles, run comparisons,
in the paper's three views (training reward, success rate, evaluation reward; training.run.curves
reads a run's logs and draws one run's figure).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from training.run.curves import Curves, pyplot, rolling_mean
from training.paper import ALGO_LABELS, ALGO_ORDER, TASK_ORDER
from training.reports import stats

VIEWS = (
    ("train_return", "training reward (episode return)"),
    ("success", "success rate (training episodes)"),
    ("eval_reward", "evaluation reward (mean per step)"),
)


def _series(c: Curves, view: str, window: int) -> tuple[np.ndarray, np.ndarray]:
    if view == "train_return":
        return c.train_steps, rolling_mean(c.train_return, window)
    if view == "success":
        return c.train_steps, rolling_mean(c.train_success, window)
    return c.eval_steps, rolling_mean(c.eval_reward, max(1, window // 4))


def _on_grid(curves: Sequence[Curves], view: str, window: int, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Each curve's rolling mean interpolated onto a common step grid: (grid, values (runs, n))."""
    series = [_series(c, view, window) for c in curves]
    series = [(x, y) for x, y in series if x.size >= 2]
    if not series:
        return np.array([]), np.zeros((0, 0))
    end = min(x[-1] for x, _ in series)
    start = max(x[0] for x, _ in series)
    grid = np.linspace(start, end, n)
    return grid, np.stack([np.interp(grid, x, y) for x, y in series])


def plot_grid(groups: dict[tuple[str, str], list[Curves]], out: Path, window: int = 20) -> Path:
    """Panels: rows = the three views, columns = tasks; per algorithm the mean across seeds and
    its 95 % bootstrap interval (over seeds, at each point) as a band."""
    tasks = [t for t in TASK_ORDER if any(k[1] == t for k in groups)]
    algos = [a for a in ALGO_ORDER if any(k[0] == a for k in groups)]
    plt = pyplot()
    fig, axes = plt.subplots(len(VIEWS), max(1, len(tasks)), figsize=(5.2 * max(1, len(tasks)), 3.6 * len(VIEWS)),
                             squeeze=False, constrained_layout=True)
    colors = {"td3": "tab:blue", "ddpg": "tab:orange", "sac": "tab:green"}
    for j, task in enumerate(tasks):
        for i, (view, title) in enumerate(VIEWS):
            ax = axes[i][j]
            for algo in algos:
                curves = groups.get((algo, task), [])
                grid, vals = _on_grid(curves, view, window)
                if grid.size == 0:
                    continue
                mean = vals.mean(0)
                ax.plot(grid / 1e3, mean, color=colors.get(algo), lw=2, label=f"{ALGO_LABELS[algo]} (n={len(vals)})")
                if len(vals) > 1:  # 95 % bootstrap interval of the mean over seeds, point by point
                    lo, hi = stats.mean_band(vals)
                    ax.fill_between(grid / 1e3, lo, hi, color=colors.get(algo), alpha=0.2)
            ax.set_title(f"task {task}: {title}", fontsize=10)
            ax.grid(alpha=0.3)
            if view == "success":
                ax.set_ylim(-0.03, 1.03)
            if i == len(VIEWS) - 1:
                ax.set_xlabel("environment steps (thousands)")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
    title = "Learning curves: mean across seeds, band = 95 % bootstrap interval of the mean"
    if len(tasks) < 2:  # one column is too narrow for the title on one line
        title = title.replace(", band", ",\nband")
    fig.suptitle(title, fontsize=12)
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_profiles(scores: dict[str, dict[str, list[float]]], out: Path) -> Path:
    """Performance profiles: per algorithm the fraction of runs (all tasks) whose final success
    exceeds tau, with a 95 % stratified-bootstrap band (training.reports.stats.performance_profile)."""
    plt = pyplot()
    taus = np.linspace(0.0, 1.0, 101)
    fig, ax = plt.subplots(figsize=(6.5, 4.2), constrained_layout=True)
    colors = {"td3": "tab:blue", "ddpg": "tab:orange", "sac": "tab:green"}
    for algo, by_task in scores.items():
        if not any(by_task.values()):
            continue
        point, band = stats.performance_profile(by_task, taus)
        n = sum(len(v) for v in by_task.values())
        ax.plot(taus, point, color=colors.get(algo), lw=2, label=f"{ALGO_LABELS[algo]} ({n} runs)")
        if band is not None:
            ax.fill_between(taus, band[0], band[1], color=colors.get(algo), alpha=0.2)
    ax.set_xlabel("final success rate tau")
    ax.set_ylabel("fraction of runs with success > tau")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Performance profile over the tasks (band: 95 % stratified bootstrap)", fontsize=10)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return Path(out)


COMPARE_NAME = "compare.png"  # the figure `plot_compare` writes into a folder


def compare_figure_path(out: Path) -> Path:
    """The file `plot_compare` writes for `out`: `out` itself when it names a file (it has a
    suffix, .png, .pdf, ...), else `out`/compare.png, `out` a folder (matplotlib would otherwise
    write `out`.png beside it, and the caller would report a file that does not exist)."""
    out = Path(out)
    return out / COMPARE_NAME if out.is_dir() or not out.suffix else out


def plot_compare(curves: Sequence[Curves], out: Path, window: int = 20) -> Path:
    """Overlay the learning curves of any runs (e.g. sim against real), one colour per run;
    returns the file written (`compare_figure_path`). `window` >= 1 episodes."""
    if window < 1:
        raise ValueError(f"the rolling-mean window must be >= 1 episode, got {window}")
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5), constrained_layout=True)
    for idx, c in enumerate(curves):
        color = f"C{idx % 10}"
        style = "--" if c.meta.get("backend") == "real" else "-"
        for ax, (view, _) in zip(axes, VIEWS):
            x, y = _series(c, view, window)
            if x.size:
                ax.plot(x / 1e3, y, style, color=color, lw=1.8, label=c.label)
    for ax, (view, title) in zip(axes, VIEWS):
        ax.set_title(title)
        ax.set_xlabel("environment steps (thousands)")
        ax.grid(alpha=0.3)
        if view == "success":
            ax.set_ylim(-0.03, 1.03)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(f"Comparison (rolling means, window {window}; dashed = real rig)", fontsize=12)
    out = compare_figure_path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
