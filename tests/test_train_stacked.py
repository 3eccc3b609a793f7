"""K seeds' TD3/DDPG/SAC updates in one learner (training.algorithms.fused, K seeds) against the
same K seeds each in a learner of its own (K = 1).

A seed's result must not depend on which seeds share its stack beyond float rounding: each seed,
updated in a stack of K, ends where it ends alone after the same calls (same rows, its own
generator for the noise), to float tolerance, and its generator has made exactly the same draws.
Its agent is a view of its seed in the stack: what it acts with and saves is the stack's.
"""

from __future__ import annotations

import pytest
import torch

from training.algorithms.agents import make_agent
from training.algorithms.fused import FusedSeeds, SeedAgent
from training.algorithms.learner import SeedLoop, make_learner
from training.config import TrainConfig

OBS, ACT, B, G = 19, 9, 32, 7
HIDDEN = (64, 48)  # small and not square: a transposed or swapped layout shows


def _agents(algo: str, seeds: list[int], **kw):
    out = []
    for s in seeds:
        cfg = TrainConfig(algo=algo, hidden_sizes=HIDDEN, seed=s, **kw).resolved()
        torch.manual_seed(s)  # the initial weights, as Trainer._build draws them
        agent = make_agent(cfg, OBS, ACT, torch.Generator().manual_seed(s))
        if algo == "sac":  # temperatures apart, as seeds are after some training (all start at 1)
            agent.learner.log_alpha.fill_(-0.5 * (s % 7))
        out.append(agent)
    return out


def _rows(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rows = torch.randn(G, B, 2 * OBS + ACT + 2, generator=g)
    rows[..., OBS : OBS + ACT].clamp_(-1, 1)
    rows[..., -1] = (torch.rand(G, B, generator=g) < 0.2).float()  # some terminal transitions
    return rows


def _state(agent) -> dict[str, torch.Tensor]:
    s = agent.state_dict()
    out = {k: s[k] for k in ("actor", "critic", "critic_target")}
    if s["actor_target"] is not None:
        out["actor_target"] = s["actor_target"]
    opts = ["actor_opt", "critic_opt"]
    if "log_alpha" in s:  # SAC's temperature and its optimiser
        out["log_alpha"] = s["log_alpha"]
        opts.append("alpha_opt")
    for opt in opts:
        out[f"{opt}.exp_avg"] = s[opt]["exp_avg"]
        out[f"{opt}.exp_avg_sq"] = s[opt]["exp_avg_sq"]
        out[f"{opt}.step"] = s[opt]["step"]
    return out


def _stack(agents: list[SeedAgent]) -> list[SeedAgent]:
    """The same seeds as the seed agents of one learner, one stack, holding the agents' states."""
    learner = FusedSeeds.of_agents(agents)
    return [learner.seed_agent(k) for k in range(len(agents))]


@pytest.mark.parametrize("algo", ["td3", "ddpg", "sac"])
def test_stacked_updates_equal_each_seed_alone(algo: str) -> None:
    seeds = [10, 11, 12]
    alone = _agents(algo, seeds)
    stacked = _stack(_agents(algo, seeds))
    learner = stacked[0].learner
    assert all(b.learner is learner and b.index == k for k, b in enumerate(stacked)) and learner.k == 3
    for call in range(3):  # 21 updates: every phase of TD3's delayed actor and target groups
        rows = [_rows(100 * call + s) for s in seeds]
        for agent, r in zip(alone, rows):
            agent.update(r)
        learner.update(torch.stack(rows))
    for a, b in zip(alone, stacked):
        assert b.n_updates == a.n_updates == 3 * G
        ref, got = _state(a), _state(b)
        for key in ref:
            assert torch.allclose(got[key], ref[key], rtol=1e-4, atol=1e-6), (algo, key)
        # the generator made the same draws (TD3's smoothing noise, SAC's actions; DDPG draws none)
        assert torch.equal(a.gen.get_state(), b.gen.get_state())
    # the updates moved the parameters: the comparison is not between two untouched copies
    fresh = _state(_agents(algo, seeds)[0])
    moved = _state(stacked[0])
    for key in ("actor", "critic", "critic_target") + (("log_alpha",) if algo == "sac" else ()):
        assert not torch.allclose(moved[key], fresh[key]), key


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_seed_result_does_not_depend_on_its_stack_mates(algo: str) -> None:
    """Seed 10 in a stack with 11 and 12 equals seed 10 in a stack with 20 and 21: its networks
    (and SAC's temperature) see only its own rows."""
    rows10 = [_rows(7), _rows(8)]
    ends = []
    for mates in ([11, 12], [20, 21]):
        agents = _stack(_agents(algo, [10, *mates]))
        for r in rows10:
            agents[0].learner.update(torch.stack([r, _rows(50 + mates[0]), _rows(60 + mates[1])]))
        state = agents[0].state_dict()
        alpha = [state["log_alpha"].view(1)] if algo == "sac" else []
        ends.append(torch.cat((state["actor"], state["critic"], *alpha)))
    assert torch.allclose(ends[0], ends[1], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_stacked_acting_equals_each_seed_alone(algo: str) -> None:
    seeds = [3, 4]
    alone, stacked = _agents(algo, seeds), _stack(_agents(algo, seeds))
    obs = torch.randn(2, OBS, generator=torch.Generator().manual_seed(5))
    for explore in (False, True):
        want = torch.stack([a.act(o, explore=explore) for a, o in zip(alone, obs)])
        assert torch.equal(torch.stack([b.act(o, explore=explore) for b, o in zip(stacked, obs)]), want)
        assert torch.equal(torch.stack([b.policy(obs) for b in stacked]), torch.stack([a.policy(obs) for a in alone]))
    assert not torch.equal(alone[0].act(obs[0], explore=True), alone[0].act(obs[0], explore=False))


def test_a_seed_of_a_stack_is_a_view_not_a_copy() -> None:
    """Writing a seed's policy writes the stack; the seed's checkpoint state reads it."""
    agents = _stack(_agents("td3", [1, 2]))
    other = _agents("td3", [7])[0].policy_fingerprint()
    agents[1].load_policy(other)
    assert torch.equal(agents[1].learner.seed_flat("actor", 1), other)
    assert torch.equal(agents[1].state_dict()["actor"], other)
    assert not torch.equal(agents[0].policy_fingerprint(), other)


def test_a_seed_updated_alone_leaves_its_stack_and_rejoins_it_when_level() -> None:
    """Seed 0 of a stack updated alone (a wrapped agent, a resumed seed catching up) moves to a
    stack of its own and ends where it ends alone; once every seed has as many updates, the next
    update of all of them runs as one stack again, and equals each seed's updates alone."""
    seeds = [1, 2]
    alone, stacked = _agents("td3", seeds), _stack(_agents("td3", seeds))
    learner = stacked[0].seeds
    r0 = _rows(1)
    alone[0].update(r0)
    stacked[0].update(r0)
    assert stacked[0].learner is not stacked[1].learner and not learner.in_stack(0)
    assert (stacked[0].n_updates, stacked[1].n_updates) == (G, 0)
    r1 = _rows(2)
    alone[1].update(r1)
    learner.update(r1.unsqueeze(0), [1])  # the other seed catches up
    rows = [_rows(3), _rows(4)]
    for a, r in zip(alone, rows):
        a.update(r)
    learner.update(torch.stack(rows))
    assert stacked[0].learner is stacked[1].learner and learner.in_stack(0) and learner.in_stack(1)
    for a, b in zip(alone, stacked):
        assert b.n_updates == a.n_updates == 2 * G
        ref, got = _state(a), _state(b)
        for key in ref:
            assert torch.allclose(got[key], ref[key], rtol=1e-4, atol=1e-6), key


def test_seeds_resumed_at_other_update_counts_load_into_stacks_of_their_own() -> None:
    """A learner built for two seeds, given checkpoints of different update counts, keeps each
    seed's state whole (its own update count and Adam step)."""
    c, d = _agents("td3", [3, 4])
    c.update(_rows(0))
    learner = make_learner([c.cfg, d.cfg], OBS, ACT)
    learner.load_seed(0, c.state_dict())
    learner.load_seed(1, d.state_dict())
    for k, a in enumerate((c, d)):
        assert learner.seed_agent(k).n_updates == a.n_updates
        ref, got = _state(a), _state(learner.seed_agent(k))
        for key in ref:
            assert torch.equal(got[key], ref[key]), key
    assert not learner.in_stack(0)


def test_level_seeds_stack_again_beside_a_finished_one() -> None:
    """Seeds 0 and 1 resumed level, seed 2 finished at another count: 0 and 1 update as one stack."""
    a, b, c = _agents("td3", [5, 6, 7])
    for agent, n in ((a, 1), (b, 1), (c, 2)):
        for i in range(n):
            agent.update(_rows(20 + i))
    learner = make_learner([a.cfg, b.cfg, c.cfg], OBS, ACT)
    for k, agent in enumerate((a, b, c)):  # each loaded at a count its stack does not have: alone
        learner.load_seed(k, agent.state_dict())
    assert not any(learner.in_stack(k) for k in range(3))
    rows = [_rows(10), _rows(11)]
    learner.update(torch.stack(rows), [0, 1])
    assert learner.in_stack(0) and learner.in_stack(1) and not learner.in_stack(2)
    assert learner.seed_agent(0).learner is learner.seed_agent(1).learner
    for agent, r in zip((a, b), rows):
        agent.update(r)
    for k, agent in enumerate((a, b)):
        for key, want in _state(agent).items():
            assert torch.allclose(_state(learner.seed_agent(k))[key], want, rtol=1e-4, atol=1e-6), key
    assert learner.seed_agent(2).n_updates == 2 * G


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_a_learner_built_for_k_seeds_starts_where_each_seed_starts_alone(algo: str) -> None:
    """make_learner draws each seed's initial weights after seeding torch with that seed, as the
    seed's run alone does (Trainer: torch.manual_seed(seed), then its agent)."""
    seeds = [10, 11]
    cfgs = [TrainConfig(algo=algo, hidden_sizes=HIDDEN, seed=s).resolved() for s in seeds]
    learner = make_learner(cfgs, OBS, ACT)
    assert isinstance(learner, FusedSeeds) and learner.in_stack(0)
    for k, s in enumerate(seeds):
        torch.manual_seed(s)
        ref = make_agent(cfgs[k], OBS, ACT, torch.Generator().manual_seed(s))
        want, got = ref.state_dict(), learner.state_of(k)
        for key in ("actor", "critic", "critic_target", "actor_target", "generator"):
            if want[key] is None:
                assert got[key] is None
                continue
            assert torch.equal(got[key], want[key]), key


def test_a_stack_of_another_sac_scale_mapping_equals_its_seeds_alone() -> None:
    """Scale mappings without a hand-written derivative go through autograd, with the seed axis."""
    seeds = [1, 2]
    alone, stacked = _agents("sac", seeds, sac_scale_mapping="exp"), _stack(_agents("sac", seeds, sac_scale_mapping="exp"))
    rows = [_rows(30 + s) for s in seeds]
    for a, r in zip(alone, rows):
        a.update(r)
    stacked[0].learner.update(torch.stack(rows))
    for a, b in zip(alone, stacked):
        ref, got = _state(a), _state(b)
        for key in ref:
            assert torch.allclose(got[key], ref[key], rtol=1e-4, atol=1e-6), key


def test_learners_refuse_what_they_cannot_hold() -> None:
    a = TrainConfig(algo="td3", hidden_sizes=HIDDEN, seed=1).resolved()
    b = TrainConfig(algo="td3", hidden_sizes=HIDDEN, seed=2, actor_lr=3e-4).resolved()
    with pytest.raises(ValueError, match="actor_lr"):
        make_learner([a, b], OBS, ACT)
    stacked = _stack(_agents("td3", [1, 2]))
    with pytest.raises(ValueError, match="2 seeds"):
        stacked[0].seeds.update(torch.zeros(3, G, B, 2 * OBS + ACT + 2))
    with pytest.raises(ValueError, match="1 seeds"):
        stacked[0].seeds.update(torch.zeros(2, G, B, 2 * OBS + ACT + 2), [0])
    ref = make_learner([TrainConfig(algo="td3", hidden_sizes=HIDDEN, impl="torchrl").resolved()], OBS, ACT)
    assert isinstance(ref, SeedLoop) and not ref.in_stack(0)  # the TorchRL path: seed by seed


def test_the_elementwise_steps_of_a_seed_do_not_depend_on_how_many_share_its_tensor() -> None:
    """Fused Adam and the soft update's lerp finish a tensor's last numel % vector-width elements
    with scalar code that rounds differently; flat parameters are padded (flat.PAD_FLOATS) so that
    every element takes the vector path, whatever K. Seed 1's part of a K = 3 tensor then steps
    bit for bit as the same values alone; without the padding it does not (checked with
    PAD_FLOATS = 1: 12,351 floats leave 63 for the scalar code alone, none in the stack)."""
    from training.algorithms.flat import FlatAdam, padded_zeros

    n = 12_351  # 63 past a multiple of 64
    gen = torch.Generator().manual_seed(0)
    lanes = [torch.randn(n, generator=gen) for _ in range(3)]
    grads = [[torch.randn(n, generator=gen) * 10.0 ** -float(torch.randint(1, 6, (), generator=gen))
              for _ in range(3)] for _ in range(20)]

    def run(ks: list[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        p, g = padded_zeros(len(ks) * n), padded_zeros(len(ks) * n)
        target = padded_zeros(len(ks) * n)
        for j, k in enumerate(ks):
            p[j * n : (j + 1) * n] = lanes[k]
        opt = FlatAdam(p, g, 1e-3, numel=len(ks) * n)
        for step in grads:
            for j, k in enumerate(ks):
                g[j * n : (j + 1) * n] = step[k]
            opt.step()
            target.lerp_(p, 0.005)
        j = ks.index(1)
        return p[j * n : (j + 1) * n], opt.exp_avg_sq[j * n : (j + 1) * n], target[j * n : (j + 1) * n]

    for alone, in_stack in zip(run([1]), run([0, 1, 2])):
        assert torch.equal(alone, in_stack)
