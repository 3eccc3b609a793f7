"""K seeds' TD3 or DDPG updates as one batched computation (issue 11, part 1: the update half).

`StackedTD3` takes K `training.fused.FusedTD3` (or `FusedDDPG`) agents of one config, each built
with its own seed as a single-seed run builds it, and runs their updates together: every layer of
the K actors is one `baddbmm` over (K, in, out) weights, the K x 2 critics (K x 1 for DDPG) one
more, and each optimiser is one fused Adam call over the K seeds' parameters side by side. The
math is `FusedTD3._update`'s, term for term and in its order (target groups, delayed actor, soft
updates); what differs is only that batched kernels replace the per-seed ones, so a seed's update
equals its single-seed update to float rounding (tests/test_train_stacked.py compares them). Each
seed's noise comes from its own agent's generator, drawn as the single-seed agent draws it.

Layouts (K seeds, n critics per seed, H hidden units):
  actor      W{i} (K, in_i, out_i), b{i} (K, 1, out_i)
  critics    W0 (K, in, n*H), b0 (K, 1, n*H): each seed's n first layers side by side, as FusedTD3
             keeps them; W{i>0} (K*n, in_i, out_i), b{i>0} (K*n, 1, out_i), seed-major.
Seed k's slices are exactly the single-seed agent's tensors (`to_agents` writes them back), so a
checkpoint stays one file per seed in today's format.

Not here yet: SAC, and a loop that steps K envs in lockstep around these updates
(benchmarks/lockstep_bound.py measures what this part buys).
"""

from __future__ import annotations

import math
from typing import Any

import torch

from training.fused import FlatAdam, FusedTD3, _loss_grad, flush_denormals, mlp_forward


class _StackedParams:
    """Named (K*n, ...) tensors as views into one flat tensor, with a matching flat gradient."""

    def __init__(self, shapes: dict[str, tuple[int, ...]]) -> None:
        self.shapes = dict(shapes)
        self.data = torch.zeros(sum(math.prod(s) for s in self.shapes.values()))
        self.grad = torch.zeros_like(self.data)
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


class StackedTD3:
    """The updates of K FusedTD3 / FusedDDPG agents (same config, own seeds) in one computation."""

    def __init__(self, agents: list[FusedTD3]) -> None:
        if not agents:
            raise ValueError("StackedTD3 needs at least one agent")
        first = agents[0]
        if not isinstance(first, FusedTD3) or any(type(a) is not type(first) for a in agents):
            raise TypeError("StackedTD3 stacks FusedTD3 or FusedDDPG agents, all of one class")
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
        self.actor_target = self.actor.data.clone() if first.actor_target is not None else None
        self.critic_target = self.critic.data.clone()
        self.actor_opt = FlatAdam(self.actor.data, self.actor.grad, self.cfg.actor_lr)
        self.critic_opt = FlatAdam(self.critic.data, self.critic.grad, self.cfg.critic_lr)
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

    def to_agents(self) -> list[FusedTD3]:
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

    # --- acting ---------------------------------------------------------------------------------
    def _actor_of(self, k: int) -> dict[str, torch.Tensor]:
        """Seed k's actor as plain-layout views (FusedAgent's), for acting with its own kernels."""
        p = self.actor.p
        return {name: (v[k] if name.startswith("W") else v[k, 0]) for name, v in p.items()}

    @torch.no_grad()
    def act(self, obs: torch.Tensor, explore: bool) -> torch.Tensor:
        """One action per seed, obs (K, obs_dim) -> (K, act_dim), as each seed's FusedAgent.act
        computes it (the same kernels, so bit for bit: a seed acts as it would alone), with
        exploration noise from the seed's own generator. One small matmul per seed and layer."""
        out = []
        for k, agent in enumerate(self.agents):
            a = torch.tanh(mlp_forward(agent.actor_spec, self._actor_of(k), obs[k].reshape(1, -1))[0])[0]
            if explore:
                noise = torch.randn(self.act_dim, generator=agent.gen) * self.cfg.exploration_noise
                a = (a + noise).clamp_(-1.0, 1.0)
            out.append(a)
        return torch.stack(out)

    # --- updates --------------------------------------------------------------------------------
    @torch.no_grad()
    def update(self, rows: torch.Tensor) -> None:
        """G updates of every seed: rows (K, G, B, W), seed k's G batches in the replay layout."""
        if rows.shape[0] != self.k:
            raise ValueError(f"rows must hold {self.k} seeds' batches (K, G, B, W), got shape {tuple(rows.shape)}")
        with flush_denormals():
            self._update(rows)

    def _target(self, r, s2, notdone, noise) -> torch.Tensor:
        """Target values for (K, M) transitions: r, notdone (K, M, 1), s2 (K, M, obs)."""
        actor_p = self.actor.views(self.actor_target) if self.actor_target is not None else self.actor.p
        na = torch.tanh(_forward(actor_p, len(self.actor_sizes) - 1, 1, s2)[0])
        if noise is not None:
            na = (na + noise).clamp_(-1.0, 1.0)
        qt, _ = _forward(self.critic.views(self.critic_target), len(self.critic_sizes) - 1, self.n,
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
        self.critic_target.lerp_(self.critic.data, tau)
        if self.actor_target is not None:
            self.actor_target.lerp_(self.actor.data, tau)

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


__all__ = ["StackedTD3"]
