"""Training: TD3, DDPG and SAC at the paper's settings, on the twin or the rig.

    config.py          TrainConfig: the paper's table + each algorithm's standard defaults
    agents.py          the agent interface and factory (fused or TorchRL update path)
    fused.py           the lean update path, proven equal to TorchRL's loss modules
    torchrl_agents.py  TorchRL's TD3Loss / DDPGLoss / SACLoss, Adam, SoftUpdate (the reference)
    replay.py          the replay buffer (G batches per call, faulted episodes withdrawn)
    loop.py            the one training loop: evaluations, checkpoints, resume, final test
    checkpoint.py      atomic, checksummed checkpoints with a fallback to the previous one
    evaluate.py, grid.py, plots.py, paper.py, commands.py: the CLI's evaluate/benchmark/compare
"""
