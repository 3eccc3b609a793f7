"""The environment a training run steps in, built from its config (shared by the training loop, its
env worker process and `evaluate`, so that neither of those imports the other). The env's settings
are the config's `env` section, twin's own record of them (twin.env_config.EnvConfig)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from training.config import TrainConfig
    from twin.env_config import EnvConfig


def make_run_env(env: "EnvConfig", seed: int | None, backend_options: dict[str, Any],
                 fault_log: Path | None = None) -> Any:
    """`twin.make_env` for a run's env settings, seed and backend options; the real rig also gets
    the run's faults.csv."""
    import twin

    options = dict(backend_options)
    if fault_log is not None and env.backend != "sim":
        options["fault_log"] = fault_log
    return twin.make_env(env, seed=seed, **options)


def default_env_factory(cfg: "TrainConfig", fault_log: Path | None) -> Any:
    """The env of the run `cfg`: its env section, seed and backend options (`make_run_env`)."""
    return make_run_env(cfg.env, cfg.seed, cfg.backend_options, fault_log)


__all__ = ["default_env_factory", "make_run_env"]
