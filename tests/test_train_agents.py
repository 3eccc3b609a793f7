"""The agent factory, and the proof that the fused update path computes what TorchRL's loss modules do,
for each seed of a stack.

Two seeds in one fused learner (training.algorithms.fused), each beside a TorchRL agent built from
the same seed: per seed, the same batch, parameters and noise give the same loss values and
gradients as TD3Loss / DDPGLoss / SACLoss (float tolerance), and the same parameters after G = 7
full updates (Adam, delayed actor, soft target updates) as the TorchRL loop with torch.optim.Adam
and SoftUpdate.
"""

from __future__ import annotations

import pytest
import torch

from training.algorithms.agents import make_agent
from training.algorithms.flat import flush_denormals
from training.algorithms.fused import FusedLearner, FusedSeeds, SeedAgent
from training.algorithms.replay import split_rows
from training.algorithms.torchrl_agents import TorchRLAgent, linears
from training.config import TrainConfig

OBS, ACT, B, G = 19, 9, 32, 7
HIDDEN = (64, 48)  # small but not square: catches transposed layouts
SEEDS = (3, 4)


def _cfg(algo: str, impl: str = "fused", **kw) -> TrainConfig:
    return TrainConfig(algo=algo, impl=impl, hidden_sizes=HIDDEN, **kw).resolved()


def _rows(seed: int, n: int = G, terminal_every: int = 5) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rows = torch.randn(n, B, 2 * OBS + ACT + 2, generator=g)
    rows[..., OBS : OBS + ACT].clamp_(-1, 1)
    rows[..., -1] = 0.0
    rows[:, ::terminal_every, -1] = 1.0  # some terminal transitions: no bootstrap
    return rows


def _stack(algo: str, **kw) -> tuple[FusedLearner, list[SeedAgent], list[TorchRLAgent]]:
    """A fused learner of SEEDS, its seeds' agents, and a TorchRL agent per seed (same weights)."""
    agents, refs = [], []
    for seed in SEEDS:
        torch.manual_seed(seed)
        agents.append(make_agent(_cfg(algo, seed=seed, **kw), OBS, ACT))
        torch.manual_seed(seed)
        refs.append(make_agent(_cfg(algo, "torchrl", seed=seed, **kw), OBS, ACT))
    seeds = FusedSeeds.of_agents(agents)
    return seeds.part_of(0)[0], [seeds.seed_agent(k) for k in range(len(agents))], refs


def _perturb_targets(learner: FusedLearner, refs: list[TorchRLAgent]) -> None:
    """Targets different from the online nets, so a swapped network would show."""
    g = torch.Generator().manual_seed(99)
    learner.critic_target.add_(0.05 * torch.randn(learner.critic_target.shape, generator=g))
    if learner.actor_target is not None:
        learner.actor_target.add_(0.05 * torch.randn(learner.actor_target.shape, generator=g))
    for k, ref in enumerate(refs):
        actor = "actor_target" if learner.actor_target is not None else "actor"
        ref.write_fused(learner.seed_tensors(actor, k), learner.seed_tensors("critic_target", k), target=True)


def _ref_grads(ref: TorchRLAgent, which: str) -> dict[str, torch.Tensor]:
    """Gradients held by the reference's parameters, in the one-seed layout (MLPSpec)."""
    spec = ref.actor_spec if which == "actor" else ref.critic_spec
    out = {name: torch.zeros(shape) for name, shape in spec.shapes().items()}
    if which == "actor":
        for i, p in enumerate(_ordered(ref.loss.actor_network_params)):
            _put(out, i, p.grad)
        return out
    params = ref.loss.value_network_params if ref.algo == "ddpg" else ref.loss.qvalue_network_params
    for i, p in enumerate(_ordered(params)):
        grad = p.grad if p.grad.dim() > (1 if i % 2 else 2) else p.grad.unsqueeze(0)
        for k in range(spec.stack):
            _put(spec.net(out, k), i, grad[k])
    return out


def _assert_views_close(got: dict, want: dict, **tol) -> None:
    assert got.keys() == want.keys()
    for name in want:
        torch.testing.assert_close(got[name], want[name], msg=name, **tol)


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
    learner, _, refs = _stack("td3")
    for k, ref in enumerate(refs):
        a = {n: torch.empty_like(v) for n, v in learner.seed_tensors("actor", k).items()}
        c = {n: torch.empty_like(v) for n, v in learner.seed_tensors("critic", k).items()}
        ref.read_fused(a, c)
        for n, v in learner.seed_tensors("actor", k).items():
            assert torch.equal(a[n], v), n
        for n, v in learner.seed_tensors("critic", k).items():
            assert torch.equal(c[n], v), n
    assert len(linears(refs[0].actor)) == 3
    assert not torch.equal(learner.seed_flat("actor", 0), learner.seed_flat("actor", 1))


@pytest.mark.parametrize("algo", ["td3", "ddpg", "sac"])
def test_torchrls_agent_gives_the_critic_check_the_fused_paths_value(algo: str) -> None:
    """summary.json's critic check reads q_of_policy: Q1(s, pi(s)) of the first critic, the same in both paths."""
    _, agents, refs = _stack(algo)
    obs = torch.rand(6, OBS) * 2 - 1
    for agent, ref in zip(agents, refs):
        q = ref.q_of_policy(obs)
        assert q.shape == (6,)
        torch.testing.assert_close(q, agent.q_of_policy(obs), rtol=1e-5, atol=1e-6)


# --- losses and gradients, per seed of a stack ------------------------------------------------------
def _batches():
    """One batch per seed, (K, B, .) each, and the per-seed rows."""
    rows = [_rows(1 + k, n=1)[0] for k in range(len(SEEDS))]
    return rows, split_rows(torch.stack(rows), OBS, ACT)


@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_td3_ddpg_losses_and_gradients_match_torchrl(algo: str) -> None:
    learner, _, refs = _stack(algo)
    _perturb_targets(learner, refs)
    rows, (s, a, r, s2, term) = _batches()
    noise, lq_refs, la_refs = [], [], []
    for k, ref in enumerate(refs):
        td = TorchRLAgent.batch_td(rows[k], OBS, ACT)
        torch.manual_seed(7 + k)
        lq = ref.loss.value_loss(td)[0] if algo == "td3" else ref.loss.loss_value(td)[0]
        ref.critic_opt.zero_grad()
        lq.backward()
        lq_refs.append(lq.detach())
        torch.manual_seed(7 + k)
        noise.append((torch.randn(B, ACT) * 0.2).clamp(-0.5, 0.5))
        la = ref.loss.actor_loss(td)[0] if algo == "td3" else ref.loss.loss_actor(td)[0]
        ref.actor_opt.zero_grad()
        la.backward()
        la_refs.append(la.detach())
    with torch.no_grad():
        lq = learner.critic_grads(s, a, r, s2, term, torch.stack(noise) if algo == "td3" else None)
        la = -learner.actor_grads(s).mean(dim=(1, 2))
    for k, ref in enumerate(refs):
        torch.testing.assert_close(lq[k], lq_refs[k], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(la[k], la_refs[k], rtol=1e-5, atol=1e-6)
        _assert_views_close(learner.seed_tensors("critic_grad", k), _ref_grads(ref, "critic"), rtol=1e-4, atol=1e-6)
        _assert_views_close(learner.seed_tensors("actor_grad", k), _ref_grads(ref, "actor"), rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("scale_mapping", ["biased_softplus_1.0", "exp"])
def test_sac_losses_and_gradients_match_torchrl(scale_mapping: str) -> None:
    """The default scale mapping has a hand-written derivative; others go through autograd."""
    learner, _, refs = _stack("sac", sac_scale_mapping=scale_mapping)
    _perturb_targets(learner, refs)
    with torch.no_grad():  # alpha != 1 (and apart per seed) so that a missing alpha factor would show
        for k, ref in enumerate(refs):
            learner.log_alpha[k] = -0.7 - 0.2 * k
            ref.loss.log_alpha.fill_(-0.7 - 0.2 * k)
    rows, (s, a, r, s2, term) = _batches()
    outs, eps_next, eps_actor = [], [], []
    for k, ref in enumerate(refs):
        td = TorchRLAgent.batch_td(rows[k], OBS, ACT)
        torch.manual_seed(11 + k)
        out = ref.loss(td)
        for opt in (ref.actor_opt, ref.critic_opt, ref.alpha_opt):
            opt.zero_grad()
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        outs.append(out)
        torch.manual_seed(11 + k)  # TorchRL draws the next-state actions first, then the actor's
        eps_next.append(torch.empty(B, ACT).normal_())
        eps_actor.append(torch.empty(B, ACT).normal_())
    with torch.no_grad():
        losses = learner.losses(learner.grads(s, a, r, s2, term, torch.stack(eps_next), torch.stack(eps_actor)))
    for k, ref in enumerate(refs):
        for key in ("loss_qvalue", "loss_actor", "loss_alpha"):
            torch.testing.assert_close(losses[key][k], outs[k][key].detach(), rtol=1e-5, atol=1e-6, msg=key)
        _assert_views_close(learner.seed_tensors("critic_grad", k), _ref_grads(ref, "critic"), rtol=1e-4, atol=1e-6)
        _assert_views_close(learner.seed_tensors("actor_grad", k), _ref_grads(ref, "actor"), rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(learner.log_alpha_grad[k], ref.loss.log_alpha.grad.reshape(()), rtol=1e-5, atol=1e-7)


# --- whole updates ---------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["td3", "ddpg", "sac"])
def test_g_updates_match_torchrl_loop(algo: str) -> None:
    """7 updates (Adam, policy delay, soft updates) from one state: each seed of the stack has the
    parameters its TorchRL agent has afterwards. A large tau and targets away from the online nets
    make a wrong soft update visible."""
    learner, agents, refs = _stack(algo, tau=0.3)
    _perturb_targets(learner, refs)
    rows, given = [], []
    for k, ref in enumerate(refs):
        rows.append(_rows(5 + k))
        torch.manual_seed(21 + k)
        if algo == "td3":  # TorchRL's value_loss draws one (B, 9) noise tensor per update
            given.append(torch.stack([(torch.randn(B, ACT) * 0.2).clamp(-0.5, 0.5) for _ in range(G)]))
        if algo == "sac":  # per update: next-state draws, then the actor's
            draws = [torch.empty(B, ACT).normal_() for _ in range(2 * G)]
            given.append(torch.stack([torch.stack(draws[0::2]), torch.stack(draws[1::2])]))
        ref.loss_rng_state = torch.manual_seed(21 + k).get_state()  # the draws its updates take
        ref.update(rows[k])
    learner.update(torch.stack(rows), draws=torch.stack(given) if given else None)  # DDPG draws nothing
    tol = {"rtol": 1e-4, "atol": 2e-6}
    for k, (agent, ref) in enumerate(zip(agents, refs)):
        assert agent.n_updates == ref.n_updates == G
        a = {n: torch.empty_like(v) for n, v in agent.tensors("actor").items()}
        c = {n: torch.empty_like(v) for n, v in agent.tensors("critic").items()}
        ref.read_fused(a, c)
        _assert_views_close(agent.tensors("actor"), a, **tol)
        _assert_views_close(agent.tensors("critic"), c, **tol)
        ref.read_fused(a, c, target=True)
        if learner.actor_target is not None:
            _assert_views_close(agent.tensors("actor_target"), a, **tol)
        _assert_views_close(agent.tensors("critic_target"), c, **tol)
        if algo == "sac":
            torch.testing.assert_close(learner.log_alpha[k], ref.loss.log_alpha.detach().reshape(()), rtol=1e-5, atol=1e-7)
    # the updates really moved things (the comparison above is not between two untouched copies)
    fresh, _, _ = _stack(algo, tau=0.3)
    assert not torch.allclose(fresh.critic.data, learner.critic.data, atol=1e-4)
    assert not torch.allclose(fresh.critic_target, learner.critic_target, atol=1e-4)


def test_td3_actor_is_delayed() -> None:
    torch.manual_seed(0)
    agent = make_agent(_cfg("td3"), OBS, ACT)
    assert isinstance(agent, SeedAgent) and agent.learner.k == 1  # a single-seed run is K = 1
    actor0, target0 = agent.policy_fingerprint(), agent.state_dict()["critic_target"]
    agent.update(_rows(2, n=1))  # update 1: critic only, no actor step, no target update
    assert torch.equal(agent.policy_fingerprint(), actor0) and torch.equal(agent.state_dict()["critic_target"], target0)
    agent.update(_rows(3, n=1))  # update 2: actor and targets move
    assert not torch.equal(agent.policy_fingerprint(), actor0)
    assert not torch.equal(agent.state_dict()["critic_target"], target0)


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
        agent.learner.critic_target.add_(0.05)
        for _ in range(phase):
            agent.update(_rows(8, n=1), draws=noise[G:] if algo == "td3" else None)
    rows = _rows(9)
    grouped.update(rows, draws=noise[:G] if algo == "td3" else None)
    for i in range(G):
        single.update(rows[i : i + 1], draws=noise[i : i + 1] if algo == "td3" else None)
    assert grouped.n_updates == single.n_updates == G + phase
    for key in ("actor", "critic", "critic_target"):
        torch.testing.assert_close(grouped.state_dict()[key], single.state_dict()[key], rtol=1e-5, atol=1e-7)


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
        for opt in (agent.learner.actor_opt, agent.learner.critic_opt):
            half = opt.exp_avg.numel() // 2
            opt.exp_avg[:half] = 3e-39
            opt.exp_avg_sq[:half] = 2e-39
    rows = _rows(11)
    a.update(rows)  # flushed
    with torch.no_grad():
        b.learner._update(rows.unsqueeze(0), None)  # IEEE denormals
    assert torch.equal(a.policy_fingerprint(), b.policy_fingerprint())
    assert torch.equal(a.state_dict()["critic"], b.state_dict()["critic"])
    assert not torch.equal(a.learner.critic_opt.exp_avg, b.learner.critic_opt.exp_avg), "the flush did not happen"


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_torchrl_updates_flush_denormal_moments_and_leave_parameters_unchanged(algo: str) -> None:
    """The TorchRL path (the lab's profile) flushes as the fused path does, to the same parameters."""
    agents = []
    for _ in range(2):
        torch.manual_seed(6)
        agent = make_agent(_cfg(algo, "torchrl"), OBS, ACT)
        agent.update(_rows(10))
        for opt in (agent.actor_opt, agent.critic_opt):
            for state in opt.state.values():
                for key in ("exp_avg", "exp_avg_sq"):
                    flat = state[key].view(-1)
                    flat[: flat.numel() // 2] = 3e-39 if key == "exp_avg" else 2e-39
        agents.append(agent)
    a, b = agents
    rows = _rows(11)
    a.loss_rng_state = torch.manual_seed(8).get_state()  # the draws of TorchRL's losses: the same in both
    a.update(rows)  # flushed
    torch.manual_seed(8)
    td = TorchRLAgent.batch_td(rows, OBS, ACT)
    for i in range(rows.shape[0]):
        b.update_one(td[i])  # IEEE denormals
    assert torch.equal(a.policy_fingerprint(), b.policy_fingerprint())
    for pa, pb in zip(a.loss.qvalue_network_params.values(True, True), b.loss.qvalue_network_params.values(True, True)):
        assert torch.equal(pa, pb)
    moments = [torch.cat([o.state[p]["exp_avg"].view(-1) for p in o.state]) for o in (a.critic_opt, b.critic_opt)]
    assert not torch.equal(*moments), "the flush did not happen"


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_a_torchrl_agents_draws_are_its_own_whatever_else_draws(algo: str) -> None:
    """TorchRL's losses draw from torch's global generator; each agent keeps its own state of it,
    so other draws between its updates (another seed's, in a lockstep group) change nothing."""
    def agent() -> TorchRLAgent:
        torch.manual_seed(6)
        return make_agent(_cfg(algo, "torchrl"), OBS, ACT)

    def params(ag: TorchRLAgent) -> torch.Tensor:
        return torch.cat([v.reshape(-1) for v in ag.loss.state_dict().values()])

    quiet, busy = agent(), agent()
    r0, r1 = _rows(10), _rows(11)
    quiet.update(r0)
    quiet.update(r1)
    busy.update(r0)
    torch.randn(1000)  # someone else's draws
    outer = torch.get_rng_state()
    busy.update(r1)
    assert torch.equal(torch.get_rng_state(), outer)  # the updates leave the process's generator alone
    assert torch.equal(params(quiet), params(busy))
    resumed = make_agent(_cfg(algo, "torchrl"), OBS, ACT)
    resumed.load_state_dict(quiet.state_dict())
    quiet.update(r0)
    resumed.update(r0)
    assert torch.equal(params(quiet), params(resumed))


def test_flat_adam_is_torch_adam_fused_bit_for_bit() -> None:
    """FlatAdam calls torch's private fused kernel for speed (benchmarks/adam_speed.py); this pins
    it to the public optimiser, so a torch upgrade that changes either fails here."""
    from training.algorithms.flat import FlatAdam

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
