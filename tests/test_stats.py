"""The statistics over seeds: IQM, bootstrap intervals, probability of improvement, profiles."""

import numpy as np
import pytest

from training.reports import stats


def test_iqm_is_the_mean_of_the_middle_half():
    assert stats.iqm([0, 1, 2, 3, 4, 5, 6, 7]) == pytest.approx(3.5)  # mean of 2..5
    assert stats.iqm([0.0, 0.0, 0.0, 1.0]) == pytest.approx(0.0)  # one outlier does not move it
    assert np.isnan(stats.iqm([]))


def test_a_cell_of_one_seed_has_no_interval_and_more_seeds_an_honest_one():
    assert stats.cell_interval([0.7]) is None
    assert stats.cell_interval([0.6, 0.6, 0.6]) == (0.6, 0.6)
    lo, hi = stats.cell_interval([0.2, 0.5, 0.9, 0.4, 0.7])
    assert 0.2 <= lo < np.mean([0.2, 0.5, 0.9, 0.4, 0.7]) < hi <= 0.9
    lo10, hi10 = stats.cell_interval(np.tile([0.2, 0.5, 0.9, 0.4, 0.7], 4))
    assert hi10 - lo10 < hi - lo  # more seeds, a narrower interval


def test_stratified_bootstrap_keeps_every_task_and_brackets_the_point():
    scores = {"90": [0.9, 1.0, 0.8], "30-330": [0.1, 0.2, 0.3]}
    point, (lo, hi) = stats.stratified_bootstrap(scores)
    assert lo <= point <= hi and point == pytest.approx(stats.iqm([0.9, 1.0, 0.8, 0.1, 0.2, 0.3]))
    point1, ci1 = stats.stratified_bootstrap({"90": [0.5], "30-330": [0.7]})
    assert ci1 is None and point1 == pytest.approx(0.6)


def test_probability_of_improvement():
    same = {"90": [0.1, 0.5, 0.9]}
    assert stats.probability_of_improvement(same, same)[0] == pytest.approx(0.5)
    better, worse = {"90": [0.8, 0.9], "180": [0.6, 0.7]}, {"90": [0.1, 0.2], "180": [0.3, 0.5]}
    point, (lo, hi) = stats.probability_of_improvement(better, worse)
    assert point == 1.0 and lo == hi == 1.0
    assert stats.probability_of_improvement(worse, better)[0] == 0.0
    assert np.isnan(stats.probability_of_improvement({"90": [1.0]}, {"180": [0.0]})[0])  # no task in common
    # 0.5 on average from opposite tasks: the per-task figures tell it apart from "alike"
    split_x, split_y = {"90": [0.8, 0.9], "180": [0.1, 0.2], "30": [0.5]}, {"90": [0.1, 0.2], "180": [0.8, 0.9]}
    assert stats.probability_of_improvement(split_x, split_y)[0] == pytest.approx(0.5)
    assert stats.improvement_by_task(split_x, split_y) == {"90": 1.0, "180": 0.0}  # "30": not run by Y
    assert stats.improvement_by_task(same, same) == {"90": 0.5}


def test_performance_profile_falls_from_one_to_zero():
    taus = np.linspace(0, 1, 11)
    point, band = stats.performance_profile({"90": [0.2, 0.6, 1.0], "180": [0.4, 0.8, 0.9]}, taus)
    assert point[0] == 1.0 and point[-1] == 0.0 and np.all(np.diff(point) <= 0)
    assert band.shape == (2, 11) and np.all(band[0] <= point + 1e-12) and np.all(point <= band[1] + 1e-12)


def test_the_interval_of_a_cell_counts_its_seeds_and_each_tests_episodes():
    # three seeds that all scored 20 of 20: the bootstrap over seeds alone has no spread; 20
    # episodes a seed cannot make 1.0 certain
    assert stats.cell_interval([1.0, 1.0, 1.0]) == (1.0, 1.0)
    lo, hi = stats.seed_episode_interval([(20, 20)] * 3)
    assert hi == pytest.approx(1.0, abs=5e-3) and 0.9 < lo < 0.99
    # more episodes per seed narrow it (the episode level); so do more seeds (the seed level)
    spread = [(10, 20), (14, 20), (18, 20)]
    width = lambda ci: ci[1] - ci[0]  # noqa: E731
    assert width(stats.seed_episode_interval([(5 * a, 5 * b) for a, b in spread])) < width(stats.seed_episode_interval(spread))
    assert width(stats.seed_episode_interval(spread * 4)) < width(stats.seed_episode_interval(spread))
    # wider than the seeds' own bootstrap: it adds the episodes' noise to the seeds'
    lo2, hi2 = stats.seed_episode_interval(spread)
    blo, bhi = stats.cell_interval([0.5, 0.7, 0.9])
    assert lo2 < blo and hi2 > bhi - 0.02 and lo2 < 0.7 < hi2
    # one seed: its episodes alone (a binomial's spread), none without a scored episode
    lo1, hi1 = stats.seed_episode_interval([(10, 20)])
    assert lo1 == pytest.approx(0.29, abs=0.03) and hi1 == pytest.approx(0.71, abs=0.03)
    assert stats.seed_episode_interval([(0, 0)]) is None
