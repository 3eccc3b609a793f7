"""requirements.lock: what `make` installs, and a run's record of how its environment differs."""

from __future__ import annotations

from pathlib import Path

import pytest

from training.versions import LOCK_FILE, lock_differences, read_lock


def test_the_lock_pins_every_package_and_this_environment_is_the_locked_one() -> None:
    pins = read_lock()
    for name in ("torch", "torchrl", "mujoco", "numpy", "scipy", "ray", "pytest"):
        assert name in pins, name
    assert pins["torch"] == "2.13.0" and "+" not in pins["torch"]
    assert "gripper-twin" not in pins  # the project itself is installed from the clone
    # `make` installed with the lock, so the suite runs on exactly the locked set
    assert lock_differences() == {"lock": LOCK_FILE.name, "differs": {}}


def test_a_package_off_the_lock_is_reported(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    lock = tmp_path / "requirements.lock"
    pins = read_lock()
    lines = [f"{n}=={v}" for n, v in pins.items() if n != "numpy"]
    lock.write_text("# header\n" + "\n".join(lines + ["numpy==1.0.0", "no-such-package==1.2"]) + "\n")
    got = lock_differences(lock)["differs"]
    assert set(got) == {"numpy", "no-such-package"}
    assert got["numpy"]["locked"] == "1.0.0" and got["no-such-package"]["installed"] == "not installed"
    assert "numpy" in caplog.text
    assert lock_differences(tmp_path / "absent.lock") == {"lock": None}
    lock.write_text("numpy>=2\n")
    with pytest.raises(ValueError, match="make lock"):
        read_lock(lock)
