"""`calibrate` on damaged or doubtful recordings: a one-line error naming the file (exit 2), or a
warning that the report also records."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from training.cli import main
from twin.calibrate import calibrate
from twin.recording import META_NAME, POLLS_NAME, PollRecorder, Recording, excite, recording_meta
from twin.sim.backend import SimBackend


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "rec"
    be = SimBackend()
    rec = PollRecorder().attach(be)
    excite(be, 3.0)
    rec.detach()
    rec.recording(recording_meta(be, "sim", "complete")).save(out)
    be.close()
    return out


def _copy(recording: Path, tmp_path: Path, name: str = "copy") -> Path:
    dst = tmp_path / name
    shutil.copytree(recording, dst)
    return dst


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / POLLS_NAME) as data:
        return {k: data[k] for k in data.files}


def _calibrate(dirs: list[Path], tmp_path: Path, capsys, *extra: str) -> tuple[int, str]:
    code = main(["calibrate", *map(str, dirs), "--out", str(tmp_path / "c.toml"), "--max-iters", "1",
                 "--fit", "valve.frictionloss", *extra])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


@pytest.mark.parametrize("damage, says", [
    ("truncated", "truncated or damaged"),
    ("empty", "truncated or damaged"),
    ("missing-array", "lacks the array(s) goal_t"),
    ("inf", "array goal_t holds NaN or inf"),
    ("nan", "array valve_t holds NaN or inf"),
    ("shape", "joint_step has shape"),
    ("no-meta", "has no meta.json"),
])
def test_a_damaged_recording_is_one_line_naming_the_file(recording, tmp_path, capsys, damage, says) -> None:
    rec = _copy(recording, tmp_path)
    polls = rec / POLLS_NAME
    if damage == "truncated":
        polls.write_bytes(polls.read_bytes()[: polls.stat().st_size // 2])
    elif damage == "empty":
        polls.write_bytes(b"")
    elif damage == "no-meta":
        (rec / META_NAME).unlink()
    else:
        arrays = _arrays(rec)
        if damage == "missing-array":
            del arrays["goal_t"]
        elif damage == "inf":
            arrays["goal_t"] = arrays["goal_t"].copy()
            arrays["goal_t"][1] = np.inf
        elif damage == "nan":
            arrays["valve_t"] = arrays["valve_t"].copy()
            arrays["valve_t"][0] = np.nan
        elif damage == "shape":
            arrays["joint_step"] = arrays["joint_step"][:, :5]
        np.savez_compressed(polls, **arrays)
    code, err = _calibrate([rec], tmp_path, capsys)
    assert code == 2 and says in err and str(rec) in err, err
    with pytest.raises(ValueError, match=says.replace("(", r"\(").replace(")", r"\)")):
        Recording.load(rec)


def test_the_same_recording_twice_and_different_rigs_are_refused(recording, tmp_path, capsys) -> None:
    code, err = _calibrate([recording, _copy(recording, tmp_path)], tmp_path, capsys)
    assert code == 2 and "is the same recording as" in err
    other = _copy(recording, tmp_path, "other-rig")
    meta = json.loads((other / META_NAME).read_text())
    meta["params"] = {"valve": {"frictionloss": {"value": 0.015, "unit": "N m"}}}  # another build
    (other / META_NAME).write_text(json.dumps(meta))
    arrays = _arrays(other)  # and other bytes, so it is not the same recording
    arrays["goal_t"] = arrays["goal_t"] + 1e-9
    np.savez_compressed(other / POLLS_NAME, **arrays)
    code, err = _calibrate([recording, other], tmp_path, capsys)
    assert code == 2 and "another rig" in err and "params" in err and "--pool-different-rigs" in err


@pytest.mark.heavy
def test_a_fit_that_still_replays_badly_warns_in_the_log_and_the_report(recording, tmp_path, caplog) -> None:
    bad = _copy(recording, tmp_path, "bad")
    arrays = _arrays(bad)
    arrays["joint_step"] = np.clip(arrays["joint_step"] + 60, 0, 1023)  # every joint read 60 steps off
    np.savez_compressed(bad / POLLS_NAME, **arrays)
    result = calibrate([bad], ["valve.frictionloss"], max_iters=1, workers=1)
    assert result.warnings and "still replays badly" in result.warnings[0]
    assert "still replays badly" in caplog.text
    result.write(tmp_path / "c.toml")
    assert json.loads((tmp_path / "c.json").read_text())["warnings"] == result.warnings
    good = calibrate([recording], ["valve.frictionloss"], max_iters=1, workers=1)
    assert good.warnings == []


def test_fit_loads_on_a_recording_without_loads_is_refused_naming_it(recording, tmp_path, capsys) -> None:
    bare = _copy(recording, tmp_path, "no-loads")
    arrays = _arrays(bare)
    arrays["load_t"], arrays["joint_load"] = arrays["load_t"][:0], arrays["joint_load"][:0]
    np.savez_compressed(bare / POLLS_NAME, **arrays)
    code, err = _calibrate([bare], tmp_path, capsys, "--fit-loads")
    assert code == 2 and "--fit-loads" in err and "no-loads" in err and "holds no loads" in err
    assert "Traceback" not in err
