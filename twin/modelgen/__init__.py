"""The model generator: `models/gripper_params.toml` -> `models/scene.xml`, `gripper.xml`, `assets/*`.

    python -m twin.modelgen            # rewrite the committed model files
    python -m twin.modelgen --check    # exit 1 if they differ from what the parameters give

The same functions make the printable valve (`valve_stl_bytes`, used by
`gripper-twin export-valve-stl`) and the simulated one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from twin.modelgen.params import GripperParams, Param, ParamError

if TYPE_CHECKING:
    from twin.modelgen.export import Generated
    from twin.rig import RigConfig


def generate(params: GripperParams | None = None, rig: "RigConfig | None" = None) -> "Generated":
    """Every model file, in memory (see `twin.modelgen.export.generate`); imports dm_control lazily."""
    from twin.modelgen.export import generate as _generate

    return _generate(params, rig)


def valve_stl_bytes(params: GripperParams | None = None) -> bytes:
    """The printable valve as binary STL (millimetres), from the same function as the sim's valve."""
    from twin.modelgen import meshes

    p = params or GripperParams.load()
    return meshes.stl_bytes_mm(meshes.valve_mesh(p), "gripper-twin valve")


__all__ = ["GripperParams", "Param", "ParamError", "generate", "valve_stl_bytes"]
