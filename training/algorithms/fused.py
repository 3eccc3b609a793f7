"""The lean update path: TD3, DDPG and SAC for K >= 1 seeds at once, over flat stacked parameters.

One implementation per algorithm with a leading seed axis: a single-seed run is K = 1 of it. What
is computed is TorchRL's loss modules' math (TD3Loss, DDPGLoss, SACLoss with the TD(0) estimator,
torch.optim.Adam, SoftUpdate), seed by seed; tests/test_train_agents.py proves it per seed of a
stack: same batch, parameters and noise give the same losses, gradients and updated parameters, to
float tolerance. What differs is only how it is executed, because on 2 CPU cores at batch 32 the
per-op overhead (autograd graph, TensorDict plumbing, Python optimiser loops) costs more than the
math (training.algorithms.flat has the layouts and kernels):

- the K seeds' networks live in flat stacked tensors, so Adam is one fused kernel call per network
  kind for all seeds and a soft target update one `lerp_`; every layer of the K actors is one
  `baddbmm`, the K x 2 critics (K x 1 for DDPG) one more;
- gradients are written by hand (matmul + ReLU mask) straight into the flat gradient buffer: no
  autograd graph, no zero_grad; target values run without any graph; SAC's tanh-Gaussian head is
  differentiated by hand (autograd for scale mappings other than the biased softplus);
- only the TD3 actor loss's critic 1 is evaluated for the actor update (TorchRL evaluates both and
  keeps the first);
- TD3/DDPG target values that share the same target networks (the updates between two actor
  updates) are computed in one pass over their stacked batches: row for row the same numbers;
- updates run with denormals flushed to zero (training.algorithms.flat.flush_denormals).

`FusedSeeds` is the learner of a run's K seeds (training.algorithms.learner.Learner): built once,
each seed's initial weights drawn as its run alone draws them, one stack of K while the seeds'
update counts agree (seeds resumed at other counts update in stacks of their own until level). A
seed's agent (`SeedAgent`: acting, evaluation, checkpoint, best policy) is a view into the stack
that holds it, never a copy. Each seed's noise comes from its own generator, drawn as it would be
alone, so a seed's updates in a stack of K equal its updates alone to float rounding (bit for bit
on the kernels measured: tests/test_train_stacked.py).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F

from training.algorithms.flat import (
    FlatAdam, FlatParams, MLPSpec, backward, check_policy_size, flush_denormals, forward, loss_grad, loss_value,
    padded_zeros, plain_forward, seed_stack, seed_views, stack_shapes,
)
from training.algorithms.networks import safetanh
from training.algorithms.replay import split_rows
from training.timing import Timer

_LOG_SQRT_2PI = math.log(math.sqrt(2.0 * math.pi))
_LOG2 = math.log(2.0)


def _settings(cfg: Any) -> dict[str, Any]:
    """A config's settings but its seed."""
    values = cfg.to_dict() if hasattr(cfg, "to_dict") else dict(vars(cfg))
    values.pop("seed", None)
    return values


class FusedLearner:
    """K seeds' networks, targets and optimisers of one config, and what is common to the
    algorithms: acting, soft updates, each seed's checkpoint state. Subclasses add the update."""

    algo = "base"
    n_critics = 2

    def __init__(self, cfgs: list[Any], obs_dim: int, act_dim: int, generators: list[torch.Generator],
                 init: bool = True, reseed: bool = False, timer: Timer | None = None) -> None:
        """`init`: draw the initial weights from the global torch RNG, seed after seed (actor, then
        critics), as building each seed's TorchRL modules in that order would; False leaves zeros
        for `load_seed` to fill. `reseed`: seed the global RNG with each seed's own seed before its
        weights (a seed's initial weights are then those it has alone: a run of K seeds built at
        once). `timer`: where the update seconds go (a fresh Timer if None)."""
        if not cfgs or len(cfgs) != len(generators):
            raise ValueError("a learner needs one config and one generator per seed")
        first = _settings(cfgs[0])
        differ = sorted({key for c in cfgs[1:] for key, v in _settings(c).items() if first.get(key) != v})
        if differ:
            raise ValueError(f"the seeds of one learner must share their settings but the seed; they differ in {differ}")
        self.cfgs, self.cfg, self.gens = list(cfgs), cfgs[0], list(generators)
        self.k = len(cfgs)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        hidden = tuple(self.cfg.hidden_sizes)
        self.actor_spec = MLPSpec((obs_dim, *hidden, self.actor_out_dim()))
        self.critic_spec = MLPSpec((obs_dim + act_dim, *hidden, 1), stack=self.n_critics)
        self._seed_views: dict[tuple[str, int], dict[str, torch.Tensor]] = {}
        self.actor = FlatParams(stack_shapes(self.actor_spec.sizes, self.k, 1))
        self.critic = FlatParams(stack_shapes(self.critic_spec.sizes, self.k, self.n_critics))
        if init:
            for k in range(self.k):
                if reseed:
                    torch.manual_seed(int(cfgs[k].seed))
                self.actor_spec.init_(self.seed_tensors("actor", k))
                self.critic_spec.init_(self.seed_tensors("critic", k))
        # the targets as padded storages too (the soft update's lerp runs over them whole)
        self._actor_target_storage = self.actor.storage.clone() if self.cfg.target_actor else None
        self._critic_target_storage = self.critic.storage.clone()
        self.actor_target = self._actor_target_storage[: self.actor.numel()] if self.cfg.target_actor else None
        self.critic_target = self._critic_target_storage[: self.critic.numel()]
        self.actor_target_p = self.actor.views(self.actor_target) if self.cfg.target_actor else None
        self.critic_target_p = self.critic.views(self.critic_target)
        self.actor_opt = FlatAdam(self.actor.storage, self.actor.grad_storage, self.cfg.actor_lr, numel=self.actor.numel())
        self.critic_opt = FlatAdam(self.critic.storage, self.critic.grad_storage, self.cfg.critic_lr,
                                   numel=self.critic.numel())
        self.n_updates = 0
        self.timer = timer if timer is not None else Timer()

    def actor_out_dim(self) -> int:
        return self.act_dim

    # --- seed k in the one-seed layout ------------------------------------------------------------
    def _flat(self, which: str) -> tuple[torch.Tensor, FlatParams, bool]:
        """(flat values, the params they are laid out as, one network?) of a tensor kind."""
        net, _, part = which.partition("_")
        if net not in ("actor", "critic") or part not in ("", "target", "grad", "exp_avg", "exp_avg_sq"):
            raise ValueError(f"no such tensor kind {which!r}")
        params = self.actor if net == "actor" else self.critic
        if part in ("exp_avg", "exp_avg_sq"):
            flat = getattr(self.actor_opt if net == "actor" else self.critic_opt, part)
        elif part == "target":
            flat = self.actor_target if net == "actor" else self.critic_target
        else:
            flat = params.grad if part == "grad" else params.data
        if flat is None:
            raise ValueError(f"this {self.algo} learner has no {which}")
        return flat, params, net == "actor"

    def seed_tensors(self, which: str, k: int) -> dict[str, torch.Tensor]:
        """Seed k's `which` (actor, critic, their _target, _grad, _exp_avg, _exp_avg_sq) as views in
        the one-seed layout (MLPSpec's): writing them writes the stack. Made once per kind and seed
        (the flat tensors are never reallocated), since acting reads them every step."""
        views_k = self._seed_views.get((which, k))
        if views_k is None:
            flat, params, actor = self._flat(which)
            views_k = seed_views(params.views(flat), k, 1 if actor else self.n_critics, one_network=actor)
            self._seed_views[(which, k)] = views_k
        return views_k

    def seed_flat(self, which: str, k: int) -> torch.Tensor:
        """Seed k's `which` as one flat copy in the one-seed layout (a single-seed run's checkpoint)."""
        return torch.cat([v.reshape(-1) for v in self.seed_tensors(which, k).values()])

    def write_seed(self, which: str, k: int, flat: torch.Tensor) -> None:
        """Seed k's `which` from one flat tensor in the one-seed layout (`seed_flat`'s)."""
        offset = 0
        for v in self.seed_tensors(which, k).values():
            v.copy_(flat[offset : offset + v.numel()].view(v.shape))
            offset += v.numel()

    def state_of(self, k: int) -> dict[str, Any]:
        """Seed k's checkpoint state, in the format single-seed runs have always written."""
        opt = {}
        for net, o in (("actor", self.actor_opt), ("critic", self.critic_opt)):
            opt[f"{net}_opt"] = {"exp_avg": self.seed_flat(f"{net}_exp_avg", k),
                                 "exp_avg_sq": self.seed_flat(f"{net}_exp_avg_sq", k), "step": o.step_t.clone()}
        return {
            "algo": self.algo,
            "layout": {"actor": self.actor_spec.shapes(), "critic": self.critic_spec.shapes()},
            "actor": self.seed_flat("actor", k),
            "critic": self.seed_flat("critic", k),
            "actor_target": None if self.actor_target is None else self.seed_flat("actor_target", k),
            "critic_target": self.seed_flat("critic_target", k),
            **opt,
            "n_updates": self.n_updates,
            "generator": self.gens[k].get_state(),
        }

    def load_seed(self, k: int, state: dict[str, Any]) -> None:
        """Seed k from `state_of`'s format. The update count and Adam's step count are the
        stack's: a stack's seeds have run the same updates (`stack_seeds` checks it)."""
        if state.get("algo") != self.algo:
            raise ValueError(f"checkpoint holds a {state.get('algo')} agent, this run trains {self.algo}")
        if state["layout"] != {"actor": self.actor_spec.shapes(), "critic": self.critic_spec.shapes()}:
            raise ValueError("checkpoint networks have other layer sizes than this run's config")
        for which in ("actor", "critic", "critic_target") + (("actor_target",) if self.actor_target is not None else ()):
            self.write_seed(which, k, state[which])
        for net, o in (("actor", self.actor_opt), ("critic", self.critic_opt)):
            self.write_seed(f"{net}_exp_avg", k, state[f"{net}_opt"]["exp_avg"])
            self.write_seed(f"{net}_exp_avg_sq", k, state[f"{net}_opt"]["exp_avg_sq"])
            o.step_t.copy_(state[f"{net}_opt"]["step"])
        self.n_updates = int(state["n_updates"])
        self.gens[k].set_state(state["generator"])

    # --- acting: seed k with its own small matmuls (one row), its own generator --------------------
    def policy(self, k: int, obs: torch.Tensor) -> torch.Tensor:
        """Seed k's deterministic actions for a batch of observations (B, obs_dim) -> (B, act_dim)."""
        out = plain_forward(self.seed_tensors("actor", k), self.actor_spec.n_layers, obs)
        return torch.tanh(out[..., : self.act_dim])

    @torch.no_grad()
    def act(self, k: int, obs: torch.Tensor, explore: bool, std: float | None) -> torch.Tensor:
        a = self.policy(k, obs.reshape(1, -1))[0]
        if explore:
            noise = torch.randn(self.act_dim, generator=self.gens[k]) * std
            a = (a + noise).clamp_(-1.0, 1.0)
        return a

    @torch.no_grad()
    def q_of_policy(self, k: int, obs: torch.Tensor) -> torch.Tensor:
        """Seed k's first critic's value of its deterministic action, Q1(s, pi(s)): (B, obs_dim) -> (B,)."""
        x = torch.cat((obs, self.policy(k, obs)), 1).unsqueeze(0)
        q, _ = forward(seed_stack(self.critic.p, k, self.n_critics), self.critic_spec.n_layers, self.n_critics, x)
        return q[0, :, 0]

    # --- updates ----------------------------------------------------------------------------------
    def soft_update(self, actor: bool) -> None:
        tau = self.cfg.tau
        self._critic_target_storage.lerp_(self.critic.storage, tau)
        if actor and self._actor_target_storage is not None:
            self._actor_target_storage.lerp_(self.actor.storage, tau)

    @torch.no_grad()
    def update(self, rows: torch.Tensor, draws: torch.Tensor | None = None) -> None:
        """G updates of every seed: rows (K, G, B, width), seed k's G batches in the replay layout
        (training.algorithms.replay.Layout). `draws`: the updates' random draws given instead of
        taken from the seeds' generators (TD3: the clipped target-policy noise (K, G, B, A); SAC:
        the standard normals (K, 2, G, B, A)), for tests against another implementation's draws."""
        if rows.dim() != 4 or rows.shape[0] != self.k:
            raise ValueError(f"rows must hold {self.k} seeds' batches (K, G, B, W), got shape {tuple(rows.shape)}")
        with flush_denormals():
            self._update(rows, draws)

    def _update(self, rows: torch.Tensor, draws: torch.Tensor | None) -> None:
        raise NotImplementedError

    def losses_of(self, k: int) -> dict[str, torch.Tensor]:
        """Seed k's loss values of the last update (computed on demand, not in the hot loop)."""
        return {}


class FusedTD3(FusedLearner):
    """TD3 (Fujimoto et al. 2018): clipped double-Q, target policy smoothing, delayed actor."""

    algo = "td3"
    n_critics = 2

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._last_diff: torch.Tensor | None = None
        self._last_q: torch.Tensor | None = None

    def _target(self, r, s2, notdone, noise) -> torch.Tensor:
        """Target values for (K, M) transitions: r, notdone (K, M, 1), s2 (K, M, obs)."""
        actor_p = self.actor_target_p if self.actor_target_p is not None else self.actor.p
        na = torch.tanh(forward(actor_p, self.actor_spec.n_layers, 1, s2)[0])
        if noise is not None:
            na = (na + noise).clamp_(-1.0, 1.0)
        qt, _ = forward(self.critic_target_p, self.critic_spec.n_layers, self.n_critics, torch.cat((s2, na), 2))
        qt = qt.view(self.k, self.n_critics, qt.shape[1], 1)
        next_v = qt.amin(1) if self.n_critics > 1 else qt[:, 0]
        return torch.addcmul(r, notdone, next_v, value=self.cfg.gamma)

    def _critic_grads_to(self, sa: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Gradient of TorchRL's value_loss towards targets `y` into critic.grad; returns pred - target."""
        layers, n, b = self.critic_spec.n_layers, self.n_critics, sa.shape[1]
        q, acts = forward(self.critic.p, layers, n, sa)
        diff = q.view(self.k, n, b, 1) - y.unsqueeze(1)
        backward(self.critic.p, self.critic.g, layers, n, acts,
                 loss_grad(diff, self.cfg.critic_loss, b).reshape(self.k * n, b, 1))
        return diff

    def critic_grads(self, s, a, r, s2, term, noise) -> torch.Tensor:
        """TorchRL value_loss per seed (K,), its gradient written into critic.grad; inputs (K, B, .)."""
        diff = self._critic_grads_to(torch.cat((s, a), 2), self._target(r, s2, 1.0 - term, noise))
        return loss_value(diff, self.cfg.critic_loss)

    def actor_grads(self, s: torch.Tensor) -> torch.Tensor:
        """TorchRL actor_loss, -mean Q1(s, pi(s)) per seed, its gradient written into actor.grad;
        returns Q1 (K, B, 1). Q1 is each seed's first critic."""
        a_layers, c_layers, n = self.actor_spec.n_layers, self.critic_spec.n_layers, self.n_critics
        out, a_acts = forward(self.actor.p, a_layers, 1, s)
        pa = torch.tanh(out)
        h, p = self.critic_spec.sizes[1], self.critic.p
        q1 = {"W0": p["W0"][:, :, :h], "b0": p["b0"][:, :, :h]}
        for i in range(1, c_layers):
            q1[f"W{i}"], q1[f"b{i}"] = p[f"W{i}"][::n], p[f"b{i}"][::n]
        q, c_acts = forward(q1, c_layers, 1, torch.cat((s, pa), 2))
        b = s.shape[1]
        dq = torch.full((self.k, b, 1), -1.0 / b)
        da = backward(q1, None, c_layers, 1, c_acts, dq, input_cols=slice(self.obs_dim, None))
        backward(self.actor.p, self.actor.g, a_layers, 1, a_acts, da.mul_(1.0 - pa * pa))  # tanh'
        return q

    def _noise(self, k: int, g: int, b: int) -> torch.Tensor:
        c = self.cfg
        return (torch.randn(g, b, self.act_dim, generator=self.gens[k]) * c.policy_noise).clamp_(-c.noise_clip, c.noise_clip)

    def losses_of(self, k: int) -> dict[str, torch.Tensor]:
        out = {}
        if self._last_diff is not None:
            out["loss_qvalue"] = loss_value(self._last_diff, self.cfg.critic_loss)[k]
        if self._last_q is not None:
            out["loss_actor"] = -self._last_q[k].mean()
        return out

    def _update(self, rows: torch.Tensor, draws: torch.Tensor | None) -> None:
        o, a = self.obs_dim, self.act_dim
        k, n_batches, b = rows.shape[0], rows.shape[1], rows.shape[2]
        sa = rows[..., : o + a]  # observation | action: the critic's input, as stored
        r = rows[..., o + a : o + a + 1]
        s2 = rows[..., o + a + 1 : 2 * o + a + 1]
        notdone = 1.0 - rows[..., 2 * o + a + 1 : 2 * o + a + 2]
        noise = draws
        if noise is None and self.cfg.policy_noise:
            noise = torch.stack([self._noise(j, n_batches, b) for j in range(k)])
        t, delay = self.timer, self.cfg.policy_delay
        y, y_start = None, 0
        for i in range(n_batches):
            t0 = t.now()
            if y is None or i - y_start >= y.shape[1]:
                # The target networks move only with an actor update: every update up to and
                # including the next one (count divisible by the delay) sees the same targets.
                g = min(delay - self.n_updates % delay, n_batches - i)
                y = self._target(r[:, i : i + g].reshape(k, g * b, 1), s2[:, i : i + g].reshape(k, g * b, -1),
                                 notdone[:, i : i + g].reshape(k, g * b, 1),
                                 None if noise is None else noise[:, i : i + g].reshape(k, g * b, -1))
                y, y_start = y.view(k, g, b, 1), i
            self._last_diff = self._critic_grads_to(sa[:, i].contiguous(), y[:, i - y_start])
            t1 = t.now()
            self.critic_opt.step()
            self.n_updates += 1
            t2 = t.now()
            t.add("losses", t1 - t0)
            t.add("optimiser", t2 - t1)
            if self.n_updates % delay == 0:
                self._last_q = self.actor_grads(rows[:, i, :, :o].contiguous())
                t3 = t.now()
                self.actor_opt.step()
                self.soft_update(actor=True)
                t.add("losses", t3 - t2)
                t.add("optimiser", t.now() - t3)


class FusedDDPG(FusedTD3):
    """DDPG as in Fujimoto et al.'s OurDDPG: one critic, target actor and critic, no smoothing."""

    algo = "ddpg"
    n_critics = 1


class FusedSAC(FusedLearner):
    """SAC v2 (Haarnoja et al. 2018b) as TorchRL's SACLoss: twin critics, automatic entropy tuning,
    the K temperatures one (K,) tensor under one fused Adam call."""

    algo = "sac"
    n_critics = 2

    def __init__(self, cfgs: list[Any], obs_dim: int, act_dim: int, generators: list[torch.Generator],
                 init: bool = True, reseed: bool = False, timer: Timer | None = None) -> None:
        super().__init__(cfgs, obs_dim, act_dim, generators, init=init, reseed=reseed, timer=timer)
        self._log_alpha_storage, self._log_alpha_grad_storage = padded_zeros(self.k), padded_zeros(self.k)
        self.log_alpha = self._log_alpha_storage[: self.k]
        self.log_alpha_grad = self._log_alpha_grad_storage[: self.k]
        self.log_alpha.fill_(math.log(self.cfg.alpha_init))
        self.alpha_opt = FlatAdam(self._log_alpha_storage, self._log_alpha_grad_storage, self.cfg.alpha_lr, numel=self.k)
        from tensordict.nn.utils import biased_softplus, mappings

        self._scale_map = mappings(self.cfg.sac_scale_mapping)
        sp = self._scale_map
        self._softplus = (float(sp.bias), float(sp.min_val)) if isinstance(sp, biased_softplus) else None
        self._last: dict[str, torch.Tensor] = {}

    def actor_out_dim(self) -> int:
        return 2 * self.act_dim  # loc and (pre-mapping) scale, as NormalParamExtractor splits them

    def _head(self, z: torch.Tensor, eps: torch.Tensor, keep: bool = False):
        """NormalParamExtractor + TanhNormal.rsample_and_log_prob, as TorchRL computes them
        (elementwise, any leading axes). Returns (action, log_prob) and, with keep=True, what
        `_head_backward` needs."""
        loc, raw = z.chunk(2, -1)
        if self._softplus is not None:  # biased softplus, written out so that its derivative is known
            bias, min_val = self._softplus
            pre = raw + bias
            scale_u = F.softplus(pre) + min_val
        else:
            pre = None
            scale_u = self._scale_map(raw)
        scale = scale_u.clamp_min(self.cfg.sac_scale_lb)
        u = loc + eps * scale
        a = safetanh(u)
        diff = u - loc
        var = scale * scale
        log_normal = -(diff**2) / (2 * var) - scale.log() - _LOG_SQRT_2PI
        log_det = 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))  # torch.distributions.TanhTransform
        logp = (log_normal - log_det).sum(-1)
        if not keep:
            return a, logp
        return a, logp, (pre, scale_u, scale, u, a, diff, var, eps)

    def _head_backward(self, cache, da: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """d/dz of <da, action> + w * sum(log_prob): the chain rule through `_head`, by hand."""
        pre, scale_u, scale, u, a, diff, var, eps = cache
        g_u = da * (1.0 - a * a) + w * (2.0 * torch.tanh(u) - diff / var)  # safetanh', Normal, log-det
        g_loc = g_u + w * diff / var
        g_scale = g_u * eps + w * (diff * diff / (var * scale) - 1.0 / scale)
        g_raw = g_scale * torch.sigmoid(pre) * (scale_u >= self.cfg.sac_scale_lb)
        return torch.cat((g_loc, g_raw), -1)

    @torch.no_grad()
    def act(self, k: int, obs: torch.Tensor, explore: bool, std: float | None) -> torch.Tensor:
        out = plain_forward(self.seed_tensors("actor", k), self.actor_spec.n_layers, obs.reshape(1, -1))
        if not explore:
            return torch.tanh(out[..., : self.act_dim])[0]
        a, _ = self._head(out, torch.randn(1, self.act_dim, generator=self.gens[k]))
        return a[0]

    def grads(self, s, a, r, s2, term, eps_next, eps_actor) -> dict[str, torch.Tensor]:
        """All three SAC losses per seed (K,) at the current parameters (TorchRL SACLoss.forward),
        their gradients written; every input has a leading seed axis (K, B, .)."""
        k, b = s.shape[0], s.shape[1]
        n, a_layers, c_layers = self.n_critics, self.actor_spec.n_layers, self.critic_spec.n_layers
        alpha = self.log_alpha.exp().view(k, 1, 1)
        # critic target: next action from the current actor, target critics, soft value
        z2, _ = forward(self.actor.p, a_layers, 1, s2)
        a2, logp2 = self._head(z2, eps_next)
        qt, _ = forward(self.critic_target_p, c_layers, n, torch.cat((s2, a2), 2))
        next_v = (qt.view(k, n, b, 1) - alpha.unsqueeze(1) * logp2.view(k, 1, b, 1)).amin(1)
        y = torch.addcmul(r, 1.0 - term, next_v, value=self.cfg.gamma)
        q, c_acts = forward(self.critic.p, c_layers, n, torch.cat((s, a), 2))
        diff = q.view(k, n, b, 1) - y.unsqueeze(1)
        # actor: reparameterised action, both critics at their current (pre-update) values
        z, a_acts = forward(self.actor.p, a_layers, 1, s)
        if self._softplus is not None:
            a_rep, logp, cache = self._head(z, eps_actor, keep=True)
        else:  # another scale mapping: let autograd differentiate the head
            with torch.enable_grad():
                z_leaf = z.detach().requires_grad_(True)
                a_rep, logp = self._head(z_leaf, eps_actor)
        qa, qa_acts = forward(self.critic.p, c_layers, n, torch.cat((s, a_rep.detach()), 2))
        qa = qa.view(k, n, b, 1)
        min_q, idx = qa.min(1)
        dqa = torch.zeros_like(qa).scatter_(1, idx.unsqueeze(1), -1.0 / b).view(k * n, b, 1)
        da = backward(self.critic.p, None, c_layers, n, qa_acts, dqa, input_cols=slice(self.obs_dim, None))
        # critic gradients last: the actor's pass above reads the same (pre-update) critic weights
        backward(self.critic.p, self.critic.g, c_layers, n, c_acts, loss_grad(diff, self.cfg.critic_loss, b).reshape(k * n, b, 1))
        if self._softplus is not None:
            dz = self._head_backward(cache, da, alpha / b)
        else:
            with torch.enable_grad():
                dz, = torch.autograd.grad((a_rep, logp), (z_leaf,), (da, (alpha / b).view(k, 1).expand_as(logp)))
        backward(self.actor.p, self.actor.g, a_layers, 1, a_acts, dz)
        # temperature: loss = mean(-log_alpha * (log_prob + target_entropy)), per seed
        shifted = logp.detach() + self.cfg.target_entropy
        self.log_alpha_grad.copy_(-shifted.mean(1))
        return {"diff": diff, "logp": logp.detach(), "min_q": min_q, "alpha": alpha, "shifted": shifted}

    def losses(self, parts: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The loss values (K,) of `grads`' parts."""
        return {"loss_qvalue": loss_value(parts["diff"], self.cfg.critic_loss),
                "loss_actor": (parts["alpha"].view(-1, 1) * parts["logp"] - parts["min_q"].squeeze(-1)).mean(1),
                "loss_alpha": -(self.log_alpha.view(-1, 1) * parts["shifted"]).mean(1)}

    def losses_of(self, k: int) -> dict[str, torch.Tensor]:
        """Seed k's losses of the last update, and as TorchRL's SACLoss reports them beside the
        losses, its temperature alpha and entropy (-mean log-probability of the actor's actions)."""
        if not self._last:
            return {}
        out = {key: v[k] for key, v in self.losses(self._last).items()}
        out["alpha"] = self._last["alpha"].view(-1)[k]
        out["entropy"] = -self._last["logp"][k].mean()
        return out

    def _eps(self, k: int, g: int, b: int) -> torch.Tensor:
        """Standard normal draws: [0] for the next-state actions, [1] for the actor loss's actions."""
        return torch.randn(2, g, b, self.act_dim, generator=self.gens[k])

    def _update(self, rows: torch.Tensor, draws: torch.Tensor | None) -> None:
        s, a, r, s2, term = split_rows(rows, self.obs_dim, self.act_dim)  # each (K, G, B, .)
        n_batches, b = rows.shape[1], rows.shape[2]
        eps = draws if draws is not None else torch.stack([self._eps(j, n_batches, b) for j in range(self.k)])
        t = self.timer
        for i in range(n_batches):
            t0 = t.now()
            self._last = self.grads(s[:, i], a[:, i], r[:, i], s2[:, i], term[:, i], eps[:, 0, i], eps[:, 1, i])
            t1 = t.now()
            self.critic_opt.step()
            self.actor_opt.step()
            self.alpha_opt.step()
            self.soft_update(actor=False)
            self.n_updates += 1
            t.add("losses", t1 - t0)
            t.add("optimiser", t.now() - t1)

    def state_of(self, k: int) -> dict[str, Any]:
        state = super().state_of(k)
        state["log_alpha"] = self.log_alpha[k].clone()
        state["alpha_opt"] = {"exp_avg": self.alpha_opt.exp_avg[k].clone(),
                              "exp_avg_sq": self.alpha_opt.exp_avg_sq[k].clone(), "step": self.alpha_opt.step_t.clone()}
        return state

    def load_seed(self, k: int, state: dict[str, Any]) -> None:
        super().load_seed(k, state)
        self.log_alpha[k] = state["log_alpha"]
        self.alpha_opt.exp_avg[k] = state["alpha_opt"]["exp_avg"]
        self.alpha_opt.exp_avg_sq[k] = state["alpha_opt"]["exp_avg_sq"]
        self.alpha_opt.step_t.copy_(state["alpha_opt"]["step"])


FUSED_LEARNERS: dict[str, type[FusedLearner]] = {"td3": FusedTD3, "ddpg": FusedDDPG, "sac": FusedSAC}


class FusedSeeds:
    """The learner (training.algorithms.learner.Learner) of K fused seeds of one config: one stack
    (one FusedLearner of K seeds) while their update counts agree, which is always for seeds that
    start together. Seeds resumed from checkpoints made at other update counts update in stacks of
    their own until level; an update of the seeds of several stacks, whole and level, runs them as
    one stack again (a finished seed that no longer updates keeps its own). Which stack holds a seed is this object's business: a seed's agent
    (`seed_agent`) asks it every time, so nothing is re-bound."""

    def __init__(self, cfgs: list[Any], obs_dim: int, act_dim: int, generators: list[torch.Generator],
                 reseed: bool = True) -> None:
        """`reseed`: each seed's initial weights drawn after seeding the global torch RNG with its own
        seed (as its run alone draws them); False draws them in sequence from the RNG as it is."""
        self.algo, self.k = cfgs[0].algo, len(cfgs)
        self.cfgs, self.gens = list(cfgs), list(generators)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.timer = Timer()
        self._cls = FUSED_LEARNERS[self.algo]
        self._parts: list[tuple[list[int], FusedLearner]] = [
            (list(range(self.k)), self._cls(self.cfgs, obs_dim, act_dim, self.gens, reseed=reseed, timer=self.timer))]
        self._agents = [SeedAgent(self, k) for k in range(self.k)]

    @classmethod
    def of_agents(cls, agents: list["SeedAgent"]) -> "FusedSeeds":
        """A learner of the seeds of these single-seed agents (of one config), their states copied in;
        the agents stay as they are (tests and benchmarks compare the two)."""
        learner = cls([a.cfg for a in agents], agents[0].obs_dim, agents[0].act_dim, [a.gen for a in agents],
                      reseed=False)
        for k, a in enumerate(agents):
            learner.load_seed(k, a.state_dict())
        return learner

    # --- where a seed lives ------------------------------------------------------------------------
    def part_of(self, k: int) -> tuple[FusedLearner, int]:
        """(the stack holding seed k, its index there)."""
        for members, part in self._parts:
            if k in members:
                return part, members.index(k)
        raise IndexError(f"no seed {k} in a learner of {self.k} seeds")

    def _stack_of(self, seeds: list[int], sources: list[tuple[FusedLearner, int]]) -> FusedLearner:
        """A new stack of `seeds`, each seed's state moved from its (stack, index) in `sources`."""
        part = self._cls([self.cfgs[s] for s in seeds], self.obs_dim, self.act_dim, [self.gens[s] for s in seeds],
                         init=False, timer=self.timer)
        for i, (src, j) in enumerate(sources):
            part.load_seed(i, src.state_of(j))
        return part

    def _split(self, seeds: list[int]) -> None:
        """`seeds` (all of one stack) into a stack of their own; the stack's other seeds stay together."""
        members, part = next((m, p) for m, p in self._parts if seeds[0] in m)
        if sorted(seeds) == members:
            return
        rest = [s for s in members if s not in seeds]
        mine = sorted(seeds)
        self._parts.remove((members, part))
        self._parts += [(mine, self._stack_of(mine, [(part, members.index(s)) for s in mine])),
                        (rest, self._stack_of(rest, [(part, members.index(s)) for s in rest]))]
        self._parts.sort(key=lambda mp: mp[0][0])

    def _merge(self, groups: list[list[int]]) -> None:
        """The stacks of these seeds into one (their update counts agree)."""
        seeds = sorted(s for m in groups for s in m)
        merged = self._stack_of(seeds, [self.part_of(s) for s in seeds])
        self._parts = sorted([mp for mp in self._parts if mp[0] not in groups] + [(seeds, merged)],
                             key=lambda mp: mp[0][0])

    def in_stack(self, k: int) -> bool:
        """Whether seed k's updates run in one computation with other seeds'."""
        return self.part_of(k)[0].k > 1

    def seed_agent(self, k: int) -> "SeedAgent":
        return self._agents[k]

    # --- the seed axis -----------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: torch.Tensor, explore: bool, std: float | None = None,
            seeds: list[int] | None = None) -> torch.Tensor:
        """Actions (K', A) of `seeds` (default all K, in order) for their observations (K', O), each
        seed with its own small matmuls and its own generator, as it acts alone. `std`: the
        exploration noise's std (TD3 / DDPG), recorded in each seed's agent as the one it acts with."""
        seeds = list(range(self.k)) if seeds is None else list(seeds)
        out = []
        for j, s in enumerate(seeds):
            if std is not None:
                self._agents[s].exploration_std = std
            part, i = self.part_of(s)
            out.append(part.act(i, obs[j], explore, self._agents[s].exploration_std))
        return torch.stack(out)

    def random_actions(self, seeds: list[int] | None = None) -> torch.Tensor:
        """Uniform actions (K', A) in [-1, 1], each from its seed's generator (the exploration steps)."""
        seeds = list(range(self.k)) if seeds is None else list(seeds)
        return torch.stack([torch.rand(self.act_dim, generator=self.gens[s]) * 2.0 - 1.0 for s in seeds])

    def update(self, rows: torch.Tensor, seeds: list[int] | None = None, draws: torch.Tensor | None = None) -> None:
        """G updates of each seed of `seeds` (default all K): rows (K', G, B, W), row j seed seeds[j]'s.
        `draws`: as FusedLearner.update's, given for all K seeds (one stack) only."""
        seeds = list(range(self.k)) if seeds is None else list(seeds)
        if rows.dim() != 4 or rows.shape[0] != len(seeds):
            raise ValueError(f"rows must hold {len(seeds)} seeds' batches (K, G, B, W), got shape {tuple(rows.shape)}")
        hit = [(m, part) for m, part in self._parts if any(s in m for s in seeds)]
        if len(hit) > 1 and sorted(seeds) == sorted(s for m, _ in hit for s in m) \
                and len({part.n_updates for _, part in hit}) == 1:
            self._merge([m for m, _ in hit])  # stacks that update whole and level: one stack
        for members, _ in list(self._parts):  # a stack updates whole: seeds updating without its others leave it
            chosen = [s for s in seeds if s in members]
            if chosen and chosen != members:
                self._split(chosen)
        for members, part in self._parts:
            chosen = [seeds.index(s) for s in members if s in seeds]
            if not chosen:
                continue
            if draws is not None and len(self._parts) > 1:
                raise ValueError("draws are given for one stack of every seed")
            part.update(rows if chosen == list(range(len(seeds))) else rows[chosen], draws)

    # --- seed k ------------------------------------------------------------------------------------
    def state_of(self, k: int) -> dict[str, Any]:
        part, i = self.part_of(k)
        return part.state_of(i)

    def load_seed(self, k: int, state: dict[str, Any]) -> None:
        """Seed k from `state_of`'s format. A seed whose update count is not its stack's (a
        checkpoint of another step) moves to a stack of its own first."""
        part, i = self.part_of(k)
        if part.k > 1 and int(state.get("n_updates", -1)) != part.n_updates:
            self._split([k])
            part, i = self.part_of(k)
        part.load_seed(i, state)

    def q_of_policy(self, k: int, obs: torch.Tensor) -> torch.Tensor:
        part, i = self.part_of(k)
        return part.q_of_policy(i, obs)

    def n_updates_of(self, k: int) -> int:
        return self.part_of(k)[0].n_updates


class SeedAgent:
    """Seed k of a fused learner (FusedSeeds) as the single-seed agent interface
    (training.algorithms.agents): acting, evaluation, checkpoint state and best policy all read the
    stack that holds the seed, asked of the learner each time."""

    def __init__(self, seeds: FusedSeeds, k: int) -> None:
        self._seeds, self._k = seeds, k
        self.exploration_std = seeds.cfgs[k].exploration_noise  # the loop sets it per step (a decaying schedule)

    @property
    def learner(self) -> FusedLearner:
        """The stack that holds this seed now."""
        return self._seeds.part_of(self._k)[0]

    @property
    def index(self) -> int:
        """This seed's index in `learner`."""
        return self._seeds.part_of(self._k)[1]

    @property
    def seeds(self) -> FusedSeeds:
        """The learner of the run's seeds this one is seed `seed_index` of."""
        return self._seeds

    seed_index = property(lambda self: self._k)
    algo = property(lambda self: self._seeds.algo)
    cfg = property(lambda self: self._seeds.cfgs[self._k])
    gen = property(lambda self: self._seeds.gens[self._k])
    obs_dim = property(lambda self: self._seeds.obs_dim)
    act_dim = property(lambda self: self._seeds.act_dim)
    n_updates = property(lambda self: self._seeds.n_updates_of(self._k))
    timer = property(lambda self: self._seeds.timer)
    last_losses = property(lambda self: self.learner.losses_of(self.index))

    def act(self, obs: torch.Tensor, explore: bool) -> torch.Tensor:
        return self.learner.act(self.index, obs, explore, self.exploration_std)

    def random_action(self) -> torch.Tensor:
        return self._seeds.random_actions([self._k])[0]

    def policy(self, obs: torch.Tensor) -> torch.Tensor:
        return self.learner.policy(self.index, obs)

    def q_of_policy(self, obs: torch.Tensor) -> torch.Tensor:
        return self._seeds.q_of_policy(self._k, obs)

    def update(self, rows: torch.Tensor, draws: torch.Tensor | None = None) -> None:
        """G updates of this seed alone, rows (G, B, W) (in a stack of its own if it was in one)."""
        self._seeds.update(rows.unsqueeze(0), [self._k], None if draws is None else draws.unsqueeze(0))

    def state_dict(self) -> dict[str, Any]:
        return self._seeds.state_of(self._k)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._seeds.load_seed(self._k, state)

    def tensors(self, which: str) -> dict[str, torch.Tensor]:
        """This seed's `which` (FusedLearner.seed_tensors) as views in the one-seed layout."""
        return self.learner.seed_tensors(which, self.index)

    def policy_fingerprint(self) -> torch.Tensor:
        return self.learner.seed_flat("actor", self.index)

    def load_policy(self, flat: torch.Tensor) -> None:
        """Set the actor's weights from `policy_fingerprint()`'s flat layout (critics untouched)."""
        check_policy_size(flat, sum(v.numel() for v in self.tensors("actor").values()))
        self.learner.write_seed("actor", self.index, flat)


def fused_agent(cfg: Any, obs_dim: int, act_dim: int, generator: torch.Generator) -> SeedAgent:
    """A single-seed agent: seed 0 of a learner of one seed, its weights from the global RNG as it is."""
    return FusedSeeds([cfg], obs_dim, act_dim, [generator], reseed=False).seed_agent(0)


__all__ = ["FUSED_LEARNERS", "FusedDDPG", "FusedLearner", "FusedSAC", "FusedSeeds", "FusedTD3", "SeedAgent",
           "fused_agent"]
