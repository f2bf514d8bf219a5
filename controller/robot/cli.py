"""``helrr robot ...``: the fieldbus tools of the ``helrr robot`` group.

- ``helrr robot drive-sim --device FILE``: the CiA 402 drive simulator
  (``controller.robot.drive_sim``) on the bus the device file's ``[canopen]`` section names
  (``--interface``/``--channel``/``--port`` override it), until SIGINT/SIGTERM.

- ``helrr robot commission --device FILE [--yes]``: commissioning
  (``controller.commission.run``), for a Modbus or a CANopen robot.

This module imports only argparse: the handlers import the fieldbus stacks.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

__all__ = ["add_drive_sim_arguments", "add_robot_commands"]

logger = logging.getLogger(__name__)


def add_drive_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """The drive simulator's command-line options (``helrr robot drive-sim``)."""
    parser.add_argument("--device", type=Path, required=True, metavar="FILE",
                        help="device file with a [canopen] section")  # fmt: skip
    parser.add_argument("--interface", help="python-can interface (default: the device file's)")
    parser.add_argument("--channel", help="python-can channel (default: the device file's)")
    parser.add_argument("--port", type=int, help="udp_multicast port (default: the device file's)")
    parser.add_argument("--task", choices=("none", "motomed", "cpm"), default="motomed",
                        help="what the patient does once the pedal is on its path")  # fmt: skip
    parser.add_argument("--direction", choices=("ccw", "cw"), default="ccw")
    parser.add_argument("--task-anywhere", action="store_true",
                        help="the patient begins as soon as the drives are enabled, wherever the "
                        "pedal is (default: once it is on the path)")  # fmt: skip
    parser.add_argument("--unhomed", action="store_true",
                        help="start the encoders at arbitrary counts (homing needed)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the patient and the sensor")
    parser.add_argument("--patient-seed", type=int,
                        help="seed of the patient alone (default: --seed)")  # fmt: skip
    parser.add_argument("--start-mm", metavar="X,Y,Z",
                        help="put the pedal here at rest before starting (mm; default: the "
                        "simulator's rest position)")  # fmt: skip
    parser.add_argument("--no-realtime", action="store_true",
                        help="normal scheduling (default: SCHED_FIFO one below the control loop, "
                        "memory locked, where permitted)")  # fmt: skip
    parser.add_argument("--cpu", type=int, metavar="N",
                        help="run on CPU N only (as helrr controller --cpu)")  # fmt: skip
    parser.add_argument("--sync-spin-s", type=float, metavar="S",
                        help="busy-poll the bus this long before each expected SYNC (s; 0: "
                        "block; the SYNC period or more: poll always, a whole core; default "
                        "0.5 ms, controller.robot.sync_receiver)")  # fmt: skip
    parser.add_argument("--ready-file", type=Path, help="written once the nodes are on the bus")


def _drive_sim(args: argparse.Namespace) -> int:
    from controller.robot.drive_sim import run_from_args  # noqa: PLC0415 (keeps --help fast)

    return run_from_args(args)


def _commission(args: argparse.Namespace) -> int:
    from controller.commission.run import run_from_args  # noqa: PLC0415 (keeps --help fast)

    return run_from_args(args.device, yes=args.yes)


def add_robot_commands(
    commands: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    """Register the fieldbus tools in the ``helrr robot`` group (which ``backend.cli`` owns,
    beside ``helrr robot register``)."""
    drive_sim = commands.add_parser(
        "drive-sim",
        help="simulate the robot's CiA 402 drives and force node on a CAN bus",
        description="Three CiA 402 drives and a force-sensor node (canopen LocalNodes from the "
        "shipped EDS files) backed by the simulated robot and its virtual patient, on the bus "
        "the device file's [canopen] section names (docs/hardware.md).",
    )
    add_drive_sim_arguments(drive_sim)
    drive_sim.set_defaults(handler=_drive_sim)
    commission = commands.add_parser(
        "commission",
        help="bring up a robot step by step and write its calibration file",
        description="Walk through commissioning a hardware robot (docs/commissioning.md): bus "
        "scan and identity, configuration read back, homing, force tare, a small slow "
        "direction and scale check of each actuator; stops at the first failure. Writes the "
        "report and, when every step passed, the calibration file helrr controller loads, "
        "both beside the device file.",
    )
    commission.add_argument("--device", type=Path, required=True, metavar="FILE",
                            help="device file of the robot (driver modbus or canopen)")  # fmt: skip
    commission.add_argument("--yes", action="store_true",
                            help="move the actuators without asking first")  # fmt: skip
    commission.set_defaults(handler=_commission)
