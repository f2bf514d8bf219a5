"""The robot a controller drives, assembled from its device file the same way wherever the loop
runs (in ``helrr controller``'s real-time loop process or, with ``--one-process``, beside the
link): the driver, its calibration, the simulator's start on the path, a fieldbus driver's own
detections routed into the loop's safety events, and its start-up before the first tick."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from controller.calibration import load_for_controller
from controller.device import DeviceConfig
from controller.robot.base import Robot, RobotError
from controller.robot.calibrated import CalibratedRobot
from controller.robot.factory import make_robot
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimRobot
from controller.trajectory import DEFAULT_CIRCLE

logger = logging.getLogger(__name__)

Report = Callable[..., None]
"""``ControlLoop.report``: (kind, message, *, value, threshold)."""


def build_robot(device: DeviceConfig, device_path: Path, now: Callable[[], float], *,
                patient: VirtualPatient | None, seed: int, period_s: float,
                uncalibrated: bool) -> Robot:  # fmt: skip
    """The driver for ``device`` with its calibration applied (raises CalibrationError for a
    hardware driver without one, unless ``uncalibrated``)."""
    calibration = load_for_controller(device, device_path, uncalibrated=uncalibrated)
    robot: Robot = make_robot(device, now, patient=patient, seed=seed, period_s=period_s)
    if calibration is not None:
        robot = CalibratedRobot(robot, calibration)
    if isinstance(robot, SimRobot):
        # The patient needs the pedal on a path; the simulator starts at the circle's centre.
        robot.place(DEFAULT_CIRCLE.point_at(0.0))
    return robot


def route_reports(robot: Robot, report: Report) -> None:
    """A fieldbus driver's own detections (EMCY, heartbeat loss) become safety events."""
    report_to = getattr(robot, "report_to", None)
    if report_to is not None:
        report_to(lambda kind, message, value, threshold: report(
            kind, message, value=value, threshold=threshold))  # fmt: skip


async def connect_robot(robot: Robot) -> None:
    """A fieldbus driver's start-up (CANopen's SDO configuration) before the first tick, so that
    the loop does not take it for a robot that does not answer; a failure is logged and left to
    the loop, whose reads retry it."""
    connect = getattr(robot, "connect", None)
    if connect is None:
        return
    try:
        await connect()
    except RobotError as exc:
        logger.error("robot start-up failed (the loop retries): %s", exc)


__all__ = ["build_robot", "connect_robot", "route_reports"]
