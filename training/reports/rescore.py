"""Rescore finished runs' test episodes under another task definition (twin.task_def).

A test's per-step log (`<test>_steps.csv`: the valve after the reset and after each step, the goal)
lets every episode be replayed under another definition's reward and success test, exactly as the
env would have scored the same readings (the valve read again at a step's start is the previous
step's reading: the same value in the twin, where nothing moves between steps):
- the episode succeeds under the other definition at its first step that definition calls a
  success (a looser one may end it earlier), and its return is the sum up to there;
- an episode that ended because the run's own definition called it a success, and that the other
  one does not, would have gone on: its outcome is unknown ("cut short") and it is left out.
Runs from before the per-step log (only `final_error_deg` per episode) give a lower bound: an
episode counts only if its last reading is within the other definition's success tolerance (it may
have come closer earlier), without the rounding a definition may apply.

Rescoring replays the readings the test recorded: the joints moved under the step rule of the
definition the test ran under (its time-out and stall test), which no rescoring can change; only
the reward and the success test are the other definition's. A test's episodes are checked against
the count its record says were tested (summary.json for the final test, `<test>.json` for an
`evaluate` file), so a torn or missing row is an error, not a smaller test; the definition a test
ran under is its record's too (`evaluate --task-def` tests under another than the run's).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from training.config import TrainConfig
from training.io import read_csv
from twin.task_def import TaskDefinition, get_task_def


@dataclass
class Rescored:
    run: str
    test: str
    task_def_run: str  # the definition the test ran under (its record's; the run's own for final_test)
    task_def: str  # the one rescored to
    exact: bool  # from per-step readings (True) or from the final error only (a lower bound)
    episodes: int  # test episodes without a fault
    successes_run: int
    successes: int
    cut_short: int  # ended by the run's success test, not one under the other: outcome unknown
    mean_return: float | None  # over the rescored episodes (exact only)

    @property
    def success_rate(self) -> float | None:
        n = self.episodes - self.cut_short
        return self.successes / n if n > 0 else None

    def as_dict(self) -> dict[str, Any]:
        return {**self.__dict__, "success_rate": self.success_rate,
                "success_rate_run": self.successes_run / self.episodes if self.episodes else None}


def _run_task_def(run_dir: Path) -> str:
    path = run_dir / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir} is not a training run (no config.json)")
    return TrainConfig.read(path).task_def


def recorded_test(run_dir: Path, test: str) -> tuple[Path, dict[str, Any]]:
    """(file, record) of a run's test `test`: summary.json's "final_test" for the final test, else
    the `<test>.json` that `gripper-twin evaluate` wrote beside `<test>.csv`. A ValueError naming
    the file when there is none: a test without its record may have stopped part-way."""
    path = run_dir / ("summary.json" if test == "final_test" else f"{test}.json")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path} does not exist: the test {test!r} has no record of the episodes it ran (the run "
                         "or the evaluation stopped before it finished); rerun it (gripper-twin evaluate)") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}): the test's record is damaged") from None
    record = doc.get("final_test") if test == "final_test" else doc
    if not isinstance(record, dict) or not isinstance(record.get("episodes"), int):
        raise ValueError(f"{path} records no test episodes for {test!r}")
    return path, record


def replay_episode(valve_deg: list[float], goal_deg: float, definition: TaskDefinition) -> tuple[bool, int, float]:
    """(success, steps, return) of one episode's readings (reset reading first) under `definition`."""
    total = 0.0
    for t in range(1, len(valve_deg)):
        r, success = definition.step_reward(valve_deg[t - 1], valve_deg[t], goal_deg)
        total += r
        if success:
            return True, t, total
    return False, len(valve_deg) - 1, total


def rescore(run_dir: Path, task_def: str, test: str = "final_test") -> Rescored:
    """Rescore one run's test `test` (final_test, or an evaluate-... file) under `task_def`."""
    run_dir = Path(run_dir)
    definition, run_def = get_task_def(task_def), _run_task_def(run_dir)
    episodes_path, steps_path = run_dir / f"{test}.csv", run_dir / f"{test}_steps.csv"
    if not episodes_path.is_file():
        raise FileNotFoundError(f"{episodes_path} does not exist: the run has no test {test!r} (train it to the "
                                "end, or run gripper-twin evaluate)")
    record_path, record = recorded_test(run_dir, test)
    own = get_task_def(str(record.get("task_def") or run_def))  # an evaluate file records the one it ran under
    rows = read_csv(episodes_path)  # a torn last row is left out here: the count below catches it
    if len(rows) != record["episodes"]:
        raise ValueError(f"{episodes_path} holds {len(rows)} test episode(s), but {record_path.name} says "
                         f"{record['episodes']} were tested: a row is torn or missing (the file is damaged or "
                         "from another test); rerun the test (gripper-twin evaluate)")
    episodes = [r for r in rows if r["fault"] == "0"]
    successes_run = sum(r["success"] == "1" for r in episodes)
    if not steps_path.is_file():  # older runs: the final error only
        hits = sum(float(r["final_error_deg"]) <= definition.success_tolerance_deg if definition.success_inclusive
                   else float(r["final_error_deg"]) < definition.success_tolerance_deg for r in episodes)
        return Rescored(run_dir.name, test, own.name, definition.name, False, len(episodes), successes_run, hits,
                        0, None)
    by_episode: dict[str, list[dict[str, str]]] = {}
    for row in read_csv(steps_path):
        by_episode.setdefault(row["test_episode"], []).append(row)
    successes = cut_short = 0
    returns = []
    for ep in episodes:
        rows = by_episode.get(ep["test_episode"], [])
        if len(rows) != int(ep["length"]) + 1:
            raise ValueError(f"{steps_path}: test episode {ep['test_episode']} has {len(rows)} readings for "
                             f"{ep['length']} steps: the file is damaged or from another test")
        valve, goal = [float(r["valve_deg"]) for r in rows], float(rows[0]["goal_deg"])
        success, _, ret = replay_episode(valve, goal, definition)
        if not success and ep["success"] == "1":
            cut_short += 1  # the run's definition ended it; this one would have gone on
            continue
        successes += success
        returns.append(ret)
    mean = sum(returns) / len(returns) if returns else None
    return Rescored(run_dir.name, test, own.name, definition.name, True, len(episodes), successes_run, successes,
                    cut_short, mean)
