"""Robots: registration and token management by admins (``/robots``), and the routes a
controller calls with its own robot token (``/robot/me``).

A robot token is shown once, at registration or rotation; only its SHA-256 is stored. Every
route under ``/api/v1/robot/`` takes robot tokens and refuses user credentials; every other
route refuses robot tokens. Deleting a robot keeps its sessions (their ``robot_id`` is cleared).
"""

from __future__ import annotations

import logging

from fastapi import APIRouter, status
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.api.deps import (
    AdminUser,
    ClockDep,
    CurrentRobot,
    CurrentUser,
    IdPath,
    Pagination,
    SessionDep,
)
from backend.audit import record_audit
from backend.errors import Conflict, NotFound
from backend.models import Robot
from backend.schemas.robots import (
    RobotCreate,
    RobotCreated,
    RobotHello,
    RobotPublic,
    RobotsPublic,
)
from backend.security import hash_token, new_token, token_display_prefix

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/robots", tags=["robots"])
robot_router = APIRouter(prefix="/robot", tags=["robot link"])


def get_robot(*, db: Session, robot_id: int) -> Robot:
    """The robot with ``robot_id``, or NotFound."""
    robot = db.get(Robot, robot_id)
    if robot is None:
        raise NotFound(f"no robot {robot_id}")
    return robot


def register_robot(*, db: Session, name: str) -> tuple[Robot, str]:
    """Add a robot (flushed, not committed); returns it and its new token.

    Raises:
        Conflict: the name is taken.
    """
    if db.scalar(select(Robot.id).where(Robot.name == name)) is not None:
        raise Conflict(f"robot name {name!r} is taken")
    token = new_token("robot")
    robot = Robot(name=name, token_hash=hash_token(token), token_prefix=token_display_prefix(token))
    db.add(robot)
    db.flush()
    return robot, token


def _created(robot: Robot, token: str) -> RobotCreated:
    return RobotCreated(**RobotPublic.model_validate(robot).model_dump(), token=token)


@router.post("", response_model=RobotCreated, status_code=status.HTTP_201_CREATED)
def create_robot(body: RobotCreate, admin: AdminUser, db: SessionDep) -> RobotCreated:
    """Register a robot; its token is in this response only."""
    robot, token = register_robot(db=db, name=body.name)
    record_audit(db, actor=admin, action="robot.create", object_type="robot", object_id=robot.id)
    try:
        db.commit()
    except IntegrityError as exc:
        db.rollback()
        raise Conflict(f"robot name {body.name!r} is taken") from exc
    return _created(robot, token)


@router.get("", response_model=RobotsPublic)
def list_robots(user: CurrentUser, db: SessionDep, page: Pagination) -> RobotsPublic:
    """Registered robots, by name."""
    count = db.scalar(select(func.count()).select_from(Robot)) or 0
    rows = db.scalars(
        select(Robot).order_by(Robot.name).limit(page.limit).offset(page.offset)
    ).all()
    return RobotsPublic(items=[RobotPublic.model_validate(row) for row in rows], count=count)


@router.get("/{robot_id}", response_model=RobotPublic)
def read_robot(robot_id: IdPath, user: CurrentUser, db: SessionDep) -> Robot:
    return get_robot(db=db, robot_id=robot_id)


@router.post("/{robot_id}/token", response_model=RobotCreated)
def rotate_robot_token(robot_id: IdPath, admin: AdminUser, db: SessionDep) -> RobotCreated:
    """Replace the robot's token (the old one stops working at once); the new one is in this
    response only."""
    robot = get_robot(db=db, robot_id=robot_id)
    token = new_token("robot")
    robot.token_hash = hash_token(token)
    robot.token_prefix = token_display_prefix(token)
    record_audit(
        db, actor=admin, action="robot.rotate_token", object_type="robot", object_id=robot.id
    )
    db.commit()
    return _created(robot, token)


@router.delete("/{robot_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_robot(robot_id: IdPath, admin: AdminUser, db: SessionDep) -> None:
    """Remove a robot; its token stops working and its sessions stay (without the robot)."""
    robot = get_robot(db=db, robot_id=robot_id)
    record_audit(
        db,
        actor=admin,
        action="robot.delete",
        object_type="robot",
        object_id=robot.id,
        detail={"name": robot.name},
    )
    db.delete(robot)
    db.commit()


@robot_router.get("/me", response_model=RobotPublic)
def robot_me(robot: CurrentRobot) -> Robot:
    """The calling robot's registration."""
    return robot


@robot_router.put("/me/device", response_model=RobotPublic)
def robot_hello(body: RobotHello, robot: CurrentRobot, db: SessionDep, clock: ClockDep) -> Robot:
    """Record the controller's software version and device (geometry, hard limits)."""
    robot.software_version = body.software_version
    robot.device = body.device
    robot.last_seen_at = clock()
    db.commit()
    return robot
