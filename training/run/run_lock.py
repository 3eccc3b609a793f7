"""One writer per run folder: an exclusive lock taken before anything of the run is written.

An flock on `<run>/.lock`, held for as long as a `train`, a `--resume` or an `evaluate` writes the
folder and released on any exit (the kernel drops it when the process dies, SIGKILL included, so a
killed run never leaves a stale lock). A second writer is refused at once with who holds the folder,
as the rig's serial port refuses a second program (hardware/bus.py).
"""

from __future__ import annotations

import fcntl
import os
import sys
import time
from pathlib import Path

LOCK_NAME = ".lock"


class RunBusyError(ValueError):
    """Another process writes this run folder (a ValueError: the CLI answers it in one line, exit 2)."""


class RunLock:
    """The folder's lock; `release()` (or leaving the `with`) lets it go."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / LOCK_NAME
        self._fd: int | None = None

    def acquire(self, what: str) -> "RunLock":
        """Take the lock for `what` ("train", "resume", "evaluate": recorded in the file, and the
        refusal's advice is that command's: `evaluate` has no --run-dir to choose another)."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 4096).decode("utf-8", "replace").strip() or "a process that is starting"
            os.close(fd)
            then = "then evaluate again" if what == "evaluate" else "or use another --run-dir"
            raise RunBusyError(
                f"{self.path.parent} is being written by {holder}; wait for it to finish (or stop it), {then}"
            ) from None
        os.ftruncate(fd, 0)
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        os.write(fd, f"PID {os.getpid()} ({what}: {' '.join(sys.argv)}) since {stamp}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
