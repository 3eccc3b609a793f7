"""The actor and critic modules the TorchRL update path trains: plain MLPs, or the lab's BatchNorm nets.

`network = "mlp"`: Linear -> ReLU ... Linear, the TD3 reference's and the SAC paper's networks (and
the fused path's, which is tested equal to these).

`network = "lab-bn"`: the networks of the paper's lab's code (UoA-CARES/gripper_gym b379990,
`scripts/networks/{TD3,DDPG,SAC}/{Actor,Critic}.py`; quoted in docs/sources.md): every hidden layer
Linear -> ReLU -> BatchNorm1d in the actor; in each critic head only the first hidden layer has the
BatchNorm (`q1 = F.relu(self.h_linear_1(obs_action)); q1 = self.bn_1(q1); q1 =
F.relu(self.h_linear_2(q1)); q1 = self.h_linear_3(q1)`).

BatchNorm modes follow the lab's algorithms (cares_reinforcement_learning 4e7fdcd): the online actor
acts in eval mode (running statistics) and trains in train mode (batch statistics, which also update
the running ones); targets and critics are never put in eval mode. So a critic's running statistics
are never read, and its BatchNorm layers keep none (`track_running_stats=False` computes the same
outputs in train mode, and lets TorchRL's losses evaluate the critics under vmap).
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.modules.distributions.utils import safetanh_noeps as safetanh  # noqa: F401 - re-exported

from training.config import CLAMPED_EXP, NETWORKS, WEIGHT_INITS

# `safetanh`: TorchRL's tanh with clamped output and the straight-through derivative its TanhNormal
# uses; both update paths squash SAC's Gaussian samples with it (fused.FusedSAC, torchrl_agents).

# The lab's SAC actor clamps log_std to [log_sig_min, log_sig_max] before exp (networks/SAC/Actor.py)
LAB_LOG_STD_MIN, LAB_LOG_STD_MAX = -20.0, 2.0


def make_mlp(sizes: tuple[int, ...], tail: nn.Module | None = None, batch_norm_layers: int = 0,
             track_running_stats: bool = True) -> nn.Sequential:
    """Linear layers of `sizes` with ReLU between them; the first `batch_norm_layers` hidden layers
    are followed by BatchNorm1d after their ReLU (the lab's order); `tail` after the last Linear."""
    layers: list[nn.Module] = []
    n_hidden = len(sizes) - 2
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < n_hidden:
            layers.append(nn.ReLU())
            if i < batch_norm_layers:
                layers.append(nn.BatchNorm1d(sizes[i + 1], track_running_stats=track_running_stats))
    if tail is not None:
        layers.append(tail)
    return nn.Sequential(*layers)


class QNet(nn.Module):
    """Q(s, a) = MLP(cat(s, a)), as in the TD3 reference."""

    def __init__(self, body: nn.Sequential) -> None:
        super().__init__()
        self.net = body

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((observation, action), -1))


class ClampedExpScale(nn.Module):
    """(..., 2 * A) -> (loc, scale) with scale = exp(clamp(log_std)): the lab's SAC actor head
    (`log_std = torch.clamp(log_std, min=self.log_sig_min, max=self.log_sig_max)`; `std = log_std.exp()`)."""

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, log_std = x.chunk(2, -1)
        return loc, log_std.clamp(LAB_LOG_STD_MIN, LAB_LOG_STD_MAX).exp()


def actor_body(network: str, sizes: tuple[int, ...], tail: nn.Module | None) -> nn.Sequential:
    """The actor's layers: BatchNorm after every hidden layer for "lab-bn"."""
    check_network(network)
    return make_mlp(sizes, tail, batch_norm_layers=len(sizes) - 2 if network == "lab-bn" else 0)


def critic_body(network: str, sizes: tuple[int, ...]) -> nn.Sequential:
    """One critic head's layers: BatchNorm after the first hidden layer only for "lab-bn"."""
    check_network(network)
    return make_mlp(sizes, batch_norm_layers=1 if network == "lab-bn" else 0, track_running_stats=False)


def initialise(module: nn.Module, weight_init: str) -> None:
    """"torch": nn.Linear's own initialisation (already done); "orthogonal": the lab's TD3
    `weight_init` (networks/weight_bias_init.py: `nn.init.orthogonal_(m.weight.data)`,
    `m.bias.data.fill_(0.0)`), drawn in module order from the global torch RNG."""
    if weight_init not in WEIGHT_INITS:
        raise ValueError(f"unknown weight_init {weight_init!r}; valid: {', '.join(WEIGHT_INITS)}")
    if weight_init == "torch":
        return
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight)
                m.bias.zero_()


def check_network(network: str) -> None:
    if network not in NETWORKS:
        raise ValueError(f"unknown network {network!r}; valid: {', '.join(NETWORKS)}")


def linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]
