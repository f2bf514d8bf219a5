"""What the UI knows of a robot's link (``RobotPresence``): online, last status, view port, and
the worker holding it. The worker with the link publishes it on the ``robots`` channel; every
worker keeps a table of it, and a remote entry not refreshed within ``PRESENCE_TTL_S`` counts
as offline."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Final

PRESENCE_TTL_S: Final = 10.0
"""A robot linked to another worker counts as offline when not heard of for this long (status
messages arrive at 1–10 Hz)."""


@dataclass(slots=True)
class RobotPresence:
    """What the UI shows of a robot's link: online, its last status, and its view."""

    robot_id: int
    name: str
    online: bool
    worker: str
    state: str | None = None
    session_id: str | None = None
    software_version: str | None = None
    view_port: int | None = None
    connected_at: str | None = None
    status: dict[str, Any] | None = None
    cause: dict[str, Any] | None = None
    """Why the robot is latched (``RobotLink.cause``), else None."""
    seen_monotonic_s: float = field(default=0.0, repr=False)

    def message(self) -> dict[str, Any]:
        """The ``robot`` live message of this presence."""
        return {
            "type": "robot",
            "robot_id": self.robot_id,
            "name": self.name,
            "online": self.online,
            "worker": self.worker,
            "state": self.state,
            "session_id": self.session_id,
            "software_version": self.software_version,
            "view_port": self.view_port,
            "connected_at": self.connected_at,
            "status": self.status,
            "cause": self.cause,
        }
