"""The image replay: each camera frame stored once, as uint8, in a ring of frame slots.

A transition (o_t, a_t, r_t, o_t+1, terminated) of a pixel run holds two pictures, and o_t+1 is
the next transition's o_t: storing both per transition (as training.algorithms.replay.ReplayBuffer
stores its vectors) costs every frame twice. Here a slot holds one frame and what led to it:

    slot s:  frame_s (H, W, C uint8) | observation_s (the env's vector) | action, reward, terminated
             of the step that ended at frame_s | has_prev_s (False: frame_s is an episode's reset frame)

An episode of L steps fills L + 1 consecutive slots (its reset frame, then one per step), and the
transition that ended at slot s is (slot s - 1, slot s). Its next frame is the frame the next step
began from by construction: `add` checks that its `obs` is the previous call's `next_obs` within
an episode (`begin_episode` starts a new one). Episode ends: a reset frame has no transition, so no
sample ever pairs the last frame of one episode with the first of the next.

Frame stacks (`frame_stack` k, DrQ-v2's 3): the stacked observation at slot s is frames s-k+1..s,
each step back taken only while it stays in the episode (at the reset frame the earliest frame
repeats, as DrQ-v2's and TorchRL's CatFrames' padding do). The stack is assembled when sampling,
so k costs no storage. Once the ring is full, the oldest slot's predecessor is gone: the
transitions whose stacks would reach behind it (at most k) are not sampled.

Capacity is in frame slots (transitions = slots - episodes held: 100,000 slots hold 98,039 steps
of 50-step episodes). Storage grows by doubling, on torch.empty, up to the capacity, so a buffer
costs what it holds (benchmarks/image_replay_memory.py measures it: docs/results/camera/). Sampling
is uniform with replacement over the sampleable transitions, from the buffer's own generator; the
rows of an episode a hardware fault ended are withdrawn with `rollback_episode`, as in ReplayBuffer.
A run's replay logs its frames (`frame_log`, the run folder's frames.u8, FrameLog below): every
frame written, in order, appended to the file as it is stored, so that a checkpoint holds how many
there are and not the frames (1.3 GB at 60,000 steps of 84 x 84, at every checkpoint otherwise);
a resume rebuilds the ring's frames from the file's last ones. The j-th frame written went to slot
j % capacity (the cursor steps one slot a frame, and a withdrawn episode takes its frames off the
file's end as it takes its slots back), so the file and the count give back every slot.
Not TorchRL's ReplayBuffer: its storages keep a transition's ("next", "pixels") in the transition's
own entry (each frame twice), and it cannot withdraw an episode (ReplayBuffer's docstring says so too).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from training.algorithms.learners import reads_pixels
from training.algorithms.replay import ReplayBuffer
from twin.observation import PIXELS_SIDE

_INITIAL_SLOTS = 1024
PIXELS, OBSERVATION = "pixels", "observation"  # the env's keys (twin.env)


class FrameLog:
    """The frames an image replay wrote, in order, in one file of raw uint8 frames. Written as the
    frames are stored; `sync(n)` cuts it to n frames and makes them durable (a checkpoint's);
    `read(start, stop)` gives frames back. Opened on first use; a write at an index below its end
    first cuts off what a withdrawn episode or a run replaced from the start had left there."""

    def __init__(self, path: Path, frame_shape: tuple[int, int, int]) -> None:
        self.path = Path(path)
        self.frame_shape = tuple(frame_shape)
        self.frame_bytes = math.prod(self.frame_shape)
        self._file: Any = None
        self.frames = 0  # frames in the file

    def _open(self) -> Any:
        if self._file is None:
            self._file = open(self.path, "r+b" if self.path.exists() else "w+b")
            self.frames = os.fstat(self._file.fileno()).st_size // self.frame_bytes
            self._file.seek(0, os.SEEK_END)
        return self._file

    def write(self, index: int, frame: torch.Tensor) -> None:
        """Frame number `index` (0-based, in the order written); the file ends with it."""
        f = self._open()
        if index != self.frames:
            if index > self.frames:
                raise ValueError(f"{self.path}: frame {index} written after only {self.frames}")
            self._cut(index)
        f.write(frame.contiguous().numpy())  # the array's own buffer: no bytes copy
        self.frames += 1

    def _cut(self, frames: int) -> None:
        f = self._open()
        f.flush()
        f.truncate(frames * self.frame_bytes)
        f.seek(0, os.SEEK_END)
        self.frames = frames

    def sync(self, frames: int) -> None:
        """The file holds exactly `frames` frames, on disk."""
        f = self._open()
        if frames > self.frames:
            raise ValueError(f"{self.path} holds {self.frames} frames; the replay says it wrote {frames}")
        if frames < self.frames:
            self._cut(frames)
        f.flush()
        os.fsync(f.fileno())

    def read(self, start: int, stop: int) -> torch.Tensor:
        """Frames start..stop-1, (stop - start, H, W, C) uint8."""
        self._open().flush()
        if stop > self.frames:
            raise ValueError(f"{self.path} holds {self.frames} frames, not the {stop} this checkpoint counts: "
                             "it is not this run's frame file (restore the run folder whole, or --start-over)")
        data = np.fromfile(self.path, dtype=np.uint8, count=(stop - start) * self.frame_bytes,
                           offset=start * self.frame_bytes)
        return torch.from_numpy(data).reshape(stop - start, *self.frame_shape)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class ImageReplay:
    """Frames once, transitions by slot pairs; the interface of ReplayBuffer the loop uses (add,
    begin/end/rollback_episode, sample, draw, gather, state_dict) with TensorDict observations."""

    draws_ahead = False  # draw(ahead=1) is not offered: an add may write one slot or two

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, generator: torch.Generator,
                 frame_shape: tuple[int, int, int] = (84, 84, 3), frame_stack: int = 1,
                 frame_log: Path | None = None) -> None:
        if frame_stack < 1:
            raise ValueError(f"frame_stack must be 1 or more, got {frame_stack}")
        if capacity < frame_stack + 2:
            raise ValueError(f"an image replay of {capacity} slots cannot hold a transition with frame_stack {frame_stack}")
        self.capacity = int(capacity)
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.frame_shape = tuple(int(n) for n in frame_shape)
        self.frame_stack = int(frame_stack)
        self.gen = generator
        self._store = self._empty(min(_INITIAL_SLOTS, self.capacity))
        self.size = 0  # filled slots
        self.cursor = 0  # the slot the next frame goes to
        self.total_added = 0  # transitions added
        self._continuing = False  # the episode in progress has its newest frame at cursor - 1
        self._episode_start: tuple[int, int, int, bool] | None = None
        self._overwritten: list[tuple[int, dict[str, torch.Tensor]]] = []
        self.frames_written = 0  # frames stored, net of withdrawn episodes' (frame j went to slot j % capacity)
        self.log = FrameLog(frame_log, self.frame_shape) if frame_log is not None else None

    # storage ----------------------------------------------------------------------------------
    def _empty(self, slots: int) -> dict[str, torch.Tensor]:
        """Uninitialised storage (torch.empty: pages cost memory only once written)."""
        return {
            "frame": torch.empty((slots, *self.frame_shape), dtype=torch.uint8),
            "observation": torch.empty((slots, self.obs_dim), dtype=torch.float32),
            "action": torch.empty((slots, self.act_dim), dtype=torch.float32),
            "reward": torch.empty(slots, dtype=torch.float32),
            "terminated": torch.empty(slots, dtype=torch.bool),
            "has_prev": torch.zeros(slots, dtype=torch.bool),
        }

    @property
    def slots_allocated(self) -> int:
        return int(self._store["frame"].shape[0])

    def nbytes(self) -> int:
        """Bytes of the storage as allocated (the filled part is size / slots_allocated of it)."""
        return sum(t.numel() * t.element_size() for t in self._store.values())

    def _grow(self) -> None:
        old = self._store
        n = old["frame"].shape[0]
        self._store = self._empty(min(2 * n, self.capacity))
        for key, t in old.items():
            self._store[key][:n] = t

    def _write(self, frame: torch.Tensor, observation: torch.Tensor, action: torch.Tensor | None = None,
               reward: float = 0.0, terminated: bool = False) -> None:
        if self.cursor >= self.slots_allocated:
            self._grow()
        s = self.cursor
        st = self._store
        if self.size == self.capacity and self._episode_start is not None:
            self._overwritten.append((s, {k: t[s].clone() for k, t in st.items()}))
        st["frame"][s] = frame
        if self.log is not None:
            self.log.write(self.frames_written, frame)
        self.frames_written += 1
        st["observation"][s] = observation
        st["has_prev"][s] = action is not None
        st["action"][s] = action if action is not None else 0.0  # a reset frame: no step led to it
        st["reward"][s] = float(reward)
        st["terminated"][s] = bool(terminated)
        self.cursor = (s + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def __len__(self) -> int:
        """Transitions held (sampleable or not)."""
        return int(self._store["has_prev"][: self.size].sum())

    # adding -----------------------------------------------------------------------------------
    def add(self, obs: Mapping[str, torch.Tensor], action: torch.Tensor, reward: float | torch.Tensor,
            next_obs: Mapping[str, torch.Tensor], terminated: bool | torch.Tensor) -> None:
        """One transition; `obs` / `next_obs` hold "pixels" (H, W, C uint8) and "observation" (obs_dim,).
        The first add of an episode stores obs's frame too; later ones only next_obs's."""
        if self._continuing:
            last = (self.cursor - 1) % self.capacity
            if not torch.equal(obs[PIXELS], self._store["frame"][last]):
                raise ValueError("image replay: obs is not the previous transition's next_obs; call "
                                 "begin_episode() when an episode starts")
        else:
            self._write(obs[PIXELS], obs[OBSERVATION])
        r = float(reward.reshape(())) if isinstance(reward, torch.Tensor) else float(reward)
        self._write(next_obs[PIXELS], next_obs[OBSERVATION], action, r, bool(terminated))
        self._continuing = True
        self.total_added += 1

    # episodes ---------------------------------------------------------------------------------
    def begin_episode(self) -> None:
        """The next add starts an episode (its obs is a reset frame)."""
        self._continuing = False
        self._episode_start = (self.size, self.cursor, self.total_added, False, self.frames_written)
        self._overwritten = []

    def end_episode(self) -> None:
        """The episode finished normally: its slots stay."""
        self._continuing = False
        self._episode_start = None
        self._overwritten = []

    def rollback_episode(self) -> int:
        """Withdraw every transition added since `begin_episode` (restoring the slots it overwrote)."""
        if self._episode_start is None:
            return 0
        size, cursor, total, continuing, frames = self._episode_start
        for s, old in reversed(self._overwritten):
            for key, t in old.items():
                self._store[key][s] = t
        removed = self.total_added - total
        self.size, self.cursor, self.total_added, self._continuing = size, cursor, total, continuing
        self.frames_written = frames  # the file's frames past it are cut at the next write or sync
        self._overwritten = []
        return removed

    # sampling ---------------------------------------------------------------------------------
    def sampleable(self) -> torch.Tensor:
        """The slots whose transitions may be drawn (ascending): a frame with a predecessor, and,
        once the ring is full, no stack reaching behind the oldest slot."""
        has_prev = self._store["has_prev"]
        ok = has_prev[: self.size].clone()
        if self.size == self.capacity:
            oldest = self.cursor
            chain = True
            for m in range(self.frame_stack):  # slot oldest + m steps back m times to reach oldest, then once more
                s = (oldest + m) % self.capacity
                chain = chain and bool(has_prev[s])
                if not chain:
                    break
                ok[s] = False
        return torch.nonzero(ok).squeeze(1)

    def draw(self, n: int, ahead: int = 0) -> torch.Tensor:
        """`n` slots drawn uniformly with replacement over the sampleable transitions."""
        if ahead:
            raise ValueError("the image replay draws over what it holds only (ahead=0): an add writes one slot or two")
        valid = self.sampleable()
        if valid.numel() == 0:
            raise RuntimeError("cannot sample from an image replay without a transition")
        return valid[torch.randint(0, valid.numel(), (n,), generator=self.gen)]

    def sample(self, n_batches: int, batch_size: int) -> TensorDict:
        return self.gather(self.draw(n_batches * batch_size), n_batches)

    def _back(self, slots: torch.Tensor) -> torch.Tensor:
        """One frame back within each slot's episode (a reset frame stays where it is)."""
        return torch.where(self._store["has_prev"][slots], (slots - 1) % self.capacity, slots)

    def stacked_frames(self, slots: torch.Tensor) -> torch.Tensor:
        """The frame stacks ending at `slots` (N,): (N, H, W, k * C) uint8, channels last as the env
        gives a frame, the oldest frame's channels first."""
        chain = [slots]
        for _ in range(self.frame_stack - 1):
            chain.append(self._back(chain[-1]))
        if len(chain) == 1:
            return self._store["frame"][slots]
        return torch.cat([self._store["frame"][s] for s in reversed(chain)], dim=-1)

    def gather(self, idx: torch.Tensor, n_batches: int) -> TensorDict:
        """Transitions ending at slots `idx` as a TensorDict (n_batches, len(idx) // n_batches):
        pixels / next_pixels (H, W, k * C uint8), observation / next_observation, action, reward (1),
        terminated (1)."""
        prev = (idx - 1) % self.capacity
        st = self._store
        shape = (n_batches, idx.numel() // n_batches)
        data = {
            "pixels": self.stacked_frames(prev), "next_pixels": self.stacked_frames(idx),
            "observation": st["observation"][prev], "next_observation": st["observation"][idx],
            "action": st["action"][idx], "reward": st["reward"][idx].unsqueeze(-1),
            "terminated": st["terminated"][idx].unsqueeze(-1).float(),
        }
        return TensorDict({k: v.reshape(*shape, *v.shape[1:]) for k, v in data.items()}, batch_size=shape)

    def policy_inputs(self, n: int = 4096) -> TensorDict:
        """Up to `n` evenly spaced sampleable states as the policy sees them ((N,) "pixels" (H, W, k * C),
        "observation"), drawing from no generator (summary.json's critic check)."""
        valid = self.sampleable()
        if valid.numel() == 0:
            return TensorDict({}, batch_size=(0,))
        pick = valid[torch.linspace(0, valid.numel() - 1, min(valid.numel(), n)).long()]
        prev = (pick - 1) % self.capacity
        return TensorDict({"pixels": self.stacked_frames(prev), "observation": self._store["observation"][prev]},
                          batch_size=(pick.numel(),))

    # checkpoints ------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything but, where the frames are logged, the frames: those the log holds, synced."""
        slots = {k: t[: self.size].clone() for k, t in self._store.items() if k != "frame" or self.log is None}
        state = {
            "kind": "image",
            "layout": (self.obs_dim, self.act_dim),
            "frame_shape": self.frame_shape,
            "frame_stack": self.frame_stack,
            "capacity": self.capacity,
            "slots": slots,
            "size": self.size,
            "cursor": self.cursor,
            "total_added": self.total_added,
            "continuing": self._continuing,
            "generator": self.gen.get_state(),
        }
        if self.log is not None:
            self.log.sync(self.frames_written)
            state["frame_log"] = {"file": self.log.path.name, "frames": self.frames_written}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        mine = ((self.obs_dim, self.act_dim), self.frame_shape, self.frame_stack, self.capacity)
        theirs = (tuple(state["layout"]), tuple(state["frame_shape"]), int(state["frame_stack"]), int(state["capacity"]))
        if state.get("kind") != "image" or mine != theirs:
            raise ValueError(f"image replay (layout, frame shape, stack, capacity) {theirs if state.get('kind') == 'image' else 'of vectors'} "
                             f"differs from this run's {mine}")
        logged = state.get("frame_log")
        if logged is not None and self.log is None:
            raise ValueError(f"this checkpoint's frames are in its run folder's {logged['file']}; load it into a replay "
                             "given that file (frame_log)")
        n = int(state.get("size", state["slots"]["observation"].shape[0]))
        slots = _INITIAL_SLOTS
        while slots < n:
            slots *= 2
        self._store = self._empty(min(slots, self.capacity))
        for key, t in state["slots"].items():
            self._store[key][:n] = t
        self.size = n
        self.cursor = int(state["cursor"])
        self.total_added = int(state["total_added"])
        self._continuing = bool(state["continuing"])
        self.gen.set_state(state["generator"])
        self._episode_start = None
        self._overwritten = []
        if logged is None:  # frames in the checkpoint itself (a checkpoint from before the log)
            self.frames_written = n if n < self.capacity else self.cursor + self.capacity
            if self.log is not None and n < self.capacity:  # frame j is slot j: the log starts from them
                for j in range(n):
                    self.log.write(j, self._store["frame"][j])
            elif self.log is not None:  # a full ring's frames cannot start a log at frame 0: kept inline
                self.log.close()
                self.log = None
            return
        self.frames_written = int(logged["frames"])
        chunk = 4096  # read in pieces: the ring's frames, not a second copy of them at once
        for start in range(self.frames_written - n, self.frames_written, chunk):
            stop = min(start + chunk, self.frames_written)
            self._store["frame"][torch.arange(start, stop) % self.capacity] = self.log.read(start, stop)

    def close(self) -> None:
        """Closes the frame log's file (a run's end)."""
        if self.log is not None:
            self.log.close()


def replay_for(cfg: Any, obs_dim: int, act_dim: int, generator: torch.Generator,
               frame_log: Path | None = None) -> ImageReplay | ReplayBuffer:
    """A run's replay: the image replay where its learner reads pictures (training.algorithms.learners.
    reads_pixels; `cfg.buffer_size` frame slots, one frame a slot, its frames logged to `frame_log`),
    else the vector replay."""
    if reads_pixels(cfg.algo):
        return ImageReplay(cfg.buffer_size, obs_dim, act_dim, generator, frame_shape=(PIXELS_SIDE, PIXELS_SIDE, 3),
                           frame_log=frame_log)
    return ReplayBuffer(cfg.buffer_size, obs_dim, act_dim, generator)


__all__ = ["FrameLog", "ImageReplay", "replay_for"]
