"""The building blocks of the fused learners (training.algorithms.fused): flat parameters with a
seed axis, their optimiser, and MLPs over them with hand-written backward passes.

Layouts (K seeds, n networks per seed -- 1 actor, 2 critics for TD3 and SAC, 1 for DDPG -- and
sizes [in, hidden..., out]):
  stacked   W0 (K, in, n*H1), b0 (K, 1, n*H1): each seed's n first layers side by side;
            W{i>0} (K*n, in_i, out_i), b{i>0} (K*n, 1, out_i), seed-major.
  one seed  `MLPSpec`: W{i} (in_i, out_i), b{i} (out_i,) for one network (the actor); for n > 1
            networks W0 (in, n*H1), b0 (n*H1,), W{i>0} (n, in_i, out_i), b{i>0} (n, 1, out_i).
Seed k's one-seed tensors are views into the stacked ones (`seed_views`), so a seed's checkpoint,
its acting and its best policy read the stack itself, in the one-seed layout checkpoints have
always used.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch.optim.adam import adam as functional_adam


@contextmanager
def flush_denormals() -> Iterator[None]:
    """Denormal floats read and written as zero (x86 DAZ/FTZ) inside the block, on this thread.

    Scoped to the update: the physics and everything else run with the default IEEE behaviour.
    Over a long run more than half of Adam's moment estimates decay into the denormal range (units
    whose gradient is 0: a dead ReLU), where x86 arithmetic is many times slower. A flushed value
    is < 1.2e-38; the parameter step it would have made is < 1e-30, which no float32 parameter of
    magnitude > 1e-23 can register, so the parameters follow the same trajectory
    (tests/test_train_agents.py checks it).
    """
    supported = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if supported:
            torch.set_flush_denormal(False)


# Flat parameter tensors are allocated in whole multiples of this many floats (the rest zeros). The
# elementwise kernels (fused Adam, the soft update's lerp) run a vector loop and finish the last
# numel % vector-width elements with scalar code that rounds differently, so without the padding
# which elements take the scalar path would depend on the tensor's length: on how many seeds share
# a stack. Padded, every element takes the vector path (64 floats: a whole number of AVX2 and
# AVX-512 vectors), and seed k's Adam and soft-update steps are bit for bit the same in a stack of
# any K as alone.
PAD_FLOATS = 64


def padded_zeros(n: int) -> torch.Tensor:
    """Zeros of at least `n` floats, in whole multiples of PAD_FLOATS (use [:n] for the values)."""
    return torch.zeros(max(PAD_FLOATS, -(-n // PAD_FLOATS) * PAD_FLOATS))


def views(flat: torch.Tensor, shapes: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    """Named views of `shapes`, one after the other, into the flat tensor `flat`."""
    out, offset = {}, 0
    for name, shape in shapes.items():
        count = math.prod(shape)
        out[name] = flat[offset : offset + count].view(shape)
        offset += count
    return out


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
        self.p = views(self.data, self.shapes)
        self.g = views(self.grad, self.shapes)

    def views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        return views(flat, self.shapes)

    def numel(self) -> int:
        return self.data.numel()


class FlatAdam:
    """torch.optim.Adam (default betas, eps, no weight decay) on one flat tensor, one fused kernel.

    It calls torch's functional `torch.optim.adam.adam(fused=True)` (public: in torch.optim.adam's
    __all__), the function behind `torch.optim.Adam(fused=True)`; tests/test_train_agents.py checks
    the two agree bit for bit. The public call costs little over torch's private kernel and less
    than the optimiser class (benchmarks/adam_speed.py compares the three). Adam is elementwise, so
    one call over K seeds' parameters side by side makes each seed's own steps.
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


# --- layouts -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MLPSpec:
    """One seed's networks: sizes = [in, hidden..., out]; `stack` = number of networks kept
    together (critics), or 0 (one network). The layouts are in the module docstring; nn.Linear's
    weight is W.T."""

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
        """One-network views of network k of a set of `stack` networks."""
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


def stack_shapes(sizes: tuple[int, ...], k: int, n: int) -> dict[str, tuple[int, ...]]:
    """The stacked layout of K seeds' n networks each."""
    out: dict[str, tuple[int, ...]] = {}
    for i in range(len(sizes) - 1):
        fan_in, fan_out = sizes[i], sizes[i + 1]
        if i == 0:
            out["W0"], out["b0"] = (k, fan_in, n * fan_out), (k, 1, n * fan_out)
        else:
            out[f"W{i}"], out[f"b{i}"] = (k * n, fan_in, fan_out), (k * n, 1, fan_out)
    return out


def seed_views(p: dict[str, torch.Tensor], k: int, n: int, one_network: bool) -> dict[str, torch.Tensor]:
    """Seed k's tensors of a stacked set as views in the one-seed layout (MLPSpec's: `one_network`
    for stack = 0, else stack = n)."""
    out = {}
    for name, v in p.items():
        if name in ("W0", "b0"):
            out[name] = v[k] if name == "W0" else v[k, 0]
        elif one_network:
            out[name] = v[k] if name.startswith("W") else v[k, 0]
        else:
            out[name] = v[k * n : (k + 1) * n]
    return out


def seed_stack(p: dict[str, torch.Tensor], k: int, n: int) -> dict[str, torch.Tensor]:
    """Seed k's tensors of a stacked set as a stack of one seed (views)."""
    return {name: v[k : k + 1] if name in ("W0", "b0") else v[k * n : (k + 1) * n] for name, v in p.items()}


# --- MLPs with hand-written backward -------------------------------------------------------------------
def forward(p: dict[str, torch.Tensor], n_layers: int, n: int, x: torch.Tensor) -> tuple[torch.Tensor, list]:
    """x (K, B, in) -> (K*n, B, out), and the layer inputs (ReLU outputs) for `backward`."""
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


def backward(p: dict[str, torch.Tensor], g: dict[str, torch.Tensor] | None, n_layers: int, n: int,
             acts: list, dout: torch.Tensor, input_cols: slice | None = None) -> torch.Tensor | None:
    """Backpropagate dout (K*n, B, out): parameter gradients into `g` (overwriting; None: the
    parameters are constants here), and the gradient wrt the input columns `input_cols` summed over
    each seed's n networks, which share the input (or None)."""
    d = dout
    for i in range(n_layers - 1, 0, -1):
        h_in = acts[i]
        if g is not None:
            torch.bmm(h_in.transpose(1, 2), d, out=g[f"W{i}"])
            torch.sum(d, 1, keepdim=True, out=g[f"b{i}"])
        d = torch.bmm(d, p[f"W{i}"].transpose(1, 2))
        d = torch.ops.aten.threshold_backward(d, h_in, 0.0)  # ReLU: pass where output > 0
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


def plain_forward(p: dict[str, torch.Tensor], n_layers: int, x: torch.Tensor) -> torch.Tensor:
    """One network in the one-seed layout on x (B, in): what a seed acts with (its own small matmuls)."""
    h = x
    for i in range(n_layers):
        h = torch.addmm(p[f"b{i}"], h, p[f"W{i}"])
        if i < n_layers - 1:
            h = torch.relu(h)
    return h


def loss_grad(diff: torch.Tensor, kind: str, batch: int) -> torch.Tensor:
    """d/d(pred) of mean over the batch of distance(pred, target), for diff = pred - target."""
    if kind == "l2":
        return diff * (2.0 / batch)
    if kind == "smooth_l1":  # beta = 1
        return diff.clamp(-1.0, 1.0) / batch
    raise ValueError(kind)


def loss_value(diff: torch.Tensor, kind: str) -> torch.Tensor:
    """Per seed: diff (K, n, B, 1) -> (K,), the mean over the batch summed over the n networks."""
    if kind == "l2":
        per = diff.square()
    else:
        a = diff.abs()
        per = torch.where(a < 1.0, 0.5 * diff.square(), a - 0.5)
    return per.mean(dim=(-2, -1)).sum(-1)
