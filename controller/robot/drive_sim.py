"""A CiA 402 drive simulator: three drives and a force node on a CAN bus, backed by SimRobot.

Each drive is a ``canopen.LocalNode`` whose object dictionary comes from the shipped EDS
(``controller/robot/eds/helrr-drive.eds``; the force node's from ``helrr-force.eds``): the
library serves SDO, NMT, heartbeat and EMCY; this module adds the drive behaviour. Behind the
drives stands one ``SimRobot`` (actuator physics, force sensor) with its virtual patient, so a
session runs the same on the simulator, on this simulated bus and on hardware.

Run it as its own process (the end-to-end test and development)::

    helrr robot drive-sim --device controller/devices/helrr-canopen.toml \\
        --interface helrr_shm --channel bench --task motomed

or in-process (unit tests): ``DriveSimulator(device, network)`` on a ``canopen.Network``
connected to python-can's ``virtual`` bus, then ``start()`` / ``stop()``.

As its own process it is the real-time peer of the control loop it serves (docs/hardware.md,
"Timing"): SCHED_FIFO one below the loop, memory locked, the start-up frozen out of the garbage
collector, and ``controller.robot.sync_receiver.SyncReceiver`` in place of python-can's
``Notifier``, busy-polling the bus in a window before each expected SYNC.

Behaviour per drive (CiA 402-2 and CiA 301 as far as the controller and commissioning use it):

- NMT: boots to PRE-OPERATIONAL (boot-up message, heartbeat from 0x1017); on OPERATIONAL it
  (re)reads its PDO configuration (0x1400–0x1A01 as the master wrote them); leaving
  OPERATIONAL while the power stage is on makes a quick stop (abort connection option).
- Power state machine of ``controller.robot.cia402`` (controlword 0x6040 → statusword 0x6041);
  quick stop brakes at the actuator's acceleration limit and ends in SWITCH_ON_DISABLED.
- SYNC (0x080): synchronous RPDOs received since the previous SYNC take effect, then every
  synchronous TPDO is sampled and sent — unless the SYNC waited in this process's receive queue
  for more than two periods (an overloaded host), when it is answered by no TPDO, as by a drive
  that missed it (the controller sees a late PDO). SDO writes of 0x6040/0x60FF act at once.
- Modes (0x6060 → 0x6061): 9 cyclic synchronous velocity and 3 profile velocity follow 0x60FF
  (counts/s, clipped to 0x607F, stopped at the software position limits 0x607D, which raise
  statusword bit 11); 6 homing: bit 4 of the controlword starts the method of 0x6098 —
  35/37 (current position), 17 (the negative stroke end's stop as the limit switch), 18 (the
  positive one) — at the speed 0x6099:01; at home the position reads the home offset 0x607C,
  statusword bit 12 (homing attained) and bit 10 (target reached) rise; another method sets
  bit 13 (homing error).
- Identity 0x1018: the EDS's vendor, product and revision; serial = 0x4C52_0000 + node id.
- RPDO loss: in operation with a SYNC period known (0x1006) and no RPDO for
  ``sync_loss_periods`` periods, the drive faults with EMCY 0x8250 (RPDO timeout).
- Faults injected by ``trip`` (EMCY with the code, 0x603F, error register), cleared by
  ``clear_trip`` and then a fault reset (EMCY 0x0000); ``open_sto`` removes drive power
  (statusword bit 4 falls, EMCY 0x5441); ``silence`` stops a node's heartbeat and PDOs;
  ``stop_tpdo`` stops only its PDOs.

The three drives share one SimRobot, whose drives are enabled together: it runs while any drive
is in OPERATION ENABLED (a drive that is not holds its actuator at rest, so one drive can home
alone), makes a quick stop (its e-stop brake) of all three while any of them is in QUICK STOP
ACTIVE or FAULT REACTION ACTIVE or the STO is open, and otherwise a controlled stop. The
controller treats a fault of one drive as a fault of all, so nothing it does depends on the
others running on. The patient pedals only while all three are enabled.
"""

from __future__ import annotations

import argparse
import gc
import logging
import random
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable, Coroutine, Sequence
from typing import Any, Final, TypeVar

import canopen
from canopen.objectdictionary import ODVariable

from controller.device import DeviceConfig, DeviceError, load_device
from controller.fpvc import Direction
from controller.realtime import SIMULATOR_PRIORITY, prepare_realtime
from controller.robot.base import RobotFlags, RobotState
from controller.robot.can_bus import open_bus
from controller.robot.canopen_config import DriveConfig
from controller.robot.canopen_od import pdo_maps, read_pdos, sdo_entry
from controller.robot.cia402 import (
    STATE_BITS,
    Command,
    OperationMode,
    PowerState,
    Statusword,
    clamp_i16,
    controlword_command,
    next_power_state,
)
from controller.robot.cli import add_drive_sim_arguments
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimConfig, SimRobot
from controller.robot.sync_receiver import DEFAULT_SYNC_SPIN_S, SyncReceiver
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Trajectory, TrajectoryError

__all__ = ["DriveSimulator", "SimDrive", "build_parser", "main", "open_bus", "run_from_args"]

logger = logging.getLogger(__name__)

SERIAL_BASE: Final = 0x4C52_0000
DEFAULT_TICK_S: Final = 0.005
"""Physics, homing and RPDO-timeout period between SYNCs, s (each SYNC also advances it)."""
HOME_WINDOW_MM: Final = 0.01
"""A homing run toward a stroke end finds its "switch" at the end stop (within the encoder's
resolution), where the actuator stands still, mm."""
ON_PATH_MM: Final = 5.0
"""The virtual patient starts pedalling once the pedal is this close to its path, mm."""

_T = TypeVar("_T")
_U16: Final = struct.Struct("<H")
_I16: Final = struct.Struct("<h")
_I32: Final = struct.Struct("<i")


def _now(coroutine: Coroutine[Any, Any, _T]) -> _T:
    """Run one of SimRobot's coroutines to completion here: they never suspend (they only
    integrate the physics), so the simulator can call them from the bus's receive thread."""
    try:
        coroutine.send(None)
    except StopIteration as done:
        return done.value  # type: ignore[no-any-return]
    coroutine.close()
    raise RuntimeError("a SimRobot coroutine suspended; the drive simulator cannot run it")


class SimDrive:
    """One simulated CiA 402 drive (actuator ``actuator``) on its LocalNode."""

    def __init__(self, actuator: int, node: canopen.LocalNode, config: DriveConfig) -> None:
        self.actuator = actuator
        self.node = node
        self.config = config
        self.state = PowerState.SWITCH_ON_DISABLED
        self.controlword = 0
        self.target_counts_s = 0
        self.mode = int(OperationMode.CYCLIC_SYNC_VELOCITY)
        self.encoder_offset_counts = 0
        self.trip_code: int | None = None
        """The active fault cause (an EMCY code), None when there is none."""
        self.error_code = 0
        self.silent = False
        self.tpdo_stopped = False
        self.homing_active = False
        self.homing_attained = False
        self.homing_error = False
        self.at_limit = False
        self.last_rpdo_s: float | None = None
        self.pending: dict[int, bytes] = {}
        """Synchronous RPDO payloads by COB-ID, received since the last SYNC."""
        self.position_counts = 0
        self.velocity_counts_s = 0
        self.analogue = 0
        self.voltage = True
        """Whether the power stage has its supply (the STO closed)."""

    @property
    def command_velocity_mm_s(self) -> float:
        """The velocity set-point the drive gives its motor now (mm/s)."""
        if self.state is not PowerState.OPERATION_ENABLED:
            return 0.0
        if self.mode == OperationMode.HOMING:
            return self._homing_velocity_mm_s()
        if self.mode not in (OperationMode.CYCLIC_SYNC_VELOCITY, OperationMode.PROFILE_VELOCITY):
            return 0.0
        counts = self.target_counts_s
        limit = self._u32(0x607F)
        counts = max(-limit, min(limit, counts))
        low, high = self._i32(0x607D, 1), self._i32(0x607D, 2)
        position = self.position_counts
        self.at_limit = (position <= low and counts < 0) or (position >= high and counts > 0)
        if self.at_limit:
            return 0.0
        return self.config.velocity_mm_s(counts)

    def _homing_velocity_mm_s(self) -> float:
        if not self.homing_active:
            return 0.0
        speed = self._u32(0x6099, 1)
        method = self._i8(0x6098)
        counts = -speed if method == 17 else speed
        return self.config.velocity_mm_s(counts)

    def statusword(self) -> int:
        word = STATE_BITS[self.state] | Statusword.REMOTE
        if self.voltage:
            word |= Statusword.VOLTAGE_ENABLED
        if self.at_limit:
            word |= Statusword.INTERNAL_LIMIT
        if self.state is PowerState.OPERATION_ENABLED:
            if self.mode == OperationMode.HOMING:
                if self.homing_attained:
                    word |= Statusword.HOMING_ATTAINED | Statusword.TARGET_REACHED
                if self.homing_error:
                    word |= Statusword.HOMING_ERROR
            else:
                word |= Statusword.HOMING_ATTAINED  # CSV/PV: the drive follows the target
        return int(word)

    # -- object access (the node's stored values, written by SDO or by the EDS defaults) -------

    def _raw(self, index: int, subindex: int = 0) -> bytes:
        return self.node.get_data(index, subindex)

    def _u32(self, index: int, subindex: int = 0) -> int:
        return int(struct.unpack("<I", self._raw(index, subindex))[0])

    def _i32(self, index: int, subindex: int = 0) -> int:
        return int(struct.unpack("<i", self._raw(index, subindex))[0])

    def _i8(self, index: int, subindex: int = 0) -> int:
        return int(struct.unpack("<b", self._raw(index, subindex))[0])


class DriveSimulator:
    """The simulated bus side of a CANopen robot (module docstring).

    Args:
        device: a device file with a ``[canopen]`` section (node ids, EDS files, scaling).
        network: a connected ``canopen.Network``; the simulator adds its nodes to it.
        now: the clock, s (monotonic time: the controller on the other side runs on it).
        patient: the virtual patient behind the pedal (None: none).
        sim_config: the physics (SimRobot's defaults if None).
        seed: seeds the sensor noise and, unhomed, the encoders' power-on positions.
        homed: False: each encoder starts at an arbitrary count (an incremental encoder after
            power-on), so the position means nothing until homing.
        task: what the patient does once the drives run and the pedal is on the path:
            "none", "motomed" (the default circle) or "cpm" (the default line).
        direction: the MOTomed direction.
        task_anywhere: the patient begins the task as soon as every drive is enabled, wherever
            the pedal is (the trajectory experiment's convergence from its start); False: once
            the pedal is on the path.
    """

    def __init__(
        self,
        device: DeviceConfig,
        network: canopen.Network,
        *,
        now: Callable[[], float] = time.monotonic,
        patient: VirtualPatient | None = None,
        sim_config: SimConfig | None = None,
        seed: int = 0,
        homed: bool = True,
        task: str = "none",
        direction: Direction = "ccw",
        task_anywhere: bool = False,
    ) -> None:
        if device.canopen is None:
            raise DeviceError(f"device {device.name!r} has no [canopen] section")
        if task not in ("none", "motomed", "cpm"):
            raise ValueError(f"task must be none, motomed or cpm, got {task!r}")
        self.device = device
        self.config = device.canopen
        self.network = network
        self._now = now
        self.patient = patient
        self.robot = SimRobot(device, now, patient=patient, config=sim_config, seed=seed)
        self.task: Trajectory | None = (
            None if task == "none" else (DEFAULT_CIRCLE if task == "motomed" else DEFAULT_LINE)
        )
        self._task_mode = "motomed" if task == "motomed" else "cpm"
        self._direction: Direction = direction
        self._task_anywhere = task_anywhere
        self._lock = threading.RLock()
        self._state: RobotState = _now(self.robot.read())
        self._robot_mode = "off"
        self._all_enabled = False
        self._sync_period_s: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.syncs = 0
        self.skipped_syncs = 0
        self._layouts: dict[int, list[tuple[int, tuple[tuple[int, int], ...]]]] = {}
        """SYNCs not answered because they arrived too late to be worth answering."""
        rng = random.Random(seed)
        self.drives: list[SimDrive] = []
        for actuator, drive_config in enumerate(self.config.drives, start=1):
            node = canopen.LocalNode(drive_config.node_id, str(drive_config.eds))
            drive = SimDrive(actuator, node, drive_config)
            if not homed:
                drive.encoder_offset_counts = rng.randint(-2_000_000, 2_000_000)
            self._add_node(node)
            node.add_read_callback(self._reader(drive))  # type: ignore[no-untyped-call]
            node.add_write_callback(self._writer(drive))  # type: ignore[no-untyped-call]
            self.drives.append(drive)
        force = self.config.force
        self.force_node: canopen.LocalNode | None = None
        if force.source == "node":
            assert force.node_id is not None and force.eds is not None
            self.force_node = canopen.LocalNode(force.node_id, str(force.eds))
            self._add_node(self.force_node)
            self.force_node.add_read_callback(self._force_reader)  # type: ignore[no-untyped-call]
        self.force_silent = False
        network.subscribe(0x80, self._on_sync)
        network.subscribe(0x000, self._on_nmt)
        self._refresh(self._now())
        for node in self._nodes():
            node.nmt.send_command(0x81)  # reset: boot-up message
            node.nmt.send_command(0x80)  # to PRE-OPERATIONAL, heartbeat from 0x1017

    @property
    def sync_period_s(self) -> float | None:
        """The SYNC period the controller wrote to 0x1006, s (None before it did)."""
        return self._sync_period_s

    def _add_node(self, node: canopen.LocalNode) -> None:
        sdo_entry(node, 0x1018, 4).raw = SERIAL_BASE + int(node.id or 0)
        self.network.add_node(node)

    def _nodes(self) -> list[canopen.LocalNode]:
        nodes = [drive.node for drive in self.drives]
        return nodes if self.force_node is None else [*nodes, self.force_node]

    # -- lifetime ------------------------------------------------------------------------------

    def start(self, tick_s: float = DEFAULT_TICK_S) -> None:
        """Run the physics between SYNCs (homing, RPDO timeouts) in a thread of its own."""
        self._thread = threading.Thread(
            target=self.run, args=(tick_s,), name="drive-sim", daemon=True
        )
        self._thread.start()

    def run(self, tick_s: float = DEFAULT_TICK_S) -> None:
        """Advance the physics every ``tick_s`` until ``stop()``."""
        last_s = self._now()
        while not self._stop.wait(tick_s):
            with self._lock:
                now_s = self._now()
                if self._sync_period_s is not None and now_s - last_s > (
                    0.5 * self.config.sync_loss_periods * self._sync_period_s
                ):
                    # This process itself was not scheduled for a while: RPDOs may wait unread
                    # in its socket, so the silence it sees is not the controller's.
                    for drive in self.drives:
                        if drive.last_rpdo_s is not None:
                            drive.last_rpdo_s = now_s
                last_s = now_s
                self._refresh(now_s)

    def stop(self) -> None:
        """Stop the physics thread and every node's heartbeat."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for node in self._nodes():
            node.nmt.stop_heartbeat()  # type: ignore[no-untyped-call]

    # -- fault injection -----------------------------------------------------------------------

    def trip(self, actuator: int, code: int = 0x2310) -> None:
        """Drive ``actuator`` (1–3) faults with the EMCY ``code`` (default: over-current)."""
        with self._lock:
            self._fault(self.drives[actuator - 1], code, latched=True)
            self._refresh(self._now())

    def clear_trip(self, actuator: int) -> None:
        """The fault cause of drive ``actuator`` is gone (a fault reset may now clear it)."""
        with self._lock:
            self.drives[actuator - 1].trip_code = None

    def open_sto(self) -> None:
        """Open the hard-wired stop: every drive loses its power stage (EMCY 0x5441)."""
        with self._lock:
            for drive in self.drives:
                drive.voltage = False
                if drive.state in (
                    PowerState.READY_TO_SWITCH_ON,
                    PowerState.SWITCHED_ON,
                    PowerState.OPERATION_ENABLED,
                    PowerState.QUICK_STOP_ACTIVE,
                ):
                    drive.state = PowerState.SWITCH_ON_DISABLED
                self._emcy(drive, 0x5441, 0x01)
            self._refresh(self._now())

    def close_sto(self) -> None:
        """Close the hard-wired stop again (the drives stay off until enabled)."""
        with self._lock:
            for drive in self.drives:
                drive.voltage = True

    def silence(self, actuator: int | None, silent: bool = True) -> None:
        """Stop (or resume) all traffic of drive ``actuator`` (None: the force node)."""
        with self._lock:
            node = self.force_node if actuator is None else self.drives[actuator - 1].node
            if actuator is None:
                self.force_silent = silent
            else:
                self.drives[actuator - 1].silent = silent
            if node is not None:
                if silent:
                    node.nmt.stop_heartbeat()  # type: ignore[no-untyped-call]
                else:
                    node.nmt.start_heartbeat(int(sdo_entry(node, 0x1017).raw))

    def stop_tpdo(self, actuator: int, stopped: bool = True) -> None:
        """Stop (or resume) only the PDOs of drive ``actuator``; its heartbeat goes on."""
        with self._lock:
            self.drives[actuator - 1].tpdo_stopped = stopped

    # -- bus callbacks (the python-can receive thread) -----------------------------------------

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 2:
            return
        with self._lock:
            for node in self._nodes():
                if data[1] not in (0, node.id):
                    continue
                if node.nmt.state == "INITIALISING":
                    node.nmt.send_command(0x81)
                    node.nmt.send_command(0x80)
                for drive in self.drives:
                    if drive.node is node:
                        self._nmt_changed(drive)
                self._layouts.pop(int(node.id or 0), None)
                if node.nmt.state == "OPERATIONAL":
                    read_pdos(node.tpdo)
                    if node is not self.force_node:
                        read_pdos(node.rpdo)
                        for pdo in pdo_maps(node.rpdo).values():
                            if pdo.enabled and pdo.cob_id is not None:
                                self.network.subscribe(pdo.cob_id, self._rpdo_receiver(node))

    def _nmt_changed(self, drive: SimDrive) -> None:
        if drive.node.nmt.state != "OPERATIONAL" and drive.state in (
            PowerState.OPERATION_ENABLED,
            PowerState.SWITCHED_ON,
            PowerState.READY_TO_SWITCH_ON,
        ):
            # Abort connection option code: quick stop.
            drive.state = (
                PowerState.QUICK_STOP_ACTIVE
                if drive.state is PowerState.OPERATION_ENABLED
                else PowerState.SWITCH_ON_DISABLED
            )
        drive.last_rpdo_s = None

    def _rpdo_receiver(self, node: canopen.LocalNode) -> Callable[[int, bytearray, float], None]:
        drive = next(d for d in self.drives if d.node is node)

        def receive(can_id: int, data: bytearray, timestamp: float) -> None:
            with self._lock:
                if drive.node.nmt.state != "OPERATIONAL":
                    return
                drive.last_rpdo_s = self._now()
                pdo = next((p for p in pdo_maps(node.rpdo).values() if p.cob_id == can_id), None)
                if pdo is None or not pdo.enabled:
                    return
                if pdo.trans_type is not None and pdo.trans_type <= 240:
                    drive.pending[can_id] = bytes(data)
                else:
                    self._apply_rpdo(drive, can_id, bytes(data))

        return receive

    def _apply_rpdo(self, drive: SimDrive, can_id: int, data: bytes) -> None:
        pdo = next((p for p in pdo_maps(drive.node.rpdo).values() if p.cob_id == can_id), None)
        if pdo is None:
            return
        offset = 0
        for variable in pdo.map:
            size = variable.length // 8
            drive.node.set_data(variable.index, variable.subindex, data[offset : offset + size])
            offset += size

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            now_s = self._now()
            self.syncs += 1
            for drive in self.drives:
                for cob_id, payload in drive.pending.items():
                    self._apply_rpdo(drive, cob_id, payload)
                drive.pending.clear()
            # python-can stamps a frame on arrival (wall clock). A SYNC that waited in this
            # process's receive queue for more than two periods is answered by no TPDO, as a
            # real drive that missed it: answering every queued one would only grow the queue.
            period_s = self._sync_period_s or DEFAULT_TICK_S
            if timestamp and time.time() - timestamp > 2.0 * period_s:
                self.skipped_syncs += 1
                return
            self._refresh(now_s)
            for drive in self.drives:
                if drive.silent or drive.tpdo_stopped or drive.node.nmt.state != "OPERATIONAL":
                    continue
                self._transmit(drive.node)
            node = self.force_node
            if node is not None and not self.force_silent and node.nmt.state == "OPERATIONAL":
                self._transmit(node)

    def _transmit(self, node: canopen.LocalNode) -> None:
        layout = self._layouts.get(int(node.id or 0))
        if layout is None:
            layout = self._layouts[int(node.id or 0)] = self._tpdo_layout(node)
        drive = next((d for d in self.drives if d.node is node), None)
        for cob_id, entries in layout:
            payload = b"".join(self._value(node, drive, index, sub) for index, sub in entries)
            self.network.send_message(cob_id, payload)

    @staticmethod
    def _tpdo_layout(node: canopen.LocalNode) -> list[tuple[int, tuple[tuple[int, int], ...]]]:
        """The synchronous TPDOs as the master configured them: (COB-ID, mapped objects)."""
        layout = []
        for pdo in pdo_maps(node.tpdo).values():
            if not pdo.enabled or pdo.cob_id is None or pdo.trans_type is None:
                continue
            if 1 <= pdo.trans_type <= 240:
                layout.append((pdo.cob_id, tuple((v.index, v.subindex) for v in pdo.map)))
        return layout

    def _value(self, node: canopen.LocalNode, drive: SimDrive | None, index: int,
               subindex: int) -> bytes:  # fmt: skip
        """A mapped object's bytes: the process values packed directly (this runs 500 times a
        second per PDO), anything else through the object dictionary."""
        if drive is not None:
            if index == 0x6041:
                return _U16.pack(drive.statusword())
            if index == 0x6064:
                return _I32.pack(drive.position_counts)
            if index == 0x606C:
                return _I32.pack(drive.velocity_counts_s)
            if index == 0x2400 and subindex == 1:
                return _I16.pack(drive.analogue)
        elif index == 0x7130 and subindex == 1:
            return _I16.pack(self._analogue_counts())
        return node.get_data(index, subindex)

    # -- object dictionary callbacks -----------------------------------------------------------

    def _reader(self, drive: SimDrive) -> Callable[..., int | None]:
        def read(index: int, subindex: int, od: ODVariable) -> int | None:
            if index == 0x6041:
                return drive.statusword()
            if index == 0x6064:
                return drive.position_counts
            if index == 0x606C:
                return drive.velocity_counts_s
            if index == 0x6061:
                return drive.mode
            if index == 0x6040:
                return drive.controlword
            if index == 0x60FF:
                return drive.target_counts_s
            if index == 0x603F:
                return drive.error_code
            if index == 0x1001:
                return 0x01 | (0x02 if drive.error_code & 0xF000 == 0x2000 else 0) \
                    if drive.state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE) \
                    else 0  # fmt: skip
            if index == 0x2400 and subindex == 1:
                return drive.analogue
            return None

        return read

    def _force_reader(self, index: int, subindex: int, od: ODVariable) -> int | None:
        if index == 0x7130 and subindex == 1:
            return self._analogue_counts()
        return None

    def _analogue_counts(self) -> int:
        return clamp_i16(self.config.force.counts(self._state.mcf_n))

    def _writer(self, drive: SimDrive) -> Callable[..., None]:
        def write(index: int, subindex: int, od: ODVariable, data: bytes) -> None:
            if index == 0x6040:
                self._controlword(drive, int(od.decode_raw(data)))
            elif index == 0x60FF:
                drive.target_counts_s = int(od.decode_raw(data))
            elif index == 0x6060:
                drive.mode = int(od.decode_raw(data))
                drive.homing_active = False
                drive.homing_attained = False
                drive.homing_error = False
            elif index == 0x1006:
                period_us = int(od.decode_raw(data))
                self._sync_period_s = period_us * 1e-6 if period_us else None

        return write

    # -- drive behaviour -----------------------------------------------------------------------

    def _controlword(self, drive: SimDrive, word: int) -> None:
        previous = drive.controlword
        drive.controlword = word
        command = controlword_command(word, previous)
        state = drive.state
        if command is Command.FAULT_RESET and state is PowerState.FAULT:
            if drive.trip_code is not None:
                return
            drive.error_code = 0
            self._emcy(drive, 0x0000, 0x00)
        if command is Command.SWITCH_ON and not drive.voltage:
            return
        new_state = next_power_state(state, command)
        if new_state is PowerState.OPERATION_ENABLED and state is not new_state:
            drive.homing_active = False
            drive.homing_attained = False
            drive.homing_error = False
        drive.state = new_state
        if drive.state is PowerState.OPERATION_ENABLED and drive.mode == OperationMode.HOMING:
            rising = word & 0x10 and not previous & 0x10
            if rising:
                self._start_homing(drive)
            elif not word & 0x10:
                drive.homing_active = False

    def _start_homing(self, drive: SimDrive) -> None:
        method = drive._i8(0x6098)
        drive.homing_attained = False
        drive.homing_error = False
        if method in (35, 37):
            self._set_home(drive)
        elif method in (17, 18):
            drive.homing_active = True
        else:
            drive.homing_error = True
            logger.warning("drive %d: homing method %d is not simulated", drive.actuator, method)

    def _set_home(self, drive: SimDrive) -> None:
        length = self.robot.true_lengths_mm[drive.actuator - 1]
        raw = drive.config.position_counts(length)
        drive.encoder_offset_counts = drive._i32(0x607C) - raw
        drive.position_counts = raw + drive.encoder_offset_counts
        drive.homing_active = False
        drive.homing_attained = True

    def _fault(self, drive: SimDrive, code: int, *, latched: bool) -> None:
        if latched:
            drive.trip_code = code
        if drive.state in (PowerState.FAULT, PowerState.FAULT_REACTION_ACTIVE):
            return
        drive.state = PowerState.FAULT_REACTION_ACTIVE
        drive.error_code = code
        register = (
            0x01
            | (0x02 if code & 0xF000 == 0x2000 else 0)
            | (0x10 if code & 0xF000 == 0x8000 else 0)
        )
        self._emcy(drive, code, register)
        logger.warning("drive %d faults: EMCY 0x%04X", drive.actuator, code)

    def _emcy(self, drive: SimDrive, code: int, register: int) -> None:
        if not drive.silent:
            drive.node.emcy.send(code, register)

    def _refresh(self, now_s: float) -> None:
        """Advance the physics to ``now_s`` and bring every drive's outputs up to date."""
        for drive in self.drives:
            if (
                self._sync_period_s is not None
                and drive.state is PowerState.OPERATION_ENABLED
                and drive.last_rpdo_s is not None
                and now_s - drive.last_rpdo_s > self.config.sync_loss_periods * self._sync_period_s
            ):
                self._fault(drive, 0x8250, latched=False)
        states = [drive.state for drive in self.drives]
        braking = any(
            s in (PowerState.QUICK_STOP_ACTIVE, PowerState.FAULT_REACTION_ACTIVE) for s in states
        ) or not all(drive.voltage for drive in self.drives)
        # A drive that is not enabled holds its actuator at rest (its command is zero), so one
        # drive can move alone (homing, the direction check) while the others hold.
        running = any(s is PowerState.OPERATION_ENABLED for s in states)
        self._all_enabled = all(s is PowerState.OPERATION_ENABLED for s in states)
        robot = self.robot
        if braking:
            if self._robot_mode != "braking":
                _now(robot.estop())
                self._robot_mode = "braking"
        elif running:
            if self._robot_mode != "running":
                _now(robot.enable())
                self._robot_mode = "running"
            _now(robot.command(tuple(d.command_velocity_mm_s for d in self.drives)))  # type: ignore[arg-type]
        elif self._robot_mode != "off":
            _now(robot.disable())
            self._robot_mode = "off"
        state = _now(robot.read())
        self._state = state
        at_rest = all(v == 0.0 for v in robot.true_velocities_mm_s)
        for drive, length, velocity in zip(
            self.drives, state.lengths_mm, state.velocities_mm_s, strict=True
        ):
            drive.position_counts = (
                drive.config.position_counts(length) + drive.encoder_offset_counts
            )
            drive.velocity_counts_s = drive.config.velocity_counts_s(velocity)
            if drive.homing_active:
                self._homing_step(drive, length)
            if at_rest:
                if drive.state is PowerState.QUICK_STOP_ACTIVE:
                    drive.state = PowerState.SWITCH_ON_DISABLED
                elif drive.state is PowerState.FAULT_REACTION_ACTIVE:
                    drive.state = PowerState.FAULT
        force = self.config.force
        if force.source == "drive":
            assert force.drive is not None
            self.drives[force.drive - 1].analogue = self._analogue_counts()
        self._patient_task(state)

    def _homing_step(self, drive: SimDrive, length_mm: float) -> None:
        geometry = self.device.geometry
        toward_short = drive._homing_velocity_mm_s() < 0.0
        end = geometry.stroke_min_mm if toward_short else geometry.stroke_max_mm
        if abs(length_mm - end) <= HOME_WINDOW_MM:
            self._set_home(drive)

    def _patient_task(self, state: RobotState) -> None:
        patient = self.patient
        if patient is None or self.task is None:
            return
        running = self._robot_mode == "running" and self._all_enabled
        if patient.in_task and not running:
            patient.end_task()
        elif not patient.in_task and running and not state.flags & RobotFlags.ESTOP_INPUT:
            try:
                on_path = abs(self.task.signed_error(self.robot.pedal_mm)) <= ON_PATH_MM
            except TrajectoryError:  # the circle's centre: on its axis, far from the path
                on_path = False
            if on_path or self._task_anywhere:
                patient.start_task(self.task, self._task_mode, self._direction)  # type: ignore[arg-type]


def build_parser(prog: str = "helrr robot drive-sim") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    add_drive_sim_arguments(parser)
    return parser


def run_from_args(args: argparse.Namespace) -> int:
    """Run the drive simulator until SIGINT/SIGTERM. Bad input raises ValueError (one line)."""
    logging.getLogger("canopen").setLevel(logging.WARNING)  # it logs every NMT/PDO step
    device = load_device(args.device)
    if device.canopen is None:
        raise ValueError(f"--device: {args.device} has no [canopen] section")
    config = device.canopen
    spin_s = DEFAULT_SYNC_SPIN_S if args.sync_spin_s is None else args.sync_spin_s
    if not spin_s >= 0.0:
        raise ValueError(f"--sync-spin-s must be >= 0 s, got {spin_s}")
    start_mm = _parse_start(args.start_mm)
    options: dict[str, Any] = dict(config.bus_options)
    if args.port is not None:
        options["port"] = args.port
    # As helrr controller's loop process: a thread waiting for the interpreter lock gets it
    # within 1 ms (Python's default is 5 ms, two and a half SYNC periods at 500 Hz).
    sys.setswitchinterval(0.001)
    # The real-time set-up comes first: every thread started after it (the receiver, the
    # physics, the heartbeat producers) inherits SCHED_FIFO, one step below the control loop.
    report = prepare_realtime(fifo=not args.no_realtime, lock=not args.no_realtime,
                              cpu=args.cpu, priority=SIMULATOR_PRIORITY)  # fmt: skip
    bus = open_bus(args.interface or config.interface, args.channel or config.channel,
                   config.bitrate, **options)  # fmt: skip
    # No network.connect(): the SyncReceiver below takes the Notifier's place.
    network = canopen.Network(bus)
    patient_seed = args.seed if args.patient_seed is None else args.patient_seed
    simulator = DriveSimulator(
        device, network, patient=VirtualPatient(seed=patient_seed), seed=args.seed,
        homed=not args.unhomed, task=args.task, direction=args.direction,
        task_anywhere=args.task_anywhere,
    )  # fmt: skip
    if start_mm is not None:
        simulator.robot.place(start_mm)
    receiver = SyncReceiver(bus, network, lambda: simulator.sync_period_s,
                            spin_s=spin_s)  # fmt: skip
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    gc.collect()
    gc.freeze()  # the start-up's objects are never scanned again: young collections stay short
    receiver.start()
    simulator.start()
    logger.info("drive simulator: nodes %s on %s %s; real-time %s; SYNC spin %.2f ms",
                config.node_ids, bus.channel_info, args.task, report,
                spin_s * 1e3)  # fmt: skip
    if args.ready_file is not None:
        args.ready_file.write_text("ready\n", encoding="utf-8")
    try:
        while not stop.wait(0.2):
            pass
    finally:
        receiver.stop()
        simulator.stop()
        logger.info("drive simulator: %d SYNCs, %d skipped (late in this process's queue); "
                    "%.1f s spent polling for SYNC", simulator.syncs, simulator.skipped_syncs,
                    receiver.spun_s)  # fmt: skip
        network.disconnect()
    return 0


def _parse_start(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    try:
        x, y, z = (float(part) for part in text.split(","))
    except ValueError:
        raise ValueError(f"--start-mm must be three numbers X,Y,Z in mm, got {text!r}") from None
    return (x, y, z)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m controller.robot.drive_sim``: the same as ``helrr robot drive-sim``."""
    parser = build_parser("python -m controller.robot.drive_sim")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        return run_from_args(args)
    except ValueError as exc:
        parser.exit(2, f"{parser.prog}: error: {' '.join(str(exc).split())}\n")


if __name__ == "__main__":
    raise SystemExit(main())
