"""The replay buffer: one row per transition in one float32 tensor, sampled G batches at a time.

Row layout (`Layout`): observation | action | reward | next observation | terminated (0/1).
Rows are written as the environment steps; the rows of an episode that a hardware fault ended are
withdrawn again (`rollback_episode`), so that a broken episode never reaches the updates that
follow it. Sampling is uniform with replacement over the filled part (as the TD3 reference does),
all G x B indices in one call from the buffer's own seeded generator. Storage grows by doubling up
to the capacity, so a 1e6-row buffer costs only what it holds; a checkpoint saves only the filled
rows. TorchRL's ReplayBuffer (used by the plain TorchRL loop in benchmarks/train_speed.py) cannot
withdraw an episode, and costs more per add and sample than this buffer (the same benchmark).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

_INITIAL_ROWS = 4096


@dataclass(frozen=True)
class Layout:
    obs_dim: int
    act_dim: int

    @property
    def width(self) -> int:
        return 2 * self.obs_dim + self.act_dim + 2


def split_rows(rows: torch.Tensor, obs_dim: int, act_dim: int) -> tuple[torch.Tensor, ...]:
    """Views (obs, action, reward, next_obs, terminated) of rows (..., width); reward/terminated keep a 1-dim."""
    o, a = obs_dim, act_dim
    return (rows[..., :o], rows[..., o : o + a], rows[..., o + a : o + a + 1],
            rows[..., o + a + 1 : 2 * o + a + 1], rows[..., 2 * o + a + 1 : 2 * o + a + 2])


class ReplayBuffer:
    draws_ahead = True  # draw(ahead=1) over the rows as they will be after the next add (the loop's overlap)

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.capacity = int(capacity)
        self.layout = Layout(obs_dim, act_dim)
        self.gen = generator
        self._rows = torch.zeros(min(_INITIAL_ROWS, self.capacity), self.layout.width)
        self.size = 0  # filled rows
        self.cursor = 0  # next row to write
        self.total_added = 0
        self._episode_start: tuple[int, int, int] | None = None
        self._overwritten: list[tuple[int, torch.Tensor]] = []

    def __len__(self) -> int:
        return self.size

    def _grow(self) -> None:
        new = torch.zeros(min(2 * self._rows.shape[0], self.capacity), self.layout.width)
        new[: self._rows.shape[0]] = self._rows
        self._rows = new

    def add(self, obs: torch.Tensor, action: torch.Tensor, reward: float | torch.Tensor,
            next_obs: torch.Tensor, terminated: bool | torch.Tensor) -> None:
        if self.cursor >= self._rows.shape[0]:
            self._grow()
        i = self.cursor
        if self.size == self.capacity and self._episode_start is not None:
            self._overwritten.append((i, self._rows[i].clone()))
        o, a = self.layout.obs_dim, self.layout.act_dim
        row = self._rows[i]
        row[:o] = obs
        row[o : o + a] = action
        row[o + a] = reward if not isinstance(reward, torch.Tensor) else reward.reshape(())
        row[o + a + 1 : 2 * o + a + 1] = next_obs
        row[2 * o + a + 1] = float(terminated)
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.total_added += 1

    # episodes ---------------------------------------------------------------------------------
    def begin_episode(self) -> None:
        self._episode_start = (self.size, self.cursor, self.total_added)
        self._overwritten = []

    def end_episode(self) -> None:
        """The episode finished normally: its rows stay."""
        self._episode_start = None
        self._overwritten = []

    def rollback_episode(self) -> int:
        """Withdraw every row added since `begin_episode` (restoring rows it overwrote). Returns the count."""
        if self._episode_start is None:
            return 0
        size, cursor, total = self._episode_start
        for i, old in reversed(self._overwritten):
            self._rows[i] = old
        removed = self.total_added - total
        self.size, self.cursor, self.total_added = size, cursor, total
        self._overwritten = []
        return removed

    # sampling ---------------------------------------------------------------------------------
    def sample(self, n_batches: int, batch_size: int) -> torch.Tensor:
        """(n_batches, batch_size, width) rows drawn uniformly with replacement."""
        return self.gather(self.draw(n_batches * batch_size), n_batches)

    def draw(self, n: int, ahead: int = 0) -> torch.Tensor:
        """`n` row indices drawn uniformly with replacement over the filled rows, or (ahead=1) over
        the rows as they will be once the next `add` has happened. The draw is the same whenever it
        is made: only the buffer's generator and the row count enter it."""
        size = min(self.size + ahead, self.capacity)
        if size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        return torch.randint(0, size, (n,), generator=self.gen)

    @property
    def next_row(self) -> int:
        """The row the next `add` writes (a new row, or the oldest one once the buffer is full)."""
        return self.cursor

    def gather(self, idx: torch.Tensor, n_batches: int) -> torch.Tensor:
        """Rows `idx` as (n_batches, len(idx) // n_batches, width)."""
        return self._rows[idx].view(n_batches, idx.numel() // n_batches, -1)

    def rows(self) -> torch.Tensor:
        return self._rows[: self.size]

    def policy_inputs(self, n: int = 4096) -> torch.Tensor:
        """The observations of up to `n` evenly spaced rows, (N, obs_dim), drawing from no generator
        (summary.json's critic check; the image replay's method of the same name)."""
        rows = self.rows()
        if rows.shape[0] == 0:
            return rows[:, : self.layout.obs_dim]
        return rows[torch.linspace(0, len(rows) - 1, min(len(rows), n)).long(), : self.layout.obs_dim]

    # checkpoints ------------------------------------------------------------------------------
    def close(self) -> None:
        """Nothing to close: the rows live in memory and in the checkpoint (the image replay logs frames to a file)."""

    def state_dict(self) -> dict[str, Any]:
        return {
            "layout": (self.layout.obs_dim, self.layout.act_dim),
            "capacity": self.capacity,
            "rows": self._rows[: self.size].clone(),
            "cursor": self.cursor,
            "total_added": self.total_added,
            "generator": self.gen.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if tuple(state["layout"]) != (self.layout.obs_dim, self.layout.act_dim):
            raise ValueError(f"replay buffer layout {state['layout']} differs from this run's {self.layout}")
        if int(state["capacity"]) != self.capacity:
            raise ValueError(f"replay buffer capacity {state['capacity']} differs from this run's {self.capacity}")
        rows = state["rows"]
        n = rows.shape[0]
        cap_rows = _INITIAL_ROWS
        while cap_rows < n:
            cap_rows *= 2
        self._rows = torch.zeros(min(max(cap_rows, _INITIAL_ROWS), self.capacity), self.layout.width)
        self._rows[:n] = rows
        self.size = n
        self.cursor = int(state["cursor"])
        self.total_added = int(state["total_added"])
        self.gen.set_state(state["generator"])
        self._episode_start = None
        self._overwritten = []
