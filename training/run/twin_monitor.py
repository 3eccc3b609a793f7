"""`--twin-monitor`: the twin predicts each training episode, train.csv gets the error (twin.monitor).

On a rig (`--backend real`) each training episode is recorded as it runs and replayed in the run's
own twin (its `--params`, not randomised) once it ends; train.csv gains two columns, the replay's
RMS error over the episode's polls (`twin_joints_rms_step`, `twin_valve_rms_deg`; empty for a
faulted episode, whose recovery the twin does not replay). When the valve's error drifts past its
baseline (twin.monitor.DriftDetector) the run warns once: in the log, and as a `twin-drift`
warning row of faults.csv with the command that recalibrates. summary.json's `twin_monitor` says
where it stands. On the twin itself (`--backend sim`) the prediction is the run's own physics:
its error is ~0, a check of the replay, not of a rig.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from training.io import TRAIN_MONITOR_COLUMNS
from twin.monitor import DriftDetector, Prediction, episode_recorder

log = logging.getLogger(__name__)

COLUMNS = TRAIN_MONITOR_COLUMNS
DRIFT_KIND = "twin-drift"


class TwinMonitor:
    """The twin monitor of one run: a recorder per training episode, its prediction, the drift."""

    def __init__(self, params: Any, detector: DriftDetector | None = None,
                 predict: Callable[[Any, Any, Any], Prediction] = Prediction.of) -> None:
        """`predict(recording, params, rig)`: the twin's prediction of an episode (twin.monitor.
        Prediction.of; a test hands in its own)."""
        self.params = params
        self.detector = detector or DriftDetector()
        self.predict = predict
        self.last: Prediction | None = None

    def recorder(self, env: Any) -> Any:
        """Start recording the episode about to reset (training.run.episodes.start_episode)."""
        backend = getattr(env, "backend", None)
        if backend is None:
            raise ValueError("--twin-monitor records the env's backend, and this env has none in the trainer's "
                             "process; train without --overlap")
        return episode_recorder(backend)

    def end_episode(self, env: Any, recorder: Any, faulted: bool) -> tuple[str, str]:
        """Predict the finished episode from its recorder (detached here if it is not yet); the
        train.csv columns ("" where there is no prediction)."""
        if recorder is None:
            return ("", "")
        recorder.detach()
        if faulted:
            self.last = None
            return ("", "")
        self.last = self.predict(recorder.recording(), self.params, env.backend.rig)
        if self.detector.observe(self.last.valve_rms_deg):
            message = self.detector.message()
            log.warning("%s", message)
            env.backend.log_event(DRIFT_KIND, message)
        return (f"{self.last.joints_rms_step:.4g}", f"{self.last.valve_rms_deg:.4g}")

    def restore(self, rows: list[dict[str, str]]) -> None:
        """A resumed run: the detector back where the logged episodes left it (no second warning)."""
        for row in rows:
            value = row.get(COLUMNS[1], "")
            if value:
                self.detector.observe(float(value))

    def summary(self) -> dict[str, Any]:
        return self.detector.summary()
