"""Crash-safe files: atomic whole-file writes and CSV logs written one whole, fsynced row at a time."""

from __future__ import annotations

import csv
import errno
import io
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# The columns of a run's logs (training.run.loop writes them; plots, grid and compare read them).
TRAIN_COLUMNS = ("episode", "total_steps", "return", "success", "length", "wall_s", "fault")
# train.csv's two more with --twin-monitor (training/run/twin_monitor.py): the twin's prediction error
TRAIN_MONITOR_COLUMNS = ("twin_joints_rms_step", "twin_valve_rms_deg")
EVAL_COLUMNS = ("episode", "total_steps", "mean_reward", "return", "success", "length", "fault")
TEST_COLUMNS = ("test_episode", "return", "success", "length", "fault", "final_error_deg")
# <test>_steps.csv beside each test's CSV: the valve after the reset (step 0) and after every step
TEST_STEP_COLUMNS = ("test_episode", "step", "valve_deg", "goal_deg", "reward")
# paper_test.csv, the paper's own final test (training/run/paper_test.py): the steps of the budget
# each episode used, whether it reached the goal, and whether it was scored (complete, no fault)
PAPER_TEST_COLUMNS = ("test_episode", "steps", "success", "complete", "fault", "return", "final_error_deg")


NO_SPACE_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


class DiskFullError(ValueError):
    """The disk (or quota) a run writes to is full: one line naming the folder and the fix (a
    ValueError: the command line prints it alone, exit 2). Nothing written before is harmed: a
    whole-file write leaves the old file, a log keeps its complete rows."""


def _disk_full(path: Path, nbytes: int) -> DiskFullError:
    return DiskFullError(
        f"no space left on the device of {Path(path).parent} while writing {Path(path).name} "
        f"({max(nbytes, 1) / 1e6:.2f} MB, and more as the run goes on): free space there, then run the same "
        "command again (a training with --resume: its last checkpoint is intact)"
    )


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def tmp_prefix(path: Path) -> str:
    """The name prefix of `atomic_write_bytes`'s temporary files for `path` (they end in .tmp)."""
    return f".{Path(path).name}."


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then os.replace: all or nothing."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=tmp_prefix(path), suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS:
            raise _disk_full(path, len(data)) from exc
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def prepare_output_dir(path: Path, flag: str = "--run-dir") -> Path:
    """Create `path` if needed and check that files can be written there; ValueError naming the
    flag, the path, what is wrong and the fix (a file in the way, a file above it, no write access)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} is a file, not a folder: choose another {flag} (or move the file away)")
    for parent in path.parents:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"{flag} {path} lies under {parent}, which is a file: choose another {flag}")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{flag} {path} is not writable ({exc.strerror or exc}): choose a folder you can write to") from exc
    return path


class CsvLog:
    """An append-only CSV whose every row is written whole: one write, flush and fsync per row (or
    per batch of rows, `append_rows`).

    `truncate_to(n)` cuts the file back to its header and first n data rows (used on resume, so
    that rows written after the last checkpoint are not counted twice). A torn last line (the
    process died inside a write) is dropped on open.
    """

    @classmethod
    def fresh(cls, path: Path, columns: Sequence[str]) -> "CsvLog":
        """A new log in place of any earlier file at `path` (a test written again)."""
        Path(path).unlink(missing_ok=True)
        return cls(path, columns)

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self.header = self._format(self.columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.path.exists() or self.path.stat().st_size == 0:
            atomic_write_text(self.path, self.header)
        else:
            self._check_header_and_tail()
        self._file = open(self.path, "a", encoding="utf-8", newline="")

    @staticmethod
    def _format(values: Sequence[Any]) -> str:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        return buf.getvalue()

    def _check_header_and_tail(self) -> None:
        text = self.path.read_text(encoding="utf-8")
        if not text.startswith(self.header):
            first = text.splitlines()[0] if text else ""
            raise ValueError(
                f"{self.path} has columns {first!r}, expected {self.header.strip()!r}: "
                "it belongs to another program or version; move it away or pick another --run-dir"
            )
        if not text.endswith("\n"):
            # A torn row from a crash inside a write: drop it (it is re-run after a resume).
            atomic_write_text(self.path, text[: text.rfind("\n") + 1])

    def append(self, row: Sequence[Any]) -> None:
        self.append_rows([row])

    def append_rows(self, rows: Sequence[Sequence[Any]]) -> None:
        """The rows in one write, flush and fsync (a test episode's steps: one sync, not one a step;
        a crash inside it leaves whole rows and a torn last one, which opening drops)."""
        for row in rows:
            if len(row) != len(self.columns):
                raise ValueError(f"{self.path.name}: row has {len(row)} values, expected {len(self.columns)}")
        if not rows:
            return
        line = "".join(self._format(row) for row in rows)
        try:
            self._file.write(line)
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:  # a torn last row is dropped when the log is opened again
            if exc.errno in NO_SPACE_ERRNOS:
                raise _disk_full(self.path, len(line)) from exc
            raise

    def n_rows(self) -> int:
        return len(read_csv(self.path))

    def truncate_to(self, n_rows: int) -> None:
        """Keep the header and the first `n_rows` data rows (atomically)."""
        lines = self.path.read_text(encoding="utf-8").splitlines(keepends=True)
        have = len(lines) - 1
        if have < n_rows:
            raise ValueError(
                f"{self.path} has {have} rows but the checkpoint expects at least {n_rows}: "
                "the log and the checkpoint do not belong together"
            )
        self._file.close()
        atomic_write_text(self.path, "".join(lines[: n_rows + 1]))
        self._file = open(self.path, "a", encoding="utf-8", newline="")

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> "CsvLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_csv(path: Path) -> list[dict[str, str]]:
    """All complete rows of a CSV log as dicts (a torn last line is ignored)."""
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(io.StringIO(text)))
