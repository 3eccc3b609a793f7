"""The twin as a monitor (twin.monitor, training.run.twin_monitor): predictions and the drift warning."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from training.config import TrainConfig
from training.io import read_csv
from training.run.lockstep import train
from training.run.loop import TRAIN_COLUMNS, Trainer
from training.run.twin_monitor import COLUMNS, DRIFT_KIND, TwinMonitor
from twin.monitor import RECALIBRATE, DriftDetector


def test_drift_detector_warns_once_past_ratio_and_margin_over_its_baseline():
    d = DriftDetector(window_episodes=3, ratio=1.5, margin_deg=2.0)
    assert not any(d.observe(x) for x in (4.0, 4.0, 4.0))  # the baseline: 4 deg
    assert d.baseline_deg == 4.0 and d.threshold_deg() == 6.0  # max(4 x 1.5, 4 + 2)
    assert not any(d.observe(x) for x in (5.0, 7.0, 5.9))  # mean 5.97 <= 6: quiet
    assert d.observe(6.2)  # mean of 7, 5.9, 6.2 = 6.37 > 6: the drift
    assert d.warned_at == 7
    assert not any(d.observe(x) for x in (9.0, 9.0, 9.0))  # once
    assert "recalibrate" in d.message() and RECALIBRATE in d.message()


def test_drift_detector_margin_keeps_a_tiny_baseline_from_warning_on_noise():
    d = DriftDetector(window_episodes=2, ratio=1.5, margin_deg=2.0)
    for x in (0.1, 0.1, 0.5, 0.6, 1.5, 2.0):  # x 15 the baseline, but within 2 deg of it
        assert not d.observe(x)
    assert d.threshold_deg() == pytest.approx(2.1)


def test_drift_detector_skips_episodes_without_a_prediction_and_checks_its_settings():
    d = DriftDetector(window_episodes=2)
    assert not d.observe(math.nan) and d.seen == 0
    with pytest.raises(ValueError, match="drift window"):
        DriftDetector(window_episodes=0)
    with pytest.raises(ValueError, match="ratio must be > 1"):
        DriftDetector(ratio=1.0)


class _Backend:
    def __init__(self) -> None:
        self.events: list[tuple[str, str]] = []

    def log_event(self, kind: str, detail: str) -> None:
        self.events.append((kind, detail))


class _Env:
    def __init__(self) -> None:
        self.backend = _Backend()


def test_run_monitor_warns_in_the_fault_log_once_and_a_resumed_run_does_not_warn_again(caplog):
    from twin.monitor import Prediction

    errors = iter([1.0, 1.0, 5.0, 5.0, 5.0, 5.0])

    def predict(rec, params, rig) -> Prediction:
        return Prediction(0.5, next(errors))

    class Recorder:
        def detach(self):
            pass

        def recording(self):
            return None

    env = _Env()
    env.backend.rig = None
    mon = TwinMonitor(None, DriftDetector(window_episodes=2), predict=predict)
    rows = []
    for _ in range(6):
        cols = mon.end_episode(env, Recorder(), faulted=False)
        rows.append(dict(zip(COLUMNS, cols)))
    assert [r[COLUMNS[1]] for r in rows] == ["1", "1", "5", "5", "5", "5"]
    assert len(env.backend.events) == 1 and env.backend.events[0][0] == DRIFT_KIND
    assert "drifted" in caplog.text
    assert mon.end_episode(env, Recorder(), faulted=True) == ("", "")  # a faulted episode: no prediction
    resumed = TwinMonitor(None, DriftDetector(window_episodes=2))
    resumed.restore(rows + [{COLUMNS[1]: ""}])
    assert resumed.detector.warned_at == 4 and resumed.summary()["drift_warned_at"] == 4


def tiny(**kw) -> TrainConfig:
    base = dict(algo="td3", total_steps=60, exploration_steps=40, eval_every_episodes=100,
                checkpoint_every_episodes=2, final_test_steps=20, paper_test_steps=20, max_episode_steps=10,
                overlap_env=False, task_def="strict")
    base.update(kw)
    return TrainConfig(**base)


def test_on_the_twin_itself_the_prediction_is_exact_and_changes_nothing_the_run_computes(tmp_path: Path):
    plain, monitored = tmp_path / "plain", tmp_path / "monitored"
    assert train(Trainer(tiny(), plain, progress=False)) == 0
    assert train(Trainer(tiny(twin_monitor=True), monitored, progress=False)) == 0
    rows = read_csv(monitored / "train.csv")
    assert list(rows[0]) == list(TRAIN_COLUMNS) + list(COLUMNS)
    for r in rows:  # the replay of the twin's own episode: the same physics, the same commands
        assert float(r["twin_valve_rms_deg"]) < 0.5 and float(r["twin_joints_rms_step"]) < 1.0
    drop = ("wall_s", *COLUMNS)
    assert [{k: v for k, v in r.items() if k not in drop} for r in rows] == \
        [{k: v for k, v in r.items() if k != "wall_s"} for r in read_csv(plain / "train.csv")]
    assert (monitored / "final_test.csv").read_text() == (plain / "final_test.csv").read_text()
    summary = json.loads((monitored / "summary.json").read_text())
    assert summary["twin_monitor"]["episodes_predicted"] == len(rows)
    assert "twin_monitor" not in json.loads((plain / "summary.json").read_text())


def test_the_prediction_sees_a_twin_that_is_not_the_one_that_ran():
    import numpy as np

    from twin.monitor import Prediction, episode_recorder
    from twin.sim.backend import SimBackend

    rig_params = {"valve": {"frictionloss": {"value": 0.1, "unit": "N m"}},
                  "finger": {"plate_height_above_prongs": {"value": 150, "unit": "mm"}}}
    be = SimBackend(params=rig_params)  # "the rig": stiffer valve, frame 6 mm higher
    recorder = episode_recorder(be)
    be.home()
    be.reset_valve(30.0)
    rng = np.random.default_rng(0)
    for _ in range(6):
        be.move_joints(rng.uniform(be.rig.joint_min_deg, be.rig.joint_max_deg))
    recorder.detach()
    rec = recorder.recording()
    be.close()
    right = Prediction.of(rec, rig_params, be.rig)
    nominal = Prediction.of(rec, None, be.rig)
    assert right.joints_rms_step < 1.0 and right.valve_rms_deg < 0.5  # the twin of this rig predicts it
    assert nominal.joints_rms_step > 3 * max(right.joints_rms_step, 0.3)  # the nominal twin does not


def test_twin_monitor_refuses_lockstep_seeds(tmp_path: Path):
    from training.run.lockstep import run_seeds

    with pytest.raises(ValueError, match="--twin-monitor"):
        run_seeds([Trainer(tiny(twin_monitor=True, overlap_env=True, seed=s), tmp_path / str(s), progress=False)
                   for s in (1, 2)], progress=False)


def test_the_real_backend_writes_the_drift_warning_into_faults_csv(tmp_path: Path):
    from hardware.backend import DynamixelBackend
    from hardware.operator import NoOperator
    from hardware.virtual.rig import VirtualRig
    from hardware.virtual.world import KinematicWorld

    with VirtualRig(KinematicWorld()) as rig:
        be = DynamixelBackend(port=rig.port, fault_log=tmp_path, operator=NoOperator())
        try:
            be.log_event(DRIFT_KIND, "the rig has drifted; recalibrate")
        finally:
            be.close()
    rows = [r for r in read_csv(tmp_path / "faults.csv") if r["action"] == "warning"]
    assert [(r["kind"], r["detail"]) for r in rows] == [(DRIFT_KIND, "the rig has drifted; recalibrate")]
