"""Variants of one run setting side by side, one row per variant ("mode"): the control and sensing
modes (TD3, task 90, the lab's task), or the lab's learners against today's (`--profile lab`).

Reads run folders (`train.csv`, `eval.csv`, `final_test.csv` of each seed) and writes
`comparison.md` and `comparison.json` beside each other in --out:
- final-test success per seed, its mean and IQM with a 95 % bootstrap interval (where every seed
  has finished its final test);
- steps to the first successful training episode (random exploration counts: luck is in it), to
  the first successful evaluation episode, and to the first point where 5 of the last 10
  evaluations succeeded ("learnt");
- the evaluations' success rate over the last 10 evaluations at a common horizon (the fewest steps
  any run of the table has done), so that unfinished runs compare at equal training;
- the env's speed (env_speed.json of benchmarks/control_sensing_speed.py), where given.

    .venv/bin/python benchmarks/variants_report.py --out docs/results/control-sensing \\
        --mode position=docs/results/lab-task/runs --mode velocity=runs/control-sensing/velocity ...
    .venv/bin/python benchmarks/variants_report.py --out docs/results/lab-task/lab-profile --seeds 10,11 \\
        --mode today=docs/results/lab-task/runs --mode lab-profile=runs/lab-profile
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from training.reports.stats import cell_interval, format_interval, iqm  # noqa: E402

DEFAULT_SEEDS = (10, 11, 12)
LEARNT_WINDOW, LEARNT_SUCCESSES = 10, 5


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _first(rows: list[dict[str, str]], test: Any) -> int | None:
    for i, r in enumerate(rows):
        if test(i, r):
            return int(r["total_steps"])
    return None


def _steps_done(train: list[dict[str, str]]) -> int:
    return int(train[-1]["total_steps"]) if train else 0


def seed_figures(run: Path, horizon: int | None) -> dict[str, Any]:
    train, evals, final = _rows(run / "train.csv"), _rows(run / "eval.csv"), _rows(run / "final_test.csv")
    wins = [int(r["success"]) for r in evals]
    learnt = _first(evals, lambda i, r: i + 1 >= LEARNT_WINDOW
                    and sum(wins[i + 1 - LEARNT_WINDOW: i + 1]) >= LEARNT_SUCCESSES)
    out = {
        "steps": _steps_done(train),
        "first_train_success": _first(train, lambda i, r: r["success"] == "1"),
        "first_eval_success": _first(evals, lambda i, r: r["success"] == "1"),
        "learnt": learnt,
        "final_test": float(np.mean([int(r["success"]) for r in final])) if final else None,
    }
    if horizon is not None:
        upto = [int(r["success"]) for r in evals if int(r["total_steps"]) <= horizon][-LEARNT_WINDOW:]
        out["eval_success_at_horizon"] = float(np.mean(upto)) if upto else None
    return out


def build_report(modes: dict[str, Path], seeds: tuple[int, ...] = DEFAULT_SEEDS, cell: str = "td3-90",
                 speed: dict[str, Any] | None = None) -> tuple[list[str], dict[str, Any]]:
    """The Markdown lines and the JSON table of the modes' runs `FOLDER/<cell>-seed<S>` (a
    FileNotFoundError naming any that is missing). The env-speed columns appear where `speed` is given."""
    runs = {name: {s: Path(folder) / f"{cell}-seed{s}" for s in seeds} for name, folder in modes.items()}
    missing = [str(p) for seeds_ in runs.values() for p in seeds_.values() if not (p / "train.csv").is_file()]
    if missing:
        raise FileNotFoundError(f"no training run (train.csv) in {', '.join(missing)}: pass --mode NAME=FOLDER with "
                                f"a folder holding {cell}-seed<S> for each of --seeds {','.join(map(str, seeds))}")
    horizon = min(_steps_done(_rows(p / "train.csv")) for seeds_ in runs.values() for p in seeds_.values())
    speed = speed or {}
    speed_head, speed_rule = (" env steps/s (twin) | s per step |", "---|---|") if speed else ("", "")
    table: dict[str, Any] = {}
    lines = [f"Common horizon: {horizon:,} steps (the fewest any run has done). Seeds {', '.join(map(str, seeds))}.", "",
             "| mode | steps done | final test (mean, IQM, 95 % interval) | eval success, last 10 at the horizon "
             f"| first train success | first eval success | learnt (5 of 10 evals) |{speed_head}",
             f"|---|---|---|---|---|---|---|{speed_rule}"]
    for name, by_seed in runs.items():
        figs = {s: seed_figures(p, horizon) for s, p in by_seed.items()}
        finals = [f["final_test"] for f in figs.values()]
        final_txt = "running"
        if all(v is not None for v in finals):
            ci = cell_interval(finals)
            final_txt = f"{np.mean(finals):.2f}, IQM {iqm(finals):.2f}, {format_interval(ci)} ({' / '.join(f'{v:.2f}' for v in finals)})"
        at_h = [f["eval_success_at_horizon"] for f in figs.values() if f.get("eval_success_at_horizon") is not None]

        def per_seed(key: str) -> str:
            return " / ".join("-" if f[key] is None else f"{f[key]:,}" for f in figs.values())

        sp = speed.get(name, {})
        steps = " / ".join(f"{f['steps']:,}" for f in figs.values())
        at_h_txt = f"{np.mean(at_h):.2f}" if at_h else "-"
        speed_cells = f" {sp.get('env_steps_per_s', '-')} | {sp.get('simulated_s_per_step', '-')} |" if speed else ""
        lines.append(f"| {name} | {steps} | {final_txt} | {at_h_txt} | {per_seed('first_train_success')} | "
                     f"{per_seed('first_eval_success')} | {per_seed('learnt')} |{speed_cells}")
        table[name] = {"folder": str(modes[name]), "seeds": figs, "env_speed": sp}
    lines += ["", f"Per-seed figures are seed {' / '.join(map(str, seeds))}. `-`: not reached in the steps done."
              + (" The env's speed is on the twin (benchmarks/control_sensing_speed.py); s per step is the simulated "
                 "time a step covers, the wall time it would take on the rig." if speed else "")]
    return lines, {"horizon_steps": horizon, "modes": table}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mode", action="append", required=True, metavar="NAME=FOLDER",
                        help="a mode and the folder of its <cell>-seed<S> runs (repeat)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)), help="comma-separated seeds")
    parser.add_argument("--cell", default="td3-90", help="the runs' folder name before -seed<S> (algo-task)")
    parser.add_argument("--env-speed", type=Path, default=None, help="env_speed.json (default: OUT/env_speed.json)")
    args = parser.parse_args()
    if any("=" not in m for m in args.mode):
        parser.error("--mode takes NAME=FOLDER, e.g. --mode today=docs/results/lab-task/runs")
    try:
        seeds = tuple(int(s) for s in args.seeds.split(","))
    except ValueError:
        parser.error(f"--seeds takes whole numbers separated by commas, not {args.seeds!r}")
    modes = {name: Path(folder) for name, folder in (m.split("=", 1) for m in args.mode)}
    speed_path = args.env_speed or args.out / "env_speed.json"
    speed = json.loads(speed_path.read_text())["modes"] if speed_path.is_file() else {}
    try:
        lines, table = build_report(modes, seeds, args.cell, speed)
    except FileNotFoundError as exc:
        parser.error(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "comparison.md").write_text("\n".join(lines) + "\n")
    (args.out / "comparison.json").write_text(json.dumps(table, indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
