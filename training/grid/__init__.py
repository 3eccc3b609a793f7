"""The grid of runs (algorithms x tasks x seeds), run locally or on Ray; its report is training.reports'.

    spec.py          GridSpec: the runs, their jobs (seeds per job), a job's `train` arguments
    local.py         `gripper-twin benchmark`: the jobs as processes here (or on Ray), then the report
    ray_executor.py  the jobs as Ray tasks on a cluster, checkpoints shipped back
"""
