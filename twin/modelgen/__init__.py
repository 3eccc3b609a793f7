"""The model generator: `models/gripper_params.toml` -> `models/scene.xml`, `gripper.xml`, `assets/*`.

    python -m twin.modelgen            # rewrite the committed model files
    python -m twin.modelgen --check    # exit 1 if they differ from what the parameters give

The same functions make the printable valve (`valve_stl_bytes`, used by
`gripper-twin export-valve-stl`) and the simulated one.
"""

from __future__ import annotations

from twin.modelgen.params import GripperParams, Param, ParamError


def generate(*args, **kwargs):  # noqa: ANN002, ANN003 - thin re-export, see export.generate
    from twin.modelgen.export import generate as _generate

    return _generate(*args, **kwargs)


def valve_stl_bytes(params: GripperParams | None = None) -> bytes:
    """The printable valve as binary STL (millimetres), from the same function as the sim's valve."""
    from twin.modelgen import meshes

    p = params or GripperParams.load()
    return meshes.stl_bytes_mm(meshes.valve_mesh(p), "gripper-twin valve")


__all__ = ["GripperParams", "Param", "ParamError", "generate", "valve_stl_bytes"]
