"""`--profile lab`: the paper's lab's learners (UoA-CARES/gripper_gym b379990 scripts/networks/,
cares_reinforcement_learning 4e7fdcd algorithm/policy/), trained by TorchRL's losses.

The references here are the lab's `train_policy` formulas written out on the agent's own modules:
TorchRL's losses on the BatchNorm networks must give the same losses and gradients."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from training.algorithms.agents import make_agent
from training.algorithms.networks import LAB_LOG_STD_MAX, LAB_LOG_STD_MIN, ClampedExpScale, linears
from training.algorithms.torchrl_agents import TorchRLAgent
from training.config import PROFILES, TrainConfig, profile_values
from training.io import read_csv
from training.run.curves import run_label
from training.run.lockstep import train
from training.run.loop import Trainer

OBS, ACT, B = 12, 9, 32
SMALL = [48, 40]  # widths the tests can afford; the profile's own are 1024x1024


def lab_agent(algo: str, seed: int = 0, **kw) -> TorchRLAgent:
    cfg = TrainConfig.from_dict({"algo": algo, "profile": "lab", "hidden_sizes": SMALL, **kw}).resolved()
    torch.manual_seed(seed)
    agent = make_agent(cfg, OBS, ACT)
    assert isinstance(agent, TorchRLAgent)
    return agent


def batch(seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    rows = torch.randn(B, 2 * OBS + ACT + 2, generator=g)
    rows[:, OBS:OBS + ACT] = rows[:, OBS:OBS + ACT].tanh()
    rows[:, -1] = (torch.rand(B, generator=g) < 0.2).float()
    return TorchRLAgent.batch_td(rows, OBS, ACT)


def run(module, params, *inputs: torch.Tensor) -> torch.Tensor:
    """A TensorDictModule's network on plain tensors, with `params` in place (its mode unchanged)."""
    with params.to_module(module):
        return module.module(*inputs)


def critic_params(agent: TorchRLAgent, k: int, target: bool = False):
    return agent._critic_params(target)[k]


def grads_of(loss: torch.Tensor, params) -> list[torch.Tensor]:
    leaves = [p for p in params.values(True, True) if p.requires_grad]
    return list(torch.autograd.grad(loss, leaves, allow_unused=True))


def assert_close_lists(a: list, b: list) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)


# --- the profile --------------------------------------------------------------------------------
def test_the_lab_profile_sets_the_labs_values_beneath_explicit_ones() -> None:
    td3 = TrainConfig.from_dict({"algo": "td3", "profile": "lab"}).resolved()
    assert (td3.hidden_sizes, td3.network, td3.impl) == ((1024, 1024), "lab-bn", "torchrl")
    assert (td3.weight_init, td3.td3_actor_loss) == ("orthogonal", "min")
    ddpg = TrainConfig.from_dict({"algo": "ddpg", "profile": "lab"}).resolved()
    assert ddpg.exploration_noise == 0.0 and ddpg.weight_init == "torch"
    sac = TrainConfig.from_dict({"algo": "sac", "profile": "lab"}).resolved()
    assert (sac.alpha_init, sac.alpha_lr, sac.sac_scale_mapping, sac.sac_update) == (0.01, 1e-3, "clamp_exp", "critic-first")
    mine = TrainConfig.from_dict({"algo": "td3", "profile": "lab", "hidden_sizes": [64, 64]}).resolved()
    assert mine.hidden_sizes == (64, 64) and mine.network == "lab-bn"
    standard = TrainConfig.from_dict({"algo": "td3"}).resolved()
    assert (standard.profile, standard.network, standard.td3_actor_loss, standard.impl) == ("standard", "mlp", "q1", "fused")
    assert set(PROFILES) == {"standard", "lab"} and profile_values("standard", "sac") == {}


@pytest.mark.parametrize("values, message", [
    ({"profile": "lab2"}, "unknown profile 'lab2'"),
    ({"network": "lab-bn"}, "impl = \"torchrl\""),
    ({"algo": "sac", "td3_actor_loss": "min", "impl": "torchrl"}, "td3_actor_loss is TD3's"),
    ({"network": "resnet", "impl": "torchrl"}, "network must be one of mlp, lab-bn, got 'resnet'"),
    ({"impl": "jax"}, "impl must be one of fused, torchrl, got 'jax'"),
    ({"critic_loss": "huber"}, "critic_loss must be one of l2, smooth_l1, got 'huber'"),
])
def test_bad_learner_settings_name_the_problem(values: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainConfig.from_dict(values).resolved()


def test_config_json_records_the_profile_and_every_value(tmp_path: Path) -> None:
    cfg = TrainConfig.from_dict({"algo": "sac", "profile": "lab"}).resolved()
    cfg.write(tmp_path / "config.json")
    doc = json.loads((tmp_path / "config.json").read_text())["config"]
    assert doc["profile"] == "lab" and doc["network"] == "lab-bn" and doc["alpha_init"] == 0.01
    assert TrainConfig.read(tmp_path / "config.json").resolved() == cfg


def test_a_curves_label_names_a_profile_or_task_definition_that_is_not_the_default(tmp_path: Path) -> None:
    """`gripper-twin compare` draws the lab profile beside today's learners: their legends must differ."""
    labels = {}
    for name, values in {"today": {}, "lab": {"profile": "lab"}, "strict": {"task_def": "strict"}}.items():
        TrainConfig.from_dict({"algo": "td3", "seed": 10, **values}).resolved().write(tmp_path / f"{name}.json")
        labels[name] = run_label(json.loads((tmp_path / f"{name}.json").read_text())["config"])
    assert labels["today"] == "sim TD3 90 s10"
    assert labels["lab"] == "sim TD3 90 s10 profile lab"
    assert labels["strict"] == "sim TD3 90 s10 task-def strict"
    # control, observations and the contact reward are a run's identity too (issue 45, item 11)
    TrainConfig.from_dict({"algo": "td3", "seed": 10, "control": "velocity", "observe": ["touch", "load"],
                           "reward_contact": 30.0}).resolved().write(tmp_path / "sensing.json")
    sensing = run_label(json.loads((tmp_path / "sensing.json").read_text())["config"])
    assert sensing == "sim TD3 90 s10 control velocity 0.5 s observe load+touch reward-contact 30"
    # a config.json from before task definitions names its reward rule instead
    assert run_label({"backend": "sim", "algo": "sac", "task": "30-330", "seed": 11, "reward_rule": "paper",
                      "eps_deg": 5.0}) == "sim SAC 30-330 s11 task-def strict"


# --- the networks -------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["td3", "ddpg", "sac"])
def test_the_lab_networks_have_the_labs_layers(algo: str) -> None:
    agent = lab_agent(algo)
    actor = agent.actor.module[0].module if algo == "sac" else agent.actor.module
    kinds = [type(m) for m in actor]
    tail = ClampedExpScale if algo == "sac" else nn.Tanh
    assert kinds == [nn.Linear, nn.ReLU, nn.BatchNorm1d, nn.Linear, nn.ReLU, nn.BatchNorm1d, nn.Linear, tail]
    assert all(m.track_running_stats for m in actor if isinstance(m, nn.BatchNorm1d))
    critic = agent.critics[0].module.net
    assert [type(m) for m in critic] == [nn.Linear, nn.ReLU, nn.BatchNorm1d, nn.Linear, nn.ReLU, nn.Linear]


def _linears_of(module, params) -> list[tuple[torch.Tensor, torch.Tensor]]:
    with params.to_module(module):
        return [(m.weight.detach().clone(), m.bias.detach().clone()) for m in linears(module)]


def test_lab_td3_weights_are_orthogonal_with_zero_biases_and_the_others_are_torchs() -> None:
    td3 = lab_agent("td3")
    layers = _linears_of(td3.actor, td3.loss.actor_network_params) + \
        _linears_of(td3.critics[0], critic_params(td3, 1))
    assert len(layers) == 6
    for w, b in layers:
        small = w if w.shape[0] <= w.shape[1] else w.t()
        torch.testing.assert_close(small @ small.t(), torch.eye(small.shape[0]), atol=1e-5, rtol=0)
        assert torch.count_nonzero(b) == 0
    ddpg = lab_agent("ddpg")
    (w, b), *_ = _linears_of(ddpg.actor, ddpg.loss.actor_network_params)
    bound = 1 / OBS**0.5  # nn.Linear's own: uniform(-1/sqrt(fan_in), 1/sqrt(fan_in))
    assert w.abs().max() <= bound and torch.count_nonzero(b) > 0


def test_the_sac_head_clamps_log_std_as_the_lab_does() -> None:
    raw = torch.tensor([[0.3, -0.2, 0.1, -40.0, 7.0, -1.0]])
    loc, scale = ClampedExpScale()(raw)
    torch.testing.assert_close(loc, raw[:, :3])
    torch.testing.assert_close(scale, torch.tensor([[LAB_LOG_STD_MIN, LAB_LOG_STD_MAX, -1.0]]).exp())


# --- the losses, against the lab's formulas -------------------------------------------------------
def test_lab_td3_losses_and_gradients_equal_the_labs() -> None:
    agent = lab_agent("td3", policy_noise=0.0)  # the target's noise off: the reference needs no draw
    td = batch()
    s, a, r = td["observation"], td["action"], td["next", "reward"]
    s2, done = td["next", "observation"], td["next", "terminated"].float()
    with torch.no_grad():  # targets in train mode, as the lab's deepcopies
        a2 = run(agent.actor, agent._actor_params(True), s2)
        qt = torch.minimum(*(run(agent.critics[0], critic_params(agent, k, True), s2, a2) for k in (0, 1)))
        y = r + agent.cfg.gamma * (1 - done) * qt
    q = [run(agent.critics[0], critic_params(agent, k), s, a) for k in (0, 1)]
    lab_critic = F.mse_loss(q[0], y) + F.mse_loss(q[1], y)
    ours, _ = agent.loss.value_loss(td)
    torch.testing.assert_close(ours, lab_critic, rtol=1e-5, atol=1e-6)
    params = agent.loss.qvalue_network_params
    assert_close_lists(grads_of(ours, params), grads_of(lab_critic, params))

    pi = run(agent.actor, agent.loss.actor_network_params, s)
    q_pi = [run(agent.critics[0], critic_params(agent, k).detach(), s, pi) for k in (0, 1)]
    lab_actor = -torch.minimum(*q_pi).mean()
    ours_actor, _ = agent.loss.actor_loss(td)
    torch.testing.assert_close(ours_actor, lab_actor, rtol=1e-5, atol=1e-6)
    actor_params = agent.loss.actor_network_params
    assert_close_lists(grads_of(ours_actor, actor_params), grads_of(lab_actor, actor_params))
    assert abs(float(lab_actor.detach()) - float(-q_pi[0].mean().detach())) > 1e-4  # the min is not Q1: this test can tell


def test_lab_ddpg_losses_and_gradients_equal_the_labs() -> None:
    agent = lab_agent("ddpg")
    td = batch(2)
    s, a, r = td["observation"], td["action"], td["next", "reward"]
    s2, done = td["next", "observation"], td["next", "terminated"].float()
    crit, crit_t = agent._critic_params(False)[0], agent._critic_params(True)[0]
    with torch.no_grad():
        y = r + agent.cfg.gamma * (1 - done) * run(agent.critics[0], crit_t, s2,
                                                   run(agent.actor, agent._actor_params(True), s2))
    lab_critic = F.mse_loss(run(agent.critics[0], crit, s, a), y)
    ours, _ = agent.loss.loss_value(td)
    torch.testing.assert_close(ours, lab_critic, rtol=1e-5, atol=1e-6)
    assert_close_lists(grads_of(ours, crit), grads_of(lab_critic, crit))
    lab_actor = -run(agent.critics[0], crit.detach(), s, run(agent.actor, agent.loss.actor_network_params, s)).mean()
    ours_actor, _ = agent.loss.loss_actor(td)
    torch.testing.assert_close(ours_actor, lab_actor, rtol=1e-5, atol=1e-6)


def _lab_sample(agent: TorchRLAgent, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The lab's Actor.sample: tanh(Normal(mean, std).rsample()) and its log-prob. The lab writes the
    tanh correction `torch.log((1 - y_t.pow(2)) + epsilon)` with epsilon 1e-6; here it is exact (log(1 -
    tanh(x)^2) = 2 (log 2 - x - softplus(-2x))), as TorchRL's: the one difference between the two
    updates, and a large one only where |tanh(x)| is within ~1e-3 of 1 (docs/sources.md)."""
    loc, scale = run(agent.actor.module[0], agent.loss.actor_network_params["module", "0"], s)
    x = loc + scale * torch.randn_like(loc)
    log_jacobian = 2 * (torch.log(torch.tensor(2.0)) - x - F.softplus(-2 * x))
    log_prob = (torch.distributions.Normal(loc, scale).log_prob(x) - log_jacobian).sum(-1, keepdim=True)
    return torch.tanh(x), log_prob


def test_lab_sac_losses_equal_the_labs_with_the_same_draws() -> None:
    agent = lab_agent("sac")
    td = batch(3)
    s, a, r = td["observation"], td["action"], td["next", "reward"]
    s2, done = td["next", "observation"], td["next", "terminated"].float()
    alpha = float(agent.loss.log_alpha.detach().exp())
    assert abs(alpha - 0.01) < 1e-7
    torch.manual_seed(7)
    ours, _ = agent.loss.qvalue_v2_loss(td)
    torch.manual_seed(7)
    with torch.no_grad():
        a2, logp2 = _lab_sample(agent, s2)
        qt = torch.minimum(*(run(agent.critics[0], critic_params(agent, k, True), s2, a2) for k in (0, 1)))
        y = r + agent.cfg.gamma * (1 - done) * (qt - alpha * logp2)
    lab = sum(F.mse_loss(run(agent.critics[0], critic_params(agent, k), s, a), y) for k in (0, 1))
    torch.testing.assert_close(ours, lab, rtol=1e-5, atol=1e-6)
    torch.manual_seed(8)
    ours_actor, meta = agent.loss.actor_loss(td)
    torch.manual_seed(8)
    pi, logp = _lab_sample(agent, s)
    q_pi = torch.minimum(*(run(agent.critics[0], critic_params(agent, k).detach(), s, pi) for k in (0, 1)))
    torch.testing.assert_close(ours_actor, (alpha * logp - q_pi).mean(), rtol=1e-5, atol=1e-6)
    lab_alpha = -(agent.loss.log_alpha * (logp + agent.cfg.target_entropy).detach()).mean()
    torch.testing.assert_close(agent.loss.alpha_loss(meta["log_prob"]).mean(), lab_alpha, rtol=1e-5, atol=1e-6)


def test_lab_sac_takes_the_actors_loss_against_the_stepped_critics() -> None:
    """critic-first: one update equals critic step, then actor loss and step on the new critics."""
    joint, first = lab_agent("sac", sac_update="joint"), lab_agent("sac")
    assert joint.cfg.sac_update == "joint" and first.cfg.sac_update == "critic-first"
    td = batch(4)
    torch.manual_seed(9)
    joint.update_one(td)
    torch.manual_seed(9)
    first.update_one(td)
    critic_j, critic_f = (ag.loss.qvalue_network_params.flatten_keys() for ag in (joint, first))
    for key in critic_j.keys():  # the critics take the same first step
        torch.testing.assert_close(critic_j[key], critic_f[key])
    actor_j, actor_f = (ag.loss.actor_network_params.flatten_keys()["module.0.module.0.weight"] for ag in (joint, first))
    assert not torch.allclose(actor_j, actor_f, atol=0, rtol=0)  # the actor's step saw other critics


# --- BatchNorm's modes --------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_the_actor_acts_on_running_statistics_and_trains_on_batch_statistics(algo: str) -> None:
    agent = lab_agent(algo)
    key = "module.0.module.2.running_mean" if algo == "sac" else "module.2.running_mean"
    before = agent.loss.actor_network_params.flatten_keys()[key].clone()
    rows = torch.randn(4, B, 2 * OBS + ACT + 2)
    agent.update(rows)
    stats = agent.loss.actor_network_params.flatten_keys()[key]
    assert not torch.equal(stats, before)  # the actor's training forward passes update them
    obs = torch.randn(5, OBS)
    module = agent.actor.module[0] if algo == "sac" else agent.actor
    agent.actor.eval()
    with torch.no_grad():
        out = run(module, agent.loss.actor_network_params["module", "0"] if algo == "sac"
                  else agent.loss.actor_network_params, obs)
    agent.actor.train()
    expected = torch.tanh(out[0]) if algo == "sac" else out
    torch.testing.assert_close(agent.policy(obs), expected)
    torch.testing.assert_close(agent.policy(obs[:1]), expected[:1])  # one state: running statistics
    assert agent.actor.training  # acting leaves the actor in train mode for the next update


@pytest.mark.parametrize("algo", ["td3", "ddpg", "sac"])
def test_the_critic_check_values_states_as_the_critic_sees_them_and_changes_nothing(algo: str) -> None:
    agent = lab_agent(algo)
    agent.update(torch.randn(4, B, 2 * OBS + ACT + 2))  # the actor's running statistics leave their initial values
    before = [{k: v.clone() for k, v in p.flatten_keys().items()}
              for p in (agent.loss.actor_network_params, critic_params(agent, 0))]
    obs = torch.randn(6, OBS)
    q = agent.q_of_policy(obs)
    with torch.no_grad():  # Q1 on the acting policy's actions, BatchNorm over these 6 states
        expected = run(agent.critics[0], critic_params(agent, 0), obs, agent.policy(obs))[:, 0]
    torch.testing.assert_close(q, expected)
    assert not torch.allclose(agent.q_of_policy(obs[:3]), q[:3])  # the batch's statistics, not running ones
    for p, was in zip((agent.loss.actor_network_params, critic_params(agent, 0)), before):
        for k, v in p.flatten_keys().items():
            assert torch.equal(v, was[k]), k
    assert agent.actor.training  # the next update's forward passes use batch statistics again
    with pytest.raises(ValueError, match="at least 2 states"):
        agent.q_of_policy(obs[:1])


def test_lab_ddpg_explores_without_noise() -> None:
    agent = lab_agent("ddpg")
    obs = torch.randn(OBS)
    assert torch.equal(agent.act(obs, explore=True), agent.policy(obs.reshape(1, -1))[0])


# --- training -----------------------------------------------------------------------------------
def test_the_lab_profile_trains_and_resumes(tmp_path: Path) -> None:
    cfg = TrainConfig.from_dict(dict(algo="td3", profile="lab", hidden_sizes=[32, 32], total_steps=160,
                                     exploration_steps=60, max_episode_steps=20, eval_every_episodes=3,
                                     checkpoint_every_episodes=2, final_test_steps=20, paper_test_steps=20, batch_size=16))
    run_dir = tmp_path / "lab"
    assert train(Trainer(cfg, run_dir, progress=False)) == 0
    rows = read_csv(run_dir / "train.csv")
    assert int(rows[-1]["total_steps"]) == 160
    saved = json.loads((run_dir / "config.json").read_text())["config"]
    assert saved["profile"] == "lab" and saved["network"] == "lab-bn" and saved["td3_actor_loss"] == "min"
    longer = TrainConfig.from_dict({**saved, "total_steps": 200})
    assert train(Trainer(longer, run_dir, resume=True, progress=False)) == 0
    assert int(read_csv(run_dir / "train.csv")[-1]["total_steps"]) == 200
    critic = json.loads((run_dir / "summary.json").read_text())["critic"]
    assert critic["states"] > 0 and critic["q_min"] <= critic["q_mean"] <= critic["q_max"]
