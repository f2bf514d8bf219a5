"""The controller process's defaults, in one import-light place.

``helrr controller --help`` prints these very values (its help text is built from them, so it
cannot drift from the code), and ``ControllerOptions``, ``SafetyConfig`` and ``ControlLoop``
take their defaults from here. Nothing here imports numpy or pydantic: ``helrr --help`` stays
fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

DATA_DIR: Final = Path("data/controller")
"""Where the controller keeps its journal (``<data dir>/journal``)."""

VIEW_PORT: Final = 8080
"""Port of the 3-D view on 127.0.0.1."""

PERIOD_S: Final = 0.002
"""Control period until a session sets its own, s (500 Hz)."""

LINK_HOLD_S: Final = 30.0
"""A session held this long without the backend is stopped, s."""

WATCHDOG_S: Final = 0.25
"""The watchdog thread halts the robot when no tick ran for this long, s."""

MAX_MISSED_DEADLINES: Final = 10
"""Consecutive ticks started a whole period late that make a deadline streak."""

STALE_PERIODS: Final = 2.0
"""A position or force sample older than this many periods is stale."""

ARM_AFTER_TICKS: Final = 100
"""On-time ticks since the last deadline streak before the robot is armed (0.2 s at 500 Hz)."""

JOURNAL_RESERVE_S: Final = 600.0
"""Free space the data directory must have before a session starts, in seconds of journal at
the session's period (10 minutes)."""
