"""A hardware robot with its calibration applied (``controller.calibration``).

``CalibratedRobot`` wraps the driver ``helrr controller`` built from a device file with the
calibration commissioning wrote beside it: each actuator's home offset is added to its length
and the force sensor's tare offset is subtracted from the force. Velocities, commands and the
rest of the protocol pass through unchanged (sign and scale are the driver's, from the device
file, and were confirmed by commissioning). A non-finite reading stays non-finite.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from controller.calibration import Calibration
from controller.kinematics import Vec3
from controller.robot.base import Robot, RobotState


class CalibratedRobot:
    """``robot`` with ``calibration``'s home offsets (mm) and force offset (N) applied.

    ``robot`` must have ``emergency_halt()`` (both hardware drivers do; the loop's watchdog
    calls it); TypeError otherwise.
    """

    def __init__(self, robot: Robot, calibration: Calibration) -> None:
        halt = getattr(robot, "emergency_halt", None)
        if not callable(halt):
            raise TypeError(f"{type(robot).__name__} has no emergency_halt()")
        self._halt: Callable[[], None] = halt
        self.robot = robot
        self.calibration = calibration
        offsets = [actuator.home_offset_mm for actuator in calibration.actuators]
        self._offsets_mm: Vec3 = (offsets[0], offsets[1], offsets[2])
        self._force_offset_n = calibration.force.offset_n

    def apply(self, state: RobotState) -> RobotState:
        """The calibrated ``state`` (lengths + home offsets, force − tare offset)."""
        lengths = state.lengths_mm
        offsets = self._offsets_mm
        return RobotState(
            lengths_mm=(lengths[0] + offsets[0], lengths[1] + offsets[1], lengths[2] + offsets[2]),
            velocities_mm_s=state.velocities_mm_s,
            mcf_n=state.mcf_n - self._force_offset_n,
            timestamp_s=state.timestamp_s,
            force_timestamp_s=state.force_timestamp_s,
            flags=state.flags,
        )

    async def read(self) -> RobotState:
        return self.apply(await self.robot.read())

    async def command(self, velocities_mm_s: Vec3) -> None:
        await self.robot.command(velocities_mm_s)

    async def enable(self) -> None:
        await self.robot.enable()

    async def disable(self) -> None:
        await self.robot.disable()

    async def estop(self) -> None:
        await self.robot.estop()

    def emergency_halt(self) -> None:
        self._halt()

    def __getattr__(self, name: str) -> Any:
        # The driver's own extras (CanopenRobot.report_to, ModbusRobot.endpoint...) pass through.
        if name == "robot":  # not set yet (during construction or unpickling)
            raise AttributeError(name)
        return getattr(self.robot, name)
