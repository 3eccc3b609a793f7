"""The one object the training loop calls to be watched: `RunMonitor` (or `NullMonitor`, which does
nothing: a run without --logger and --notify writes exactly what it wrote before).

The loop calls it at a handful of points (training/run/loop.py, training/run/lockstep.py):

    open(trainer, resumed)     the run is built (a resumed one at its checkpoint's step)
    updates(trainer)           after a tick's gradient updates: the learner's vital signs every N updates
    episode(trainer, result)   a training episode's row was written: its figures, the rates, ETA, the rig
    evaluation(trainer, res)   an evaluation episode's row was written
    test(trainer, name, r)     the final test ("final") or the paper's test ("paper") is done
    checkpoint(trainer)        a checkpoint was saved: the loggers flush (a crash loses nothing before it)
    stopped(trainer, cause, detail) / finished(trainer) / close()

It only reads what the run has (counters, the agent's last losses, the replay rows, the backend's
counts and reads) and never draws from a generator: the run computes the same numbers with it.
Everything it logs has the run's env step as its x axis. It also keeps RUN/live.json, what
`gripper-twin watch` shows of a run beyond its CSV files (Q, rates, ETA, the rig's temperatures).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import torch

from training.monitor.config import LIVE_NAME, Q_STATES, MonitorConfig
from training.monitor.loggers import Scalars, check_available, open_logger
from training.monitor.notify import Notifier, Watchdog
from training.timing import Timer

if TYPE_CHECKING:
    from training.run.episodes import EpisodeResult

log = logging.getLogger(__name__)

LIVE_EVERY_S = 10.0  # live.json at most this often (and at every checkpoint and the end)
# the agents' last_losses keys -> the logged names
LEARNER_KEYS = {"loss_qvalue": "critic_loss", "loss_actor": "actor_loss", "loss_alpha": "alpha_loss",
                "alpha": "alpha", "entropy": "entropy"}
# faults.csv actions (hardware/fault_log.py) counted for the rig's scalars
RIG_ACTIONS = {"detected": "faults", "recovered": "recoveries", "reboot": "reboots", "manual": "operator_waits",
               "given-up": "given_up"}


class WatchedRun(Protocol):
    """What a monitor reads of the run it watches (training.run.loop.Trainer has it; a test's stand-in
    may): named here, so that the monitor does not import the loop that calls it."""

    cfg: Any
    agent: Any
    buffer: Any
    env: Any
    obs_dim: int
    final: dict[str, Any] | None
    paper: dict[str, Any] | None
    timer: Timer

    @property
    def counters(self) -> Any: ...

    @property
    def recent(self) -> Any: ...

    @property
    def folder(self) -> Any: ...


class NullMonitor:
    """Watches nothing (no --logger, no --notify)."""

    seconds = 0.0

    def open(self, tr: WatchedRun, resumed: bool) -> None: ...
    def updates(self, tr: WatchedRun) -> None: ...
    def episode(self, tr: WatchedRun, res: EpisodeResult) -> None: ...
    def evaluation(self, tr: WatchedRun, res: EpisodeResult) -> None: ...
    def test(self, tr: WatchedRun, name: str, result: dict[str, Any] | None) -> None: ...
    def checkpoint(self, tr: WatchedRun) -> None: ...
    def stopped(self, tr: WatchedRun, cause: str, detail: str) -> None: ...
    def finished(self, tr: WatchedRun) -> None: ...
    def close(self) -> None: ...


def make_monitor(cfg: MonitorConfig | None) -> NullMonitor | RunMonitor:
    """The run's monitor: a RunMonitor when `cfg` watches anything, else the NullMonitor."""
    if cfg is None or not cfg.active:
        return NullMonitor()
    check_available(cfg.loggers)
    return RunMonitor(cfg)


class FaultTail:
    """faults.csv read as it grows (only the new complete lines each time): the counts of the rig's
    actions over the whole run, and the rows since the last read. Thread-safe (the watchdog reads
    it too). Read as CSV: training reads the file the real backend writes, not its code."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._offset = 0
        self._header: list[str] | None = None
        self.counts = {name: 0 for name in RIG_ACTIONS.values()}
        self._lock = threading.Lock()

    def read(self) -> list[dict[str, str]]:
        with self._lock:
            try:
                with open(self.path, "rb") as fh:
                    fh.seek(self._offset)
                    data = fh.read()
            except FileNotFoundError:
                return []
            end = data.rfind(b"\n")
            if end < 0:
                return []
            self._offset += end + 1
            rows = list(csv.reader(io.StringIO(data[: end + 1].decode("utf-8", "replace"))))
            if self._header is None and rows:
                self._header, rows = rows[0], rows[1:]
            new = [dict(zip(self._header or [], r)) for r in rows]
            for r in new:
                name = RIG_ACTIONS.get(r.get("action", ""))
                if name == "faults" and r.get("attempt") not in ("0", ""):
                    continue  # a re-detection during its own recovery is the same fault (as summary.py counts)
                if name is not None:
                    self.counts[name] += 1
            return new


class RunMonitor:
    """Loggers, notifications and the watchdog of one run folder (see the module's docstring)."""

    def __init__(self, cfg: MonitorConfig, clock: Any = time.monotonic) -> None:
        self.cfg, self.clock = cfg, clock
        # seconds spent in this monitor's calls on the loop's thread, and the calls, by kind
        # (benchmarks/monitor_cost.py; live.json "monitor_s_by_call")
        self.timer = Timer()
        self.calls: dict[str, int] = {}
        self.tr: WatchedRun | None = None
        self.scalars = Scalars({})
        self.notifier: Notifier | None = None
        self.watchdog: Watchdog | None = None
        self.live: dict[str, Any] = {}
        self._live_at = -math.inf

    # --- set-up -----------------------------------------------------------------------------------
    def open(self, tr: WatchedRun, resumed: bool) -> None:
        t0 = time.perf_counter()
        self.tr = tr
        root = tr.folder.root
        step = tr.counters.total_steps if resumed else None
        self.scalars = Scalars({name: open_logger(name, root, step) for name in self.cfg.loggers})
        from twin.task_def import get_task_def

        cfg = tr.cfg
        self.bound = get_task_def(cfg.task_def).value_upper_bound(cfg.gamma, step_reward_extra=cfg.reward_contact)
        now = self.clock()
        self._session0 = (now, tr.counters.total_steps, tr.agent.n_updates)
        self._mark = self._session0
        self._next_learner = (tr.agent.n_updates // self.cfg.learner_every_updates + 1) * self.cfg.learner_every_updates
        self.faults = FaultTail(tr.folder.faults)
        self._beat = (now, tr.counters.total_steps, 0.0)
        self.live = {"run": str(root), "algo": cfg.algo, "task": cfg.task, "backend": cfg.backend, "seed": cfg.seed,
                     "total_steps": cfg.total_steps, "pid": os.getpid(), "loggers": list(self.cfg.loggers),
                     "state": "running"}
        if self.cfg.notify_url is not None:
            self.notifier = Notifier(self.cfg.notify_url, f"{root.name} ({cfg.backend})", self.cfg.notify_interval_s,
                                     clock=self.clock)
            stall_s = self.cfg.stall_minutes * 60.0
            self.watchdog = Watchdog(self._watch, period_s=min(30.0, stall_s / 4)).start()
        self._spent("open", t0)

    # --- the loop's calls --------------------------------------------------------------------------
    def updates(self, tr: WatchedRun) -> None:
        if tr.agent.n_updates < self._next_learner:
            return
        t0 = time.perf_counter()
        n = self.cfg.learner_every_updates
        self._next_learner = (tr.agent.n_updates // n + 1) * n
        values = self.learner_vitals(tr)
        self.scalars.log({f"learner/{k}": v for k, v in values.items()}, tr.counters.total_steps)
        self.live["learner"] = {**{k: round(v, 4) for k, v in values.items()}, "updates": tr.agent.n_updates,
                                "step": tr.counters.total_steps}
        if values.get("q_max", -math.inf) > self.bound:
            self._notify("critic", f"the critic values a state at {values['q_max']:.0f}, above the "
                                   f"{self.bound:.0f} any return can reach (step {tr.counters.total_steps}): it "
                                   "is diverging")
        self._spent("learner", t0)

    def learner_vitals(self, tr: WatchedRun) -> dict[str, float]:
        """The last update's losses (SAC: its alpha and entropy), and the critic's Q1(s, pi(s)) over
        up to Q_STATES evenly spaced replay states against the return bound (summary.json's check)."""
        out = {LEARNER_KEYS[k]: float(v) for k, v in tr.agent.last_losses.items() if k in LEARNER_KEYS}
        q_fn = getattr(tr.agent, "q_of_policy", None)
        if q_fn is not None and len(tr.buffer) >= 2:
            rows = tr.buffer.rows()
            rows = rows[torch.linspace(0, len(rows) - 1, min(len(rows), Q_STATES)).long()]  # no generator draw
            with torch.no_grad():
                q = q_fn(rows[:, : tr.obs_dim])
            out.update(q_mean=float(q.mean()), q_max=float(q.max()), q_upper_bound=float(self.bound))
        return out

    def episode(self, tr: WatchedRun, res: EpisodeResult) -> None:
        t0 = time.perf_counter()
        c, now = tr.counters, self.clock()
        t_mark, steps_mark, updates_mark = self._mark
        dt = now - t_mark
        values = {"train/episode_return": res.ret, "train/success": float(res.success),
                  "train/episode_length": float(res.length), "train/fault": float(res.fault)}
        if tr.recent:
            values["train/success_rolling"] = sum(s for _, s in tr.recent) / len(tr.recent)
        if dt > 0:
            values["train/env_steps_per_s"] = (c.total_steps - steps_mark) / dt
            values["train/updates_per_s"] = (tr.agent.n_updates - updates_mark) / dt
        eta_s = self.eta_s(tr)
        if eta_s is not None:
            values["train/eta_h"] = eta_s / 3600.0
        self._mark = (now, c.total_steps, tr.agent.n_updates)
        values.update(self.rig_values(tr))
        self.scalars.log(values, c.total_steps)
        self.live.update(step=c.total_steps, episodes=c.episodes, eta_s=eta_s, updated_utc=_utc(),
                         last_episode={"return": round(res.ret, 4), "success": bool(res.success)},
                         success_rolling=values.get("train/success_rolling"),
                         env_steps_per_s=values.get("train/env_steps_per_s"))
        self._spent("episode", t0)
        self._write_live(force=False)

    def eta_s(self, tr: WatchedRun) -> float | None:
        """Seconds to the run's last training step at this session's mean speed."""
        t0, steps0, _ = self._session0
        done, dt = tr.counters.total_steps - steps0, self.clock() - t0
        if done <= 0 or dt <= 0:
            return None
        return max(0, tr.cfg.total_steps - tr.counters.total_steps) / (done / dt)

    def rig_values(self, tr: WatchedRun) -> dict[str, float]:
        """The rig's scalars ({} in sim): each servo's temperature, voltage, load and hardware-error
        bits from the backend's one read of them per episode (`vitals()`, between episodes), the
        packets retried this session, and the whole run's faults, recoveries, reboots, operator
        waits and give-ups from faults.csv."""
        backend = getattr(tr.env, "backend", None)  # None: the env steps in a worker process (sim)
        if backend is None:
            return {}
        values: dict[str, float] = {}
        try:
            vitals = backend.vitals()  # {} for a backend with none to read (the twin)
        except Exception as exc:  # noqa: BLE001 - a failed read of the vital signs is no fault of the run
            log.debug("the rig's vital signs could not be read: %s", exc)
            vitals = {}
        if not vitals and not tr.folder.faults.exists():  # nothing of a rig: no faults.csv either
            return {}
        for sid, reading in sorted(vitals.items()):
            for key, v in reading.items():
                values[f"rig/servo{sid}/{key}"] = float(v)
        health = backend.health()
        values["rig/packets_retried_session"] = float(sum(health.get("packets_retried", {}).values()))
        self.faults.read()
        values.update({f"rig/{k}": float(v) for k, v in self.faults.counts.items()})
        temps = [r["temperature_c"] for r in vitals.values() if "temperature_c" in r]
        self.live["rig"] = {"max_temperature_c": max(temps) if temps else None, **self.faults.counts,
                            "servos_with_error": sorted(s for s, r in vitals.items() if r.get("hardware_error"))}
        return values

    def evaluation(self, tr: WatchedRun, res: EpisodeResult) -> None:
        t0 = time.perf_counter()
        self.scalars.log({"eval/return": res.ret, "eval/success": float(res.success),
                          "eval/episode_length": float(res.length), "eval/fault": float(res.fault)},
                         tr.counters.total_steps)
        self.live["last_eval"] = {"step": tr.counters.total_steps, "return": round(res.ret, 4),
                                  "success": bool(res.success)}
        self._spent("evaluation", t0)

    def test(self, tr: WatchedRun, name: str, result: dict[str, Any] | None) -> None:
        if not result:
            return
        rate = result.get("success_rate") if name == "final" else result.get("success")
        values = {f"test/{name}_success": rate, f"test/{name}_mean_return": result.get("mean_return")}
        self.scalars.log({k: float(v) for k, v in values.items() if v is not None}, tr.counters.total_steps)
        self.live[f"{name}_test"] = {"success": rate, "episodes": result.get("episodes")}

    def checkpoint(self, tr: WatchedRun) -> None:
        t0 = time.perf_counter()
        self.scalars.flush()
        self._spent("checkpoint", t0)
        self._write_live(force=True)

    def stopped(self, tr: WatchedRun, cause: str, detail: str) -> None:
        self.live["state"] = f"stopped: {cause}"
        self._write_live(force=True)
        self._notify(cause, f"stopped at step {tr.counters.total_steps}/{tr.cfg.total_steps}: {detail}. Fix it, "
                            "then rerun the same command with --resume")

    def finished(self, tr: WatchedRun) -> None:
        final = (tr.final or {}).get("success_rate")
        paper = (tr.paper or {}).get("success")
        self.live["state"] = "finished"
        self._write_live(force=True)
        self._notify("finished", f"finished {tr.counters.total_steps} steps: final test success {_rate(final)}, "
                                 f"the paper's test {_rate(paper)}")

    def close(self) -> None:
        if self.watchdog is not None:
            self.watchdog.stop()
            self.watchdog = None
        if self.tr is not None and self.live.get("state") == "running":
            self.live["state"] = "stopped"
            self._write_live(force=True)
        self.scalars.close()
        if self.notifier is not None:
            self.notifier.close()
            self.notifier = None

    # --- the watchdog's check (its own thread) ------------------------------------------------------
    def _watch(self) -> None:
        """No env step (nor env seconds: evaluations and tests step too) for stall_minutes; a new
        operator wait or give-up in faults.csv."""
        tr = self.tr
        now = self.clock()
        progress = (tr.counters.total_steps, tr.timer.seconds.get("env", 0.0))
        if progress != self._beat[1:]:
            self._beat = (now, *progress)
        elif now - self._beat[0] >= self.cfg.stall_minutes * 60.0:
            self._notify("stalled", f"no env step for {(now - self._beat[0]) / 60:.0f} min, at step "
                                    f"{tr.counters.total_steps}/{tr.cfg.total_steps}")
        for row in self.faults.read():
            if row.get("action") == "manual":
                self._notify("operator", f"waits for the operator: servo {row.get('servo_id') or '-'} "
                                         f"{row.get('kind')}: {row.get('detail')}")
            elif row.get("action") == "given-up":
                self._notify("fault", f"the rig gave up: servo {row.get('servo_id') or '-'} {row.get('kind')}: "
                                      f"{row.get('detail')}")

    def _spent(self, call: str, t0: float) -> None:
        self.timer.add(call, time.perf_counter() - t0)
        self.calls[call] = self.calls.get(call, 0) + 1

    @property
    def seconds(self) -> float:
        return sum(self.timer.seconds.values())

    def _notify(self, cause: str, text: str) -> None:
        if self.notifier is not None:
            self.notifier.notify(cause, text)

    def _write_live(self, force: bool) -> None:
        """RUN/live.json, what `gripper-twin watch` reads; replaced whole (no fsync: a status)."""
        now = self.clock()
        if self.tr is None or (not force and now - self._live_at < LIVE_EVERY_S):
            return
        self._live_at = now
        t0 = time.perf_counter()
        self.live["monitor_s"] = round(self.seconds, 4)
        self.live["monitor_s_by_call"] = {k: round(v, 5) for k, v in self.timer.as_dict().items()}
        self.live["monitor_calls"] = dict(self.calls)
        path = self.tr.folder.root / LIVE_NAME
        tmp = path.with_name(f".{LIVE_NAME}.tmp")
        try:
            tmp.write_text(json.dumps(self.live, indent=1, default=str) + "\n", encoding="utf-8")
            os.replace(tmp, path)
        except OSError as exc:  # a full disk is the run's own error to report, not the status file's
            log.debug("live.json not written: %s", exc)
        self._spent("live", t0)


def _rate(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
