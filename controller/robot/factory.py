"""The one place that turns a device configuration into a ``Robot``.

``device.driver`` chooses the implementation: ``"sim"`` builds a ``SimRobot`` (with an optional
virtual patient), ``"modbus"`` the fieldbus driver ``controller.robot.modbus.ModbusRobot``,
``"canopen"`` the CiA 402 driver ``controller.robot.canopen.CanopenRobot``; both are imported
only when asked for so the simulator runs without the fieldbus stacks. No other module decides
between simulation and hardware.

For the simulator, ``[driver_options]`` of the device file may set any scalar ``SimConfig``
field (for example ``force_noise_n = 0.8``); ``sim_config`` passed in code takes precedence.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
from collections.abc import Callable
from typing import Any, cast

from controller.device import DeviceConfig, DeviceError
from controller.robot.base import Robot
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimConfig, SimRobot

__all__ = ["make_robot", "sim_config_from_options"]

logger = logging.getLogger(__name__)

_DRIVER_MODULES = {"modbus": "controller.robot.modbus", "canopen": "controller.robot.canopen"}


def sim_config_from_options(device: DeviceConfig) -> SimConfig:
    """The simulator configuration a device file asks for (defaults where it says nothing).

    Raises:
        DeviceError: an option that is not a scalar ``SimConfig`` field, or a bad value.
    """
    scalar_fields = {item.name for item in dataclasses.fields(SimConfig) if item.name != "home_mm"}
    # SimConfig validates every value (numbers only, finite, in range) itself.
    options: dict[str, Any] = dict(device.driver_options)
    unknown = sorted(set(options) - scalar_fields)
    if unknown:
        raise DeviceError(
            f"driver_options: unknown simulator option(s) {', '.join(unknown)} "
            f"(known: {', '.join(sorted(scalar_fields))})"
        )
    for name, value in options.items():
        # Checked here as SimConfig's sources check it: the compiled SimConfig would turn a
        # bool into a float, or refuse a string without naming the option.
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise DeviceError(f"driver_options: sim config {name} must be a number, got {value!r}")
    try:
        return SimConfig(**options)
    except (TypeError, ValueError) as exc:
        raise DeviceError(f"driver_options: {exc}") from exc


def make_robot(
    device: DeviceConfig,
    now: Callable[[], float],
    *,
    patient: VirtualPatient | None = None,
    seed: int = 0,
    sim_config: SimConfig | None = None,
    period_s: float | None = None,
) -> Robot:
    """Build the robot a device configuration describes.

    Args:
        device: the device configuration (its ``driver`` picks the implementation).
        now: the controller's clock, s; the robot's timestamps refer to it.
        patient: the virtual patient on a simulated pedal (simulator only).
        seed: seeds the simulator's sensor noise (simulator only).
        sim_config: simulator parameters; None = from the device's ``driver_options``.
        period_s: the control loop's period, s (the CANopen driver's SYNC period; None: the
            default 2 ms).

    Returns:
        a ``SimRobot``, ``ModbusRobot`` or ``CanopenRobot``, behind the ``Robot`` protocol.

    Raises:
        DeviceError: the driver is not available in this installation, its options are wrong,
            or simulator-only arguments were given for a real robot.
    """
    if device.driver == "sim":
        config = sim_config if sim_config is not None else sim_config_from_options(device)
        logger.info("robot %r: simulated (seed %d, patient: %s)", device.name, seed, bool(patient))
        return SimRobot(device, now, patient=patient, config=config, seed=seed)
    if device.driver in _DRIVER_MODULES:
        if patient is not None or sim_config is not None:
            raise DeviceError(
                f"device {device.name!r} is a real robot (driver {device.driver!r}): a virtual "
                "patient or a simulator configuration needs driver 'sim'"
            )
        try:
            module = importlib.import_module(_DRIVER_MODULES[device.driver])
        except ModuleNotFoundError as exc:
            raise DeviceError(
                f"device {device.name!r}: the {device.driver} driver is not available in this "
                f"installation (missing module {exc.name})"
            ) from exc
        logger.info("robot %r: %s driver", device.name, device.driver)
        if device.driver == "canopen":
            options = {} if period_s is None else {"period_s": period_s}
            return cast("Robot", module.CanopenRobot.from_device(device, now, **options))
        return cast("Robot", module.ModbusRobot.from_device(device, now))
    raise DeviceError(f"device {device.name!r}: unknown driver {device.driver!r}")
