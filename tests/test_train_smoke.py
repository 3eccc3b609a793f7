"""Smoke tests in the MuJoCo twin: each algorithm trains a few hundred steps and writes every output;
the command line; a killed-then-resumed sim run equals an uninterrupted one; grid tables."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Transform, TransformedEnv

from hardware.virtual.process import RigProcess
from training.algorithms.replay import ReplayBuffer
from training.cli import main
from training.config import TrainConfig
from training.io import read_csv
from training.grid.local import run_grid
from training.grid.spec import GridSpec
from training.reports.grid import find_runs, write_report
from training.run import checkpoint as ckpt
from training.run.env_factory import default_env_factory
from training.run.env_worker import EnvProcess
from training.run.lockstep import train
from training.io import TEST_COLUMNS
from training.run.loop import EVAL_COLUMNS, TRAIN_COLUMNS, RunHooks, Trainer
from twin.machine import available_cores

REPO = Path(__file__).resolve().parent.parent


def sim_cfg(algo: str = "td3", **kw) -> TrainConfig:
    base = dict(algo=algo, total_steps=200, exploration_steps=100, eval_every_episodes=2,
                checkpoint_every_episodes=2, final_test_steps=50, paper_test_steps=50)
    base.update(kw)
    return TrainConfig(**base)


def rows_without_wall(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_csv(path)]


@pytest.mark.parametrize("algo", ["td3", "ddpg", "sac"])
def test_each_algorithm_trains_in_sim_and_writes_every_output(tmp_path: Path, algo: str) -> None:
    run = tmp_path / algo
    assert train(Trainer(sim_cfg(algo), run, progress=False)) == 0
    for name in ("config.json", "train.csv", "eval.csv", "final_test.csv", "summary.json", "learning_curves.png",
                 ckpt.CHECKPOINT_NAME, ckpt.PREVIOUS_NAME):
        assert (run / name).is_file(), name
    trains, evals, test = read_csv(run / "train.csv"), read_csv(run / "eval.csv"), read_csv(run / "final_test.csv")
    assert list(trains[0]) == list(TRAIN_COLUMNS) and list(evals[0]) == list(EVAL_COLUMNS)
    assert list(test[0]) == list(TEST_COLUMNS) and len(test) == 1
    assert int(trains[-1]["total_steps"]) == 200 and len(evals) == len(trains) // 2
    for r in evals:
        assert abs(float(r["mean_reward"]) * int(r["length"]) - float(r["return"])) < 1e-3
    cfg = json.loads((run / "config.json").read_text())["config"]
    assert cfg["algo"] == algo and cfg["updates_per_step"] == 7 and cfg["batch_size"] == 32
    summary = json.loads((run / "summary.json").read_text())
    for key in ("final_success_rate", "wall_s", "env_steps_per_s", "gradient_updates_per_s", "backend", "versions",
                "git_commit", "paper_real_rig_success_rate"):
        assert key in summary, key
    assert summary["gradient_updates"] == 7 * 100 and summary["backend"] == "sim"
    assert summary["versions"]["torchrl"].startswith("0.14")
    critic = summary["critic"]  # the final critic on the replay states, against the bound on any return
    assert critic["states"] == 200 and critic["q_upper_bound"] == 110.0
    assert critic["q_min"] <= critic["q_mean"] <= critic["q_max"] and critic["overestimated"] is False


def test_a_critic_above_the_return_bound_is_flagged(tmp_path: Path, caplog) -> None:
    from training.run.summary import critic_check

    buffer = ReplayBuffer(100, 19, 9, torch.Generator().manual_seed(0))
    for _ in range(10):
        buffer.add(torch.zeros(19), torch.zeros(9), 0.0, torch.zeros(19), False)

    class Runaway:  # a critic that values every state at 1,757 (DDPG seed 10 on task 90 did)
        def q_of_policy(self, obs: torch.Tensor) -> torch.Tensor:
            return torch.full((obs.shape[0],), 1757.0)

    cfg = sim_cfg("ddpg")
    out = critic_check(Runaway(), buffer, 19, cfg.task_def, cfg.gamma)
    assert out["overestimated"] is True and out["q_max"] == 1757.0 and out["states"] == 10
    assert "has diverged" in caplog.text


def test_the_critic_bound_counts_the_envs_contact_reward() -> None:
    from training.run.summary import critic_check

    buffer = ReplayBuffer(100, 19, 9, torch.Generator().manual_seed(0))
    buffer.add(torch.zeros(19), torch.zeros(9), 0.0, torch.zeros(19), False)

    class Healthy:  # a critic of a run with --reward-contact 30, touching throughout: 31 a step at most
        def q_of_policy(self, obs: torch.Tensor) -> torch.Tensor:
            return torch.full((obs.shape[0],), 1500.0)

    # gamma 0.99: (1 + 30) / 0.01 + 10 = 3110; without the contact reward the bound would be 110
    out = critic_check(Healthy(), buffer, 19, "lab", 0.99, reward_contact=30.0)
    assert out["q_upper_bound"] == pytest.approx(3110.0) and out["overestimated"] is False
    assert critic_check(Healthy(), buffer, 19, "lab", 0.99)["overestimated"] is True


@pytest.mark.heavy
def test_cli_train_then_evaluate_reproduces_the_final_test(tmp_path: Path, capsys) -> None:
    settings = tmp_path / "quick.toml"
    settings.write_text("exploration_steps = 60\neval_every_episodes = 2\nfinal_test_steps = 100\npaper_test_steps = 100\nhidden_sizes = [64, 64]\n")
    run = tmp_path / "run"
    assert main(["train", "--algo", "td3", "--task", "30-330", "--steps", "120", "--seed", "3", "--config",
                 str(settings), "--run-dir", str(run), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "final test: success rate" in out and "gripper-twin benchmark" in out
    assert main(["evaluate", str(run), "--steps", "100"]) == 0
    again = json.loads((run / "evaluate-sim.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    assert again["success_rate"] == summary["final_test"]["success_rate"]
    assert rows_without_wall(run / "evaluate-sim.csv") == rows_without_wall(run / "final_test.csv")
    # bad input: one clean line, exit code 2
    assert main(["train", "--task", "90", "--port", "/dev/ttyUSB0", "--run-dir", str(tmp_path / "x")]) == 2
    assert "--backend real" in capsys.readouterr().err
    assert main(["train", "--run-dir", str(run), "--steps", "120", "--no-progress"]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["compare", str(run), "--out", str(tmp_path / "cmp.png")]) == 0
    assert (tmp_path / "cmp.png").stat().st_size > 10_000


class Killed(BaseException):
    pass


@pytest.mark.heavy
@pytest.mark.parametrize("impl", ["fused", "torchrl"])
def test_killed_then_resumed_sim_run_equals_uninterrupted(tmp_path: Path, impl: str) -> None:
    """Both update paths: the fused one draws from explicit generators, TorchRL's losses from torch's
    global generator, which the checkpoint carries."""
    cfg = sim_cfg(total_steps=260, exploration_steps=60, hidden_sizes=(64, 64), final_test_steps=50, paper_test_steps=50, impl=impl)
    assert train(Trainer(cfg, tmp_path / "ref", progress=False)) == 0
    # the kill comes mid-episode, after a checkpoint (episodes 2 and 4 ended at steps 100 and 200),
    # from the env the run steps: its worker process (the default) or, without a second core, the env itself
    calls = [0]

    def count_or_die() -> None:
        calls[0] += 1
        if calls[0] == 187:
            raise Killed

    class DyingWorker(EnvProcess):
        def step_async(self, lanes, actions):
            count_or_die()
            return super().step_async(lanes, actions)

    class DieOnStep(Transform):
        def _step(self, tensordict, next_tensordict):
            count_or_die()
            return next_tensordict

    def dying_env(cfg, fault_log):
        return TransformedEnv(default_env_factory(cfg, fault_log), DieOnStep())

    # the first session's code, and its env: the worker beside the updates, or (one core) in this process
    victim = Trainer(cfg, tmp_path / "run", progress=False, hooks=RunHooks(commit="aaaa", env_worker=DyingWorker),
                     env_factory=None if available_cores() >= 2 else dying_env)
    with pytest.raises(Killed):
        train(victim)
    victim.close()
    # the resumed session's env steps to the end, on newer code
    assert train(Trainer(cfg, tmp_path / "run", resume=True, progress=False, hooks=RunHooks(commit="bbbb"))) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["git_commit"] == "bbbb" and summary["git_commits"] == ["aaaa", "bbbb"]  # both sessions named
    for name in ("train.csv", "eval.csv", "final_test.csv"):
        assert rows_without_wall(tmp_path / "run" / name) == rows_without_wall(tmp_path / "ref" / name), name
    a, _ = ckpt.load(tmp_path / "ref", {})
    b, _ = ckpt.load(tmp_path / "run", {})
    assert a["agent"]  # networks, targets, optimisers: every tensor equal
    _assert_same_tensors(a["agent"], b["agent"], "agent")


def _assert_same_tensors(a, b, where: str = "") -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_same_tensors(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_tensors(x, y, f"{where}/{i}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    else:
        assert a == b, where


@pytest.mark.heavy
@pytest.mark.skipif(available_cores() < 2, reason="the env worker needs a second core")
@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_env_beside_the_updates_computes_what_the_serial_loop_does(tmp_path: Path, algo: str) -> None:
    """The default loop steps the env in a worker process while the previous data's updates run;
    the curves, the networks, the optimisers and the replay buffer equal those of the loop that
    does one after the other, bit for bit."""
    # one update thread in both: beside the env worker the updates get the cores less one (1 here),
    # and torch's second thread does not flush denormals, so 1 and 2 threads differ in Adam moments
    # below 1.2e-38 (never in a parameter)
    cfg = sim_cfg(algo, total_steps=300, exploration_steps=60, hidden_sizes=(64, 64), final_test_steps=50, paper_test_steps=50,
                  num_threads=1)
    runs = {}
    for name, overlap in (("serial", False), ("beside", True)):
        tr = Trainer(cfg.replace(overlap_env=overlap), tmp_path / name, progress=False)
        assert train(tr) == 0
        runs[name] = tmp_path / name
    for name in ("train.csv", "eval.csv", "final_test.csv"):
        assert rows_without_wall(runs["beside"] / name) == rows_without_wall(runs["serial"] / name), name
    a, _ = ckpt.load(runs["serial"], {})
    b, _ = ckpt.load(runs["beside"], {})
    _assert_same_tensors(a["agent"], b["agent"], "agent")
    _assert_same_tensors(a["buffer"], b["buffer"], "buffer")
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    serial = json.loads((runs["serial"] / "summary.json").read_text())["this_session"]
    beside = json.loads((runs["beside"] / "summary.json").read_text())["this_session"]
    assert serial["env_beside_updates"] is False and "env_beside_updates" not in serial["time_breakdown_s"]
    assert beside["env_beside_updates"] is True
    # a step whose 224 drawn rows include its own runs before its updates: in a buffer of 60-300 rows
    # that is most steps (about 50 of the 240 run beside them); in a full run, where the chance
    # that 224 draws from n rows miss the newest is (1 - 1/n) ** 224, about 98 % do
    assert 20 <= beside["steps_beside_updates"] < 240 and serial["steps_beside_updates"] == 0
    assert beside["time_breakdown_s"]["env_beside_updates"] > 0
    assert serial["gradient_updates"] == beside["gradient_updates"] == 7 * 240


@pytest.mark.heavy
def test_env_worker_reports_errors_and_its_death_clearly(tmp_path: Path) -> None:
    from training.run.env_worker import EnvProcess, EnvWorkerError

    envs = EnvProcess([TrainConfig(task="90").resolved()])
    env = envs.lane(0)
    try:
        assert env.steps_may_fault is False and tuple(env.action_spec.shape) == (9,)
        with pytest.raises(RuntimeError, match="step before reset"):
            env.step(TensorDict({"action": torch.zeros(9)}, batch_size=()))
        with pytest.raises(ValueError, match="2 lanes and 1 actions"):
            envs.step_async([0, 0], torch.zeros(1, 9))
        env.set_seed(5)
        td = env.reset()
        assert td["observation"].shape == (19,)
        os.kill(envs.pid, signal.SIGKILL)
        td["action"] = torch.zeros(9)
        with pytest.raises(EnvWorkerError, match="died .*--resume"):
            env.step(td)
    finally:
        envs.close()


@pytest.mark.heavy
def test_env_worker_exits_when_its_trainer_is_killed() -> None:
    """SIGKILL leaves no orphan: the worker sees its socket close and exits."""
    code = ("import sys, time\n"
            "from training.config import TrainConfig\n"
            "from training.run.env_worker import EnvProcess\n"
            "env = EnvProcess([TrainConfig().resolved()])\n"
            "print(env.pid, flush=True)\n"
            "time.sleep(600)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        worker = int(parent.stdout.readline())
        assert Path(f"/proc/{worker}").exists()
    finally:
        parent.kill()
        parent.wait(timeout=30)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{worker}/stat").read_text().split(")")[-1].split()[0]
        except OSError:
            break  # gone
        if state == "Z":  # exited; its new parent (init) has not reaped it yet
            break
        time.sleep(0.1)
    else:
        pytest.fail(f"env worker {worker} still runs after its parent was killed")


def test_the_real_backend_keeps_its_steps_in_the_main_process() -> None:
    """Its steps can fault, and a faulted step is followed by no updates: no overlap there."""
    from twin.backend import load_backend_class

    assert load_backend_class("real").steps_may_fault is True
    assert load_backend_class("sim").steps_may_fault is False


@pytest.mark.heavy
def test_sigkill_then_resume_equals_uninterrupted(tmp_path: Path) -> None:
    """A real SIGKILL of the training process at a random moment, then --resume."""
    settings = tmp_path / "s.toml"
    settings.write_text("exploration_steps = 100\ncheckpoint_every_episodes = 1\nfinal_test_steps = 50\npaper_test_steps = 50\n")
    args = ["train", "--steps", "600", "--config", str(settings), "--no-progress"]
    assert main([*args, "--run-dir", str(tmp_path / "ref")]) == 0
    proc = subprocess.Popen([sys.executable, "-m", "training.cli", *args, "--run-dir", str(tmp_path / "run")],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and len(read_csv(tmp_path / "run" / "train.csv")) < 6:
        time.sleep(0.05)
    time.sleep(0.37)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert main([*args, "--run-dir", str(tmp_path / "run"), "--resume"]) == 0
    for name in ("train.csv", "eval.csv", "final_test.csv"):
        assert rows_without_wall(tmp_path / "run" / name) == rows_without_wall(tmp_path / "ref" / name), name


def _fake_run(root: Path, algo: str, task: str, seed: int, rate: float, paper: tuple[int, int] | None = None,
              counts: bool = True) -> None:
    d = root / f"{algo}-{task}-seed{seed}"
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"config": {"algo": algo, "task": task, "seed": seed, "backend": "sim"}}))
    lines = ["episode,total_steps,return,success,length,wall_s,fault"]
    lines += [f"{i},{50 * i},{-50 + i * rate},{int(i % 3 == 0)},50,{i},0" for i in range(1, 41)]
    (d / "train.csv").write_text("\n".join(lines) + "\n")
    ev = ["episode,total_steps,mean_reward,return,success,length,fault"]
    ev += [f"{i},{50 * i},{-1 + i * rate / 40},{-50 + i},0,50,0" for i in range(10, 41, 10)]
    (d / "eval.csv").write_text("\n".join(ev) + "\n")
    summary = {"final_success_rate": rate, "total_steps": 2000}
    if counts:
        summary["final_test"] = {"episodes": 20, "successes": round(20 * rate), "fault_episodes": 0}
    if paper is not None:  # (successes, scored episodes) of the last <= 100
        summary["paper_test"] = {"success": paper[0] / paper[1], "window_successes": paper[0],
                                 "window_episodes": paper[1], "steps": 1000, "policy": "best"}
    (d / "summary.json").write_text(json.dumps(summary))


@pytest.mark.heavy
def test_grid_table_in_the_papers_layout(tmp_path: Path) -> None:
    spec = GridSpec.parse("td3,sac", "90,30-330", "10,11")
    for algo, task, seed, rate, paper in [("td3", "90", 10, 0.9, (95, 100)), ("td3", "90", 11, 0.7, (60, 80)),
                                          ("sac", "30-330", 10, 0.2, (20, 100)), ("sac", "30-330", 11, 0.2, None),
                                          ("sac", "90", 11, 0.3, (30, 100))]:
        _fake_run(tmp_path, algo, task, seed, rate, paper)
    write_report(spec, tmp_path)
    md = (tmp_path / "success_table.md").read_text()
    paper_at, final_at = md.index("## The paper's test"), md.index("## This project's final test")
    assert paper_at < final_at  # the like-for-like comparison first
    paper_md, final_md = md[paper_at:final_at], md[final_at:]
    assert "| Algorithm | 90 | 30-330 |" in paper_md and "| Algorithm | 90 | 30-330 |" in final_md
    # per cell: the mean, its interval over seeds and episodes, each seed's value, the IQM, the paper's
    assert re.search(r"\| TD3 \| 0\.85 \[0\.7\d, 0\.9\d\] \(0\.95 / 0\.75; IQM 0\.85; paper 1\.00\) \| "
                     r"- \(paper 0\.93\) \|", paper_md), paper_md
    assert re.search(r"\| TD3 \| 0\.80 \[0\.6\d, 0\.9\d\] \(0\.90 / 0\.70; IQM 0\.80; paper 1\.00\)", final_md)
    # a run without a paper test is left out of that table only; two seeds that agree still have an interval
    assert re.search(r"\| 0\.20 \[0\.1\d, 0\.2\d\] \(0\.20; IQM 0\.20; paper 0\.55\) \|", paper_md)
    assert re.search(r"\| 0\.20 \[0\.1\d, 0\.3\d\] \(0\.20 / 0\.20; IQM 0\.20; paper 0\.55\) \|", final_md)
    # TD3 ran task 90 alone: its IQM over the tasks says it covers fewer tasks than SAC's
    assert "| 2 | 90 only (no run on 30-330) |" in final_md and "| SAC | 0.23 | [0.23, 0.23] | 3 | all |" in final_md
    # on task 90, the only one both ran, both TD3 seeds beat SAC's: no resample changes that, and the
    # table says so instead of printing [1.00, 1.00]
    assert ("| TD3 | SAC | 1.00 | no spread over resamples (on each task every seed of one beats every seed of "
            "the other): a few seeds cannot make it certain | 90: 1.00 |") in final_md
    csv_rows = read_csv(tmp_path / "success_table.csv")
    assert {(r["test"], r["algo"], r["task"], r["n_seeds"]) for r in csv_rows} >= \
        {("final", "td3", "90", "2"), ("final", "sac", "90", "1"), ("paper", "sac", "30-330", "1")}
    one_seed = next(r for r in csv_rows if (r["test"], r["algo"], r["task"]) == ("final", "sac", "90"))
    assert one_seed["std"] == "" and one_seed["mean"] == "0.3000" and one_seed["interval_counts"].startswith("1 seed")
    # a summary from before the episode counts: the seeds' interval alone, and the table says so
    _fake_run(tmp_path, "sac", "90", 10, 0.5, counts=False)
    write_report(spec, tmp_path)
    old = next(r for r in read_csv(tmp_path / "success_table.csv") if (r["test"], r["algo"], r["task"]) == ("final", "sac", "90"))
    assert old["interval_counts"] == "seeds only (no episode counts)" and old["n_seeds"] == "2"
    assert (tmp_path / "performance_profile.png").stat().st_size > 10_000
    assert (tmp_path / "learning_curves_grid.png").stat().st_size > 20_000
    assert len(find_runs(tmp_path)) == 6
    # finished runs are skipped: nothing is started, the report is rebuilt
    assert run_grid(GridSpec.parse("td3", "90", "10,11"), tmp_path, jobs=2) == 0
    with pytest.raises(ValueError, match="valid: td3, ddpg, sac"):
        GridSpec.parse("td4", "90", "10")
    with pytest.raises(ValueError, match="unknown task.*valid: 90, 90-180-270, 30-330"):
        GridSpec.parse("td3", "45", "10")


@pytest.mark.heavy
def test_grid_runs_processes_and_resumes(tmp_path: Path) -> None:
    settings = tmp_path / "s.toml"
    settings.write_text("exploration_steps = 50\nfinal_test_steps = 50\npaper_test_steps = 50\nhidden_sizes = [32, 32]\n")
    spec = GridSpec.parse("td3,ddpg", "90", "10", steps=100, config=settings)
    assert run_grid(spec, tmp_path / "g", jobs=2) == 0
    rows = read_csv(tmp_path / "g" / "success_table.csv")
    assert sorted((r["test"], r["algo"]) for r in rows) == [("final", "ddpg"), ("final", "td3"), ("paper", "ddpg"),
                                                            ("paper", "td3")]
    assert run_grid(spec, tmp_path / "g", jobs=2) == 0  # all finished: skipped


@pytest.mark.heavy
def test_train_on_the_virtual_rig_through_the_real_backend(tmp_path: Path) -> None:
    """`--backend real --port <pty>` against hardware's virtual rig: the same loop, over the bus."""
    with RigProcess.start(["--world", "kinematic"]) as rig:
        port = rig.port
        settings = tmp_path / "s.toml"
        settings.write_text("exploration_steps = 30\nfinal_test_steps = 20\npaper_test_steps = 20\nmax_episode_steps = 10\n"
                            "eval_every_episodes = 2\nhidden_sizes = [32, 32]\n"
                            "task_def = \"strict\"\n")  # stall rule: no 5 s wall-time waits on blocked steps
        run = tmp_path / "real"
        assert main(["train", "--backend", "real", "--port", port, "--steps", "60", "--config", str(settings),
                     "--run-dir", str(run), "--no-progress"]) == 0
        summary = json.loads((run / "summary.json").read_text())
        assert summary["backend"] == "real" and summary["total_steps"] == 60
        assert summary["this_session"]["env_beside_updates"] is False  # its steps can fault
        cfg = json.loads((run / "config.json").read_text())["config"]
        assert cfg["backend_options"] == {"port": port}


def _pids_running(fragment: str) -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if fragment in cmdline and " train " in cmdline:
                pids.append(int(proc.name))
    return pids


@pytest.mark.heavy
def test_sigterm_to_the_grid_stops_its_runs(tmp_path: Path) -> None:
    """A stopped benchmark leaves no orphaned training process behind (each resumes later)."""
    out = tmp_path / "grid"
    proc = subprocess.Popen(
        [sys.executable, "-m", "training.cli", "benchmark", "--algos", "td3", "--tasks", "90", "--seeds", "3",
         "--steps", "100000", "--jobs", "1", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    run_dir = str(out / "td3-90-seed3")
    try:
        deadline = time.monotonic() + 60
        while not _pids_running(run_dir) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _pids_running(run_dir), "the grid never started its run"
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
        deadline = time.monotonic() + 30  # its children exit once they see the benchmark gone
        while _pids_running(run_dir) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _pids_running(run_dir) == []
    finally:
        proc.kill()
        for pid in _pids_running(run_dir):
            os.kill(pid, signal.SIGKILL)


def test_grid_seeds_are_each_named_once_and_a_report_needs_a_run(tmp_path: Path, capsys) -> None:
    with pytest.raises(ValueError, match="seed 10 more than once"):
        GridSpec.parse("td3", "90", "10,10")
    with pytest.raises(ValueError, match="none left empty"):
        GridSpec.parse("td3", "90", "10,,11")
    # a report of a folder with no finished run of the grid (an empty or mistyped --out) is an error,
    # not a table of dashes
    assert main(["benchmark", "--algos", "td3", "--tasks", "90", "--seeds", "10", "--out", str(tmp_path / "typo"),
                 "--report-only"]) == 2
    assert "holds no finished run" in capsys.readouterr().err and not (tmp_path / "typo").exists()
