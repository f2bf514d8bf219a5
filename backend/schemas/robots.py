"""Robots: registered controllers, authenticated by a robot token."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

from pydantic import Field, StringConstraints

from backend.schemas.common import RequestModel, ResponseModel

RobotName = Annotated[
    str,
    StringConstraints(
        strip_whitespace=True, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$"
    ),
]


class RobotCreate(RequestModel):
    name: RobotName = Field(description="letters, digits, '.', '_', '-'")


class RobotPublic(ResponseModel):
    id: int
    name: str
    token_prefix: str = Field(description="the token's first characters, to tell tokens apart")
    device: dict[str, Any] | None = Field(
        description="geometry and hard limits as last reported by the controller"
    )
    software_version: str | None
    last_seen_at: dt.datetime | None
    created_at: dt.datetime


class RobotCreated(RobotPublic):
    token: str = Field(description="the robot token: shown this once, give it to the controller")


class RobotsPublic(ResponseModel):
    items: list[RobotPublic]
    count: int


class RobotHello(RequestModel):
    """What a controller reports about itself when it connects."""

    software_version: Annotated[
        str, StringConstraints(strip_whitespace=True, min_length=1, max_length=64)
    ]
    device: dict[str, Any] = Field(description="geometry and hard limits of the device file")
