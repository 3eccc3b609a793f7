"""The fused path's Adam step: the three ways torch 2.13 offers to run its fused CPU Adam kernel.

training.algorithms.flat.FlatAdam calls the functional `torch.optim.adam.adam(fused=True)` on one flat
parameter tensor. The optimiser class `torch.optim.Adam(fused=True)` runs the same function with
more Python around it, the private `torch._fused_adam_` is the kernel with less (all three
bit-identical: tests/test_train_agents.py).
This measures, in one run, the time per optimiser step on the TD3 critic's flat parameters
(two 256x256 critics: ~140,000 floats) and per whole TD3 gradient update (G = 7, batch 32),
interleaving the variants and keeping each one's best of several rounds.

    .venv/bin/python benchmarks/adam_speed.py [--rounds 8]
"""

from __future__ import annotations

import argparse
import time

import torch

import training.algorithms.fused as fused
from training.algorithms.agents import make_agent
from training.algorithms.replay import Layout
from training.config import TrainConfig


class PublicAdam(fused.FlatAdam):
    """FlatAdam on `torch.optim.Adam(fused=True)` (the state kept by the optimiser)."""

    def __init__(self, params: torch.Tensor, grad: torch.Tensor, lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8, **layout) -> None:
        super().__init__(params, grad, lr, betas, eps, **layout)
        params.grad = grad
        self.opt = torch.optim.Adam([params], lr=lr, betas=betas, eps=eps, fused=True)

    def step(self) -> None:
        self.opt.step()


class PrivateAdam(fused.FlatAdam):
    """FlatAdam on the private kernel `torch._fused_adam_` directly."""

    def step(self) -> None:
        self.step_t += 1
        torch._fused_adam_(
            [self.params], [self.grad], [self.exp_avg_storage], [self.exp_avg_sq_storage], [], [self.step_t],
            lr=self.lr, beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0, eps=self.eps,
            amsgrad=False, maximize=False,
        )


VARIANTS = {"torch.optim.adam.adam(fused=True) (FlatAdam)": fused.FlatAdam, "torch._fused_adam_": PrivateAdam,
            "torch.optim.Adam(fused=True)": PublicAdam}


def agent_with(cls: type) -> object:
    torch.manual_seed(0)
    original, fused.FlatAdam = fused.FlatAdam, cls
    try:
        return make_agent(TrainConfig(algo="td3").resolved(), 19, 9, torch.Generator().manual_seed(0))
    finally:
        fused.FlatAdam = original


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(1)
    agents = {name: agent_with(cls) for name, cls in VARIANTS.items()}
    rows = torch.randn(7, 32, Layout(19, 9).width, generator=torch.Generator().manual_seed(1))
    rows[..., -1] = 0.0
    step_best = {name: float("inf") for name in agents}
    update_best = dict(step_best)
    for _ in range(args.rounds):
        for name, agent in agents.items():
            opt = agent.learner.critic_opt
            t0 = time.perf_counter()
            for _ in range(200):
                opt.step()
            step_best[name] = min(step_best[name], (time.perf_counter() - t0) / 200)
            t0 = time.perf_counter()
            for _ in range(20):
                agent.update(rows)
            update_best[name] = min(update_best[name], (time.perf_counter() - t0) / 20 / 7)
    base = "torch.optim.adam.adam(fused=True) (FlatAdam)"
    print(f"{'variant':46s} {'critic Adam step':>18s} {'TD3 update':>12s}  ratio (update)")
    for name in agents:
        print(f"{name:46s} {step_best[name] * 1e6:15.1f} us {update_best[name] * 1e3:9.3f} ms  "
              f"{update_best[name] / update_best[base]:.3f}x")


if __name__ == "__main__":
    main()
