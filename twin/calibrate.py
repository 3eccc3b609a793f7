"""Calibration: fit the twin's run-time parameters to recordings of a rig.

    result = calibrate([Path("rec/")], ["valve.frictionloss", "xl320.stall_torque"])
    result.write(Path("calibrated.toml"))     # an overlay for --params; also .json and .png beside it

The recorded commands are replayed in the twin (`twin.recording.replay`, with a parameter overlay
built from the candidate values) and the residual is recorded minus replayed: every joint poll in
XL-320 steps and every valve reading in degrees (the replay's readings are unquantised, so the
residual is smooth in the parameters; the recording's own quantisation, +-0.5 step, is noise).

The fit is box-constrained nonlinear least squares by MuJoCo's own system-identification toolbox
(`mujoco.sysid`, the `mujoco[sysid]` extra): its `Parameter`/`ParameterDict` hold values and
bounds, `optimize` runs `mujoco.minimize.least_squares` (Levenberg-Marquardt with box bounds,
finite-difference Jacobian), `calculate_intervals` gives 95 % intervals from the Jacobian at the
optimum. Its own residual builder rolls out a bare MjModel with recorded controls; the twin's
servos are more than that (the firmware's speed profile towards each goal, the torque limit
register, the XL330 switching torque on and off), so the residual here is our replay through
ServoSim, handed to sysid's optimizer as its `residual_fn`.

Each parameter is fitted as a ratio to its nominal value (one scale for all), but the valve's
height, which is fitted as an offset in millimetres.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from twin.machine import available_cores
from twin.modelgen.params import UNIT_TO_SI, GripperParams
from twin.recording import POLLS_NAME, Recording, replay, replay_error
from twin.sim.overlay import RUNTIME_KEYS, ParamOverlay
from twin.units import xl330_step_to_deg

log = logging.getLogger(__name__)

# What `calibrate` fits unless told otherwise: the numbers that move the twin's behaviour most and
# that a recording of the excitation script can see.
DEFAULT_FIT = ("valve.frictionloss", "valve.damping", "xl320.stall_torque", "xl320.kp", "xl320.frictionloss",
               "finger.plate_height_above_prongs")
ADDITIVE_MM = ("finger.plate_height_above_prongs",)  # fitted as an offset in mm, not a ratio
RATIO_BOUNDS = (0.2, 5.0)
# A fit whose replay error stays above these is kept with a warning: a good fit of a rig the twin can
# follow replays to ~0.3 steps / ~0.3 deg RMS (docs/results/calibration/), one it cannot follow (a
# wall-clock recording replayed on simulated time) to tens of steps and degrees.
REPLAY_WARN_JOINT_STEP = 5.0
REPLAY_WARN_VALVE_DEG = 10.0
OFFSET_BOUNDS_MM = (-15.0, 15.0)
VALVE_SIGMA_DEG = 1.0  # one degree of valve weighs as much as one XL-320 step (0.29 deg) of a joint
LOAD_SIGMA = 10.0  # with use_loads: 10 load units (1 % of the output) weigh as much as one step
FD_STEP = 1e-3  # finite-difference step in the fitted (ratio / mm) units
SCAN_RATIOS = (0.5, 0.7, 1.4, 2.0, 3.0)  # the coarse scan before the local fit (see calibrate)
SCAN_OFFSETS_MM = (-10.0, -5.0, 5.0, 10.0)
IDENTIFIABLE_REL_HALF_WIDTH = 0.5


def _require_sysid() -> Any:
    try:
        from mujoco import sysid
    except ImportError as exc:  # pragma: no cover - the project depends on mujoco[sysid]
        raise RuntimeError("calibration needs MuJoCo's sysid toolbox: pip install 'mujoco[sysid]==4.0.1'") from exc
    if not hasattr(sysid, "optimize"):
        raise RuntimeError("mujoco.sysid is installed without its extra's packages: pip install 'mujoco[sysid]==4.0.1'")
    return sysid


@dataclass
class Fitted:
    key: str
    nominal_si: float
    value_si: float
    half_width_si: float  # 95 % interval half-width (inf: not identifiable from these recordings)
    unit: str  # the parameter file's unit

    @property
    def identifiable(self) -> bool:
        scale = abs(self.value_si) if self.key not in ADDITIVE_MM else 1e-3
        return bool(math.isfinite(self.half_width_si) and self.half_width_si <= IDENTIFIABLE_REL_HALF_WIDTH * scale)

    def in_unit(self, si: float) -> float:
        return si / UNIT_TO_SI[self.unit]


@dataclass
class CalibrationResult:
    fitted: list[Fitted]
    recordings: list[str]
    error_before: list[dict[str, Any]]
    error_after: list[dict[str, Any]]
    seconds: float
    iterations: int
    traces: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # doubts about the fit, also in the report (.json)

    def overlay(self) -> ParamOverlay:
        table: dict[str, dict[str, dict[str, Any]]] = {}
        for f in self.fitted:
            section, name = f.key.split(".")
            hw = f"+-{f.in_unit(f.half_width_si):.3g} {f.unit}" if math.isfinite(f.half_width_si) else "not identifiable"
            table.setdefault(section, {})[name] = {
                "value": float(f"{f.in_unit(f.value_si):.6g}"), "unit": f.unit,
                "source": f"gripper-twin calibrate, 95 % interval {hw}",
            }
        return ParamOverlay.load(table)

    def as_dict(self) -> dict[str, Any]:
        return {
            "recordings": self.recordings,
            "fitted": [{"key": f.key, "unit": f.unit, "nominal": f.in_unit(f.nominal_si), "value": f.in_unit(f.value_si),
                        "ci95_half_width": f.in_unit(f.half_width_si) if math.isfinite(f.half_width_si) else None,
                        "identifiable": bool(f.identifiable)} for f in self.fitted],
            "replay_error_before": self.error_before,
            "replay_error_after": self.error_after,
            "seconds": round(self.seconds, 1),
            "iterations": self.iterations,
            "warnings": list(self.warnings),
        }

    def report(self) -> str:
        lines = [f"{'parameter':34s} {'nominal':>10s} {'fitted':>10s} {'95 % interval':>16s}  unit"]
        for f in self.fitted:
            hw = f"+-{f.in_unit(f.half_width_si):.3g}" if math.isfinite(f.half_width_si) else "inf"
            note = "" if f.identifiable else "  (not identifiable from these recordings)"
            lines.append(f"{f.key:34s} {f.in_unit(f.nominal_si):10.4g} {f.in_unit(f.value_si):10.4g} {hw:>16s}  {f.unit}{note}")
        for name, before, after in zip(self.recordings, self.error_before, self.error_after):
            lines.append(f"replay error of {name}: joints {before['joints_rms_step']} -> {after['joints_rms_step']} "
                         f"steps RMS, valve {before['valve_rms_deg']} -> {after['valve_rms_deg']} deg RMS")
        lines.append(f"{self.iterations} iterations, {self.seconds:.1f} s")
        lines.extend(f"WARNING: {w}" for w in self.warnings)
        return "\n".join(lines)

    def write(self, out: Path) -> list[Path]:
        """The overlay (.toml), the report (.json) and the figure (.png) side by side."""
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(f"# Fitted by gripper-twin calibrate from {', '.join(self.recordings)}\n" + self.overlay().to_toml())
        report = out.with_suffix(".json")
        report.write_text(json.dumps(self.as_dict(), indent=2) + "\n")
        figure = out.with_suffix(".png")
        _plot_traces(self.traces, figure)
        return [out, report, figure]


def _vector_to_overlay(keys: list[str], z: np.ndarray, nominal: GripperParams) -> dict[str, Any]:
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for key, zi in zip(keys, z):
        section, name = key.split(".")
        unit = nominal.entries[section][name].unit
        nominal_si = nominal[section][name]
        si = nominal_si + zi * 1e-3 if key in ADDITIVE_MM else nominal_si * zi
        lo, hi = RUNTIME_KEYS[key].lo_si, RUNTIME_KEYS[key].hi_si
        si = min(max(si, lo), hi)
        table.setdefault(section, {})[name] = {"value": si / UNIT_TO_SI[unit], "unit": unit}
    return table


def _residual(rec: Recording, params: Any, use_loads: bool = False) -> np.ndarray:
    rep = replay(rec, params)
    dj = (rep.joint_step - rec.joint_step).ravel()
    recorded_deg = np.asarray(xl330_step_to_deg(rec.valve_step), dtype=np.float64)
    dv = (rep.valve_deg - recorded_deg + 180.0) % 360.0 - 180.0
    parts = [dj, dv / VALVE_SIGMA_DEG]
    if use_loads:
        parts.append((rep.joint_load - rec.joint_load).ravel() / LOAD_SIGMA)
    return np.concatenate(parts)


# Replays of the finite-difference Jacobian's columns run in worker processes, one per core: each
# holds the recordings (loaded once by its initializer) and returns the residual of one candidate.
_WORKER: dict[str, Any] = {}


def _init_worker(dirs: list[str], keys: list[str], use_loads: bool) -> None:
    _WORKER.update(recs=[Recording.load(Path(d)) for d in dirs], keys=keys, nominal=GripperParams.load(),
                   use_loads=use_loads)


def _worker_residual(z: np.ndarray) -> np.ndarray:
    recs, keys, nominal = _WORKER["recs"], _WORKER["keys"], _WORKER["nominal"]
    return np.concatenate([_residual(r, _vector_to_overlay(keys, z, nominal), _WORKER["use_loads"]) for r in recs])


def calibrate(recording_dirs: list[Path], keys: list[str], max_iters: int = 30,
              nominal: GripperParams | None = None, workers: int | None = None,
              pool_different_rigs: bool = False, use_loads: bool = False) -> CalibrationResult:
    """Fit `keys` (entries of RUNTIME_KEYS) to the recordings; see the module docstring.

    `workers`: processes for the replays of one Jacobian (default: the cores this process may use).
    The same recording twice is refused (it would narrow the intervals for nothing), and so are
    recordings of different rigs (their meta.json: backend, rig settings, twin parameters) unless
    `pool_different_rigs`. `use_loads`: the recorded Present Loads join the residual (LOAD_SIGMA
    load units weigh as one joint step); every recording must hold them. A fit that still replays badly is kept, with a warning in the log and in
    the report (REPLAY_WARN_*)."""
    sysid = _require_sysid()
    nominal = nominal or GripperParams.load()
    unknown = [k for k in keys if k not in RUNTIME_KEYS]
    if unknown:
        raise ValueError(f"--fit: cannot fit {', '.join(unknown)}; fittable entries: {', '.join(sorted(RUNTIME_KEYS))}")
    if "bus.reading_delay" in keys:
        raise ValueError("--fit: bus.reading_delay moves readings by whole 10 ms ticks, a step function that "
                         "least squares cannot follow; set it from a measurement instead")
    if not keys:
        raise ValueError("--fit names no parameter")
    recs = [Recording.load(d) for d in recording_dirs]
    for d, rec in zip(recording_dirs, recs):
        if len(rec.joint_t) < 10:
            raise ValueError(f"{d} holds only {len(rec.joint_t)} polls; record longer (gripper-twin record --duration)")
    _check_pool(recording_dirs, recs, pool_different_rigs)
    if use_loads:
        lacking = [str(d) for d, r in zip(recording_dirs, recs) if len(r.load_t) == 0]
        if lacking:
            raise ValueError(f"--fit-loads: {', '.join(lacking)} holds no loads (recorded by a backend that does "
                             "not read them); record again with `gripper-twin record`, or leave --fit-loads out")
    t0 = time.perf_counter()
    params = sysid.ParameterDict()
    for key in keys:
        additive = key in ADDITIVE_MM
        lo, hi = OFFSET_BOUNDS_MM if additive else RATIO_BOUNDS
        section, name = key.split(".")
        nominal_si = nominal[section][name]
        rule = RUNTIME_KEYS[key]
        if additive:
            lo, hi = max(lo, (rule.lo_si - nominal_si) * 1e3), min(hi, (rule.hi_si - nominal_si) * 1e3)
        elif nominal_si > 0:
            lo, hi = max(lo, rule.lo_si / nominal_si), min(hi, rule.hi_si / nominal_si)
        params.add(sysid.Parameter(key, nominal=0.0 if additive else 1.0, min_value=lo, max_value=hi))

    n_workers = workers if workers is not None else available_cores()
    pool = None
    if n_workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(n_workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker, initargs=([str(d) for d in recording_dirs], list(keys), use_loads))

    def residual_fn(x: np.ndarray, _params: Any) -> tuple[list[np.ndarray], None, None]:
        x = np.asarray(x, dtype=np.float64)
        columns = list(x.reshape(len(keys), -1).T)
        if pool is not None and len(columns) > 1:
            out = list(pool.map(_worker_residual, columns))
        else:
            out = [np.concatenate([_residual(r, _vector_to_overlay(keys, col, nominal), use_loads) for r in recs])
                   for col in columns]
        stacked = np.stack(out, axis=1)
        return [stacked if x.ndim == 2 else stacked[:, 0]], None, None

    try:
        result = _fit(sysid, params, residual_fn, recs, recording_dirs, keys, nominal, max_iters, t0)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    for name, err in zip(result.recordings, result.error_after):
        if err["joints_rms_step"] > REPLAY_WARN_JOINT_STEP or err["valve_rms_deg"] > REPLAY_WARN_VALVE_DEG:
            result.warnings.append(
                f"{name} still replays badly after the fit (joints {err['joints_rms_step']} steps, valve "
                f"{err['valve_rms_deg']} deg RMS; above {REPLAY_WARN_JOINT_STEP:g} / {REPLAY_WARN_VALVE_DEG:g}): the "
                "twin cannot follow it with these parameters (a wall-clock recording of a virtual rig, another "
                "build, a fault during recording?): check the figure before using the overlay")
    for w in result.warnings:
        log.warning("%s", w)
    return result


def _check_pool(recording_dirs: list[Path], recs: list[Recording], pool_different_rigs: bool) -> None:
    """The same recording twice, or recordings of different rigs, are errors naming the folders."""
    seen: dict[str, Path] = {}
    for d in recording_dirs:
        digest = hashlib.sha256((Path(d) / POLLS_NAME).read_bytes()).hexdigest()
        if digest in seen:
            raise ValueError(f"{d} is the same recording as {seen[digest]}: give each recording once (twice "
                             "would narrow the intervals without adding information)")
        seen[digest] = Path(d)
    identities = [{k: rec.meta.get(k) for k in ("backend", "rig", "params")} for rec in recs]
    if not pool_different_rigs:
        for d, ident in zip(recording_dirs[1:], identities[1:]):
            if ident != identities[0]:
                differ = sorted(k for k in ident if ident[k] != identities[0][k])
                raise ValueError(f"{d} is a recording of another rig than {recording_dirs[0]} (its meta.json differs "
                                 f"in {', '.join(differ)}): calibrate one rig at a time, or add "
                                 "--pool-different-rigs to fit one twin to both")


def _fit(sysid: Any, params: Any, residual_fn: Any, recs: list[Recording], recording_dirs: list[Path],
         keys: list[str], nominal: GripperParams, max_iters: int, t0: float) -> CalibrationResult:

    before = [replay_error(r, replay(r)) for r in recs]
    # A coarse scan first, one parameter at a time: contacts make the cost step-like in some
    # parameters (the valve's height decides whether a fingertip meets a prong), so a local
    # method started at the nominal values can walk off to a bound.
    start = params.as_vector()
    lo, hi = params.get_bounds()

    def cost(z: np.ndarray) -> float:
        r = residual_fn(z, params)[0][0]
        return float(np.dot(r, r))

    best = cost(start)
    for i, key in enumerate(keys):
        grid = SCAN_OFFSETS_MM if key in ADDITIVE_MM else SCAN_RATIOS
        candidates = np.repeat(start[:, None], len(grid), axis=1)
        candidates[i] = np.clip(grid, lo[i], hi[i])
        r = residual_fn(candidates, params)[0][0]  # one call: the workers share the grid
        costs = np.einsum("ij,ij->j", r, r)
        if costs.min() < best:
            best, start = float(costs.min()), candidates[:, int(costs.argmin())].copy()
    params.update_from_vector(start)
    fitted_params, result = sysid.optimize(params, residual_fn, optimizer="mujoco", verbose=False,
                                           max_iters=max_iters, eps=FD_STEP, output=io.StringIO())
    z = fitted_params.as_vector()
    r_star = residual_fn(z, fitted_params)[0]
    _, half_widths = sysid.calculate_intervals(r_star, np.asarray(result.jac))
    table = _vector_to_overlay(keys, z, nominal)
    after_reps = [replay(r, table) for r in recs]
    after = [replay_error(r, rep) for r, rep in zip(recs, after_reps)]
    fitted = []
    for key, zi, hw in zip(keys, z, np.asarray(half_widths, dtype=np.float64)):
        section, name = key.split(".")
        nominal_si = nominal[section][name]
        value_si = nominal_si + zi * 1e-3 if key in ADDITIVE_MM else nominal_si * zi
        hw_si = hw * 1e-3 if key in ADDITIVE_MM else hw * nominal_si
        fitted.append(Fitted(key, nominal_si, value_si, float(hw_si), nominal.entries[section][name].unit))
    traces = {"recording": recs[0], "before": replay(recs[0]), "after": after_reps[0]}
    iterations = len(getattr(result, "extras", {}).get("objective", [])) or max_iters
    return CalibrationResult(fitted, [str(d) for d in recording_dirs], before, after, time.perf_counter() - t0,
                             iterations, traces)


def _plot_traces(traces: dict[str, Any], path: Path) -> None:
    if not traces:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec, before, after = traces["recording"], traces["before"], traces["after"]
    t = rec.joint_t - rec.joint_t[0]
    tv = rec.valve_t - rec.joint_t[0]
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for ax, j, title in ((axes[0], 0, "finger 1 base joint"), (axes[1], 2, "finger 1 tip joint")):
        ax.plot(t, rec.joint_step[:, j], "k", lw=1.2, label="recorded")
        ax.plot(t, before.joint_step[:, j], color="tab:red", lw=0.8, alpha=0.8, label="twin, nominal")
        ax.plot(t, after.joint_step[:, j], color="tab:blue", lw=0.8, alpha=0.8, label="twin, calibrated")
        ax.set_ylabel("XL-320 steps")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=8, loc="upper right")
    recorded_deg = np.asarray(xl330_step_to_deg(rec.valve_step), dtype=np.float64)
    axes[2].plot(tv, np.unwrap(np.deg2rad(recorded_deg)) * 180 / np.pi, "k", lw=1.2, label="recorded")
    axes[2].plot(tv, np.unwrap(np.deg2rad(before.valve_deg)) * 180 / np.pi, color="tab:red", lw=0.8, label="twin, nominal")
    axes[2].plot(tv, np.unwrap(np.deg2rad(after.valve_deg)) * 180 / np.pi, color="tab:blue", lw=0.8, label="twin, calibrated")
    axes[2].set_ylabel("valve (deg, unwrapped)")
    axes[2].set_xlabel("time (s)")
    axes[2].set_title("valve", fontsize=9)
    fig.suptitle("recorded vs replayed in the twin, before and after calibration", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


__all__ = ["DEFAULT_FIT", "CalibrationResult", "calibrate"]
