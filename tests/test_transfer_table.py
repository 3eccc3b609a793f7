"""benchmarks/transfer_table.py: which tests it runs, and the table it makes from the files there are."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _script():
    spec = importlib.util.spec_from_file_location("transfer_table", REPO / "benchmarks" / "transfer_table.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


def _run(root: Path, name: str, seed: int, final: tuple[int, int], paper: tuple[int, int]) -> Path:
    """A finished run's files: `final` and `paper` are (successes, scored episodes) of its own tests."""
    run = root / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": {"seed": seed}}))
    (run / "policy.pt").write_bytes(b"")
    (run / "summary.json").write_text(json.dumps({
        "final_success_rate": final[0] / final[1],
        "final_test": {"successes": final[0], "episodes": final[1], "fault_episodes": 0},
        "paper_test": {"success": paper[0] / paper[1], "window_successes": paper[0], "window_episodes": paper[1]}}))
    return run


def test_the_table_reads_each_cell_from_its_own_files(tmp_path: Path) -> None:
    tt = _script()
    runs = [_run(tmp_path / "runs", f"td3-90-seed{s}", s, (20, 20), (90, 100)) for s in (10, 11)]
    out = tmp_path / "table"
    rows = {"nominal": (None, runs), "calibrated:worn": ("worn", runs[:1])}
    rigs = {"worn": tmp_path / "worn.toml", "flexible": tmp_path / "flexible.toml"}
    # the rig tests there are: nominal on worn, both seeds, the final test; seed 10 on flexible, the paper's
    for r, (k, n) in zip(runs, ((10, 20), (5, 20))):
        path = tt.Job("nominal", "worn", r, "final").result(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"success_rate": k / n, "successes": k, "episodes": n, "fault_episodes": 0}))
    path = tt.Job("nominal", "flexible", runs[0], "paper").result(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"success": 0.25, "window_successes": 25, "window_episodes": 100}))
    assert tt.Job("calibrated:worn", "worn", runs[0], "final").folder(out) == out / "calibrated-worn" / "worn" / runs[0].name / "final"

    table = tt.report(rows, rigs, out)
    nominal = table["nominal"]
    assert nominal["final"]["own twin"]["rates"] == [1.0, 1.0]
    assert nominal["final"]["worn"]["rates"] == [0.5, 0.25] and nominal["final"]["worn"]["mean"] == pytest.approx(0.375)
    lo, hi = nominal["final"]["worn"]["interval"]
    assert lo < 0.375 < hi
    assert nominal["final"]["flexible"] == {"seeds": 0}  # not run
    assert nominal["paper"]["flexible"]["rates"] == [0.25] and nominal["paper"]["own twin"]["rates"] == [0.9, 0.9]
    assert set(table["calibrated:worn"]["final"]) == {"own twin", "worn"}  # a row of one rig has no other column
    md = tt.markdown(table, rigs)
    assert "| nominal | 1.00" in md and "not run" in md and "0.38" in md
