"""`gripper-twin benchmark`: the paper's grid as separate processes, resumable.

Each run lives in OUT/<algo>-<task>-seed<seed>/ and is started as its own `gripper-twin train
--resume` process (J at a time, one torch thread each by default), so a killed grid picks up where
it stopped: finished runs (summary.json present) are skipped, unfinished ones resume from their
last checkpoint. With `executor="ray"` the jobs are Ray tasks instead (training.grid.ray_executor).
Afterwards the grid's table and figures (training.reports.grid.write_report).
"""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tqdm import tqdm

from training.grid.ray_executor import RayJob, RayOptions, run_on_ray
from training.grid.spec import JOB_FILE, GridSpec, is_finished, job_args, job_name, job_text, run_name
from training.io import atomic_write_text
from training.reports.grid import write_report
from twin.machine import available_cores

log = logging.getLogger(__name__)


def _command(spec: GridSpec, algo: str, task: str, seeds: tuple[int, ...], out: Path, threads: int) -> list[str]:
    """One job: a single-seed run in out/<run>, or a lockstep group writing out/<run> per seed; its
    settings written into its (first) run's folder as JOB_FILE, which its `train --config` reads."""
    first = out / run_name(algo, task, seeds[0])
    job_file = first / JOB_FILE
    atomic_write_text(job_file, job_text(spec, algo, task, seeds, threads))
    return [sys.executable, "-m", "training.cli", "train", *job_args(spec, seeds),
            "--run-dir", str(first if len(seeds) == 1 else out), "--config", str(job_file)]


def run_grid(spec: GridSpec, out: Path, jobs: int | None = None, report_only: bool = False,
             executor: str = "local", ray_options: Any = None) -> int:
    """Run the grid's unfinished runs (`executor` "local": J processes here; "ray": Ray tasks, see
    training.grid.ray_executor), then write its table and figures (training.reports.grid)."""
    if executor not in ("local", "ray"):
        raise ValueError(f"unknown --executor {executor!r}; valid: local, ray")
    out = Path(out)
    if report_only and not any((out / run_name(a, t, s) / "summary.json").exists() for a, t, s in spec.runs()):
        raise ValueError(f"--report-only: {out} holds no finished run of this grid (no "
                         f"{run_name(*spec.runs()[0])}/summary.json or the like): check --out and --algos/--tasks/--seeds")
    out.mkdir(parents=True, exist_ok=True)
    todo = [(a, t, s) for a, t, s in spec.runs() if not is_finished(out / run_name(a, t, s), spec.steps)]
    if executor == "ray" and not report_only and todo:
        return _run_grid_ray(spec, out, todo, ray_options)
    cores = available_cores()
    jobs = max(1, jobs or cores)
    threads = max(1, cores // jobs)
    failed: list[str] = []
    if not report_only and todo:
        queue = spec.jobs_of(todo)
        grouped = f", in {len(queue)} jobs of up to {spec.seeds_per_job} seeds" if spec.seeds_per_job > 1 else ""
        print(f"benchmark: {len(spec.runs())} runs, {len(spec.runs()) - len(todo)} finished, {len(todo)} to run "
              f"({jobs} at a time{grouped}); logs in {out}/<run>/train.log", file=sys.stderr)
        running: list[tuple[str, subprocess.Popen, object]] = []

        with _sigterm_exits():
            try:
                with tqdm(total=len(queue), unit="job", desc="benchmark") as bar:
                    _drive(queue, running, failed, bar, spec, out, jobs, threads)
            finally:
                # Stopped (Ctrl-C, SIGTERM): stop the runs too; each resumes from its last checkpoint.
                for name, proc, logf in running:
                    if proc.poll() is None:
                        proc.terminate()
                        try:
                            proc.wait(timeout=30)
                        except subprocess.TimeoutExpired:
                            proc.kill()
                    logf.close()
    return _report_and_exit_code(spec, out, failed)


@contextmanager
def _sigterm_exits() -> Iterator[None]:
    """SIGTERM raises SystemExit inside the block, so the `finally` clauses that stop the runs
    run; outside the main thread (a driver run from a thread) the handler is left as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _stop(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _report_and_exit_code(spec: GridSpec, out: Path, failed: list[str]) -> int:
    write_report(spec, out)
    if failed:
        print(f"benchmark: {len(failed)} run(s) failed: {', '.join(failed)}; rerun the same command to resume them",
              file=sys.stderr)
        return 1
    return 0


def _run_grid_ray(spec: GridSpec, out: Path, todo: list[tuple[str, str, int]], opts: Any) -> int:
    opts = opts or RayOptions()
    threads = max(1, opts.cpus_per_run - 1)
    jobs = []
    for a, t, seeds in spec.jobs_of(todo):
        names = [run_name(a, t, s) for s in seeds]
        jobs.append(RayJob(job_name(a, t, seeds), job_args(spec, seeds), {n: out / n for n in names},
                           job_text(spec, a, t, seeds, threads)))
    grouped = f", {len(jobs)} jobs of up to {spec.seeds_per_job} seeds" if spec.seeds_per_job > 1 else ""
    print(f"benchmark: {len(spec.runs())} runs, {len(spec.runs()) - len(todo)} finished, {len(todo)} to run as "
          f"Ray tasks ({opts.cpus_per_run} CPUs each{grouped}) on {opts.address or 'a local Ray instance'}",
          file=sys.stderr)

    with _sigterm_exits(), tqdm(total=len(jobs), unit="job", desc="benchmark (ray)") as bar:
        stats = run_on_ray(jobs, opts, bar)
    if stats.restarts:
        print("benchmark: resumed after a dead worker: "
              + ", ".join(f"{k} ({v}x)" for k, v in sorted(stats.restarts.items())), file=sys.stderr)
    return _report_and_exit_code(spec, out, stats.failed)


def _drive(queue: list, running: list, failed: list[str], bar: Any, spec: "GridSpec", out: Path,
           jobs: int, threads: int) -> None:
    """Keep `jobs` runs going until the queue is empty; `running` is updated in place."""
    while queue or running:
        while queue and len(running) < jobs:
            a, t, seeds = queue.pop(0)
            run_dir = out / run_name(a, t, seeds[0])  # a group's log goes with its first seed's run
            run_dir.mkdir(parents=True, exist_ok=True)
            logf = open(run_dir / "train.log", "a")
            proc = subprocess.Popen(_command(spec, a, t, seeds, out, threads), stdout=logf,
                                    stderr=subprocess.STDOUT, cwd=Path.cwd())
            running.append((job_name(a, t, seeds), proc, logf))
        time.sleep(1.0)
        still = []
        for name, proc, logf in running:
            if proc.poll() is None:
                still.append((name, proc, logf))
                continue
            logf.close()
            if proc.returncode != 0:
                failed.append(name)
                log.error("job %s failed (exit %d); see %s", name, proc.returncode, logf.name)
            bar.update(1)
            bar.set_postfix(failed=len(failed))
        running[:] = still


__all__ = ["run_grid"]
