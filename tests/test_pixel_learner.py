"""The DrQ-v2-style pixel learner (training.algorithms.drqv2): shapes, the random shift, what trains
the encoder, checkpoints, the seed axis (SeedLoop), and learning a toy whose answer only the
picture shows."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from training.algorithms.drqv2 import DrQv2Agent, Encoder, PixelSpec, random_shift
from training.algorithms.image_replay import ImageReplay
from training.algorithms.learner import SeedLoop, make_learner
from training.config import TrainConfig

OBS, ACT = 19, 9


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: small convolutions gain nothing from a second, and on a machine whose
    cores are busy two threads wait on each other (measured here: 30x slower updates)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def config(seed: int = 0, **kw) -> TrainConfig:
    return TrainConfig(algo="drqv2", observe=("pixels",), seed=seed, hidden_sizes=(32, 32), **kw).resolved()


def agent(seed: int = 0, spec: PixelSpec | None = None, **kw) -> DrQv2Agent:
    torch.manual_seed(seed)
    return DrQv2Agent(config(seed, **kw), OBS, ACT, torch.Generator().manual_seed(seed), spec)


def replay(side: int, k: int = 1, steps: int = 40, seed: int = 0) -> ImageReplay:
    """Random pictures in 10-step episodes."""
    g = torch.Generator().manual_seed(seed)
    buf = ImageReplay(1000, OBS, ACT, torch.Generator().manual_seed(seed + 1), frame_shape=(side, side, 3), frame_stack=k)

    def obs() -> TensorDict:
        return TensorDict({"pixels": torch.randint(0, 256, (side, side, 3), dtype=torch.uint8, generator=g),
                           "observation": torch.rand(OBS, generator=g) * 2 - 1}, [])

    for t in range(steps):
        if t % 10 == 0:
            buf.begin_episode()
            o = obs()
        n = obs()
        buf.add(o, torch.rand(ACT, generator=g) * 2 - 1, float(torch.rand((), generator=g)), n, t % 10 == 9)
        o = n
    return buf


SMALL = PixelSpec(side=20, state=("joints", "goal"))


def test_shapes_84_pixels_frame_stack_and_state() -> None:
    spec = PixelSpec(frame_stack=3, state=("joints", "goal"))
    enc = Encoder(spec)
    assert enc.trunk[0].in_features == 32 * 35 * 35  # DrQ-v2's 84 -> 41 -> 39 -> 37 -> 35, 32 filters
    assert enc(torch.zeros(5, 84, 84, 9, dtype=torch.uint8)).shape == (5, 50)
    a = agent(spec=spec)
    assert a.actor.module[0].in_features == 50 + 9 + 1  # features, the joints, the goal
    obs = replay(84, k=3, steps=12).policy_inputs(6)
    assert obs["pixels"].shape == (6, 84, 84, 9)
    assert a.policy(obs).shape == (6, ACT) and a.q_of_policy(obs).shape == (6,)
    act = a.act(obs[0], explore=True)
    assert act.shape == (ACT,) and bool((act.abs() <= 1).all())
    assert a.random_action().shape == (ACT,)
    with pytest.raises(ValueError, match="pixel state"):
        PixelSpec(state=("valve",))


def test_random_shift_is_a_replicate_padded_crop_and_seeded() -> None:
    g = torch.Generator().manual_seed(0)
    px = torch.randint(0, 256, (64, 12, 12, 3), dtype=torch.uint8, generator=g)
    out = random_shift(px, 4, torch.Generator().manual_seed(7))
    assert out.shape == px.shape and out.dtype == torch.uint8
    padded = torch.nn.functional.pad(px.permute(0, 3, 1, 2).float(), (4, 4, 4, 4), mode="replicate").permute(0, 2, 3, 1)
    offsets = []
    for n in range(px.shape[0]):
        found = [(dy, dx) for dy in range(9) for dx in range(9)
                 if torch.equal(padded[n, dy:dy + 12, dx:dx + 12].to(torch.uint8), out[n])]
        assert len(found) == 1  # exactly one crop of the padded picture
        offsets.append(found[0])
    assert len(set(offsets)) > 20 and sum(o != (4, 4) for o in offsets) > 50  # it shifts, by many offsets
    assert torch.equal(out, random_shift(px, 4, torch.Generator().manual_seed(7)))  # seeded
    assert not torch.equal(out, random_shift(px, 4, torch.Generator().manual_seed(8)))


def test_updates_shift_obs_and_next_obs_with_the_agents_generator() -> None:
    a, b = agent(spec=SMALL), agent(spec=SMALL)
    rows = replay(20).sample(1, 8)
    mirror = torch.Generator()
    mirror.set_state(a.aug_gen.get_state())
    for key in ("pixels", "next_pixels"):  # the obs and the next obs, each shifted with its own draws
        random_shift(rows[0][key], 4, mirror)
    a.update(rows)
    assert torch.equal(a.aug_gen.get_state(), mirror.get_state())
    b.aug_gen.manual_seed(12345)  # other shifts, the same everything else
    b.update(rows)
    assert not torch.equal(a.encoder.trunk[0].weight, b.encoder.trunk[0].weight)


def test_the_critic_trains_the_encoder_and_the_actor_does_not() -> None:
    a = agent(spec=SMALL)  # policy_delay 1: an actor update follows every critic update
    calls = []
    a.encoder.trunk[0].weight.register_hook(lambda grad: calls.append(1))
    before = a.encoder.trunk[0].weight.detach().clone()
    actor_before = a.policy_fingerprint()[-ACT:].clone()
    a.update(replay(20).sample(3, 8))
    assert len(calls) == 3  # one gradient per update: the critic's, none from the actor's loss
    assert not torch.equal(a.encoder.trunk[0].weight, before)
    assert not torch.equal(a.policy_fingerprint()[-ACT:], actor_before)  # the actor did update
    assert set(a.last_losses) == {"loss_qvalue", "loss_actor"}


def test_the_critic_loss_is_the_configs() -> None:
    """`critic_loss` reaches the pixel learner's TD3 loss as it reaches the other learners'."""
    rows = replay(20).sample(2, 8)
    l2, huber = agent(0, spec=SMALL), agent(0, spec=SMALL, critic_loss="smooth_l1")
    assert (l2.loss.loss_function, huber.loss.loss_function) == ("l2", "smooth_l1")
    assert torch.equal(l2.policy_fingerprint(), huber.policy_fingerprint())  # the same start
    l2.update(rows)
    huber.update(rows)
    assert not torch.equal(l2.last_losses["loss_qvalue"], huber.last_losses["loss_qvalue"])


def test_state_round_trip_then_identical_updates() -> None:
    buf = replay(20)
    a = agent(0, spec=SMALL)
    a.update(buf.sample(2, 8))
    b = agent(1, spec=SMALL)  # other weights and generators, all replaced by a's
    b.load_state_dict(a.state_dict())
    rows = buf.sample(3, 8)
    a.update(rows)
    b.update(rows)
    assert torch.equal(a.policy_fingerprint(), b.policy_fingerprint())
    sa, sb = a.state_dict(), b.state_dict()
    for key in ("encoder",):
        assert all(torch.equal(sa[key][k], sb[key][k]) for k in sa[key])
    assert all(torch.equal(sa["loss"][k], sb["loss"][k]) for k in sa["loss"])
    obs = buf.policy_inputs(1)[0]
    assert torch.equal(a.act(obs, explore=True), b.act(obs, explore=True))
    flat = a.policy_fingerprint()
    c = agent(2, spec=SMALL)
    c.load_policy(flat)
    assert torch.equal(c.policy(buf.policy_inputs(4)), a.policy(buf.policy_inputs(4)))
    with pytest.raises(ValueError, match="sees"):
        agent(0, spec=PixelSpec(side=20)).load_state_dict(a.state_dict())


def test_config_pairs_pictures_with_a_learner_that_reads_them() -> None:
    with pytest.raises(ValueError, match="add --observe pixels"):
        TrainConfig(algo="drqv2").resolved()
    with pytest.raises(ValueError, match="--algo drqv2"):
        TrainConfig(algo="td3", observe=("pixels",)).resolved()
    with pytest.raises(ValueError, match=r"pixel_state must be one of joints, goal, got \('valve',\)"):
        TrainConfig(algo="drqv2", observe=("pixels",), pixel_state=("valve",)).resolved()
    assert PixelSpec.of(config(pixel_state=("joints", "goal"))).state_dim == 10


def test_the_seed_axis_by_name_each_seed_as_alone() -> None:
    cfgs = [TrainConfig(algo="drqv2", observe=("pixels",), seed=s, hidden_sizes=(32, 32), pixel_state=("goal",))
            for s in (3, 4)]
    learner = make_learner(cfgs, OBS, ACT)
    alone = make_learner(cfgs[1:], OBS, ACT)
    assert isinstance(learner, SeedLoop) and isinstance(learner.seed_agent(0), DrQv2Agent)
    assert learner.seed_agent(0).spec.state == ("goal",)
    buf = replay(84, steps=12)
    rows = [buf.sample(1, 4), buf.sample(1, 4)]
    learner.update(torch.stack(rows))
    alone.update(torch.stack(rows[1:]))
    assert torch.equal(learner.seed_agent(1).policy_fingerprint(), alone.seed_agent(0).policy_fingerprint())
    obs = torch.stack([buf.policy_inputs(1)[0]] * 2)
    assert learner.act(obs, explore=False).shape == (2, ACT)
    with pytest.raises(ValueError, match="seeds' batches"):
        learner.update(rows[0])
    fresh = make_learner(cfgs[:1], OBS, ACT)
    fresh.load_seed(0, learner.state_of(0))
    assert torch.equal(fresh.seed_agent(0).policy_fingerprint(), learner.seed_agent(0).policy_fingerprint())


def toy(n: int, g: torch.Generator, side: int = 20) -> tuple[torch.Tensor, torch.Tensor]:
    """Pictures that show a bright block on the left (side -1) or right (+1), in noise; the
    vector observation says nothing."""
    s = torch.randint(0, 2, (n,), generator=g) * 2 - 1
    px = torch.randint(0, 60, (n, side, side, 3), dtype=torch.uint8, generator=g)
    for i in range(n):
        cols = slice(0, side // 2) if s[i] < 0 else slice(side // 2, side)
        px[i, 4:side - 4, cols] = 230
    return px, s


def test_learns_a_toy_that_only_the_picture_answers() -> None:
    """One-step episodes, reward a[0] * side: the return is the picture's to tell (the vector is
    zeros and the learner reads no state). A blind policy scores 50 %."""
    g = torch.Generator().manual_seed(0)
    spec = PixelSpec(side=20)
    a = agent(0, spec=spec, actor_lr=1e-3, critic_lr=1e-3)
    buf = ImageReplay(2000, OBS, ACT, torch.Generator().manual_seed(1), frame_shape=(20, 20, 3))
    zeros = torch.zeros(OBS)
    px, side = toy(400, g)
    for i in range(400):
        act = torch.rand(ACT, generator=g) * 2 - 1
        buf.begin_episode()
        buf.add({"pixels": px[i], "observation": zeros}, act, float(act[0] * side[i]),
                {"pixels": px[(i + 1) % 400], "observation": zeros}, True)
        buf.end_episode()
    test_px, test_side = toy(200, g)
    obs = TensorDict({"pixels": test_px, "observation": zeros.expand(200, OBS)}, [200])
    before = float((torch.sign(a.policy(obs)[:, 0]) == test_side).float().mean())
    for _ in range(15):  # 150 updates; it learns the toy within ~40 (three seeds, measured)
        a.update(buf.sample(10, 32))
    accuracy = float((torch.sign(a.policy(obs)[:, 0]) == test_side).float().mean())
    assert before <= 0.7 and accuracy >= 0.9, (before, accuracy)
