"""The training loop's bookkeeping: seeds, replay buffer, CSV logs, checkpoints, faults, resume.

Most tests drive the real TorchRL environment (twin.env.ValveRotationEnv) over a toy backend
whose joints jump to their targets and whose valve turns with the base joints: fast and exact.
The sim-based smoke and resume tests are in tests/test_train_smoke.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from training.algorithms.agents import AgentWrapper
from training.algorithms.replay import ReplayBuffer
from training.config import TrainConfig
from training.io import CsvLog, read_csv
from training.run import checkpoint as ckpt
from training.run.lockstep import train
from training.run.loop import TRAIN_COLUMNS, RunHooks, Trainer, episode_seed
from twin.backend import Backend, RigUnavailableError, StepReport
from twin.env import ValveRotationEnv
from twin.episode import EpisodeConfig
from twin.rig import RigConfig


class ToyBackend(Backend):
    """Joints reach their targets at once; the valve turns by the mean base-joint motion."""

    def __init__(self, fault_steps: tuple[int, ...] = (), unavailable_step: int | None = None) -> None:
        self.rig = RigConfig()
        self.fault_steps = set(fault_steps)
        self.unavailable_step = unavailable_step
        self.steps = 0  # joint moves that are not homing
        self._homing = False
        self.reset_state()

    def reset_state(self) -> None:
        self.joints = np.asarray(self.rig.home_deg, dtype=float).copy()
        self.valve = 0.0

    def seed(self, seed) -> None:  # like SimBackend: a seed restarts the toy from its initial state
        self.reset_state()

    def home(self) -> StepReport:
        self._homing = True
        try:
            return self.move_joints(self.rig.home_deg)
        finally:
            self._homing = False

    def move_joints(self, targets_deg) -> StepReport:
        goal = self.rig.targets_deg_to_steps(targets_deg)
        if not self._homing:
            self.steps += 1
            if self.steps == self.unavailable_step:
                raise RigUnavailableError("injected: the operator quit")
            if self.steps in self.fault_steps:
                return StepReport(0.1, False, tuple(int(g) for g in goal), fault="injected overload")
        t = np.clip(np.asarray(targets_deg, float), self.rig.joint_min_deg, self.rig.joint_max_deg)
        self.valve = float((self.valve + 0.6 * (t - self.joints)[[0, 3, 6]].mean()) % 360.0)
        self.joints = t
        return StepReport(0.1, True, tuple(int(g) for g in goal))

    def read_joints_deg(self):
        return self.joints.copy()

    def read_valve_deg(self) -> float:
        return self.valve

    def reset_valve(self, angle_deg: float) -> float:
        self.valve = float(angle_deg % 360.0)
        return self.valve


def toy_factory(**backend_kw):
    made = []

    def factory(cfg: TrainConfig, fault_log):
        be = ToyBackend(**backend_kw)
        made.append(be)
        return ValveRotationEnv(be, EpisodeConfig(task=cfg.task, max_episode_steps=cfg.max_episode_steps), seed=cfg.seed)

    factory.made = made  # type: ignore[attr-defined]
    return factory


def small_cfg(**kw) -> TrainConfig:
    base = dict(total_steps=240, exploration_steps=60, hidden_sizes=(32, 32), max_episode_steps=20,
                eval_every_episodes=3, checkpoint_every_episodes=2, final_test_steps=40, paper_test_steps=40, batch_size=16)
    base.update(kw)
    return TrainConfig(**base)


def rows_without_wall(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_csv(path)]


# --- pieces -------------------------------------------------------------------------------------------
def test_episode_seeds_are_stable_and_distinct() -> None:
    seeds = {episode_seed(10, kind, i) for kind in range(3) for i in range(200)}
    assert len(seeds) == 600
    assert episode_seed(10, 0, 5) == episode_seed(10, 0, 5) != episode_seed(11, 0, 5)


def test_replay_buffer_rollback_restores_what_a_faulted_episode_overwrote() -> None:
    buf = ReplayBuffer(5, obs_dim=2, act_dim=1, generator=torch.Generator().manual_seed(0))
    row = lambda v: (torch.full((2,), v), torch.full((1,), v), v, torch.full((2,), v), False)  # noqa: E731
    for v in range(4):
        buf.add(*row(float(v)))
    buf.begin_episode()
    buf.add(*row(10.0))
    buf.add(*row(11.0))  # wraps: overwrites the row holding 0
    assert len(buf) == 5 and buf.cursor == 1
    assert buf.rollback_episode() == 2
    assert len(buf) == 4 and buf.cursor == 4
    assert sorted(buf.rows()[:, 0].tolist()) == [0.0, 1.0, 2.0, 3.0]
    batch = buf.sample(3, 8)
    assert batch.shape == (3, 8, buf.layout.width)
    assert set(batch[..., 0].flatten().tolist()) <= {0.0, 1.0, 2.0, 3.0}
    state = buf.state_dict()
    other = ReplayBuffer(5, 2, 1, torch.Generator())
    other.load_state_dict(state)
    assert torch.equal(other.rows(), buf.rows()) and torch.equal(other.sample(2, 4), buf.sample(2, 4))


def test_replay_draw_ahead_gives_the_batches_sample_gives_after_the_add() -> None:
    """The loop draws a step's batches before the step (to run them beside it): the same rows as
    sampling after the add, whenever none of them is the row that add writes."""
    row = lambda v: (torch.full((2,), v), torch.full((1,), v), v, torch.full((2,), v), False)  # noqa: E731
    for capacity, filled in ((100, 30), (8, 8), (8, 11)):  # growing, just full, wrapped
        a = ReplayBuffer(capacity, 2, 1, torch.Generator().manual_seed(4))
        b = ReplayBuffer(capacity, 2, 1, torch.Generator().manual_seed(4))
        for v in range(filled):
            a.add(*row(float(v)))
            b.add(*row(float(v)))
        hits = 0
        for step in range(40):
            idx = a.draw(3 * 4, ahead=1)
            next_row = a.next_row
            hit = bool((idx == next_row).any())
            early = None if hit else a.gather(idx, 3)
            value = float(100 + step)
            a.add(*row(value))
            b.add(*row(value))
            expected = b.sample(3, 4)
            late = a.gather(idx, 3)
            assert torch.equal(late, expected)
            assert int(idx.max()) < len(a)
            if hit:
                hits += 1
                assert (late[..., 0] == value).any()  # the new row was drawn
            else:
                assert torch.equal(early, expected)
        assert 0 < hits < 40 or capacity == 100  # the small buffers draw their new row now and then


def test_csv_log_drops_a_torn_row_and_truncates(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    with CsvLog(path, ("a", "b")) as log:
        for i in range(4):
            log.append((i, i * i))
    with open(path, "a") as f:
        f.write("4,1")  # a crash inside a write
    with CsvLog(path, ("a", "b")) as log:
        assert log.n_rows() == 4
        log.truncate_to(2)
        log.append((9, 9))
    assert [r["a"] for r in read_csv(path)] == ["0", "1", "9"]
    with pytest.raises(ValueError, match="columns"):
        CsvLog(path, ("x", "y"))


def test_csv_log_appends_rows_in_one_sync_and_checks_them_all_first(tmp_path: Path, monkeypatch) -> None:
    # A test episode's per-step rows go in one write and one fsync (one a step made the final tests
    # fsync ~2,000 times); the file is the same as row by row.
    import os

    syncs = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (syncs.append(fd), real_fsync(fd)))
    one, many = tmp_path / "one.csv", tmp_path / "many.csv"
    rows = [(i, f"{i / 3:.4f}") for i in range(5)]
    with CsvLog(one, ("a", "b")) as log:
        for row in rows:
            log.append(row)
    with CsvLog(many, ("a", "b")) as log:
        syncs.clear()
        log.append_rows(rows)
        assert len(syncs) == 1
        with pytest.raises(ValueError, match="row has 1 values, expected 2"):
            log.append_rows([(7, "x"), (8,)])
        log.append_rows([])
    assert many.read_bytes() == one.read_bytes()
    from training.run.episodes import EpisodeResult, TestStepLog

    with TestStepLog(tmp_path / "final_test.csv") as per_step:
        syncs.clear()
        per_step.episode(0, EpisodeResult(goal_deg=90.0, valve_deg=[0.0, 30.0, 60.0, 89.0], rewards=[-1, -1, 10]))
        assert len(syncs) == 1  # one episode, one sync
    assert len(read_csv(tmp_path / "final_test_steps.csv")) == 4


def test_checkpoint_corrupt_or_foreign_falls_back_to_previous(tmp_path: Path) -> None:
    ident = {"algo": "td3", "seed": 10}
    ckpt.save(tmp_path, {"identity": ident, "counters": {"episodes": 1}, "x": torch.ones(3)})
    ckpt.save(tmp_path, {"identity": ident, "counters": {"episodes": 2}, "x": torch.zeros(3)})
    payload, path = ckpt.load(tmp_path, ident)
    assert payload["counters"]["episodes"] == 2 and path.name == ckpt.CHECKPOINT_NAME
    data = bytearray((tmp_path / ckpt.CHECKPOINT_NAME).read_bytes())
    data[-10] ^= 0xFF  # flip a byte: checksum mismatch
    (tmp_path / ckpt.CHECKPOINT_NAME).write_bytes(bytes(data))
    payload, path = ckpt.load(tmp_path, ident)
    assert payload["counters"]["episodes"] == 1 and path.name == ckpt.PREVIOUS_NAME
    with pytest.raises(ckpt.CheckpointError, match="belongs to another run"):
        ckpt.load(tmp_path, {"algo": "sac", "seed": 10})
    (tmp_path / ckpt.PREVIOUS_NAME).write_bytes(b"not a checkpoint")
    with pytest.raises(ckpt.CheckpointError, match="no usable checkpoint"):
        ckpt.load(tmp_path, ident)
    with pytest.raises(FileNotFoundError):
        ckpt.load(tmp_path / "empty", ident)


def test_config_files_and_unknown_settings(tmp_path: Path) -> None:
    toml = tmp_path / "c.toml"
    toml.write_text('algo = "sac"\ntotal_steps = 500\nhidden_sizes = [64, 64]\n')
    cfg = TrainConfig.read(toml).resolved()
    assert (cfg.algo, cfg.total_steps, cfg.hidden_sizes, cfg.target_entropy) == ("sac", 500, (64, 64), -9.0)
    cfg.write(tmp_path / "config.json")
    again = TrainConfig.read(tmp_path / "config.json")
    assert again == cfg
    doc = json.loads((tmp_path / "config.json").read_text())
    assert doc["config"]["alpha_lr"] == 3e-4 and "actor_lr" in doc["sources"]
    bad = tmp_path / "bad.json"
    bad.write_text('{"learning_rate": 1}')
    with pytest.raises(ValueError, match="unknown setting.*learning_rate"):
        TrainConfig.read(bad)


# --- the loop -----------------------------------------------------------------------------------------
def test_exploration_noise_decays_per_learning_step_to_its_floor() -> None:
    constant = TrainConfig(algo="td3", exploration_steps=100).resolved()
    assert [constant.exploration_noise_at(n) for n in (0, 100, 10**6)] == [0.1, 0.1, 0.1]  # the default
    assert TrainConfig(algo="sac").resolved().exploration_noise_at(500) is None  # SAC samples its policy
    paper = TrainConfig(algo="td3", exploration_steps=100, exploration_noise_decay=0.9999,
                        exploration_noise_min=0.01).resolved()
    # the first learning step (after 100 random ones) already has one decay, as in the paper's code
    assert paper.exploration_noise_at(100) == pytest.approx(0.1 * 0.9999)
    assert paper.exploration_noise_at(1100) == pytest.approx(0.1 * 0.9999**1001)
    assert paper.exploration_noise_at(100 + 23_000) == pytest.approx(0.01, rel=0.01)  # the floor, ~23,000 steps on
    assert paper.exploration_noise_at(60_000) == 0.01
    for bad in ({"exploration_noise_decay": 0.0}, {"exploration_noise_decay": 1.5}, {"exploration_noise_min": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            TrainConfig(algo="td3", **bad).resolved()


def test_bookkeeping_of_a_short_run(tmp_path: Path) -> None:
    cfg = small_cfg()
    tr = Trainer(cfg, tmp_path / "run", progress=False, env_factory=toy_factory())
    assert train(tr) == 0
    rows = read_csv(tmp_path / "run" / "train.csv")
    assert list(rows[0]) == list(TRAIN_COLUMNS)
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))
    steps = [int(r["total_steps"]) for r in rows]
    assert steps == sorted(steps) and steps[-1] == cfg.total_steps
    assert sum(int(r["length"]) for r in rows) == cfg.total_steps
    evals = read_csv(tmp_path / "run" / "eval.csv")
    assert [int(r["episode"]) for r in evals] == [e for e in range(1, len(rows) + 1) if e % 3 == 0]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["gradient_updates"] == 7 * (cfg.total_steps - cfg.exploration_steps)
    assert summary["total_steps"] == cfg.total_steps and summary["episodes"] == len(rows)
    assert summary["final_test"]["episodes"] == 2 and len(read_csv(tmp_path / "run" / "final_test.csv")) == 2
    assert 0.0 <= summary["final_success_rate"] <= 1.0
    assert (tmp_path / "run" / "learning_curves.png").stat().st_size > 10_000
    # a finished run is not run again; an existing run needs --resume
    assert train(Trainer(cfg, tmp_path / "run", resume=True, progress=False, env_factory=toy_factory())) == 0
    with pytest.raises(ValueError, match="--resume"):
        train(Trainer(cfg, tmp_path / "run", progress=False, env_factory=toy_factory()))


def test_a_faulted_step_is_dropped_and_the_steps_before_it_are_kept(tmp_path: Path) -> None:
    cfg = small_cfg(total_steps=100, exploration_steps=100, final_test_steps=0, paper_test_steps=0)
    tr = Trainer(cfg, tmp_path / "run", progress=False, env_factory=toy_factory(fault_steps=(25, 67)))
    assert train(tr) == 0
    rows = read_csv(tmp_path / "run" / "train.csv")
    faulted = [r for r in rows if r["fault"] == "1"]
    assert len(faulted) == 2 and all(r["success"] == "0" for r in faulted)
    # episode 1 has 20 steps: the 25th move is episode 2's 5th, so it ends with 4 good steps
    assert int(faulted[0]["length"]) == 4
    # the faulted moves count for nothing: 100 counted steps took 102 moves, and every counted
    # step is a transition in the buffer (the good steps of a faulted episode included)
    assert sum(int(r["length"]) for r in rows) == cfg.total_steps == int(rows[-1]["total_steps"])
    assert len(tr.buffer) == cfg.total_steps
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["fault_episodes"] == 2


def test_rig_unavailable_saves_a_checkpoint_and_resume_continues(tmp_path: Path) -> None:
    cfg = small_cfg(total_steps=120, exploration_steps=40, final_test_steps=0, paper_test_steps=0)
    factory = toy_factory(unavailable_step=75)
    tr = Trainer(cfg, tmp_path / "run", progress=False, env_factory=factory)
    assert train(tr) == 3
    payload, _ = ckpt.load(tmp_path / "run", {})
    assert payload["counters"]["total_steps"] == 60 and payload["counters"]["episodes"] == 3
    assert payload["buffer"]["rows"].shape[0] == 60  # the episode in flight left nothing behind
    assert len(read_csv(tmp_path / "run" / "train.csv")) == 3
    tr = Trainer(cfg, tmp_path / "run", resume=True, progress=False, env_factory=toy_factory())
    assert train(tr) == 0
    rows = read_csv(tmp_path / "run" / "train.csv")
    assert [int(r["episode"]) for r in rows] == list(range(1, 7))
    assert int(rows[-1]["total_steps"]) == 120


def test_evaluation_does_not_change_the_policy_or_the_training_stream(tmp_path: Path) -> None:
    cfg = small_cfg(total_steps=100, exploration_steps=40, final_test_steps=0, paper_test_steps=0, eval_every_episodes=100)
    seen: dict[str, tuple] = {}

    def state(tr: Trainer) -> tuple:
        return (tr.agent.policy_fingerprint(), tr.agent.gen.get_state(), tr.buffer.gen.get_state(), len(tr.buffer),
                tr.agent.n_updates, torch.get_rng_state())

    def evaluate_once_more(tr: Trainer) -> None:  # training has ended; its env and logs are still open
        seen["before"] = state(tr)
        tr.evaluate_now()
        seen["after"] = state(tr)

    tr = Trainer(cfg, tmp_path / "a", progress=False, env_factory=toy_factory(),
                 hooks=RunHooks(training_ended=evaluate_once_more))
    train(tr)
    before, after = seen["before"], seen["after"]
    assert len(read_csv(tmp_path / "a" / "eval.csv")) == 1
    assert torch.equal(before[0], after[0])
    assert torch.equal(before[1], after[1]) and torch.equal(before[2], after[2]) and torch.equal(before[5], after[5])
    assert before[3:5] == after[3:5]
    # and a run with evaluations trains exactly as one without them
    with_eval = Trainer(small_cfg(total_steps=100, exploration_steps=40, final_test_steps=0, paper_test_steps=0, eval_every_episodes=1),
                        tmp_path / "b", progress=False, env_factory=toy_factory())
    train(with_eval)
    assert rows_without_wall(tmp_path / "a" / "train.csv") == rows_without_wall(tmp_path / "b" / "train.csv")
    assert torch.equal(with_eval.agent.policy_fingerprint(), tr.agent.policy_fingerprint())
    assert len(read_csv(tmp_path / "b" / "eval.csv")) == 5


class Killed(BaseException):
    """Stands in for SIGKILL: nothing in the loop catches it, so no cleanup code runs for it."""


@pytest.mark.heavy
@pytest.mark.parametrize("kill_at_update_call", [3, 95, 151])
def test_killed_then_resumed_equals_uninterrupted(tmp_path: Path, kill_at_update_call: int) -> None:
    cfg = small_cfg()
    ref = Trainer(cfg, tmp_path / "ref", progress=False, env_factory=toy_factory())
    assert train(ref) == 0

    class KilledOnUpdate(AgentWrapper):
        calls = 0

        def update(self, rows):
            type(self).calls += 1
            if type(self).calls == kill_at_update_call:
                raise Killed
            self.inner.update(rows)

    victim = Trainer(cfg, tmp_path / "run", progress=False, env_factory=toy_factory(),
                     hooks=RunHooks(wrap_agent=lambda agent, tr: KilledOnUpdate(agent)))
    with pytest.raises(Killed):
        train(victim)
    victim.close()
    at_kill, _ = ckpt.load(tmp_path / "run", {})
    assert at_kill["counters"]["episodes"] >= 2  # a real resume, not a fresh start
    assert len(read_csv(tmp_path / "run" / "train.csv")) >= at_kill["counters"]["train_rows"]
    resumed = Trainer(cfg, tmp_path / "run", resume=True, progress=False, env_factory=toy_factory())
    assert train(resumed) == 0
    for name in ("train.csv", "eval.csv", "final_test.csv"):
        assert rows_without_wall(tmp_path / "run" / name) == rows_without_wall(tmp_path / "ref" / name), name
    a, _ = ckpt.load(tmp_path / "ref", {})
    b, _ = ckpt.load(tmp_path / "run", {})
    for key in ("actor", "critic", "actor_target", "critic_target"):
        assert torch.equal(a["agent"][key], b["agent"][key]), key
    assert torch.equal(a["buffer"]["rows"], b["buffer"]["rows"])
    assert a["counters"]["total_steps"] == b["counters"]["total_steps"] == cfg.total_steps
    best_a, best_b = a["best_policy"], b["best_policy"]  # the best policy survives the kill as well
    assert {k: v for k, v in best_a.items() if k != "policy"} == {k: v for k, v in best_b.items() if k != "policy"}
    assert torch.equal(best_a["policy"], best_b["policy"])
