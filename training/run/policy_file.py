"""A run's policies as a small file beside its summary.json: `policy.pt`, the last actor and the
best one (training/run/best.py), without critics, optimisers or the replay buffer that make a
checkpoint 55 MB. A committed results run keeps it, so `gripper-twin evaluate` (every protocol)
re-tests a published policy on any backend, a lab's own rig included, with no checkpoint: it tests
the same weights as the checkpoint does, so the results are the same (tests/test_policy_file.py).
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Any

import torch

from training.io import atomic_write_bytes

log = logging.getLogger(__name__)

POLICY_FILE = "policy.pt"
POLICY_FORMAT = 1


def write_policy_file(run_dir: Path, cfg: Any, agent: Any, best: Any, total_steps: int, obs_dim: int,
                      act_dim: int) -> Path:
    """Write `run_dir/policy.pt` (atomically): the actors in `Agent.policy_fingerprint()` layout, the
    run's identity (training.run.checkpoint.identity_of) and where the best one was kept."""
    from training.run.checkpoint import identity_of

    best_state = best.state_dict()
    record = {
        "format": POLICY_FORMAT,
        "identity": identity_of(cfg),
        "obs_dim": int(obs_dim), "act_dim": int(act_dim),
        "last": agent.policy_fingerprint().to(torch.float32).clone(),
        "counters": {"total_steps": int(total_steps)},
        "best_policy": best_state if best_state["policy"] is not None else None,
    }
    buf = io.BytesIO()
    torch.save(record, buf)
    path = Path(run_dir) / POLICY_FILE
    atomic_write_bytes(path, buf.getvalue())
    return path


def read_policy_file(run_dir: Path, expect: dict[str, Any]) -> dict[str, Any] | None:
    """The record of `run_dir/policy.pt`, or None if there is none. `expect`: identity fields it
    must match (a policy file copied in from another run is refused, naming the difference)."""
    path = Path(run_dir) / POLICY_FILE
    if not path.is_file():
        return None
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign file: one line, the fix
        raise ValueError(f"{path} is not a readable policy file ({exc.__class__.__name__}): copy it again "
                         "from the run's source") from None
    if not isinstance(record, dict) or record.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is not a policy file of this version (format {POLICY_FORMAT})")
    identity = record.get("identity", {})
    mismatch = {k: (identity.get(k), v) for k, v in expect.items() if identity.get(k) != v}
    if mismatch:
        detail = ", ".join(f"{k}: policy.pt {a!r} vs config.json {b!r}" for k, (a, b) in mismatch.items())
        raise ValueError(f"{path} belongs to another run ({detail})")
    return record


__all__ = ["POLICY_FILE", "write_policy_file", "read_policy_file"]
