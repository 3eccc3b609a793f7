"""A virtual rig in a process of its own (`gripper-twin virtual-rig ...`), as a lab's rig is to the trainer.

    with RigProcess.start(["--rig", "docs/results/sim-to-real/rigs/worn.toml"], log_path=out / "rig.log") as rig:
        subprocess.run(["gripper-twin", "evaluate", run, "--backend", "real", "--port", rig.port])
    print(rig.log_text())  # the faults it injected, its episode summaries

The benchmarks and the end-to-end tests that drive the real backend start their rigs through this
one helper. The rig's stderr goes to a file, never to a pipe: hours of its log lines would fill a
pipe that nobody reads, and the rig would block on its next line. It is stopped with SIGTERM, so
that it reports every fault it injected (`fault KIND on servo ID at goal write K`) and its counts
before it exits.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

_PACKAGE_ROOT = Path(__file__).resolve().parents[2]
START_TIMEOUT_S = 120.0  # importing mujoco and building the twin's model before the rig prints its port


class RigProcessError(RuntimeError):
    """The virtual rig did not start (its log says why)."""


class RigProcess:
    """A running `virtual-rig` process: its device path (`port`) and its log (`log_path`)."""

    def __init__(self, proc: subprocess.Popen, log_path: Path, own_log: bool) -> None:
        self.proc, self.log_path, self.port = proc, log_path, ""
        self._own_log = own_log  # a temporary log, removed by stop() once read
        self._log = ""
        self._stdout = b""  # read from the pipe, not yet returned as lines

    @classmethod
    def start(cls, args: Sequence[str] = (), log_path: Path | None = None,
              start_timeout_s: float = START_TIMEOUT_S) -> "RigProcess":
        """`virtual-rig ARGS` (e.g. `--rig FILE --realtime --faults SPEC`), from this checkout's code, its
        stderr into `log_path` (default: a temporary file); returns once it has printed its port."""
        own_log = log_path is None
        if own_log:
            fd, name = tempfile.mkstemp(prefix="virtual-rig-", suffix=".log")
            os.close(fd)
            log_path = Path(name)
        env = dict(os.environ)  # the rig runs this checkout's code, whatever the caller's folder
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_PACKAGE_ROOT), env.get("PYTHONPATH", "")) if p)
        with open(log_path, "w") as err:
            proc = subprocess.Popen([sys.executable, "-m", "hardware.commands", "virtual-rig", *args],
                                    stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL, bufsize=0,
                                    env=env, cwd=_PACKAGE_ROOT)
        rig = cls(proc, Path(log_path), own_log)
        rig.port = rig.read_line(start_timeout_s)
        if not rig.port.startswith("/dev/"):
            proc.kill()
            proc.wait()
            proc.stdout.close()
            tail = Path(log_path).read_text()[-2000:]
            if own_log:
                Path(log_path).unlink(missing_ok=True)
            raise RigProcessError(f"the virtual rig ({' '.join(args)}) printed no device path: {tail}")
        return rig

    def read_line(self, timeout_s: float = START_TIMEOUT_S) -> str:
        """The rig's next line on stdout (its port first, then `touch-port N`, `camera-port N`), or ""
        if none came in `timeout_s` or the rig exited. Read from the pipe's fd, not a buffered file:
        a buffered readline may take two lines into its buffer, where select() no longer sees them."""
        deadline = time.monotonic() + timeout_s
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._stdout:
            ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
            chunk = os.read(fd, 4096) if ready else b""
            if not chunk:  # the time is up, or the rig closed its stdout (it exited)
                return ""
            self._stdout += chunk
        line, self._stdout = self._stdout.split(b"\n", 1)
        return line.decode().strip()

    def kill(self) -> None:
        """SIGKILL: the cable pulled mid-episode (the pty and its device vanish, nothing is reported)."""
        self.proc.kill()
        self.proc.wait()

    def log_text(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else self._log

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM (the rig reports what it injected and exits; its pty goes, as a pulled cable's
        device does); its exit code. A temporary log is read into `log_text()` and removed."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._log = self.log_path.read_text() if self.log_path.exists() else ""
        if self._own_log:
            self.log_path.unlink(missing_ok=True)
        return int(self.proc.returncode)

    def __enter__(self) -> "RigProcess":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


__all__ = ["RigProcess", "RigProcessError"]
