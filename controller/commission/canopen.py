"""The CANopen steps of commissioning: bus scan and identity, homing, configuration read back.

The scan, the identity and the homing use SDO alone on a network of their own (no SYNC, no
PDOs), before ``CanopenRobot`` configures and starts the nodes; the configuration is then read
back by SDO, and the tare and the direction check run through the driver's cyclic exchange
(``controller.commission.steps``). SDO calls block, so they run in a worker thread.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any, Final

import can
import canopen

from controller.commission.run import Confirm, Findings, axes_step, tare_step
from controller.commission.steps import TICK_S, Walkthrough
from controller.device import DeviceConfig
from controller.robot.can_bus import open_bus
from controller.robot.canopen import CanopenRobot
from controller.robot.canopen_config import CanopenConfig, DriveConfig
from controller.robot.canopen_od import sdo_entry
from controller.robot.cia402 import OperationMode, PowerState, Statusword, power_state

SCAN_WAIT_S: Final = 0.5
"""How long the bus scan listens for answers, s."""
HOME_TOLERANCE_MM: Final = 0.1
"""Largest difference between the length at home and the one homing should give, mm."""
_POLL_S: Final = 0.02


def _open_network(config: CanopenConfig) -> canopen.Network:
    options: dict[str, Any] = dict(config.bus_options)
    try:
        bus = open_bus(config.interface, config.channel, config.bitrate, **options)
    except (can.CanError, OSError, ValueError) as exc:
        raise ValueError(f"cannot open CAN bus {config.interface}:{config.channel}: {exc}") from exc
    network = canopen.Network(bus)
    network.connect()
    return network


def _nodes(config: CanopenConfig) -> list[tuple[int, str, str]]:
    """(node id, EDS path, what it is) of every node the device file names."""
    rows = [
        (drive.node_id, str(drive.eds), f"drive {number}")
        for number, drive in enumerate(config.drives, start=1)
    ]
    force = config.force
    if force.source == "node" and force.node_id is not None and force.eds is not None:
        rows.append((force.node_id, str(force.eds), "force sensor"))
    return rows


def _scan_and_identify(network: canopen.Network, config: CanopenConfig) -> list[str]:
    network.scanner.search()
    time.sleep(SCAN_WAIT_S)
    found = set(network.scanner.nodes)
    missing = sorted(set(config.node_ids) - found)
    if missing:
        raise ValueError(
            f"node(s) {', '.join(map(str, missing))} did not answer the bus scan (found "
            f"{sorted(found) or 'none'}): check power, wiring, termination and node ids"
        )
    lines = []
    for node_id, eds, what in _nodes(config):
        node = network.add_node(node_id, eds)
        node.sdo.RESPONSE_TIMEOUT = config.sdo_timeout_s
        try:
            vendor, product, revision, serial = (
                int(sdo_entry(node, 0x1018, sub).raw) for sub in (1, 2, 3, 4)
            )
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
            raise ValueError(f"node {node_id} ({what}): identity 0x1018 unreadable: {exc}") from exc
        lines.append(
            f"node {node_id} ({what}): vendor {vendor:#010x}, product {product:#010x}, "
            f"revision {revision:#010x}, serial {serial:#010x}"
        )
    unexpected = sorted(found - set(config.node_ids))
    if unexpected:
        lines.append(f"also on the bus (not in the device file): {unexpected}")
    return lines


def home_length_mm(device: DeviceConfig, drive: DriveConfig) -> float:
    """The length at which ``drive`` is at home after the device file's homing method: the
    stroke end the search runs to (17: toward decreasing counts, 18: increasing), or, for the
    current-position methods 35/37, ``zero_length_mm`` (the engineer placed it there)."""
    method = device.commissioning.homing_method
    geometry = device.geometry
    if method in (35, 37):
        return drive.zero_length_mm
    decreasing_is_shorter = drive.sign > 0
    toward_short_end = (method == 17) == decreasing_is_shorter
    return geometry.stroke_min_mm if toward_short_end else geometry.stroke_max_mm


def _home(device: DeviceConfig, number: int, node: canopen.RemoteNode) -> tuple[float, float]:
    """Home drive ``number`` (1..3): output its length at home and the length expected, mm."""
    assert device.canopen is not None
    drive = device.canopen.drives[number - 1]
    config = device.commissioning
    expected_mm = home_length_mm(device, drive)
    sdo_entry(node, 0x6060).raw = int(OperationMode.HOMING)
    if int(sdo_entry(node, 0x6061).raw) != OperationMode.HOMING:
        raise ValueError(f"drive {number}: does not enter homing mode 6")
    sdo_entry(node, 0x6098).raw = config.homing_method
    sdo_entry(node, 0x6099, 1).raw = round(config.homing_speed_mm_s * drive.counts_per_mm)
    sdo_entry(node, 0x607C).raw = drive.position_counts(expected_mm)
    for word in (0x06, 0x07, 0x0F):  # shutdown, switch on, enable operation
        sdo_entry(node, 0x6040).raw = word
    state = power_state(int(sdo_entry(node, 0x6041).raw))
    if state is not PowerState.OPERATION_ENABLED:
        shown = "no valid state" if state is None else state.name
        raise ValueError(f"drive {number}: not enabled for homing ({shown}): STO or fault?")
    try:
        sdo_entry(node, 0x6040).raw = 0x1F  # bit 4 rises: start homing
        deadline_s = time.monotonic() + config.homing_timeout_s
        while True:
            status = int(sdo_entry(node, 0x6041).raw)
            if status & Statusword.HOMING_ERROR:
                raise ValueError(f"drive {number}: homing error with method {config.homing_method}")
            if status & Statusword.HOMING_ATTAINED:
                break
            if time.monotonic() > deadline_s:
                raise ValueError(
                    f"drive {number}: homing not done within {config.homing_timeout_s:g} s"
                )
            time.sleep(_POLL_S)
        length_mm = drive.length_mm(int(sdo_entry(node, 0x6064).raw))
    finally:
        sdo_entry(node, 0x6040).raw = 0x06  # back to READY TO SWITCH ON: the drive holds
    return length_mm, expected_mm


def _read_back(robot: CanopenRobot, device: DeviceConfig) -> list[str]:
    assert device.canopen is not None
    config = device.canopen
    mode = (
        OperationMode.CYCLIC_SYNC_VELOCITY
        if config.mode == "csv"
        else OperationMode.PROFILE_VELOCITY
    )
    period_us = round(TICK_S * 1e6)
    lines = []
    for number, (node, drive) in enumerate(zip(robot.nodes, config.drives, strict=True), start=1):
        low, high = sorted(
            drive.position_counts(length)
            for length in (device.geometry.stroke_min_mm, device.geometry.stroke_max_mm)
        )
        wanted = {
            "mode 0x6061": int(mode),
            "heartbeat 0x1017 (ms)": config.heartbeat_ms,
            "SYNC period 0x1006 (µs)": period_us,
            "limit 0x607D:1": low,
            "limit 0x607D:2": high,
        }
        read = {
            "mode 0x6061": int(sdo_entry(node, 0x6061).raw),
            "heartbeat 0x1017 (ms)": int(sdo_entry(node, 0x1017).raw),
            "SYNC period 0x1006 (µs)": int(sdo_entry(node, 0x1006).raw),
            "limit 0x607D:1": int(sdo_entry(node, 0x607D, 1).raw),
            "limit 0x607D:2": int(sdo_entry(node, 0x607D, 2).raw),
        }
        wrong = [f"{name} {read[name]} (wrote {value})" for name, value in wanted.items()
                 if read[name] != value]  # fmt: skip
        if wrong:
            raise ValueError(f"drive {number} (node {drive.node_id}) reads back {', '.join(wrong)}")
        lines.append(
            f"drive {number} (node {drive.node_id}): mode {read['mode 0x6061']}, heartbeat "
            f"{config.heartbeat_ms} ms, SYNC {period_us} µs, limits {low}..{high} counts"
        )
    if robot.force_node is not None:
        heartbeat = int(sdo_entry(robot.force_node, 0x1017).raw)
        if heartbeat != config.heartbeat_ms:
            raise ValueError(f"force node reads back heartbeat {heartbeat} ms")
        lines.append(f"force node {config.force.node_id}: heartbeat {heartbeat} ms, TPDO 1 mapped")
    return lines


async def commission_canopen(
    device: DeviceConfig, walk: Walkthrough, findings: Findings, confirm: Confirm
) -> None:
    """Steps 1–5 of a CANopen robot (``controller.commission.run``)."""
    assert device.canopen is not None
    config = device.canopen
    network = await asyncio.to_thread(_open_network, config)
    try:

        async def scan() -> str:
            findings.identity = await asyncio.to_thread(_scan_and_identify, network, config)
            return "\n".join(findings.identity)

        async def homing() -> str:
            # All drives home at once (each its own SDO client; the network locks its sends).
            homes = await asyncio.gather(*(
                asyncio.to_thread(_home, device, number, network.nodes[drive.node_id])  # type: ignore[arg-type]
                for number, drive in enumerate(config.drives, start=1)
            ))  # fmt: skip
            lines = []
            for number, (length_mm, expected_mm) in enumerate(homes, start=1):
                if abs(length_mm - expected_mm) > HOME_TOLERANCE_MM:
                    raise ValueError(
                        f"drive {number}: reads {length_mm:.3f} mm at home, {expected_mm:.3f} mm "
                        "expected: the home offset 0x607C was not applied"
                    )
                findings.home_offsets_mm[number - 1] = expected_mm - length_mm
                lines.append(f"drive {number}: at home {length_mm:.3f} mm (expected "
                             f"{expected_mm:.3f} mm, within the stroke)")  # fmt: skip
            return "\n".join(lines)

        method = device.commissioning.homing_method
        await walk.step("bus scan and node identity (0x1018)", scan)
        await walk.step(f"homing (CiA 402 mode 6, method {method})", homing)
    finally:
        network.disconnect()

    robot = CanopenRobot.from_device(device, time.monotonic, period_s=TICK_S)

    async def configuration() -> str:
        await robot.connect()
        return "\n".join(await asyncio.to_thread(_read_back, robot, device))

    try:
        await walk.step("configuration written and read back", configuration)
        await walk.step("force-sensor tare (nobody touches the pedal)",
                        lambda: tare_step(robot, findings, device))  # fmt: skip
        await walk.step("direction and scale check of each actuator",
                        lambda: axes_step(robot, findings, device, confirm))  # fmt: skip
    finally:
        await robot.close()
