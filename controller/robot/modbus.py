"""The real robot over Modbus TCP: a ``Robot`` that speaks the register map of ``registers``.

``ModbusRobot`` implements the Robot protocol (``controller.robot.base``) over a pipelined
Modbus TCP connection of its own (``controller.robot.modbus_link``, frames built by the pure
``controller.robot.mbap``). Every command is built by a pure ``encode_*`` function of
``controller.robot.registers``; the device simulator (``python -m controller.robot.device_sim``)
serves the same map, so the driver is tested against it exactly as it would run against the
robot. The factory picks this driver when the device file says ``driver = "modbus"``; its
``[driver_options]`` are read by :meth:`ModbusRobot.from_device`::

    host = "192.168.10.20"   # the drive controller's address (required)
    port = 502               # TCP port
    unit_id = 1              # Modbus unit (device) id, 0..255
    timeout_s = 0.02         # per request, s; also the connect timeout
    watchdog_ms = 50         # heartbeat watchdog the device enforces, ms (5..1000)

Per tick the control loop calls ``read()`` and ``command(v)``, and neither waits a round trip:
``read()`` returns the newest answer to the state reads (function 04, 30 words) that earlier
ticks left in flight, which arrived while the loop slept, and sends the read for the next tick;
``command(v)`` sends the 7-word command block with a fresh heartbeat (function 16) and returns.
Answers are matched to their requests by MBAP transaction id and checked as they arrive; a
command answered with an error, or not answered within ``timeout_s``, is raised by the next
``read()``/``command()`` and shows as ``COMM_FAULT`` in the next state. Each state read records
the heartbeat of the last command sent before it, which the device (answering in order) must
echo. The loop's watchdog thread may call ``emergency_halt()``, which latches an e-stop over a
blocking socket of its own, without the event loop.

Errors::

    RobotError
    ├── CommTimeout      no answer within timeout_s, connection refused or lost
    ├── DriverError      the device answered with a Modbus exception, or with a block that does
    │                    not decode (wrong size, another register-map major version)
    ├── DriveFault       enable() while a drive fault is active or the e-stop circuit is open
    └── CommandRejected  a non-finite or unencodable velocity (the driver brakes instead)

Reconnect behaviour: the connection is opened lazily by the first call (or by ``connect()``).
The driver never retries a request: a request that fails raises, so the safety supervisor
decides what happens. A missing answer drops the connection (the device may have restarted);
an answer that comes after its request was given up is recognised by its transaction id and
discarded, never taken for another. The next call reconnects, at most once every
``reconnect_interval_s``; calls in between fail fast with ``CommTimeout`` instead of blocking the
loop. Each (re)connection writes the watchdog timeout and checks the register-map version. The
device zeroes its outputs and disables the drives when the heartbeat stops for more than
``watchdog_ms`` (reported as ``COMM_FAULT``), so after an outage the robot must be enabled again
explicitly: the driver never re-enables on its own.

Timestamps: the device stamps its state with its own µs counter (``uint32``, wrapping every
71.6 min). :class:`DeviceClock` unwraps it and maps it onto the injected controller clock
(``now``), so that ``RobotState.timestamp_s`` and ``force_timestamp_s`` stop advancing when the
device's readings do, which is what the supervisor's staleness check looks at.
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Final

from controller.device import DeviceConfig, DeviceError
from controller.kinematics import Vec3
from controller.robot.base import CommandRejected, CommTimeout, DriveFault, RobotFlags, RobotState
from controller.robot.mbap import (
    Expected,
    Reply,
    encode_read_input_registers,
    encode_write_register,
    encode_write_registers,
)
from controller.robot.modbus_link import Exchange, ModbusLink, PrefetchTimer
from controller.robot.registers import (
    COMMAND_ADDRESS,
    DRIVE_FAULT_BITS,
    MBAP_HEADER_BYTES,
    STATE_ADDRESS,
    STATE_COUNT,
    UINT32_MODULUS,
    WATCHDOG_DEFAULT_MS,
    ControlBits,
    DeviceState,
    DeviceStatus,
    DriverError,
    HoldingRegister,
    check_write_register_reply,
    decode_state,
    encode_control,
    encode_velocity_command,
    encode_watchdog_ms,
    encode_write_register_adu,
    next_heartbeat,
    status_to_flags,
)

logger = logging.getLogger(__name__)

DEFAULT_PORT: Final = 502
DEFAULT_UNIT_ID: Final = 1
DEFAULT_TIMEOUT_S: Final = 0.02
DEFAULT_RECONNECT_INTERVAL_S: Final = 0.5
DEFAULT_ENABLE_TIMEOUT_S: Final = 0.5
ENABLE_POLL_S: Final = 0.005
READS_IN_FLIGHT: Final = 2
"""State reads ``read()`` keeps in flight: one per tick while answers come within a period,
two when one takes up to two periods."""
PREFETCH_FRACTION: Final = 0.5
"""Where in the interval between two ``read()`` calls the next state read is sent: half way,
so its answer has half an interval to arrive and the state is about half an interval old."""
MAX_PREFETCH_INTERVAL_S: Final = 0.05
"""Calls further apart than this (not a control loop) send their next read at once."""
_INTERVAL_SMOOTHING: Final = 0.1
MAX_CLOCK_DRIFT: Final = 1e-3
"""Largest rate (s/s) at which the device clock may lag the controller clock (1000 ppm)."""

_OPTION_KEYS: Final = frozenset({"host", "port", "unit_id", "timeout_s", "watchdog_ms"})


def _receive(sock: socket.socket, count: int) -> bytes:
    data = b""
    while len(data) < count:
        chunk = sock.recv(count - len(data))
        if not chunk:
            raise ConnectionResetError("connection closed by the device")
        data += chunk
    return data


class DeviceClock:
    """Maps the device's wrapping µs counter onto the controller's clock.

    Each reading of the counter, received at controller time ``t``, was taken at or before
    ``t``, so ``t − device_s`` bounds the clock offset from above. The estimate follows the
    lowest such bound: it drops at once to a tighter bound (a faster answer, or a device clock
    running fast) and rises by at most ``max_drift`` seconds per second (a device clock
    running slow), so one slow answer never moves it. Mapped times are never later than the
    time the reading arrived.
    """

    def __init__(self, max_drift: float = MAX_CLOCK_DRIFT) -> None:
        if not (math.isfinite(max_drift) and max_drift >= 0.0):
            raise ValueError(f"max_drift must be a finite number ≥ 0, got {max_drift}")
        self._max_drift = max_drift
        self._last_raw_us: int | None = None
        self._extended_us = 0
        self._offset_s = 0.0
        self._last_received_s = 0.0
        self.restarts = 0
        """How many times the counter went backwards (the device restarted)."""

    def observe(self, device_time_us: int, received_s: float) -> float:
        """Record a reading of the device counter.

        Inputs: the counter value (µs, uint32) and the controller time the reading arrived (s).
        Output: the controller time at which the device took the reading (s).
        """
        if self._last_raw_us is None:
            self._extended_us = device_time_us
            first = True
        else:
            step_us = (device_time_us - self._last_raw_us) % UINT32_MODULUS
            first = step_us >= UINT32_MODULUS // 2
            if first:
                # A step of more than half the range is the counter going backwards.
                self.restarts += 1
                logger.warning("device clock went backwards: the device has restarted")
                self._extended_us = device_time_us
            else:
                self._extended_us += step_us
        self._last_raw_us = device_time_us
        device_s = self._extended_us * 1e-6
        bound_s = received_s - device_s
        if first:
            self._offset_s = bound_s
        else:
            allowed_s = self._offset_s + self._max_drift * (received_s - self._last_received_s)
            self._offset_s = min(bound_s, allowed_s)
        self._last_received_s = received_s
        return device_s + self._offset_s

    def to_local(self, device_time_us: int) -> float:
        """The controller time (s) of a device timestamp taken at or before the last observed
        reading (less than 2**32 µs before it), e.g. the force sample time."""
        if self._last_raw_us is None:
            raise DriverError("device clock: no reading observed yet")
        age_us = (self._last_raw_us - device_time_us) % UINT32_MODULUS
        return (self._extended_us - age_us) * 1e-6 + self._offset_s


class ModbusRobot:
    """The HE-LRR robot over Modbus TCP (see the module docstring for behaviour and errors).

    Inputs: the device configuration, the device's ``host``/``port``/``unit_id``, the per-request
    ``timeout_s`` (s), ``now`` (the controller clock the state's timestamps refer to, s),
    ``watchdog_ms`` (the heartbeat watchdog the device enforces), ``reconnect_interval_s`` and
    ``enable_timeout_s`` (both s, real time). Raises ``ValueError`` naming a bad argument.
    """

    def __init__(
        self,
        device: DeviceConfig,
        host: str,
        port: int = DEFAULT_PORT,
        unit_id: int = DEFAULT_UNIT_ID,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        *,
        now: Callable[[], float] = time.monotonic,
        watchdog_ms: int = WATCHDOG_DEFAULT_MS,
        reconnect_interval_s: float = DEFAULT_RECONNECT_INTERVAL_S,
        enable_timeout_s: float = DEFAULT_ENABLE_TIMEOUT_S,
    ) -> None:
        if not host.strip():
            raise ValueError("host must not be empty")
        if not 1 <= port <= 65535:
            raise ValueError(f"port must be in 1..65535, got {port}")
        if not 0 <= unit_id <= 255:
            raise ValueError(f"unit_id must be in 0..255, got {unit_id}")
        for name, value in (
            ("timeout_s", timeout_s),
            ("reconnect_interval_s", reconnect_interval_s),
            ("enable_timeout_s", enable_timeout_s),
        ):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        try:
            self._watchdog_word = encode_watchdog_ms(watchdog_ms)
        except DriverError as exc:
            raise ValueError(str(exc)) from exc
        self.device = device
        self.host = host
        self.port = port
        self.unit_id = unit_id
        self.timeout_s = timeout_s
        self._now = now
        self._reconnect_interval_s = reconnect_interval_s
        self._enable_timeout_s = enable_timeout_s
        self._link: ModbusLink | None = None
        self._reads: deque[Exchange] = deque()
        self._command_in_flight: Exchange | None = None
        self._waiting_command: list[int] | None = None
        self.commands_replaced = 0
        """Commands replaced by a newer one before the device had answered the one before."""
        self._last_read_call_s: float | None = None
        self._call_interval_s: float | None = None
        self._prefetch: PrefetchTimer | None = None
        self._latest: RobotState | None = None
        self._next_connect_s = -math.inf
        self._heartbeat = 0
        self._expected_echo: int | None = None
        self._failed_since_read = False
        self._clock = DeviceClock()
        self._clock_restarts = 0
        self._last_force_counter: int | None = None
        self._last_force_timestamp_s = -math.inf
        self.last_device_state: DeviceState | None = None
        self.reads_waited = 0
        """Calls of ``read()`` whose pipelined answer had not arrived yet (so they waited)."""
        """The last state block read, in device units (for diagnostics and tests)."""
        self._halt_lock = threading.Lock()
        self._halt_transaction = 0

    @classmethod
    def from_device(cls, device: DeviceConfig, now: Callable[[], float]) -> ModbusRobot:
        """Build the driver from the device file's ``[driver_options]`` (module docstring).

        Raises ``DeviceError`` (a ValueError) naming the option that is missing, unknown or of
        the wrong type or range.
        """
        options = device.driver_options
        unknown = sorted(set(options) - _OPTION_KEYS)
        if unknown:
            raise DeviceError(f"driver_options: unknown option(s) {', '.join(unknown)}")
        host = options.get("host")
        if not isinstance(host, str):
            raise DeviceError("driver_options.host must be a host name or address (text)")

        def integer(key: str, default: int) -> int:
            value = options.get(key, default)
            if isinstance(value, bool) or not isinstance(value, int):
                raise DeviceError(f"driver_options.{key} must be an integer, got {value!r}")
            return value

        timeout_s = options.get("timeout_s", DEFAULT_TIMEOUT_S)
        if isinstance(timeout_s, bool) or not isinstance(timeout_s, int | float):
            raise DeviceError(f"driver_options.timeout_s must be a number, got {timeout_s!r}")
        try:
            return cls(
                device,
                host,
                port=integer("port", DEFAULT_PORT),
                unit_id=integer("unit_id", DEFAULT_UNIT_ID),
                timeout_s=float(timeout_s),
                now=now,
                watchdog_ms=integer("watchdog_ms", WATCHDOG_DEFAULT_MS),
            )
        except ValueError as exc:
            raise DeviceError(f"driver_options: {exc}") from exc

    @property
    def endpoint(self) -> str:
        return f"{self.host}:{self.port} unit {self.unit_id}"

    @property
    def connected(self) -> bool:
        return self._link is not None and self._link.connected

    @property
    def late_answers(self) -> int:
        """Answers that came after their request was given up, on the current connection."""
        return 0 if self._link is None else self._link.late_answers

    @property
    def heartbeat(self) -> int:
        """The heartbeat sent with the last velocity command (0 before the first)."""
        return self._heartbeat

    async def connect(self) -> None:
        """Open the connection now rather than on the first call.

        Writes the watchdog timeout and checks the register-map version. Raises
        ``CommTimeout`` (no connection) or ``DriverError`` (the device speaks another map).
        """
        await self._ensure_connected()

    async def close(self) -> None:
        """Close the connection. The drives are left to the device's heartbeat watchdog."""
        self._drop()
        if self._prefetch is not None:
            self._prefetch.close()
            self._prefetch = None

    async def __aenter__(self) -> ModbusRobot:
        await self.connect()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def read(self) -> RobotState:
        """The newest state the device has answered with; never waits a round trip.

        Each call collects the state reads that have been answered since the previous call
        (they arrived while the caller slept or planned; each is checked, and the newest one is
        returned), then sends the read for the next call half way to it (``PREFETCH_FRACTION``
        of the interval between calls; at once for calls more than 50 ms apart, or when a call
        comes before the read was sent), keeping at most ``READS_IN_FLIGHT`` in flight. When
        no new answer has arrived, the previous state is returned again with its own
        timestamps, unless it is older than the interval between calls: then the oldest read
        in flight is awaited (until its deadline), so a late answer makes the caller late
        rather than its state stale. The
        first call after connecting, or after ``disable``/``estop``, waits for its answer.
        Output: the state in mm, mm/s, N and seconds on ``now``, stamped with the time the
        device sampled it. Raises ``CommTimeout`` (a read unanswered for ``timeout_s``) or
        ``DriverError``, also for a velocity command whose answer failed or did not come in time.
        """
        link = await self._ensure_connected()
        self._collect_failures(link)
        reads = self._reads
        prefetch = self._prefetch
        if prefetch is not None and prefetch.loop is not asyncio.get_running_loop():
            prefetch.close()
            prefetch = self._prefetch = None
        came_early = prefetch is not None and prefetch.cancel()
        if self._latest is None and not reads:
            reads.append(self._send_read(link))
        elif reads and not reads[0].done.is_set():
            # An answer may sit unread in the socket (the clock's spin does not run the event
            # loop): the first yield lets the loop poll it, the second runs its callback.
            await asyncio.sleep(0)
            await asyncio.sleep(0)
        newest: RobotState | None = None
        while reads and reads[0].done.is_set():
            newest, _ = await self._state_of(link, reads.popleft())
        if newest is None and reads and (self._latest is None or self._must_wait(link, reads[0])):
            if not reads[0].done.is_set():
                self.reads_waited += 1
            newest, _ = await self._state_of(link, reads.popleft())
        if newest is not None:
            self._latest = newest
        if len(reads) < READS_IN_FLIGHT and link.connected:
            delay_s = self._prefetch_delay_s()
            if delay_s is None or came_early:
                reads.append(self._send_read(link))
            else:
                if self._prefetch is None:
                    self._prefetch = PrefetchTimer(self._send_prefetched_read)
                self._prefetch.arm(delay_s)
        assert self._latest is not None
        return self._latest

    def _must_wait(self, link: ModbusLink, oldest: Exchange) -> bool:
        """Whether to wait for ``oldest`` rather than return the previous state again: it is
        overdue (so it fails now), or the previous state is already older than the interval
        between calls (a late answer then costs the caller lateness instead of staleness)."""
        if link.overdue(oldest):
            return True
        interval_s = self._call_interval_s
        latest = self._latest
        return (
            interval_s is not None
            and latest is not None
            and self._now() - latest.timestamp_s > interval_s
        )

    def _prefetch_delay_s(self) -> float | None:
        """How long after this call to send the next state read (None: now)."""
        now_s = time.monotonic()
        last_s, self._last_read_call_s = self._last_read_call_s, now_s
        if last_s is None:
            return None
        step_s = now_s - last_s
        interval_s = self._call_interval_s
        if interval_s is None or step_s > MAX_PREFETCH_INTERVAL_S:
            interval_s = step_s
        else:
            interval_s += _INTERVAL_SMOOTHING * (step_s - interval_s)
        self._call_interval_s = interval_s
        if interval_s > MAX_PREFETCH_INTERVAL_S:
            return None
        return PREFETCH_FRACTION * interval_s

    def _send_prefetched_read(self) -> None:
        link = self._link
        if link is None or not link.connected or len(self._reads) >= READS_IN_FLIGHT:
            return
        try:
            self._reads.append(self._send_read(link))
        except CommTimeout as exc:
            logger.error("%s", exc)
            self._failed_since_read = True

    async def read_fresh(self) -> RobotState:
        """The state as of this call: sends a read and waits for its answer (one round trip).

        For commissioning and diagnostics, not for the control loop's ticks. Raises
        ``CommTimeout`` or ``DriverError``.
        """
        state, _ = await self._fresh_read()
        return state

    def _send_read(self, link: ModbusLink) -> Exchange:
        unit = self.unit_id
        return link.send(
            "read state",
            lambda tid: encode_read_input_registers(tid, unit, STATE_ADDRESS, STATE_COUNT),
            echo=self._expected_echo,
        )

    async def _fresh_read(self) -> tuple[RobotState, DeviceState]:
        link = await self._ensure_connected()
        self._collect_failures(link)
        waiting = self._waiting_command
        if waiting is not None:  # the state as of now includes the last command given
            self._send_command(link, waiting, urgent=True)
        self._reads.clear()
        state, device_state = await self._state_of(link, self._send_read(link))
        self._latest = state
        return state, device_state

    async def _state_of(
        self, link: ModbusLink, exchange: Exchange
    ) -> tuple[RobotState, DeviceState]:
        try:
            reply = await link.wait(exchange)
        except CommTimeout:
            self._fail()
            raise
        except DriverError:
            self._failed_since_read = True
            raise
        received_s = exchange.received_s
        try:
            device_state = decode_state(reply.registers)
        except DriverError:
            self._failed_since_read = True
            raise
        timestamp_s = self._clock.observe(device_state.device_time_us, received_s)
        if device_state.force_counter == self._last_force_counter:
            # The same sample as before, whatever its time register says: the same timestamp.
            force_timestamp_s = self._last_force_timestamp_s
        else:
            force_timestamp_s = self._clock.to_local(device_state.force_time_us)
        self._last_force_counter = device_state.force_counter
        self._last_force_timestamp_s = force_timestamp_s

        flags = status_to_flags(device_state.status)
        if self._failed_since_read:
            flags |= RobotFlags.COMM_FAULT
            self._failed_since_read = False
        echo = device_state.heartbeat_echo
        if exchange.echo is not None and echo != exchange.echo:
            # Another master writes to the device, or it lost a command sent before this read.
            logger.warning(
                "%s echoes heartbeat %d, %d was sent", self.endpoint, echo, exchange.echo
            )
            flags |= RobotFlags.COMM_FAULT
        if self._clock.restarts != self._clock_restarts:
            self._clock_restarts = self._clock.restarts
            flags |= RobotFlags.COMM_FAULT
        self.last_device_state = device_state
        state = RobotState(
            lengths_mm=device_state.lengths_mm,
            velocities_mm_s=device_state.velocities_mm_s,
            mcf_n=device_state.force_n,
            timestamp_s=timestamp_s,
            force_timestamp_s=force_timestamp_s,
            flags=flags,
        )
        return state, device_state

    def _collect_failures(self, link: ModbusLink) -> None:
        """Raise what went wrong with the commands sent without waiting: a missing answer is a
        ``CommTimeout`` (and the connection is dropped), an error answer a ``DriverError``."""
        failures = link.take_failures()
        if not failures:
            return
        self._failed_since_read = True
        for failure in failures:
            logger.error("%s", failure)
        timeouts = [failure for failure in failures if isinstance(failure, CommTimeout)]
        if timeouts:
            self._fail()
            raise timeouts[0]
        raise failures[0]

    async def command(self, velocities_mm_s: Vec3) -> None:
        """Send actuator velocity set-points (mm/s) with the next heartbeat, without waiting.

        The write's answer is checked when it arrives; a failure is raised by the next call of
        ``read`` or ``command``. Raises ``CommandRejected`` for a non-finite or unencodable
        velocity, after sending zero; ``CommTimeout`` when not connected or an earlier write's
        answer is missing; ``DriverError`` when an earlier write was answered with an error.
        """
        link = await self._ensure_connected()
        self._collect_failures(link)
        self._heartbeat = next_heartbeat(self._heartbeat)
        try:
            words = encode_velocity_command(velocities_mm_s, self._heartbeat)
        except DriverError as exc:
            logger.error("velocity command %s rejected, braking: %s", velocities_mm_s, exc)
            try:
                self._send_command(
                    link, encode_velocity_command((0.0, 0.0, 0.0), self._heartbeat), urgent=True
                )
            except (CommTimeout, DriverError) as brake_exc:
                logger.error("zero command after a rejected one failed: %s", brake_exc)
            raise CommandRejected(f"velocity command rejected: {exc}") from exc
        self._send_command(link, words)

    async def enable(self) -> None:
        """Reset latched faults and power the drives at zero velocity; wait until enabled.

        Raises ``DriveFault`` when a drive fault is active, the e-stop circuit is open, or the
        device does not report enabled within ``enable_timeout_s``; ``CommTimeout``.
        """
        await self._write_control(ControlBits.FAULT_RESET | ControlBits.ENABLE, "enable")
        deadline_s = time.monotonic() + self._enable_timeout_s
        while True:
            _, state = await self._fresh_read()
            faulted = [
                str(number)
                for number, bit in enumerate(DRIVE_FAULT_BITS, start=1)
                if state.status & bit
            ]
            if faulted:
                raise DriveFault(
                    f"enable refused by {self.endpoint}: fault on drive {', '.join(faulted)}"
                )
            if state.status & DeviceStatus.ESTOP_INPUT:
                raise DriveFault(f"enable refused by {self.endpoint}: the e-stop circuit is open")
            if state.status & DeviceStatus.ENABLED:
                logger.info("%s enabled", self.endpoint)
                return
            if time.monotonic() >= deadline_s:
                raise DriveFault(
                    f"{self.endpoint} did not enable within {self._enable_timeout_s} s "
                    f"(status {state.status!r})"
                )
            await asyncio.sleep(ENABLE_POLL_S)

    async def disable(self) -> None:
        """Controlled stop and power down; the device closes the brakes at rest."""
        await self._write_control(ControlBits.DISABLE, "disable")

    async def estop(self) -> None:
        """Emergency stop: the device latches ESTOP and brakes at once.

        Tried even while reconnects are being spaced out; raises ``CommTimeout`` if it could
        not be confirmed, and then the device's heartbeat watchdog still stops the drives
        within ``watchdog_ms`` (the hardwired stop circuit does not depend on this link).
        """
        link = await self._ensure_connected(urgent=True)
        await self._control_on(link, ControlBits.ESTOP, "estop")
        logger.warning("%s e-stop sent", self.endpoint)

    def emergency_halt(self) -> None:
        """Latch an e-stop from any thread, without the event loop (the loop watchdog's stop).

        Synchronous and thread-safe: it writes ``ESTOP`` to the control word over a TCP
        connection of its own (one function-06 frame built by ``encode_write_register_adu``),
        waiting at most ``timeout_s`` each for the connection and the answer; ``enable()``
        clears it like any e-stop. Raises ``CommTimeout`` if the device could not be reached
        and ``DriverError`` for a wrong answer; the device's heartbeat watchdog stops the drives
        in any case, since a stalled loop sends no heartbeat.
        """
        with self._halt_lock:
            self._halt_transaction = self._halt_transaction % 0xFFFF + 1
            frame = encode_write_register_adu(
                self._halt_transaction,
                self.unit_id,
                HoldingRegister.CONTROL,
                encode_control(ControlBits.ESTOP),
            )
        try:
            with socket.create_connection((self.host, self.port), timeout=self.timeout_s) as sock:
                sock.settimeout(self.timeout_s)
                sock.sendall(frame)
                header = _receive(sock, MBAP_HEADER_BYTES)
                body_bytes = int.from_bytes(header[4:6], "big") - 1
                if not 0 < body_bytes <= 253:
                    raise DriverError(f"emergency halt: malformed answer {header.hex()}")
                reply = header + _receive(sock, body_bytes)
        except OSError as exc:
            raise CommTimeout(f"emergency halt: {self.endpoint} not reached: {exc!r}") from exc
        check_write_register_reply(frame, reply)
        logger.warning("%s emergency halt: e-stop latched", self.endpoint)

    def _send_command(self, link: ModbusLink, words: list[int], *, urgent: bool = False) -> None:
        # One command in flight at most: a newer one waits for its answer and replaces any
        # older one waiting (only the newest set-point matters), so a device slower than the
        # loop receives commands at its own pace instead of a growing queue that would delay
        # the state reads behind it.
        in_flight = self._command_in_flight
        if urgent:
            self._waiting_command = None  # superseded; the urgent one goes out now, in order
        elif in_flight is not None and not in_flight.done.is_set():
            if self._waiting_command is not None:
                self.commands_replaced += 1
            self._waiting_command = words
            return
        unit = self.unit_id
        exchange = link.send(
            "velocity command",
            lambda tid: encode_write_registers(tid, unit, COMMAND_ADDRESS, words),
            watched=False,
        )
        exchange.on_done = self._send_waiting_command
        self._command_in_flight = exchange
        self._expected_echo = words[0]

    def _send_waiting_command(self) -> None:
        words, self._waiting_command = self._waiting_command, None
        link = self._link
        if words is None or link is None or not link.connected:
            return
        try:
            self._send_command(link, words)
        except CommTimeout as exc:
            logger.error("%s", exc)
            self._failed_since_read = True

    async def _write_control(self, bits: ControlBits, what: str) -> None:
        link = await self._ensure_connected()
        await self._control_on(link, bits, what)

    async def _control_on(self, link: ModbusLink, bits: ControlBits, what: str) -> None:
        # The reads in flight predate this change of state: the next read() waits for a new one.
        # A command still waiting to be sent is dropped: it must never follow an enable.
        self._waiting_command = None
        self._reads.clear()
        self._latest = None
        word = encode_control(bits)
        await self._transact(
            link,
            what,
            lambda tid: encode_write_register(tid, self.unit_id, HoldingRegister.CONTROL, word),
        )

    async def _transact(
        self, link: ModbusLink, what: str, build: Callable[[int], tuple[bytes, Expected]]
    ) -> Reply:
        try:
            return await link.wait(link.send(what, build))
        except CommTimeout:
            self._fail()
            raise
        except DriverError:
            self._failed_since_read = True
            raise

    async def _ensure_connected(self, *, urgent: bool = False) -> ModbusLink:
        if self._link is not None and self._link.connected:
            return self._link
        if self._link is not None:
            logger.error("%s: %s", self.endpoint, self._link.closed_by)
            self._fail()
        now_s = time.monotonic()
        if now_s < self._next_connect_s and not urgent:
            raise CommTimeout(
                f"not connected to {self.endpoint}; next attempt in "
                f"{(self._next_connect_s - now_s) * 1e3:.0f} ms"
            )
        self._next_connect_s = now_s + self._reconnect_interval_s
        link = ModbusLink(self.endpoint, self.unit_id, self.timeout_s, self._now)
        await link.open(self.host, self.port)
        try:
            await self._handshake(link)
        except BaseException:
            link.close()
            raise
        self._link = link
        self._expected_echo = None
        self._reads.clear()
        self._latest = None
        self._next_connect_s = -math.inf
        logger.info("connected to %s", self.endpoint)
        return link

    async def _handshake(self, link: ModbusLink) -> None:
        unit = self.unit_id
        watchdog = self._watchdog_word
        await link.wait(
            link.send(
                "set watchdog",
                lambda tid: encode_write_register(tid, unit, HoldingRegister.WATCHDOG_MS, watchdog),
            )
        )
        reply = await link.wait(
            link.send(
                "check register map",
                lambda tid: encode_read_input_registers(tid, unit, STATE_ADDRESS, STATE_COUNT),
            )
        )
        state = decode_state(reply.registers)
        if state.watchdog_ms != self._watchdog_word:
            raise DriverError(
                f"{self.endpoint} runs a {state.watchdog_ms} ms watchdog, "
                f"{self._watchdog_word} ms was set"
            )

    def _fail(self) -> None:
        self._failed_since_read = True
        self._drop()

    def _drop(self) -> None:
        self._command_in_flight = None
        self._waiting_command = None
        if self._prefetch is not None:
            self._prefetch.cancel()
        self._last_read_call_s = None
        self._reads.clear()
        self._latest = None
        if self._link is not None:
            self._link.close()
            self._link = None
