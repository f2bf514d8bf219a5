"""``helrr robot commission --device FILE``: bring up a robot step by step.

The walk-through depends on the device file's driver (the simulator needs no commissioning):

CANopen (``[canopen]``): 1 bus scan and identity of every node (0x1018 vendor, product,
revision, serial); 2 homing of each drive (CiA 402 mode 6 with the device file's
``[commissioning] homing_method``: an end-stop search within the stroke, or the current
position), the length at home checked; 3 configuration written (``CanopenRobot.connect``: mode,
heartbeat, SYNC period, limits, PDO mapping) and read back by SDO; 4 force-sensor tare; 5
direction and scale check of each actuator; 6 report and calibration.

Modbus (the register map of ``controller.robot.registers``): 1 connection and identity (map
and firmware versions); 2 configuration (the heartbeat watchdog) written and read back; 3 the
lengths checked within the stroke (the drive controller reports absolute lengths: no homing);
4 tare; 5 direction and scale check; 6 report and calibration.

The tare comes before the moves so that their force limit applies to a tared sensor. Each
step is printed with its result; the first failure stops the walk-through, no calibration is
written, a previous one is removed (``helrr controller`` then refuses the robot until it
passes), and the report says where it stopped. The report (``<stem>.commissioning.txt``) and
the calibration (``<stem>.calibration.toml``) are written beside the device file.
"""

from __future__ import annotations

import asyncio
import datetime
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

from controller.calibration import (
    ActuatorCalibration,
    Calibration,
    ForceCalibration,
    calibration_path,
    expected_scaling,
    report_path,
    write_calibration,
    write_text_atomically,
)
from controller.commission.analysis import AxisCheck, Tare
from controller.commission.steps import (
    TICK_S,
    CommissioningFailed,
    Walkthrough,
    check_axes,
    describe_checks,
    tare_force,
)
from controller.device import DeviceConfig, load_device
from controller.robot.base import Robot

STEPS: Final = 6


@dataclass
class Findings:
    """What the steps measured, for the calibration and the report."""

    identity: list[str] = field(default_factory=list)
    home_offsets_mm: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    tare: Tare | None = None
    checks: list[AxisCheck] = field(default_factory=list)


Confirm = Callable[[str], bool]


def confirm_from_terminal(question: str) -> bool:
    """Ask on the terminal; False without one (run with --yes to move unattended)."""
    if not sys.stdin.isatty():
        return False
    return input(f"{question} [y/N] ").strip().lower() in {"y", "yes"}


async def commission(
    device_path: Path,
    *,
    out: Callable[[str], None] = print,
    confirm: Confirm = confirm_from_terminal,
) -> bool:
    """Commission the robot of ``device_path``; True when every step passed.

    Writes the report beside the device file in any case and the calibration only on success.
    Raises DeviceError (a ValueError) for a bad device file or the simulator's.
    """
    device = load_device(device_path)
    if device.driver == "sim":
        raise ValueError(f"{device_path} drives the simulator: it needs no commissioning")
    started = datetime.datetime.now(datetime.UTC).replace(microsecond=0)
    walk = Walkthrough(out, STEPS)
    findings = Findings()
    out(f"Commissioning {device.name} {device.version} ({device.driver}) from {device_path}")
    calibration_file = calibration_path(device_path)
    ok = False
    try:
        if device.driver == "canopen":
            from controller.commission.canopen import commission_canopen  # noqa: PLC0415

            await commission_canopen(device, walk, findings, confirm)
        else:
            await _commission_modbus(device, walk, findings, confirm)
        report = report_path(device_path)

        async def save() -> str:
            calibration = _calibration(device, findings, started, report.name)
            write_calibration(calibration_file, calibration)
            return f"calibration {calibration_file}\nreport {report}"

        await walk.step("report and calibration file", save)
        ok = True
    except CommissioningFailed:
        if calibration_file.exists():
            calibration_file.unlink()
            out(f"The previous calibration {calibration_file.name} was removed: helrr controller "
                "refuses this robot until commissioning passes.")  # fmt: skip
    finally:
        text = _report(device, device_path, started, walk, ok=ok)
        write_text_atomically(report_path(device_path), text)
    out(
        "Commissioning passed."
        if ok
        else f"Commissioning FAILED; report {report_path(device_path)}"
    )
    return ok


def _calibration(
    device: DeviceConfig, findings: Findings, started: datetime.datetime, report: str
) -> Calibration:
    assert findings.tare is not None and len(findings.checks) == 3
    scaling = expected_scaling(device)
    actuators = tuple(
        ActuatorCalibration(sign, counts, check.ratio, offset)
        for (sign, counts), check, offset in zip(
            scaling, findings.checks, findings.home_offsets_mm, strict=True
        )
    )
    return Calibration(
        device_name=device.name,
        device_version=device.version,
        driver=device.driver,
        commissioned_utc=started.isoformat().replace("+00:00", "Z"),
        report=report,
        actuators=(actuators[0], actuators[1], actuators[2]),
        force=ForceCalibration(
            offset_n=findings.tare.offset_n,
            noise_n=findings.tare.noise_n,
            noise_limit_n=device.commissioning.force_noise_limit_n,
        ),
    )


def _report(
    device: DeviceConfig,
    device_path: Path,
    started: datetime.datetime,
    walk: Walkthrough,
    *,
    ok: bool,
) -> str:
    lines = [
        "HE-LRR commissioning report",
        f"device file: {device_path.resolve()}",
        f"device: {device.name} {device.version}, driver {device.driver}",
        f"started: {started.isoformat().replace('+00:00', 'Z')}",
        f"result: {'PASSED' if ok else 'FAILED'} "
        f"({sum(r.ok for r in walk.records)} of {STEPS} steps passed)",
        "",
        *walk.report_lines(),
        "",
    ]
    return "\n".join(lines)


def _ask_to_move(device: DeviceConfig, confirm: Confirm) -> str:
    config = device.commissioning
    question = (
        f"Each actuator will move {config.check_travel_mm:g} mm at {config.check_speed_mm_s:g} "
        "mm/s and back. Keep clear of the robot and the pedal. Move now?"
    )
    if not confirm(question):
        raise ValueError("the engineer did not confirm the move (answer y, or run with --yes)")
    return "confirmed"


async def tare_step(robot: Robot, findings: Findings, device: DeviceConfig) -> str:
    tare = await tare_force(robot, device.commissioning)
    findings.tare = tare
    return (
        f"offset {tare.offset_n:+.2f} N, noise {tare.noise_n:.2f} N "
        f"(limit {device.commissioning.force_noise_limit_n:g} N) over {tare.samples} samples"
    )


async def axes_step(
    robot: Robot, findings: Findings, device: DeviceConfig, confirm: Confirm
) -> str:
    _ask_to_move(device, confirm)
    assert findings.tare is not None

    def observed(actuator: int, travel_mm: float) -> bool:
        way = "longer" if travel_mm > 0 else "shorter"
        return confirm(f"Did actuator {actuator} get {travel_mm:+g} mm {way}, then return?")

    findings.checks = await check_axes(robot, device, findings.tare.offset_n, observed)
    seen = (
        "the physical direction was NOT observed (--yes): confirm it by eye before the first "
        "session"
        if confirm is confirm_unattended
        else "the engineer saw each actuator move the right way"
    )
    return f"{describe_checks(findings.checks)}\n{seen}"


async def _commission_modbus(
    device: DeviceConfig, walk: Walkthrough, findings: Findings, confirm: Confirm
) -> None:
    from controller.robot.modbus import ModbusRobot  # noqa: PLC0415
    from controller.robot.registers import DeviceStatus  # noqa: PLC0415

    robot = ModbusRobot.from_device(device, time.monotonic)
    geometry = device.geometry

    async def identify() -> str:
        await robot.connect()
        await robot.read_fresh()
        state = robot.last_device_state
        assert state is not None
        simulated = " (the device simulator)" if state.status & DeviceStatus.SIMULATED else ""
        findings.identity.append(
            f"{robot.endpoint}: register map {state.map_version >> 8}.{state.map_version & 0xFF}, "
            f"firmware {state.firmware_version}{simulated}"
        )
        return findings.identity[-1]

    async def configuration() -> str:
        await robot.read_fresh()
        state = robot.last_device_state
        assert state is not None
        wanted = int(device.driver_options.get("watchdog_ms", state.watchdog_ms))
        if state.watchdog_ms != wanted:
            raise ValueError(f"watchdog {wanted} ms written, {state.watchdog_ms} ms read back")
        return f"heartbeat watchdog {wanted} ms written, {state.watchdog_ms} ms read back"

    async def lengths() -> str:
        state = await robot.read_fresh()
        for number, length in enumerate(state.lengths_mm, start=1):
            if not geometry.stroke_min_mm <= length <= geometry.stroke_max_mm:
                raise ValueError(
                    f"actuator {number} reads {length} mm, outside the stroke "
                    f"{geometry.stroke_min_mm:g}–{geometry.stroke_max_mm:g} mm"
                )
        shown = ", ".join(f"{length:.2f}" for length in state.lengths_mm)
        return (
            f"absolute lengths {shown} mm, within the stroke (the drive controller homes "
            "itself: no homing over this register map)"
        )

    try:
        await walk.step("connection and drive controller identity", identify)
        await walk.step("configuration written and read back", configuration)
        await walk.step("lengths within the stroke (no homing needed)", lengths)
        await walk.step("force-sensor tare (nobody touches the pedal)",
                        lambda: tare_step(robot, findings, device))  # fmt: skip
        await walk.step("direction and scale check of each actuator",
                        lambda: axes_step(robot, findings, device, confirm))  # fmt: skip
    finally:
        await robot.close()


def run_from_args(device_path: Path, yes: bool) -> int:
    """The ``helrr robot commission`` handler: 0 passed, 1 failed (the report says why)."""
    confirm: Confirm = confirm_unattended if yes else confirm_from_terminal
    return 0 if asyncio.run(commission(device_path, confirm=confirm)) else 1


def confirm_unattended(question: str) -> bool:
    """``--yes``: every question answered yes, and the report says nobody watched."""
    print(f"      {question} yes (--yes: not observed by an engineer)")
    return True


__all__ = ["STEPS", "TICK_S", "commission", "run_from_args"]
