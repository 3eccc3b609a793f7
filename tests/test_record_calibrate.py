"""Recording a rig poll by poll, replaying it in the twin, and calibrating the twin from it."""

import json
from pathlib import Path

import numpy as np
import pytest

from hardware.backend import DynamixelBackend
from hardware.operator import NoOperator
from hardware.virtual.rig import VirtualRig
from twin.backend import BackendClosedError
from twin.calibrate import calibrate
from twin.recording import POLLS_NAME, PollRecorder, Recording, excite, recording_meta, replay, replay_error
from twin.sim.backend import SimBackend

# A "rig" that is not the nominal twin: valve friction x2.5, servos 20 % weaker.
RIG = {"valve": {"frictionloss": {"value": 0.015, "unit": "N m"}},
       "xl320": {"stall_torque": {"value": 0.312, "unit": "N m"}}}


def record_sim(out: Path, duration_s: float, params=None) -> Recording:
    be = SimBackend(params=params)
    rec = PollRecorder().attach(be)
    excite(be, duration_s)
    rec.detach()
    recording = rec.recording(recording_meta(be, "sim", "complete", params))
    recording.save(out)
    be.close()
    return recording


def test_a_recording_replays_in_the_twin_to_the_servos_resolution(tmp_path):
    rec = record_sim(tmp_path / "rec", 12.0)
    again = Recording.load(tmp_path / "rec")
    assert again.joint_step.shape == (len(again.joint_t), 9) and len(again.goal_t) > 20
    assert len(again.valve_t) > len(again.joint_t)  # a reading at every poll, and the resets' and spin-downs' own
    assert len(again.torque_t) >= 2 and set(again.torque_on.tolist()) == {0, 1}
    assert again.joint_load.shape == (len(again.joint_t), 9) and np.abs(again.joint_load).max() > 50  # loads, signed
    assert np.abs(again.joint_load).max() <= 1023
    meta = json.loads((tmp_path / "rec" / "meta.json").read_text())
    assert meta["clock"] == "simulated time" and meta["polls"] == len(rec.joint_t) and meta["rig"]["joint_ids"]
    err = replay_error(again, replay(again))
    assert err["joints_rms_step"] < 0.35  # what rounding to whole steps leaves (1/sqrt(12) = 0.29)
    assert err["valve_rms_deg"] < 0.1
    other = replay_error(again, replay(again, RIG))
    assert other["joints_rms_step"] > 3 * err["joints_rms_step"] or other["valve_rms_deg"] > 1.0  # the replay sees a build


@pytest.mark.heavy
def test_calibration_recovers_a_rig_that_is_not_the_nominal_twin(tmp_path):
    record_sim(tmp_path / "rec", 25.0, RIG)
    result = calibrate([tmp_path / "rec"], ["valve.frictionloss", "xl320.stall_torque"], max_iters=15)
    got = {f.key: f for f in result.fitted}
    assert got["valve.frictionloss"].value_si == pytest.approx(0.015, rel=0.15)
    assert got["xl320.stall_torque"].value_si == pytest.approx(0.312, rel=0.15)
    assert all(f.identifiable for f in result.fitted)
    before, after = result.error_before[0], result.error_after[0]
    assert after["joints_rms_step"] <= 0.5 * before["joints_rms_step"]
    assert after["valve_rms_deg"] <= 0.5 * before["valve_rms_deg"]
    written = result.write(tmp_path / "calibrated.toml")
    assert [p.suffix for p in written] == [".toml", ".json", ".png"] and written[2].stat().st_size > 20_000
    from twin.sim.overlay import ParamOverlay

    overlay = ParamOverlay.load(tmp_path / "calibrated.toml")  # usable as --params
    assert overlay.overrides["valve.frictionloss"].si == pytest.approx(got["valve.frictionloss"].value_si, rel=1e-5)


def test_calibrate_and_record_commands_check_their_input(tmp_path, capsys):
    from training.cli import main

    assert main(["calibrate", str(tmp_path / "nothing"), "--out", str(tmp_path / "c.toml")]) == 2
    assert "holds no recording" in capsys.readouterr().err
    record_sim(tmp_path / "rec", 3.0)
    assert main(["calibrate", str(tmp_path / "rec"), "--out", str(tmp_path / "c.toml"), "--fit", "finger.base_to_middle"]) == 2
    assert "cannot fit finger.base_to_middle" in capsys.readouterr().err
    assert main(["record", "--backend", "sim", "--port", "/dev/ttyUSB0", "--out", str(tmp_path / "r")]) == 2
    assert main(["record", "--backend", "sim", "--duration", "2", "--out", str(tmp_path / "r2")]) == 0
    assert (tmp_path / "r2" / POLLS_NAME).is_file()


def test_a_recording_on_the_rig_ends_cleanly_on_a_fault_with_what_it_has(tmp_path, monkeypatch, capsys):
    import twin.backend
    from training.cli import main

    made = []

    def fast_backend(name, rig=None, **options):  # the command's backend, with recovery that gives up fast
        be = DynamixelBackend(rig=rig, operator=NoOperator(), reboot_interval_s=0.01, boot_grace_s=0.01,
                              boot_timeout_s=0.05, max_recovery_attempts=1, **options)
        made.append(be)
        return be

    monkeypatch.setattr(twin.backend, "make_backend", fast_backend)
    with VirtualRig(faults="vanish=4@6:30") as rig:  # servo 4 goes for good at the 6th goal write
        code = main(["record", "--port", rig.port, "--out", str(tmp_path / "rec"), "--duration", "60"])
    err = capsys.readouterr().err
    assert code == 3 and "saving what was recorded" in err
    rec = Recording.load(tmp_path / "rec")
    assert len(rec.goal_t) >= 5 and len(rec.joint_t) > 10
    meta = json.loads((tmp_path / "rec" / "meta.json").read_text())
    assert meta["ended"].startswith("stopped by a fault") and meta["clock"] == "wall time"
    assert made[0].closed


def test_the_rig_recording_has_what_the_sim_recording_has(tmp_path):
    with VirtualRig() as rig:
        be = DynamixelBackend(port=rig.port, operator=NoOperator())
        rec = PollRecorder().attach(be)
        be.home()
        be.reset_valve(90.0)
        rec.detach()
        recording = rec.recording()
        be.close()
    assert len(recording.goal_t) == 2 and len(recording.joint_t) >= 2 and len(recording.valve_t) > len(recording.joint_t)
    assert recording.joint_load.shape == (len(recording.joint_t), 9)  # Present Load by Sync Read at each poll
    assert np.all(np.diff(recording.joint_t) > 0)
    assert be.io is be.rig_io  # detach took the recorder off the I/O again
    with pytest.raises(BackendClosedError):
        be.home()


@pytest.mark.heavy
def test_evaluate_renders_a_video_in_sim_and_of_a_rig_through_its_poll_log(tmp_path):
    import imageio.v3 as iio

    from training.cli import main

    cfg = tmp_path / "small.toml"
    cfg.write_text("total_steps = 12\nexploration_steps = 12\nmax_episode_steps = 6\nfinal_test_steps = 0\npaper_test_steps = 0\n"
                   "hidden_sizes = [8, 8]\noverlap_env = false\n")
    assert main(["train", "--config", str(cfg), "--run-dir", str(tmp_path / "run"), "--no-progress"]) == 0
    sim_video = tmp_path / "sim.mp4"
    assert main(["evaluate", str(tmp_path / "run"), "--steps", "6", "--video", str(sim_video), "--video-seconds", "2"]) == 0
    frames = list(iio.imiter(sim_video))
    assert 10 <= len(frames) <= 21 and frames[0].shape == (360, 480, 3)  # 10 per second of the twin's time, capped
    assert frames[0].std() > 5  # a picture, not a blank
    rig_video = tmp_path / "rig.mp4"
    with VirtualRig(realtime=True) as rig:  # wall-clock physics: the poll log's times are the rig's
        assert main(["evaluate", str(tmp_path / "run"), "--steps", "6", "--backend", "real", "--port", rig.port,
                     "--video", str(rig_video), "--video-seconds", "2"]) == 0
    assert 10 <= len(list(iio.imiter(rig_video))) <= 21
    assert main(["evaluate", str(tmp_path / "run"), "--video", str(tmp_path / "x.avi")]) == 2


def test_log_polls_writes_every_episodes_poll_log_for_calibrate(tmp_path):
    from training.cli import main

    cfg = tmp_path / "small.toml"
    cfg.write_text("total_steps = 12\nexploration_steps = 12\nmax_episode_steps = 6\nfinal_test_steps = 6\npaper_test_steps = 6\n"
                   "hidden_sizes = [8, 8]\neval_every_episodes = 100\n")
    assert main(["train", "--log-polls", "--config", str(cfg), "--run-dir", str(tmp_path / "run"), "--no-progress"]) == 0
    logs = sorted(p.name for p in (tmp_path / "run" / "polls").iterdir())
    paper = [name for name in logs if name.startswith("paper-test-")]  # the paper's test: its episodes too
    assert [name for name in logs if name not in paper] == ["test-000000", "train-000000", "train-000001"]
    assert len(paper) == len((tmp_path / "run" / "paper_test.csv").read_text().splitlines()) - 1 >= 1
    rec = Recording.load(tmp_path / "run" / "polls" / "train-000001")
    assert len(rec.goal_t) >= 6 + 2  # homing (lift, swing) and six steps
    assert replay_error(rec, replay(rec))["joints_rms_step"] < 0.35  # the twin replays its own episode
    assert main(["evaluate", str(tmp_path / "run"), "--steps", "6", "--log-polls"]) == 0
    assert (tmp_path / "run" / "polls" / "evaluate-sim" / "test-000000" / POLLS_NAME).is_file()


def test_log_polls_with_randomisation_records_the_episodes_own_twin(tmp_path):
    from training.cli import main

    cfg = tmp_path / "small.toml"
    cfg.write_text("total_steps = 12\nexploration_steps = 12\nmax_episode_steps = 6\nfinal_test_steps = 0\npaper_test_steps = 0\n"
                   "hidden_sizes = [8, 8]\neval_every_episodes = 100\n")
    assert main(["train", "--log-polls", "--randomize", "default", "--config", str(cfg),
                 "--run-dir", str(tmp_path / "run"), "--no-progress"]) == 0
    for name in ("train-000000", "train-000001"):
        rec = Recording.load(tmp_path / "run" / "polls" / name)
        assert len(rec.goal_t) >= 6 + 2  # the randomised episode's own commands were logged


def test_loads_replay_in_the_twin_and_join_the_residual_on_request(tmp_path):
    from twin.calibrate import _residual

    rec = record_sim(tmp_path / "rec", 6.0)
    rep = replay(rec)
    assert rep.joint_load.shape == rec.joint_load.shape
    err = replay_error(rec, rep)
    assert err["loads_rms"] < 1.0  # the recorded loads are the same twin's, rounded to whole units
    assert replay_error(rec, replay(rec, RIG))["loads_rms"] > 5 * err["loads_rms"]  # weaker servos read higher
    plain, with_loads = _residual(rec, None), _residual(rec, None, use_loads=True)
    assert len(with_loads) == len(plain) + rec.joint_load.size
    rec.joint_load = rec.joint_load[:0]
    rec.load_t = rec.load_t[:0]
    rec.save(tmp_path / "no-loads")
    with pytest.raises(ValueError, match="holds no loads"):
        calibrate([tmp_path / "no-loads"], ["xl320.kp"], use_loads=True)


def test_a_velocity_run_s_poll_log_keeps_its_speed_writes_and_replays_to_resolution(tmp_path):
    """Velocity control changes Moving Speed every step; a poll log without those writes would replay
    every move at the rig's speed limit."""
    import twin as twin_pkg

    env = twin_pkg.make_env("90", seed=3, control="velocity")
    recorder = PollRecorder().attach(env.backend)
    rng = np.random.default_rng(3)
    env.episode.reset()
    for _ in range(6):
        env.episode.step(rng.uniform(-0.6, 0.6, 9))
    recorder.detach()
    rec = recorder.recording(recording_meta(env.backend, "sim", "complete"))
    env.close()
    rec.save(tmp_path / "rec")
    again = Recording.load(tmp_path / "rec")
    assert again.speed_raw.shape == (len(again.speed_t), 9) and len(again.speed_t) >= 12  # 2 per step
    assert len(set(map(tuple, again.speed_raw.tolist()))) > 2  # the speeds changed with the actions
    assert replay_error(again, replay(again))["joints_rms_step"] < 0.35
