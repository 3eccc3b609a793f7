"""Training: TD3, DDPG and SAC at the paper's settings, on the twin or the rig.

Grouped by concern; a module imports down this list or sideways, never up and never in a circle:

    cli.py, commands.py   the `gripper-twin` command line
    reports/              the grid (local or Ray), its statistics and figures
    run/                  one run or K seeds in lockstep: the loop, env worker, checkpoints, evaluation
    algorithms/           agents: one fused learner per algorithm over K >= 1 seeds, the TorchRL path, the replay buffer
    config.py, io.py, paper.py, timing.py
                          TrainConfig (env / algorithm / schedule / machine sections), the logs' files,
                          the paper's published values, timers
"""
