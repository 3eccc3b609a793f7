"""The transfer table: trained policies, tested on their own twin and on stand-in rigs, under both tests.

Rows are groups of runs (one per seed) trained one way: on the nominal twin, on a twin calibrated
from a recording of one rig, randomised, ... (`--row NAME=RUN,RUN,...` for a row tested on every
rig, `--row NAME:RIG=RUN,...` for one tested on rig RIG only: a twin calibrated from that rig).
Columns: the run's own twin (the two tests every run wrote at its end, from its summary.json) and
each stand-in rig (`--rig NAME=FILE`, docs/results/sim-to-real/rigs/), on which each run is tested
through the real backend: `gripper-twin virtual-rig --rig FILE` and `gripper-twin evaluate RUN
--backend real --port P`, once with this project's final test (20 deterministic episodes of the
last policy) and once with the paper's (`--protocol paper`: the best policy acting as the lab's
code acted, 1000 steps, success over the last <= 100 episodes). A cell is the mean over its seeds
with a 95 % interval over seeds and episodes (training.reports.stats.seed_episode_interval).

Each run is copied into OUT/<row>/<rig>/<run>/<test>/ and tested there (the committed run is not written
to); a test whose result file is there already is not run again, so the command resumes. Tests run
`--parallel` at a time, each on a virtual rig of its own. `--realtime` runs the rig's clock as
the rig's (slow: a blocked step of the lab's task lasts its 5 s); the default clock advances the
physics 0.1 s per position poll.

    .venv/bin/python benchmarks/transfer_table.py --out docs/results/sim-to-real/transfer \\
        --rig worn=docs/results/sim-to-real/rigs/worn.toml --rig flexible=docs/results/sim-to-real/rigs/flexible.toml \\
        --row nominal=RUN10,RUN11,RUN12 [--row calibrated:worn=...] [--parallel 3] [--realtime] [--report-only]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hardware.virtual.process import RigProcess  # noqa: E402
from training.reports.grid import SeedScore, cell_interval, seed_score  # noqa: E402
from training.reports.stats import format_interval  # noqa: E402

RUN_FILES = ("config.json", "policy.pt", "summary.json")
TESTS = {"final": ("--protocol", "deterministic"), "paper": ("--protocol", "paper")}
OWN = "own twin"


@dataclass(frozen=True)
class Job:
    row: str
    rig: str
    run: Path
    test: str

    def folder(self, out: Path) -> Path:
        """A copy of the run per test: `evaluate` locks the run folder it writes, so two tests of
        one run at once each need their own."""
        return out / self.row.replace(":", "-") / self.rig / self.run.name / self.test

    def result(self, out: Path) -> Path:
        stem = "evaluate-real" + ("-paper" if self.test == "paper" else "")
        return self.folder(out) / f"{stem}.json"


def _named(spec: str, what: str) -> tuple[str, str]:
    name, sep, value = spec.partition("=")
    if not sep or not name or not value:
        raise SystemExit(f"transfer_table: {what} {spec!r}: give NAME=VALUE")
    return name, value


def run_job(job: Job, rig_file: Path, out: Path, realtime: bool) -> dict:
    """One test of one run on one stand-in rig, through the real backend; its result file's contents."""
    folder = job.folder(out)
    folder.mkdir(parents=True, exist_ok=True)
    for name in RUN_FILES:
        if not (folder / name).exists():
            shutil.copy2(job.run / name, folder / name)
    t0 = time.monotonic()
    with RigProcess.start(["--rig", str(rig_file), *(["--realtime"] if realtime else [])]) as rig:
        test = subprocess.run([sys.executable, "-m", "training.cli", "evaluate", str(folder), "--backend", "real",
                               "--port", rig.port, *TESTS[job.test]], cwd=REPO, capture_output=True, text=True)
    if test.returncode != 0:
        raise RuntimeError(f"evaluate {folder} ({job.test}) exited {test.returncode}: {test.stderr[-2000:]}")
    result = json.loads(job.result(out).read_text())
    print(f"{job.row:>16s} {job.rig:>10s} {job.run.name:>16s} {job.test:5s}: "
          f"{result.get('success_rate', result.get('success'))} in {time.monotonic() - t0:.0f} s", flush=True)
    return result


def _score(result: dict, seed: int, test: str) -> SeedScore | None:
    summary = {"paper_test": result} if test == "paper" else {"final_success_rate": result.get("success_rate"),
                                                               "final_test": result}
    return seed_score(summary, seed, test)


def _cell(scores: list[SeedScore]) -> dict:
    if not scores:
        return {"seeds": 0}
    ci, counted = cell_interval(scores)
    return {"seeds": len(scores), "mean": sum(s.rate for s in scores) / len(scores), "interval": ci,
            "counted": counted, "rates": [s.rate for s in scores]}


def report(rows: dict[str, tuple[str | None, list[Path]]], rigs: dict[str, Path], out: Path) -> dict:
    """Every cell from the files there are: the runs' summaries (own twin) and the rig tests' results."""
    table: dict[str, dict[str, dict[str, dict]]] = {}
    for row, (only, runs) in rows.items():
        table[row] = {}
        for test in TESTS:
            cells: dict[str, dict] = {}
            own = [seed_score(json.loads((r / "summary.json").read_text()), _seed(r), test) for r in runs]
            cells[OWN] = _cell([s for s in own if s is not None])
            for rig in rigs:
                if only is not None and rig != only:
                    continue
                scores = []
                for r in runs:
                    path = Job(row, rig, r, test).result(out)
                    if path.exists():
                        s = _score(json.loads(path.read_text()), _seed(r), test)
                        if s is not None:
                            scores.append(s)
                cells[rig] = _cell(scores)
            table[row][test] = cells
    return table


def _seed(run: Path) -> int:
    return int(json.loads((run / "config.json").read_text())["config"]["seed"])


def markdown(table: dict, rigs: dict[str, Path]) -> str:
    lines = []
    for test, title in (("final", "This project's final test (20 deterministic episodes, last policy)"),
                        ("paper", "The paper's test (best policy acting as the lab's code did, 1000 steps)")):
        lines += [f"### {title}", "", "| trained on | " + " | ".join([OWN, *rigs]) + " |",
                  "|---|" + "---|" * (len(rigs) + 1)]
        for row, tests in table.items():
            cells = []
            for col in (OWN, *rigs):
                c = tests[test].get(col)
                if c is None:
                    cells.append("")
                elif not c["seeds"]:
                    cells.append("not run")
                else:
                    cells.append(f"{c['mean']:.2f} {format_interval(c['interval'])} ({c['seeds']} seed{'s' * (c['seeds'] != 1)})")
            lines.append(f"| {row} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--rig", action="append", default=[], help="NAME=FILE, a stand-in rig (repeat)")
    ap.add_argument("--row", action="append", default=[], help="NAME=RUN,RUN,... or NAME:RIG=RUN,... (repeat)")
    ap.add_argument("--tests", default="final,paper", help="final, paper or both (default)")
    ap.add_argument("--parallel", type=int, default=1, help="tests at a time, each on its own virtual rig")
    ap.add_argument("--realtime", action="store_true", help="the rig's clock as the rig's (virtual-rig --realtime)")
    ap.add_argument("--report-only", action="store_true", help="only the table, from the files there are")
    args = ap.parse_args()
    rigs = {name: Path(f).resolve() for name, f in (_named(s, "--rig") for s in args.rig)}
    rows: dict[str, tuple[str | None, list[Path]]] = {}
    for spec in args.row:
        head, value = _named(spec, "--row")
        name, _, only = head.partition(":")
        if only and only not in rigs:
            raise SystemExit(f"transfer_table: --row {spec!r} names rig {only!r}; rigs given: {', '.join(rigs)}")
        runs = [Path(r).resolve() for r in value.split(",")]
        missing = [str(r) for r in runs if not all((r / f).exists() for f in RUN_FILES)]
        if missing:
            raise SystemExit(f"transfer_table: not a finished run with {', '.join(RUN_FILES)}: {', '.join(missing)}")
        rows[head] = (only or None, runs)
    tests = [t for t in args.tests.split(",") if t]
    bad = [t for t in tests if t not in TESTS]
    if bad:
        raise SystemExit(f"transfer_table: --tests {', '.join(bad)}: valid are {', '.join(TESTS)}")
    out = args.out.resolve()
    if not args.report_only:
        jobs = [Job(row, rig, run, test) for row, (only, runs) in rows.items() for rig in rigs
                if only is None or rig == only for run in runs for test in tests]
        todo = [j for j in jobs if not j.result(out).exists()]
        print(f"transfer_table: {len(jobs)} tests, {len(jobs) - len(todo)} done, {len(todo)} to run, "
              f"{args.parallel} at a time", flush=True)
        with ThreadPoolExecutor(max_workers=max(1, args.parallel)) as pool:
            failed = [f for f in [pool.submit(run_job, j, rigs[j.rig], out, args.realtime) for j in todo]
                      if f.exception() is not None]
        for f in failed:
            print(f"transfer_table: {f.exception()}", file=sys.stderr)
    table = report(rows, rigs, out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps({"rigs": {k: str(v.relative_to(REPO)) if v.is_relative_to(REPO) else str(v)
                                                          for k, v in rigs.items()},
                                                 "realtime": args.realtime, "table": table}, indent=2) + "\n")
    (out / "table.md").write_text(markdown(table, rigs))
    print(markdown(table, rigs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
