"""The K lanes' envs of a training run as one vector env: `step_async` / `step_wait`.

As Gymnasium's `AsyncVectorEnv`: where the envs step in a worker process (sim,
training.run.env_worker), `step_async` sends the actions and returns at once, the caller's work
(the updates) runs while the envs step, and `step_wait` collects the results. Where they step in
this process (the real rig, whose steps can fault; `--log-polls`; `--no-overlap`), `step_wait`
steps them one after the other and nothing runs beside them.
"""

from __future__ import annotations

import time
from typing import Any

from training.run.env_worker import EnvProcess, LaneEnv


class LaneEnvs:
    """The envs of the lanes, in lane order. `background`: the steps run beside the caller."""

    def __init__(self, envs: list[Any], background: bool) -> None:
        self.envs = list(envs)
        self.worker = self.envs[0].worker if isinstance(self.envs[0], LaneEnv) else None
        self.background = bool(background) and (self.worker is not None or
                                                (len(self.envs) == 1 and isinstance(self.envs[0], EnvProcess)))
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
        if self.worker is not None:
            self.worker.steps_send([(self.envs[k].k, td) for k, td in steps])
        else:
            self.envs[0].step_send(steps[0][1])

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
        tds = [td for _, td in steps]
        if self.worker is not None:
            self.step_s = sum(self.worker.steps_recv())
        else:
            tds = [self.envs[0].step_recv()]
            self.step_s = self.envs[0].last_step_s
        self.wait_s = time.perf_counter() - t0
        return tds
