"""The grid on Ray (training.grid.ray_executor): snapshots shipped back, a dead worker's run resumed.

The cluster test starts a real two-node Ray cluster on this machine (a head and one more node,
one CPU each: ray.cluster_utils.Cluster, Ray's own multi-node test harness) and needs the `ray`
extra; without it that test is skipped and says so.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import tempfile
import threading
import time
from pathlib import Path

import pytest

from training.io import read_csv
from training.grid.local import run_grid
from training.grid.spec import GridSpec
from training.grid.ray_executor import RayOptions, read_snapshot, write_snapshot


def test_snapshot_round_trip_keeps_the_previous_checkpoint(tmp_path: Path) -> None:
    src, dst = tmp_path / "worker" / "run", tmp_path / "driver" / "run"
    src.mkdir(parents=True)
    (src / "train.csv").write_text("episode\n1\n")
    (src / "checkpoint.pt").write_bytes(b"first")
    (src / "summary.json").write_text("{}")
    snap = read_snapshot(src)
    assert set(snap) == {"train.csv", "checkpoint.pt"}  # results only in the final snapshot
    assert list(snap)[-1] == "checkpoint.pt"  # written last: logs never lag the checkpoint
    write_snapshot(dst, snap)
    (src / "checkpoint.pt").write_bytes(b"second")
    write_snapshot(dst, read_snapshot(src, final=True))
    assert (dst / "checkpoint.pt").read_bytes() == b"second"
    assert (dst / "checkpoint.prev.pt").read_bytes() == b"first"
    assert (dst / "summary.json").read_text() == "{}"
    assert not [p for p in dst.iterdir() if p.name.endswith((".tmp", ".staged"))]


def test_ray_options_are_checked() -> None:
    with pytest.raises(ValueError, match="--cpus-per-run"):
        RayOptions(cpus_per_run=0).check()
    with pytest.raises(ValueError, match="--sync-every-s"):
        RayOptions(sync_every_s=-1).check()
    with pytest.raises(ValueError, match="valid: local, ray"):
        run_grid(GridSpec.parse("td3", "90", "1"), Path("/nonexistent-never-made"), executor="dask")


def _training_pids(root: Path, name: str) -> list[int]:
    """The training processes of run `name` whose --run-dir lies under `root`: that run's own, or
    the lockstep group's whose --run-dir holds it."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                argv = (proc / "cmdline").read_bytes().decode().split("\0")
            except OSError:
                continue
            if "training.cli" in argv and "train" in argv and "--run-dir" in argv:
                run_dir = Path(argv[argv.index("--run-dir") + 1])
                if (run_dir.name == name or (run_dir / name).is_dir()) and run_dir.is_relative_to(root):
                    pids.append(int(proc.name))
    return pids


def _ray_worker_parent(pid: int) -> int:
    """The parent of `pid`, checked to be a Ray worker (never anything else is killed)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    parent = int(stat.rsplit(")", 1)[1].split()[1])
    cmdline = Path(f"/proc/{parent}/cmdline").read_bytes()
    assert parent > 1 and (b"ray::" in cmdline or b"default_worker" in cmdline), cmdline[:200]
    return parent


@pytest.mark.heavy
def test_grid_on_a_two_node_ray_cluster_survives_a_killed_worker(tmp_path: Path, caplog) -> None:
    """Three seeds as two Ray tasks (`--seeds-per-job 2`): seeds 1 and 2 in lockstep on one node,
    seed 3 alone on the other. The group's worker is killed once seed 1 has shipped a checkpoint:
    the group resumes elsewhere, and no run loses or repeats an episode."""
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")
    from ray.cluster_utils import Cluster

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    settings = tmp_path / "small.toml"
    settings.write_text("exploration_steps = 50\nfinal_test_steps = 50\npaper_test_steps = 50\nhidden_sizes = [32, 32]\n"
                        "checkpoint_every_episodes = 1\neval_every_episodes = 4\n")
    steps = 1000  # 20 episodes: long enough to be killed mid-run
    spec = GridSpec.parse("td3", "90", "1,2,3", steps=steps, config=settings, seeds_per_job=2)
    out = tmp_path / "grid"
    opts = RayOptions(address=cluster.address, cpus_per_run=1, memory_per_run_gb=0.5, sync_every_s=0.0)
    seen: dict[str, int] = {}
    caplog.set_level(logging.WARNING, logger="training.grid.ray_executor")

    def kill_seed_1_mid_run() -> None:
        """Once seed 1 has shipped a checkpoint back, kill the Ray worker that runs it (and seed 2)."""
        victim = out / "td3-90-seed1"
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            pids = _training_pids(Path(tempfile.gettempdir()), "td3-90-seed1")  # the worker's copy
            if (victim / "checkpoint.pt").exists() and pids:
                seen["episodes_before"] = len(read_csv(victim / "train.csv"))
                os.kill(_ray_worker_parent(pids[0]), signal.SIGKILL)  # the Ray worker; its training process dies with it
                return
            time.sleep(0.2)

    killer = threading.Thread(target=kill_seed_1_mid_run, daemon=True)
    killer.start()
    try:
        rc = run_grid(spec, out, executor="ray", ray_options=opts)
    finally:
        import ray

        if ray.is_initialized():
            ray.shutdown()
        cluster.shutdown()
    killer.join(timeout=5)
    assert "episodes_before" in seen, "seed 1 was never seen running with a checkpoint shipped back"
    episodes_before = seen["episodes_before"]
    assert rc == 0
    assert any("td3-90-seeds1-2: its worker died" in r.getMessage() for r in caplog.records)
    assert 0 < episodes_before < steps // 50
    for seed in (1, 2, 3):
        run = out / f"td3-90-seed{seed}"
        summary = (run / "summary.json").read_text()
        assert f'"total_steps": {steps}' in summary
        rows = read_csv(run / "train.csv")
        # no episode lost, none logged twice: 1, 2, ..., N and the steps add up
        assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))
        assert sum(int(r["length"]) for r in rows) == steps
        assert (run / "final_test.csv").exists() and (run / "learning_curves.png").exists()
    for seed, group in ((1, [1, 2]), (2, [1, 2]), (3, [3])):  # trained together as the jobs say
        assert json.loads((out / f"td3-90-seed{seed}" / "summary.json").read_text())["this_session"][
            "seeds_in_lockstep"] == group
    assert [p for run in ("td3-90-seed1", "td3-90-seed2", "td3-90-seed3")
            for p in _training_pids(Path(tempfile.gettempdir()), run)] == []  # nothing left running
    assert (out / "success_table.md").exists()
    # every run finished: a second call submits nothing (it would need the cluster, which is gone)
    assert run_grid(spec, out, executor="ray", ray_options=opts) == 0


@pytest.mark.heavy
def test_sigterm_to_a_ray_driver_stops_its_runs(tmp_path: Path) -> None:
    """`benchmark --executor ray` with no address: a local Ray instance; SIGTERM to the driver
    cancels its tasks, so no training process outlives it, and the shipped checkpoint stays."""
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")
    import subprocess
    import sys

    out = tmp_path / "grid"
    settings = tmp_path / "small.toml"
    settings.write_text("exploration_steps = 50\nhidden_sizes = [32, 32]\ncheckpoint_every_episodes = 1\n")
    driver = subprocess.Popen(
        [sys.executable, "-m", "training.cli", "benchmark", "--executor", "ray", "--cpus-per-run", "1",
         "--memory-per-run-gb", "0.5", "--sync-every-s", "0", "--algos", "td3", "--tasks", "90", "--seeds", "3",
         "--steps", "100000", "--config", str(settings), "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"},
    )
    tmp = Path(tempfile.gettempdir())
    try:
        deadline = time.monotonic() + 180
        while not (out / "td3-90-seed3" / "checkpoint.pt").exists() and time.monotonic() < deadline:
            assert driver.poll() is None, "the driver exited before its run shipped a checkpoint"
            time.sleep(0.2)
        assert _training_pids(tmp, "td3-90-seed3"), "no training process seen on the Ray worker"
        driver.send_signal(signal.SIGTERM)
        driver.wait(timeout=120)
        deadline = time.monotonic() + 30
        while _training_pids(tmp, "td3-90-seed3") and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _training_pids(tmp, "td3-90-seed3") == []
        assert (out / "td3-90-seed3" / "checkpoint.pt").stat().st_size > 0  # what a rerun resumes from
    finally:
        driver.kill()
        for pid in _training_pids(tmp, "td3-90-seed3"):
            os.kill(pid, signal.SIGKILL)


def test_an_address_where_no_cluster_listens_is_one_clear_line(tmp_path: Path, capsys) -> None:
    import socket

    from training.cli import main

    with socket.socket() as s:  # a free port: nothing listens there once it is closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = ["benchmark", "--executor", "ray", "--algos", "td3", "--tasks", "90", "--seeds", "1", "--out", str(tmp_path)]
    assert main([*argv, "--address", f"127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert f"no Ray cluster answers at --address 127.0.0.1:{port}" in err and "ray start --head" in err
    assert main([*argv, "--address", "nohost"]) == 2
    assert "must be auto or HOST:PORT" in capsys.readouterr().err
    assert main(["benchmark", "--address", "auto", "--out", str(tmp_path)]) == 2  # --address without ray
    assert "add --executor ray" in capsys.readouterr().err


def test_a_job_no_node_can_hold_is_an_error_naming_the_resource(tmp_path: Path) -> None:
    from training.grid.ray_executor import RayJob, check_feasible

    nodes = [{"Alive": True, "Resources": {"CPU": 2.0, "memory": 8 * 2**30}},
             {"Alive": False, "Resources": {"CPU": 64.0, "memory": 512 * 2**30}}]  # a dead node holds nothing
    job = RayJob("td3-90-seeds10-11", [], {"td3-90-seed10": tmp_path / "a", "td3-90-seed11": tmp_path / "b"})
    check_feasible(nodes, [job], RayOptions(cpus_per_run=2, memory_per_run_gb=2.0))  # fits: no error
    with pytest.raises(ValueError, match=r"needs 64 CPUs \(--cpus-per-run; the largest node has 2\)"):
        check_feasible(nodes, [job], RayOptions(cpus_per_run=64))
    with pytest.raises(ValueError, match=r"needs 10.0 GB of memory \(--memory-per-run-gb x 2 seeds; the largest node has 8.0 GB\)"):
        check_feasible(nodes, [job], RayOptions(memory_per_run_gb=5.0))
    split = [{"Alive": True, "Resources": {"CPU": 8.0, "memory": 1 * 2**30}},
             {"Alive": True, "Resources": {"CPU": 1.0, "memory": 64 * 2**30}}]
    with pytest.raises(ValueError, match="no node has both"):
        check_feasible(split, [job], RayOptions(cpus_per_run=4, memory_per_run_gb=4.0))


@pytest.mark.heavy
def test_a_grid_asking_more_than_the_cluster_has_stops_at_submit(tmp_path: Path, capsys) -> None:
    from training.cli import main

    code = main(["benchmark", "--executor", "ray", "--cpus-per-run", "64", "--algos", "td3", "--tasks", "90",
                 "--seeds", "1", "--steps", "10", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "no node of the Ray cluster can hold job" in err and "64 CPUs" in err
