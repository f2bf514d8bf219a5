"""The commissioning walk-through and the steps every driver shares.

:class:`Walkthrough` runs numbered steps, prints each with its result, and stops at the first
failure (:class:`CommissioningFailed`): a robot is never moved after a check it failed. The
steps here only need the Robot protocol: the force tare at rest (:func:`tare_force`) and the
direction and scale check of each actuator (:func:`check_axes`), a small, slow, force-limited
move toward the middle of the stroke and back.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from controller.calibration import MAX_FORCE_OFFSET_N
from controller.commission.analysis import AxisCheck, Tare, axis_check, tare
from controller.commission.config import CommissioningConfig
from controller.device import DeviceConfig
from controller.kinematics import Vec3
from controller.robot.base import Robot, RobotError, RobotFlags, RobotState

TICK_S = 0.01
"""Command and read period of the moves and samples, s (100 Hz: commissioning is slow)."""
FIRST_STATE_TIMEOUT_S = 2.0
SETTLE_S = 0.4
"""Zero command held after a move before its end is read, s."""
_STOP_FLAGS = RobotFlags.DRIVE_FAULT | RobotFlags.ESTOP_INPUT
_ZERO: Vec3 = (0.0, 0.0, 0.0)


class CommissioningFailed(Exception):  # noqa: N818 (it reads as the outcome it is)
    """A step failed; commissioning stopped there. ``step`` is its title."""

    def __init__(self, step: str, reason: str) -> None:
        super().__init__(f"{step}: {reason}")
        self.step = step
        self.reason = reason


@dataclass
class StepRecord:
    number: int
    title: str
    ok: bool
    detail: str


@dataclass
class Walkthrough:
    """Numbered steps printed with their results through ``out``; stops at the first failure."""

    out: Callable[[str], None]
    total: int
    records: list[StepRecord] = field(default_factory=list)

    async def step(self, title: str, action: Callable[[], Awaitable[str]]) -> None:
        """Run ``action`` (its result: one line for the engineer); a ValueError, RobotError or
        TimeoutError it raises fails the step and raises CommissioningFailed."""
        number = len(self.records) + 1
        self.out(f"[{number}/{self.total}] {title} ...")
        try:
            detail = await action()
        except (ValueError, RobotError, TimeoutError, OSError) as exc:
            reason = " ".join(str(exc).split()) or type(exc).__name__
            self.records.append(StepRecord(number, title, False, reason))
            self.out(f"      FAILED: {reason}")
            self.out("      Commissioning stopped: fix this and run it again.")
            raise CommissioningFailed(title, reason) from exc
        self.records.append(StepRecord(number, title, True, detail))
        for line in detail.splitlines():
            self.out(f"      ok: {line}")

    def report_lines(self) -> list[str]:
        lines = []
        for record in self.records:
            verdict = "ok" if record.ok else "FAILED"
            lines.append(f"[{record.number}/{self.total}] {record.title}: {verdict}")
            lines += [f"    {line}" for line in record.detail.splitlines()]
        return lines


async def tare_force(robot: Robot, config: CommissioningConfig) -> Tare:
    """Average the force at rest for ``config.tare_s`` (drives as they are: disabled, brakes
    holding); each distinct sensor sample counts once. Raises ValueError (see ``tare``)."""
    await first_state(robot)
    forces: list[float] = []
    last_sample_s = -math.inf
    end_s = time.monotonic() + config.tare_s
    while time.monotonic() < end_s:
        state = await robot.read()
        if state.force_timestamp_s != last_sample_s:
            last_sample_s = state.force_timestamp_s
            forces.append(state.mcf_n)
        await asyncio.sleep(TICK_S)
    return tare(forces, config.force_noise_limit_n, MAX_FORCE_OFFSET_N)


async def first_state(robot: Robot, timeout_s: float = FIRST_STATE_TIMEOUT_S) -> RobotState:
    """Read until the robot delivers a state (a cyclic driver's first process data arrives
    after its first exchange); the last RobotError once ``timeout_s`` has passed."""
    deadline_s = time.monotonic() + timeout_s
    while True:
        try:
            return await robot.read()
        except RobotError:
            if time.monotonic() > deadline_s:
                raise
            await asyncio.sleep(TICK_S)


async def settled_state(robot: Robot, duration_s: float = SETTLE_S) -> RobotState:
    """Command zero for ``duration_s`` and return the last state read."""
    state = await robot.read()
    end_s = time.monotonic() + duration_s
    while time.monotonic() < end_s:
        await robot.command(_ZERO)
        await asyncio.sleep(TICK_S)
        state = await robot.read()
    return state


async def move_axis(
    robot: Robot,
    device: DeviceConfig,
    actuator: int,
    travel_mm: float,
    force_baseline_n: float,
) -> tuple[RobotState, RobotState, float]:
    """Move ``actuator`` (1..3) by ``travel_mm`` at the check speed, the others held at zero.

    Output: the settled state before and after, and the travel commanded (mm: speed × the time
    the command was applied). Stops at once (zero command) and raises ValueError when the force
    departs from ``force_baseline_n`` by more than the check's limit, a length leaves the
    stroke, or a drive fault or e-stop shows.
    """
    config = device.commissioning
    geometry = device.geometry
    speed = math.copysign(config.check_speed_mm_s, travel_mm)
    command: Vec3 = tuple(speed if i == actuator - 1 else 0.0 for i in range(3))  # type: ignore[assignment]
    start = await settled_state(robot)
    duration_s = abs(travel_mm) / config.check_speed_mm_s
    began_s = time.monotonic()
    zero_sent_s = began_s
    try:
        while time.monotonic() - began_s < duration_s:
            await robot.command(command)
            await asyncio.sleep(TICK_S)
            state = await robot.read()
            if state.flags & _STOP_FLAGS:
                raise ValueError(f"actuator {actuator}: the robot reports {state.flags!r}")
            if abs(state.mcf_n - force_baseline_n) > config.check_force_limit_n:
                raise ValueError(
                    f"actuator {actuator}: force {state.mcf_n:.1f} N, more than "
                    f"{config.check_force_limit_n:g} N from rest: is the pedal blocked?"
                )
            for number, length in enumerate(state.lengths_mm, start=1):
                if not geometry.stroke_min_mm - 1.0 <= length <= geometry.stroke_max_mm + 1.0:
                    raise ValueError(f"actuator {number} left its stroke ({length:.1f} mm)")
        zero_sent_s = time.monotonic()
    finally:
        await robot.command(_ZERO)
    end = await settled_state(robot)
    return start, end, speed * (zero_sent_s - began_s)


async def check_axes(
    robot: Robot,
    device: DeviceConfig,
    force_baseline_n: float,
    observed: Callable[[int, float], bool],
) -> list[AxisCheck]:
    """The direction and scale check of actuators 1, 2, 3, each toward the middle of its stroke
    and back.

    The encoder must count the commanded travel (``axis_check``: a drive whose velocity and
    position units or polarities disagree, a drive that does not follow, swapped node ids);
    ``observed(actuator, travel_mm)`` then asks the engineer whether the actuator really got
    longer (travel > 0) or shorter, the one thing no encoder can tell (a sign that is wrong in
    both directions reads consistently). Raises ValueError at the first actuator that fails.
    """
    config = device.commissioning
    middle_mm = 0.5 * (device.geometry.stroke_min_mm + device.geometry.stroke_max_mm)
    checks: list[AxisCheck] = []
    await robot.enable()
    try:
        for actuator in (1, 2, 3):
            state = await robot.read()
            outward = state.lengths_mm[actuator - 1] < middle_mm
            travel = config.check_travel_mm if outward else -config.check_travel_mm
            start, end, commanded = await move_axis(
                robot, device, actuator, travel, force_baseline_n
            )
            checks.append(
                axis_check(
                    actuator, commanded, start.lengths_mm, end.lengths_mm, config.scale_tolerance
                )
            )
            await move_axis(robot, device, actuator, -travel, force_baseline_n)
            if not observed(actuator, travel):
                way = "longer" if travel > 0 else "shorter"
                raise ValueError(
                    f"actuator {actuator} was not seen getting {way}: its sign in the device "
                    "file (or its motor wiring) is wrong"
                )
    finally:
        await robot.command(_ZERO)
        await robot.disable()
    return checks


def describe_checks(checks: list[AxisCheck]) -> str:
    return "\n".join(
        f"actuator {c.actuator}: commanded {c.commanded_mm:+.2f} mm, "
        f"encoder {c.measured_mm:+.2f} mm (×{c.ratio:.3f}, sign {c.sign:+d}), "
        f"others moved ≤ {c.crosstalk_mm:.2f} mm"
        for c in checks
    )
