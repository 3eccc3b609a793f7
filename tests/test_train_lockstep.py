"""K seeds in lockstep (`train --seeds`, training.run.lockstep) in the MuJoCo twin.

What "a seed in a group trains as it does alone" means, and what is checked of it on whole runs:
- **exact** wherever the same kernels run on the same data: the random exploration steps (the
  lane's env, seeded from its own seed, and its own action draws), every draw of the lane's
  generators (the replay indices and the policy's noise: their counts depend only on the schedule,
  never on a float), the step and episode counters, and the best-policy record's step;
- **to a stated tolerance** once learning starts: a stack of K seeds updates through batched
  kernels whose rounding differs from one seed's in the last bits (tests/test_train_stacked.py
  bounds one update), a policy's action then differs in its last bits, and a servo goal that
  rounds the other way sends the physics elsewhere. Over this file's horizon (240 steps, 180 of
  them learning), the final networks stay within NETWORK_RTOL relative L2 of the lone run's
  (seeds that are not the same are ~1 apart, checked below). Since the flat parameters are padded
  (training.algorithms.fused.PAD_FLOATS: no element of an Adam or soft-update step takes the
  scalar tail) a TD3 or SAC seed's batched matrix products are the only K-dependent kernels left,
  and on an AMD EPYC (AVX2) the group's seed equals the lone run bit for bit; before the padding it
  was 2 % apart there. Whether a CPU's batched kernels give each matrix the same bits for any batch
  count is not guaranteed, so the episodes themselves are not compared bit for bit here.
The physics of a lane is the lone run's env (the same code in the worker process, seeded per
episode from the lane's own seed).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from training.cli import main
from training.config import TrainConfig
from training.io import read_csv
from training.run import checkpoint as ckpt
from training.run.lockstep import run_seeds, train
from training.run.loop import RunHooks, Trainer

pytestmark = pytest.mark.heavy  # whole training runs (make test-all)


def lane_cfg(seed: int, **kw) -> TrainConfig:
    base = dict(algo="td3", total_steps=240, exploration_steps=60, eval_every_episodes=2,
                checkpoint_every_episodes=2, final_test_steps=50, paper_test_steps=50, hidden_sizes=(64, 64), seed=seed)
    base.update(kw)
    return TrainConfig(**base)


def rows_without_wall(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_csv(path)]


NETWORK_RTOL = 0.10  # the learning phase's bound (module docstring); unrelated seeds differ by ~1


def _rel(x: torch.Tensor, y: torch.Tensor) -> float:
    return float((x - y).norm() / x.norm())


def _same_run(a: Path, b: Path, exploration_steps: int = 60) -> None:
    pa, _ = ckpt.load(a, {})
    pb, _ = ckpt.load(b, {})
    # exact: the random steps' transitions, every generator's draws, the counters
    ra, rb = pa["buffer"]["rows"], pb["buffer"]["rows"]
    assert ra.shape == rb.shape
    assert torch.equal(ra[:exploration_steps], rb[:exploration_steps])
    assert torch.equal(pa["buffer"]["generator"], pb["buffer"]["generator"])  # the same replay indices
    assert torch.equal(pa["agent"]["generator"], pb["agent"]["generator"])  # the same noise draws
    wall = {"wall_s"}
    assert {k: v for k, v in pa["counters"].items() if k not in wall} == \
        {k: v for k, v in pb["counters"].items() if k not in wall}
    assert pa["agent"]["n_updates"] == pb["agent"]["n_updates"]
    # the episodes that ended within the random steps, row for row
    random_phase = [r for r in rows_without_wall(a / "train.csv") if int(r["total_steps"]) <= exploration_steps]
    assert random_phase and random_phase == rows_without_wall(b / "train.csv")[: len(random_phase)]
    for name in ("eval.csv", "final_test.csv"):  # both logged their evaluations and final test
        assert len(read_csv(a / name)) == len(read_csv(b / name)) > 0, name
    # to the stated tolerance: the learning phase (module docstring)
    for key in ("actor", "critic", "actor_target", "critic_target"):
        if pa["agent"][key] is None:  # SAC has no target actor
            assert pb["agent"][key] is None
            continue
        assert _rel(pa["agent"][key], pb["agent"][key]) < NETWORK_RTOL, key
    ba, bb = pa["best_policy"], pb["best_policy"]
    assert _rel(ba["policy"], bb["policy"]) < NETWORK_RTOL


DECAYING_NOISE = {"exploration_noise_decay": 0.99, "exploration_noise_min": 0.02}  # the floor from step ~160


@pytest.mark.parametrize("algo, extra", [("td3", {}), ("sac", {}), ("td3", DECAYING_NOISE)],
                         ids=["td3", "sac", "td3-decaying-noise"])
def test_a_seed_in_a_group_trains_as_it_does_alone(tmp_path: Path, algo: str, extra: dict) -> None:
    alone = tmp_path / "alone"
    assert train(Trainer(lane_cfg(11, algo=algo, **extra), alone, progress=False)) == 0
    group = [Trainer(lane_cfg(s, algo=algo, **extra), tmp_path / f"seed{s}", progress=False) for s in (10, 11, 12)]
    assert run_seeds(group, progress=False) == 0
    _same_run(alone, tmp_path / "seed11")
    s10 = json.loads((tmp_path / "seed10" / "summary.json").read_text())
    assert s10["total_steps"] == 240 and s10["gradient_updates"] == 7 * 180 and s10["seed"] == 10
    assert s10["this_session"]["steps_beside_updates"] > 0  # the group's envs stepped beside its updates
    assert s10["this_session"]["updates_stacked"] == 7 * 180  # every update in the stack of three
    assert json.loads((alone / "summary.json").read_text())["this_session"]["updates_stacked"] == 0
    # different seeds did different things, and the tolerance tells them apart
    assert rows_without_wall(tmp_path / "seed10" / "train.csv") != rows_without_wall(tmp_path / "seed11" / "train.csv")
    other = ckpt.load(tmp_path / "seed10", {})[0]["agent"]["actor"]
    assert _rel(ckpt.load(alone, {})[0]["agent"]["actor"], other) > 5 * NETWORK_RTOL
    if extra:  # each lane of the stack acted with its own step's noise, which reached its floor
        assert all(tr.agent.exploration_std == 0.02 for tr in group)
        constant = tmp_path / "constant"
        assert train(Trainer(lane_cfg(11, algo=algo), constant, progress=False)) == 0
        acted = [ckpt.load(run, {})[0]["buffer"]["rows"][:, 19:28] for run in (constant, alone)]
        assert torch.equal(acted[0][:60], acted[1][:60])  # the random steps: the same
        noise_gap = (acted[0][60:] - acted[1][60:]).abs().mean()  # the learning steps: other noise
        assert noise_gap > 0.01


def test_a_torchrl_seed_in_a_group_trains_as_it_does_alone(tmp_path: Path) -> None:
    """The TorchRL path (the lab profile's) updates each seed of a group on its own, with the lone
    run's kernels and shapes, and on its own state of torch's global generator (TorchRLAgent): so
    its seed is the lone run's. When the seeds shared the generator it was 4 % apart here."""
    alone = tmp_path / "alone"
    assert train(Trainer(lane_cfg(11, impl="torchrl"), alone, progress=False)) == 0
    group = [Trainer(lane_cfg(s, impl="torchrl"), tmp_path / f"seed{s}", progress=False) for s in (10, 11)]
    assert run_seeds(group, progress=False) == 0
    pa, pb = (ckpt.load(run, {})[0] for run in (alone, tmp_path / "seed11"))
    assert torch.equal(pa["agent"]["loss_rng_state"], pb["agent"]["loss_rng_state"])  # as many draws
    assert torch.equal(pa["buffer"]["generator"], pb["buffer"]["generator"])
    flat_a, flat_b = (torch.cat([v.reshape(-1) for v in p["agent"]["loss"].values()]) for p in (pa, pb))
    assert _rel(flat_a, flat_b) < 1e-6
    assert rows_without_wall(alone / "train.csv") == rows_without_wall(tmp_path / "seed11" / "train.csv")


class Killed(BaseException):
    """Stands in for SIGKILL: nothing in the loop catches it."""


def test_a_killed_group_resumes_to_the_uninterrupted_outputs(tmp_path: Path) -> None:
    seeds = (10, 11)
    ref = [Trainer(lane_cfg(s), tmp_path / "ref" / f"seed{s}", progress=False) for s in seeds]
    assert run_seeds(ref, progress=False) == 0
    evaluations = [0]

    def dies_at_its_second_evaluation(tr: Trainer) -> None:
        """Seed 11 dies in its evaluation after episode 4, before that episode's checkpoint: seed 10,
        a step of the tick ahead, has checkpointed episode 4, seed 11 only episode 2."""
        evaluations[0] += 1
        if evaluations[0] == 2:
            raise Killed

    victims = [Trainer(lane_cfg(10), tmp_path / "run" / "seed10", progress=False),
               Trainer(lane_cfg(11), tmp_path / "run" / "seed11", progress=False,
                       hooks=RunHooks(evaluating=dies_at_its_second_evaluation))]
    with pytest.raises(Killed):
        run_seeds(victims, progress=False)
    at_kill = [ckpt.load(tmp_path / "run" / f"seed{s}", {})[0]["counters"] for s in seeds]
    assert min(c["episodes"] for c in at_kill) >= 2  # a real resume of both seeds, not a fresh start
    # their checkpoints end episodes of other lengths: the seeds resume at different steps ...
    assert at_kill[0]["total_steps"] != at_kill[1]["total_steps"]
    resumed = [Trainer(lane_cfg(s), tmp_path / "run" / f"seed{s}", resume=True, progress=False) for s in seeds]
    assert run_seeds(resumed, progress=False) == 0
    for s in seeds:
        _same_run(tmp_path / "ref" / f"seed{s}", tmp_path / "run" / f"seed{s}")
        # ... and the one behind caught up, so that they updated as one stack again
        session = json.loads((tmp_path / "run" / f"seed{s}" / "summary.json").read_text())["this_session"]
        assert session["updates_stacked"] > 0


def test_train_seeds_on_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    args = ["train", "--seeds", "3,4", "--steps", "120", "--run-dir", str(tmp_path), "--no-progress",
            "--config", str(_small_config(tmp_path))]
    assert main(args) == 0
    out = capsys.readouterr().out
    for s in (3, 4):
        run = tmp_path / f"td3-90-seed{s}"
        assert (run / "summary.json").is_file() and f"seed {s}: final test" in out
        assert json.loads((run / "config.json").read_text())["config"]["seed"] == s
    assert main(args + ["--resume"]) == 0  # finished: nothing to do, no error
    assert main(args) == 2  # an existing run needs --resume
    assert "--resume" in capsys.readouterr().err
    for bad, says in ((["--seeds", "3,3"], "each seed once"), (["--seeds", "3,x"], "comma-separated"),
                      (["--seeds", "3,4", "--seed", "5"], "not allowed with")):
        with pytest.raises(SystemExit) as exit_:
            main(["train", *bad, "--run-dir", str(tmp_path)])
        assert exit_.value.code == 2 and says in capsys.readouterr().err
    assert main(["train", "--seeds", "3,4", "--backend", "real", "--port", "/dev/null", "--run-dir",
                 str(tmp_path / "real")]) == 2
    assert "one rig" in capsys.readouterr().err


def _small_config(tmp_path: Path) -> Path:
    path = tmp_path / "small.toml"
    path.write_text("exploration_steps = 40\nfinal_test_steps = 50\npaper_test_steps = 50\nhidden_sizes = [32, 32]\n"
                    "eval_every_episodes = 2\ncheckpoint_every_episodes = 2\n")
    return path


def test_the_grid_runs_seed_groups_in_lockstep(tmp_path: Path) -> None:
    from training.grid.local import run_grid
    from training.grid.spec import GridSpec

    spec = GridSpec.parse("td3", "90", "10,11,12", steps=100, config=_small_config(tmp_path), seeds_per_job=2)
    todo = spec.runs()
    assert spec.jobs_of(todo) == [("td3", "90", (10, 11)), ("td3", "90", (12,))]
    assert spec.jobs_of(todo[1:]) == [("td3", "90", (11, 12))]  # only what is unfinished is grouped
    assert run_grid(spec, tmp_path / "g", jobs=1) == 0
    for s in (10, 11, 12):
        summary = json.loads((tmp_path / "g" / f"td3-90-seed{s}" / "summary.json").read_text())
        assert summary["total_steps"] == 100 and summary["seed"] == s
    assert [(r["test"], r["n_seeds"]) for r in read_csv(tmp_path / "g" / "success_table.csv")] == \
        [("paper", "3"), ("final", "3")]
    assert run_grid(spec, tmp_path / "g", jobs=1) == 0  # all finished: nothing is started
    with pytest.raises(ValueError, match="seeds-per-job"):
        GridSpec.parse("td3", "90", "10", seeds_per_job=0)
