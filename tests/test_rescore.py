"""Rescoring a run's test under another task definition (training/reports/rescore.py)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from training.config import TrainConfig
from training.io import TEST_COLUMNS, TEST_STEP_COLUMNS, CsvLog
from training.reports.rescore import rescore


def _run(tmp: Path, task_def: str, episodes: list[tuple[list[float], float, bool]], steps_file: bool = True) -> Path:
    """A run folder whose final test had these episodes: (valve readings from the reset on, goal, success)."""
    TrainConfig(task_def=task_def).resolved().write(tmp / "config.json")
    (tmp / "summary.json").write_text(json.dumps({"final_test": {"episodes": len(episodes)}}))
    with CsvLog(tmp / "final_test.csv", TEST_COLUMNS) as out:
        for k, (valve, goal, success) in enumerate(episodes):
            err = abs(goal - valve[-1])
            out.append((k, "0", int(success), len(valve) - 1, 0, f"{err:.3f}"))
    if steps_file:
        with CsvLog(tmp / "final_test_steps.csv", TEST_STEP_COLUMNS) as out:
            for k, (valve, goal, _) in enumerate(episodes):
                for t, v in enumerate(valve):
                    out.append((k, t, f"{v:.4f}", f"{goal:.4f}", "" if t == 0 else "0"))
    return tmp


NEAR_THEN_LOST = ([0.0, 50.0, 92.0, 60.0] + [60.0] * 47, 100.0, False)  # 8 deg away at step 2, then lost
STRICT_SUCCESS = ([0.0, 50.0, 97.0], 100.0, True)  # within < 5 at step 2
NEVER_NEAR = ([0.0] + [40.0] * 50, 100.0, False)


def test_a_strict_run_rescored_under_the_labs_definition(tmp_path: Path) -> None:
    run = _run(tmp_path, "strict", [NEAR_THEN_LOST, STRICT_SUCCESS, NEVER_NEAR])
    r = rescore(run, "lab")
    assert r.exact and r.task_def_run == "strict" and r.episodes == 3
    assert (r.successes_run, r.successes, r.cut_short) == (1, 2, 0)
    assert r.success_rate == pytest.approx(2 / 3)
    # the episode 8 deg away at step 2 ends there under the lab's rule: 50/100, then 42/50 + 10
    # (never-near: 0.4, then -1 x 49), strict-success: 0.5, then 47/50 + 10
    assert r.mean_return == pytest.approx(((0.5 + 42 / 50 + 10) + (0.5 + 47 / 50 + 10) + (0.4 - 49)) / 3)


def test_a_lab_success_that_strict_would_not_call_one_is_cut_short(tmp_path: Path) -> None:
    lab_success = ([0.0, 50.0, 92.0], 100.0, True)  # ended by the lab's test at 8 deg
    r = rescore(_run(tmp_path, "lab", [lab_success, NEVER_NEAR]), "strict")
    assert (r.successes, r.cut_short, r.success_rate) == (0, 1, 0.0)


def test_runs_without_the_per_step_log_give_a_lower_bound(tmp_path: Path) -> None:
    ended_near = ([0.0] + [93.0] * 50, 100.0, False)
    r = rescore(_run(tmp_path, "strict", [NEAR_THEN_LOST, ended_near, STRICT_SUCCESS], steps_file=False), "lab")
    assert not r.exact and r.successes == 2 and r.mean_return is None  # near-then-lost is missed: a bound


def test_a_damaged_per_step_log_is_an_error_naming_the_file(tmp_path: Path) -> None:
    run = _run(tmp_path, "strict", [NEAR_THEN_LOST])
    lines = (run / "final_test_steps.csv").read_text().splitlines()
    (run / "final_test_steps.csv").write_text("\n".join(lines[:10]) + "\n")
    with pytest.raises(ValueError, match="final_test_steps.csv: test episode 0 has 9 readings for 50 steps"):
        rescore(run, "lab")
    with pytest.raises(FileNotFoundError, match="no test 'evaluate-sim'"):
        rescore(run, "lab", test="evaluate-sim")


def test_evaluate_under_another_definition_names_it_and_rescores_back(tmp_path: Path) -> None:
    from training.cli import main

    cfg = tmp_path / "small.toml"
    cfg.write_text("total_steps = 12\nexploration_steps = 12\nmax_episode_steps = 6\nfinal_test_steps = 12\npaper_test_steps = 12\n"
                   "hidden_sizes = [8, 8]\noverlap_env = false\n")
    run = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--run-dir", str(run), "--no-progress"]) == 0
    assert main(["evaluate", str(run), "--steps", "12", "--task-def", "strict"]) == 0
    result = json.loads((run / "evaluate-sim-strict.json").read_text())
    assert result["task_def"] == "strict" and result["episodes"] == 2
    assert (run / "evaluate-sim-strict_steps.csv").is_file()
    # the run's own test rescored under its own definition is the test itself
    own = rescore(run, "lab")
    assert own.exact and own.successes == own.successes_run and own.cut_short == 0
    # the strict test is tested under strict, not under the run's lab (issue 45, item 9)
    assert rescore(run, "lab", test="evaluate-sim-strict").task_def_run == "strict"


def _rescore_script():
    spec = importlib.util.spec_from_file_location("rescore_script", Path(__file__).parent.parent / "benchmarks" / "rescore.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_torn_last_row_is_an_error_not_a_smaller_test(tmp_path: Path) -> None:
    """read_csv leaves out a torn last row: 9 of 10 episodes must not be rescored as the test
    (issue 45, item 9: 0.90 became 0.95). summary.json says how many episodes were tested."""
    run = _run(tmp_path, "strict", [STRICT_SUCCESS] * 9 + [NEVER_NEAR])
    text = (run / "final_test.csv").read_text()
    (run / "final_test.csv").write_text(text[: text.rstrip("\n").rfind("\n") + 4])  # the last row torn
    with pytest.raises(ValueError, match="final_test.csv holds 9 test episode.s., but summary.json says 10"):
        rescore(run, "lab")
    (run / "summary.json").unlink()
    with pytest.raises(ValueError, match="summary.json does not exist"):
        rescore(run, "lab")


def test_the_script_on_a_header_only_test_and_a_json_into_a_new_folder(tmp_path: Path, capsys) -> None:
    """issue 45, item 17: a header-only final_test.csv was a TypeError, --json into a missing folder
    an error after the table."""
    script = _rescore_script()
    empty = _run(tmp_path / "empty", "strict", [])  # its record says 0 episodes: a row of n/a
    torn = _run(tmp_path / "torn", "strict", [STRICT_SUCCESS])
    (torn / "final_test.csv").write_text(",".join(TEST_COLUMNS) + "\n")  # summary.json says 1
    out_json = tmp_path / "new" / "folder" / "rows.json"
    assert script.main([str(empty), str(torn), "--task-def", "lab", "--json", str(out_json)]) == 0
    out, err = capsys.readouterr()
    assert "| empty | strict | n/a | n/a |" in out
    assert "torn: " in err and "holds 0 test episode(s), but summary.json says 1" in err
    assert [r["run"] for r in json.loads(out_json.read_text())] == ["empty"]
