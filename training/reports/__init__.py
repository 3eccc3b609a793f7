"""The reports: the grid of runs and what it says (the grid itself runs in training.grid).

    grid.py      the grid's table, figures, and where its finished runs are
    rescore.py   a test rescored under another task definition
    stats.py     intervals over seeds (scipy's bootstrap), IQM, probability of improvement, profiles
    plots.py     figures over many runs: grid panels with bands, performance profiles, comparisons
"""
