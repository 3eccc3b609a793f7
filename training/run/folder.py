"""A run's folder as one object: its files, its lock, the checks before a run writes it, its
checkpoint and its summary.

`RunFolder.open` takes the folder's lock (one writer per run: training.run.run_lock), checks what
the folder holds against what was asked (a new run, `--resume`, `--start-over`) and returns the
checkpoint to resume from; `save_checkpoint` / `write_summary` write the run's record atomically;
`close` lets the lock go. The folder knows nothing of the loop or the learner: what goes into a
checkpoint is training.run.checkpoint's `run_payload`, what goes into summary.json
training.run.summary's `run_summary`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from training.config import TrainConfig, check_resumes
from training.io import atomic_write_text, prepare_output_dir, read_csv
from training.run import checkpoint as ckpt
from training.run.checkpoint import identity_of
from training.run.run_lock import LOCK_NAME, RunLock

log = logging.getLogger(__name__)

# The files of a finished run's result: what an extension sets aside and a fresh start would replace
RESULT_FILES = ("summary.json", "final_test.csv", "final_test_steps.csv", "paper_test.csv", "paper_test_steps.csv",
                "policy.pt")


class RunExistsError(ValueError):
    """The run folder already holds a run and --resume was not given."""


class RunFolder:
    """The folder `root` of one run (one seed): where its files are, and its lock while it is open."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._lock: RunLock | None = None  # held from open() to close()

    # --- the files ----------------------------------------------------------------------------
    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def train_csv(self) -> Path:
        return self.root / "train.csv"

    @property
    def eval_csv(self) -> Path:
        return self.root / "eval.csv"

    @property
    def test_csv(self) -> Path:
        return self.root / "final_test.csv"

    @property
    def paper_test_csv(self) -> Path:
        return self.root / "paper_test.csv"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    @property
    def frames(self) -> Path:
        """A pixel run's camera frames, each once, in the order its image replay wrote them
        (training.algorithms.image_replay.FrameLog): the checkpoint records how many."""
        return self.root / "frames.u8"

    @property
    def curves(self) -> Path:
        return self.root / "learning_curves.png"

    @property
    def faults(self) -> Path:
        return self.root / "faults.csv"

    @property
    def polls(self) -> Path:
        return self.root / "polls"

    def holds_run(self) -> bool:
        """A config.json, a train.csv or a checkpoint: something of a run is here."""
        return self.config.exists() or self.train_csv.exists() or any(self.root.glob("checkpoint*.pt"))

    # --- opening: lock, checks, the checkpoint to resume from --------------------------------
    def open(self, cfg: TrainConfig, resume: bool, start_over: bool) -> dict[str, Any] | None:
        """Lock the folder, then check it and read the checkpoint to resume from (None: the run
        starts from its beginning); the lock is let go again if the checks refuse the run."""
        root = prepare_output_dir(self.root)  # a clear error for a file in the way or no write access
        self._lock = RunLock(root).acquire("resume" if resume else "train")
        try:
            payload = self._check(cfg, resume, start_over)
            if payload is None:  # a run from its beginning: a fault log left by an earlier start is not its own
                self.faults.unlink(missing_ok=True)
            return payload
        except BaseException:
            self.close()
            raise

    def _check(self, cfg: TrainConfig, resume: bool, start_over: bool) -> dict[str, Any] | None:
        root = self.root
        has_run = self.config.exists() or self.train_csv.exists() or (root / ckpt.CHECKPOINT_NAME).exists()
        if has_run and not resume and not start_over:
            raise RunExistsError(
                f"{root} already holds a run; add --resume to continue it, or choose another --run-dir"
            )
        if start_over:  # from the beginning, whatever the folder holds: nothing of it is resumed
            logged = self.logged_results()
            if logged:
                log.warning("--start-over: replacing the run in %s (%s)", root, ", ".join(logged))
            for path in root.glob("checkpoint*.pt"):
                path.unlink()
            (root / f".{ckpt.CHECKPOINT_NAME}.staged").unlink(missing_ok=True)
            return None
        if resume and self.config.exists():
            check_resumes(TrainConfig.read(self.config), cfg, root)
        if not resume:
            return None
        try:
            payload, path = ckpt.load(root, identity_of(cfg))
        except FileNotFoundError:
            logged = self.logged_results()
            if logged:
                raise RunExistsError(
                    f"{root} holds a run's logs ({', '.join(logged)}) but no checkpoint to resume it from: "
                    "--resume cannot continue it, and starting it again would replace them. Keep them and choose "
                    "another --run-dir, or add --start-over to replace them (they are lost)") from None
            log.info("no run in %s yet: starting it", root)
            return None
        done = int(payload["counters"]["total_steps"])
        log.info("resuming from %s (episode %d, %d steps)", path, payload["counters"]["episodes"], done)
        if done > cfg.total_steps:
            raise ValueError(
                f"--steps {cfg.total_steps} is below the {done} steps the run in {root} has done "
                f"already: give --steps {done} or more to extend it, or leave --steps out to finish it"
            )
        return payload

    def logged_results(self) -> list[str]:
        """What the folder holds that starting the run again would replace, in words."""
        found = []
        for path in (self.train_csv, self.eval_csv):
            if path.exists() and (rows := len(read_csv(path))):
                found.append(f"{rows} {path.name} rows")
        found += [name for name in RESULT_FILES if (self.root / name).exists()]
        return found

    # --- the run's result ---------------------------------------------------------------------
    def clear_result(self) -> None:
        """A run from its beginning has no result yet (`open` allowed replacing one)."""
        for name in RESULT_FILES:
            (self.root / name).unlink(missing_ok=True)

    def set_aside_result(self, total_steps: int) -> None:
        """A finished run extended (more --steps): its result belongs to the shorter run, so it is moved
        into `result-at-<steps>/` before training goes on; until the run finishes again it has none
        (reports, rescoring and compare read summary.json as a finished run's)."""
        aside = self.root / f"result-at-{total_steps}"
        moved = []
        for name in RESULT_FILES:
            src = self.root / name
            if src.exists():
                aside.mkdir(exist_ok=True)
                src.replace(aside / name)
                moved.append(name)
        if moved:
            log.info("extending a finished run: its result at %d steps moved to %s/ (%s)",
                     total_steps, aside, ", ".join(moved))

    def save_checkpoint(self, payload: dict[str, Any]) -> Path:
        """The run's checkpoint (training.run.checkpoint.run_payload), atomically, the previous kept."""
        return ckpt.save(self.root, payload)

    def write_summary(self, summary: dict[str, Any]) -> None:
        atomic_write_text(self.summary, json.dumps(summary, indent=2) + "\n")

    def remove_unstarted(self, made_folder: bool) -> None:
        """After a start that failed on the rig (the port would not open, the rig did not answer): a
        folder that holds no run (the env comes before its files) loses what the failed start left,
        its .lock and the faults.csv of the rig's first contact (a later run there, in sim, would keep
        that as its own), and goes if this start made it. A run that was there (a resume) keeps
        everything, its faults.csv included."""
        if self.holds_run():
            return
        for path in (self.faults, self.root / LOCK_NAME):
            path.unlink(missing_ok=True)
        if made_folder:
            try:
                self.root.rmdir()  # only if empty: nothing else is removed
            except OSError:
                pass

    def close(self) -> None:
        """Let the lock go (again: a no-op)."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None


__all__ = ["RunFolder", "RunExistsError", "RESULT_FILES"]
