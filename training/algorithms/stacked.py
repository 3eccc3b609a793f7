"""K seeds' TD3, DDPG or SAC updates as one batched computation.

`StackedTD3` takes K `training.algorithms.fused.FusedTD3` (or `FusedDDPG`) agents of one config, `StackedSAC`
K `FusedSAC` agents, each built with its own seed as a single-seed run builds it, and runs their
updates together: every layer of the K actors is one `baddbmm` over (K, in, out) weights, the
K x 2 critics (K x 1 for DDPG) one more, and each optimiser is one fused Adam call over the K
seeds' parameters side by side (SAC's K temperatures too). The math is the single-seed agent's
`_update`, term for term and in its order (TD3: target groups, delayed actor, soft updates; SAC:
the three losses at the pre-update parameters, then the three Adam steps and the soft update);
what differs is only that batched kernels replace the per-seed ones, so a seed's update equals its
single-seed update to float rounding (tests/test_train_stacked.py compares them). Each seed's
noise comes from its own agent's generator, drawn as the single-seed agent draws it.

Layouts (K seeds, n critics per seed, H hidden units):
  actor      W{i} (K, in_i, out_i), b{i} (K, 1, out_i)
  critics    W0 (K, in, n*H), b0 (K, 1, n*H): each seed's n first layers side by side, as FusedTD3
             keeps them; W{i>0} (K*n, in_i, out_i), b{i>0} (K*n, 1, out_i), seed-major.
Seed k's slices are exactly the single-seed agent's tensors (`to_agents` writes them back), so a
checkpoint stays one file per seed in today's format.

training.run.lockstep steps the K envs around these updates; benchmarks/seeds_speed.py measures them.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from training.algorithms.fused import FlatAdam, FusedAgent, FusedSAC, FusedTD3, _loss_grad, flush_denormals, padded_zeros


class _StackedParams:
    """Named (K*n, ...) tensors as views into one flat tensor, with a matching flat gradient."""

    def __init__(self, shapes: dict[str, tuple[int, ...]]) -> None:
        self.shapes = dict(shapes)
        n = sum(math.prod(s) for s in self.shapes.values())
        # padded as FlatParams is (PAD_FLOATS): every element takes the kernels' vector path
        self.storage, self.grad_storage = padded_zeros(n), padded_zeros(n)
        self.data, self.grad = self.storage[:n], self.grad_storage[:n]
        self.p = self.views(self.data)
        self.g = self.views(self.grad)

    def views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        return _views(flat, self.shapes)


def _shapes(sizes: tuple[int, ...], k: int, n: int) -> dict[str, tuple[int, ...]]:
    out: dict[str, tuple[int, ...]] = {}
    for i in range(len(sizes) - 1):
        fan_in, fan_out = sizes[i], sizes[i + 1]
        if i == 0:
            out["W0"], out["b0"] = (k, fan_in, n * fan_out), (k, 1, n * fan_out)
        else:
            out[f"W{i}"], out[f"b{i}"] = (k * n, fan_in, fan_out), (k * n, 1, fan_out)
    return out


def _forward(p: dict[str, torch.Tensor], n_layers: int, n: int, x: torch.Tensor) -> tuple[torch.Tensor, list]:
    """x (K, B, in) -> (K*n, B, out), and the layer inputs for `_backward`."""
    k, b = x.shape[0], x.shape[1]
    acts = [x]
    h = torch.baddbmm(p["b0"], x, p["W0"])  # (K, B, n*H)
    if n > 1:
        h = h.view(k, b, n, -1).transpose(1, 2).reshape(k * n, b, -1)
    for i in range(1, n_layers):
        h = torch.relu(h)
        acts.append(h)
        h = torch.baddbmm(p[f"b{i}"], h, p[f"W{i}"])
    return h, acts


def _backward(p: dict[str, torch.Tensor], g: dict[str, torch.Tensor] | None, n_layers: int, n: int,
              acts: list, dout: torch.Tensor, input_cols: slice | None = None) -> torch.Tensor | None:
    """Backpropagate dout (K*n, B, out): parameter gradients into `g` (None: constants), and the
    gradient wrt the input columns `input_cols` summed over each seed's n networks (or None)."""
    d = dout
    for i in range(n_layers - 1, 0, -1):
        h_in = acts[i]
        if g is not None:
            torch.bmm(h_in.transpose(1, 2), d, out=g[f"W{i}"])
            torch.sum(d, 1, keepdim=True, out=g[f"b{i}"])
        d = torch.bmm(d, p[f"W{i}"].transpose(1, 2))
        d = torch.ops.aten.threshold_backward(d, h_in, 0.0)
    x = acts[0]
    k, b = x.shape[0], x.shape[1]
    if n > 1:
        d = d.view(k, n, b, -1).transpose(1, 2).reshape(k, b, -1)  # (K, B, n*H), the first layer's layout
    if g is not None:
        torch.bmm(x.transpose(1, 2), d, out=g["W0"])
        torch.sum(d, 1, keepdim=True, out=g["b0"])
    if input_cols is None:
        return None
    return torch.bmm(d, p["W0"][:, input_cols].transpose(1, 2))


class _Stack:
    """K fused agents of one class and config, own seeds: stacked parameters, targets, optimisers,
    and the copies between the stack and each seed's single-seed agent. Subclasses add the update."""

    stacks: tuple[type[FusedAgent], ...] = ()
    what = ""

    @classmethod
    def why_not(cls, agent: Any) -> str | None:
        """Why `agent` cannot be part of this stack, or None when it can."""
        if not isinstance(agent, cls.stacks):
            return f"{cls.__name__} stacks {cls.what} agents"
        return None

    def __init__(self, agents: list[FusedAgent]) -> None:
        name = type(self).__name__
        if not agents:
            raise ValueError(f"{name} needs at least one agent")
        first = agents[0]
        reason = self.why_not(first)
        if reason is not None:
            raise TypeError(reason)
        if any(type(a) is not type(first) for a in agents):
            raise TypeError(f"{name} stacks {self.what} agents, all of one class")
        mine = _settings(first.cfg)
        differ = sorted({key for a in agents[1:] for key, v in _settings(a.cfg).items() if mine.get(key) != v})
        if differ:
            raise ValueError(f"stacked agents must share their settings but the seed; they differ in {differ}")
        if len({a.n_updates for a in agents}) != 1:
            raise ValueError("stacked agents must have run the same number of updates (lockstep)")
        self.agents = list(agents)
        self.cfg = first.cfg
        self.k, self.n = len(agents), first.n_critics
        self.obs_dim, self.act_dim = first.obs_dim, first.act_dim
        self.actor_sizes, self.critic_sizes = first.actor_spec.sizes, first.critic_spec.sizes
        self.actor = _StackedParams(_shapes(self.actor_sizes, self.k, 1))
        self.critic = _StackedParams(_shapes(self.critic_sizes, self.k, self.n))
        self._actor_target_storage = self.actor.storage.clone() if first.actor_target is not None else None
        self._critic_target_storage = self.critic.storage.clone()
        self.actor_target = (self._actor_target_storage[: self.actor.data.numel()]
                             if self._actor_target_storage is not None else None)
        self.critic_target = self._critic_target_storage[: self.critic.data.numel()]
        # per-layer views of the targets, made once (the updates read them every call)
        self.actor_target_p = self.actor.views(self.actor_target) if self.actor_target is not None else None
        self.critic_target_p = self.critic.views(self.critic_target)
        self.actor_opt = FlatAdam(self.actor.storage, self.actor.grad_storage, self.cfg.actor_lr,
                                  numel=self.actor.data.numel())
        self.critic_opt = FlatAdam(self.critic.storage, self.critic.grad_storage, self.cfg.critic_lr,
                                   numel=self.critic.data.numel())
        self.n_updates = first.n_updates
        self._load_from_agents()

    # --- seed k's slices <-> its single-seed agent ------------------------------------------------
    @staticmethod
    def _slices(flat: torch.Tensor, shapes: dict, k: int, n: int) -> dict[str, torch.Tensor]:
        """Seed k's part of every stacked tensor: [k] of the first layer, its n networks of the rest."""
        return {name: v[k] if name in ("W0", "b0") else v[k * n : (k + 1) * n] for name, v in _views(flat, shapes).items()}

    def _pairs(self):
        """(stacked flat, its shapes, n, the agent's flat attribute getter) for every stacked tensor."""
        yield self.actor.data, self.actor.shapes, 1, lambda a: a.actor.data, lambda a: a.actor.shapes
        yield self.critic.data, self.critic.shapes, self.n, lambda a: a.critic.data, lambda a: a.critic.shapes
        yield self.critic_target, self.critic.shapes, self.n, lambda a: a.critic_target, lambda a: a.critic.shapes
        if self.actor_target is not None:
            yield self.actor_target, self.actor.shapes, 1, lambda a: a.actor_target, lambda a: a.actor.shapes
        for opt_s, opt_a, shapes, n, get in (
            (self.actor_opt, "actor_opt", self.actor.shapes, 1, lambda a: a.actor.shapes),
            (self.critic_opt, "critic_opt", self.critic.shapes, self.n, lambda a: a.critic.shapes),
        ):
            for field in ("exp_avg", "exp_avg_sq"):
                yield (getattr(opt_s, field), shapes, n,
                       (lambda a, o=opt_a, f=field: getattr(getattr(a, o), f)), get)

    def _load_from_agents(self) -> None:
        for flat, shapes, n, get, get_shapes in self._pairs():
            for k, agent in enumerate(self.agents):
                mine = self._slices(flat, shapes, k, n)
                theirs = _views(get(agent), get_shapes(agent))
                for name, v in mine.items():
                    v.copy_(theirs[name].reshape(v.shape))
        self.actor_opt.step_t.copy_(self.agents[0].actor_opt.step_t)
        self.critic_opt.step_t.copy_(self.agents[0].critic_opt.step_t)

    def to_agents(self) -> list[FusedAgent]:
        """Write every seed's parameters, targets, optimiser state and update count back into its
        single-seed agent (for its checkpoint, acting, or a K = 1 comparison); returns them."""
        for flat, shapes, n, get, get_shapes in self._pairs():
            for k, agent in enumerate(self.agents):
                mine = self._slices(flat, shapes, k, n)
                theirs = _views(get(agent), get_shapes(agent))
                for name, v in mine.items():
                    theirs[name].copy_(v.reshape(theirs[name].shape))
        for agent in self.agents:
            agent.actor_opt.step_t.copy_(self.actor_opt.step_t)
            agent.critic_opt.step_t.copy_(self.critic_opt.step_t)
            agent.n_updates = self.n_updates
        return self.agents

    def policy_fingerprint(self, k: int) -> torch.Tensor:
        """Seed k's actor weights as its agent's `policy_fingerprint()` would give them after
        `to_agents` (one flat copy in the single-seed layout), without writing anything back."""
        return torch.cat([v.reshape(-1) for v in self._slices(self.actor.data, self.actor.shapes, k, 1).values()])

    # --- acting ---------------------------------------------------------------------------------
    def _actor_of(self, k: int) -> dict[str, torch.Tensor]:
        """Seed k's actor as plain-layout views (FusedAgent's), for acting with its own kernels."""
        p = self.actor.p
        return {name: (v[k] if name.startswith("W") else v[k, 0]) for name, v in p.items()}

    @torch.no_grad()
    def act(self, obs: torch.Tensor, explore: bool) -> torch.Tensor:
        """One action per seed, obs (K, obs_dim) -> (K, act_dim): each seed's own `act_with` on its
        slice of the stack (the same kernels, so bit for bit: a seed acts as it would alone), its
        exploration drawn from its own generator. One small matmul per seed and layer."""
        return torch.stack([agent.act_with(self._actor_of(k), obs[k], explore) for k, agent in enumerate(self.agents)])

    # --- updates --------------------------------------------------------------------------------
    @torch.no_grad()
    def update(self, rows: torch.Tensor) -> None:
        """G updates of every seed: rows (K, G, B, W), seed k's G batches in the replay layout."""
        if rows.shape[0] != self.k:
            raise ValueError(f"rows must hold {self.k} seeds' batches (K, G, B, W), got shape {tuple(rows.shape)}")
        with flush_denormals():
            self._update(rows)

    def _update(self, rows: torch.Tensor) -> None:
        raise NotImplementedError


class StackedTD3(_Stack):
    """The updates of K FusedTD3 / FusedDDPG agents (same config, own seeds) in one computation."""

    stacks = (FusedTD3,)
    what = "FusedTD3 or FusedDDPG"

    def _target(self, r, s2, notdone, noise) -> torch.Tensor:
        """Target values for (K, M) transitions: r, notdone (K, M, 1), s2 (K, M, obs)."""
        actor_p = self.actor_target_p if self.actor_target_p is not None else self.actor.p
        na = torch.tanh(_forward(actor_p, len(self.actor_sizes) - 1, 1, s2)[0])
        if noise is not None:
            na = (na + noise).clamp_(-1.0, 1.0)
        qt, _ = _forward(self.critic_target_p, len(self.critic_sizes) - 1, self.n,
                         torch.cat((s2, na), 2))
        qt = qt.view(self.k, self.n, qt.shape[1], 1)
        next_v = qt.amin(1) if self.n > 1 else qt[:, 0]
        return torch.addcmul(r, notdone, next_v, value=self.cfg.gamma)

    def _critic_step(self, sa: torch.Tensor, y: torch.Tensor) -> None:
        layers = len(self.critic_sizes) - 1
        q, acts = _forward(self.critic.p, layers, self.n, sa)
        diff = q.view(self.k, self.n, sa.shape[1], 1) - y.unsqueeze(1)
        dout = _loss_grad(diff, self.cfg.critic_loss, sa.shape[1]).reshape(self.k * self.n, sa.shape[1], 1)
        _backward(self.critic.p, self.critic.g, layers, self.n, acts, dout)
        self.critic_opt.step()

    def _actor_step(self, s: torch.Tensor) -> None:
        """-mean Q1(s, pi(s)) per seed: the first critic of each seed, as FusedTD3.actor_grads."""
        a_layers, c_layers = len(self.actor_sizes) - 1, len(self.critic_sizes) - 1
        out, a_acts = _forward(self.actor.p, a_layers, 1, s)
        pa = torch.tanh(out)
        h = self.critic_sizes[1]
        p, n = self.critic.p, self.n
        q1 = {"W0": p["W0"][:, :, :h], "b0": p["b0"][:, :, :h]}
        for i in range(1, c_layers):
            q1[f"W{i}"], q1[f"b{i}"] = p[f"W{i}"][::n], p[f"b{i}"][::n]
        _, c_acts = _forward(q1, c_layers, 1, torch.cat((s, pa), 2))
        b = s.shape[1]
        dq = torch.full((self.k, b, 1), -1.0 / b)
        da = _backward(q1, None, c_layers, 1, c_acts, dq, input_cols=slice(self.obs_dim, None))
        _backward(self.actor.p, self.actor.g, a_layers, 1, a_acts, da.mul_(1.0 - pa * pa))
        self.actor_opt.step()

    def _soft_update(self) -> None:
        tau = self.cfg.tau
        self._critic_target_storage.lerp_(self.critic.storage, tau)
        if self.actor_target is not None:
            self._actor_target_storage.lerp_(self.actor.storage, tau)

    def _update(self, rows: torch.Tensor) -> None:
        o, a = self.obs_dim, self.act_dim
        k, n_batches, b = rows.shape[0], rows.shape[1], rows.shape[2]
        sa = rows[..., : o + a]
        r = rows[..., o + a : o + a + 1]
        s2 = rows[..., o + a + 1 : 2 * o + a + 1]
        notdone = 1.0 - rows[..., 2 * o + a + 1 : 2 * o + a + 2]
        noise = (torch.stack([ag._noise(n_batches, b) for ag in self.agents]) if self.cfg.policy_noise
                 else None)
        delay = self.cfg.policy_delay
        y, y_start = None, 0
        for i in range(n_batches):
            if y is None or i - y_start >= y.shape[1]:
                # as FusedTD3: the updates up to and including the next actor update share the targets
                g = min(delay - self.n_updates % delay, n_batches - i)
                y = self._target(r[:, i : i + g].reshape(k, g * b, 1), s2[:, i : i + g].reshape(k, g * b, -1),
                                 notdone[:, i : i + g].reshape(k, g * b, 1),
                                 None if noise is None else noise[:, i : i + g].reshape(k, g * b, -1))
                y, y_start = y.view(k, g, b, 1), i
            self._critic_step(sa[:, i].contiguous(), y[:, i - y_start])
            self.n_updates += 1
            if self.n_updates % delay == 0:
                self._actor_step(rows[:, i, :, :o].contiguous())
                self._soft_update()


class StackedSAC(_Stack):
    """The updates of K FusedSAC agents (same config, own seeds) in one computation, with the K
    temperatures as one (K,) tensor under one fused Adam call (Adam is elementwise: the same
    steps as K scalar optimisers)."""

    stacks = (FusedSAC,)
    what = "FusedSAC"

    @classmethod
    def why_not(cls, agent: Any) -> str | None:
        reason = super().why_not(agent)
        if reason is None and agent._softplus is None:
            return ("StackedSAC differentiates the biased-softplus scale mapping by hand; "
                    f"sac_scale_mapping {agent.cfg.sac_scale_mapping!r} updates seed by seed")
        return reason

    def __init__(self, agents: list[FusedSAC]) -> None:
        super().__init__(agents)
        self._log_alpha_storage, self._log_alpha_grad_storage = padded_zeros(self.k), padded_zeros(self.k)
        self.log_alpha = self._log_alpha_storage[: self.k]  # filled from the agents by _load_alpha
        self.log_alpha_grad = self._log_alpha_grad_storage[: self.k]
        self.alpha_opt = FlatAdam(self._log_alpha_storage, self._log_alpha_grad_storage, self.cfg.alpha_lr, numel=self.k)
        self._load_alpha()

    def _load_alpha(self) -> None:
        for k, agent in enumerate(self.agents):
            self.log_alpha[k] = agent.log_alpha
            self.alpha_opt.exp_avg[k] = agent.alpha_opt.exp_avg
            self.alpha_opt.exp_avg_sq[k] = agent.alpha_opt.exp_avg_sq
        self.alpha_opt.step_t.copy_(self.agents[0].alpha_opt.step_t)

    def to_agents(self) -> list[FusedAgent]:
        super().to_agents()
        for k, agent in enumerate(self.agents):
            agent.log_alpha.copy_(self.log_alpha[k])
            agent.alpha_opt.exp_avg.copy_(self.alpha_opt.exp_avg[k])
            agent.alpha_opt.exp_avg_sq.copy_(self.alpha_opt.exp_avg_sq[k])
            agent.alpha_opt.step_t.copy_(self.alpha_opt.step_t)
        return self.agents

    def _losses_grads(self, s, a, r, s2, term, eps_next, eps_actor) -> None:
        """FusedSAC.grads for the K seeds at once: every tensor gains a leading seed axis."""
        head = self.agents[0]  # `_head` and its backward are elementwise in the config's constants
        k, b = s.shape[0], s.shape[1]
        n, a_layers, c_layers = self.n, len(self.actor_sizes) - 1, len(self.critic_sizes) - 1
        alpha = self.log_alpha.exp().view(k, 1, 1)
        # critic target: next action from the current actor, target critics, soft value
        z2, _ = _forward(self.actor.p, a_layers, 1, s2)
        a2, logp2 = head._head(z2, eps_next)
        qt, _ = _forward(self.critic_target_p, c_layers, n, torch.cat((s2, a2), 2))
        next_v = (qt.view(k, n, b, 1) - alpha.unsqueeze(1) * logp2.view(k, 1, b, 1)).amin(1)
        y = torch.addcmul(r, 1.0 - term, next_v, value=self.cfg.gamma)
        q, c_acts = _forward(self.critic.p, c_layers, n, torch.cat((s, a), 2))
        diff = q.view(k, n, b, 1) - y.unsqueeze(1)
        # actor: reparameterised action, both critics at their current (pre-update) values
        z, a_acts = _forward(self.actor.p, a_layers, 1, s)
        a_rep, logp, cache = head._head(z, eps_actor, keep=True)
        qa, qa_acts = _forward(self.critic.p, c_layers, n, torch.cat((s, a_rep), 2))
        qa = qa.view(k, n, b, 1)
        _, idx = qa.min(1)
        dqa = torch.zeros_like(qa).scatter_(1, idx.unsqueeze(1), -1.0 / b).view(k * n, b, 1)
        da = _backward(self.critic.p, None, c_layers, n, qa_acts, dqa, input_cols=slice(self.obs_dim, None))
        # critic gradients last: the actor's pass above reads the same (pre-update) critic weights
        _backward(self.critic.p, self.critic.g, c_layers, n, c_acts,
                  _loss_grad(diff, self.cfg.critic_loss, b).reshape(k * n, b, 1))
        dz = head._head_backward(cache, da, alpha / b)
        _backward(self.actor.p, self.actor.g, a_layers, 1, a_acts, dz)
        # temperature: loss = mean(-log_alpha * (log_prob + target_entropy)), per seed
        self.log_alpha_grad.copy_(-(logp + self.cfg.target_entropy).mean(1))

    def _update(self, rows: torch.Tensor) -> None:
        from training.algorithms.replay import split_rows

        s, a, r, s2, term = split_rows(rows, self.obs_dim, self.act_dim)  # each (K, G, B, .)
        n_batches, b = rows.shape[1], rows.shape[2]
        eps = torch.stack([agent._eps(n_batches, b) for agent in self.agents])  # (K, 2, G, B, A)
        for i in range(n_batches):
            self._losses_grads(s[:, i], a[:, i], r[:, i], s2[:, i], term[:, i], eps[:, 0, i], eps[:, 1, i])
            self.critic_opt.step()
            self.actor_opt.step()
            self.alpha_opt.step()
            self._critic_target_storage.lerp_(self.critic.storage, self.cfg.tau)
            self.n_updates += 1


def stack_class(agent: Any) -> type[_Stack] | None:
    """The stack that can update `agent` with others of its kind, or None (it updates alone): a
    fused agent (not one wrapped, training.algorithms.agents.AgentWrapper)."""
    if not isinstance(agent, FusedAgent):
        return None
    return next((cls for cls in (StackedTD3, StackedSAC) if cls.why_not(agent) is None), None)


def _views(flat: torch.Tensor, shapes: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    out, offset = {}, 0
    for name, shape in shapes.items():
        count = math.prod(shape)
        out[name] = flat[offset : offset + count].view(shape)
        offset += count
    return out


def _settings(cfg: Any) -> dict[str, Any]:
    """A config's settings but its seed (a plain object's attributes where it has no to_dict)."""
    values = cfg.to_dict() if hasattr(cfg, "to_dict") else dict(vars(cfg))
    values.pop("seed", None)
    return values


__all__ = ["StackedSAC", "StackedTD3", "stack_class"]
