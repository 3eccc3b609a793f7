"""Would `mujoco.batch` step the K twins of a lockstep group faster than a loop over K MjData?

Issue 11 suggests MuJoCo 4's `mujoco.batch.Batch` (many simulations of one model on a thread
pool) for the K twins of `train --seeds`. The twin's firmware emulation moves each servo's
setpoint once per 10 ms control tick (`twin/sim/physics.py`), so the physics is stepped one tick
(two 5 ms mj_steps) at a time, between pieces of Python, whichever stepper runs it. This script
measures that pattern on the twin's model, in one run: K simulations, new random controls every
150 ticks (an env step's length), each tick written then stepped, by

  loop       mj_step(model, data_k, nstep=2) for k = 1..K (what the lockstep env worker does)
  batch(n)   Batch(model, K, nthread=n, persistent=True): ctrl written through bind(), step(nstep=2)

Rounds alternate between the three and each figure is the best of its rounds. It also checks
that the batch's states equal the loop's, bit for bit.

    .venv/bin/python benchmarks/batch_physics.py [--ks 2,3,5] [--ticks 3000] [--rounds 3]

On a 2-core machine the lockstep loop's updates hold one core and the env worker the other, so a
second physics thread has no free core to run on; run this on an idle machine to see the stepper
alone, and read batch(2) with that in mind.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import mujoco
import mujoco.batch as mjbatch
import numpy as np

SCENE = Path(__file__).resolve().parents[1] / "models" / "scene.xml"
SUBSTEPS = 2  # 5 ms physics steps per 10 ms control tick (twin/sim/physics.py)
TICKS_PER_TARGET = 150  # ~1.5 s of simulated time per env step under random actions


def _controls(model: mujoco.MjModel, k: int, ticks: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    return rng.uniform(lo, hi, size=(ticks // TICKS_PER_TARGET + 1, k, model.nu))


def run_loop(model: mujoco.MjModel, ctrls: np.ndarray, ticks: int) -> tuple[float, np.ndarray]:
    datas = [mujoco.MjData(model) for _ in range(ctrls.shape[1])]
    t0 = time.perf_counter()
    for t in range(ticks):
        row = ctrls[t // TICKS_PER_TARGET]
        for k, d in enumerate(datas):
            d.ctrl[:] = row[k]
            mujoco.mj_step(model, d, nstep=SUBSTEPS)
    return time.perf_counter() - t0, np.stack([d.qpos for d in datas])


def run_batch(model: mujoco.MjModel, ctrls: np.ndarray, ticks: int, nthread: int) -> tuple[float, np.ndarray]:
    batch = mjbatch.Batch(model, ctrls.shape[1], nthread=nthread, persistent=True)
    ctrl = batch.bind("ctrl")
    t0 = time.perf_counter()
    for t in range(ticks):
        ctrl[...] = ctrls[t // TICKS_PER_TARGET]
        batch.step(nstep=SUBSTEPS)
    return time.perf_counter() - t0, np.array(batch.bind("qpos"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ks", default="2,3,5", help="simulations per group (comma-separated)")
    ap.add_argument("--ticks", type=int, default=3000, help="control ticks per measurement")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    model = mujoco.MjModel.from_xml_path(str(SCENE))
    print(f"{model.nq} qpos, {model.nu} actuators, {SUBSTEPS} x {model.opt.timestep * 1e3:.1f} ms per tick; "
          f"{args.ticks} ticks, best of {args.rounds} rounds; microseconds per simulation and tick")
    print("| K | loop | batch, 1 thread | batch, 2 threads | loop / batch(1) | loop / batch(2) | bit-identical |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for k in (int(x) for x in args.ks.split(",")):
        ctrls = _controls(model, k, args.ticks, seed=k)
        best = {"loop": np.inf, 1: np.inf, 2: np.inf}
        same = True
        for _ in range(args.rounds):
            wall, q_loop = run_loop(model, ctrls, args.ticks)
            best["loop"] = min(best["loop"], wall)
            for n in (1, 2):
                wall, q = run_batch(model, ctrls, args.ticks, n)
                best[n] = min(best[n], wall)
                same &= bool(np.array_equal(q, q_loop))
        us = {key: v * 1e6 / (args.ticks * k) for key, v in best.items()}
        print(f"| {k} | {us['loop']:.1f} | {us[1]:.1f} | {us[2]:.1f} | {us['loop'] / us[1]:.2f}x | "
              f"{us['loop'] / us[2]:.2f}x | {'yes' if same else 'NO'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
