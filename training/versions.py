"""Which package versions a run used, and how they differ from the tested set (requirements.lock).

`make` installs with requirements.lock as pip constraints; a run whose environment differs from the
lock (installed by hand, an old venv, another index) says so in its summary.json, since a result can
drift between machines with nothing changed but a library.
"""

from __future__ import annotations

import logging
import platform
import re
from importlib.metadata import PackageNotFoundError, distributions, version
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

LOCK_FILE = Path(__file__).resolve().parents[1] / "requirements.lock"
RECORDED = ("torch", "torchrl", "tensordict", "mujoco", "numpy", "gripper-twin")


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _public(v: str) -> str:
    return v.split("+", 1)[0]  # torch's "+cpu" is a local label; the lock pins the public version


def package_versions() -> dict[str, str]:
    """Python and the main libraries' versions, as summary.json records them."""
    out = {"python": platform.python_version()}
    for name in RECORDED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def read_lock(path: Path = LOCK_FILE) -> dict[str, str]:
    """{canonical name: version} of a pip-freeze style lock ("name==version" lines, # comments)."""
    pins: dict[str, str] = {}
    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, ver = line.partition("==")
        if not sep or not name.strip() or not ver.strip():
            raise ValueError(f"{path}, line {number}: expected name==version, got {line!r}; "
                             "regenerate it with `make lock`")
        pins[_canonical(name.strip())] = ver.strip()
    return pins


def lock_differences(path: Path = LOCK_FILE) -> dict[str, Any]:
    """How the installed packages differ from the lock: {"lock": path, "differs": {name: {installed,
    locked}}}; {"lock": None} where no lock ships (an install from a wheel, not a clone)."""
    if not Path(path).is_file():
        return {"lock": None}
    installed = {_canonical(d.metadata["Name"]): d.version for d in distributions() if d.metadata["Name"]}
    differs = {}
    for name, locked in sorted(read_lock(path).items()):
        have = installed.get(name)
        if have is None or _public(have) != locked:
            differs[name] = {"installed": have or "not installed", "locked": locked}
    if differs:
        log.warning("installed packages differ from %s (%s): results may not be comparable with runs "
                    "made on the tested set; `make` installs it", Path(path).name,
                    ", ".join(f"{n} {d['installed']} != {d['locked']}" for n, d in differs.items()))
    return {"lock": Path(path).name, "differs": differs}
