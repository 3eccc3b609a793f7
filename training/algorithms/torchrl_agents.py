"""The reference update path: TorchRL's TD3Loss, DDPGLoss and SACLoss, torch.optim.Adam and SoftUpdate.

This is the definition the fused path (training/algorithms/fused.py) is tested against, and `impl = "torchrl"`
trains with it directly (slower: benchmarks/train_speed.py), as do the lab's BatchNorm networks
(training/algorithms/networks.py). Networks are built from
nn.Linear in the order actor, critic 1, critic 2, so that from the same global seed both paths start
from the same weights.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.objectives import DDPGLoss, SACLoss, SoftUpdate, TD3Loss, ValueEstimators

from training.algorithms.flat import MLPSpec, check_policy_size, flush_denormals
from training.algorithms.losses import MinQTD3Loss
from training.algorithms.networks import (
    CLAMPED_EXP, ClampedExpScale, QNet, actor_body, critic_body, initialise, linears, safetanh,
)
from training.algorithms.replay import split_rows
from training.timing import Timer


def copy_plain_into_linears(p: dict[str, torch.Tensor], layers: list[nn.Linear]) -> None:
    """Fused plain layout (W (in, out), b) -> nn.Linear (weight (out, in), bias)."""
    with torch.no_grad():
        for i, lin in enumerate(layers):
            lin.weight.copy_(p[f"W{i}"].t())
            lin.bias.copy_(p[f"b{i}"].reshape(-1))


def copy_linears_into_plain(layers: list[nn.Linear], p: dict[str, torch.Tensor]) -> None:
    with torch.no_grad():
        for i, lin in enumerate(layers):
            p[f"W{i}"].copy_(lin.weight.t())
            p[f"b{i}"].copy_(lin.bias.view_as(p[f"b{i}"]))


class TorchRLAgent:
    """Same interface as training.algorithms.fused.SeedAgent, computed by TorchRL's loss modules."""

    def __init__(self, cfg: Any, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.cfg, self.algo = cfg, cfg.algo
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.gen = generator
        self.exploration_std = cfg.exploration_noise  # the loop sets it per step (a decaying schedule)
        hidden = tuple(cfg.hidden_sizes)
        n_critics = 1 if cfg.algo == "ddpg" else 2
        spec = Bounded(-1.0, 1.0, shape=(act_dim,))
        net = cfg.network
        if cfg.algo == "sac":
            head = ClampedExpScale() if cfg.sac_scale_mapping == CLAMPED_EXP else \
                NormalParamExtractor(scale_mapping=cfg.sac_scale_mapping, scale_lb=cfg.sac_scale_lb)
            body = actor_body(net, (obs_dim, *hidden, 2 * act_dim), head)
            module = TensorDictModule(body, in_keys=["observation"], out_keys=["loc", "scale"])
            self.actor = ProbabilisticActor(
                module, in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
                distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=False,
            )
        else:
            self.actor = TensorDictModule(actor_body(net, (obs_dim, *hidden, act_dim), nn.Tanh()),
                                          in_keys=["observation"], out_keys=["action"])
        self.critics = [
            TensorDictModule(QNet(critic_body(net, (obs_dim + act_dim, *hidden, 1))),
                             in_keys=["observation", "action"], out_keys=["state_action_value"])
            for _ in range(n_critics)
        ]
        for module in (self.actor, *self.critics):
            initialise(module, cfg.weight_init)
        self.actor_spec = MLPSpec((obs_dim, *hidden, 2 * act_dim if cfg.algo == "sac" else act_dim))
        self.critic_spec = MLPSpec((obs_dim + act_dim, *hidden, 1), stack=n_critics)
        self.loss = self._make_loss(spec)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        self.updater = SoftUpdate(self.loss, tau=cfg.tau)
        # torch's fused Adam, and the critics evaluated one after the other (deactivate_vmap): the same
        # losses, faster at the lab's 1024 wide than the foreach Adam and vmapped critics
        # (benchmarks/lab_update_cost.py)
        self.actor_opt = torch.optim.Adam(_trainable(self.loss.actor_network_params), lr=cfg.actor_lr, fused=True)
        critic_params = self.loss.qvalue_network_params if cfg.algo != "ddpg" else self.loss.value_network_params
        self.critic_opt = torch.optim.Adam(_trainable(critic_params), lr=cfg.critic_lr, fused=True)
        self.alpha_opt = torch.optim.Adam([self.loss.log_alpha], lr=cfg.alpha_lr, fused=True) if cfg.algo == "sac" else None
        self.n_updates = 0
        self.timer = Timer()
        self.last_losses: dict[str, torch.Tensor] = {}
        # TorchRL's losses draw from torch's global generator (TD3's target-policy noise, SAC's
        # samples), which a process shares: each agent keeps its own state of it, swapped in around
        # its updates, so that a seed's draws are its own beside other seeds (a lockstep group)
        self.loss_rng_state = torch.get_rng_state()

    def _make_loss(self, spec: Bounded):
        c = self.cfg
        if c.algo == "td3":
            loss_class = MinQTD3Loss if c.td3_actor_loss == "min" else TD3Loss
            return loss_class(self.actor, self.critics, action_spec=spec, num_qvalue_nets=2,
                              policy_noise=c.policy_noise, noise_clip=c.noise_clip, loss_function=c.critic_loss,
                              delay_actor=True, delay_qvalue=True, deactivate_vmap=True)
        if c.algo == "ddpg":
            return DDPGLoss(self.actor, self.critics[0], loss_function=c.critic_loss,
                            delay_actor=bool(c.target_actor), delay_value=True)
        return SACLoss(self.actor, self.critics, num_qvalue_nets=2, loss_function=c.critic_loss,
                       alpha_init=c.alpha_init, target_entropy=c.target_entropy, action_spec=spec,
                       delay_actor=False, delay_qvalue=True, deactivate_vmap=True)

    # parameter access (for equivalence tests and conversions) ----------------------------------
    def _critic_params(self, target: bool):
        if self.algo == "ddpg":
            p = self.loss.target_value_network_params if target else self.loss.value_network_params
            return [p]
        p = self.loss.target_qvalue_network_params if target else self.loss.qvalue_network_params
        return [p[k] for k in range(p.shape[0])]

    def _actor_params(self, target: bool):
        return self.loss.target_actor_network_params if target else self.loss.actor_network_params

    def read_fused(self, actor_p: dict, critic_p: dict, target: bool = False) -> None:
        """Copy this agent's (target) weights into fused-layout views."""
        with self._actor_params(target).to_module(self.actor):
            copy_linears_into_plain(linears(self.actor), actor_p)
        for k, params in enumerate(self._critic_params(target)):
            with params.to_module(self.critics[0]):
                copy_linears_into_plain(linears(self.critics[0]), self.critic_spec.net(critic_p, k))

    def write_fused(self, actor_p: dict, critic_p: dict, target: bool = False) -> None:
        """Set this agent's (target) weights from fused-layout views."""
        with self._actor_params(target).to_module(self.actor):
            copy_plain_into_linears(actor_p, linears(self.actor))
        for k, params in enumerate(self._critic_params(target)):
            with params.to_module(self.critics[0]):
                copy_plain_into_linears(self.critic_spec.net(critic_p, k), linears(self.critics[0]))

    # acting ----------------------------------------------------------------------------------
    @contextmanager
    def _acting(self) -> Iterator[None]:
        """The online actor's weights, in eval mode: BatchNorm layers use their running statistics,
        as the lab's `select_action_from_policy` (`self.actor_net.eval()` ... `self.actor_net.train()`)."""
        self.actor.eval()
        try:
            with self.loss.actor_network_params.to_module(self.actor):
                yield
        finally:
            self.actor.train()

    @torch.no_grad()
    def policy(self, obs: torch.Tensor) -> torch.Tensor:
        td = TensorDict({"observation": obs}, obs.shape[:-1])
        with self._acting():
            if self.algo == "sac":
                with set_exploration_type(ExplorationType.DETERMINISTIC):
                    loc = self.actor[0](td)["loc"]
                return torch.tanh(loc)
            return self.actor(td)["action"]

    @torch.no_grad()
    def act(self, obs: torch.Tensor, explore: bool) -> torch.Tensor:
        if self.algo == "sac" and explore:
            td = TensorDict({"observation": obs.reshape(1, -1)}, [1])
            with self._acting():
                out = self.actor[0](td)
            eps = torch.randn(1, self.act_dim, generator=self.gen)
            return safetanh(out["loc"] + eps * out["scale"])[0]
        a = self.policy(obs.reshape(1, -1))[0]
        if explore:
            a = (a + torch.randn(self.act_dim, generator=self.gen) * self.exploration_std).clamp_(-1.0, 1.0)
        return a

    def random_action(self) -> torch.Tensor:
        return torch.rand(self.act_dim, generator=self.gen) * 2.0 - 1.0

    @torch.no_grad()
    def q_of_policy(self, obs: torch.Tensor) -> torch.Tensor:
        """The first critic's value of the deterministic action, Q1(s, pi(s)): (B, obs_dim) -> (B,),
        as the fused path's (summary.json's critic check). The actor acts as it does in an episode
        (eval mode); the lab's critics keep no running statistics (training.algorithms.networks), so
        their BatchNorm normalises over the B states given, as in every update: value many together."""
        if self.cfg.network == "lab-bn" and obs.shape[0] < 2:
            raise ValueError("the lab's critics normalise over the batch (BatchNorm without running "
                             f"statistics): give q_of_policy at least 2 states, not {obs.shape[0]}")
        action = self.policy(obs)
        with self._critic_params(False)[0].to_module(self.critics[0]):
            return self.critics[0].module(obs, action).reshape(-1)

    # updates ---------------------------------------------------------------------------------
    @staticmethod
    def batch_td(rows: torch.Tensor, obs_dim: int, act_dim: int) -> TensorDict:
        s, a, r, s2, term = split_rows(rows, obs_dim, act_dim)
        t = term.bool()
        return TensorDict({"observation": s, "action": a,
                           "next": {"observation": s2, "reward": r, "terminated": t, "done": t.clone()}},
                          rows.shape[:-1])

    def update_one(self, batch: TensorDict) -> dict[str, torch.Tensor]:
        t = self.timer
        c = self.cfg
        t0 = t.now()
        if self.algo == "sac" and c.sac_update == "critic-first":
            return self._sac_critic_first(batch)
        if self.algo == "sac":
            out = self.loss(batch)
            total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
            for opt in (self.actor_opt, self.critic_opt, self.alpha_opt):
                opt.zero_grad()
            total.backward()
            t1 = t.now()
            for opt in (self.actor_opt, self.critic_opt, self.alpha_opt):
                opt.step()
            self.updater.step()
            self.n_updates += 1
            t.add("losses", t1 - t0)
            t.add("optimiser", t.now() - t1)
            return {k: torch.as_tensor(out[k]).detach() for k in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha",
                                                                  "entropy")}
        losses = {}
        if self.algo == "td3":
            lq, _ = self.loss.value_loss(batch)
        else:
            lq, _ = self.loss.loss_value(batch)
        self.critic_opt.zero_grad()
        lq.backward()
        t1 = t.now()
        self.critic_opt.step()
        self.n_updates += 1
        t2 = t.now()
        t.add("losses", t1 - t0)
        t.add("optimiser", t2 - t1)
        losses["loss_qvalue"] = lq.detach()
        if self.n_updates % c.policy_delay == 0:
            if self.algo == "td3":
                la, _ = self.loss.actor_loss(batch)
            else:
                la, _ = self.loss.loss_actor(batch)
            self.actor_opt.zero_grad()
            la.backward()
            t3 = t.now()
            self.actor_opt.step()
            self.updater.step()
            t.add("losses", t3 - t2)
            t.add("optimiser", t.now() - t3)
            losses["loss_actor"] = la.detach()
        return losses

    def _sac_critic_first(self, batch: TensorDict) -> dict[str, torch.Tensor]:
        """The lab's SAC order (cares_reinforcement_learning 4e7fdcd, SAC.train_policy): the critics
        step first, the actor's loss is then taken against the stepped critics, then the temperature
        steps on that loss's log-probabilities, then the targets follow."""
        t = self.timer
        t0 = t.now()
        lq, _ = self.loss.qvalue_v2_loss(batch)
        self.critic_opt.zero_grad()
        lq.backward()
        self.critic_opt.step()
        la, meta = self.loss.actor_loss(batch)
        self.actor_opt.zero_grad()
        la.backward()
        self.actor_opt.step()
        lalpha = self.loss.alpha_loss(meta["log_prob"]).mean()
        self.alpha_opt.zero_grad()
        lalpha.backward()
        self.alpha_opt.step()
        self.updater.step()
        self.n_updates += 1
        t.add("losses", t.now() - t0)  # losses and steps interleave: all counted as losses
        return {"loss_actor": la.detach(), "loss_qvalue": lq.detach(), "loss_alpha": lalpha.detach(),
                "alpha": self.loss.log_alpha.detach().exp(), "entropy": -meta["log_prob"].detach().mean()}

    def update(self, rows: torch.Tensor) -> None:
        """G updates, rows (G, B, width), on the agent's own state of torch's global generator, with
        denormals flushed as the fused path's (flat.flush_denormals: the same parameters, without
        x86's slow arithmetic on the Adam moments that decay there)."""
        td = self.batch_td(rows, self.obs_dim, self.act_dim)
        with torch.random.fork_rng(devices=[]), flush_denormals():
            torch.set_rng_state(self.loss_rng_state)
            for i in range(rows.shape[0]):
                self.last_losses = self.update_one(td[i])
            self.loss_rng_state = torch.get_rng_state()

    # state -----------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "algo": self.algo,
            "impl": "torchrl",
            "loss": {k: v.clone() for k, v in self.loss.state_dict().items()},
            # copies: torch's optimiser state_dict holds the live moment and step tensors, and
            # Optimizer.load_state_dict keeps them, so an agent loaded from another in the same process
            # would step the other's (its steps counted twice)
            "actor_opt": copy.deepcopy(self.actor_opt.state_dict()),
            "critic_opt": copy.deepcopy(self.critic_opt.state_dict()),
            "alpha_opt": None if self.alpha_opt is None else copy.deepcopy(self.alpha_opt.state_dict()),
            "n_updates": self.n_updates,
            "generator": self.gen.get_state(),
            "loss_rng_state": self.loss_rng_state.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("algo") != self.algo or state.get("impl") != "torchrl":
            raise ValueError(f"checkpoint holds a {state.get('algo')}/{state.get('impl', 'fused')} agent, "
                             f"this run trains {self.algo}/torchrl")
        self.loss.load_state_dict(state["loss"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        if self.alpha_opt is not None:
            self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.n_updates = int(state["n_updates"])
        self.gen.set_state(state["generator"])
        # checkpoints from before agents kept their own: the run's global generator, restored before this
        self.loss_rng_state = state.get("loss_rng_state", torch.get_rng_state()).clone()

    def policy_fingerprint(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1).clone() for p in self.loss.actor_network_params.values(True, True)])

    @torch.no_grad()
    def load_policy(self, flat: torch.Tensor) -> None:
        """Set the actor's weights from `policy_fingerprint()`'s flat layout (critics untouched)."""
        params = list(self.loss.actor_network_params.values(True, True))
        check_policy_size(flat, sum(p.numel() for p in params))
        offset = 0
        for p in params:
            p.copy_(flat[offset : offset + p.numel()].view_as(p))
            offset += p.numel()


def _trainable(params) -> list[torch.Tensor]:
    """The parameters an optimiser steps: not BatchNorm's running statistics (buffers)."""
    return [p for p in params.values(True, True) if p.requires_grad]
