"""The per-tick pure core and its compiled build (docs/realtime.md).

The modules in ``CORE_MODULES`` (kinematics, trajectory, FPVC, command limiter, leg model,
the robot's reading, supervisor, Kalman filter, the plan stage, the state machine, for
simulations the session features, the session's figures, telemetry packing and the simulated
robot, and the loop's own tick with its transitions) are plain, strictly typed Python.
``scripts/build_core.py`` (run by ``./scripts/setup`` and the Dockerfile) compiles them ahead of
time with mypyc into extension modules beside their sources
(``controller/kinematics.cpython-311-….so`` next to ``kinematics.py``); Python's import system
prefers an extension module to a source file of the same name, so a build, when present, is used
everywhere, and the sources are the fallback when there is none. The sources stay the reference:
``HELRR_PURE_CORE=1`` makes a process import them even when a build is present
(``install_pure_finder``), and the tests load both side by side and require the same results. A
build older than its sources (``build_state() == "stale"``, checked against the SHA-256 stamp
the build writes) is never used: ``import controller`` then imports the sources, and
``describe()`` says why (``helrr controller`` logs it at start).
"""

from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Final

CORE_MODULES: Final = (
    "controller.kinematics",
    "controller.trajectory",
    "controller.fpvc",
    "controller.limiter",
    "controller.leg",
    "controller.robot.reading",
    "controller.safety",
    "controller.kalman",
    "controller.plan_command",
    "controller.states",
    "controller.features",
    "controller.session_run",
    "controller.telemetry",
    "controller.robot.sim",
    "controller.loop_transitions",
    "controller.loop",
)
"""The modules compiled by ``scripts/build_core.py``, in import order: the per-tick pure core
(with the robot's reading, built every tick), the plan stage's glue between them
(``plan_command``) and the state machine, then the per-tick work of the telemetry stage and of a
simulated session that lies outside the loop itself (the session features, the session's
figures in ``SessionRun``, telemetry packing and the simulated robot's physics; the virtual
patient stays interpreted: compiled, its profile's checks would see a bool field as a float),
and last the loop itself (``loop_transitions``, ``loop``): compiled, the tick's stages call the
core natively instead of through the interpreter, half of a simulated tick before. A compiled
module's calls are bound at build time, so a test that patches one runs on the sources."""

PURE_ENV: Final = "HELRR_PURE_CORE"
"""Set to ``1`` to import the core's Python sources even where a compiled build exists."""

PACKAGE_DIR: Final = Path(__file__).resolve().parent

STAMP_PATH: Final = PACKAGE_DIR / "core-build.json"
"""Written with every compiled build: the SHA-256 of each source it was compiled from."""


def source_path(module: str) -> Path:
    """The Python source file of a core module (``controller.robot.sim`` → ``robot/sim.py``)."""
    parts = module.split(".")[1:]
    return PACKAGE_DIR.joinpath(*parts[:-1], parts[-1] + ".py")


def source_digests() -> dict[str, str]:
    """SHA-256 (hex) of each core module's source, as the build stamp records them."""
    return {
        name: hashlib.sha256(source_path(name).read_bytes()).hexdigest() for name in CORE_MODULES
    }


def write_stamp() -> None:
    """Record the sources a build is being made from (by the build, before compiling)."""
    STAMP_PATH.write_text(json.dumps(source_digests(), indent=1, sort_keys=True) + "\n")


def extension_paths() -> list[Path]:
    """The compiled build's files present beside the sources (empty without a build)."""
    wanted = {source_path(name).with_suffix("") for name in CORE_MODULES}
    wanted.add(PACKAGE_DIR / "_core__mypyc")
    return sorted(
        path
        for suffix in importlib.machinery.EXTENSION_SUFFIXES
        for folder in {stem.parent for stem in wanted}
        for path in folder.glob(f"*{suffix}")
        if path.parent / path.name[: -len(suffix)] in wanted
    )


def build_state() -> str:
    """``"none"`` (no compiled build), ``"current"`` or ``"stale"`` (the sources changed since
    the build, or the build has no stamp: the sources must be used, not the build)."""
    if not extension_paths():
        return "none"
    try:
        stamp = json.loads(STAMP_PATH.read_text())
    except (OSError, ValueError):
        return "stale"
    return "current" if stamp == source_digests() else "stale"


class PureSourceFinder(importlib.abc.MetaPathFinder):
    """Finds the core modules' ``.py`` sources, ahead of any compiled extension module."""

    def find_spec(
        self,
        fullname: str,
        path: Sequence[str] | None,
        target: ModuleType | None = None,
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname not in CORE_MODULES:
            return None
        return importlib.util.spec_from_file_location(fullname, source_path(fullname))


def install_pure_finder() -> None:
    """Make this process import the core's sources (idempotent; before the core is imported)."""
    if not any(isinstance(finder, PureSourceFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, PureSourceFinder())


def compiled_modules() -> dict[str, bool]:
    """For each core module (imported now if it was not yet): loaded from a compiled build?"""
    result: dict[str, bool] = {}
    for name in CORE_MODULES:
        module = importlib.import_module(name)
        result[name] = isinstance(
            getattr(module, "__loader__", None), importlib.machinery.ExtensionFileLoader
        )
    return result


def describe() -> str:
    """One line for logs and benches: which form of the core this process runs."""
    flags = compiled_modules()
    if all(flags.values()):
        return "compiled core (mypyc)"
    if not any(flags.values()):
        if os.environ.get(PURE_ENV) == "1":
            reason = f"{PURE_ENV}=1"
        else:
            reason = {"none": "no compiled build", "stale": "the compiled build is stale"}.get(
                build_state(), "compiled build not loaded"
            )
        return f"pure-Python core ({reason})"
    pure = ", ".join(name.rpartition(".")[2] for name, flag in flags.items() if not flag)
    return f"partly compiled core (pure: {pure})"


__all__ = [
    "CORE_MODULES",
    "PURE_ENV",
    "STAMP_PATH",
    "PureSourceFinder",
    "build_state",
    "compiled_modules",
    "describe",
    "extension_paths",
    "install_pure_finder",
    "source_digests",
    "source_path",
    "write_stamp",
]
