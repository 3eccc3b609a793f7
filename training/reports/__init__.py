"""The reports: the grid of runs and what it says.

    grid.py      `gripper-twin benchmark`: the grid's runs (local processes or Ray) and its report
    ray_grid.py  the grid on a Ray cluster
    stats.py     intervals over seeds (scipy's bootstrap), IQM, probability of improvement, profiles
    plots.py     figures over many runs: grid panels with bands, performance profiles, comparisons
"""
