"""Checkpoints written atomically, checked on load, with the previous good one kept as a fallback,
and what a run's checkpoint holds (`run_payload`, `restore_learning`).

File format: a magic line, the SHA-256 of the payload, then the payload (torch.save of plain
dicts, tensors and numbers; loaded with weights_only=True, so a foreign file cannot run code).
Writing: the new file goes to a temporary name and is fsynced, the current checkpoint becomes
checkpoint.prev.pt, the temporary file becomes checkpoint.pt. A crash at any point leaves at
least one complete, verifiable checkpoint; the temporary files a kill leaves behind are removed
by the next save.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
from pathlib import Path
from typing import Any

import torch

from training.config import TrainConfig
from training.io import _fsync_dir, atomic_write_bytes, tmp_prefix

log = logging.getLogger(__name__)

MAGIC = b"GRIPPER-TWIN-CHECKPOINT v1\n"
CHECKPOINT_NAME = "checkpoint.pt"
PREVIOUS_NAME = "checkpoint.prev.pt"


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, corrupt or belongs to another run (bad input: the
    command line prints it as one line, exit code 2)."""


def encode(payload: dict[str, Any]) -> bytes:
    buf = io.BytesIO()
    torch.save(payload, buf)
    body = buf.getvalue()
    return MAGIC + hashlib.sha256(body).hexdigest().encode("ascii") + b"\n" + body


def decode(data: bytes, origin: str) -> dict[str, Any]:
    if not data.startswith(MAGIC):
        raise CheckpointError(f"{origin} is not a gripper-twin checkpoint (wrong header)")
    rest = data[len(MAGIC):]
    digest, sep, body = rest.partition(b"\n")
    if not sep or len(digest) != 64:
        raise CheckpointError(f"{origin} is truncated (no checksum line)")
    if hashlib.sha256(body).hexdigest().encode("ascii") != digest:
        raise CheckpointError(f"{origin} is corrupt or truncated (checksum mismatch)")
    try:
        payload = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means the same to the user
        raise CheckpointError(f"{origin} could not be read: {exc}") from exc
    if not isinstance(payload, dict):
        raise CheckpointError(f"{origin} does not hold a checkpoint record")
    return payload


def save(run_dir: Path, payload: dict[str, Any]) -> Path:
    """Write checkpoint.pt atomically, keeping the one it replaces as checkpoint.prev.pt."""
    run_dir = Path(run_dir)
    current, previous = run_dir / CHECKPOINT_NAME, run_dir / PREVIOUS_NAME
    data = encode(payload)
    staged = run_dir / f".{CHECKPOINT_NAME}.staged"
    for stale in run_dir.glob(f"{tmp_prefix(staged)}*.tmp"):  # left by a process killed mid-write
        stale.unlink(missing_ok=True)
    atomic_write_bytes(staged, data)
    if current.exists():
        os.replace(current, previous)
    os.replace(staged, current)
    _fsync_dir(run_dir)
    return current


def load(run_dir: Path, expect: dict[str, Any], newest_only: bool = False) -> tuple[dict[str, Any], Path]:
    """The newest good checkpoint of this run among checkpoint.pt, checkpoint.prev.pt and a staged one.

    `expect` holds identity fields (algo, task, seed, ...) that the checkpoint must match. A corrupt
    or foreign file is reported (logged) and skipped. Raises FileNotFoundError if there is no
    checkpoint at all, CheckpointError if none is usable. `newest_only`: checkpoint.pt or nothing
    (a damaged one is a CheckpointError naming the older one that could be used instead).
    """
    run_dir = Path(run_dir)
    candidates = [run_dir / CHECKPOINT_NAME, run_dir / PREVIOUS_NAME, run_dir / f".{CHECKPOINT_NAME}.staged"]
    problems: list[str] = []
    good: list[tuple[int, dict[str, Any], Path]] = []
    for path in candidates:
        if not path.exists():
            continue
        try:
            payload = decode(path.read_bytes(), str(path))
            identity = payload.get("identity", {})
            mismatch = {k: (identity.get(k), v) for k, v in expect.items() if identity.get(k) != v}
            if mismatch:
                detail = ", ".join(f"{k}: checkpoint {a!r} vs run {b!r}" for k, (a, b) in mismatch.items())
                raise CheckpointError(f"{path} belongs to another run ({detail})")
        except CheckpointError as exc:
            if newest_only and path.name == CHECKPOINT_NAME:
                raise CheckpointError(f"{exc}; {run_dir / PREVIOUS_NAME} is the one before it (evaluate "
                                      "--allow-older-checkpoint tests that one and says so in its output)") from None
            log.warning("%s; falling back to an older checkpoint", exc)
            problems.append(str(exc))
            continue
        good.append((int(payload.get("counters", {}).get("episodes", -1)), payload, path))
    if good:
        _, payload, path = max(good, key=lambda item: item[0])
        if problems:
            log.warning("using %s", path)
        return payload, path
    if not problems:
        raise FileNotFoundError(f"no checkpoint in {run_dir}")
    raise CheckpointError(
        "no usable checkpoint: " + "; ".join(problems)
        + ". Start the run again in a new --run-dir (or delete this one)."
    )


# --- what a run's checkpoint holds --------------------------------------------------------------
def identity_of(cfg: TrainConfig) -> dict[str, Any]:
    return {"algo": cfg.algo, "task": cfg.task, "backend": cfg.backend, "seed": cfg.seed, "impl": cfg.impl,
            "hidden_sizes": list(cfg.hidden_sizes), "buffer_size": cfg.buffer_size}


def run_payload(cfg: TrainConfig, agent: Any, buffer: Any, state: Any) -> dict[str, Any]:
    """A run's checkpoint record: its identity and config, the learner's seed (`agent`), the replay
    buffer, torch's RNG, and of its `state` (training.run.state.RunState) the counters, the commits
    it ran on and the best policy."""
    return {
        "identity": identity_of(cfg),
        "config": cfg.to_dict(),
        "agent": agent.state_dict(),
        "buffer": buffer.state_dict(),
        "rng": {"torch": torch.get_rng_state()},
        "counters": state.counters.as_dict(),
        "git_commits": list(state.commits),
        "best_policy": state.best.state_dict(),
    }


def restore_learning(payload: dict[str, Any], agent: Any, buffer: Any) -> None:
    """Put torch's RNG, the agent and the replay buffer back where `payload` (run_payload's) left
    them; the rest of the run comes back as a new state (training.run.state.state_from_payload)."""
    torch.set_rng_state(payload["rng"]["torch"])  # first: an older TorchRL agent's checkpoint takes its draws from it
    agent.load_state_dict(payload["agent"])
    buffer.load_state_dict(payload["buffer"])
