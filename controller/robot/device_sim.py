"""The HE-LRR device simulator: the Modbus register map served from a ``SimRobot`` in real time.

Run it as its own process (it binds 127.0.0.1 unless told otherwise)::

    python -m controller.robot.device_sim --port 5020 [--device FILE] [--task motomed]

It plays the robot's drive controller: a pymodbus TCP server answers the register map of
``controller.robot.registers`` (documented in ``docs/register-map.md``) while a ``SimRobot``
with its virtual patient runs the physics on the wall clock. It keeps the device-side rules a
real controller must keep, independently of whoever talks to it:

- the heartbeat watchdog: while the drives are enabled, a velocity command must arrive with a
  new heartbeat at least every ``WATCHDOG_MS``; otherwise the outputs are zeroed, the drives
  disabled and ``WATCHDOG_TRIPPED`` latched until ``FAULT_RESET``;
- the e-stop: ``ESTOP`` (or the e-stop button, see below) brakes at once and latches
  ``ESTOP_LATCHED``; ``ENABLE`` is refused until ``FAULT_RESET`` with the circuit closed;
- commands are applied only while enabled and unlatched (``APPLIED_n`` shows what the drives
  follow), and only whole blocks are accepted: a partial write of a multi-register block is
  answered with exception 02, a value out of range with exception 03.

For tests it also has the fault-injection block ``InjectRegister`` (absent on a real robot): it
injects the same faults as ``SimRobot.inject`` (``controller.robot.sim.FAULT_TYPES``), plus the
e-stop button; ``comm_timeout`` makes the device stop answering for its duration. The pure
mapping between simulator faults and the block is :func:`injection_for` / :func:`fault_for`.

The simulator answers every Modbus unit id and serves input and holding registers from one
address space (the map's blocks do not overlap, so a client cannot tell the difference).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import logging
import math
import os
import signal
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Final, get_args

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from controller.approach import start_point
from controller.device import DEFAULT_DEVICE_PATH, DeviceConfig, load_device
from controller.fpvc import Direction
from controller.kinematics import Vec3
from controller.realtime import SIMULATOR_PRIORITY, prepare_realtime
from controller.robot.base import DriveFault, RobotFlags, RobotState
from controller.robot.factory import sim_config_from_options
from controller.robot.patient import VirtualPatient
from controller.robot.registers import (
    COMMAND_ADDRESS,
    COMMAND_COUNT,
    DRIVE_FAULT_BITS,
    DRIVE_FAULTS,
    FAULT_COUNT,
    MAP_VERSION,
    PLACE_COUNT,
    POSITION_INVALID,
    STATE_ADDRESS,
    STATE_COUNT,
    UINT32_MODULUS,
    WATCHDOG_DEFAULT_MS,
    ControlBits,
    DeviceState,
    DeviceStatus,
    DriverError,
    FaultKind,
    HoldingRegister,
    Injection,
    InjectRegister,
    VelocityCommand,
    decode_control,
    decode_force,
    decode_injection,
    decode_point,
    decode_velocity_command,
    encode_state,
    encode_watchdog_ms,
)
from controller.robot.sim import (
    ActuatorRunaway,
    ActuatorStall,
    CommLoss,
    DriveTrip,
    ForceDropout,
    ForceFrozen,
    ForceNaN,
    ForceSpike,
    PositionNaN,
    SimConfig,
    SimFault,
    SimRobot,
    StrokeOverrun,
)
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE

logger = logging.getLogger(__name__)

FIRMWARE_VERSION: Final = 1
"""The simulator's ``FIRMWARE_VERSION`` register."""

DEFAULT_TICK_S: Final = 0.002
"""Physics and watchdog period of the simulator, s."""

_ZERO: Final[Vec3] = (0.0, 0.0, 0.0)

_WRITE_BLOCKS: Final[dict[int, int]] = {
    HoldingRegister.CONTROL: 1,
    COMMAND_ADDRESS: COMMAND_COUNT,
    HoldingRegister.WATCHDOG_MS: 1,
    InjectRegister.FAULT_KIND: FAULT_COUNT,
    InjectRegister.CLEAR: 1,
    InjectRegister.EXTERNAL_FORCE: 2,
    InjectRegister.PLACE: PLACE_COUNT,
}
"""Where a write may start and how many registers it must cover (whole blocks only)."""


def injection_for(fault: SimFault, duration_s: float | None = None) -> Injection:
    """The fault block that injects ``fault`` for ``duration_s`` (s; None = until cleared)."""
    if isinstance(fault, ForceDropout):
        return Injection(FaultKind.FORCE_DROPOUT, duration_s=duration_s)
    if isinstance(fault, ForceFrozen):
        return Injection(FaultKind.FORCE_FROZEN, duration_s=duration_s)
    if isinstance(fault, ForceSpike):
        return Injection(FaultKind.FORCE_SPIKE, value=fault.value_n, duration_s=duration_s)
    if isinstance(fault, ForceNaN):
        return Injection(FaultKind.FORCE_NAN, duration_s=duration_s)
    if isinstance(fault, PositionNaN):
        return Injection(FaultKind.POSITION_NAN, actuator=fault.actuator, duration_s=duration_s)
    if isinstance(fault, ActuatorStall):
        return Injection(FaultKind.ACTUATOR_STALL, actuator=fault.actuator, duration_s=duration_s)
    if isinstance(fault, ActuatorRunaway):
        return Injection(
            FaultKind.ACTUATOR_RUNAWAY,
            actuator=fault.actuator,
            value=fault.speed_mm_s,
            duration_s=duration_s,
        )
    if isinstance(fault, StrokeOverrun):
        return Injection(
            FaultKind.STROKE_OVERRUN,
            actuator=fault.actuator,
            value=fault.speed_mm_s,
            overshoot_mm=fault.overshoot_mm,
            end=fault.end,
            duration_s=duration_s,
        )
    if isinstance(fault, CommLoss):
        return Injection(FaultKind.COMM_TIMEOUT, duration_s=duration_s)
    return Injection(FaultKind.DRIVE_FAULT, actuator=fault.actuator, duration_s=duration_s)


def _actuator(injection: Injection) -> int:
    if injection.actuator is None:
        raise ValueError(f"fault {injection.kind.name.lower()} needs an actuator 1..3")
    return injection.actuator


def fault_for(injection: Injection) -> SimFault | None:
    """The ``SimRobot`` fault of a fault block; None for the device-level kinds (comm_timeout and
    the e-stop button). Raises ValueError for parameters the fault does not accept."""
    kind = injection.kind
    if kind == FaultKind.FORCE_DROPOUT:
        return ForceDropout()
    if kind == FaultKind.FORCE_FROZEN:
        return ForceFrozen()
    if kind == FaultKind.FORCE_SPIKE:
        return ForceSpike(value_n=injection.value)
    if kind == FaultKind.FORCE_NAN:
        return ForceNaN()
    if kind == FaultKind.POSITION_NAN:
        return PositionNaN(actuator=injection.actuator)
    if kind == FaultKind.ACTUATOR_STALL:
        return ActuatorStall(actuator=_actuator(injection))
    if kind == FaultKind.ACTUATOR_RUNAWAY:
        return ActuatorRunaway(actuator=_actuator(injection), speed_mm_s=injection.value)
    if kind == FaultKind.STROKE_OVERRUN:
        return StrokeOverrun(
            actuator=_actuator(injection),
            end=injection.end,
            speed_mm_s=injection.value,
            overshoot_mm=injection.overshoot_mm,
        )
    if kind == FaultKind.DRIVE_FAULT:
        return DriveTrip(actuator=injection.actuator)
    return None


class DeviceSimulator:
    """The device-side logic of the robot's drive controller around a ``SimRobot``.

    Inputs: the simulated robot, ``now`` (the clock the robot runs on, s), ``time_origin_us``
    (the value of the device's µs counter at ``now() == 0``, to exercise its wrap-around) and
    the initial watchdog timeout (ms). :meth:`handle` is the pymodbus access hook and
    :meth:`step` the periodic update; both run on one event loop.
    """

    def __init__(
        self,
        robot: SimRobot,
        now: Callable[[], float],
        *,
        time_origin_us: int = 0,
        watchdog_ms: int = WATCHDOG_DEFAULT_MS,
    ) -> None:
        if not 0 <= time_origin_us < UINT32_MODULUS:
            raise ValueError(f"time_origin_us must be in 0..2**32-1, got {time_origin_us}")
        self.robot = robot
        self._now = now
        self._time_origin_us = time_origin_us
        self._watchdog_ms = encode_watchdog_ms(watchdog_ms)
        self._heartbeat = 0
        self._heartbeat_s = now()
        self._watchdog_tripped = False
        self._estop_latched = False
        self._estop_button_until_s = -math.inf
        self._silent_until_s = -math.inf
        self._applied: Vec3 = _ZERO
        self._force_counter = 0
        self._force_t_s: float | None = None

    @property
    def watchdog_tripped(self) -> bool:
        return self._watchdog_tripped

    @property
    def estop_latched(self) -> bool:
        return self._estop_latched

    def sim_device(self) -> SimDevice:
        """The pymodbus device description: the map's three blocks, with :meth:`handle`."""
        return SimDevice(
            id=0,  # answer every unit id
            simdata=[
                SimData(
                    STATE_ADDRESS, count=STATE_COUNT, datatype=DataType.REGISTERS, readonly=True
                ),
                SimData(
                    HoldingRegister.CONTROL,
                    count=HoldingRegister.WATCHDOG_MS - HoldingRegister.CONTROL + 1,
                    datatype=DataType.REGISTERS,
                ),
                SimData(
                    InjectRegister.FAULT_KIND,
                    count=InjectRegister.PLACE + PLACE_COUNT - InjectRegister.FAULT_KIND,
                    datatype=DataType.REGISTERS,
                ),
            ],
            action=self.handle,
        )

    # -- periodic update ----------------------------------------------------------------------

    async def step(self) -> RobotState:
        """Advance the physics to now and enforce the e-stop button and the heartbeat watchdog.

        Output: the robot's latest state (SimRobot units: mm, mm/s, N, s on ``now``).
        """
        now_s = self._now()
        if now_s < self._estop_button_until_s and not self._estop_latched:
            logger.warning("e-stop circuit open: braking")
            await self._estop()
        if (
            self.robot.enabled
            and not self._watchdog_tripped
            and now_s - self._heartbeat_s > self._watchdog_ms * 1e-3
        ):
            logger.warning(
                "no heartbeat for %.0f ms (watchdog %d ms): outputs zeroed, drives disabled",
                (now_s - self._heartbeat_s) * 1e3,
                self._watchdog_ms,
            )
            self._watchdog_tripped = True
            self._applied = _ZERO
            await self.robot.disable()
        state = await self.robot.read()
        if state.force_timestamp_s != self._force_t_s:
            self._force_t_s = state.force_timestamp_s
            self._force_counter = (self._force_counter + 1) & 0xFFFF
        return state

    async def run(self, tick_s: float = DEFAULT_TICK_S) -> None:
        """Call :meth:`step` every ``tick_s`` seconds, deadline-scheduled, until cancelled."""
        deadline_s = self._now()
        while True:
            await self.step()
            deadline_s += tick_s
            delay_s = deadline_s - self._now()
            if delay_s < -tick_s:
                deadline_s = self._now()  # fell behind (a busy machine): do not catch up
            await asyncio.sleep(max(delay_s, 0.0))

    # -- the register map ---------------------------------------------------------------------

    def _device_us(self, t_s: float) -> int:
        return (self._time_origin_us + round(t_s * 1e6)) % UINT32_MODULUS

    def status(self, state: RobotState) -> DeviceStatus:
        """The STATUS word for ``state`` and the device's latches."""
        flags = state.flags
        status = DeviceStatus.SIMULATED
        if flags & RobotFlags.ENABLED:
            status |= DeviceStatus.ENABLED
        if self._now() < self._estop_button_until_s:
            status |= DeviceStatus.ESTOP_INPUT
        if self._estop_latched or flags & RobotFlags.ESTOP_INPUT:
            status |= DeviceStatus.ESTOP_LATCHED
        if flags & RobotFlags.DRIVE_FAULT:
            status |= self._drive_fault_bits()
        if flags & RobotFlags.FORCE_SATURATED:
            status |= DeviceStatus.FORCE_SATURATED
        if flags & RobotFlags.STROKE_LIMIT:
            status |= DeviceStatus.STROKE_LIMIT
        if flags & RobotFlags.BRAKE_ENGAGED:
            status |= DeviceStatus.BRAKE_ENGAGED
        if self._watchdog_tripped:
            status |= DeviceStatus.WATCHDOG_TRIPPED
        if not math.isfinite(state.mcf_n):
            status |= DeviceStatus.FORCE_INVALID
        for flag, length in zip(POSITION_INVALID, state.lengths_mm, strict=True):
            if not math.isfinite(length):
                status |= flag
        return status

    def _drive_fault_bits(self) -> DeviceStatus:
        bits = DeviceStatus(0)
        t_s = self.robot.time_s
        for injected in self.robot.faults:
            fault = injected.fault
            if isinstance(fault, DriveTrip) and injected.active(t_s):
                bits |= (
                    DRIVE_FAULTS if fault.actuator is None else DRIVE_FAULT_BITS[fault.actuator - 1]
                )
        # The robot reports a fault whose window has just closed until its next update.
        return bits or DRIVE_FAULTS

    def state_words(self, state: RobotState) -> list[int]:
        """The input-register block for ``state`` (:data:`STATE_COUNT` words)."""
        return encode_state(
            DeviceState(
                map_version=MAP_VERSION,
                firmware_version=FIRMWARE_VERSION,
                device_time_us=self._device_us(state.timestamp_s),
                status=self.status(state),
                heartbeat_echo=self._heartbeat,
                force_counter=self._force_counter,
                watchdog_ms=self._watchdog_ms,
                force_time_us=self._device_us(state.force_timestamp_s),
                force_n=state.mcf_n,
                lengths_mm=state.lengths_mm,
                velocities_mm_s=state.velocities_mm_s,
                applied_mm_s=self._applied,
            )
        )

    async def handle(  # noqa: PLR0917 -- the positional signature pymodbus calls
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        """The pymodbus access hook: refresh the state block before it is read; check and act
        on a write before it is stored. Output: None, or the Modbus exception to answer."""
        silent_s = self._silent_until_s - self._now()
        if silent_s > 0.0:
            # comm_timeout: answer only once every client has given up on this request.
            await asyncio.sleep(silent_s)
            return ExcCodes.DEVICE_BUSY
        if values is None:
            if address < STATE_ADDRESS + STATE_COUNT and address + count > STATE_ADDRESS:
                offset = STATE_ADDRESS - start_address
                registers[offset : offset + STATE_COUNT] = self.state_words(await self.step())
            return None
        return await self._write(address, [int(value) for value in values])

    async def _write(self, address: int, values: Sequence[int]) -> ExcCodes | None:
        if _WRITE_BLOCKS.get(address) != len(values):
            logger.warning("write of %d register(s) at %#06x rejected", len(values), address)
            return ExcCodes.ILLEGAL_ADDRESS
        try:
            if address == HoldingRegister.CONTROL:
                await self._control(decode_control(values[0]))
            elif address == COMMAND_ADDRESS:
                await self._command(decode_velocity_command(values))
            elif address == HoldingRegister.WATCHDOG_MS:
                self._watchdog_ms = encode_watchdog_ms(values[0])
            elif address == InjectRegister.FAULT_KIND:
                self._inject(decode_injection(values))
            elif address == InjectRegister.CLEAR:
                if values[0] != 1:
                    raise DriverError(f"clear: write 1 to clear the faults, not {values[0]}")
                self._clear()
            elif address == InjectRegister.EXTERNAL_FORCE:
                self.robot.external_force_n = decode_force(values)
            else:
                self.robot.place(decode_point(values))
        except (DriverError, ValueError) as exc:
            logger.warning("write at %#06x rejected: %s", address, exc)
            return ExcCodes.ILLEGAL_VALUE
        return None

    # -- device behaviour ---------------------------------------------------------------------

    async def _estop(self) -> None:
        self._estop_latched = True
        self._applied = _ZERO
        await self.robot.estop()

    async def _control(self, bits: ControlBits) -> None:
        if bits & ControlBits.ESTOP:
            logger.warning("ESTOP received: braking")
            await self._estop()
            return
        if bits & ControlBits.DISABLE:
            self._applied = _ZERO
            await self.robot.disable()
            return
        button = self._now() < self._estop_button_until_s
        if bits & ControlBits.FAULT_RESET:
            self._watchdog_tripped = False
            if not button:
                self._estop_latched = False
        if bits & ControlBits.ENABLE:
            if self._estop_latched or button or self._watchdog_tripped:
                logger.warning("ENABLE refused: e-stop or watchdog latched (send FAULT_RESET)")
                return
            try:
                await self.robot.enable()
            except DriveFault as exc:
                logger.warning("ENABLE refused: %s", exc)
                return
            self._applied = _ZERO
            self._heartbeat_s = self._now()

    async def _command(self, command: VelocityCommand) -> None:
        if command.heartbeat != self._heartbeat:
            self._heartbeat_s = self._now()
        self._heartbeat = command.heartbeat
        if self.robot.enabled and not (self._estop_latched or self._watchdog_tripped):
            await self.robot.command(command.velocities_mm_s)
            self._applied = command.velocities_mm_s
        else:
            self._applied = _ZERO

    def _inject(self, injection: Injection) -> None:
        duration_s = injection.duration_s
        if injection.kind == FaultKind.COMM_TIMEOUT:
            if duration_s is None:
                raise ValueError("fault comm_timeout needs a duration")
            logger.warning("comm_timeout injected: silent for %.3f s", duration_s)
            self._silent_until_s = self._now() + duration_s
            return
        if injection.kind == FaultKind.ESTOP_BUTTON:
            logger.warning("e-stop button injected")
            self._estop_button_until_s = self._now() + (
                math.inf if duration_s is None else duration_s
            )
            return
        fault = fault_for(injection)
        assert fault is not None  # only the two device-level kinds have no SimFault
        self.robot.inject(fault, duration_s=duration_s)

    def _clear(self) -> None:
        logger.info("injected faults cleared")
        self.robot.clear_faults()
        self._estop_button_until_s = -math.inf
        self._silent_until_s = -math.inf


def _bound_port(server: ModbusTcpServer) -> int:
    sockets = getattr(server.transport, "sockets", None) or ()
    for sock in sockets:
        return int(sock.getsockname()[1])
    raise RuntimeError("the Modbus server has no listening socket")


async def serve(
    simulator: DeviceSimulator,
    host: str,
    port: int,
    *,
    tick_s: float = DEFAULT_TICK_S,
    port_file: Path | None = None,
    stop: asyncio.Event | None = None,
) -> None:
    """Serve ``simulator`` on ``host:port`` (port 0 = any free port) until ``stop`` is set.

    Once listening, the bound port is logged and, if ``port_file`` is given, written there
    (atomically: a reader never sees a partial file).
    """
    stop = stop if stop is not None else asyncio.Event()
    server = ModbusTcpServer(simulator.sim_device(), address=(host, port))
    await server.serve_forever(background=True)
    bound = _bound_port(server)
    logger.info("HE-LRR device simulator serving Modbus TCP on %s:%d", host, bound)
    if port_file is not None:
        partial = port_file.with_name(port_file.name + ".partial")
        partial.write_text(f"{bound}\n", encoding="utf-8")
        os.replace(partial, port_file)
    ticker = asyncio.create_task(simulator.run(tick_s), name="device-sim physics")
    try:
        stopped = asyncio.create_task(stop.wait())
        await asyncio.wait({ticker, stopped}, return_when=asyncio.FIRST_COMPLETED)
        stopped.cancel()
        if ticker.done():
            ticker.result()  # re-raise what stopped the physics
    finally:
        ticker.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await ticker
        await server.shutdown()  # type: ignore[no-untyped-call]  # pymodbus leaves it untyped
        logger.info("device simulator stopped")


def build_simulator(
    device: DeviceConfig,
    *,
    task: str = "none",
    direction: Direction = "ccw",
    seed: int = 0,
    time_origin_us: int = 0,
    watchdog_ms: int = WATCHDOG_DEFAULT_MS,
) -> DeviceSimulator:
    """A device simulator for ``device`` on the wall clock, with a virtual patient that pedals
    ``task`` ("none", "motomed" on the default circle, "cpm" on the default line; the pedal
    starts on the path). Raises ValueError for an unknown task or a bad device option."""
    origin_s = time.monotonic()

    def now() -> float:
        return time.monotonic() - origin_s

    patient = VirtualPatient(seed=seed)
    config = sim_config_from_options(device) if device.driver == "sim" else SimConfig()
    robot = SimRobot(device, now, patient=patient, config=config, seed=seed)
    if task != "none":
        if task not in ("motomed", "cpm"):
            raise ValueError(f"task must be none, motomed or cpm, got {task!r}")
        trajectory = DEFAULT_CIRCLE if task == "motomed" else DEFAULT_LINE
        # The patient needs the pedal on its path (the circle's centre has no tangent); at the
        # path's start a session's approach is over at once, so the patient, who pedals from
        # the start here, never strains against it.
        robot.place(start_point(trajectory))
        patient.start_task(trajectory, "motomed" if task == "motomed" else "cpm", direction)
    return DeviceSimulator(robot, now, time_origin_us=time_origin_us, watchdog_ms=watchdog_ms)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m controller.robot.device_sim",
        description="HE-LRR device simulator: the Modbus register map served from SimRobot.",
    )
    parser.add_argument("--port", type=int, required=True, help="TCP port (0 = any free port)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1)")
    parser.add_argument("--device", type=Path, default=DEFAULT_DEVICE_PATH, help="device file")
    parser.add_argument(
        "--task",
        choices=("none", "motomed", "cpm"),
        default="none",
        help="what the virtual patient does (none: only sensor noise, tremor)",
    )
    parser.add_argument(
        "--direction",
        choices=get_args(Direction),
        default="ccw",
        help="MOTomed turning direction seen from +X",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the patient and the sensor")
    parser.add_argument(
        "--tick-ms",
        type=float,
        default=DEFAULT_TICK_S * 1e3,
        help="physics and watchdog period, ms",
    )
    parser.add_argument(
        "--watchdog-ms",
        type=int,
        default=WATCHDOG_DEFAULT_MS,
        help="heartbeat watchdog until the controller sets its own, ms",
    )
    parser.add_argument(
        "--time-origin-us",
        type=int,
        default=0,
        help="initial value of the device's µs counter (to test its wrap)",
    )
    parser.add_argument("--port-file", type=Path, help="write the bound port here once serving")
    parser.add_argument(
        "--no-realtime",
        action="store_true",
        help="normal scheduling (default: SCHED_FIFO one below the control loop, memory "
        "locked, where permitted: the drive controller it plays answers in time)",
    )
    parser.add_argument("--cpu", type=int, metavar="N", help="run on CPU N only")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; bad arguments or a bad device file exit with status 2 and one line."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be in 0..65535, got {args.port}")
    if not (math.isfinite(args.tick_ms) and 0.1 <= args.tick_ms <= 100.0):
        parser.error(f"--tick-ms must be in 0.1..100, got {args.tick_ms}")
    try:
        simulator = build_simulator(
            load_device(args.device),
            task=args.task,
            direction=args.direction,
            seed=args.seed,
            time_origin_us=args.time_origin_us,
            watchdog_ms=args.watchdog_ms,
        )
    except (ValueError, DriverError) as exc:
        parser.exit(2, f"{parser.prog}: error: {' '.join(str(exc).split())}\n")

    try:
        # As helrr robot drive-sim (docs/hardware.md, "Timing"): the peer of a real-time loop.
        prepare_realtime(fifo=not args.no_realtime, lock=not args.no_realtime, cpu=args.cpu,
                         priority=SIMULATOR_PRIORITY)  # fmt: skip
    except ValueError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    gc.collect()
    gc.freeze()  # the start-up's objects are never scanned again: young collections stay short

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stop.set)
        await serve(
            simulator,
            args.host,
            args.port,
            tick_s=args.tick_ms * 1e-3,
            port_file=args.port_file,
            stop=stop,
        )

    asyncio.run(run())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
