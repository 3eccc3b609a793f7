"""Velocity control and the load / touch readings (beyond the paper) on the twin and the virtual rig."""

import itertools

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import twin
from hardware.operator import NoOperator
from hardware.virtual.rig import VirtualRig
from twin.control import velocity_command
from twin.observation import OBS_DIM, build_observation, canonical_observe, observation_dim
from twin.rig import RigConfig
from twin.servo_io import ServoIOWrapper

FAST = dict(reboot_interval_s=0.01, boot_grace_s=0.01, boot_timeout_s=1.0, operator=NoOperator())
OBSERVES = [(), ("load",), ("touch",), ("load", "touch")]


def test_observation_layout_follows_the_options():
    assert [observation_dim(o) for o in OBSERVES] == [19, 28, 22, 31]
    assert canonical_observe(("touch", "load")) == ("load", "touch") == canonical_observe("touch, load")
    with pytest.raises(ValueError, match="cannot observe 'force'.*valid: load, touch"):
        canonical_observe(("force",))
    loads = np.array([1023, -1023, 0, 512, -100, 0, 0, 0, 2000])
    touch = np.array([0.0, 0.5, 7.0])
    obs = build_observation(np.zeros(9), 90.0, 180.0, loads, touch)
    assert obs.shape == (31,)
    np.testing.assert_allclose(obs[OBS_DIM:OBS_DIM + 9], np.clip(loads / 1023, -1, 1), rtol=1e-6)
    np.testing.assert_allclose(obs[OBS_DIM + 9:], [0.0, 0.5, 1.0])  # / 1 N, clipped to [0, 1]


@pytest.mark.parametrize("control,observe", list(itertools.product(twin.control.CONTROL_MODES, OBSERVES)))
def test_specs_checkers_pass_for_every_combination(control, observe):
    env = twin.make_env("90", seed=3, control=control, observe=observe, max_episode_steps=4)
    try:
        assert env.observation_spec["observation"].shape == (observation_dim(observe),)
        check_env_specs(env, seed=3)
    finally:
        env.close()
    genv = gym.make(twin.gym_id("90", control), observe=observe, max_episode_steps=4).unwrapped
    try:
        assert genv.observation_space.shape == (observation_dim(observe),)
        check_env(genv, skip_render_check=True)
    finally:
        genv.close()


def test_gym_ids_name_the_control_mode():
    assert twin.gym_id("90", "velocity") == "GripperTwin/Valve90Velocity-v0"
    assert twin.gym_id("30-330", "velocity") == "GripperTwin/Valve30_330Velocity-v0"
    assert gym.spec("GripperTwin/Valve90_180_270Velocity-v0").kwargs == {"task": "90-180-270", "control": "velocity"}


def test_velocity_command_heads_for_the_limit_its_sign_points_to():
    rig = RigConfig()
    present = np.asarray(rig.home_step)
    a = np.array([1.0, -1.0, 0.5, -0.5, 0.0, 0.001, 2.0, -2.0, 0.0])
    goal, speed = velocity_command(a, present, rig)
    assert goal.tolist()[:4] == [rig.joint_max_step[0], rig.joint_min_step[1], rig.joint_max_step[2], rig.joint_min_step[3]]
    assert goal[4] == goal[5] - goal[5] + present[4] and goal[5] == present[5]  # 0 units: holds where it is
    assert speed.tolist() == [200, 200, 100, 100, 200, 200, 200, 200, 200]  # holding joints at the rig's limit
    with pytest.raises(ValueError, match="speed_limit_raw > 0"):
        velocity_command(a, present, RigConfig(speed_limit_raw=0))


def test_velocity_steps_move_by_speed_and_leave_the_pose_held():
    env = twin.make_env("90", seed=0, control="velocity")
    sim = env.backend.sim
    moved = []
    try:
        for fraction in (0.25, 0.5):
            env.reset()
            start = sim.joint_steps().copy()
            action = np.zeros(9)
            action[0] = fraction  # finger 1's base joint, at a fraction of the speed limit, towards its max
            env.episode.step(action)
            end = sim.joint_steps().copy()
            moved.append(end - start)
            sim.advance(2.0)  # nothing is commanded any more: the servos hold the pose they ended on
            assert np.abs(sim.joint_steps() - end).max() <= 2
        assert moved[0][0] > 20 and moved[1][0] == pytest.approx(2 * moved[0][0], rel=0.15)
        assert np.abs(moved[0][1:]).max() <= 3  # the joints at 0 held where they were
    finally:
        env.close()


class GoalRecorder(ServoIOWrapper):
    """Every goal and every position the backend's step sends and reads."""

    def __init__(self, inner, goals, reads):
        super().__init__(inner)
        self.goals, self.reads = goals, reads

    def write_goal_steps(self, goal_step):
        self.goals.append(np.array(goal_step))
        self.inner.write_goal_steps(goal_step)

    def read_joint_steps(self):
        steps = self.inner.read_joint_steps()
        self.reads.append(steps)
        return steps


def test_full_speed_into_every_limit_on_the_virtual_rig_passes_none():
    """The limit guard: on the rig's bus, no goal outside the joint limits, and no joint past them."""
    rig_cfg = RigConfig()
    lo, hi = np.asarray(rig_cfg.joint_min_step), np.asarray(rig_cfg.joint_max_step)
    with VirtualRig() as rig:
        env = twin.make_env("90", backend="real", seed=1, port=rig.port, control="velocity",
                            velocity_period_s=0.1, max_episode_steps=50, **FAST)
        goals, reads = [], []
        env.backend.add_io_wrapper(lambda io: GoalRecorder(io, goals, reads))
        try:
            env.reset()
            reached = {+1: np.zeros(9, bool), -1: np.zeros(9, bool)}
            for sign in (+1, -1, +1):
                for _ in range(6):
                    out = env.episode.step(np.full(9, float(sign)))
                    assert not out.fault
                    registers = np.array([s.peek("goal_position") for s in rig.servos[:9]])
                    assert (registers >= lo).all() and (registers <= hi).all()
                reached[sign] |= (reads[-1] >= hi - 15) if sign > 0 else (reads[-1] <= lo + 15)
        finally:
            env.close()
    g, r = np.array(goals), np.array(reads)
    assert (g >= lo).all() and (g <= hi).all(), "a goal outside the joint limits went out"
    assert (r >= lo - 1).all() and (r <= hi + 1).all(), "a joint passed its limit"
    # it was a real test: the middle and tip joints got to both of their limits (within 15 steps,
    # ~4 deg); the base joints' middle servos meet the base plate some 10 deg before theirs
    flexion = np.arange(9) % 3 != 0
    assert reached[+1][flexion].all() and reached[-1][flexion].all(), reached


def test_loads_come_in_one_sync_read_with_the_positions_on_the_rig():
    with VirtualRig() as rig:
        env = twin.make_env("90", backend="real", seed=2, port=rig.port, observe=("load",), max_episode_steps=3,
                            task_def="strict", **FAST)
        stats = env.backend.bus.stats
        try:
            td = env.reset()
            assert td["observation"].shape == (28,)
            before = dict(stats.transactions)
            env.backend.begin_step()  # readings kept from the last move are stale
            loads = env.backend.read_joint_loads()
            joints = env.backend.read_joints_deg()
            after = dict(stats.transactions)
            assert after["sync_read"] - before.get("sync_read", 0) == 1 and after.get("read", 0) == before.get("read", 0)
            expected = [rig.servo(sid).peek("present_load") for sid in env.backend.rig.joint_ids]
            assert loads.tolist() == twin.units.xl320_load_to_signed(expected).tolist()
            assert len(joints) == 9
            td["action"] = torch.zeros(9)
            td = env.step(td)["next"]
            obs = td["observation"].numpy()
            held = np.array([rig.servo(sid).peek("present_load") for sid in env.backend.rig.joint_ids])
            assert np.abs(obs[19:]).max() > 0  # the fingers hold their links up: some load is read
            assert np.allclose(obs[19:] * 1023, twin.units.xl320_load_to_signed(held), atol=0.6)
        finally:
            env.close()


def test_touch_on_the_rig_needs_a_reader_and_the_virtual_rig_has_one():
    with VirtualRig() as rig:
        with pytest.raises(ValueError, match="touch_reader=") as err:
            twin.make_env("90", backend="real", port=rig.port, observe=("touch",), **FAST)
        assert "next step" in str(err.value)
        env = twin.make_env("90", backend="real", seed=4, port=rig.port, observe=("touch",),
                            touch_reader=rig.touch_reader(), max_episode_steps=2, task_def="strict", **FAST)
        try:
            td = env.reset()
            assert td["observation"].shape == (22,)
            np.testing.assert_array_equal(rig.touch_reader().read_touch_n(), env.episode.touch_n)
        finally:
            env.close()


def test_touch_reads_the_fingertip_contacts_and_the_contact_reward_counts_them():
    env = twin.make_env("90", seed=0, observe=("touch",), reward_contact=3.0)
    plain = twin.make_env("90", seed=0)
    try:
        rng = np.random.default_rng(0)
        env.reset(), plain.reset()
        touched, extra = 0, []
        for _ in range(300):
            a = rng.uniform(-1, 1, 9)
            out, ref = env.episode.step(a), plain.episode.step(a)
            force = env.episode.touch_n
            np.testing.assert_array_equal(force, env.backend.sim.touch_n())
            assert (force >= 0).all()
            touched += bool((force > twin.sensing.TOUCH_CONTACT_N).any())
            extra.append(out.reward - ref.reward)
            assert out.reward - ref.reward == pytest.approx(3.0 * twin.sensing.contact_fraction(force))
            if out.terminated or out.truncated:
                env.episode.reset(), plain.episode.reset()
        assert touched > 0 and max(extra) > 0  # some steps end with a fingertip on the valve
    finally:
        env.close(), plain.close()


def _small_cfg(**kw):
    from training.config import TrainConfig

    base = dict(algo="td3", task="90", total_steps=60, exploration_steps=30, hidden_sizes=(32, 32),
                max_episode_steps=10, eval_every_episodes=100, checkpoint_every_episodes=2, final_test_steps=10, paper_test_steps=10,
                batch_size=16, updates_per_step=1, task_def="strict")
    base.update(kw)
    return TrainConfig(**base)


def test_velocity_with_loads_and_touch_trains_through_the_real_backend_on_the_virtual_rig(tmp_path):
    from training.io import read_csv
    from training.run.lockstep import train
    from training.run.loop import Trainer

    cfg = _small_cfg(backend="real", control="velocity", observe=("load", "touch"), reward_contact=0.5)
    with VirtualRig() as rig:
        def factory(c, fault_log):
            return twin.make_env(c.task, backend="real", seed=c.seed, port=rig.port, control=c.control,
                                 observe=c.observe, reward_contact=c.reward_contact, touch_reader=rig.touch_reader(),
                                 velocity_period_s=0.05, max_episode_steps=c.max_episode_steps,
                                 task_def=c.task_def, fault_log=fault_log, **FAST)

        trainer = Trainer(cfg, tmp_path / "run", progress=False, env_factory=factory)
        assert train(trainer) == 0
        assert trainer.obs_dim == 31 and trainer.buffer.layout.obs_dim == 31  # sizes from the env's spec
    rows = read_csv(tmp_path / "run" / "train.csv")
    assert sum(int(r["length"]) for r in rows) == 60
    assert len(read_csv(tmp_path / "run" / "final_test.csv")) >= 1


@pytest.mark.parametrize("control,observe", [("velocity", ()), ("position", ("load", "touch"))])
def test_the_cli_trains_each_option_on_the_twin(tmp_path, control, observe):
    import json

    from training.cli import main

    args = ["train", "--algo", "sac", "--task", "90", "--steps", "40", "--control", control, "--run-dir",
            str(tmp_path / "run"), "--no-progress", "--config", str(tmp_path / "c.toml")]
    if observe:
        args += ["--observe", ",".join(observe)]
    (tmp_path / "c.toml").write_text("exploration_steps = 20\nhidden_sizes = [32, 32]\nfinal_test_steps = 10\npaper_test_steps = 10\n"
                                     "batch_size = 16\nmax_episode_steps = 10\n")
    assert main(args) == 0
    config = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert config["control"] == control and config["observe"] == list(observe)
    other = "position" if control == "velocity" else "velocity"
    code = main(args[:8] + [other] + args[9:] + ["--resume"])
    assert code == 2  # resuming under another control mode is refused: a run's identity includes it


@pytest.mark.parametrize("world", ["mujoco", "kinematic"])
def test_the_virtual_rigs_xl320s_emulate_wheel_mode(world):
    """Control Mode 1 on the bus: Moving Speed turns the joint (bit 10 the direction), goals do nothing;
    the mode is EEPROM (torque off to write it) and survives a reboot; joint mode holds the pose again.
    The project's own velocity control stays in joint mode (twin/control.py); this is for code that does
    not, such as the lab's."""
    from hardware.protocol import ErrorNumber
    from hardware.virtual.rig import make_world

    w = make_world(world)
    servo = VirtualRig(world=w).servo(1)  # finger 1's base joint: 100..900, home 512
    reg = servo.table

    def write(key, value):
        r = reg[key]
        return servo.write(r.address, r.encode(value))

    def position():
        servo.refresh()
        return servo.peek("present_position")

    assert write("torque_enable", 1) == ErrorNumber.NONE
    assert write("operating_mode", 1) == ErrorNumber.ACCESS  # EEPROM is locked while torque is on
    assert write("moving_speed", 1500) == ErrorNumber.DATA_RANGE  # joint mode: 0..1023
    write("torque_enable", 0)
    assert write("operating_mode", 1) == ErrorNumber.NONE
    write("torque_enable", 1)
    start = position()
    assert write("moving_speed", 1024 + 200) == ErrorNumber.NONE  # CW at 20 %: towards lower positions
    w.advance(0.2)
    down = position()
    write("goal_position", 900)  # ignored in wheel mode
    w.advance(0.2)
    assert down < start - 20 and position() < down - 20
    write("moving_speed", 200)  # CCW
    w.advance(0.4)
    assert position() > down + 20
    write("moving_speed", 0)
    write("torque_enable", 0)
    write("operating_mode", 2)
    write("torque_enable", 1)
    held = position()
    w.advance(0.5)
    assert abs(position() - held) <= 2  # joint mode again: it holds where it was
    servo.boot()  # a REBOOT keeps the EEPROM's Control Mode
    assert servo.peek("operating_mode") == 2


def test_loads_on_the_virtual_rig_are_the_twins_for_a_build_that_is_not_nominal():
    """Present Load is the torque over the servo's own stall torque, in the twin and in the virtual
    rig's firmware alike, so a weakened build (an overlay) reads the same load on both."""
    from hardware.virtual.rig import make_world
    from twin.sim.io import SimServoIO

    weak = {"xl320": {"stall_torque": {"value": 0.312, "unit": "N m"}}}
    world = make_world("mujoco", params=weak)
    servo = VirtualRig(world=world).servo(2)  # finger 1's middle joint; it boots with torque off
    for key, value in (("torque_enable", 1), ("goal_position", 450)):  # a fast lift: the servo works hard
        servo.write(servo.table[key].address, servo.table[key].encode(value))
    world.advance(0.03)
    twin_loads = SimServoIO(world).read_joint_loads()
    servo.refresh()
    raw = servo.peek("present_load")
    assert twin.units.xl320_load_to_signed([raw])[0] == twin_loads[1] and abs(twin_loads[1]) > 100


def test_touch_sensors_over_a_local_socket_reach_the_real_backend():
    """hardware.touch: a TouchServer on 127.0.0.1 serves a reader (here the virtual rig's twin); the
    real backend reads it with touch_port=; a server that goes away is a fault, not a crash."""
    from hardware.touch import TouchClient, TouchFault, TouchServer

    with VirtualRig() as rig, TouchServer(rig.touch_reader()) as server:
        assert server.address[0] == "127.0.0.1"
        env = twin.make_env("90", backend="real", seed=4, port=rig.port, observe=("touch",), touch_port=server.port,
                            max_episode_steps=2, task_def="strict", **FAST)
        try:
            td = env.reset()
            assert td["observation"].shape == (22,)
            np.testing.assert_array_equal(env.episode.touch_n, rig.touch_reader().read_touch_n())
            port = server.port
        finally:
            env.close()
    client = TouchClient(port)
    with pytest.raises(TouchFault, match=f"127.0.0.1:{port}"):
        client.read_touch_n()  # the server is gone
    with pytest.raises(ValueError, match="touch_port"):
        TouchClient(0)


def test_the_velocity_period_is_a_recorded_setting_and_each_step_runs_it(tmp_path, capsys):
    import json

    from training.cli import main
    from training.config import TrainConfig
    from training.run.env_factory import default_env_factory

    covered = {}
    for period_s in (0.25, 0.5):
        env = default_env_factory(TrainConfig(control="velocity", velocity_period_s=period_s).resolved(), None)
        try:
            env.reset()
            sim = env.backend.sim
            t0 = sim.time_s
            env.episode.step(np.full(9, 0.5))
            covered[period_s] = sim.time_s - t0
        finally:
            env.close()
    # the speeds run for the period, then one control tick or so for the hold and the poll that end the step
    assert covered[0.5] - covered[0.25] == pytest.approx(0.25, abs=0.02)
    assert 0.25 <= covered[0.25] < 0.35

    (tmp_path / "c.toml").write_text("exploration_steps = 20\nhidden_sizes = [32, 32]\nfinal_test_steps = 10\npaper_test_steps = 10\n"
                                     "batch_size = 16\nmax_episode_steps = 10\n")
    args = ["train", "--algo", "td3", "--task", "90", "--steps", "20", "--control", "velocity", "--no-progress",
            "--config", str(tmp_path / "c.toml"), "--run-dir", str(tmp_path / "run")]
    assert main(args + ["--velocity-period", "0.25"]) == 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["config"]["velocity_period_s"] == 0.25
    with pytest.raises(SystemExit) as exc:
        main(args[:-1] + [str(tmp_path / "other"), "--velocity-period", "0"])
    assert exc.value.code == 2 and "--velocity-period: expected seconds > 0 and <= 10, got '0'" in capsys.readouterr().err


@pytest.mark.parametrize("period", ["-1", "0", "1e9", "nan", "x"])
def test_a_velocity_period_out_of_bounds_is_refused_naming_the_bounds(tmp_path, capsys, period):
    """issue 45, item 15: 1e9 s ran for months with no output; -1 said ">= 0" though 0 is refused."""
    from training.cli import main

    (tmp_path / "file").write_text("")  # a --run-dir no run can use: were the period let through, it stops there
    with pytest.raises(SystemExit) as exc:
        main(["train", "--control", "velocity", "--velocity-period", period, "--run-dir", str(tmp_path / "file")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and f"--velocity-period: expected seconds > 0 and <= 10, got '{period}'" in err


def test_a_velocity_period_in_a_file_or_gym_make_is_checked_in_words(tmp_path, capsys):
    import gymnasium as gym

    from training.cli import build_parser
    from training.commands import config_from_args
    from training.config import TrainConfig

    for bad in ("0.5", 1e9):  # a string was a TypeError deep in the env; 1e9 ran for months
        with pytest.raises(ValueError, match="velocity_period_s"):
            gym.make("GripperTwin/Valve90Velocity-v0", velocity_period_s=bad)
        with pytest.raises(ValueError, match="velocity_period_s"):
            TrainConfig(control="velocity", velocity_period_s=bad)
    (tmp_path / "long.toml").write_text("control = \"velocity\"\nvelocity_period_s = 1e9\n")
    with pytest.raises(ValueError, match="velocity_period_s"):  # settled before anything runs (main: exit 2)
        config_from_args(build_parser().parse_args(["train", "--config", str(tmp_path / "long.toml")]))


def test_a_velocity_period_under_position_control_is_warned_about(tmp_path, capsys):
    """Recorded in config.json but it moves nothing: said before the run starts."""
    from training.cli import main

    (tmp_path / "file").write_text("")  # a --run-dir that is a file: the run stops right after the warning
    assert main(["train", "--velocity-period", "2", "--run-dir", str(tmp_path / "file"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "warning: velocity_period_s = 2 is read only with --control velocity" in err
    assert main(["train", "--control", "velocity", "--velocity-period", "2", "--run-dir", str(tmp_path / "file"),
                 "--no-progress"]) == 2
    assert "warning" not in capsys.readouterr().err
