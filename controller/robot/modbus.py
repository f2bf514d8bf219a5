"""The real robot over Modbus TCP: a ``Robot`` that speaks the register map of ``registers``.

``ModbusRobot`` implements the Robot protocol (``controller.robot.base``) with pymodbus's async
TCP client. Every command is built by a pure ``encode_*`` function of
``controller.robot.registers`` and sent by a thin coroutine here; the device simulator
(``python -m controller.robot.device_sim``) serves the same map, so the driver is tested
against it exactly as it would run against the robot. The factory picks this driver when the
device file says ``driver = "modbus"``; its ``[driver_options]`` are read by
:meth:`ModbusRobot.from_device`::

    host = "192.168.10.20"   # the drive controller's address (required)
    port = 502               # TCP port
    unit_id = 1              # Modbus unit (device) id, 0..255
    timeout_s = 0.02         # per request, s; also the connect timeout
    watchdog_ms = 50         # heartbeat watchdog the device enforces, ms (5..1000)

Per tick the control loop calls ``read()`` (one read of the 30-word input block, code 04) and
``command(v)`` (one write of the 7-word command block with a fresh heartbeat, code 16). The
loop's watchdog thread may call ``emergency_halt()``, which latches an e-stop over a blocking
socket of its own, without the event loop.

Errors::

    RobotError
    ├── CommTimeout      no answer within timeout_s, connection refused or lost
    ├── DriverError      the device answered with a Modbus exception, or with a block that does
    │                    not decode (wrong size, another register-map major version)
    ├── DriveFault       enable() while a drive fault is active or the e-stop circuit is open
    └── CommandRejected  a non-finite or unencodable velocity (the driver brakes instead)

pymodbus's own exceptions never leave this module; they are re-raised ``from`` the original.

Reconnect behaviour: the connection is opened lazily by the first call (or by ``connect()``).
The driver never retries a request: a request that fails raises at once, so the safety
supervisor decides what happens, and the connection is dropped (a late answer could otherwise be
taken for the answer to the next request). The next call reconnects, at most once every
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
from collections.abc import Awaitable, Callable
from typing import Final

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.pdu import ModbusPDU

from controller.device import DeviceConfig, DeviceError
from controller.kinematics import Vec3
from controller.robot.base import CommandRejected, CommTimeout, DriveFault, RobotFlags, RobotState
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
MAX_CLOCK_DRIFT: Final = 1e-3
"""Largest rate (s/s) at which the device clock may lag the controller clock (1000 ppm)."""

_OPTION_KEYS: Final = frozenset({"host", "port", "unit_id", "timeout_s", "watchdog_ms"})

_MODBUS_EXCEPTIONS: Final = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "device failure",
    6: "device busy",
}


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
        self._client: AsyncModbusTcpClient | None = None
        self._next_connect_s = -math.inf
        self._heartbeat = 0
        self._expected_echo: int | None = None
        self._failed_since_read = False
        self._clock = DeviceClock()
        self._clock_restarts = 0
        self._last_force_counter: int | None = None
        self._last_force_timestamp_s = -math.inf
        self.last_device_state: DeviceState | None = None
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
        return self._client is not None and self._client.connected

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

    async def __aenter__(self) -> ModbusRobot:
        await self.connect()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def read(self) -> RobotState:
        """Read the state block (one request). Output: the state in mm, mm/s, N and seconds on
        ``now``. Raises ``CommTimeout`` or ``DriverError``."""
        state, _ = await self._read()
        return state

    async def _read(self) -> tuple[RobotState, DeviceState]:
        response = await self._request(
            "read state",
            lambda client: client.read_input_registers(
                STATE_ADDRESS, count=STATE_COUNT, device_id=self.unit_id
            ),
        )
        received_s = self._now()
        try:
            device_state = decode_state(response.registers)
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
        if self._expected_echo is not None and echo != self._expected_echo:
            # Another master writes to the device, or it lost our last command.
            logger.warning(
                "%s echoes heartbeat %d, %d was sent", self.endpoint, echo, self._expected_echo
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

    async def command(self, velocities_mm_s: Vec3) -> None:
        """Send actuator velocity set-points (mm/s) with the next heartbeat (one request).

        Raises ``CommandRejected`` for a non-finite or unencodable velocity, after commanding
        zero; ``CommTimeout`` or ``DriverError`` when the write fails.
        """
        self._heartbeat = next_heartbeat(self._heartbeat)
        try:
            words = encode_velocity_command(velocities_mm_s, self._heartbeat)
        except DriverError as exc:
            logger.error("velocity command %s rejected, braking: %s", velocities_mm_s, exc)
            try:
                await self._send_command(encode_velocity_command((0.0, 0.0, 0.0), self._heartbeat))
            except (CommTimeout, DriverError) as brake_exc:
                logger.error("zero command after a rejected one failed: %s", brake_exc)
            raise CommandRejected(f"velocity command rejected: {exc}") from exc
        await self._send_command(words)

    async def enable(self) -> None:
        """Reset latched faults and power the drives at zero velocity; wait until enabled.

        Raises ``DriveFault`` when a drive fault is active, the e-stop circuit is open, or the
        device does not report enabled within ``enable_timeout_s``; ``CommTimeout``.
        """
        await self._write_control(ControlBits.FAULT_RESET | ControlBits.ENABLE, "enable")
        deadline_s = time.monotonic() + self._enable_timeout_s
        while True:
            _, state = await self._read()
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
        word = encode_control(ControlBits.ESTOP)
        client = await self._ensure_connected(urgent=True)
        await self._transact(
            client,
            "estop",
            lambda c: c.write_register(HoldingRegister.CONTROL, word, device_id=self.unit_id),
        )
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

    async def _send_command(self, words: list[int]) -> None:
        await self._request(
            "velocity command",
            lambda client: client.write_registers(COMMAND_ADDRESS, words, device_id=self.unit_id),
        )
        self._expected_echo = words[0]

    async def _write_control(self, bits: ControlBits, what: str) -> None:
        word = encode_control(bits)
        await self._request(
            what,
            lambda client: client.write_register(
                HoldingRegister.CONTROL, word, device_id=self.unit_id
            ),
        )

    async def _request(
        self, what: str, call: Callable[[AsyncModbusTcpClient], Awaitable[ModbusPDU]]
    ) -> ModbusPDU:
        client = await self._ensure_connected()
        return await self._transact(client, what, call)

    async def _transact(
        self,
        client: AsyncModbusTcpClient,
        what: str,
        call: Callable[[AsyncModbusTcpClient], Awaitable[ModbusPDU]],
    ) -> ModbusPDU:
        try:
            async with asyncio.timeout(self.timeout_s):
                response = await call(client)
        except asyncio.CancelledError:
            # The answer may still arrive and would be taken for the next request's.
            self._fail()
            raise
        except TimeoutError as exc:
            self._fail()
            raise CommTimeout(
                f"{what}: no answer from {self.endpoint} within {self.timeout_s * 1e3:g} ms"
            ) from exc
        except (ConnectionException, ModbusIOException) as exc:
            self._fail()
            raise CommTimeout(f"{what}: connection to {self.endpoint} failed: {exc}") from exc
        except ModbusException as exc:
            self._fail()
            raise DriverError(f"{what}: {self.endpoint}: {exc}") from exc
        if response.isError():
            self._failed_since_read = True
            code = int(getattr(response, "exception_code", 0))
            raise DriverError(
                f"{what}: {self.endpoint} answered Modbus exception {code} "
                f"({_MODBUS_EXCEPTIONS.get(code, 'unknown')})"
            )
        return response

    async def _ensure_connected(self, *, urgent: bool = False) -> AsyncModbusTcpClient:
        if self._client is not None and self._client.connected:
            return self._client
        self._drop()
        now_s = time.monotonic()
        if now_s < self._next_connect_s and not urgent:
            raise CommTimeout(
                f"not connected to {self.endpoint}; next attempt in "
                f"{(self._next_connect_s - now_s) * 1e3:.0f} ms"
            )
        self._next_connect_s = now_s + self._reconnect_interval_s
        client = AsyncModbusTcpClient(
            self.host,
            port=self.port,
            timeout=self.timeout_s,
            retries=0,
            reconnect_delay=0,
            name=f"helrr-{self.host}:{self.port}",
        )
        try:
            async with asyncio.timeout(self.timeout_s):
                connected = await client.connect()
        except (TimeoutError, OSError, ModbusException) as exc:
            client.close()
            raise CommTimeout(f"cannot connect to {self.endpoint}: {exc!r}") from exc
        if not connected:
            client.close()
            raise CommTimeout(f"cannot connect to {self.endpoint}")
        try:
            await self._handshake(client)
        except BaseException:
            client.close()
            raise
        self._client = client
        self._expected_echo = None
        self._next_connect_s = -math.inf
        logger.info("connected to %s", self.endpoint)
        return client

    async def _handshake(self, client: AsyncModbusTcpClient) -> None:
        await self._transact(
            client,
            "set watchdog",
            lambda c: c.write_register(
                HoldingRegister.WATCHDOG_MS, self._watchdog_word, device_id=self.unit_id
            ),
        )
        response = await self._transact(
            client,
            "check register map",
            lambda c: c.read_input_registers(
                STATE_ADDRESS, count=STATE_COUNT, device_id=self.unit_id
            ),
        )
        state = decode_state(response.registers)
        if state.watchdog_ms != self._watchdog_word:
            raise DriverError(
                f"{self.endpoint} runs a {state.watchdog_ms} ms watchdog, "
                f"{self._watchdog_word} ms was set"
            )

    def _fail(self) -> None:
        self._failed_since_read = True
        self._drop()

    def _drop(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
