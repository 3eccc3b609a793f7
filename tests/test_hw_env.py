"""The TorchRL environment on `--backend real` over the virtual rig: episodes, fault flags, faults.csv."""

import numpy as np
import torch

import twin
from hardware.fault_log import read_fault_log
from hardware.operator import NoOperator
from hardware.virtual.rig import VirtualRig

FAST = dict(reboot_interval_s=0.01, boot_grace_s=0.01, boot_timeout_s=1.0, operator=NoOperator())


def test_env_episodes_on_the_virtual_rig_end_and_flag_on_a_fault(tmp_path):
    with VirtualRig(faults="overload=5@5") as rig:
        env = twin.make_env("90", backend="real", seed=10, port=rig.port, fault_log=tmp_path / "faults.csv",
                            max_episode_steps=5, task_def="strict", **FAST)  # strict: blocked steps end in ~50 ms
        try:
            rng = np.random.default_rng(0)
            flags = []
            for _ in range(2):
                td = env.reset()
                assert td["observation"].shape == (19,) and not bool(td["fault"])
                for _ in range(5):
                    td["action"] = torch.as_tensor(rng.uniform(-1, 1, 9), dtype=torch.float32)
                    td = env.step(td)["next"]
                    flags.append(bool(td["fault"]))
                    if bool(td["done"]):
                        assert bool(td["truncated"]) or bool(td["terminated"])
                        break
        finally:
            env.close()
    # goal writes: 1, 2 = home of episode 1 (lift, swing), 3..5 its steps: step 3 faults and ends it.
    assert flags[:3] == [False, False, True]
    assert not any(flags[3:])  # episode 2 runs clean after the recovery
    log_rows = read_fault_log(tmp_path / "faults.csv")
    assert log_rows[0]["kind"] == "overload" and log_rows[0]["servo_id"] == "5"
    summaries = [r for r in log_rows if r["action"] == "episode-summary"]
    faults = [r for r in log_rows if r["action"] != "episode-summary"]
    assert faults[-1]["action"] == "recovered"
    # one summary row per episode (the second is written by close()), with the episode's counts
    assert [(r["attempt"], r["outcome"]) for r in summaries] == [("1", "faulted"), ("2", "ok")]
    assert "faults: 1; recoveries: 1" in summaries[0]["detail"] and "faults: 0" in summaries[1]["detail"]
