"""The run: one seed's or K seeds' training, from set-up to final test, on the twin or the rig.

    loop.py         Trainer: a run's set-up, resume checks, evaluations, checkpoints
    lockstep.py     the training loop that drives one Trainer (`train`) or K in lockstep (`run_seeds`)
    episodes.py     episodes without learning (evaluations, tests, `evaluate`) as free functions
    summary.py      a run's summary.json
    vector_env.py   the lanes' envs as one step_async / step_wait vector env
    env_worker.py   the env in a worker process, stepping beside the updates
    env_factory.py  which env a run trains on (twin.make_env with the run's backend and overlays)
    checkpoint.py   atomic, checksummed checkpoints with a fallback to the previous one
    curves.py       a run's logs read back, and its learning-curve figure
    evaluate.py     `gripper-twin evaluate`: a trained policy on any backend
"""
