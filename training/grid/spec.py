"""The grid of runs: which runs (algorithms x tasks x seeds), how they are grouped into jobs, and
the `gripper-twin train` arguments of a job; the same for both executors (training.grid.local,
training.grid.ray_executor).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from training.algorithms.learners import is_builtin, load_learner_class
from training.config import check_profile_against_file, load_overrides, profile_values, read_settings
from twin.tasks import TASKS


@dataclass(frozen=True)
class GridSpec:
    algos: tuple[str, ...]
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int | None = None
    backend: str = "sim"
    config: Path | None = None
    seeds_per_job: int = 1  # >1: a job trains up to this many seeds of a cell in lockstep (train --seeds)
    profile: str | None = None  # training.config.PROFILES; None: the runs' own (standard, or a --config's)
    monitor_args: tuple[str, ...] = ()  # `train`'s --logger / --notify flags for every job (training/monitor)

    @classmethod
    def parse(cls, algos: str, tasks: str, seeds: str, steps: int | None = None, backend: str = "sim",
              config: Path | None = None, seeds_per_job: int = 1, profile: str | None = None,
              monitor_args: tuple[str, ...] = ()) -> "GridSpec":
        a = tuple(x.strip() for x in algos.split(",") if x.strip())
        t = tuple(x.strip() for x in tasks.split(",") if x.strip())
        for x in a:
            if not is_builtin(x):
                load_learner_class(x)  # a ValueError naming the valid learners
        bad = [x for x in t if x not in TASKS]
        if bad:
            raise ValueError(f"unknown task(s) {', '.join(bad)} in --tasks; valid: {', '.join(TASKS)}")
        parts = [x.strip() for x in seeds.split(",")]
        try:
            s = tuple(int(x) for x in parts)
        except ValueError:
            raise ValueError(f"--seeds takes comma-separated integers with none left empty, e.g. 10,11,12; "
                             f"got {seeds!r}") from None
        if len(set(s)) != len(s):
            twice = sorted({x for x in s if s.count(x) > 1})
            raise ValueError(f"--seeds names seed {', '.join(map(str, twice))} more than once ({seeds!r}): a run "
                             "counted twice is not two seeds; name each seed once")
        if not (a and t and s):
            raise ValueError("--algos, --tasks and --seeds must each name at least one value")
        if steps is not None and steps < 1:
            raise ValueError(f"--steps must be >= 1, got {steps}")
        if seeds_per_job < 1:
            raise ValueError(f"--seeds-per-job must be >= 1, got {seeds_per_job}")
        if backend != "sim":
            raise ValueError("the grid runs in sim only (one rig cannot run parallel jobs); "
                             "train on the rig with `gripper-twin train --backend real`")
        if profile is not None:
            profile_values(profile, a[0])  # a ValueError naming the valid profiles
            for algo in a:  # before any job starts: each job's file holds both (job_settings)
                check_profile_against_file(profile, algo, load_overrides(config), config)
        return cls(a, t, s, steps, backend, config, seeds_per_job, profile, tuple(monitor_args))

    def runs(self) -> list[tuple[str, str, int]]:
        return [(a, t, s) for a in self.algos for t in self.tasks for s in self.seeds]

    def jobs_of(self, todo: list[tuple[str, str, int]]) -> list[tuple[str, str, tuple[int, ...]]]:
        """The unfinished runs as jobs: per cell, its seeds in groups of up to `seeds_per_job`."""
        cells: dict[tuple[str, str], list[int]] = {}
        for a, t, s in todo:
            cells.setdefault((a, t), []).append(s)
        k = self.seeds_per_job
        return [(a, t, tuple(seeds[i : i + k])) for (a, t), seeds in cells.items() for i in range(0, len(seeds), k)]


def run_name(algo: str, task: str, seed: int) -> str:
    return f"{algo}-{task}-seed{seed}"


def job_name(algo: str, task: str, seeds: tuple[int, ...]) -> str:
    """A job's name in logs and failure lists (both executors): its run's, or its group's."""
    return run_name(algo, task, seeds[0]) if len(seeds) == 1 else f"{algo}-{task}-seeds{'-'.join(map(str, seeds))}"


def is_finished(run_dir: Path, steps: int | None) -> bool:
    summary = run_dir / "summary.json"
    if not summary.exists():
        return False
    try:
        done = json.loads(summary.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return steps is None or int(done.get("total_steps", -1)) >= steps


# A job's settings, written by the driver and read by its `train --config`: in the folder of the
# job's (first) run, where its train.log goes too
JOB_FILE = "job.json"


def job_settings(spec: GridSpec, algo: str, task: str, seeds: tuple[int, ...], threads: int) -> dict[str, Any]:
    """The settings of one job's runs, as `gripper-twin train --config` reads them: the grid's
    --config file's, and the grid's own over them (algorithm, task, backend, threads, steps, the
    profile; the seed of a one-seed job), as train's flags go over a file. A group's seeds are its
    `--seeds` (each run's seed is its identity, and a resumed run's own config.json sits beneath
    the file)."""
    values = dict(read_settings(spec.config)) if spec.config is not None else {}
    values.update(algo=algo, task=task, backend=spec.backend, num_threads=threads)
    if len(seeds) == 1:
        values["seed"] = seeds[0]
    if spec.steps is not None:
        values["total_steps"] = spec.steps
    if spec.profile is not None:
        values["profile"] = spec.profile
    return values


def job_text(spec: GridSpec, algo: str, task: str, seeds: tuple[int, ...], threads: int) -> str:
    """The job's JOB_FILE (`job_settings` as JSON)."""
    return json.dumps(job_settings(spec, algo, task, seeds, threads), indent=2, sort_keys=True) + "\n"


def job_args(spec: GridSpec, seeds: tuple[int, ...]) -> list[str]:
    """`gripper-twin train` arguments of one job, less --run-dir and --config (its JOB_FILE, where
    the executor wrote it): resumed, and for a lockstep group its `--seeds` (writing <run-dir>/<run>
    per seed). Both executors."""
    args = ["--resume", "--no-progress"]
    if len(seeds) > 1:
        args += ["--seeds", ",".join(map(str, seeds))]
    return args + list(spec.monitor_args)


__all__ = ["GridSpec", "run_name", "job_name", "is_finished", "job_settings", "job_text", "job_args", "JOB_FILE"]
