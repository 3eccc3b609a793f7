"""The K lanes' envs of a training run as one vector env: `step_async` / `step_wait`.

As Gymnasium's `AsyncVectorEnv`: where the envs step in worker processes (sim, one process each:
training.run.env_worker), `step_async` sends the actions and returns at once, the envs step side
by side and the caller's work (the updates) runs while they do, and `step_wait` collects the results. Where they step in
this process (the real rig, whose steps can fault; `--log-polls`; `--no-overlap`), `step_wait`
steps them one after the other and nothing runs beside them.
"""

from __future__ import annotations

import time
from typing import Any

from training.run.env_worker import EnvProcess


class LaneEnvs:
    """The envs of the lanes, in lane order. `background`: the steps run beside the caller (each env
    an EnvProcess)."""

    def __init__(self, envs: list[Any], background: bool) -> None:
        self.envs = list(envs)
        self.background = bool(background) and all(isinstance(env, EnvProcess) for env in self.envs)
        self._tds: list[Any] | None = None
        self.step_s = 0.0  # the last step's env seconds (in the worker, or here)
        self.wait_s = 0.0  # of which the caller waited for in step_wait

    def step_async(self, steps: list[tuple[int, Any]]) -> None:
        """Start a step of env k with td["action"] for each (k, td) of `steps` (the lanes that
        step this tick; the others wait)."""
        if self._tds is not None:
            raise RuntimeError("steps are in flight already: step_wait() for them first")
        self._tds = list(steps)
        if not self.background:
            return
        for k, td in steps:
            self.envs[k].step_send(td)

    def step_wait(self) -> list[Any]:
        """The stepped env states (each with its "next" entry), in the order of `step_async`."""
        steps, self._tds = self._tds, None
        if steps is None:
            raise RuntimeError("no steps in flight: step_async() first")
        t0 = time.perf_counter()
        if not self.background:
            out = [self.envs[k].step(td) for k, td in steps]
            self.step_s = self.wait_s = time.perf_counter() - t0
            return out
        tds = [self.envs[k].step_recv() for k, _ in steps]
        self.step_s = sum(self.envs[k].last_step_s for k, _ in steps)  # the envs' seconds, side by side
        self.wait_s = time.perf_counter() - t0
        return tds
