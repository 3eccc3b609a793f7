"""A pixel learner in the style of DrQ-v2 (Yarats et al. 2021, "Mastering Visual Continuous Control:
Improved Data-Augmented Reinforcement Learning"): TD3 over a small convolutional encoder, with
random-shift augmentation, one seed (the Agent interface: training.algorithms.agents).

    pixels (H, W, k*3 uint8) -> /255 - 0.5 -> 4 x [conv 3x3, 32 filters (the first stride 2), ReLU]
        -> flatten -> Linear -> LayerNorm -> tanh (`feature_dim` features)        the encoder
    features [+ parts of the env's vector: `state` "joints" / "goal"]        -> actor, 2 critics (MLPs)

The encoder is DrQ-v2's (its `Encoder`: 4 convs of 32 filters, 3x3, stride 2 then 1; and the
`trunk`: Linear + LayerNorm + Tanh, which DrQ-v2 gives the actor and the critic each and which here
the two share, as in DrQ (Kostrikov et al. 2020) and SAC-AE: one trunk, trained with the encoder
by the critic's loss). The critic's gradients train the encoder; the actor reads detached features,
so the actor's loss never moves it (DrQ-v2: `obs = obs.detach()` in update_actor). Augmentation:
every sampled picture is padded by `shift_pad` (4) pixels, replicating its edge, and cropped back at
a random integer offset, the obs and the next obs each with their own offsets (DrQ-v2's
RandomShiftsAug, whose bilinear grid_sample at integer shifts is this crop); the offsets come from
the agent's own generator `aug_gen`. The target of the critics is computed from the online encoder's
features of the next (shifted) picture, without gradient (DrQ-v2 keeps no target encoder).

TorchRL: the actor and critic updates are TorchRL's TD3Loss (target-policy smoothing, clipped
double Q, the TD(0) target) and its SoftUpdate, on the feature vector as "observation"; the encoder
sits outside the loss, as TD3Loss takes one observation key, and its optimiser steps with the
critic's. n-step returns (DrQ-v2 uses 3) are not implemented: the TD(0) target, n = 1.

Defaults that differ from TD3's (DrQ-v2's): no policy delay, target-policy noise clipped at 0.3,
exploration noise 0.2 (DrQ-v2 anneals 1.0 -> 0.1; the loop's exploration_noise_decay can).
Pictures observed: `training.algorithms.image_replay.ImageReplay` holds them, each frame once.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators

from training.algorithms.flat import check_policy_size
from training.algorithms.networks import QNet, make_mlp
from training.config import PIXEL_STATE_PARTS
from training.timing import Timer
from twin.observation import GOAL_ANGLE, JOINTS, PIXELS_SIDE

# The parts of the env's vector observation (twin.observation) a pixel learner may take beside the
# picture (training.config.PIXEL_STATE_PARTS names them): where each lies in the vector
STATE_PARTS: dict[str, slice] = {"joints": JOINTS, "goal": slice(GOAL_ANGLE, GOAL_ANGLE + 1)}
assert tuple(STATE_PARTS) == PIXEL_STATE_PARTS, "training.config.PixelStatePart and STATE_PARTS name the same parts"



@dataclass(frozen=True)
class PixelSpec:
    """What the pixel learner sees and how it encodes it."""

    side: int = PIXELS_SIDE  # square pictures, side x side
    channels: int = 3  # of one frame (RGB)
    frame_stack: int = 1  # frames side by side on the channel axis, oldest first
    state: tuple[str, ...] = ()  # STATE_PARTS taken from the vector observation beside the picture
    filters: int = 32
    conv_layers: int = 4
    feature_dim: int = 50
    shift_pad: int = 4

    def __post_init__(self) -> None:
        unknown = [p for p in self.state if p not in STATE_PARTS]
        if unknown:
            raise ValueError(f"pixel state {unknown} unknown; valid: {', '.join(STATE_PARTS)}")
        if self.frame_stack < 1 or self.conv_layers < 1:
            raise ValueError("frame_stack and conv_layers must be 1 or more")

    @property
    def state_dim(self) -> int:
        return sum(STATE_PARTS[p].stop - STATE_PARTS[p].start for p in self.state)

    def state_of(self, observation: torch.Tensor) -> torch.Tensor:
        """The parts of the vector observation (..., obs_dim) the learner takes, (..., state_dim)."""
        if not self.state:
            return observation[..., :0]
        return torch.cat([observation[..., STATE_PARTS[p]] for p in self.state], dim=-1)

    @classmethod
    def of(cls, cfg: Any) -> PixelSpec:
        """The spec a run's config gives: its `pixel_state`; one frame (the loop acts on the env's
        latest picture; a stack needs the loop to keep the last k frames of each episode)."""
        return cls(state=tuple(cfg.pixel_state))


def random_shift(pixels: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Each picture of `pixels` (N, H, W, C; any dtype) shifted by a random integer offset in
    [-pad, pad] on each axis, its edge pixels repeated into what comes in (DrQ-v2's random shift:
    replicate-pad by `pad`, crop back to H x W). The offsets come from `generator`."""
    n, h, w, _ = pixels.shape
    if pad == 0:
        return pixels
    padded = nn.functional.pad(pixels.permute(0, 3, 1, 2).float(), (pad, pad, pad, pad), mode="replicate")
    padded = padded.to(pixels.dtype).permute(0, 2, 3, 1)  # (N, H + 2 pad, W + 2 pad, C)
    dy = torch.randint(0, 2 * pad + 1, (n, 1), generator=generator)
    dx = torch.randint(0, 2 * pad + 1, (n, 1), generator=generator)
    rows = (torch.arange(h).unsqueeze(0) + dy).unsqueeze(-1)  # (N, H, 1)
    cols = (torch.arange(w).unsqueeze(0) + dx).unsqueeze(1)  # (N, 1, W)
    return padded[torch.arange(n).view(n, 1, 1), rows, cols]


class Encoder(nn.Module):
    """DrQ-v2's encoder and a trunk: pictures (N, H, W, C uint8) -> (N, feature_dim) in (-1, 1)."""

    def __init__(self, spec: PixelSpec) -> None:
        super().__init__()
        c = spec.channels * spec.frame_stack
        layers: list[nn.Module] = []
        for i in range(spec.conv_layers):
            layers += [nn.Conv2d(c if i == 0 else spec.filters, spec.filters, 3, stride=2 if i == 0 else 1), nn.ReLU()]
        self.convs = nn.Sequential(*layers)
        with torch.no_grad():
            n_out = self.convs(torch.zeros(1, c, spec.side, spec.side)).numel()
        self.trunk = nn.Sequential(nn.Linear(n_out, spec.feature_dim), nn.LayerNorm(spec.feature_dim), nn.Tanh())

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = pixels.permute(0, 3, 1, 2).float() / 255.0 - 0.5
        return self.trunk(self.convs(x).flatten(1))


class DrQv2Agent:
    """One seed of the pixel learner (the Agent interface): observations are TensorDicts holding
    "pixels" (..., H, W, k*C uint8) and "observation" (..., obs_dim); the loop's SeedLoop gives
    it the seed axis. Built as `DrQv2Agent(cfg, obs_dim, act_dim, generator)` (training.algorithms.learners)."""

    defaults = {"exploration_noise": 0.2, "policy_noise": 0.2, "noise_clip": 0.3, "policy_delay": 1}
    reads_pixels = True  # training.algorithms.learners.reads_pixels

    def __init__(self, cfg: Any, obs_dim: int, act_dim: int, generator: torch.Generator,
                 spec: PixelSpec | None = None) -> None:
        self.cfg, self.algo = cfg, cfg.algo
        self.spec = spec if spec is not None else PixelSpec.of(cfg)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.gen = generator  # acting noise, random actions
        self.aug_gen = torch.Generator().manual_seed(_derived_seed(cfg.seed, 1))  # the shifts
        self.exploration_std: float | None = cfg.exploration_noise
        hidden = tuple(cfg.hidden_sizes)
        self.encoder = Encoder(self.spec)
        n_in = self.spec.feature_dim + self.spec.state_dim
        self.actor = TensorDictModule(make_mlp((n_in, *hidden, act_dim), nn.Tanh()),
                                      in_keys=["observation"], out_keys=["action"])
        critics = [TensorDictModule(QNet(make_mlp((n_in + act_dim, *hidden, 1))),
                                    in_keys=["observation", "action"], out_keys=["state_action_value"])
                   for _ in range(2)]
        self.loss = TD3Loss(self.actor, critics, action_spec=Bounded(-1.0, 1.0, shape=(act_dim,)), num_qvalue_nets=2,
                            policy_noise=cfg.policy_noise, noise_clip=cfg.noise_clip, loss_function=cfg.critic_loss,
                            delay_actor=True, delay_qvalue=True, deactivate_vmap=True)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
        self.critic0 = critics[0]
        self.updater = SoftUpdate(self.loss, tau=cfg.tau)
        self.actor_opt = torch.optim.Adam(list(self.loss.actor_network_params.values(True, True)), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(list(self.loss.qvalue_network_params.values(True, True)), lr=cfg.critic_lr)
        self.encoder_opt = torch.optim.Adam(self.encoder.parameters(), lr=cfg.critic_lr)
        self.n_updates = 0
        self.timer = Timer()
        self.last_losses: dict[str, torch.Tensor] = {}
        # TD3Loss draws its target-policy noise from torch's global generator: the agent keeps its
        # own state of it, swapped in around its updates (as training.algorithms.torchrl_agents)
        self.loss_rng_state = torch.get_rng_state()

    # features --------------------------------------------------------------------------------
    def features(self, obs: TensorDictBase, pixels: torch.Tensor | None = None) -> torch.Tensor:
        """The actor's and critics' input of observations obs (B,): encoded pictures and the state parts."""
        pixels = obs["pixels"] if pixels is None else pixels
        return torch.cat([self.encoder(pixels), self.spec.state_of(obs["observation"].float())], dim=-1)

    def _batched(self, obs: TensorDictBase) -> TensorDictBase:
        if obs.batch_dims == 0:
            return obs.unsqueeze(0)
        return obs

    # acting ----------------------------------------------------------------------------------
    @torch.no_grad()
    def policy(self, obs: TensorDictBase) -> torch.Tensor:
        """Deterministic actions (B, act_dim) for observations (B,)."""
        feats = self.features(obs)
        with self.loss.actor_network_params.to_module(self.actor):
            return self.actor.module(feats)

    @torch.no_grad()
    def act(self, obs: TensorDictBase, explore: bool) -> torch.Tensor:
        a = self.policy(self._batched(obs))[0]
        if explore and self.exploration_std:
            a = (a + torch.randn(self.act_dim, generator=self.gen) * self.exploration_std).clamp_(-1.0, 1.0)
        return a

    def random_action(self) -> torch.Tensor:
        return torch.rand(self.act_dim, generator=self.gen) * 2.0 - 1.0

    @torch.no_grad()
    def q_of_policy(self, obs: TensorDictBase) -> torch.Tensor:
        """Q1(s, pi(s)) of observations (B,): (B,)."""
        feats = self.features(obs)
        with self.loss.actor_network_params.to_module(self.actor):
            action = self.actor.module(feats)
        with self.loss.qvalue_network_params[0].to_module(self.critic0):
            return self.critic0.module(feats, action).reshape(-1)

    # updates ---------------------------------------------------------------------------------
    def update(self, rows: TensorDictBase) -> None:
        """G updates, rows (G, B) of training.algorithms.image_replay.ImageReplay.gather."""
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self.loss_rng_state)
            for i in range(rows.shape[0]):
                self.last_losses = self.update_one(rows[i])
            self.loss_rng_state = torch.get_rng_state()

    def update_one(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        t = self.timer
        t0 = t.now()
        pad = self.spec.shift_pad
        obs_px = random_shift(batch["pixels"], pad, self.aug_gen)
        next_px = random_shift(batch["next_pixels"], pad, self.aug_gen)
        feats = torch.cat([self.encoder(obs_px), self.spec.state_of(batch["observation"])], dim=-1)
        with torch.no_grad():
            next_feats = torch.cat([self.encoder(next_px), self.spec.state_of(batch["next_observation"])], dim=-1)
        term = batch["terminated"].bool()
        td = TensorDict({"observation": feats, "action": batch["action"],
                         "next": {"observation": next_feats, "reward": batch["reward"], "terminated": term,
                                  "done": term.clone()}}, batch.batch_size)
        lq, _ = self.loss.value_loss(td)
        self.critic_opt.zero_grad()
        self.encoder_opt.zero_grad()
        lq.backward()
        self.critic_opt.step()
        self.encoder_opt.step()
        self.n_updates += 1
        losses = {"loss_qvalue": lq.detach()}
        if self.n_updates % self.cfg.policy_delay == 0:
            td.set("observation", feats.detach())  # the actor's loss does not train the encoder
            la, _ = self.loss.actor_loss(td)
            self.actor_opt.zero_grad()
            la.backward()
            self.actor_opt.step()
            self.updater.step()
            losses["loss_actor"] = la.detach()
        t.add("losses_and_optimiser", t.now() - t0)
        return losses

    # state -----------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "algo": self.algo, "impl": "drqv2", "spec": self.spec.__dict__.copy(),
            "encoder": copy.deepcopy(self.encoder.state_dict()),
            "loss": {k: v.clone() for k, v in self.loss.state_dict().items()},
            # copies: an optimiser's state_dict holds its live moment tensors (torchrl_agents says why)
            **{name: copy.deepcopy(getattr(self, name).state_dict()) for name in ("actor_opt", "critic_opt", "encoder_opt")},
            "n_updates": self.n_updates, "generator": self.gen.get_state(), "aug_generator": self.aug_gen.get_state(),
            "loss_rng_state": self.loss_rng_state.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("impl") != "drqv2":
            raise ValueError(f"checkpoint holds a {state.get('algo')}/{state.get('impl', 'fused')} agent, this run trains drqv2")
        if PixelSpec(**{**state["spec"], "state": tuple(state["spec"]["state"])}) != self.spec:
            raise ValueError(f"checkpoint's pixel learner sees {state['spec']}, this run's {self.spec.__dict__}")
        self.encoder.load_state_dict(state["encoder"])
        self.loss.load_state_dict(state["loss"])
        for name in ("actor_opt", "critic_opt", "encoder_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.n_updates = int(state["n_updates"])
        self.gen.set_state(state["generator"])
        self.aug_gen.set_state(state["aug_generator"])
        self.loss_rng_state = state["loss_rng_state"].clone()

    def _policy_params(self) -> list[torch.Tensor]:
        return [*self.encoder.parameters(), *self.loss.actor_network_params.values(True, True)]

    def policy_fingerprint(self) -> torch.Tensor:
        """The policy's weights, one flat copy: the encoder's, then the actor's."""
        return torch.cat([p.detach().reshape(-1).clone() for p in self._policy_params()])

    @torch.no_grad()
    def load_policy(self, flat: torch.Tensor) -> None:
        params = self._policy_params()
        check_policy_size(flat, sum(p.numel() for p in params))
        offset = 0
        for p in params:
            p.copy_(flat[offset : offset + p.numel()].view_as(p))
            offset += p.numel()


def _derived_seed(seed: int, stream: int) -> int:
    """A 63-bit seed for one of a run seed's own streams (independent of the seed's other generators)."""
    return int(np.random.SeedSequence([int(seed), 0xD12, stream]).generate_state(1, dtype=np.uint64)[0] >> 1)


__all__ = ["DrQv2Agent", "Encoder", "PixelSpec", "STATE_PARTS", "random_shift"]
