"""`gripper-twin benchmark --executor ray`: the grid's runs as Ray tasks on a cluster.

Each job is one Ray task: one run (algorithm, task, seed), or with `--seeds-per-job K` up to K
seeds of one cell trained in lockstep by one `train --seeds` process (training.run.lockstep). It asks
for `cpus_per_run` CPUs (a group needs no more: one update thread and one env worker whatever
K) and `memory_per_run_gb` of memory per seed. The task is a streaming generator (Ray's remote
generators): it unpacks what the driver holds of its runs into a folder of its own on whatever
node Ray picked, starts the same `gripper-twin train --resume` process the local executor starts,
and yields a snapshot of a run's files whenever it has written a new checkpoint (at most every
`sync_every_s`) and of every run once at the end. The driver writes each snapshot into
`--out/<run>/`, so the outputs land on the driver whether or not the nodes share a filesystem: the
checkpoints are shipped back through Ray's object store, no shared disk is needed.

- A finished run (summary.json in `--out`) is not submitted at all.
- A worker that dies (killed, out of memory, its node lost) fails its task; the driver submits
  the job again with the last snapshots it holds, and Ray places it on any worker with room: each
  run resumes from its checkpoint (a group's seeds may then stand at different steps; the lockstep
  loop resumes them so). The training loop truncates the logs to the checkpoint's rows
  on resume, so the episodes after the checkpoint are re-run, never logged twice. At most
  `max_restarts` such restarts per job; a job that exits with an error is not retried (it would
  fail again) and is reported as failed.
- A stopped driver (Ctrl-C, SIGTERM) cancels its tasks (`ray.cancel(force=True)`); the training
  process dies with its Ray worker. Ray does both by itself as well (a dead driver's tasks are
  stopped, a dead worker's child processes killed: its defaults); the cancel and PR_SET_PDEATHSIG
  (Linux) make it explicit. Rerunning the command resumes.

The snapshot's order makes a driver crash harmless: logs first, the checkpoint last, and the
training loop drops log rows past the checkpoint it resumes from.

Ray is optional (`pip install -e ".[ray]"`) and imported only here, only when asked for.
Every node needs the project installed at the same version as the driver (the task reports its
host and version; a mismatch is logged).
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from training.grid.spec import JOB_FILE
from training.io import atomic_write_bytes

log = logging.getLogger(__name__)

# What a snapshot carries back, in the order the driver writes it: logs before the checkpoint.
LOG_FILES = ("config.json", "train.csv", "eval.csv", "faults.csv", "train.log")
FINAL_FILES = ("final_test.csv", "summary.json", "learning_curves.png")
CHECKPOINT_FILE = "checkpoint.pt"
POLL_S = 1.0


@dataclass(frozen=True)
class RayOptions:
    """How the grid runs on Ray. `address`: None starts a local Ray instance; "auto" or
    HOST:PORT joins a running cluster (`ray start --head` on the head node)."""

    address: str | None = None
    cpus_per_run: int = 2  # the env worker and the updates (training.run.loop: the env beside the updates); per job
    memory_per_run_gb: float = 2.0  # per seed: a 60,000-step run peaks near 1 GiB (buffer, torch, MuJoCo)
    sync_every_s: float = 60.0  # ship a new checkpoint back at most this often (14-15 MB at the end of a 60,000-step run)
    max_restarts: int = 3  # per run, after a worker died

    def check(self) -> None:
        if self.cpus_per_run < 1:
            raise ValueError(f"--cpus-per-run must be >= 1, got {self.cpus_per_run}")
        if self.memory_per_run_gb <= 0:
            raise ValueError(f"--memory-per-run-gb must be > 0, got {self.memory_per_run_gb}")
        if self.sync_every_s < 0:
            raise ValueError(f"--sync-every-s must be >= 0, got {self.sync_every_s}")


@dataclass
class RayGridStats:
    """What the driver did, by job (a run, or a group of seeds): submitted, restarts after dead
    workers, finished, failed, and the hosts each ran on."""

    submitted: list[str] = field(default_factory=list)
    restarts: dict[str, int] = field(default_factory=dict)
    finished: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    hosts: dict[str, list[str]] = field(default_factory=dict)  # job -> the hosts it ran on, in order


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise SystemExit(
            "gripper-twin benchmark --executor ray: Ray is not installed; install the extra with "
            "`pip install -e \".[ray]\"` (on the driver and on every node), or use --executor local"
        ) from None
    return ray


def read_snapshot(run_dir: Path, final: bool = False) -> dict[str, bytes]:
    """The files of a run folder that a resume needs (and, when `final`, its results).

    The checkpoint is read before the logs: the logs only grow, so they hold at least every row the
    checkpoint counts (the loop drops the rows past it on resume)."""
    run_dir = Path(run_dir)
    files: dict[str, bytes] = {}
    ckpt = run_dir / CHECKPOINT_FILE
    checkpoint = ckpt.read_bytes() if ckpt.exists() else None
    for name in LOG_FILES + (FINAL_FILES if final else ()):
        path = run_dir / name
        if path.exists():
            files[name] = path.read_bytes()
    if checkpoint is not None:
        files[CHECKPOINT_FILE] = checkpoint
    return files


def write_snapshot(run_dir: Path, files: dict[str, bytes]) -> None:
    """Write a snapshot into the driver's run folder: each file atomically, the logs first and the
    checkpoint last (the one it replaces is kept as checkpoint.prev.pt, as training.run.checkpoint does)."""
    from training.run import checkpoint as ckpt

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        if name != CHECKPOINT_FILE:
            atomic_write_bytes(run_dir / name, data)
    if CHECKPOINT_FILE in files:
        current = run_dir / ckpt.CHECKPOINT_NAME
        staged = run_dir / f".{ckpt.CHECKPOINT_NAME}.staged"
        atomic_write_bytes(staged, files[CHECKPOINT_FILE])
        if current.exists():
            os.replace(current, run_dir / ckpt.PREVIOUS_NAME)
        os.replace(staged, current)


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """The training process gets SIGTERM when the Ray worker that started it dies (Linux)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def remote_run(job: str, argv: list[str], files: dict[str, dict[str, bytes]], settings: str,
               sync_every_s: float) -> Iterator[dict[str, Any]]:
    """The body of a job's Ray task (a generator): train in a private folder, yield snapshots.

    `files` maps each run's name to what the driver holds of it; `settings` is the job's settings
    file (training.grid.spec.job_text), written into the work folder for its `--config`. One run trains in
    `<work>/<run>` (`--run-dir` the run); a group's `train --seeds` writes `<work>/<run>` per seed
    (`--run-dir` the work folder), its log going with the first seed's run, as with the local
    executor. Yields {"kind": "started", "host", "pid", "version"}, then {"kind": "progress",
    "files": {run: snapshot}} per shipped checkpoint, then {"kind": "done", "files", "returncode"}."""
    mine = _project_version()
    work = Path(tempfile.mkdtemp(prefix=f"gripper-twin-{job}-"))
    run_dirs = {name: work / name for name in files}
    for name, snap in files.items():
        write_snapshot(run_dirs[name], snap)
    first = run_dirs[next(iter(files))]
    group = len(files) > 1  # a `train --seeds` job (training.grid.spec.job_args)
    (work / JOB_FILE).write_text(settings)
    cmd = [sys.executable, "-m", "training.cli", "train", *argv, "--run-dir", str(work if group else first),
           "--config", str(work / JOB_FILE)]
    yield {"kind": "started", "host": socket.gethostname(), "pid": os.getpid(), "version": mine}
    with open(first / "train.log", "ab") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT,
                                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        try:
            shipped = {name: _mtime(d / CHECKPOINT_FILE) for name, d in run_dirs.items()}
            last_ship = 0.0
            while proc.poll() is None:
                time.sleep(POLL_S)
                if time.monotonic() - last_ship < sync_every_s:
                    continue
                new = {name: stamp for name, d in run_dirs.items()
                       if (stamp := _mtime(d / CHECKPOINT_FILE)) != shipped[name]}
                if new:
                    shipped.update(new)
                    last_ship = time.monotonic()
                    yield {"kind": "progress", "files": {name: read_snapshot(run_dirs[name]) for name in new}}
        finally:
            if proc.poll() is None:  # the task was cancelled: stop the run (it resumes from a checkpoint)
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
    yield {"kind": "done", "files": {name: read_snapshot(d, final=True) for name, d in run_dirs.items()},
           "returncode": proc.returncode}
    import shutil

    shutil.rmtree(work, ignore_errors=True)


def _project_version() -> str:
    from training.versions import package_versions

    return package_versions()["gripper-twin"]


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime_ns
    except FileNotFoundError:
        return 0.0


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A clear error for a HOST:PORT that is malformed or where nothing listens."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"--address must be auto or HOST:PORT (the head's `ray start --head --port`), got {address!r}")
    if not 1 <= int(port) <= 65535:
        raise ValueError(f"--address {address}: a port is 1..65535, got {port}; give the port `ray start --head "
                         "--port` printed")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ValueError(f"no Ray cluster answers at --address {address} ({exc.strerror or exc}); start it with "
                         f"`ray start --head --port {port}` on {host}, or leave --address out to start a local "
                         "instance") from None


def connect(ray: Any, opts: RayOptions) -> bool:
    """Join the cluster at `opts.address`, or start a local instance; True when this call started it."""
    if ray.is_initialized():
        return False
    if opts.address:
        if opts.address != "auto":
            check_reachable(opts.address)  # ray.init would retry an unreachable address for minutes
        try:
            ray.init(address=opts.address, log_to_driver=False)
        except ConnectionError as exc:
            raise ValueError(f"no Ray cluster at --address {opts.address} ({exc}); start one with "
                             "`ray start --head`, or leave --address out to start a local instance") from None
        return False
    # A local instance for this driver only: no dashboard, no usage report. Ray 2.60 binds its
    # gRPC servers to every interface whatever node IP it is given (`ss -ltnp` shows *:PORT for the
    # GCS and the raylet, also with --node-ip-address=127.0.0.1); Ray's token authentication,
    # on by default, is what keeps other hosts out. README: "Ray cluster".
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1")
    return True


@dataclass(frozen=True)
class RayJob:
    """One Ray task: `train` arguments (less --run-dir and --config: JOB_FILE in the task's work
    folder), the driver-side folder of each run it trains, by run name (more than one: a
    `train --seeds` group, see `remote_run`), and the job's settings file (training.grid.spec.job_text)."""

    name: str
    argv: list[str]
    run_dirs: dict[str, Path]
    settings: str = "{}\n"


def run_on_ray(jobs: list[RayJob], opts: RayOptions, bar: Any = None) -> RayGridStats:
    """Run `jobs` as Ray tasks until each has finished, failed, or used up its restarts. Blocks;
    Ctrl-C / SIGTERM cancel the tasks. Stats count jobs (a group's runs finish or fail together)."""
    opts.check()
    ray = import_ray()
    started_here = connect(ray, opts)
    stats = RayGridStats()
    driver_version = _project_version()
    active: dict[Any, RayJob] = {}
    task = ray.remote(remote_run)

    def submit(job: RayJob) -> None:
        files = {name: read_snapshot(d) for name, d in job.run_dirs.items()}
        _, memory = job_needs(job, opts)  # the request check_feasible held against the nodes
        gen = task.options(
            num_cpus=opts.cpus_per_run, memory=int(memory), max_retries=0,
        ).remote(job.name, job.argv, files, job.settings, opts.sync_every_s)
        active[gen] = job
        stats.submitted.append(job.name)

    try:
        check_feasible(ray.nodes(), jobs, opts)
        for job in jobs:
            submit(job)
        while active:
            ready, _ = ray.wait(list(active), num_returns=1, timeout=POLL_S)
            for gen in ready:
                job = active[gen]
                name = job.name
                try:
                    item = ray.get(next(gen))
                except StopIteration:
                    del active[gen]
                    continue
                except ray.exceptions.RayTaskError as exc:  # raised inside the task: it would again
                    del active[gen]
                    log.error("job %s failed inside its Ray task (%s); is gripper-twin installed on every node, "
                              "at the driver's version?", name, str(exc).strip().splitlines()[-1][:300])
                    stats.failed.append(name)
                    _tick(bar, stats)
                    continue
                except ray.exceptions.RayError as exc:  # the worker or its node died: resume elsewhere
                    del active[gen]
                    n = stats.restarts.get(name, 0) + 1
                    if n > opts.max_restarts:
                        log.error("job %s: its worker died %d times (%s); giving up, rerun to resume", name, n,
                                  type(exc).__name__)
                        stats.failed.append(name)
                        _tick(bar, stats)
                        continue
                    stats.restarts[name] = n
                    log.warning("job %s: its worker died (%s); resuming from its last checkpoint on another "
                                "worker (restart %d of at most %d)", name, type(exc).__name__, n, opts.max_restarts)
                    submit(job)
                    continue
                kind = item["kind"]
                if kind == "started":
                    stats.hosts.setdefault(name, []).append(item["host"])
                    if item["version"] != driver_version:
                        log.warning("job %s on %s: gripper-twin %s there, %s on the driver", name, item["host"],
                                    item["version"], driver_version)
                elif kind in ("progress", "done"):
                    for run, files in item["files"].items():
                        write_snapshot(job.run_dirs[run], files)
                if kind == "done":
                    (stats.finished if item["returncode"] == 0 else stats.failed).append(name)
                    if item["returncode"] != 0:
                        log.error("job %s failed (exit %d) on %s; see %s", name, item["returncode"],
                                  stats.hosts.get(name, ["?"])[-1], next(iter(job.run_dirs.values())) / "train.log")
                    _tick(bar, stats)
    finally:
        for gen in list(active):  # a stopped driver stops its tasks; each run resumes on the next call
            try:
                ray.cancel(gen, force=True)
            except Exception:  # noqa: BLE001 - a task that ended meanwhile
                pass
        if started_here:
            ray.shutdown()
    return stats


def job_needs(job: RayJob, opts: RayOptions) -> tuple[float, float]:
    """(CPUs, bytes of memory) a job asks Ray for: `cpus_per_run`, and `memory_per_run_gb` per seed."""
    return float(opts.cpus_per_run), float(opts.memory_per_run_gb * len(job.run_dirs) * 2**30)


def check_feasible(nodes: list[dict[str, Any]], jobs: list[RayJob], opts: RayOptions) -> None:
    """A ValueError naming the resource when no live node of the cluster could ever hold a job (Ray
    would keep such a task pending for ever, the grid showing 0 jobs done without a word)."""
    alive = [n.get("Resources", {}) for n in nodes if n.get("Alive")]
    for job in jobs:
        cpus, memory = job_needs(job, opts)
        if any(r.get("CPU", 0) >= cpus and r.get("memory", 0) >= memory for r in alive):
            continue
        most_cpus = max((r.get("CPU", 0) for r in alive), default=0)
        most_gb = max((r.get("memory", 0) for r in alive), default=0) / 2**30
        short = []
        if most_cpus < cpus:
            short.append(f"{cpus:g} CPUs (--cpus-per-run; the largest node has {most_cpus:g})")
        if most_gb * 2**30 < memory:
            short.append(f"{memory / 2**30:.1f} GB of memory (--memory-per-run-gb x {len(job.run_dirs)} seeds; "
                         f"the largest node has {most_gb:.1f} GB)")
        if not short:
            short.append(f"{cpus:g} CPUs and {memory / 2**30:.1f} GB on one node (no node has both)")
        raise ValueError(f"no node of the Ray cluster can hold job {job.name}: it needs {' and '.join(short)}; "
                         "lower the request (or --seeds-per-job), or add a larger node")


def _tick(bar: Any, stats: RayGridStats) -> None:
    if bar is not None:
        bar.update(1)
        bar.set_postfix(failed=len(stats.failed), restarts=sum(stats.restarts.values()))


__all__ = ["RayOptions", "RayGridStats", "RayJob", "run_on_ray", "read_snapshot", "write_snapshot"]
