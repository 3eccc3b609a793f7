"""The algorithms: agents and their updates, below the training loop.

    agents.py          the agent interface and factory (fused or TorchRL update path)
    fused.py           the lean update path, proven equal to TorchRL's loss modules
    stacked.py         K seeds' fused updates as one batched computation (lockstep groups)
    torchrl_agents.py  TorchRL's TD3Loss / DDPGLoss / SACLoss, Adam, SoftUpdate (the reference)
    replay.py          the replay buffer (G batches per call, faulted episodes withdrawn)
"""
