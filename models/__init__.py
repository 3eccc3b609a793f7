"""The MJCF model of the gripper and valve, shipped as package data.

`scene.xml` is the entry point (Menagerie style): it includes the gripper and the valve.
"""

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
SCENE_XML = MODELS_DIR / "scene.xml"
PARAMS_TOML = MODELS_DIR / "gripper_params.toml"
