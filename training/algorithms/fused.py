"""The lean update path: TD3, DDPG and SAC with hand-written backward passes over flat parameters.

What is computed is TorchRL's loss modules' math (TD3Loss, DDPGLoss, SACLoss with the TD(0)
estimator, torch.optim.Adam, SoftUpdate); tests/test_train_agents.py proves it: same batch, same
parameters and same noise give the same loss values, gradients and updated parameters, to float
tolerance. What differs is only how it is executed, because on 2 CPU cores at batch 32 the per-op
overhead (autograd graph, TensorDict plumbing, Python optimiser loops) costs more than the math:

- every network's parameters live in one flat tensor (with views per layer), so Adam is one fused
  kernel call per network (`torch.optim.adam.adam(fused=True)`, see FlatAdam) and a soft target update is one `lerp_`;
- the twin critics are one batched network: the first layer of both is a single (in, 2H) matmul,
  the later layers are `baddbmm` over a stacked weight (2, H, H) -- the same math as two networks;
- gradients are written by hand (matmul + ReLU mask via `threshold_backward`) straight into the
  flat gradient buffer: no autograd graph, no zero_grad; target values run without any graph;
- only the TD3 actor loss's critic 1 is evaluated for the actor update (TorchRL evaluates both and
  keeps the first); SAC's tanh-Gaussian head is differentiated by hand too (autograd for other scale mappings);
- TD3/DDPG target values that share the same target networks (the updates between two actor
  updates) are computed in one pass over their stacked batches: row for row the same numbers;
- updates run with denormal floats flushed to zero (`flush_denormals`). Over a long run more than
  half of Adam's moment estimates decay into the denormal range (units whose gradient is 0: a dead
  ReLU), where x86 arithmetic is many times slower. A flushed value is < 1.2e-38; the parameter step
  it would have made is < 1e-30, which no float32 parameter of magnitude > 1e-23 can register, so
  the parameters follow the same trajectory (tests/test_train_agents.py checks it).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch.optim.adam import adam as functional_adam

try:  # TorchRL's own tanh with clamped output and the straight-through derivative SAC uses
    from torchrl.modules.distributions.utils import safetanh_noeps as _safetanh
except ImportError:  # pragma: no cover - older layouts
    _safetanh = None

from training.timing import Timer

_LOG_SQRT_2PI = math.log(math.sqrt(2.0 * math.pi))
_LOG2 = math.log(2.0)


@contextmanager
def flush_denormals() -> Iterator[None]:
    """Denormal floats read and written as zero (x86 DAZ/FTZ) inside the block, on this thread.

    Scoped to the update: the physics and everything else run with the default IEEE behaviour.
    """
    supported = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if supported:
            torch.set_flush_denormal(False)


# --- flat parameters and their optimiser ------------------------------------------------------------
# Flat parameter tensors are allocated in whole multiples of this many floats (the rest zeros). The
# elementwise kernels (fused Adam, the soft update's lerp) run a vector loop and finish the last
# numel % vector-width elements with scalar code that rounds differently, so without the padding
# which elements take the scalar path would depend on the tensor's length: on how many seeds share
# a stack (training.algorithms.stacked). Padded, every element takes the vector path (64 floats:
# a whole number of AVX2 and AVX-512 vectors), and seed k's update is bit for bit the same in a
# stack of any K as alone.
PAD_FLOATS = 64


def padded_zeros(n: int) -> torch.Tensor:
    """Zeros of at least `n` floats, in whole multiples of PAD_FLOATS (use [:n] for the values)."""
    return torch.zeros(max(PAD_FLOATS, -(-n // PAD_FLOATS) * PAD_FLOATS))


class FlatParams:
    """Named tensors that are views into one flat data tensor, with a matching flat gradient.
    `data` and `grad` hold the values; `storage` and `grad_storage` are the padded tensors they are
    the start of (PAD_FLOATS), for the elementwise kernels."""

    def __init__(self, shapes: dict[str, tuple[int, ...]]) -> None:
        self.shapes = dict(shapes)
        n = sum(math.prod(s) for s in self.shapes.values())
        self.storage, self.grad_storage = padded_zeros(n), padded_zeros(n)
        self.data = self.storage[:n]
        self.grad = self.grad_storage[:n]
        self.p = self.views(self.data)
        self.g = self.views(self.grad)

    def views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        out, offset = {}, 0
        for name, shape in self.shapes.items():
            count = math.prod(shape)
            out[name] = flat[offset : offset + count].view(shape)
            offset += count
        return out

    def numel(self) -> int:
        return self.data.numel()


class FlatAdam:
    """torch.optim.Adam (default betas, eps, no weight decay) on one flat tensor, one fused kernel.

    It calls torch's functional `torch.optim.adam.adam(fused=True)` (public: in torch.optim.adam's
    __all__), the function behind `torch.optim.Adam(fused=True)`; tests/test_train_agents.py checks
    the two agree bit for bit. The public call costs little over torch's private kernel and less
    than the optimiser class (benchmarks/adam_speed.py compares the three).
    """

    def __init__(self, params: torch.Tensor, grad: torch.Tensor, lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8, numel: int | None = None,
                 shape: tuple[int, ...] | None = None) -> None:
        """`params`, `grad`: padded storages (FlatParams.storage, PAD_FLOATS) whose first `numel`
        floats are the values (of `shape`, default flat); the padding has zero gradient, so Adam
        leaves it at zero, and the state (exp_avg, exp_avg_sq) is the values' part only."""
        self.params, self.grad = params, grad
        self.numel = params.numel() if numel is None else int(numel)
        self.lr, self.betas, self.eps = float(lr), betas, float(eps)
        self.exp_avg_storage = torch.zeros_like(params)
        self.exp_avg_sq_storage = torch.zeros_like(params)
        shape = (self.numel,) if shape is None else tuple(shape)
        self.exp_avg = self.exp_avg_storage[: self.numel].view(shape)
        self.exp_avg_sq = self.exp_avg_sq_storage[: self.numel].view(shape)
        self.step_t = torch.zeros((), dtype=torch.float32)

    def step(self) -> None:
        functional_adam(  # increments step_t, then one fused kernel over the flat tensor
            [self.params], [self.grad], [self.exp_avg_storage], [self.exp_avg_sq_storage], [], [self.step_t], fused=True,
            foreach=False, capturable=False, differentiable=False, grad_scale=None, found_inf=None,
            has_complex=False, amsgrad=False, beta1=self.betas[0], beta2=self.betas[1], lr=self.lr,
            weight_decay=0.0, eps=self.eps, maximize=False,
        )

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"exp_avg": self.exp_avg.clone(), "exp_avg_sq": self.exp_avg_sq.clone(), "step": self.step_t.clone()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])
        self.step_t.copy_(state["step"])


def check_policy_size(flat: torch.Tensor, numel: int) -> None:
    if flat.dim() != 1 or flat.numel() != numel:
        raise ValueError(f"a policy of {flat.numel()} weights does not fit this agent's actor of {numel} "
                         "(another network size or algorithm than the run's config)")


# --- MLPs with hand-written backward ---------------------------------------------------------------
@dataclass(frozen=True)
class MLPSpec:
    """sizes = [in, hidden..., out]; `stack` = number of networks evaluated together (critics), or 0.

    Plain layout: W{i} (in_i, out_i), b{i} (out_i,), computing x @ W + b (nn.Linear's weight is W.T).
    Stacked layout: W0 (in, K*H1) and b0 (K*H1,) hold every network's first layer side by side;
    W{i>0} (K, in_i, out_i) and b{i>0} (K, 1, out_i) are batched over the K networks.
    """

    sizes: tuple[int, ...]
    stack: int = 0

    @property
    def n_layers(self) -> int:
        return len(self.sizes) - 1

    def shapes(self) -> dict[str, tuple[int, ...]]:
        out: dict[str, tuple[int, ...]] = {}
        k = self.stack
        for i in range(self.n_layers):
            fan_in, fan_out = self.sizes[i], self.sizes[i + 1]
            if not k:
                out[f"W{i}"], out[f"b{i}"] = (fan_in, fan_out), (fan_out,)
            elif i == 0:
                out[f"W{i}"], out[f"b{i}"] = (fan_in, k * fan_out), (k * fan_out,)
            else:
                out[f"W{i}"], out[f"b{i}"] = (k, fan_in, fan_out), (k, 1, fan_out)
        return out

    def net(self, p: dict[str, torch.Tensor], k: int) -> dict[str, torch.Tensor]:
        """Plain-layout views of network k of a stacked set."""
        h = self.sizes[1]
        out = {"W0": p["W0"][:, k * h : (k + 1) * h], "b0": p["b0"][k * h : (k + 1) * h]}
        for i in range(1, self.n_layers):
            out[f"W{i}"], out[f"b{i}"] = p[f"W{i}"][k], p[f"b{i}"][k, 0]
        return out

    def init_(self, p: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> None:
        """nn.Linear's default initialisation: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for W and b.

        Drawn network by network, layer by layer, weight (in nn.Linear's (out, in) order) then bias,
        as building the same nn.Linear modules in that order from the global RNG would.
        """
        nets = range(self.stack) if self.stack else [None]
        for k in nets:
            q = p if k is None else self.net(p, k)
            for i in range(self.n_layers):
                bound = 1.0 / math.sqrt(self.sizes[i])
                w = torch.empty(self.sizes[i + 1], self.sizes[i]).uniform_(-bound, bound, generator=generator)
                b = torch.empty(self.sizes[i + 1]).uniform_(-bound, bound, generator=generator)
                q[f"W{i}"].copy_(w.t())
                q[f"b{i}"].copy_(b.view_as(q[f"b{i}"]))


def mlp_forward(spec: MLPSpec, p: dict[str, torch.Tensor], x: torch.Tensor,
                stacked: bool | None = None) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Output and the saved layer inputs (ReLU outputs), for `mlp_backward`.

    Stacked: x (B, in) is shared by the K networks; the output is (K, B, out).
    """
    stacked = bool(spec.stack) if stacked is None else stacked
    acts = [x]
    h = x
    last = spec.n_layers - 1
    for i in range(spec.n_layers):
        W, b = p[f"W{i}"], p[f"b{i}"]
        if not stacked:
            z = torch.addmm(b, h, W)
        elif i == 0:
            z = torch.addmm(b, h, W).view(x.shape[0], spec.stack, spec.sizes[1]).transpose(0, 1)
        else:
            z = torch.baddbmm(b, h, W)
        if i < last:
            h = torch.relu(z)
            acts.append(h)
        else:
            h = z
    return h, acts


def mlp_backward(spec: MLPSpec, p: dict[str, torch.Tensor], g: dict[str, torch.Tensor] | None,
                 acts: list[torch.Tensor], dout: torch.Tensor, input_rows: slice | None = None,
                 stacked: bool | None = None) -> torch.Tensor | None:
    """Backpropagate `dout` (the loss's gradient wrt the output).

    Writes the parameter gradients into `g` (overwriting; None = parameters are constants here) and
    returns the gradient wrt the input columns `input_rows` of the first layer (None = not needed).
    For a stacked set the input gradient is summed over the K networks (they share the input).
    """
    stacked = bool(spec.stack) if stacked is None else stacked
    d = dout
    for i in range(spec.n_layers - 1, -1, -1):
        h_in = acts[i]
        W = p[f"W{i}"]
        if i == 0 and stacked:
            d = d.transpose(0, 1).reshape(d.shape[1], -1)  # (B, K*H1), the fused first layer's layout
        if g is not None:
            if not stacked or i == 0:
                torch.mm(h_in.t(), d, out=g[f"W{i}"])
                torch.sum(d, 0, out=g[f"b{i}"])
            else:
                torch.bmm(h_in.transpose(1, 2), d, out=g[f"W{i}"])
                torch.sum(d, 1, keepdim=True, out=g[f"b{i}"])
        if i > 0:
            d = torch.bmm(d, W.transpose(1, 2)) if stacked else torch.mm(d, W.t())
            d = torch.ops.aten.threshold_backward(d, h_in, 0.0)  # ReLU: pass where output > 0
        elif input_rows is not None:
            return torch.mm(d, W[input_rows].t())
    return None


def _loss_grad(diff: torch.Tensor, kind: str, batch: int) -> torch.Tensor:
    """d/d(pred) of mean over the batch of distance(pred, target), for diff = pred - target."""
    if kind == "l2":
        return diff * (2.0 / batch)
    if kind == "smooth_l1":  # beta = 1
        return diff.clamp(-1.0, 1.0) / batch
    raise ValueError(kind)


def _loss_value(diff: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "l2":
        per = diff.square()
    else:
        a = diff.abs()
        per = torch.where(a < 1.0, 0.5 * diff.square(), a - 0.5)
    return per.mean(dim=tuple(range(1, per.dim()))).sum()  # mean over the batch, summed over critics


# --- the agents -------------------------------------------------------------------------------------
class FusedAgent:
    """Common parts: networks, target copies, optimisers, acting, checkpoints.

    `update(rows)` takes G batches at once, rows (G, B, W) in the replay buffer's layout
    (see training.algorithms.replay.Layout) and runs G gradient updates in sequence.
    """

    algo = "base"
    n_critics = 2

    def __init__(self, cfg: Any, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.cfg = cfg
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.gen = generator
        self.exploration_std = cfg.exploration_noise  # the loop sets it per step (a decaying schedule)
        hidden = tuple(cfg.hidden_sizes)
        self.actor_spec = MLPSpec((obs_dim, *hidden, self.actor_out_dim()))
        self.critic_spec = MLPSpec((obs_dim + act_dim, *hidden, 1), stack=self.n_critics)
        self.actor = FlatParams(self.actor_spec.shapes())
        self.critic = FlatParams(self.critic_spec.shapes())
        # Initialised like TorchRL's modules built from nn.Linear: actor first, then the critics.
        self.actor_spec.init_(self.actor.p)
        self.critic_spec.init_(self.critic.p)
        # the targets as padded storages too (the soft update's lerp runs over them whole)
        self._actor_target_storage = self.actor.storage.clone() if cfg.target_actor else None
        self._critic_target_storage = self.critic.storage.clone()
        self.actor_target = self._actor_target_storage[: self.actor.numel()] if cfg.target_actor else None
        self.critic_target = self._critic_target_storage[: self.critic.numel()]
        self.actor_target_p = self.actor.views(self.actor_target) if cfg.target_actor else None
        self.critic_target_p = self.critic.views(self.critic_target)
        self.actor_opt = FlatAdam(self.actor.storage, self.actor.grad_storage, cfg.actor_lr, numel=self.actor.numel())
        self.critic_opt = FlatAdam(self.critic.storage, self.critic.grad_storage, cfg.critic_lr, numel=self.critic.numel())
        self.n_updates = 0
        self.timer = Timer()
        self.last_losses: dict[str, torch.Tensor] = {}

    def actor_out_dim(self) -> int:
        return self.act_dim

    # acting ---------------------------------------------------------------------------------
    def policy(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action for a batch of observations (B, obs_dim) -> (B, act_dim)."""
        out, _ = mlp_forward(self.actor_spec, self.actor.p, obs)
        return torch.tanh(out)

    @torch.no_grad()
    def q_of_policy(self, obs: torch.Tensor) -> torch.Tensor:
        """The first critic's value of the deterministic action, Q1(s, pi(s)): (B, obs_dim) -> (B,)."""
        q, _ = mlp_forward(self.critic_spec, self.critic.p, torch.cat((obs, self.policy(obs)), 1))
        return q.reshape(-1, obs.shape[0])[0]

    @torch.no_grad()
    def act(self, obs: torch.Tensor, explore: bool) -> torch.Tensor:
        return self.act_with(self.actor.p, obs, explore)

    def act_with(self, actor_p: dict[str, torch.Tensor], obs: torch.Tensor, explore: bool) -> torch.Tensor:
        """`act` with the actor parameters `actor_p` (plain layout) and this agent's generator:
        a stack of seeds acts through it with each seed's slice (training.algorithms.stacked)."""
        a = torch.tanh(mlp_forward(self.actor_spec, actor_p, obs.reshape(1, -1))[0])[0]
        if explore:
            noise = torch.randn(self.act_dim, generator=self.gen) * self.exploration_std
            a = (a + noise).clamp_(-1.0, 1.0)
        return a

    def random_action(self) -> torch.Tensor:
        return torch.rand(self.act_dim, generator=self.gen) * 2.0 - 1.0

    # updates --------------------------------------------------------------------------------
    def soft_update(self, actor: bool) -> None:
        tau = self.cfg.tau
        self._critic_target_storage.lerp_(self.critic.storage, tau)
        if actor and self._actor_target_storage is not None:
            self._actor_target_storage.lerp_(self.actor.storage, tau)

    @torch.no_grad()
    def update(self, rows: torch.Tensor, draws: torch.Tensor | None = None) -> None:
        """G updates on rows (G, B, width). `draws`: the updates' random draws given instead of
        taken from the agent's generator (TD3: the clipped target-policy noise (G, B, A); SAC: the
        standard normals (2, G, B, A)), for tests against another implementation's draws."""
        with flush_denormals():
            self._update(rows, draws)

    def _update(self, rows: torch.Tensor, draws: torch.Tensor | None) -> None:
        raise NotImplementedError

    # state ----------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "algo": self.algo,
            "layout": {"actor": self.actor.shapes, "critic": self.critic.shapes},
            "actor": self.actor.data.clone(),
            "critic": self.critic.data.clone(),
            "actor_target": None if self.actor_target is None else self.actor_target.clone(),
            "critic_target": self.critic_target.clone(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "n_updates": self.n_updates,
            "generator": self.gen.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("algo") != self.algo:
            raise ValueError(f"checkpoint holds a {state.get('algo')} agent, this run trains {self.algo}")
        if state["layout"] != {"actor": self.actor.shapes, "critic": self.critic.shapes}:
            raise ValueError("checkpoint networks have other layer sizes than this run's config")
        self.actor.data.copy_(state["actor"])
        self.critic.data.copy_(state["critic"])
        if self.actor_target is not None:
            self.actor_target.copy_(state["actor_target"])
        self.critic_target.copy_(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.n_updates = int(state["n_updates"])
        self.gen.set_state(state["generator"])

    def policy_fingerprint(self) -> torch.Tensor:
        return self.actor.data.clone()

    def load_policy(self, flat: torch.Tensor) -> None:
        """Set the actor's weights from `policy_fingerprint()`'s flat layout (critics untouched)."""
        check_policy_size(flat, self.actor.numel())
        self.actor.data.copy_(flat)


class FusedTD3(FusedAgent):
    """TD3 (Fujimoto et al. 2018): clipped double-Q, target policy smoothing, delayed actor."""

    algo = "td3"
    n_critics = 2

    def _target(self, r: torch.Tensor, s2: torch.Tensor, notdone: torch.Tensor,
                noise: torch.Tensor | None) -> torch.Tensor:
        actor_p = self.actor_target_p if self.actor_target_p is not None else self.actor.p
        na = torch.tanh(mlp_forward(self.actor_spec, actor_p, s2)[0])
        if noise is not None:
            na = (na + noise).clamp_(-1.0, 1.0)
        qt, _ = mlp_forward(self.critic_spec, self.critic_target_p, torch.cat((s2, na), 1))
        next_v = qt.amin(0) if self.n_critics > 1 else qt[0]
        return torch.addcmul(r, notdone, next_v, value=self.cfg.gamma)

    def _critic_grads(self, sa, r, s2, notdone, noise) -> torch.Tensor:
        """Gradient of TorchRL's value_loss into self.critic.grad; returns pred - target."""
        return self._critic_grads_to(sa, self._target(r, s2, notdone, noise))

    def _critic_grads_to(self, sa: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The same, for target values `y` computed beforehand."""
        q, acts = mlp_forward(self.critic_spec, self.critic.p, sa)
        diff = q - y
        mlp_backward(self.critic_spec, self.critic.p, self.critic.g, acts,
                     _loss_grad(diff, self.cfg.critic_loss, sa.shape[0]))
        return diff

    def critic_grads(self, s, a, r, s2, term, noise) -> torch.Tensor:
        """TorchRL value_loss: writes its gradient into self.critic.grad, returns the loss."""
        diff = self._critic_grads(torch.cat((s, a), 1), r, s2, 1.0 - term, noise)
        return _loss_value(diff, self.cfg.critic_loss)

    def actor_grads(self, s) -> torch.Tensor:
        """TorchRL actor_loss, -mean Q1(s, pi(s)): writes into self.actor.grad, returns the loss."""
        out, a_acts = mlp_forward(self.actor_spec, self.actor.p, s)
        pa = torch.tanh(out)
        q1 = self.critic_spec.net(self.critic.p, 0)
        q, c_acts = mlp_forward(self.critic_spec, q1, torch.cat((s, pa), 1), stacked=False)
        dq = self._dq.get(s.shape[0])
        if dq is None:
            dq = self._dq[s.shape[0]] = torch.full((s.shape[0], 1), -1.0 / s.shape[0])
        da = mlp_backward(self.critic_spec, q1, None, c_acts, dq, input_rows=slice(self.obs_dim, None),
                          stacked=False)
        dz = da.mul_(1.0 - pa * pa)  # tanh'
        mlp_backward(self.actor_spec, self.actor.p, self.actor.g, a_acts, dz)
        return q

    def _noise(self, g: int, b: int) -> torch.Tensor:
        c = self.cfg
        return (torch.randn(g, b, self.act_dim, generator=self.gen) * c.policy_noise).clamp_(-c.noise_clip, c.noise_clip)

    @property
    def last_losses(self) -> dict[str, torch.Tensor]:
        """Loss values of the last update (computed on demand, not in the hot loop)."""
        out = {}
        if self._last_diff is not None:
            out["loss_qvalue"] = _loss_value(self._last_diff, self.cfg.critic_loss)
        if self._last_q is not None:
            out["loss_actor"] = -self._last_q.mean()
        return out

    @last_losses.setter
    def last_losses(self, value: dict) -> None:  # the base class initialises it
        self._last_diff, self._last_q, self._dq = None, None, {}

    def _group_targets(self, r, s2, notdone, noise, i: int, k: int) -> torch.Tensor:
        """Target values of updates i .. i+k-1, which share the target networks, in one pass."""
        b = r.shape[1]
        y = self._target(r[i : i + k].reshape(k * b, 1), s2[i : i + k].reshape(k * b, -1),
                         notdone[i : i + k].reshape(k * b, 1),
                         None if noise is None else noise[i : i + k].reshape(k * b, -1))
        return y.view(k, b, 1)

    def _update(self, rows: torch.Tensor, draws: torch.Tensor | None) -> None:
        o, a = self.obs_dim, self.act_dim
        n_batches, b = rows.shape[0], rows.shape[1]
        sa = rows[..., : o + a]  # observation | action: the critic's input, as stored
        r = rows[..., o + a : o + a + 1]
        s2 = rows[..., o + a + 1 : 2 * o + a + 1]
        notdone = 1.0 - rows[..., 2 * o + a + 1 : 2 * o + a + 2]
        noise = draws if draws is not None else self._noise(n_batches, b) if self.cfg.policy_noise else None
        t = self.timer
        delay = self.cfg.policy_delay
        y, y_start = None, 0
        for i in range(n_batches):
            t0 = t.now()
            if y is None or i - y_start >= y.shape[0]:
                # The target networks move only with an actor update: every update up to and
                # including the next one (count divisible by the delay) sees the same targets.
                k = min(delay - self.n_updates % delay, n_batches - i)
                y, y_start = self._group_targets(r, s2, notdone, noise, i, k), i
            self._last_diff = self._critic_grads_to(sa[i], y[i - y_start])
            t1 = t.now()
            self.critic_opt.step()
            self.n_updates += 1
            t2 = t.now()
            t.add("losses", t1 - t0)
            t.add("optimiser", t2 - t1)
            if self.n_updates % delay == 0:
                self._last_q = self.actor_grads(rows[i, :, :o])
                t3 = t.now()
                self.actor_opt.step()
                self.soft_update(actor=True)
                t.add("losses", t3 - t2)
                t.add("optimiser", t.now() - t3)


class FusedDDPG(FusedTD3):
    """DDPG as in Fujimoto et al.'s OurDDPG: one critic, target actor and critic, no smoothing."""

    algo = "ddpg"
    n_critics = 1


class FusedSAC(FusedAgent):
    """SAC v2 (Haarnoja et al. 2018b) as TorchRL's SACLoss: twin critics, automatic entropy tuning."""

    algo = "sac"
    n_critics = 2

    def __init__(self, cfg: Any, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        super().__init__(cfg, obs_dim, act_dim, generator)
        if _safetanh is None:  # pragma: no cover
            raise ImportError("torchrl.modules.distributions.utils.safetanh_noeps is missing")
        self._log_alpha_storage, self._log_alpha_grad_storage = padded_zeros(1), padded_zeros(1)
        self.log_alpha, self.log_alpha_grad = self._log_alpha_storage[0], self._log_alpha_grad_storage[0]
        self.log_alpha.fill_(math.log(cfg.alpha_init))
        self.alpha_opt = FlatAdam(self._log_alpha_storage, self._log_alpha_grad_storage, cfg.alpha_lr, numel=1, shape=())
        from tensordict.nn.utils import biased_softplus, mappings

        self._scale_map = mappings(cfg.sac_scale_mapping)
        sp = self._scale_map
        self._softplus = (float(sp.bias), float(sp.min_val)) if isinstance(sp, biased_softplus) else None

    def actor_out_dim(self) -> int:
        return 2 * self.act_dim  # loc and (pre-mapping) scale, as NormalParamExtractor splits them

    def _head(self, z: torch.Tensor, eps: torch.Tensor, keep: bool = False):
        """NormalParamExtractor + TanhNormal.rsample_and_log_prob, as TorchRL computes them.

        Returns (action, log_prob) and, with keep=True, what `_head_backward` needs.
        """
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
        a = _safetanh(u)
        diff = u - loc
        var = scale * scale
        log_normal = -(diff**2) / (2 * var) - scale.log() - _LOG_SQRT_2PI
        log_det = 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))  # torch.distributions.TanhTransform
        logp = (log_normal - log_det).sum(-1)
        if not keep:
            return a, logp
        return a, logp, (pre, scale_u, scale, u, a, diff, var, eps)

    def _head_backward(self, cache, da: torch.Tensor, w: float) -> torch.Tensor:
        """d/dz of <da, action> + w * sum(log_prob): the chain rule through `_head`, by hand."""
        pre, scale_u, scale, u, a, diff, var, eps = cache
        g_u = da * (1.0 - a * a) + w * (2.0 * torch.tanh(u) - diff / var)  # safetanh', Normal, log-det
        g_loc = g_u + w * diff / var
        g_scale = g_u * eps + w * (diff * diff / (var * scale) - 1.0 / scale)
        g_raw = g_scale * torch.sigmoid(pre) * (scale_u >= self.cfg.sac_scale_lb)
        return torch.cat((g_loc, g_raw), -1)

    def policy(self, obs: torch.Tensor) -> torch.Tensor:
        out, _ = mlp_forward(self.actor_spec, self.actor.p, obs)
        return torch.tanh(out[..., : self.act_dim])

    def act_with(self, actor_p: dict[str, torch.Tensor], obs: torch.Tensor, explore: bool) -> torch.Tensor:
        out, _ = mlp_forward(self.actor_spec, actor_p, obs.reshape(1, -1))
        if not explore:
            return torch.tanh(out[..., : self.act_dim])[0]
        a, _ = self._head(out, torch.randn(1, self.act_dim, generator=self.gen))
        return a[0]

    def grads(self, s, a, r, s2, term, eps_next, eps_actor) -> dict[str, torch.Tensor]:
        """All three SAC losses at the current parameters (TorchRL SACLoss.forward); grads written."""
        alpha = self.log_alpha.exp()
        b = s.shape[0]
        # critic target: next action from the current actor, target critics, soft value
        z2, _ = mlp_forward(self.actor_spec, self.actor.p, s2)
        a2, logp2 = self._head(z2, eps_next)
        qt, _ = mlp_forward(self.critic_spec, self.critic_target_p, torch.cat((s2, a2), 1))
        next_v = (qt - alpha * logp2.view(1, -1, 1)).amin(0)
        y = torch.addcmul(r, 1.0 - term, next_v, value=self.cfg.gamma)
        q, c_acts = mlp_forward(self.critic_spec, self.critic.p, torch.cat((s, a), 1))
        diff = q - y
        loss_q = _loss_value(diff, self.cfg.critic_loss)
        # actor: reparameterised action, both critics at their current (pre-update) values
        z, a_acts = mlp_forward(self.actor_spec, self.actor.p, s)
        if self._softplus is not None:
            a_rep, logp, head = self._head(z, eps_actor, keep=True)
        else:  # another scale mapping: let autograd differentiate the head
            with torch.enable_grad():
                z_leaf = z.detach().requires_grad_(True)
                a_rep, logp = self._head(z_leaf, eps_actor)
        qa, qa_acts = mlp_forward(self.critic_spec, self.critic.p, torch.cat((s, a_rep.detach()), 1))
        min_q, idx = qa.min(0)
        loss_actor = (alpha * logp.detach() - min_q.squeeze(-1)).mean()
        dqa = torch.zeros_like(qa).scatter_(0, idx.unsqueeze(0), -1.0 / b)
        da = mlp_backward(self.critic_spec, self.critic.p, None, qa_acts, dqa, input_rows=slice(self.obs_dim, None))
        # critic gradients last: the actor's pass above reads the same (pre-update) critic weights
        mlp_backward(self.critic_spec, self.critic.p, self.critic.g, c_acts,
                     _loss_grad(diff, self.cfg.critic_loss, b))
        if self._softplus is not None:
            dz = self._head_backward(head, da, float(alpha) / b)
        else:
            with torch.enable_grad():
                dz, = torch.autograd.grad((a_rep, logp), (z_leaf,), (da, torch.full_like(logp, float(alpha) / b)))
        mlp_backward(self.actor_spec, self.actor.p, self.actor.g, a_acts, dz)
        # temperature: loss = mean(-log_alpha * (log_prob + target_entropy))
        shifted = logp.detach() + self.cfg.target_entropy
        self.log_alpha_grad.copy_(-shifted.mean())
        loss_alpha = -(self.log_alpha * shifted).mean()
        return {"loss_qvalue": loss_q, "loss_actor": loss_actor, "loss_alpha": loss_alpha}

    def _eps(self, g: int, b: int) -> torch.Tensor:
        """Standard normal draws: [0] for the next-state actions, [1] for the actor loss's actions."""
        return torch.randn(2, g, b, self.act_dim, generator=self.gen)

    def _update(self, rows: torch.Tensor, draws: torch.Tensor | None) -> None:
        from training.algorithms.replay import split_rows

        s, a, r, s2, term = split_rows(rows, self.obs_dim, self.act_dim)
        n_batches, b = rows.shape[0], rows.shape[1]
        eps = draws if draws is not None else self._eps(n_batches, b)
        t = self.timer
        for i in range(n_batches):
            t0 = t.now()
            losses = self.grads(s[i], a[i], r[i], s2[i], term[i], eps[0, i], eps[1, i])
            t1 = t.now()
            self.critic_opt.step()
            self.actor_opt.step()
            self.alpha_opt.step()
            self.soft_update(actor=False)
            self.n_updates += 1
            t.add("losses", t1 - t0)
            t.add("optimiser", t.now() - t1)
            self.last_losses = losses

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["log_alpha"] = self.log_alpha.clone()
        state["alpha_opt"] = self.alpha_opt.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.log_alpha.copy_(state["log_alpha"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])


FUSED_AGENTS = {"td3": FusedTD3, "ddpg": FusedDDPG, "sac": FusedSAC}
