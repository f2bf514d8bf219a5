"""Builds the compiled pure core (mypyc) when HELRR_COMPILE_CORE=1; everything else about the
package is in pyproject.toml. Without the variable (an editable install, ``pip install .``) the
package is pure Python. ``scripts/build_core.py`` builds in place for a checkout; the Dockerfile
builds a wheel with HELRR_COMPILE_CORE=1 (docs/realtime.md)."""

import os
import sys
from pathlib import Path

from setuptools import setup

ext_modules = []
if os.environ.get("HELRR_COMPILE_CORE") == "1":
    from mypyc.build import mypycify

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from controller import core

    core.write_stamp()
    ext_modules = mypycify(
        [
            "--config-file",
            "scripts/mypyc.ini",
            *(str(core.source_path(name).relative_to(Path.cwd())) for name in core.CORE_MODULES),
        ],
        opt_level="3",
        group_name="controller._core",
        target_dir=os.environ.get("HELRR_CORE_BUILD_DIR", "build/mypyc"),
    )

setup(ext_modules=ext_modules)
