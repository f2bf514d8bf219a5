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

from dataclasses import dataclass
from enum import IntFlag
from typing import Final, Protocol

from controller.kinematics import Vec3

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


class RobotFlags(IntFlag):
    """Status bits a robot reports with each state (the telemetry column ``flags``, u32).

    The robot owns bits 0–15 (``ROBOT_FLAGS_MASK``); bits 16–31 are left to the safety
    supervisor, which may OR its own bits into the same telemetry column.
    """

    NONE = 0
    ENABLED = 1 << 0
    """The drives' power stages are on and follow velocity commands."""
    ESTOP_INPUT = 1 << 1
    """An emergency stop is latched (``estop()`` or the hardware input); the brakes hold."""
    DRIVE_FAULT = 1 << 2
    """A drive reports a fault (over-current, over-temperature, encoder error...) and is off."""
    FORCE_SATURATED = 1 << 3
    """The force reading is at the sensor's range limit: the true force may be larger."""
    STROKE_LIMIT = 1 << 4
    """An actuator is at (or past) a mechanical end of its stroke."""
    COMM_FAULT = 1 << 5
    """At least one exchange with the robot failed since the previous successful read."""
    BRAKE_ENGAGED = 1 << 6
    """The holding brakes are closed (drives off and at rest, or an e-stop)."""
    SIMULATED = 1 << 7
    """The state comes from a simulator, not from hardware (never mix it into clinical data)."""


ROBOT_FLAGS_MASK: Final = 0xFFFF
"""The bits of the telemetry ``flags`` column that belong to ``RobotFlags``."""


@dataclass(frozen=True, slots=True)
class RobotState:
    """One reading of the robot.

    Attributes:
        lengths_mm: actuator lengths pin to pin, mm (encoder resolution).
        velocities_mm_s: measured actuator velocities, mm/s, positive = extending.
        mcf_n: contact force along the sensor axis, N, positive = push.
        timestamp_s: when the positions were sampled, s on the injected clock.
        force_timestamp_s: when the force was sampled, s on the same clock; it stops
            advancing when the force sensor stops delivering, so staleness of the force is
            detectable apart from the positions.
        flags: status bits.
    """

    lengths_mm: Vec3
    velocities_mm_s: Vec3
    mcf_n: float
    timestamp_s: float
    force_timestamp_s: float
    flags: RobotFlags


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
