"""The image replay (training.algorithms.image_replay): each frame stored once, the next frame of a
transition the frame its step ended on, episode ends never crossed, stacks clamped at episode
starts, rollback, checkpoints and seeded sampling."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from training.algorithms.image_replay import ImageReplay

SIDE, OBS, ACT = 6, 4, 2


def frame_of(fid: int) -> TensorDict:
    """An observation whose picture and vector both carry the frame's id (id = r + 256 g)."""
    px = torch.zeros(SIDE, SIDE, 3, dtype=torch.uint8)
    px[..., 0], px[..., 1] = fid % 256, fid // 256
    return TensorDict({"pixels": px, "observation": torch.full((OBS,), float(fid))}, [])


def ids(pixels: torch.Tensor) -> torch.Tensor:
    """The frame ids in pictures (..., H, W, k*3): (..., k), oldest first."""
    p = pixels[..., 0, 0, :].long()
    return p[..., 0::3] + 256 * p[..., 1::3]


def fill(buf: ImageReplay, lengths: list[int], terminal_every: int = 2) -> list[list[int]]:
    """Episodes of `lengths` steps, frame ids counting up; returns each episode's frame ids."""
    episodes, fid = [], 0
    for e, n in enumerate(lengths):
        buf.begin_episode()
        frames = [fid]
        obs = frame_of(fid)
        for t in range(n):
            fid += 1
            nxt = frame_of(fid)
            buf.add(obs, torch.full((ACT,), float(fid)), float(fid), nxt, e % terminal_every == 0 and t == n - 1)
            frames.append(fid)
            obs = nxt
        buf.end_episode()
        fid += 1
        episodes.append(frames)
    return episodes


def truth(episodes: list[list[int]], k: int) -> dict[int, tuple[tuple[int, ...], tuple[int, ...]]]:
    """next frame id -> (obs stack ids, next stack ids), stacks clamped at the episode's first frame."""
    out = {}
    for frames in episodes:
        for t in range(1, len(frames)):
            def stack(j: int) -> tuple[int, ...]:
                return tuple(frames[max(0, j - i)] for i in reversed(range(k)))
            out[frames[t]] = (stack(t - 1), stack(t))
    return out


def test_frames_stored_once_and_transitions_count() -> None:
    buf = ImageReplay(10_000, OBS, ACT, torch.Generator().manual_seed(0), frame_shape=(SIDE, SIDE, 3))
    lengths = [5, 1, 7, 3]
    fill(buf, lengths)
    assert len(buf) == sum(lengths)  # transitions
    assert buf.size == sum(lengths) + len(lengths)  # frames: one per step and one reset frame per episode
    stored = ids(buf._store["frame"][: buf.size].reshape(buf.size, SIDE, SIDE, 3)).reshape(-1).tolist()
    assert sorted(stored) == sorted(set(stored))  # no frame twice
    assert buf._store["frame"].shape[1:] == (SIDE, SIDE, 3) and buf._store["frame"].dtype == torch.uint8


@pytest.mark.parametrize("k", [1, 3])
# 23, 25: the ring wraps; at 23 the oldest slot is a reset frame, at 25 the middle of an episode
@pytest.mark.parametrize("capacity", [10_000, 23, 25])
def test_next_frames_and_stacks_across_episode_ends(k: int, capacity: int) -> None:
    buf = ImageReplay(capacity, OBS, ACT, torch.Generator().manual_seed(1), frame_shape=(SIDE, SIDE, 3),
                      frame_stack=k)
    episodes = fill(buf, [4, 1, 6, 2, 5, 3, 1, 7])
    want = truth(episodes, k)
    slots = buf.sampleable()
    b = buf.gather(slots, 1)[0]
    got_next = ids(b["next_pixels"])[:, -1].tolist()
    for i, nid in enumerate(got_next):
        obs_ids, next_ids = want[nid]  # a KeyError: a pair that is no transition (across an episode end)
        assert tuple(ids(b["pixels"])[i].tolist()) == obs_ids
        assert tuple(ids(b["next_pixels"])[i].tolist()) == next_ids
        assert b["observation"][i, 0] == obs_ids[-1] and b["next_observation"][i, 0] == nid
        assert b["action"][i, 0] == nid and b["reward"][i, 0] == nid
    if capacity == 10_000:
        assert sorted(got_next) == sorted(want)  # every transition sampleable
    else:
        held = set(ids(buf._store["frame"][: buf.size]).reshape(-1).tolist())
        # every transition whose frames are all still held, and only those, is sampleable
        whole = {n for n, (o, nx) in want.items() if set(o) | set(nx) <= held}
        assert set(got_next) == whole and len(whole) > 0


def test_terminated_flags_follow_their_step() -> None:
    buf = ImageReplay(100, OBS, ACT, torch.Generator().manual_seed(2), frame_shape=(SIDE, SIDE, 3))
    episodes = fill(buf, [3, 2], terminal_every=2)  # episode 0 ends terminated, episode 1 truncated
    b = buf.gather(buf.sampleable(), 1)[0]
    nxt = ids(b["next_pixels"])[:, 0].tolist()
    term = {n: bool(t) for n, t in zip(nxt, b["terminated"][:, 0].tolist())}
    assert term == {1: False, 2: False, 3: True, 5: False, 6: False}
    assert episodes == [[0, 1, 2, 3], [4, 5, 6]]


def test_an_episode_must_continue_from_its_last_frame() -> None:
    buf = ImageReplay(100, OBS, ACT, torch.Generator().manual_seed(3), frame_shape=(SIDE, SIDE, 3))
    buf.begin_episode()
    buf.add(frame_of(0), torch.zeros(ACT), 0.0, frame_of(1), False)
    with pytest.raises(ValueError, match="begin_episode"):
        buf.add(frame_of(5), torch.zeros(ACT), 0.0, frame_of(6), False)


def test_rollback_restores_overwritten_slots() -> None:
    buf = ImageReplay(12, OBS, ACT, torch.Generator().manual_seed(4), frame_shape=(SIDE, SIDE, 3))
    fill(buf, [5, 5])  # 12 slots, full
    before = {k: t.clone() for k, t in buf._store.items()}
    state = (buf.size, buf.cursor, buf.total_added, buf.sampleable().tolist())
    buf.begin_episode()
    obs = frame_of(100)
    for t in range(4):
        buf.add(obs, torch.zeros(ACT), 0.0, frame_of(101 + t), False)
        obs = frame_of(101 + t)
    assert buf.rollback_episode() == 4
    assert (buf.size, buf.cursor, buf.total_added, buf.sampleable().tolist()) == state
    for k, t in buf._store.items():
        assert torch.equal(t, before[k]), k


def test_checkpoint_round_trip_and_seeded_sampling() -> None:
    def made(seed: int) -> ImageReplay:
        b = ImageReplay(40, OBS, ACT, torch.Generator().manual_seed(seed), frame_shape=(SIDE, SIDE, 3), frame_stack=3)
        fill(b, [6, 9, 4, 12, 8])  # wraps
        return b

    a, b = made(5), made(5)
    assert all(torch.equal(x, y) for x, y in zip(a.sample(2, 16).values(), b.sample(2, 16).values()))
    c = made(6)
    assert not torch.equal(a.draw(64), c.draw(64))  # another seed, other draws
    state = a.state_dict()
    loaded = ImageReplay(40, OBS, ACT, torch.Generator().manual_seed(99), frame_shape=(SIDE, SIDE, 3), frame_stack=3)
    loaded.load_state_dict(state)
    sa, sl = a.sample(3, 8), loaded.sample(3, 8)
    for key in sa.keys():
        assert torch.equal(sa[key], sl[key]), key
    # both go on alike: the same adds, the same samples
    for buf in (a, loaded):
        fill(buf, [3])
    assert torch.equal(a.gather(a.draw(32), 1)["next_pixels"], loaded.gather(loaded.draw(32), 1)["next_pixels"])
    with pytest.raises(ValueError, match="differs"):
        ImageReplay(40, OBS, ACT, torch.Generator(), frame_shape=(SIDE, SIDE, 3), frame_stack=1).load_state_dict(state)


def test_draw_ahead_is_refused() -> None:
    buf = ImageReplay(100, OBS, ACT, torch.Generator().manual_seed(7), frame_shape=(SIDE, SIDE, 3))
    fill(buf, [3])
    with pytest.raises(ValueError, match="ahead"):
        buf.draw(4, ahead=1)


def test_checkpoints_hold_no_uninitialised_memory() -> None:
    """Two buffers given the same transitions save the same state (storage is torch.empty: every
    byte saved must have been written)."""
    states = []
    for _ in range(2):
        buf = ImageReplay(50, OBS, ACT, torch.Generator().manual_seed(8), frame_shape=(SIDE, SIDE, 3))
        fill(buf, [3, 4])
        states.append(buf.state_dict()["slots"])
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


# --- the frame log: a checkpoint counts the frames, the run folder's file holds them ---------------
def logged(path, capacity: int = 40, seed: int = 5, k: int = 3) -> ImageReplay:
    return ImageReplay(capacity, OBS, ACT, torch.Generator().manual_seed(seed), frame_shape=(SIDE, SIDE, 3),
                       frame_stack=k, frame_log=path)


def same_replay(a: ImageReplay, b: ImageReplay) -> None:
    assert (a.size, a.cursor, a.total_added, a.frames_written) == (b.size, b.cursor, b.total_added, b.frames_written)
    for key in a._store:
        assert torch.equal(a._store[key][: a.size], b._store[key][: b.size]), key
    assert torch.equal(a.gen.get_state(), b.gen.get_state())
    idx = a.sampleable()
    assert torch.equal(idx, b.sampleable())
    ga, gb = a.gather(idx, 1), b.gather(idx, 1)  # every transition, stacks and all
    assert all(torch.equal(ga[key], gb[key]) for key in ga.keys())


@pytest.mark.parametrize("lengths", [[6, 9, 4], [6, 9, 4, 12, 8, 7]])  # within the ring, and wrapped past it
def test_a_logged_replay_checkpoints_the_count_and_resumes_every_slot(tmp_path, lengths: list[int]) -> None:
    a = logged(tmp_path / "frames.u8")
    fill(a, lengths)
    state = a.state_dict()
    assert "frame" not in state["slots"] and state["frame_log"]["frames"] == a.frames_written == sum(lengths) + len(lengths)
    assert (tmp_path / "frames.u8").stat().st_size == a.frames_written * SIDE * SIDE * 3
    inline = ImageReplay(40, OBS, ACT, torch.Generator().manual_seed(5), frame_shape=(SIDE, SIDE, 3), frame_stack=3)
    fill(inline, lengths)
    assert "frame" in inline.state_dict()["slots"]  # without a log, the frames go into the checkpoint
    b = logged(tmp_path / "frames.u8", seed=99)
    b.load_state_dict(state)
    same_replay(a, b)
    same_replay(b, inline)
    for buf in (a, b):  # and both go on alike
        fill(buf, [5])
    same_replay(a, b)


def test_a_withdrawn_episode_leaves_the_log_and_an_older_checkpoint_still_loads(tmp_path) -> None:
    a = logged(tmp_path / "frames.u8", capacity=30)
    fill(a, [6, 9])
    older = a.state_dict()
    fill(a, [7])
    a.begin_episode()  # an episode a fault ends: withdrawn
    obs = frame_of(500)
    for t in range(4):
        a.add(obs, torch.zeros(ACT), 0.0, frame_of(501 + t), False)
        obs = frame_of(501 + t)
    a.rollback_episode()
    newer = a.state_dict()
    assert newer["frame_log"]["frames"] == 6 + 9 + 7 + 3
    assert (tmp_path / "frames.u8").stat().st_size == newer["frame_log"]["frames"] * SIDE * SIDE * 3
    b = logged(tmp_path / "frames.u8", capacity=30, seed=1)
    b.load_state_dict(newer)
    same_replay(a, b)
    c = logged(tmp_path / "frames.u8", capacity=30, seed=1)  # checkpoint.prev.pt's: fewer frames than the file
    c.load_state_dict(older)
    again = logged(tmp_path / "other.u8", capacity=30)
    fill(again, [6, 9])
    same_replay(c, again)
    fill(c, [7])  # its next frames replace the file's newer ones
    assert c.state_dict()["frame_log"]["frames"] == 7 + 10 + 8
    assert torch.equal(c.log.read(17, 25), a.log.read(17, 25))  # the same frames: fill() counts ids alike


def test_a_frame_file_shorter_than_its_checkpoint_is_refused(tmp_path) -> None:
    a = logged(tmp_path / "frames.u8")
    fill(a, [6, 9])
    state = a.state_dict()
    a.close()
    with open(tmp_path / "frames.u8", "r+b") as f:
        f.truncate(3 * SIDE * SIDE * 3)
    with pytest.raises(ValueError, match="holds 3 frames"):
        logged(tmp_path / "frames.u8").load_state_dict(state)
    with pytest.raises(ValueError, match="frame_log"):
        ImageReplay(40, OBS, ACT, torch.Generator(), frame_shape=(SIDE, SIDE, 3), frame_stack=3).load_state_dict(state)
