"""The Robot protocol: what the control loop needs from a robot, simulated or real.

A robot is three velocity-controlled linear actuators and one force sensor on the pedal. The
loop reads a ``RobotState`` each tick, computes actuator velocities and sends them with
``command``. ``SimRobot`` (``controller.robot.sim``) and the fieldbus driver are equal
implementations chosen by ``controller.robot.factory.make_robot``; nothing else in the
controller knows which one it talks to.

Conventions:

- actuator lengths pin to pin in mm, actuator 1 to 3 in the order of DESIGN.md §5;
  velocities in mm/s, positive = extending;
- MCF (man-machine contact force) in N along the sensor axis, positive = push (the patient
  extends the leg, pushing the pedal away from the hip along the leg axis), negative = pull;
- timestamps in seconds on the clock injected into the robot (``Clock.now``).

Exceptions::

    RobotError                 anything the robot layer reports as failed
    ├── CommTimeout            no answer from the robot in time (the command may not have arrived)
    ├── DriveFault             a drive refuses to run (e.g. enable() while its fault is active)
    └── CommandRejected        a command the robot will not execute (non-finite velocity)

A fault that the robot reports while still answering (an e-stop input, a drive fault, a
saturated force sensor) is not an exception: it comes back in ``RobotState.flags`` so that the
safety supervisor sees it in the same tick as the measurements.
"""

from __future__ import annotations

from typing import Protocol

from controller.kinematics import Vec3
from controller.robot.reading import ROBOT_FLAGS_MASK, RobotFlags, RobotState

__all__ = [
    "ROBOT_FLAGS_MASK",
    "CommTimeout",
    "CommandRejected",
    "DriveFault",
    "Robot",
    "RobotError",
    "RobotFlags",
    "RobotState",
]


class Robot(Protocol):
    """A robot as the control loop sees it. All methods are coroutines; none blocks the loop.

    Semantics every implementation keeps:

    - ``read()`` returns the latest state; it raises ``CommTimeout`` when the robot does not
      answer in time.
    - ``command(v)`` sets the three actuator velocity set-points (mm/s). It is ignored while the
      drives are disabled or an e-stop is latched; a non-finite value raises
      ``CommandRejected`` and the robot brakes.
    - ``enable()`` powers the drives with a zero set-point (so it never moves the robot) and
      clears a latched software e-stop; it raises ``DriveFault`` while a drive fault is active.
    - ``disable()`` removes power after a controlled stop; the brakes close at rest.
    - ``estop()`` latches ESTOP_INPUT and brakes at once.
    """

    async def read(self) -> RobotState:
        """The latest state of the robot.

        Raises:
            CommTimeout: the robot did not answer in time.
        """
        ...

    async def command(self, velocities_mm_s: Vec3) -> None:
        """Set the actuator velocity set-points, mm/s (actuators 1–3, positive = extending).

        Raises:
            CommandRejected: a non-finite velocity (the robot brakes instead).
            CommTimeout: the command could not be delivered.
        """
        ...

    async def enable(self) -> None:
        """Power the drives at zero velocity and clear a latched software e-stop.

        Raises:
            DriveFault: a drive fault is active.
            CommTimeout: the robot did not answer.
        """
        ...

    async def disable(self) -> None:
        """Stop and power down the drives; the brakes close once the actuators are at rest.

        Raises:
            CommTimeout: the robot did not answer (use ``estop()``, which does not need it).
        """
        ...

    async def estop(self) -> None:
        """Emergency stop: latch ESTOP_INPUT and brake now.

        On hardware the stop circuit is hardwired; an implementation attempts it even while the
        link is down and raises ``CommTimeout`` only if it could not confirm it.
        """
        ...


class RobotError(Exception):
    """Base class of the errors the robot layer raises."""


class CommTimeout(RobotError):  # noqa: N818 (names of the shared contract)
    """The robot did not answer within its timeout; a command may not have arrived."""


class DriveFault(RobotError):  # noqa: N818 (names of the shared contract)
    """A drive is in fault and refuses to run."""


class CommandRejected(RobotError):  # noqa: N818 (names of the shared contract)
    """A command the robot refuses to execute (for example a non-finite velocity)."""
