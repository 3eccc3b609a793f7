"""The run: one seed's or K seeds' training, from set-up to final test, on the twin or the rig.

    loop.py         Trainer: a run's set-up, env, learner seed, buffer, logs, evaluations; RunHooks
    folder.py       RunFolder: a run's files, lock, resume checks, checkpoint and summary written
    state.py        RunState: counters, recent episodes, best policy, commits, and what advances them
    lockstep.py     the training loop (`run_loop`, after `catch_up`) for one Trainer (`train`) or K (`run_seeds`)
    episodes.py     episodes without learning (evaluations, tests, `evaluate`) as free functions
    summary.py      a run's summary.json
    vector_env.py   the lanes' envs as one step_async / step_wait vector env
    env_worker.py   the env in a worker process, stepping beside the updates
    env_factory.py  which env a run trains on (twin.make_env with the run's backend and overlays)
    checkpoint.py   atomic, checksummed checkpoints with a fallback to the previous one
    curves.py       a run's logs read back, and its learning-curve figure
    evaluate.py     `gripper-twin evaluate`: a trained policy on any backend
"""
