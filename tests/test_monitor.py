"""Watching a run live (issue 42): TorchRL's loggers read back with TensorBoard's own reader, a
resumed run's logs without a second copy of any step, a watched run computing what an unwatched one
does, `--notify` against a local webhook, and `gripper-twin watch --once` on a grid folder."""

from __future__ import annotations

import csv
import hashlib
import http.server
import json
import logging
import queue
import socket
import threading
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from training.cli import main
from training.io import read_csv
from training.monitor.config import MonitorConfig
from training.monitor.hook import RunMonitor
from training.monitor.notify import Notifier
from training.run import checkpoint as ckpt
from training.timing import Timer

SMALL = ("exploration_steps = 20\nmax_episode_steps = 10\neval_every_episodes = 2\nfinal_test_steps = 20\n"
         "paper_test_steps = 20\nhidden_sizes = [8, 8]\ncheckpoint_every_episodes = 2\n")
STEPS = 60


def _train(tmp: Path, run: Path, *extra: str, steps: int = STEPS, settings: str = SMALL) -> int:
    cfg = tmp / "small.toml"
    cfg.write_text(settings)
    return main(["train", "--steps", str(steps), "--config", str(cfg), "--run-dir", str(run), "--no-progress", *extra])


def _scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the run's TensorBoard event files, as TensorBoard's own reader gives it."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def watched_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny run in a grid folder, watched by the CSV and TensorBoard loggers."""
    tmp = tmp_path_factory.mktemp("watched")
    run = tmp / "grid" / "td3-90-seed10"
    assert _train(tmp, run, "--logger", "tensorboard", "--logger", "csv", "--learner-log-every", "20") == 0
    return run


def test_tensorboard_event_files_hold_the_runs_scalars_at_its_env_steps(watched_run: Path) -> None:
    tags = _scalars(watched_run)
    train = read_csv(watched_run / "train.csv")
    steps = [int(r["total_steps"]) for r in train]
    assert [s for s, _ in tags["train/episode_return"]] == steps
    assert [v for _, v in tags["train/episode_return"]] == pytest.approx([float(r["return"]) for r in train], abs=1e-4)
    assert [v for _, v in tags["train/success"]] == [float(r["success"]) for r in train]
    assert [v for _, v in tags["train/episode_length"]] == [float(r["length"]) for r in train]
    for name in ("train/env_steps_per_s", "train/updates_per_s", "train/eta_h"):
        assert len(tags[name]) == len(train) and all(v >= 0 for _, v in tags[name])
    evals = read_csv(watched_run / "eval.csv")
    assert [s for s, _ in tags["eval/return"]] == [int(r["total_steps"]) for r in evals]
    # the learner every 20 updates after the 20 random steps (7 updates a step): its losses and Q
    for name in ("learner/critic_loss", "learner/actor_loss", "learner/q_mean", "learner/q_max", "learner/q_upper_bound"):
        assert len(tags[name]) >= 5, name
    summary = json.loads((watched_run / "summary.json").read_text())
    assert tags["learner/q_upper_bound"][-1][1] == pytest.approx(summary["critic"]["q_upper_bound"], abs=1e-3)
    assert tags["test/final_success"] == [(STEPS, pytest.approx(summary["final_test"]["success_rate"]))]
    assert tags["test/paper_success"] == [(STEPS, pytest.approx(summary["paper_test"]["success"]))]
    # TorchRL's CSVLogger beside it: the same steps
    lines = (watched_run / "csv_logs" / "scalars" / "train" / "episode_return.csv").read_text().splitlines()
    assert [int(ln.split(",")[0]) for ln in lines] == steps


@pytest.mark.heavy
def test_a_watched_sac_run_logs_alpha_and_entropy(tmp_path: Path) -> None:
    run = tmp_path / "sac"
    assert _train(tmp_path, run, "--algo", "sac", "--logger", "tensorboard", "--learner-log-every", "20", steps=40) == 0
    tags = _scalars(run)
    assert tags["learner/alpha"] and all(0 < v <= 1.0 for _, v in tags["learner/alpha"])
    assert tags["learner/entropy"] and tags["learner/alpha_loss"]


def _digest(run: Path) -> dict[str, str]:
    """The run's logs less their wall times, and its final agent state."""
    out = {}
    for name in ("train.csv", "eval.csv", "final_test.csv", "paper_test.csv", "final_test_steps.csv"):
        rows = [{k: v for k, v in r.items() if k != "wall_s"} for r in read_csv(run / name)]
        out[name] = hashlib.sha256(json.dumps(rows).encode()).hexdigest()
    agent = ckpt.decode((run / "checkpoint.pt").read_bytes(), str(run))["agent"]
    h = hashlib.sha256()
    for k in sorted(agent, key=str):
        v = agent[k]
        h.update(v.numpy().tobytes() if isinstance(v, torch.Tensor) else repr(v).encode())
    out["agent"] = h.hexdigest()
    return out


@pytest.mark.heavy
def test_a_watched_run_computes_what_an_unwatched_one_does(tmp_path: Path, watched_run: Path) -> None:
    plain = tmp_path / "plain"
    assert _train(tmp_path, plain) == 0
    assert _digest(plain) == _digest(watched_run)
    assert not (plain / "live.json").exists() and not (plain / "tensorboard").exists()


@pytest.mark.heavy
def test_a_resumed_run_continues_its_logs_without_a_second_copy_of_a_step(tmp_path: Path) -> None:
    from training.cli import build_parser
    from training.commands import config_from_args, monitor_config_from_args
    from training.monitor.hook import make_monitor
    from training.run.lockstep import train
    from training.run.loop import RunHooks, Trainer

    run = tmp_path / "run"
    settings = SMALL.replace("eval_every_episodes = 2", "eval_every_episodes = 5")
    (tmp_path / "small.toml").write_text(settings)
    args = build_parser().parse_args(["train", "--steps", str(STEPS), "--config", str(tmp_path / "small.toml"),
                                      "--run-dir", str(run), "--logger", "tensorboard", "--logger", "csv"])

    def stop_at_episode_5(_: Trainer) -> None:  # after episode 5's row (step 50); its checkpoint was at 40
        raise KeyboardInterrupt

    first = Trainer(config_from_args(args), run, progress=False, monitor=make_monitor(monitor_config_from_args(args)),
                    hooks=RunHooks(evaluating=stop_at_episode_5))
    with pytest.raises(KeyboardInterrupt):  # what the CLI answers with exit code 130
        train(first)
    assert [s for s, _ in _scalars(run)["train/episode_return"]] == [10, 20, 30, 40, 50]  # 50: logged, then lost
    assert _train(tmp_path, run, "--resume", "--logger", "tensorboard", "--logger", "csv", settings=settings) == 0
    steps = [int(r["total_steps"]) for r in read_csv(run / "train.csv")]
    assert steps == [10, 20, 30, 40, 50, 60]
    assert [s for s, _ in _scalars(run)["train/episode_return"]] == steps
    lines = (run / "csv_logs" / "scalars" / "train" / "episode_return.csv").read_text().splitlines()
    assert [int(ln.split(",")[0]) for ln in lines] == steps


# --- --notify -----------------------------------------------------------------------------------------
class _Hook(http.server.BaseHTTPRequestHandler):
    def do_POST(self) -> None:  # noqa: N802 - http.server's name
        body = self.rfile.read(int(self.headers["Content-Length"]))
        self.server.got.put(json.loads(body))  # type: ignore[attr-defined]
        self.send_response(200)
        self.end_headers()

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def webhook():
    """A chat webhook on 127.0.0.1 in a thread: its URL and the queue of the JSON bodies it got."""
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Hook)
    server.got = queue.Queue()  # type: ignore[attr-defined]
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/hook", server.got  # type: ignore[attr-defined]
    server.shutdown()
    server.server_close()


def _closed_port_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/hook"


def test_notifier_posts_text_and_sends_each_cause_at_most_once_an_hour(webhook) -> None:
    url, got = webhook
    now = [1000.0]
    n = Notifier(url, "run-a", interval_s=3600, clock=lambda: now[0])
    assert n.notify("fault", "servo 5 overload")
    assert not n.notify("fault", "servo 5 overload again")  # within the hour: dropped
    assert n.notify("stalled", "no step")  # another cause: its own hour
    now[0] += 3601
    assert n.notify("fault", "servo 5 once more")
    n.close()
    texts = [got.get(timeout=10)["text"] for _ in range(3)]
    assert texts == ["gripper-twin run-a: servo 5 overload", "gripper-twin run-a: no step",
                     "gripper-twin run-a: servo 5 once more"]
    assert got.empty()


def test_an_unreachable_notify_url_is_one_warning_and_no_error(caplog: pytest.LogCaptureFixture) -> None:
    n = Notifier(_closed_port_url(), "run-b", interval_s=0)
    with caplog.at_level(logging.WARNING, logger="training.monitor.notify"):
        for cause in ("fault", "stalled", "finished"):
            n.notify(cause, "hello")
        n.close()
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "could not be reached" in warnings[0].getMessage()
    assert n.sent == []


def _fake_run(tmp: Path, q_values: float = 0.0) -> SimpleNamespace:
    """What RunMonitor reads of a Trainer, without training: counters, timer, config, agent, buffer."""
    agent = SimpleNamespace(n_updates=0, last_losses={"loss_qvalue": torch.tensor(0.5)},
                            q_of_policy=lambda obs: torch.full((obs.shape[0],), q_values))
    return SimpleNamespace(
        folder=SimpleNamespace(root=tmp, faults=tmp / "faults.csv"), counters=SimpleNamespace(total_steps=5, episodes=0),
        cfg=SimpleNamespace(task_def="lab", gamma=0.99, reward_contact=0.0, total_steps=100, algo="td3", task="90",
                            backend="real", seed=10),
        agent=agent, buffer=_Rows(10), obs_dim=3, timer=Timer(), env=None, recent=[], final=None, paper=None)


class _Rows:
    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n

    def rows(self) -> torch.Tensor:
        return torch.zeros(self.n, 5)


def test_the_watchdog_tells_of_a_stalled_run_and_an_operator_wait(tmp_path: Path, webhook) -> None:
    url, got = webhook
    tr = _fake_run(tmp_path)
    with (tmp_path / "faults.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("time_utc", "monotonic_s", "servo_id", "kind", "action", "attempt", "outcome", "detail"))
        w.writerow(("t", "1.0", "5", "overload", "manual", "manual", "asking", "servo 5 (finger 2) overloaded"))
    mon = RunMonitor(MonitorConfig(notify_url=url, stall_minutes=0.002))  # 0.12 s without a step
    mon.open(tr, resumed=False)
    try:
        texts = sorted(got.get(timeout=20)["text"] for _ in range(2))
    finally:
        mon.close()
    assert "no env step for" in texts[0] and "at step 5/100" in texts[0]
    assert "waits for the operator: servo 5 overload: servo 5 (finger 2) overloaded" in texts[1]


def test_a_critic_past_the_return_bound_is_a_message_and_finishing_is_one(tmp_path: Path, webhook) -> None:
    url, got = webhook
    tr = _fake_run(tmp_path, q_values=1e6)
    mon = RunMonitor(MonitorConfig(notify_url=url, learner_every_updates=7))
    mon.open(tr, resumed=False)
    tr.agent.n_updates = 7
    mon.updates(tr)
    tr.final = {"success_rate": 0.75}
    mon.finished(tr)
    mon.close()
    texts = [got.get(timeout=20)["text"] for _ in range(2)]
    assert "the critic values a state at 1000000, above the" in texts[0]
    assert "finished 5 steps: final test success 0.75" in texts[1]
    assert json.loads((tmp_path / "live.json").read_text())["learner"]["q_max"] == 1e6


@pytest.mark.heavy
def test_a_run_with_an_unreachable_notify_url_finishes(tmp_path: Path) -> None:
    assert _train(tmp_path, tmp_path / "run", "--notify", _closed_port_url(), steps=20) == 0
    assert (tmp_path / "run" / "summary.json").exists()


@pytest.mark.heavy
def test_a_run_tells_its_webhook_it_has_finished(tmp_path: Path, webhook) -> None:
    url, got = webhook
    assert _train(tmp_path, tmp_path / "run", "--notify", url, steps=20) == 0
    text = got.get(timeout=20)["text"]
    assert text.startswith("gripper-twin run (sim): finished 20 steps: final test success")


def test_bad_monitor_flags_are_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["train", "--run-dir", str(tmp_path / "r"), "--notify", "ftp://x"]) == 2
    assert "--notify takes an http:// or https:// URL" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["train", "--run-dir", str(tmp_path / "r"), "--logger", "neptune"])
    assert exc.value.code == 2


# --- gripper-twin watch ---------------------------------------------------------------------------------
def test_watch_once_shows_every_run_of_a_grid(watched_run: Path, tmp_path: Path, capsys) -> None:
    import os
    import shutil

    grid = tmp_path / "grid"
    shutil.copytree(watched_run.parent, grid)
    running = grid / "td3-90-seed11"  # a copy made to look running: our own PID holds its .lock, no summary yet
    shutil.copytree(grid / "td3-90-seed10", running)
    (running / "summary.json").unlink()
    (running / ".lock").write_text(f"PID {os.getpid()} (train: gripper-twin train) since now\n")
    live = json.loads((running / "live.json").read_text())
    live.update(state="running", eta_s=3725, rig={"max_temperature_c": 41})
    (running / "live.json").write_text(json.dumps(live))
    assert main(["watch", str(grid), "--once"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1].split()[:3] == ["run", "state", "step"]
    done = next(ln for ln in out if ln.startswith("td3-90-seed10"))
    now = next(ln for ln in out if ln.startswith("td3-90-seed11"))
    assert "finished" in done and f"{STEPS}/{STEPS}" in done
    assert "running" in now and "1h02m" in now and "41 C" in now
    q = json.loads((grid / "td3-90-seed10" / "live.json").read_text())["learner"]
    assert f"{q['q_max']:.0f} / {q['q_upper_bound']:.0f}" in done


# --- W&B and MLflow: optional extras, not installed by `make venv`; these run where they are ----------
@pytest.mark.heavy
def test_wandb_offline_writes_the_runs_scalars(tmp_path: Path, monkeypatch) -> None:
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    run = tmp_path / "run"
    assert _train(tmp_path, run, "--logger", "wandb", steps=20) == 0
    records = list((run / "wandb").rglob("run-*.wandb"))
    assert len(records) == 1
    data = records[0].read_bytes()  # wandb 0.31 ships no reader of its offline records: the keys are in them
    assert b"train/episode_return" in data and b"test/final_success" in data


@pytest.mark.heavy
def test_mlflow_local_store_holds_the_runs_scalars(tmp_path: Path) -> None:
    mlflow = pytest.importorskip("mlflow")
    run = tmp_path / "run"
    assert _train(tmp_path, run, "--logger", "mlflow", steps=20) == 0
    from training.monitor.loggers import mlflow_uri

    client = mlflow.tracking.MlflowClient(tracking_uri=mlflow_uri(run))
    (experiment,) = [e for e in client.search_experiments() if e.name == run.name]
    (mlrun,) = client.search_runs([experiment.experiment_id])
    history = client.get_metric_history(mlrun.info.run_id, "train/episode_return")
    assert [m.step for m in history] == [int(r["total_steps"]) for r in read_csv(run / "train.csv")]
