"""`gripper-twin`: one command line for the twin, the rig and training.

Each package contributes its subcommands through a `register(subparsers)` function:
`twin.commands` (render, export-valve-stl), `hardware.commands` (rig-check, virtual-rig) and
`training.commands` (train, evaluate, benchmark, compare). A subcommand's handler takes the parsed
arguments and returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

COMMAND_MODULES = ("twin.commands", "hardware.commands", "training.commands")


class UserError(Exception):
    """Bad input from the person at the keyboard: printed as one clear line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gripper-twin",
        description="Digital twin of a 9-DoF three-finger valve-turning gripper: sim, rig, RL.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module_name in COMMAND_MODULES:
        module = importlib.import_module(module_name)
        module.register(sub)
    return parser


# Flags whose value may start with "-" (argparse would take "--seeds -1,2" for a flag with no value):
# joined as --flag=value, so that the value's own check answers ("seeds >= 0").
DASH_VALUE_FLAGS = ("--seeds", "--seed")


def _join_dash_values(argv: list[str]) -> list[str]:
    out: list[str] = []
    i = 0
    while i < len(argv):
        value = argv[i + 1] if i + 1 < len(argv) else ""
        if argv[i] in DASH_VALUE_FLAGS and value.startswith("-") and value[1:2].isdigit():
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_dash_values(list(sys.argv[1:] if argv is None else argv)))
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.handler(args) or 0)
    except (UserError, ValueError, FileNotFoundError) as exc:
        # Bad input gets one line that names the problem and the fix, not a library traceback.
        if args.verbose:
            raise
        print(f"gripper-twin {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gripper-twin {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
