"""`python -m twin.modelgen [--check] [--params FILE]`: regenerate (or check) the model files."""

from __future__ import annotations

import argparse
import logging
import sys

import mujoco

from models import MODELS_DIR, SCENE_XML
from twin.modelgen.export import generate, stale, write
from twin.modelgen.params import GripperParams, ParamError

log = logging.getLogger("twin.modelgen")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m twin.modelgen", description=__doc__)
    parser.add_argument("--check", action="store_true", help="only report files that differ; exit 1 if any")
    parser.add_argument("--params", default=None, help="parameter file (default models/gripper_params.toml)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", force=True)
    try:
        gen = generate(GripperParams.load(args.params))
    except (ParamError, FileNotFoundError) as exc:
        print(f"twin.modelgen: error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        diff = stale(gen)
        for rel in diff:
            print(f"stale: models/{rel}")
        return 1 if diff else 0
    changed = write(gen)
    for path in changed:
        log.info("wrote %s", path.relative_to(MODELS_DIR.parent))
    model = mujoco.MjModel.from_xml_path(str(SCENE_XML))  # fails loudly if the output does not compile
    log.info("%s compiles: %d bodies, %d joints, %d actuators, %d geoms (%d changed files)",
             SCENE_XML.name, model.nbody, model.njnt, model.nu, model.ngeom, len(changed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
