"""What the image replay (training.algorithms.image_replay) costs: 100,000 steps of 84 x 84 x 3 pictures.

Fills an ImageReplay with `--steps` transitions in `--episode-steps`-step episodes (the twin's
pictures' size and the env's 19-value vector beside them; random frames, every byte written), in a
fresh process per frame stack, and reports its storage (bytes, bytes per transition), the process's
resident memory before, after and at its peak (VmRSS, VmHWM: what the OS holds for it, torch's own
included), the fill time and the time to draw one step's batches (G x B, their stacks assembled).
Beside it, what storing both pictures of every transition would cost, as uint8 and as the float32
rows of the vector replay (training.algorithms.replay).

    .venv/bin/python benchmarks/image_replay_memory.py --steps 100000 --out docs/results/camera
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

GIB = 1024**3


def status_kib(field: str) -> int:
    """A VmRSS / VmHWM figure of this process, in KiB (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def measure(steps: int, episode_steps: int, frame_stack: int, side: int, obs_dim: int, act_dim: int) -> dict[str, Any]:
    """One fill, in this process."""
    import torch
    from tensordict import TensorDict

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from training.algorithms.image_replay import ImageReplay

    torch.set_num_threads(1)
    episodes = -(-steps // episode_steps)
    slots = steps + episodes  # each episode's reset frame, then a frame per step
    rss0 = status_kib("VmRSS")
    g = torch.Generator().manual_seed(0)
    pool = [TensorDict({"pixels": torch.randint(0, 256, (side, side, 3), dtype=torch.uint8, generator=g),
                        "observation": torch.rand(obs_dim, generator=g)}, []) for _ in range(97)]
    buf = ImageReplay(slots, obs_dim, act_dim, torch.Generator().manual_seed(1), frame_shape=(side, side, 3),
                      frame_stack=frame_stack)
    action = torch.zeros(act_dim)
    t0 = time.perf_counter()
    n = 0
    while n < steps:
        buf.begin_episode()
        obs = pool[n % len(pool)].clone()  # frames of their own: an episode continues from its last frame
        for t in range(min(episode_steps, steps - n)):
            nxt = pool[(n + t + 1) % len(pool)].clone()
            buf.add(obs, action, 0.0, nxt, t == episode_steps - 1)
            obs = nxt
        n += min(episode_steps, steps - n)
        buf.end_episode()
    fill_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    batch = buf.sample(7, 32)  # the paper's G = 7 updates of batch 32, one env step's draw
    sample_s = time.perf_counter() - t0
    frame_bytes = side * side * 3
    return {
        "steps": steps, "episode_steps": episode_steps, "frame_stack": frame_stack, "frame": [side, side, 3],
        "transitions_held": len(buf), "frame_slots": buf.size, "slots_allocated": buf.slots_allocated,
        "storage_bytes": buf.nbytes(), "storage_gib": round(buf.nbytes() / GIB, 3),
        "bytes_per_transition": round(buf.nbytes() / len(buf), 1),
        "rss_before_gib": round(rss0 * 1024 / GIB, 3), "rss_after_gib": round(status_kib("VmRSS") * 1024 / GIB, 3),
        "rss_peak_gib": round(status_kib("VmHWM") * 1024 / GIB, 3), "fits_4_gib": status_kib("VmHWM") * 1024 < 4 * GIB,
        "fill_s": round(fill_s, 2), "sample_7x32_s": round(sample_s, 4),
        "sample_pixels_shape": list(batch["pixels"].shape),
        "both_frames_per_transition_uint8_gib": round(2 * steps * frame_bytes / GIB, 3),
        "both_frames_per_transition_float32_rows_gib": round(steps * (2 * (frame_bytes + obs_dim) + act_dim + 2) * 4 / GIB, 3),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--episode-steps", type=int, default=50)
    p.add_argument("--frame-stacks", default="1,3")
    p.add_argument("--side", type=int, default=84)
    p.add_argument("--out", type=Path, default=None, help="folder for image_replay_memory.json")
    p.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)  # a child: one frame stack
    args = p.parse_args()
    if args.one is not None:
        print(json.dumps(measure(args.steps, args.episode_steps, args.one, args.side, 19, 9)))
        return 0
    runs = []
    for k in (int(s) for s in args.frame_stacks.split(",")):
        cmd = [sys.executable, __file__, "--steps", str(args.steps), "--episode-steps", str(args.episode_steps),
               "--side", str(args.side), "--one", str(k)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        runs.append(json.loads(out.strip().splitlines()[-1]))
        print(json.dumps(runs[-1]))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        doc = {"command": "benchmarks/image_replay_memory.py " + " ".join(sys.argv[1:]), "runs": runs}
        (args.out / "image_replay_memory.json").write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
