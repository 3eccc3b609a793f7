"""The environment in a worker process, so that its steps run beside the gradient updates.

The training loop's step is act -> env step -> store -> G updates, and the next action needs both
the new observation and the updated policy. The G updates of a step read only rows drawn from the
replay buffer; when none of them is the row this step will write (checked per step by the loop),
they do not depend on the step at all and can run while it is simulated. In one process the two
would fight over the GIL (the servo poll loop and the update's dispatch are both Python), so the
env lives in a process of its own and the updates keep the main one.

`EnvProcess` is the lanes' vector env in that process (training.run.vector_env.VectorEnv: `reset`,
`step_async(actions[K, A])`, `step_wait`; `lane(k)` for an episode's env). Everything it returns
is what the same env returns in-process (the physics is deterministic and the child is built from
the same config), which tests/test_train_smoke.py checks run against run. Only backends whose steps
cannot fault run here (`Backend.steps_may_fault`); the real rig stays in the main process, where
its operator prompts and its serial port are.
"""

from __future__ import annotations

import logging
import os
import pickle
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from training.run.vector_env import LaneView, check_step

log = logging.getLogger(__name__)

_PACKAGE_ROOT = Path(__file__).resolve().parent.parent
START_TIMEOUT_S = 120.0  # importing torch, torchrl and mujoco and building the model in the child


class EnvWorkerError(RuntimeError):
    """The env worker process died or stopped answering."""


class _Channel:
    """Pickled messages over a socket. Plain pickle: multiprocessing's Connection.send would use
    torch's ForkingPickler reductions, which share tensor storage through a resource sharer that
    only a multiprocessing-spawned peer can reach."""

    def __init__(self, fd: int) -> None:
        self._conn = Connection(fd)

    def send(self, obj: Any) -> None:
        self._conn.send_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))

    def recv(self) -> Any:
        return pickle.loads(self._conn.recv_bytes())

    def poll(self, timeout_s: float) -> bool:
        return self._conn.poll(timeout_s)

    def close(self) -> None:
        self._conn.close()


def _as_arrays(td: TensorDictBase) -> dict[str, Any]:
    return {k: v.numpy() for k, v in td.items()}


def _from_arrays(arrays: dict[str, Any]) -> TensorDictBase:
    return TensorDict({k: torch.from_numpy(v) for k, v in arrays.items()}, batch_size=())


def serve(fd: int) -> None:
    """The child (`python -c "...serve(FD)"`): build the envs from the settings that arrive first on
    the connection `fd` (one per lane: a seed of a lockstep group, or the one run), then answer
    commands until told to stop or the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it closes us
    torch.set_num_threads(1)
    from training.run.env_factory import make_run_env

    conn = _Channel(fd)
    envs: list[Any] = []
    try:
        for env_settings, seed, backend_options in conn.recv():
            # the run's env section (twin.env_config.EnvConfig), its seed and backend options: the env
            # needs none of the learner's settings (and a learner a lab brings need not be importable here)
            envs.append(make_run_env(env_settings, seed, backend_options))
        env = envs[0]
        conn.send(("ok", {"observation_spec": env.observation_spec, "action_spec": env.action_spec,
                          "steps_may_fault": bool(getattr(env, "steps_may_fault", True))}))
    except (EOFError, OSError):
        return
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", exc))
        return
    states: list[TensorDictBase | None] = [None] * len(envs)

    def step(lane: int, action: Any) -> tuple[dict[str, Any], float]:
        state = states[lane]
        if state is None:
            raise RuntimeError(f"step before reset (lane {lane})")
        t0 = time.perf_counter()
        state["action"] = torch.from_numpy(action)
        states[lane] = state = envs[lane].step(state)["next"]
        return _as_arrays(state), time.perf_counter() - t0

    while True:
        try:
            command, arg = conn.recv()
        except (EOFError, OSError):  # the parent is gone (killed or closed)
            break
        try:
            if command == "reset":
                lane, seed = arg
                envs[lane].set_seed(seed)
                states[lane] = envs[lane].reset()
                reply: Any = _as_arrays(states[lane])
            elif command == "step":
                reply = [step(lane, action) for lane, action in arg]  # the lanes one after the other
            elif command == "close":
                break
            else:
                raise ValueError(f"unknown env worker command {command!r}")
            conn.send(("ok", reply))
        except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
            try:
                conn.send(("error", exc))
            except Exception:  # noqa: BLE001 - an exception that does not pickle
                conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))
    try:
        for env in envs:
            env.close()
    finally:
        conn.close()
        # Nothing is left to flush but the log streams; skipping the interpreter's teardown of
        # torch saves the parent ~1 s of waiting at the end of every run.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


class EnvProcess:
    """The envs of one or more configs (one per lane, each built from its env section by
    `training.run.env_factory.make_run_env`, as `default_env_factory` builds it) in one spawned
    process: the subprocess implementation of training.run.vector_env.VectorEnv. `step_async` sends
    the lanes' actions in one message and returns; the worker steps the lanes one after the other
    while the caller runs its updates; `step_wait` collects their next states.
    """

    background = True

    def __init__(self, cfg: Any) -> None:
        cfgs = list(cfg) if isinstance(cfg, (list, tuple)) else [cfg]
        # A fresh interpreter, not multiprocessing's spawn: spawn re-runs the parent's main script,
        # which breaks any script that builds a Trainer without an `if __name__ == "__main__"` guard.
        # The parent's end of the socket pair is not inherited, so the child sees EOF when the
        # parent dies, whatever kills it, and exits.
        parent_sock, child_sock = socket.socketpair()
        code = f"from training.run.env_worker import serve; serve({child_sock.fileno()})"
        env = dict(os.environ)  # the child imports this package from where the parent did
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_PACKAGE_ROOT), env.get("PYTHONPATH", "")) if p)
        try:
            self._proc = subprocess.Popen([sys.executable, "-c", code], pass_fds=(child_sock.fileno(),),
                                          stdin=subprocess.DEVNULL, env=env)
        finally:
            child_sock.close()
        self._conn = _Channel(parent_sock.detach())
        self._in_flight = False
        self.n_lanes = len(cfgs)
        self.step_s = self.wait_s = 0.0
        try:
            self._send([(c.env, c.seed, dict(c.backend_options)) for c in cfgs])
            info = self._reply(START_TIMEOUT_S * max(1, len(cfgs)) ** 0.5)
        except BaseException:
            self._proc.kill()
            self._proc.wait()
            self._conn.close()
            raise
        self.observation_spec = info["observation_spec"]
        self.action_spec = info["action_spec"]
        self.steps_may_fault: bool = info["steps_may_fault"]
        self._seeds: list[int | None] = [None] * len(cfgs)

    @property
    def pid(self) -> int:
        """The worker process's id."""
        return self._proc.pid

    def _died(self, exc: BaseException) -> EnvWorkerError:
        try:
            code = self._proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            code = None
        return EnvWorkerError(
            f"the env worker process (pid {self._proc.pid}) died (exit code {code}): {type(exc).__name__}; "
            "the run can go on with --resume, or without the worker: --no-overlap"
        )

    def _send(self, message: Any) -> None:
        try:
            self._conn.send(message)
        except OSError as exc:
            raise self._died(exc) from exc

    def _reply(self, timeout_s: float | None = None) -> Any:
        try:
            if timeout_s is not None and not self._conn.poll(timeout_s):
                raise EnvWorkerError(f"the env worker process gave no answer in {timeout_s:.0f} s")
            status, value = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise self._died(exc) from exc
        if status == "error":
            raise value
        return value

    # --- training.run.vector_env.VectorEnv -----------------------------------------------------
    def lane(self, k: int) -> LaneView:
        return LaneView(self, k)

    def backend_of(self, lane: int) -> Any:
        return None  # it lives in the worker

    def seed(self, lanes: Sequence[int], seeds: Sequence[int | None]) -> None:
        for k, seed in zip(lanes, seeds):
            self._seeds[k] = seed

    def reset(self, lanes: Sequence[int]) -> list[TensorDictBase]:
        out = []
        for k in lanes:
            self._send(("reset", (k, self._seeds[k])))
            out.append(_from_arrays(self._reply()))
        return out

    def step_async(self, lanes: Sequence[int], actions: torch.Tensor) -> None:
        check_step(self._in_flight, lanes, actions)
        self._send(("step", [(k, a.numpy()) for k, a in zip(lanes, actions.detach())]))
        self._in_flight = True

    def step_wait(self) -> list[TensorDictBase]:
        if not self._in_flight:
            raise RuntimeError("no steps in flight: step_async() first")
        self._in_flight = False
        t0 = time.perf_counter()
        replies = self._reply()
        self.wait_s = time.perf_counter() - t0
        self.step_s = sum(seconds for _, seconds in replies)
        return [_from_arrays(arrays) for arrays, _ in replies]

    def close(self, **_: Any) -> None:
        if self._proc.poll() is None:
            try:
                self._conn.send(("close", None))
            except OSError:
                pass
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=5)
        self._conn.close()
