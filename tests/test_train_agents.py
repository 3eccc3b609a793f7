"""The agent factory, and the proof that the fused update path computes what TorchRL's loss modules do.

Same batch, same parameters, same noise -> same loss values and gradients as TD3Loss / DDPGLoss /
SACLoss (float tolerance), and the same parameters after G = 7 full updates (Adam, delayed actor,
soft target updates) as the TorchRL loop with torch.optim.Adam and SoftUpdate.
"""

from __future__ import annotations

import pytest
import torch

from training.algorithms.agents import make_agent
from training.algorithms.fused import FusedAgent, FusedSAC, FusedTD3, flush_denormals
from training.algorithms.replay import split_rows
from training.algorithms.torchrl_agents import TorchRLAgent, linears
from training.config import TrainConfig

OBS, ACT, B, G = 19, 9, 32, 7
HIDDEN = (64, 48)  # small but not square: catches transposed layouts


def _cfg(algo: str, impl: str = "fused", **kw) -> TrainConfig:
    return TrainConfig(algo=algo, impl=impl, hidden_sizes=HIDDEN, **kw).resolved()


def _rows(seed: int, n: int = G, terminal_every: int = 5) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rows = torch.randn(n, B, 2 * OBS + ACT + 2, generator=g)
    rows[..., OBS : OBS + ACT].clamp_(-1, 1)
    rows[..., -1] = 0.0
    rows[:, ::terminal_every, -1] = 1.0  # some terminal transitions: no bootstrap
    return rows


def _pair(algo: str, seed: int = 3, **kw) -> tuple[FusedAgent, TorchRLAgent]:
    torch.manual_seed(seed)
    fused = make_agent(_cfg(algo, **kw), OBS, ACT)
    torch.manual_seed(seed)
    ref = make_agent(_cfg(algo, "torchrl", **kw), OBS, ACT)
    return fused, ref


def _perturb_targets(fused: FusedAgent, ref: TorchRLAgent) -> None:
    """Targets different from the online nets, so a swapped network would show."""
    g = torch.Generator().manual_seed(99)
    fused.critic_target.add_(0.05 * torch.randn(fused.critic_target.shape, generator=g))
    if fused.actor_target is not None:
        fused.actor_target.add_(0.05 * torch.randn(fused.actor_target.shape, generator=g))
        ref.write_fused(fused.actor.views(fused.actor_target), fused.critic_target_p, target=True)
    else:
        ref.write_fused(fused.actor.p, fused.critic_target_p, target=True)


def _grad_fused_layout(ref: TorchRLAgent, fused: FusedAgent, which: str) -> torch.Tensor:
    """Gradients held by the reference's parameters, rearranged into the fused flat layout."""
    if which == "actor":
        out = torch.zeros_like(fused.actor.grad)
        views = fused.actor.views(out)
        for i, p in enumerate(_ordered(ref.loss.actor_network_params)):
            _put(views, i, p.grad)
        return out
    out = torch.zeros_like(fused.critic.grad)
    views = fused.critic.views(out)
    params = ref.loss.value_network_params if ref.algo == "ddpg" else ref.loss.qvalue_network_params
    for i, p in enumerate(_ordered(params)):
        grad = p.grad if p.grad.dim() > (1 if i % 2 else 2) else p.grad.unsqueeze(0)
        for k in range(fused.n_critics):
            net = fused.critic_spec.net(views, k)
            _put(net, i, grad[k])
    return out


def _ordered(params) -> list[torch.Tensor]:
    """Linear weights and biases in layer order (weight, bias, weight, bias, ...)."""
    items = sorted(params.items(True, True), key=lambda kv: _layer_key(kv[0]))
    return [v for _, v in items]


def _layer_key(key) -> tuple:
    parts = key if isinstance(key, tuple) else (key,)
    nums = tuple(int(p) for p in parts if p.isdigit())
    return nums + (0 if parts[-1] == "weight" else 1,)


def _put(views: dict, i: int, grad: torch.Tensor) -> None:
    layer, is_bias = divmod(i, 2)
    if is_bias:
        views[f"b{layer}"].copy_(grad.view_as(views[f"b{layer}"]))
    else:
        views[f"W{layer}"].copy_(grad.t())


# --- the factory ----------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["td3", "ddpg", "sac"])
@pytest.mark.parametrize("impl", ["fused", "torchrl"])
def test_factory_builds_each_agent(algo: str, impl: str) -> None:
    agent = make_agent(_cfg(algo, impl), OBS, ACT)
    assert agent.algo == algo
    obs = torch.rand(OBS) * 2 - 1
    for explore in (True, False):
        a = agent.act(obs, explore)
        assert a.shape == (ACT,) and a.dtype == torch.float32
        assert bool(((a >= -1) & (a <= 1)).all())
    assert agent.policy(torch.zeros(5, OBS)).shape == (5, ACT)
    before = agent.policy_fingerprint()
    agent.update(_rows(0))
    assert agent.n_updates == G
    assert not torch.equal(before, agent.policy_fingerprint()), "G updates must move the actor"
    state = agent.state_dict()
    other = make_agent(_cfg(algo, impl), OBS, ACT)
    other.load_state_dict(state)
    assert torch.equal(other.policy(torch.ones(3, OBS)), agent.policy(torch.ones(3, OBS)))


def test_factory_rejects_bad_config() -> None:
    with pytest.raises(ValueError, match="valid: td3, ddpg, sac"):
        TrainConfig(algo="ppo").resolved()
    with pytest.raises(ValueError, match="policy_noise does not apply to sac"):
        TrainConfig(algo="sac", policy_noise=0.2).resolved()
    with pytest.raises(ValueError, match="unknown task"):
        TrainConfig(task="45").resolved()


def test_defaults_are_the_papers_and_the_references() -> None:
    td3 = TrainConfig().resolved()
    assert (td3.actor_lr, td3.critic_lr, td3.batch_size, td3.buffer_size, td3.updates_per_step) == (1e-4, 1e-3, 32, 1_000_000, 7)
    assert (td3.seed, td3.max_episode_steps, td3.exploration_steps, td3.total_steps) == (10, 50, 1000, 60_000)
    assert (td3.policy_noise, td3.noise_clip, td3.policy_delay, td3.exploration_noise) == (0.2, 0.5, 2, 0.1)
    assert td3.hidden_sizes == (256, 256) and (td3.gamma, td3.tau) == (0.99, 0.005)
    sac = TrainConfig(algo="sac").resolved()
    assert sac.target_entropy == -9.0 and sac.exploration_noise is None and sac.policy_delay == 1


def test_same_seed_same_initial_weights_in_both_paths() -> None:
    fused, ref = _pair("td3")
    a = {k: torch.empty_like(v) for k, v in fused.actor.p.items()}
    c = {k: torch.empty_like(v) for k, v in fused.critic.p.items()}
    ref.read_fused(a, c)
    for k in a:
        assert torch.equal(a[k], fused.actor.p[k]), k
    for k in c:
        assert torch.equal(c[k], fused.critic.p[k]), k
    assert len(linears(ref.actor)) == 3


# --- losses and gradients -------------------------------------------------------------------------
def _batch(seed: int = 1):
    rows = _rows(seed, n=1)[0]
    return rows, split_rows(rows, OBS, ACT)


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_td3_ddpg_losses_and_gradients_match_torchrl(algo: str) -> None:
    fused, ref = _pair(algo)
    _perturb_targets(fused, ref)
    rows, (s, a, r, s2, term) = _batch()
    td = TorchRLAgent.batch_td(rows, OBS, ACT)
    # critic
    torch.manual_seed(7)
    lq_ref = ref.loss.value_loss(td)[0] if algo == "td3" else ref.loss.loss_value(td)[0]
    ref.critic_opt.zero_grad()
    lq_ref.backward()
    noise = None
    if algo == "td3":
        torch.manual_seed(7)
        noise = (torch.randn_like(a) * 0.2).clamp(-0.5, 0.5)
    with torch.no_grad():
        lq = fused.critic_grads(s, a, r, s2, term, noise)
    torch.testing.assert_close(lq, lq_ref.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fused.critic.grad, _grad_fused_layout(ref, fused, "critic"), rtol=1e-4, atol=1e-6)
    # actor
    la_ref = ref.loss.actor_loss(td)[0] if algo == "td3" else ref.loss.loss_actor(td)[0]
    ref.actor_opt.zero_grad()
    la_ref.backward()
    with torch.no_grad():
        la = -fused.actor_grads(s).mean()
    torch.testing.assert_close(la, la_ref.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fused.actor.grad, _grad_fused_layout(ref, fused, "actor"), rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("scale_mapping", ["biased_softplus_1.0", "exp"])
def test_sac_losses_and_gradients_match_torchrl(scale_mapping: str) -> None:
    """The default scale mapping has a hand-written derivative; others go through autograd."""
    fused, ref = _pair("sac", sac_scale_mapping=scale_mapping)
    _perturb_targets(fused, ref)
    with torch.no_grad():  # alpha != 1 so that a missing alpha factor would show
        fused.log_alpha.fill_(-0.7)
        ref.loss.log_alpha.fill_(-0.7)
    rows, (s, a, r, s2, term) = _batch()
    td = TorchRLAgent.batch_td(rows, OBS, ACT)
    torch.manual_seed(11)
    out = ref.loss(td)
    for opt in (ref.actor_opt, ref.critic_opt, ref.alpha_opt):
        opt.zero_grad()
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    torch.manual_seed(11)  # TorchRL draws the next-state actions first, then the actor's
    eps_next = torch.empty(B, ACT).normal_()
    eps_actor = torch.empty(B, ACT).normal_()
    with torch.no_grad():
        losses = fused.grads(s, a, r, s2, term, eps_next, eps_actor)
    for key in ("loss_qvalue", "loss_actor", "loss_alpha"):
        torch.testing.assert_close(losses[key], out[key].detach(), rtol=1e-5, atol=1e-6, msg=key)
    torch.testing.assert_close(fused.critic.grad, _grad_fused_layout(ref, fused, "critic"), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(fused.actor.grad, _grad_fused_layout(ref, fused, "actor"), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(fused.log_alpha_grad, ref.loss.log_alpha.grad.reshape(()), rtol=1e-5, atol=1e-7)


# --- whole updates ---------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["td3", "ddpg", "sac"])
def test_g_updates_match_torchrl_loop(algo: str) -> None:
    """7 updates (Adam, policy delay, soft updates) from one state: same parameters afterwards.

    A large tau and targets away from the online nets make a wrong soft update visible.
    """
    fused, ref = _pair(algo, tau=0.3)
    _perturb_targets(fused, ref)
    rows = _rows(5)
    torch.manual_seed(21)
    given = None  # DDPG draws nothing
    if algo == "td3":  # TorchRL's value_loss draws one (B, 9) noise tensor per update
        given = torch.stack([(torch.randn(B, ACT) * 0.2).clamp(-0.5, 0.5) for _ in range(G)])
    if algo == "sac":  # per update: next-state draws, then the actor's
        draws = [torch.empty(B, ACT).normal_() for _ in range(2 * G)]
        given = torch.stack([torch.stack(draws[0::2]), torch.stack(draws[1::2])])
    torch.manual_seed(21)
    ref.update(rows)
    fused.update(rows, draws=given)
    assert fused.n_updates == ref.n_updates == G
    a = {k: torch.empty_like(v) for k, v in fused.actor.p.items()}
    c = {k: torch.empty_like(v) for k, v in fused.critic.p.items()}
    ref.read_fused(a, c)
    for k in a:
        torch.testing.assert_close(fused.actor.p[k], a[k], rtol=1e-4, atol=2e-6, msg=f"actor {k}")
    for k in c:
        torch.testing.assert_close(fused.critic.p[k], c[k], rtol=1e-4, atol=2e-6, msg=f"critic {k}")
    ref.read_fused(a, c, target=True)
    if fused.actor_target is not None:
        for k, v in fused.actor.views(fused.actor_target).items():
            torch.testing.assert_close(v, a[k], rtol=1e-4, atol=2e-6, msg=f"target actor {k}")
    for k, v in fused.critic_target_p.items():
        torch.testing.assert_close(v, c[k], rtol=1e-4, atol=2e-6, msg=f"target critic {k}")
    if isinstance(fused, FusedSAC):
        torch.testing.assert_close(fused.log_alpha, ref.loss.log_alpha.detach().reshape(()), rtol=1e-5, atol=1e-7)
    # the updates really moved things (the comparison above is not between two untouched copies)
    fresh, _ = _pair(algo, tau=0.3)
    assert not torch.allclose(fresh.critic.data, fused.critic.data, atol=1e-4)
    assert not torch.allclose(fresh.critic_target, fused.critic_target, atol=1e-4)


def test_td3_actor_is_delayed() -> None:
    torch.manual_seed(0)
    agent = make_agent(_cfg("td3"), OBS, ACT)
    assert isinstance(agent, FusedTD3)
    actor0, target0 = agent.actor.data.clone(), agent.critic_target.clone()
    agent.update(_rows(2, n=1))  # update 1: critic only, no actor step, no target update
    assert torch.equal(agent.actor.data, actor0) and torch.equal(agent.critic_target, target0)
    agent.update(_rows(3, n=1))  # update 2: actor and targets move
    assert not torch.equal(agent.actor.data, actor0) and not torch.equal(agent.critic_target, target0)


# --- how the fused path executes: grouped targets, flushed denormals --------------------------------
@pytest.mark.parametrize("algo", ["td3", "ddpg"])
@pytest.mark.parametrize("phase", [0, 1])
def test_grouped_targets_equal_one_update_at_a_time(algo: str, phase: int) -> None:
    """G batches in one call (targets of updates sharing the target networks computed together)
    leave the same parameters as G calls of one batch each, starting on either side of an actor
    update. A large tau makes a target computed after the wrong soft update visible."""
    torch.manual_seed(5)
    grouped = make_agent(_cfg(algo, tau=0.3), OBS, ACT)
    torch.manual_seed(5)
    single = make_agent(_cfg(algo, tau=0.3), OBS, ACT)
    noise = (torch.randn(G + 1, B, ACT) * 0.2).clamp(-0.5, 0.5)
    for agent in (grouped, single):
        agent.critic_target.add_(0.05)
        for _ in range(phase):
            agent.update(_rows(8, n=1), draws=noise[G:] if algo == "td3" else None)
    rows = _rows(9)
    grouped.update(rows, draws=noise[:G] if algo == "td3" else None)
    for i in range(G):
        single.update(rows[i : i + 1], draws=noise[i : i + 1] if algo == "td3" else None)
    assert grouped.n_updates == single.n_updates == G + phase
    for name in ("actor", "critic"):
        torch.testing.assert_close(getattr(grouped, name).data, getattr(single, name).data, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(grouped.critic_target, single.critic_target, rtol=1e-5, atol=1e-7)


def test_flush_denormals_is_scoped() -> None:
    tiny = torch.tensor([1e-39])  # a denormal float32
    assert float(tiny * 1.0) != 0.0
    with flush_denormals():
        if torch.backends.cpu.get_cpu_capability() != "DEFAULT":  # x86 with SSE: DAZ/FTZ available
            assert float(tiny * 1.0) == 0.0
    assert float(tiny * 1.0) != 0.0, "the physics and everything else must keep IEEE denormals"


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_denormal_optimiser_state_leaves_parameters_unchanged(algo: str) -> None:
    """Late in a run most Adam moments are denormal; flushing them changes no parameter."""
    torch.manual_seed(6)
    a = make_agent(_cfg(algo), OBS, ACT)
    a.update(_rows(10))
    torch.manual_seed(6)
    b = make_agent(_cfg(algo), OBS, ACT)
    b.load_state_dict(a.state_dict())
    for agent in (a, b):
        for opt in (agent.actor_opt, agent.critic_opt):
            half = opt.exp_avg.numel() // 2
            opt.exp_avg[:half] = 3e-39
            opt.exp_avg_sq[:half] = 2e-39
    rows = _rows(11)
    a.update(rows)  # flushed
    with torch.no_grad():
        b._update(rows, None)  # IEEE denormals
    assert torch.equal(a.actor.data, b.actor.data) and torch.equal(a.critic.data, b.critic.data)
    assert not torch.equal(a.critic_opt.exp_avg, b.critic_opt.exp_avg), "the flush did not happen"


def test_flat_adam_is_torch_adam_fused_bit_for_bit() -> None:
    """FlatAdam calls torch's private fused kernel for speed (benchmarks/adam_speed.py); this pins
    it to the public optimiser, so a torch upgrade that changes either fails here."""
    from training.algorithms.fused import FlatAdam

    gen = torch.Generator().manual_seed(3)
    mine, theirs = torch.randn(5000, generator=gen), None
    theirs = mine.clone()
    grad = torch.zeros_like(mine)
    flat = FlatAdam(mine, grad, lr=1e-3)
    theirs.grad = torch.zeros_like(theirs)
    public = torch.optim.Adam([theirs], lr=1e-3, fused=True)
    for _ in range(30):
        g = torch.randn(5000, generator=gen) * 0.1
        grad.copy_(g)
        theirs.grad.copy_(g)
        flat.step()
        public.step()
    assert torch.equal(mine, theirs)
    state = public.state[theirs]
    assert torch.equal(flat.exp_avg, state["exp_avg"]) and torch.equal(flat.exp_avg_sq, state["exp_avg_sq"])
    assert float(flat.step_t) == float(state["step"]) == 30.0
