"""The real robot over CANopen: three CiA 402 drives and a force sensor, a cyclic exchange.

``CanopenRobot`` implements the Robot protocol (``controller.robot.base``) on the ``canopen``
library over ``python-can`` (SocketCAN in production; any python-can interface by the device
file's ``[canopen]`` section, ``controller.robot.canopen_config``). The factory picks it for
``driver = "canopen"``; ``controller.robot.drive_sim`` simulates the bus side.

Start-up (``connect()``, begun by the first ``read()`` in the background so the loop never
waits for it): each node is put in PRE-OPERATIONAL and configured by SDO — producer heartbeat
0x1017, mode 0x6060 (9 cyclic synchronous velocity, or 3 profile velocity) read back through
0x6061, software position limits 0x607D from the stroke, maximum velocity 0x607F and profile
and quick-stop decelerations 0x6083–0x6085 from the hard limits, the SYNC period 0x1006, and the
PDO mapping of ``controller.robot.cia402`` (transmission type 1); then NMT start.

Per tick the control loop calls ``read()`` and then ``command(v)``:

- ``read()`` sends SYNC, then the RPDOs (controlword + target velocity) that ``command()``
  queued, takes the frames received so far (on a bus it opened: ``controller.robot.can_reader``)
  and returns the newest TPDO values at once. It never waits for a round trip: the
  values answer the previous SYNC (or an older one, when a drive is late), and each part of the
  state carries the time of the SYNC it answered (``timestamp_s`` the oldest drive's,
  ``force_timestamp_s`` the force sensor's), so the supervisor sees their age (one period
  nominally: docs/hardware.md, "Timing"). The SYNC a TPDO answers is the last one sent before
  the frame's arrival time (python-can's stamp), not before its hand-on; a TPDO slower than a
  whole period is still attributed to the next SYNC: ages are exact to within one period.
- ``command(v)`` converts mm/s to counts/s and queues them; nothing is sent until the next SYNC.

Power (CiA 402 state machine, ``cia402``): ``enable()`` steps every drive through shutdown →
switch on → enable operation with a zero target velocity (it never enables with a non-zero
target), resetting a fault first (the fault-reset edge); it drives its own SYNCs while it
waits (at most ``enable_timeout_s``) and raises ``DriveFault`` naming the drive and its last
emergency when a fault does not clear or the STO is open. ``disable()`` sends disable operation,
``estop()`` and ``emergency_halt()`` (any thread) quick stop, each at once with a SYNC of their own.

What is detected and what follows, case by case:

- drive fault (statusword FAULT / FAULT REACTION) → ``DRIVE_FAULT`` → the supervisor faults;
- EMCY → a ``drive_fault`` safety event with the code and its text (through the sink set by
  ``report_to``, e.g. the loop's ``report``) and ``DRIVE_FAULT`` while the drive's error
  register is set; an "error reset" EMCY clears it;
- heartbeat: a node silent for ``heartbeat_misses`` × ``heartbeat_ms`` → ``DRIVE_FAULT`` and a
  ``drive_fault`` event within that time (checked every tick);
- STO open (statusword bit 4 "voltage enabled" low) → ``ESTOP_INPUT``: the supervisor's e-stop;
- a late TPDO (not answering the last SYNC) → ``COMM_FAULT`` and the older timestamp: the
  supervisor's staleness bound decides (a fault beyond ``stale_periods``); a PDO that stops
  arriving is such a reading that only ages → stale → fault;
- lost frames (a failed send, a controller overflow error frame) → counted, ``COMM_FAULT``;
  a drive that misses its RPDOs for ``sync_loss_periods`` faults itself (EMCY 0x8250);
- bus-off (an error frame saying so, or ``BUS_OFF_SEND_FAILURES`` sends failing in a row) →
  ``read()`` raises ``CommTimeout`` and a ``drive_fault`` event is reported once: the loop's
  reading goes stale and the supervisor faults; the drives stop by their own RPDO timeout, and
  the STO does not depend on the bus. It ends with the controller's "restarted" error frame
  (SocketCAN ``restart-ms``), or, when sends failed, with a probe SYNC that goes through.

Errors: ``CommTimeout`` (not configured yet, bus-off, SDO failures at start-up),
``DriveFault``, ``CommandRejected``; the canopen and python-can exceptions never leave this
module.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import can
import canopen

from controller.defaults import PERIOD_S
from controller.device import DeviceConfig, DeviceError
from controller.kinematics import Vec3
from controller.robot.base import CommandRejected, CommTimeout, DriveFault, RobotFlags, RobotState
from controller.robot.can_bus import open_bus
from controller.robot.can_reader import BusReader, reads_without_waiting
from controller.robot.canopen_config import CanopenConfig
from controller.robot.canopen_od import pdo_maps, read_pdos, save_pdos, sdo_entry
from controller.robot.cia402 import (
    CONTROLWORD_FOR,
    Command,
    Emergency,
    OperationMode,
    PdoError,
    PowerState,
    Statusword,
    controlword_toward_enabled,
    decode_analogue,
    decode_emcy,
    decode_tpdo_position,
    decode_tpdo_velocity,
    encode_rpdo,
    power_state,
)
from controller.safety import Kind

__all__ = ["CanopenRobot", "ErrorFrame", "classify_error_frame"]

logger = logging.getLogger(__name__)

DEFAULT_ENABLE_TIMEOUT_S: Final = 0.2
"""Enabling takes a few SYNC round trips; the loop's watchdog (250 ms) must not fire meanwhile."""
BUS_OFF_SEND_FAILURES: Final = 3
"""Sends failing in a row that count as bus-off (SocketCAN answers ENOBUFS when bus-off)."""
BUS_OFF_PROBE_S: Final = 0.1
"""While sends fail, one SYNC is tried this often, s, to notice the bus back."""
RECONNECT_INTERVAL_S: Final = 1.0
RESUME_GAP_PERIODS: Final = 2.0
"""A read this many periods after the last SYNC resumes the exchange (``_resume_exchange``):
the supervisor's default staleness bound."""
RESUME_WAIT_PERIODS: Final = 10.0
"""The longest wait for the answers to a resuming SYNC, periods (a simulator woken from an idle
CPU answers up to ~5 ms late here; a drive within one period)."""
FIRST_DATA_TIMEOUT_S: Final = 1.0
"""How long ``connect()`` drives SYNCs waiting for every node's first TPDOs, s."""

# SocketCAN error-frame classes (linux/can/error.h).
CAN_ERR_CRTL: Final = 0x004
CAN_ERR_BUSOFF: Final = 0x040
CAN_ERR_RESTARTED: Final = 0x100
CAN_ERR_CRTL_RX_OVERFLOW: Final = 0x01
CAN_ERR_CRTL_TX_OVERFLOW: Final = 0x02

Reporter = Callable[[Kind, str, float, float], None]
"""Where safety events the driver detects go: (kind, message, value, threshold)."""


@dataclass(frozen=True, slots=True)
class ErrorFrame:
    """What a SocketCAN error frame says."""

    bus_off: bool
    lost_frames: bool
    restarted: bool


def classify_error_frame(arbitration_id: int, data: bytes) -> ErrorFrame:
    """Decode a SocketCAN error frame (its class bits in the CAN id, details in data[1])."""
    overflow = CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW
    lost = bool(arbitration_id & CAN_ERR_CRTL and len(data) > 1 and data[1] & overflow)
    return ErrorFrame(
        bus_off=bool(arbitration_id & CAN_ERR_BUSOFF),
        lost_frames=lost,
        restarted=bool(arbitration_id & CAN_ERR_RESTARTED),
    )


class _Slot:
    """The newest payload of one TPDO and the SYNC it answered (written by the receive thread)."""

    __slots__ = ("data", "sync_index", "sync_s")

    def __init__(self) -> None:
        self.data: bytes | None = None
        self.sync_s = -math.inf
        self.sync_index = -1


class _BusMonitor(can.Listener):
    """Error frames and receive-thread failures of the bus."""

    def __init__(self, robot: CanopenRobot) -> None:
        self._robot = robot

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._robot._on_error_frame(classify_error_frame(msg.arbitration_id, bytes(msg.data)))

    def on_error(self, exc: Exception) -> None:
        self._robot._on_bus_failure(exc)


class CanopenRobot:
    """The HE-LRR robot on CANopen (module docstring for behaviour and errors).

    Args:
        device: a device configuration with a ``[canopen]`` section.
        now: the controller clock, s (timestamps refer to it).
        network: a ``canopen.Network`` already connected to a bus (tests, several robots on
            one bus); None: the driver opens the bus the device file names.
        period_s: the loop period, s (written to the drives as the SYNC period 0x1006).
        enable_timeout_s: how long ``enable()`` may take, s.
    """

    def __init__(
        self,
        device: DeviceConfig,
        now: Callable[[], float] = time.monotonic,
        *,
        network: canopen.Network | None = None,
        period_s: float = PERIOD_S,
        enable_timeout_s: float = DEFAULT_ENABLE_TIMEOUT_S,
    ) -> None:
        if device.canopen is None:
            raise DeviceError(f"device {device.name!r} has no [canopen] section")
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s must be a finite number > 0, got {period_s}")
        self.device = device
        self.config: CanopenConfig = device.canopen
        self._now = now
        self.period_s = period_s
        self._enable_timeout_s = enable_timeout_s
        self._owns_network = network is None
        self.network: canopen.Network | None = network
        self.nodes: list[canopen.RemoteNode] = []
        self.force_node: canopen.RemoteNode | None = None
        self._report: Reporter | None = None
        self._connect_task: asyncio.Task[None] | None = None
        self._connect_error: str | None = None
        self._next_connect_s = -math.inf
        self.ready = False
        self._sync_index = 0
        self._sync_s = -math.inf
        self._previous_sync_s = -math.inf
        self._sync_wall_s = math.inf
        """The newest SYNC's send time on the frames' clock (``time.time()``, as python-can
        stamps received frames): a TPDO that reached this host before it answers the SYNC
        before, however late the receiving thread handed it on."""
        self._reader: BusReader | None = None
        self._position = [_Slot() for _ in range(3)]
        self._velocity = [_Slot() for _ in range(3)]
        self._force = _Slot()
        self._controlwords = [CONTROLWORD_FOR[Command.DISABLE_VOLTAGE]] * 3
        self._targets = [0, 0, 0]
        self._estop = False
        self._enabled_wanted = False
        self._started_s = -math.inf
        self._heartbeat_s: dict[int, float] = {}
        self._heartbeat_lost: set[int] = set()
        self._emergencies: list[tuple[int, Emergency]] = []
        self._active_emcy: dict[int, Emergency] = {}
        self.emergencies: list[tuple[int, Emergency]] = []
        """Every emergency received: (node id, emergency), for diagnostics and tests."""
        self._send_failures = 0
        self._comm_fault = False
        self.bus_off = False
        self._bus_off_by_sends = False
        self._bus_off_reported = False
        self._next_probe_s = -math.inf
        self.lost_frames = 0
        self.late_pdos = 0
        self.syncs_sent = 0
        self.resumes = 0
        """Reads that resumed the cyclic exchange after a gap (``_resume_exchange``)."""
        self._lock = threading.Lock()

    @classmethod
    def from_device(
        cls, device: DeviceConfig, now: Callable[[], float], *, period_s: float = PERIOD_S
    ) -> CanopenRobot:
        """The driver for a device file; ``DeviceError`` if it has no ``[canopen]`` section or
        ``driver_options`` (the CANopen driver takes none)."""
        if device.driver_options:
            raise DeviceError(
                "driver_options: the canopen driver takes its settings from [canopen], got "
                + ", ".join(sorted(device.driver_options))
            )
        return cls(device, now, period_s=period_s)

    def report_to(self, report: Reporter | None) -> None:
        """Send the safety events the driver detects (EMCY, heartbeat loss, bus-off) to
        ``report`` (called on the loop's thread from ``read()``); None: log them only."""
        self._report = report

    # -- start-up ------------------------------------------------------------------------------

    async def connect(self) -> None:
        """Open the bus (unless given), configure every node by SDO and start them.

        Raises ``CommTimeout`` naming the node and object when an SDO exchange fails, and
        ``DriveFault`` when a drive refuses the operation mode.
        """
        if self.ready:
            return
        # The library logs every SDO, PDO and NMT step at INFO: dozens of lines per node.
        logging.getLogger("canopen").setLevel(max(logging.WARNING, logger.getEffectiveLevel()))
        if self.network is None:
            self.network = self._open_network()
        network = self.network
        config = self.config
        if not self.nodes:
            for number, drive in enumerate(config.drives):
                node = network.add_node(drive.node_id, str(drive.eds))
                node.sdo.RESPONSE_TIMEOUT = config.sdo_timeout_s
                self.nodes.append(node)
                network.subscribe(0x180 + drive.node_id, self._receiver(self._position[number]))
                network.subscribe(0x280 + drive.node_id, self._receiver(self._velocity[number]))
            if config.force.source == "node":
                assert config.force.node_id is not None and config.force.eds is not None
                self.force_node = network.add_node(config.force.node_id, str(config.force.eds))
                self.force_node.sdo.RESPONSE_TIMEOUT = config.sdo_timeout_s
                network.subscribe(0x180 + config.force.node_id, self._receiver(self._force))
            for node_id in config.node_ids:
                network.subscribe(0x700 + node_id, self._heartbeat_receiver(node_id))
                network.subscribe(0x080 + node_id, self._emcy_receiver(node_id))
            if self._reader is not None:
                self._reader.start()
            elif network.notifier is None:
                raise CommTimeout("the CANopen network is not connected to a bus")
            else:
                network.notifier.add_listener(_BusMonitor(self))
        try:
            await asyncio.to_thread(self._configure)
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError, can.CanError) as exc:
            raise CommTimeout(f"CANopen start-up failed: {exc}") from exc
        now_s = self._now()
        self._started_s = now_s
        for node_id in config.node_ids:
            self._heartbeat_s.setdefault(node_id, now_s)
        self.ready = True
        # SYNC until every TPDO has arrived once, so the first read has a whole state.
        slots = self._tpdo_slots()
        deadline_s = time.monotonic() + FIRST_DATA_TIMEOUT_S
        while any(slot.data is None for slot in slots) and time.monotonic() < deadline_s:
            self._exchange()
            await asyncio.sleep(self.period_s)
            self._drain()
        logger.info("CANopen nodes %s configured and started", config.node_ids)

    def _open_network(self) -> canopen.Network:
        config = self.config
        options: dict[str, Any] = dict(config.bus_options)
        bus: can.BusABC
        try:
            bus = open_bus(config.interface, config.channel, config.bitrate, **options)
        except (can.CanError, OSError, ValueError) as exc:
            raise CommTimeout(
                f"cannot open CAN bus {config.interface}:{config.channel}: {exc}"
            ) from exc
        network = canopen.Network(bus)
        if reads_without_waiting(bus):
            self._reader = BusReader(bus, self._deliver(network), self._on_bus_failure)
        else:
            network.connect()  # python-can's Notifier thread (a bus with nothing to wait on)
        return network

    def _deliver(self, network: canopen.Network) -> Callable[[can.Message], None]:
        notify = network.notify

        def deliver(msg: can.Message) -> None:
            if msg.is_error_frame:
                self._on_error_frame(classify_error_frame(msg.arbitration_id, bytes(msg.data)))
            else:
                notify(msg.arbitration_id, msg.data, msg.timestamp)

        return deliver

    def _configure(self) -> None:
        """SDO configuration and NMT start (in a worker thread: SDO calls block)."""
        config = self.config
        geometry = self.device.geometry
        limits = self.device.limits
        mode = (
            OperationMode.CYCLIC_SYNC_VELOCITY
            if config.mode == "csv"
            else OperationMode.PROFILE_VELOCITY
        )
        for node in self._all_nodes():
            node.nmt.send_command(0x80)  # PRE-OPERATIONAL: PDOs off while configuring
        for number, (node, drive) in enumerate(zip(self.nodes, config.drives, strict=True)):
            sdo_entry(node, 0x1017).raw = config.heartbeat_ms
            sdo_entry(node, 0x1006).raw = round(self.period_s * 1e6)
            sdo_entry(node, 0x6060).raw = int(mode)
            shown = int(sdo_entry(node, 0x6061).raw)
            if shown != mode:
                raise DriveFault(
                    f"drive {number + 1} (node {drive.node_id}) shows mode {shown} after mode "
                    f"{int(mode)} was written"
                )
            low = drive.position_counts(geometry.stroke_min_mm)
            high = drive.position_counts(geometry.stroke_max_mm)
            sdo_entry(node, 0x607D, 1).raw = min(low, high)
            sdo_entry(node, 0x607D, 2).raw = max(low, high)
            speed = abs(drive.velocity_counts_s(limits.max_actuator_speed_mm_s))
            sdo_entry(node, 0x607F).raw = speed
            accel = abs(round(limits.max_actuator_accel_mm_s2 * drive.counts_per_mm))
            for index in (0x6083, 0x6084, 0x6085):
                sdo_entry(node, index).raw = accel
            self._map_drive(node, drive.node_id, number + 1)
            self._controlwords[number] = CONTROLWORD_FOR[Command.DISABLE_VOLTAGE]
        force = config.force
        if self.force_node is not None and force.node_id is not None:
            sdo_entry(self.force_node, 0x1017).raw = config.heartbeat_ms
            tpdo = self.force_node.tpdo
            read_pdos(tpdo, from_od=True)
            for number, pdo in pdo_maps(tpdo).items():
                pdo.clear()
                pdo.enabled = number == 1
                if number == 1:
                    pdo.add_variable(0x7130, 1)
                    pdo.cob_id = 0x180 + force.node_id
                    pdo.trans_type = 1
            save_pdos(tpdo)
        for node in self._all_nodes():
            node.nmt.send_command(0x01)  # OPERATIONAL

    def _map_drive(self, node: canopen.RemoteNode, node_id: int, actuator: int) -> None:
        force = self.config.force
        read_pdos(node.rpdo, from_od=True)
        for number, pdo in pdo_maps(node.rpdo).items():
            pdo.clear()
            pdo.enabled = number == 1
            if number == 1:
                pdo.add_variable(0x6040)
                pdo.add_variable(0x60FF)
                pdo.cob_id = 0x200 + node_id
                pdo.trans_type = 1
        save_pdos(node.rpdo)
        read_pdos(node.tpdo, from_od=True)
        for number, pdo in pdo_maps(node.tpdo).items():
            pdo.clear()
            pdo.enabled = number in (1, 2)
            pdo.trans_type = 1
            if number == 1:
                pdo.add_variable(0x6041)
                pdo.add_variable(0x6064)
                pdo.cob_id = 0x180 + node_id
            elif number == 2:
                pdo.add_variable(0x606C)
                if force.source == "drive" and force.drive == actuator:
                    pdo.add_variable(0x2400, 1)
                pdo.cob_id = 0x280 + node_id
        save_pdos(node.tpdo)

    def _all_nodes(self) -> list[canopen.RemoteNode]:
        return self.nodes if self.force_node is None else [*self.nodes, self.force_node]

    def _ensure_started(self) -> None:
        """Begin the start-up in the background; raise CommTimeout until it is done."""
        if self.ready:
            return
        task = self._connect_task
        if task is not None and task.done():
            self._connect_task = None
            exc = task.exception()
            if exc is None:
                return
            self._connect_error = str(exc)
            logger.error("CANopen start-up failed: %s", exc)
        if self._connect_task is None and time.monotonic() >= self._next_connect_s:
            self._next_connect_s = time.monotonic() + RECONNECT_INTERVAL_S
            self._connect_task = asyncio.get_running_loop().create_task(
                self.connect(), name="canopen start-up"
            )
        detail = f" (last attempt: {self._connect_error})" if self._connect_error else ""
        raise CommTimeout(f"CANopen nodes are being configured{detail}")

    # -- receive thread ------------------------------------------------------------------------

    def _receiver(self, slot: _Slot) -> Callable[[int, bytearray, float], None]:
        def receive(can_id: int, data: bytearray, timestamp: float) -> None:
            slot.data = bytes(data)
            if timestamp and timestamp < self._sync_wall_s:
                slot.sync_s = self._previous_sync_s
                slot.sync_index = self._sync_index - 1
            else:
                slot.sync_s = self._sync_s
                slot.sync_index = self._sync_index

        return receive

    def _heartbeat_receiver(self, node_id: int) -> Callable[[int, bytearray, float], None]:
        def receive(can_id: int, data: bytearray, timestamp: float) -> None:
            self._heartbeat_s[node_id] = self._now()

        return receive

    def _emcy_receiver(self, node_id: int) -> Callable[[int, bytearray, float], None]:
        def receive(can_id: int, data: bytearray, timestamp: float) -> None:
            try:
                emergency = decode_emcy(bytes(data))
            except PdoError as exc:
                logger.warning("node %d: malformed EMCY %s: %s", node_id, bytes(data).hex(), exc)
                return
            with self._lock:
                self._emergencies.append((node_id, emergency))

        return receive

    def _on_error_frame(self, frame: ErrorFrame) -> None:
        if frame.lost_frames:
            self.lost_frames += 1
            self._comm_fault = True
        if frame.bus_off:
            self.bus_off = True
        if frame.restarted:
            logger.info("CAN controller restarted after bus-off")
            self.bus_off = False
            self._bus_off_reported = False

    def _on_bus_failure(self, exc: Exception) -> None:
        logger.error("CAN receive failed: %s", exc)
        self.bus_off = True

    # -- sending -------------------------------------------------------------------------------

    def _send(self, can_id: int, data: bytes) -> bool:
        network = self.network
        if network is None:
            return False
        try:
            network.send_message(can_id, data)
        except (can.CanError, OSError, RuntimeError) as exc:
            self.lost_frames += 1
            self._comm_fault = True
            self._send_failures += 1
            if self._send_failures >= BUS_OFF_SEND_FAILURES and not self.bus_off:
                logger.error("CAN sends keep failing (%s): treated as bus-off", exc)
                self.bus_off = True
                self._bus_off_by_sends = True
            return False
        self._send_failures = 0
        if self._bus_off_by_sends:
            logger.info("CAN sends succeed again: bus-off over")
            self._bus_off_by_sends = False
            self.bus_off = False
            self._bus_off_reported = False
        return True

    def _drain(self) -> None:
        """Take the frames received so far on this thread (a bus the driver opened only)."""
        if self._reader is not None:
            self._reader.drain()

    def _exchange(self) -> None:
        """SYNC, then the queued RPDOs (they take effect at the following SYNC)."""
        self._previous_sync_s = self._sync_s
        self._sync_index += 1
        self._sync_s = self._now()
        self._sync_wall_s = time.time()
        self.syncs_sent += 1
        self._send(0x080, b"")
        for number, drive in enumerate(self.config.drives):
            self._send(
                0x200 + drive.node_id,
                encode_rpdo(self._controlwords[number], self._targets[number]),
            )

    # -- the Robot protocol --------------------------------------------------------------------

    async def read(self) -> RobotState:
        """SYNC, the queued RPDOs, and the newest TPDO values (no waiting).

        Raises ``CommTimeout`` while the nodes are being configured, before every TPDO has
        arrived once, and while the bus is off.
        """
        if not self.ready:
            self._drain()  # the SDO answers of the start-up go on at the loop's rate
        self._ensure_started()
        if not self.bus_off and self._now() - self._sync_s > RESUME_GAP_PERIODS * self.period_s:
            self._resume_exchange()
        previous_sync = self._sync_index
        if not self.bus_off:
            self._exchange()
        elif self._bus_off_by_sends and time.monotonic() >= self._next_probe_s:
            self._next_probe_s = time.monotonic() + BUS_OFF_PROBE_S
            self._exchange()  # a SYNC that goes through ends it
        # After the SYNC, so that it keeps the loop's beat: what arrived before it answers
        # the previous one, by its arrival time (``_receiver``).
        self._drain()
        self._drain_events()
        if self.bus_off:
            if not self._bus_off_reported:
                self._bus_off_reported = True
                self._emit(Kind.DRIVE_FAULT, "CAN bus-off: the drives cannot be reached", 1.0)
            raise CommTimeout("CAN bus-off")
        return self._state(previous_sync)

    def _tpdo_slots(self) -> list[_Slot]:
        """Where each TPDO a whole state needs lands (the force node's only if it has one)."""
        slots = [*self._position, *self._velocity]
        if self.config.force.source == "node":
            slots.append(self._force)
        return slots

    def _resume_exchange(self) -> None:
        """After a gap in the cyclic exchange (the loop was not reading: its start, a stopped
        loop), one SYNC and a wait of at most ``RESUME_WAIT_PERIODS`` for its answers: else the
        first state after the gap would be as old as the gap and latch a stale-sample fault
        the robot does not have. The only wait ``read()`` makes, and never in steady state."""
        self._exchange()
        slots = self._tpdo_slots()
        deadline_s = time.monotonic() + RESUME_WAIT_PERIODS * self.period_s
        while True:
            self._drain()
            if all(slot.sync_index >= self._sync_index for slot in slots):
                self.resumes += 1
                return
            if time.monotonic() >= deadline_s:
                logger.warning("CANopen exchange resumed without every answer to its SYNC")
                return
            time.sleep(0.0001)

    def _state(self, previous_sync: int) -> RobotState:
        config = self.config
        lengths: list[float] = []
        velocities: list[float] = []
        flags = RobotFlags.NONE
        enabled = True
        timestamp_s = math.inf
        analogue: int | None = None
        for number, drive in enumerate(config.drives):
            position, velocity = self._position[number], self._velocity[number]
            if position.data is None or velocity.data is None:
                raise CommTimeout(
                    f"no process data from drive {number + 1} (node {drive.node_id}) yet"
                )
            statusword, counts = decode_tpdo_position(position.data)
            velocity_counts, ai = decode_tpdo_velocity(velocity.data)
            if ai is not None:
                analogue = ai
            if min(position.sync_index, velocity.sync_index) < previous_sync:
                self.late_pdos += 1
                flags |= RobotFlags.COMM_FAULT
            timestamp_s = min(timestamp_s, position.sync_s, velocity.sync_s)
            lengths.append(drive.length_mm(counts))
            velocities.append(drive.velocity_mm_s(velocity_counts))
            state = power_state(statusword)
            if state is not PowerState.OPERATION_ENABLED:
                enabled = False
            if state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
                flags |= RobotFlags.DRIVE_FAULT
            if not statusword & Statusword.VOLTAGE_ENABLED:
                flags |= RobotFlags.ESTOP_INPUT
            if statusword & Statusword.INTERNAL_LIMIT:
                flags |= RobotFlags.STROKE_LIMIT
        force = config.force
        if force.source == "node":
            if self._force.data is None:
                raise CommTimeout(f"no process data from the force node {force.node_id} yet")
            analogue = decode_analogue(self._force.data)
            force_timestamp_s = self._force.sync_s
            if self._force.sync_index < previous_sync:
                self.late_pdos += 1
                flags |= RobotFlags.COMM_FAULT
        else:
            assert force.drive is not None
            force_timestamp_s = self._velocity[force.drive - 1].sync_s
        if analogue is None:
            raise CommTimeout(f"drive {force.drive} does not map its analogue input 0x2400:01")
        mcf_n = force.force_n(analogue)
        if abs(mcf_n) >= force.range_n or analogue in (-32768, 32767):
            flags |= RobotFlags.FORCE_SATURATED
        if enabled:
            flags |= RobotFlags.ENABLED
        elif velocities[0] == 0.0 and velocities[1] == 0.0 and velocities[2] == 0.0:
            flags |= RobotFlags.BRAKE_ENGAGED
        if self._estop:
            flags |= RobotFlags.ESTOP_INPUT
        if self._heartbeat_lost or self._active_emcy:
            flags |= RobotFlags.DRIVE_FAULT
        if self._comm_fault:
            flags |= RobotFlags.COMM_FAULT
            self._comm_fault = False
        return RobotState(
            (lengths[0], lengths[1], lengths[2]),
            (velocities[0], velocities[1], velocities[2]),
            mcf_n,
            timestamp_s,
            force_timestamp_s,
            flags,
        )

    def _drain_events(self) -> None:
        """EMCY and heartbeat checks, turned into events on the caller's (the loop's) thread."""
        if self._emergencies:
            with self._lock:
                arrived, self._emergencies = self._emergencies, []
            for node_id, emergency in arrived:
                self.emergencies.append((node_id, emergency))
                where = self._node_name(node_id)
                if emergency.is_reset:
                    self._active_emcy.pop(node_id, None)
                    logger.info("%s: emergency cleared", where)
                    continue
                if emergency.register:
                    self._active_emcy[node_id] = emergency
                self._emit(
                    Kind.DRIVE_FAULT,
                    f"{where}: EMCY 0x{emergency.code:04X} {emergency.text} "
                    f"(error register 0x{emergency.register:02X})",
                    float(emergency.code),
                )
        now_s = self._now()
        allowed_s = self.config.heartbeat_misses * self.config.heartbeat_ms * 1e-3
        for node_id, seen_s in self._heartbeat_s.items():
            silent_s = now_s - seen_s
            if silent_s > allowed_s:
                if node_id not in self._heartbeat_lost:
                    self._heartbeat_lost.add(node_id)
                    self._emit(
                        Kind.DRIVE_FAULT,
                        f"{self._node_name(node_id)}: heartbeat lost (silent {silent_s * 1e3:.0f}"
                        f" ms, {allowed_s * 1e3:.0f} ms allowed)",
                        silent_s,
                        allowed_s,
                    )
            elif node_id in self._heartbeat_lost:
                self._heartbeat_lost.discard(node_id)
                logger.info("%s: heartbeat back", self._node_name(node_id))

    def _node_name(self, node_id: int) -> str:
        for number, drive in enumerate(self.config.drives, start=1):
            if drive.node_id == node_id:
                return f"drive {number} (node {node_id})"
        return f"force sensor (node {node_id})"

    def _emit(self, kind: Kind, message: str, value: float, threshold: float = 0.0) -> None:
        logger.error("%s", message)
        if self._report is not None:
            self._report(kind, message, value, threshold)

    async def command(self, velocities_mm_s: Vec3) -> None:
        """Queue the actuator velocities (mm/s) for the RPDOs after the next SYNC.

        Ignored (zero is queued) while the drives are not all enabled or an e-stop is latched.
        Raises ``CommandRejected`` for a non-finite or out-of-range velocity (zero is queued).
        """
        try:
            targets = [
                drive.velocity_counts_s(v)
                for drive, v in zip(self.config.drives, velocities_mm_s, strict=True)
            ]
        except (ValueError, OverflowError) as exc:
            self._targets = [0, 0, 0]
            raise CommandRejected(f"velocity command {velocities_mm_s} rejected: {exc}") from exc
        if any(not -(2**31) <= t < 2**31 for t in targets):
            self._targets = [0, 0, 0]
            raise CommandRejected(f"velocity command {velocities_mm_s} exceeds int32 counts/s")
        if self._estop or not self._enabled_wanted:
            self._targets = [0, 0, 0]
            return
        self._targets = targets

    async def enable(self) -> None:
        """Bring every drive to OPERATION ENABLED at zero velocity; clear a latched e-stop.

        Raises ``DriveFault`` (a fault that a reset does not clear, the STO open, or not
        enabled within ``enable_timeout_s``) and ``CommTimeout`` (not started, bus-off).
        """
        if not self.ready:
            if self._connect_task is not None:
                await asyncio.shield(self._connect_task)
            else:
                await self.connect()
        self._estop = False
        self._targets = [0, 0, 0]
        self._enabled_wanted = True
        deadline_s = time.monotonic() + self._enable_timeout_s
        resets = [0, 0, 0]
        while True:
            previous = self._sync_index
            self._exchange()
            await asyncio.sleep(self.period_s)
            self._drain()
            self._drain_events()
            states: list[PowerState | None] = []
            for number in range(3):
                data = self._position[number].data
                if data is None or self._position[number].sync_index <= previous - 1:
                    states.append(None)
                    continue
                statusword, _ = decode_tpdo_position(data)
                if not statusword & Statusword.VOLTAGE_ENABLED:
                    self._enabled_wanted = False
                    raise DriveFault("enable refused: the hard-wired stop (STO) is open")
                states.append(power_state(statusword))
            if all(s is PowerState.OPERATION_ENABLED for s in states):
                logger.info("CANopen drives enabled")
                return
            for number, state in enumerate(states):
                if state is None:
                    continue
                word = controlword_toward_enabled(state)
                if state is PowerState.FAULT:
                    if self._controlwords[number] & 0x80:
                        word = CONTROLWORD_FOR[Command.DISABLE_VOLTAGE]  # the edge needs a low
                    else:
                        resets[number] += 1
                    if resets[number] > 2:
                        self._enabled_wanted = False
                        raise DriveFault(self._fault_text(number))
                self._controlwords[number] = word
            if self.bus_off:
                raise CommTimeout("CAN bus-off")
            if time.monotonic() >= deadline_s:
                self._enabled_wanted = False
                raise DriveFault(
                    f"drives not enabled within {self._enable_timeout_s} s "
                    f"(states {', '.join(str(s.name if s else '?') for s in states)})"
                )

    def _fault_text(self, number: int) -> str:
        node_id = self.config.drives[number].node_id
        emergency = next((e for n, e in reversed(self.emergencies) if n == node_id), None)
        cause = "" if emergency is None else f": EMCY 0x{emergency.code:04X} {emergency.text}"
        return f"drive {number + 1} (node {node_id}) stays in fault after a reset{cause}"

    async def disable(self) -> None:
        """Disable operation on every drive (a controlled stop; the drives hold at rest)."""
        self._enabled_wanted = False
        self._targets = [0, 0, 0]
        self._controlwords = [CONTROLWORD_FOR[Command.DISABLE_OPERATION]] * 3
        if self.ready and not self.bus_off:
            self._exchange()

    async def estop(self) -> None:
        """Quick stop on every drive now (its own SYNC); latches ESTOP_INPUT until enable().

        Raises ``CommTimeout`` when the bus is off (the STO and the drives' own timeouts act)."""
        self.emergency_halt()
        if self.bus_off:
            raise CommTimeout("e-stop not sent: CAN bus-off")

    def emergency_halt(self) -> None:
        """Quick stop from any thread (the loop watchdog's stop): the RPDOs and a SYNC at once."""
        self._estop = True
        self._enabled_wanted = False
        self._targets = [0, 0, 0]
        self._controlwords = [CONTROLWORD_FOR[Command.QUICK_STOP]] * 3
        if self.ready:
            self._exchange()

    async def close(self) -> None:
        """Quick stop, put the nodes in PRE-OPERATIONAL and close a bus the driver opened."""
        network = self.network
        if network is None:
            return
        if self.ready:
            self.emergency_halt()
            for node in self._all_nodes():
                try:
                    node.nmt.send_command(0x80)
                except (can.CanError, RuntimeError) as exc:
                    logger.warning("NMT pre-operational to node %d failed: %s", node.id, exc)
        self.ready = False
        if self._owns_network:
            if self._reader is not None:
                self._reader.stop()
                self._reader = None
            network.disconnect()
            self.network = None
