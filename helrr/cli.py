"""`helrr`: the command line of HE-LRR Studio.

Each package contributes its commands through an ``add_commands(subparsers)`` function in its
``cli`` module; the modules import their heavy dependencies inside the command handlers so that
``helrr --help`` stays fast. A handler reports bad input by raising ``ValueError`` (pydantic's
``ValidationError`` and ``controller.kinematics.KinematicsError`` are both ValueErrors): the user
gets one line naming the problem and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Callable, Sequence

from pydantic import ValidationError

COMMAND_MODULES = (
    "controller.cli",
    "backend.cli",
    "backend.participation_cli",
    "backend.export_cli",
    "backend.audit_cli",
)

Handler = Callable[[argparse.Namespace], int | None]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="helrr", description="HE-LRR Studio: FPVC rehabilitation robot control and dashboard."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue
        module.add_commands(subparsers)
    return parser


def describe_error(exc: ValueError) -> str:
    """One line naming the problem; pydantic errors name the field and the rule."""
    if isinstance(exc, ValidationError):
        parts = []
        for error in exc.errors():
            field = ".".join(str(part) for part in error["loc"]) or "value"
            parts.append(f"{field}: {error['msg']}")
        return "; ".join(parts)
    return " ".join(str(exc).split())


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    handler: Handler = args.handler
    try:
        result = handler(args)
    except ValueError as exc:
        print(f"helrr {args.command}: error: {describe_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(result or 0)
