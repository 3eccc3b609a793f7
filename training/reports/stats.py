"""Statistics over seeds that say how sure a result is (Agarwal et al. 2021, "Deep Reinforcement
Learning at the Edge of the Statistical Precipice": interquartile mean, stratified bootstrap
intervals, probability of improvement, performance profiles).

rliable is the field's reference implementation; it is not used here because what the grid needs
is a few functions on arrays of at most tens of runs, and `scipy.stats.bootstrap` (already a
dependency) gives the per-cell intervals. The stratified bootstrap (resample the seeds of each
task on their own, so that every task keeps its weight) is written out below, as rliable does it.

Scores are success rates in [0, 1] (a test's), so no normalisation is needed. With fewer than two
seeds a cell has no interval over seeds: None, printed as such, never a spread of zero.

A cell's rate is uncertain twice: over seeds (3-5 of them) and within each seed's test (20
episodes: +-0.2 at 0.5). `seed_episode_interval` counts both; a bootstrap over the seeds' rates
alone is about their min-max and claims certainty when they agree.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats as sps

CONFIDENCE = 0.95
N_RESAMPLES = 5000


def iqm(values: ArrayLike) -> float:
    """Interquartile mean: the mean of the middle 50 % of the values (scipy's trim_mean, 25 % each side)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        return float("nan")
    return float(sps.trim_mean(v, 0.25))


def cell_interval(values: ArrayLike, statistic: Callable[[NDArray], float] = np.mean,
                  seed: int = 0) -> tuple[float, float] | None:
    """95 % percentile-bootstrap interval of `statistic` over one cell's seeds (None below 2 seeds)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size < 2:
        return None
    if np.all(v == v[0]):
        return float(v[0]), float(v[0])  # every seed the same: every resample is too
    res = sps.bootstrap((v,), lambda x, axis=-1: np.apply_along_axis(statistic, axis, x), confidence_level=CONFIDENCE,
                        n_resamples=N_RESAMPLES, method="percentile", random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def seed_episode_interval(counts: Sequence[tuple[int, int]], n_resamples: int = N_RESAMPLES,
                          seed: int = 0) -> tuple[float, float] | None:
    """95 % interval of a cell's mean success rate over its seeds, given each seed's (successes,
    scored episodes), that counts both levels: the seeds resampled with replacement, and each drawn
    seed's rate drawn from the Jeffreys posterior Beta(s + 1/2, n - s + 1/2) of its own test (so 20
    of 20 is not read as certainly 1.0). One seed: its episodes alone. None: nothing scored."""
    s = np.asarray([c[0] for c in counts if c[1] > 0], dtype=np.float64)
    n = np.asarray([c[1] for c in counts if c[1] > 0], dtype=np.float64)
    if s.size == 0:
        return None
    rng = np.random.default_rng(seed)
    idx = rng.integers(s.size, size=(n_resamples, s.size))
    means = rng.beta(s[idx] + 0.5, n[idx] - s[idx] + 0.5).mean(axis=1)
    alpha = (1.0 - CONFIDENCE) / 2
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha))


def stratified_bootstrap(scores: Mapping[str, ArrayLike], statistic: Callable[[NDArray], float] = iqm,
                         n_resamples: int = N_RESAMPLES, seed: int = 0) -> tuple[float, tuple[float, float] | None]:
    """`statistic` over all runs of all tasks, and its 95 % interval by a stratified bootstrap
    (each task's seeds resampled with replacement, on their own). None if no task has 2 seeds."""
    arrays = [np.asarray(v, dtype=np.float64).ravel() for v in scores.values() if len(v)]
    if not arrays:
        return float("nan"), None
    point = statistic(np.concatenate(arrays))
    if all(a.size < 2 for a in arrays):
        return float(point), None
    rng = np.random.default_rng(seed)
    draws = np.empty(n_resamples)
    for k in range(n_resamples):
        draws[k] = statistic(np.concatenate([a[rng.integers(a.size, size=a.size)] for a in arrays]))
    alpha = (1.0 - CONFIDENCE) / 2
    return float(point), (float(np.quantile(draws, alpha)), float(np.quantile(draws, 1 - alpha)))


def _p_greater(x: NDArray, y: NDArray) -> float:
    """P(X > Y) + 0.5 P(X = Y) for one draw of each: the Mann-Whitney U statistic / (n m)."""
    diff = x[:, None] - y[None, :]
    return float(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)


def improvement_by_task(x: Mapping[str, ArrayLike], y: Mapping[str, ArrayLike]) -> dict[str, float]:
    """P(X > Y) on each task both have: what `probability_of_improvement` averages. Worth showing
    beside the average: 0.5 can be 'alike everywhere' or 'X ahead on one task, Y on another'."""
    return {t: _p_greater(np.asarray(x[t], dtype=np.float64).ravel(), np.asarray(y[t], dtype=np.float64).ravel())
            for t in x if t in y and len(x[t]) and len(y[t])}


def probability_of_improvement(x: Mapping[str, ArrayLike], y: Mapping[str, ArrayLike], n_resamples: int = N_RESAMPLES,
                               seed: int = 0) -> tuple[float, tuple[float, float] | None]:
    """P(algorithm X beats algorithm Y on a task), averaged over the tasks both have, with a
    stratified-bootstrap 95 % interval (each task's seeds of each algorithm resampled on their own)."""
    by_task = improvement_by_task(x, y)
    if not by_task:
        return float("nan"), None
    tasks = list(by_task)
    xs = {t: np.asarray(x[t], dtype=np.float64).ravel() for t in tasks}
    ys = {t: np.asarray(y[t], dtype=np.float64).ravel() for t in tasks}
    point = float(np.mean(list(by_task.values())))
    if all(xs[t].size < 2 and ys[t].size < 2 for t in tasks):
        return point, None
    rng = np.random.default_rng(seed)
    draws = np.empty(n_resamples)
    for k in range(n_resamples):
        draws[k] = np.mean([_p_greater(xs[t][rng.integers(xs[t].size, size=xs[t].size)],
                                       ys[t][rng.integers(ys[t].size, size=ys[t].size)]) for t in tasks])
    alpha = (1.0 - CONFIDENCE) / 2
    return point, (float(np.quantile(draws, alpha)), float(np.quantile(draws, 1 - alpha)))


def performance_profile(scores: Mapping[str, ArrayLike], taus: Sequence[float], n_resamples: int = 2000,
                        seed: int = 0) -> tuple[NDArray, NDArray | None]:
    """Fraction of runs (all tasks) whose score exceeds each tau, and its stratified-bootstrap 95 %
    band (shape (2, len(taus)); None below two seeds anywhere)."""
    taus = np.asarray(taus, dtype=np.float64)

    def profile(values: NDArray) -> NDArray:
        return (values[:, None] > taus[None, :]).mean(axis=0)

    arrays = [np.asarray(v, dtype=np.float64).ravel() for v in scores.values() if len(v)]
    if not arrays:
        return np.full(taus.shape, np.nan), None
    point = profile(np.concatenate(arrays))
    if all(a.size < 2 for a in arrays):
        return point, None
    rng = np.random.default_rng(seed)
    draws = np.stack([profile(np.concatenate([a[rng.integers(a.size, size=a.size)] for a in arrays]))
                      for _ in range(n_resamples)])
    alpha = (1.0 - CONFIDENCE) / 2
    return point, np.quantile(draws, [alpha, 1 - alpha], axis=0)


def mean_band(vals: NDArray, n_resamples: int = 1000, seed: int = 0) -> tuple[NDArray, NDArray]:
    """95 % percentile-bootstrap band of the mean over the rows (seeds) of `vals`, per column (a
    learning curve's band: one resampling of the seeds for all points, vectorised)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(vals.shape[0], size=(n_resamples, vals.shape[0]))
    means = vals[idx].mean(axis=1)
    return np.quantile(means, 0.025, axis=0), np.quantile(means, 0.975, axis=0)


def format_interval(ci: tuple[float, float] | None) -> str:
    return "n/a (1 seed)" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"


__all__ = ["seed_episode_interval", "cell_interval", "format_interval", "improvement_by_task", "iqm", "mean_band", "performance_profile", "probability_of_improvement",
           "stratified_bootstrap"]
