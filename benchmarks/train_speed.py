"""Training speed at the paper's settings (batch 32, G = 7, 256x256 networks), per algorithm.

For each algorithm, in one run of this script:
  1. the project's loop (training.run.loop.Trainer, fused update path) on the MuJoCo twin: a short
     exploration phase, then N training steps; prints gradient updates/s, env steps/s and where
     the time goes (env waited for, acting, sampling, losses, optimiser, evaluation, checkpoints,
     other); once with the env stepping beside the updates (the default) and once without, both
     with a replay buffer given 30,000 synthetic rows first (--buffer-rows), so that the share of
     steps that can run beside their updates is a mid-run's (99 % at 30,000 rows), not a 300-row buffer's;
  2. a plain TorchRL loop on the same env: TorchRL ReplayBuffer (LazyTensorStorage) sampled once
     per update, TD3Loss/DDPGLoss/SACLoss, torch.optim.Adam, SoftUpdate -- the straightforward
     way to write it -- and the speed ratio of (1) against (2);
  3. the projected wall time of the paper's full 60,000-step run from the measured rates (the env
     part is early training's: steps get costlier once the policy pushes the valve).
Updates-only rates on synthetic batches (no env) are printed too, for both paths.

    .venv/bin/python benchmarks/train_speed.py [--algos td3,ddpg,sac] [--steps 300] [--threads 1]

Figures depend on the machine and its load (2 shared cores here): compare numbers from one run.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from training.algorithms.agents import AgentWrapper, make_agent
from training.config import TrainConfig
from training.run.lockstep import train
from training.run.loop import RunHooks, Trainer
from training.timing import Timer

PAPER_STEPS, PAPER_EXPLORATION = 60_000, 1_000


def fused_loop(algo: str, steps: int, exploration: int, threads: int, task: str, overlap: bool = True,
               buffer_rows: int = 0) -> dict:
    cfg = TrainConfig(algo=algo, task=task, total_steps=exploration + steps, exploration_steps=exploration,
                      final_test_steps=0, num_threads=threads, checkpoint_every_episodes=5, overlap_env=overlap)
    # time the training phase only: reset the clocks when exploration ends
    marks: dict[str, float] = {}

    class MarksTheFirstUpdate(AgentWrapper):
        def __init__(self, inner, trainer) -> None:
            super().__init__(inner)
            object.__setattr__(self, "trainer", trainer)

        def update(self, rows) -> None:
            if "t0" not in marks:
                marks["t0"] = time.perf_counter()
                # the first update belongs to step exploration + 1 (counted after its updates
                # when it runs beside them, before them otherwise)
                marks["steps0"] = exploration
                self.trainer.timer.reset()
                self.inner.timer.reset()
                # the sampling of this first batch happened before the reset: count it again
            self.inner.update(rows)

    def fill_buffer(tr: Trainer) -> None:
        # Synthetic rows, so that the share of steps whose batches miss their own new row (and
        # so run beside the env) is a full run's, not that of a buffer of a few hundred rows.
        g = torch.Generator().manual_seed(0)
        for _ in range(buffer_rows):
            tr.buffer.add(torch.rand(tr.obs_dim, generator=g) * 2 - 1, torch.rand(tr.act_dim, generator=g) * 2 - 1,
                          -1.0, torch.rand(tr.obs_dim, generator=g) * 2 - 1, False)

    def training_ended(tr: Trainer) -> None:
        marks["end"] = time.perf_counter()  # the training loop ends here: the final test, plots and summary follow

    hooks = RunHooks(wrap_agent=MarksTheFirstUpdate, started=fill_buffer, training_ended=training_ended)
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg, Path(tmp) / "run", progress=False, hooks=hooks)
        train(tr)
        wall = marks["end"] - marks["t0"]  # the training loop only, not the plots and summary after it
        n_steps = tr.counters.total_steps - marks["steps0"]
        t = tr.timer.as_dict()
        u = tr.agent.timer.as_dict()
        updates = tr.agent.n_updates
        update_threads = tr.update_threads
        beside = tr.steps_beside_updates
    # env time that the loop waited for: all of it, less what ran beside the updates, plus the wait
    # for those steps to finish after the updates
    env_waited = t.get("env", 0.0) - t.get("env_beside_updates", 0.0) + t.get("env_wait", 0.0)
    breakdown = {
        "env": env_waited,
        "acting": t.get("acting", 0.0),
        "sampling": t.get("sampling", 0.0),
        "losses": u.get("losses", 0.0),
        "optimiser": u.get("optimiser", 0.0),
        "evaluation": t.get("evaluation", 0.0),
        "checkpoint": t.get("checkpoint", 0.0),
    }
    breakdown["other"] = max(0.0, wall - sum(breakdown.values()))
    update_s = breakdown["sampling"] + breakdown["losses"] + breakdown["optimiser"]
    return {"wall_s": wall, "steps": n_steps, "updates": updates, "breakdown": breakdown,
            "updates_per_s": updates / update_s, "loop_updates_per_s": updates / wall,
            "env_steps_per_s": n_steps / wall, "env_s_per_step": breakdown["env"] / n_steps,
            "env_beside_updates_s": t.get("env_beside_updates", 0.0), "update_threads": update_threads,
            "steps_beside_updates": beside}


def plain_torchrl_loop(algo: str, steps: int, exploration: int, threads: int, task: str) -> dict:
    """The straightforward TorchRL loop the fused path is compared with."""
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    import twin

    torch.set_num_threads(threads)
    cfg = TrainConfig(algo=algo, task=task, impl="torchrl").resolved()
    torch.manual_seed(cfg.seed)
    env = twin.make_env(task, backend="sim", seed=cfg.seed)
    agent = make_agent(cfg, 19, 9)
    rb = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size,
                      generator=torch.Generator().manual_seed(cfg.seed))
    timer = Timer()
    total = 0
    t_start = None
    updates = 0
    td = env.reset()
    while total < exploration + steps:
        if total == exploration:
            t_start = time.perf_counter()
            timer.reset()
            agent.timer.reset()
        t0 = timer.now()
        a = agent.random_action() if total < exploration else agent.act(td["observation"], explore=True)
        t1 = timer.now()
        td["action"] = a
        td = env.step(td)
        t2 = timer.now()
        timer.add("acting", t1 - t0)
        timer.add("env", t2 - t1)
        total += 1
        nxt = td["next"]
        rb.add(TensorDict({"observation": td["observation"], "action": a,
                           "next": {"observation": nxt["observation"], "reward": nxt["reward"],
                                    "terminated": nxt["terminated"], "done": nxt["terminated"].clone()}}, []))
        if total > exploration:
            for _ in range(cfg.updates_per_step):
                t3 = timer.now()
                batch = rb.sample()
                timer.add("sampling", timer.now() - t3)
                agent.update_one(batch)
                updates += 1
        t4 = timer.now()
        td = env.reset() if bool(nxt["done"]) else env.step_mdp(td)
        timer.add("env", timer.now() - t4)
    wall = time.perf_counter() - t_start
    t, u = timer.as_dict(), agent.timer.as_dict()
    breakdown = {"env": t.get("env", 0.0), "acting": t.get("acting", 0.0), "sampling": t.get("sampling", 0.0),
                 "losses": u.get("losses", 0.0), "optimiser": u.get("optimiser", 0.0)}
    breakdown["other"] = max(0.0, wall - sum(breakdown.values()))
    update_s = breakdown["sampling"] + breakdown["losses"] + breakdown["optimiser"]
    env.close()
    return {"wall_s": wall, "steps": steps, "updates": updates, "breakdown": breakdown,
            "updates_per_s": updates / update_s, "loop_updates_per_s": updates / wall,
            "env_steps_per_s": steps / wall, "env_s_per_step": breakdown["env"] / steps}


def updates_only(algo: str, impl: str, n_env_steps: int, threads: int) -> float:
    """Gradient updates/s on synthetic batches (no env): the update path alone."""
    torch.set_num_threads(threads)
    cfg = TrainConfig(algo=algo, impl=impl).resolved()
    torch.manual_seed(0)
    agent = make_agent(cfg, 19, 9)
    g = torch.Generator().manual_seed(0)
    rows = torch.rand(cfg.updates_per_step, cfg.batch_size, 2 * 19 + 9 + 2, generator=g) * 2 - 1
    rows[..., -1] = (rows[..., -1] > 0.9).float()
    for _ in range(5):
        agent.update(rows)
    t0 = time.perf_counter()
    for _ in range(n_env_steps):
        agent.update(rows)
    return n_env_steps * cfg.updates_per_step / (time.perf_counter() - t0)


def projected_full_run_s(explore_env_s: float, train_step_s: float) -> float:
    return PAPER_EXPLORATION * explore_env_s + (PAPER_STEPS - PAPER_EXPLORATION) * train_step_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", default="td3,ddpg,sac")
    ap.add_argument("--task", default="90")
    ap.add_argument("--steps", type=int, default=300, help="training steps measured in the fused loop")
    ap.add_argument("--baseline-steps", type=int, default=100, help="training steps of the plain TorchRL loop")
    ap.add_argument("--exploration", type=int, default=60, help="random steps before the measured phase")
    ap.add_argument("--threads", default="1", help="comma-separated torch thread counts to measure")
    ap.add_argument("--buffer-rows", type=int, default=30_000,
                    help="synthetic rows put in the fused loops' replay buffer first (a mid-run buffer)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    args = ap.parse_args()
    out = {}
    for threads in [int(x) for x in args.threads.split(",")]:
        for algo in args.algos.split(","):
            fused = fused_loop(algo, args.steps, args.exploration, threads, args.task, True, args.buffer_rows)
            serial = fused_loop(algo, args.steps, args.exploration, threads, args.task, False, args.buffer_rows)
            plain = plain_torchrl_loop(algo, args.baseline_steps, args.exploration, threads, args.task)
            u_fused = updates_only(algo, "fused", 40, threads)
            u_plain = updates_only(algo, "torchrl", 15, threads)
            step_s = 1.0 / fused["env_steps_per_s"]
            projected = projected_full_run_s(fused["env_s_per_step"], step_s)
            non_env_s = (PAPER_STEPS - PAPER_EXPLORATION) * (step_s - fused["env_s_per_step"])
            out[f"{algo}/threads={threads}"] = {"fused": fused, "fused_no_overlap": serial, "plain_torchrl": plain,
                                                "updates_only": {"fused": u_fused, "torchrl": u_plain},
                                                "projected_60k_run_s": projected}
            print(f"\n=== {algo.upper()} (batch 32, G = 7, 256x256, {threads} torch thread(s), task {args.task}, sim)")
            for name, r in (("this project's loop", fused), ("  same, env not beside", serial),
                            ("plain TorchRL loop", plain)):
                b = r["breakdown"]
                share = ", ".join(f"{k} {v:.2f}s ({100 * v / r['wall_s']:.0f}%)" for k, v in b.items())
                print(f"{name:27s} {r['loop_updates_per_s']:7.1f} updates/s in the loop "
                      f"({r['updates_per_s']:6.1f}/s of update time), {r['env_steps_per_s']:5.1f} env steps/s; "
                      f"{r['steps']} steps in {r['wall_s']:.1f}s: {share}")
            print(f"{'env beside the updates':27s} {fused['steps_beside_updates']} of {fused['steps']} steps "
                  f"({fused['env_beside_updates_s']:.2f}s of env) ran beside their updates, "
                  f"{fused['update_threads']} update thread(s) then; loop {fused['env_steps_per_s'] / serial['env_steps_per_s']:.2f}x "
                  f"the steps/s of the same loop without it ({serial['update_threads']} thread(s)). Early training's env "
                  "steps are short, so this gains less here than in a full run")
            print(f"{'ratio fused / plain':27s} {fused['loop_updates_per_s'] / plain['loop_updates_per_s']:7.2f}x updates/s "
                  f"in the loop, {fused['env_steps_per_s'] / plain['env_steps_per_s']:.2f}x env steps/s")
            print(f"{'updates only (no env)':27s} fused {u_fused:.1f}/s, TorchRL loss modules {u_plain:.1f}/s "
                  f"({u_fused / u_plain:.2f}x)")
            print(f"{'projected 60k-step run':27s} {projected / 60:.1f} min at these rates: training side "
                  f"{non_env_s / 60:.1f} min + env {fused['env_s_per_step'] * 1e3:.1f} ms/step. The env cost is "
                  "early-training's; it grows once the policy pushes the valve (see a full run's summary.json)")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
