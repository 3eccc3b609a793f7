"""The algorithms: agents and their updates, below the training loop.

    learner.py         the learner interface with the seed axis (K seeds), what the loop drives
    agents.py          one seed's agent interface and factory (fused or TorchRL update path)
    fused.py           the lean update path for K >= 1 seeds at once, proven equal to TorchRL's loss modules
    flat.py            its building blocks: flat stacked parameters, fused Adam, MLPs with hand-written backward
    torchrl_agents.py  TorchRL's TD3Loss / DDPGLoss / SACLoss, Adam, SoftUpdate (the reference)
    replay.py          the replay buffer (G batches per call, faulted episodes withdrawn)
"""
