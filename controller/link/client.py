"""The controller's end of the robot link: one WebSocket it dials out to the backend.

``LinkClient.run`` is two tasks on the control loop's event loop, neither of which the loop
ever waits for (DESIGN.md §2, §3):

- the **pump** (every ``pump_s``) drains the loop's bounded telemetry and event queues: every
  telemetry chunk, session event and summary goes into the journal (``controller.link.journal``)
  first; a request the loop rejected becomes an ``error`` for its request id; state changes
  outside a session (nothing the backend stores) are sent as they are, after the journal's
  items.
  Observers (``observers``) see every loop event here, off the tick.
- the **connection** dials ``url`` with the robot token (``Authorization: Bearer …``), sends
  ``hello`` (device, state, session, sessions the journal still holds, view port), then runs a
  reader, a sender and a status sender (``status_hz``, 1–10 Hz) until the socket closes; then it
  waits an exponentially growing, jittered delay (``Backoff``) and dials again.

Sending: the sender takes the journal's entries in order, each only once it is durable (on
disk), at most ``window`` unanswered at a time; after a reconnect everything not yet
acknowledged is sent again from the start (the backend ingests idempotently). An entry the
backend processed but never acknowledges (a chunk after a gap, acks being cumulative) is given up
after ``MAX_PASSED`` connections; an acknowledged summary settles everything of its session.
Encoding a chunk for the wire (base64 and JSON, ≈ 0.1 ms) happens here, between ticks, one
chunk at a time.

Commands (``start``, ``set_params``, ``pause``, ``resume``, ``stop``, ``estop``, ``reset``) go to
the loop's methods, which queue them for the next tick boundary; a malformed frame, a command
for another session, or one the loop refuses (a value beyond the device's hard caps, a state
that does not allow it) is answered with ``error`` naming the request and the reason, and the
link carries on. An e-stop is never refused.

Link loss: the loop is told at once (``link_lost``: a running session stops under control and
holds); the connection's return is told too (``link_restored``), but motion resumes only on an
explicit ``resume``. A session still held ``link_hold_s`` after the loss is stopped.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import random
import time
import urllib.parse
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Final, Protocol

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from controller.device import DeviceConfig
from controller.fpvc import FPVCParams
from controller.link.journal import Entry, Journal, JournalFailure
from controller.link.messages import (
    MAX_MESSAGE_BYTES,
    PROTOCOL_VERSION,
    Ack,
    BackendMessage,
    DeviceReport,
    DirectionReport,
    EStop,
    Event,
    Hello,
    LinkProtocolError,
    ParameterChange,
    Pause,
    Reset,
    Resume,
    Reverse,
    SafetyEventReport,
    SegmentReport,
    SetParams,
    Start,
    Status,
    Stop,
    Summary,
    SummaryReport,
    Telemetry,
    encode,
    parse_backend_message,
)
from controller.link.messages import Error as ErrorMessage
from controller.link.storage import check_room, reserve_bytes
from controller.loop import (
    DirectionChanged,
    LoopEvent,
    LoopStatus,
    ParamsChanged,
    PhaseChanged,
    RequestRejected,
    SegmentStarted,
    SessionSummary,
    Source,
    StateChanged,
)
from controller.safety import Kind, SafetyEvent
from controller.session import SessionSpec
from controller.states import State
from controller.telemetry import BoundedQueue, TelemetryChunk

__all__ = [
    "LINK_PATH",
    "MAX_PASSED",
    "Backoff",
    "LinkClient",
    "LinkStats",
    "LoopHandle",
    "link_url",
    "summary_message",
]

logger = logging.getLogger(__name__)


class _TelemetryHandle(Protocol):
    @property
    def record(self) -> BoundedQueue[TelemetryChunk]: ...

    def last_sample(self) -> dict[str, float | int] | None: ...


class LoopHandle(Protocol):
    """What the link (and the runner's view feed) needs of a control loop: ``ControlLoop``
    in one process, ``controller.remote_loop.RemoteLoop`` across the two processes."""

    @property
    def state(self) -> State: ...
    @property
    def session_id(self) -> str | None: ...
    @property
    def pending_session_id(self) -> str | None: ...
    @property
    def tick(self) -> int: ...
    @property
    def period_s(self) -> float: ...
    @property
    def events(self) -> BoundedQueue[LoopEvent]: ...
    @property
    def telemetry(self) -> _TelemetryHandle: ...

    def status(self) -> LoopStatus: ...
    def start(self, spec: SessionSpec, *, request_id: str | None = None) -> None: ...
    def pause(self, *, request_id: str | None = None, by: str | None = None) -> None: ...
    def resume(self, *, request_id: str | None = None, by: str | None = None) -> None: ...
    def stop(self, *, request_id: str | None = None, by: str | None = None) -> None: ...
    def reverse(self, *, request_id: str | None = None, by: str | None = None) -> None: ...
    def estop(self, *, request_id: str | None = None, by: str | None = None) -> None: ...
    def reset(self, *, by: str = "controller", request_id: str | None = None) -> None: ...
    def set_params(self, params: FPVCParams, *, by: str | None = None,
                   source: Source = "controller",
                   request_id: str | None = None) -> None: ...  # fmt: skip
    def report(self, kind: Kind, message: str, *, value: float = 1.0,
               threshold: float = 0.0) -> None: ...  # fmt: skip
    def link_lost(self) -> None: ...
    def link_restored(self) -> None: ...
    def request_exit(self) -> None: ...


LINK_PATH: Final = "/api/v1/robot/link"
"""The backend's robot-link endpoint."""

MAX_PASSED: Final = 3
"""Connections on which the backend acknowledged later items but not this one before it is
given up."""

DEFAULT_WINDOW: Final = 256
"""Journal entries sent and not yet answered (ack or error), at most."""

WINDOW_STALL_S: Final = 5.0
"""A full window with no answer for this long is reset (the backend does not answer every
frame, e.g. a chunk before chunk 0 arrived); the link must never deadlock on its own window."""

_LOAD_AHEAD: Final = 64
_TRANSIENT_MAX: Final = 256


@dataclass(frozen=True, slots=True)
class Backoff:
    """Reconnect delays: ``initial_s``·``factor``ⁿ up to ``max_s``, each drawn uniformly from
    [(1 − ``jitter``)·d, d] so that many robots do not redial in step."""

    initial_s: float = 0.5
    factor: float = 2.0
    max_s: float = 5.0
    jitter: float = 0.5

    def __post_init__(self) -> None:
        if not (0.0 < self.initial_s <= self.max_s and math.isfinite(self.max_s)):
            raise ValueError(f"backoff needs 0 < initial_s ≤ max_s, got {self}")
        if self.factor < 1.0:
            raise ValueError(f"backoff factor must be ≥ 1, got {self.factor}")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError(f"backoff jitter must be in [0, 1], got {self.jitter}")

    def delay_s(self, attempt: int, rng: random.Random) -> float:
        """The wait before dial ``attempt`` (0 = the first retry), s."""
        ceiling = min(self.max_s, self.initial_s * self.factor ** min(attempt, 64))
        return ceiling * (1.0 - self.jitter * rng.random())


def link_url(backend: str) -> str:
    """The robot-link WebSocket URL of a backend given as ``http(s)://host[:port]`` (the link
    path is added), ``ws(s)://…`` (taken as is when it has a path), or a full link URL.

    Raises ValueError naming the problem.
    """
    parts = urllib.parse.urlsplit(backend.strip())
    schemes = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}
    if parts.scheme not in schemes or not parts.netloc:
        raise ValueError(f"--backend must be an http(s):// or ws(s):// URL, got {backend!r}")
    path = parts.path.rstrip("/")
    if not path.endswith("/robot/link"):
        path = path + LINK_PATH
    return urllib.parse.urlunsplit((schemes[parts.scheme], parts.netloc, path, "", ""))


@dataclass(slots=True)
class LinkStats:
    """Counters of the link (read them; the client writes)."""

    connections: int = 0
    frames_sent: int = 0
    frames_received: int = 0
    commands: int = 0
    refused: int = 0
    malformed: int = 0
    resent: int = 0
    given_up: int = 0
    transient_dropped: int = 0
    last_error: str | None = None
    command_times_s: deque[float] = field(default_factory=lambda: deque(maxlen=100))
    """Monotonic times the last commands were handed to the loop."""


def _finite(value: float) -> float:
    # Status is a report for the dashboard, not a record: a non-finite reading (which faults the
    # loop at once, and stays as it was in the telemetry) shows as 0 there.
    return value if math.isfinite(value) else 0.0


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def summary_message(summary: SessionSummary, events: int) -> Summary:
    """The link ``summary`` of a loop's session summary; ``events`` is the number of the
    session's event messages (seq 0 … events − 1)."""
    features = summary.features
    samples = summary.samples
    return Summary(
        session_id=summary.session_id,
        summary=SummaryReport(
            final_state=summary.final_state.value,
            reason=summary.reason[:200],
            duration_s=summary.duration_s,
            wall_s=summary.duration_s,
            active_s=summary.active_s,
            cycles=summary.cycles,
            distance_mm=summary.distance_mm,
            mean_speed_mm_s=summary.mean_speed_mm_s,
            rms_error_mm=summary.rms_error_mm,
            mav_n=None if features is None else features.mav_n,
            rms_n=None if features is None else features.rms_n,
            var_n2=None if features is None else features.var_n2,
            var_mean_removed_n2=None if features is None else features.var_mean_removed_n2,
            zc=None if features is None else features.zc,
            n_samples=samples,
            first_tick=summary.first_tick if samples else None,
            last_tick=summary.last_tick if samples else None,
            telemetry_chunks=summary.telemetry_chunks,
            events=events,
            dropped_samples=summary.dropped_samples,
            approach_s=summary.approach_s,
            approach_from_mm=summary.approach_from_mm,
            approach_to_mm=summary.approach_to_mm,
        ),
    )


def _request_id_of(frame: str | bytes) -> str | None:
    """The request id of a frame that did not validate, if it names one."""
    try:
        data = json.loads(frame)
    except ValueError:
        return None
    value = data.get("request_id") if isinstance(data, dict) else None
    return value if isinstance(value, str) and 0 < len(value) <= 64 else None


class LinkClient:
    """The robot link of one controller (see the module text).

    Args:
        loop: the control loop.
        journal: the started journal (``Journal.recover`` and ``start`` done).
        device: the robot's device configuration (reported in ``hello``).
        url: the backend's robot-link URL (``link_url``).
        token: the robot token.
        software_version: reported in ``hello``.
        view_port: the port of the robot's viser view on 127.0.0.1, if it has one.
        status_hz: status messages per second (1–10).
        backoff: reconnect delays.
        link_hold_s: a session held this long after the link was lost is stopped (None: hold
            until the link returns).
        window: journal entries in flight (sent, not acknowledged) at most.
        pump_s: how often the loop's queues are drained, s.
        seed: seeds the backoff jitter.
        journal_reserve_s: a ``start`` is refused unless the journal's directory is writable
            and has room for this many seconds of journal at the session's period.
    """

    def __init__(
        self,
        loop: LoopHandle,
        journal: Journal,
        device: DeviceConfig,
        *,
        url: str,
        token: str,
        software_version: str,
        view_port: int | None = None,
        status_hz: float = 5.0,
        backoff: Backoff | None = None,
        link_hold_s: float | None = 30.0,
        window: int = DEFAULT_WINDOW,
        pump_s: float = 0.01,
        open_timeout_s: float = 10.0,
        ping_s: float = 5.0,
        seed: int | None = None,
        journal_reserve_s: float = 0.0,
    ) -> None:
        if not 1.0 <= status_hz <= 10.0:
            raise ValueError(f"status_hz must be within 1–10 Hz, got {status_hz}")
        if link_hold_s is not None and not link_hold_s > 0.0:
            raise ValueError(f"link_hold_s must be > 0 s, got {link_hold_s}")
        if window < 1:
            raise ValueError(f"window must be ≥ 1, got {window}")
        if not 0.0 < pump_s <= 0.1:
            raise ValueError(f"pump_s must be within (0, 0.1] s, got {pump_s}")
        if not token.strip():
            raise ValueError("the robot token is empty")
        self.loop = loop
        self.journal = journal
        self.device = device
        self.url = url
        self._token = token.strip()
        self.software_version = software_version
        self.view_port = view_port
        self.status_period_s = 1.0 / status_hz
        self.backoff = backoff if backoff is not None else Backoff()
        self.link_hold_s = link_hold_s
        self.window = window
        self.pump_s = pump_s
        self.open_timeout_s = open_timeout_s
        self.ping_s = ping_s
        self._rng = random.Random(seed)
        self.observers: list[Callable[[LoopEvent], None]] = []
        self.stats = LinkStats()
        self.connected = False
        self.specs: dict[str, SessionSpec] = {}
        """Sessions started through the link (and the GUI), by id."""
        self._connection = 0
        self._position = 0
        self._sent_order: deque[Entry] = deque()
        self._in_flight = 0
        self._last_answer_s = time.monotonic()
        self._replies: deque[str] = deque(maxlen=_TRANSIENT_MAX)
        self._transient: deque[tuple[int, str]] = deque()
        self._wake = asyncio.Event()
        self._lost_at: float | None = time.monotonic()
        self._held_session: str | None = None
        self._estops: deque[tuple[str, int]] = deque(maxlen=32)
        """E-stop requests (id, loop tick when received) not yet confirmed by a status."""
        self._status_wake = asyncio.Event()
        journal.on_durable.append(self._wake.set)
        journal.on_failure.append(self._journal_failed)
        journal.on_unreadable.append(self._journal_unreadable)
        self.journal_reserve_s = journal_reserve_s
        loop.link_lost()

    # --- running ----------------------------------------------------------------------------

    async def run(self) -> None:
        """Pump and stay connected until cancelled."""
        pump = asyncio.create_task(self._pump(), name="helrr-link-pump")
        try:
            await self._connect_forever()
        finally:
            pump.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pump
            self.pump_once()

    async def _pump(self) -> None:
        while True:
            self.pump_once()
            await asyncio.sleep(self.pump_s)

    def pump_once(self) -> None:
        """Drain the loop's queues into the journal (telemetry first: a session's summary
        must follow its last chunk) and act on the events."""
        loop = self.loop
        journal = self.journal
        moved = False
        for chunk in loop.telemetry.record.drain():
            journal.append_telemetry(chunk)
            moved = True
        for event in loop.events.drain():
            self._on_loop_event(event)
            moved = True
        self._check_hold()
        if moved:
            self._wake.set()

    def _on_loop_event(self, event: LoopEvent) -> None:
        for observer in self.observers:
            try:
                observer(event)
            except Exception:
                logger.exception("a link observer failed on %s", type(event).__name__)
        if isinstance(event, RequestRejected):
            self._reply(ErrorMessage(request_id=event.request_id,
                                     reason=f"{event.request}: {event.reason}"[:1000]))  # fmt: skip
            return
        if isinstance(event, PhaseChanged):
            logger.debug("session %s: phase %s", event.session_id, event.phase.name.lower())
            return
        if isinstance(event, SessionSummary):
            events = self.journal.next_event_seq(event.session_id)
            self.journal.append_summary(summary_message(event, events))
            return
        sid = event.session_id
        if sid is None:
            # Outside a session the backend stores nothing; a state change still tells it
            # (and a waiting reset) where the robot stands, and a safety event why it latched
            # (the dashboard shows the cause with its Reset).
            if isinstance(event, StateChanged | SafetyEvent):
                self._send_transient(encode(self._event_message(event, None, 0)))
            return
        self.journal.append_event(self._event_message(event, sid, self.journal.next_event_seq(sid)))

    @staticmethod
    def _event_message(
        event: StateChanged | ParamsChanged | SafetyEvent | SegmentStarted | DirectionChanged,
        session_id: str | None,
        seq: int,
    ) -> Event:
        if isinstance(event, StateChanged):
            return Event(
                session_id=session_id, seq=seq, tick=event.tick, time_s=event.time_s,
                kind="state", state=event.to_state.value, previous_state=event.from_state.value,
                by=event.by,
            )  # fmt: skip
        if isinstance(event, SegmentStarted):
            return Event(
                session_id=session_id, seq=seq, tick=event.tick, time_s=event.time_s,
                kind="segment",
                segment=SegmentReport(index=event.index, training=event.training,
                                      direction=event.direction, label=event.label),
            )  # fmt: skip
        if isinstance(event, DirectionChanged):
            return Event(
                session_id=session_id, seq=seq, tick=event.tick, time_s=event.time_s,
                kind="direction", by=event.by,
                direction=DirectionReport(direction=event.direction, cause=event.cause,
                                          request_id=event.request_id),
            )  # fmt: skip
        if isinstance(event, ParamsChanged):
            return Event(
                session_id=session_id, seq=seq, tick=event.tick, time_s=event.time_s,
                kind="parameter_change",
                parameter_change=ParameterChange(
                    before=event.before, after=event.after, source=event.source,
                    changed_by=event.by, request_id=event.request_id,
                ),
            )  # fmt: skip
        return Event(
            session_id=session_id, seq=seq, tick=event.tick, time_s=event.time_s, kind="safety",
            safety=SafetyEventReport(
                kind=event.kind[:64], value=_finite_or_none(event.value),
                threshold=_finite_or_none(event.threshold), message=event.message[:500],
            ),
        )  # fmt: skip

    def _send_transient(self, frame: str) -> None:
        if not self.connected:
            return  # the next hello reports the state
        if len(self._transient) >= _TRANSIENT_MAX:
            self._transient.popleft()
            self.stats.transient_dropped += 1
        self._transient.append((self.journal.next_index, frame))

    def _reply(self, message: ErrorMessage) -> None:
        self.stats.refused += 1
        logger.info("refused %s: %s", message.request_id or "a frame", message.reason)
        if self.connected:
            self._replies.append(encode(message))
            self._wake.set()

    def _check_hold(self) -> None:
        if self.connected or self._lost_at is None or self.link_hold_s is None:
            return
        session = self.loop.session_id
        if session is None or session == self._held_session:
            return
        if time.monotonic() - self._lost_at < self.link_hold_s:
            return
        self._held_session = session
        if self.loop.state in (State.RUNNING, State.PAUSED):
            logger.warning("backend link lost for %.0f s: stopping session %s",
                           self.link_hold_s, session)  # fmt: skip
            with contextlib.suppress(ValueError):
                self.loop.stop()

    # --- the connection -----------------------------------------------------------------------

    async def _connect_forever(self) -> None:
        attempt = 0
        while True:
            opened_at: float | None = None
            try:
                async with connect(
                    self.url,
                    additional_headers={"Authorization": f"Bearer {self._token}"},
                    user_agent_header=f"helrr-controller/{self.software_version}",
                    compression=None,  # deflate would cost the loop's thread CPU per frame
                    max_size=MAX_MESSAGE_BYTES + 4096,
                    open_timeout=self.open_timeout_s,
                    ping_interval=self.ping_s,
                    ping_timeout=self.ping_s,
                    close_timeout=2.0,
                ) as ws:
                    opened_at = time.monotonic()
                    await self._serve(ws)
            except ConnectionClosed as exc:
                self._note_error(self._closed_reason(exc))
            except InvalidURI as exc:
                raise ValueError(f"backend URL {self.url!r}: {exc}") from exc
            except (OSError, TimeoutError, InvalidHandshake) as exc:
                self._note_error(f"cannot reach {self.url}: {exc}")
            except Exception as exc:
                # A bug must cost one connection, never the link for good.
                logger.exception("robot link failed")
                self._note_error(f"link failure: {exc!r}")
            finally:
                self._disconnected()
            if opened_at is not None and time.monotonic() - opened_at >= self.backoff.max_s:
                attempt = 0
            delay = self.backoff.delay_s(attempt, self._rng)
            attempt += 1
            await asyncio.sleep(delay)

    @staticmethod
    def _closed_reason(exc: ConnectionClosed) -> str:
        close = exc.rcvd
        if close is None:
            return "the link closed without a close frame"
        return f"the backend closed the link ({close.code}: {close.reason or 'no reason'})"

    def _note_error(self, text: str) -> None:
        if text != self.stats.last_error:
            logger.warning("robot link: %s", text)
        self.stats.last_error = text

    def _disconnected(self) -> None:
        if self.connected:
            logger.warning("robot link to %s lost", self.url)
            self._lost_at = time.monotonic()
        self.connected = False
        self._replies.clear()
        self._transient.clear()
        self._sent_order.clear()
        self.loop.link_lost()

    def hello(self) -> Hello:
        """The ``hello`` this controller sends now."""
        data = self.device.to_dict()
        geometry = data["geometry"]
        limits = data["limits"]
        assert isinstance(geometry, dict) and isinstance(limits, dict)
        return Hello(
            protocol_version=PROTOCOL_VERSION,
            software_version=self.software_version,
            device=DeviceReport(
                name=self.device.name, version=self.device.version, driver=self.device.driver,
                geometry=geometry, limits=limits, seat=data.get("seat"),
            ),
            state=self.loop.state.value,
            session_id=self.loop.session_id,
            unfinished_sessions=self.journal.unfinished_sessions()[:1000],
            view_port=self.view_port,
        )  # fmt: skip

    async def _serve(self, ws: ClientConnection) -> None:
        self._connection += 1
        connection = self._connection
        self._position = 0
        self._sent_order.clear()
        self._in_flight = 0
        self._last_answer_s = time.monotonic()
        self.journal.rewind()
        await ws.send(encode(self.hello()))
        self.stats.connections += 1
        self.stats.frames_sent += 1
        self.connected = True
        self._lost_at = None
        self._held_session = None
        self.loop.link_restored()
        logger.info("robot link to %s up (connection %d)", self.url, connection)
        tasks = [
            asyncio.create_task(self._reader(ws), name="helrr-link-reader"),
            asyncio.create_task(self._sender(ws, connection), name="helrr-link-sender"),
            asyncio.create_task(self._status(ws), name="helrr-link-status"),
        ]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            results = await asyncio.gather(*tasks, return_exceptions=True)
        for result in results:
            if isinstance(result, Exception):
                raise result
        # The reader ended: the backend closed the socket cleanly.
        self._note_error(
            f"the backend closed the link ({ws.close_code}: {ws.close_reason or 'no reason'})"
        )

    async def _reader(self, ws: ClientConnection) -> None:
        async for frame in ws:
            self.stats.frames_received += 1
            self.handle_frame(frame)

    async def _status(self, ws: ClientConnection) -> None:
        while True:
            self._status_wake.clear()
            await ws.send(encode(self.status_message()))
            self.stats.frames_sent += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._status_wake.wait(), self.status_period_s)

    def status_message(self) -> Status:
        """The loop's figures as a ``status`` message."""
        status = self.loop.status()
        pedal = status.pedal_mm
        executed = [rid for rid, tick in self._estops if self.loop.tick > tick]
        if executed:
            self._estops = deque((rid, t) for rid, t in self._estops if rid not in executed)
        return Status(
            executed=executed[-32:],
            state=status.state.value,
            phase=None if status.phase is None else status.phase.name.lower(),
            session_id=status.session_id,
            tick=status.tick,
            time_s=status.time_s,
            pedal_mm=(_finite(pedal[0]), _finite(pedal[1]), _finite(pedal[2])),
            error_mm=_finite(status.error_mm),
            speed_mm_s=_finite(status.speed_mm_s),
            mcf_n=_finite(status.mcf_n),
            cycles=status.cycles,
            overruns=status.overruns,
            dropped_samples=status.dropped_samples,
        )

    async def _sender(self, ws: ClientConnection, connection: int) -> None:
        while True:
            self._wake.clear()
            wait_s = await self._send_ready(ws, connection)
            if wait_s == 0.0:
                continue
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), wait_s)

    async def _send_ready(self, ws: ClientConnection, connection: int) -> float | None:
        """Send what may go now; returns 0 if something was sent, else how long to wait for
        news at most (None: until woken)."""
        journal = self.journal
        sent = False
        while self._replies:
            await ws.send(self._replies.popleft())
            self.stats.frames_sent += 1
            sent = True
        while True:
            while self._transient and self._transient[0][0] <= journal.first_unsent_index():
                await ws.send(self._transient.popleft()[1])
                self.stats.frames_sent += 1
                sent = True
            if self._in_flight >= self.window:
                silent_s = time.monotonic() - self._last_answer_s
                if silent_s < WINDOW_STALL_S:
                    return 0.0 if sent else WINDOW_STALL_S - silent_s
                logger.warning("robot link: %d frames unanswered for %.0f s; sending on",
                               self._in_flight, silent_s)  # fmt: skip
                self._in_flight = 0
            entry = journal.next_unsent()
            if entry is None or entry.index > journal.sendable_index:
                return 0.0 if sent else None
            if entry.payload is None:
                durable = journal.sendable_index
                ahead = [e for e in journal.upcoming(_LOAD_AHEAD) if e.index <= durable]
                await journal.load(ahead)
                continue
            frame = self._frame(entry)
            if entry.sent_on:
                self.stats.resent += 1
            await ws.send(frame)
            self.stats.frames_sent += 1
            journal.mark_sent(entry, connection, self._position)
            journal.unload(entry)
            self._position += 1
            self._in_flight += 1
            self._sent_order.append(entry)
            sent = True
            # A send that fits the socket buffer does not yield; let the loop's tick in.
            await asyncio.sleep(0)

    @staticmethod
    def _frame(entry: Entry) -> str:
        payload = entry.payload
        if isinstance(payload, TelemetryChunk):
            return encode(Telemetry.from_chunk(payload))
        assert payload is not None
        return encode(payload)

    # --- frames from the backend -------------------------------------------------------------

    def handle_frame(self, frame: str | bytes) -> None:
        """Act on one frame from the backend; never raises (a refusal is an ``error`` reply)."""
        try:
            message = parse_backend_message(frame)
        except LinkProtocolError as exc:
            self.stats.malformed += 1
            self._reply(ErrorMessage(request_id=_request_id_of(frame),
                                     reason=f"malformed message: {exc}"[:1000]))  # fmt: skip
            return
        if isinstance(message, Ack | ErrorMessage):
            self._in_flight = max(0, self._in_flight - 1)
            self._last_answer_s = time.monotonic()
            self._wake.set()
            if isinstance(message, Ack):
                self._on_ack(message)
            else:
                logger.warning("the backend reports: %s", message.reason)
            return
        self.stats.commands += 1
        try:
            self._command(message)
        except ValueError as exc:  # SessionLimitError, TransitionError, a session mismatch
            self._reply(ErrorMessage(request_id=message.request_id,
                                     reason=f"{message.type}: {exc}"[:1000]))  # fmt: skip
        except Exception as exc:
            logger.exception("command %s failed", message.type)
            self._reply(
                ErrorMessage(
                    request_id=message.request_id,
                    reason=f"{message.type}: internal error ({exc})"[:1000],
                )
            )
        else:
            self.stats.command_times_s.append(time.monotonic())

    def _command(self, message: BackendMessage) -> None:
        loop = self.loop
        if isinstance(message, EStop):
            loop.estop(request_id=message.request_id, by=message.by)
            if message.request_id is not None:
                # Confirmed by the next status once a tick has carried it out (see Status).
                self._estops.append((message.request_id, loop.tick))
                asyncio.get_running_loop().call_later(3 * loop.period_s, self._status_wake.set)
        elif isinstance(message, Start):
            if loop.state is State.IDLE:
                raise ValueError("the robot is not ready yet (idle); try again in a moment")
            refusal = self.storage_refusal(message.spec.period_s)
            if refusal is not None:
                logger.error("session %s refused: %s", message.spec.session_id, refusal)
                raise ValueError(refusal)
            loop.start(message.spec, request_id=message.request_id)
            self.specs[message.spec.session_id] = message.spec
        elif isinstance(message, SetParams):
            self._require_session(message.session_id)
            loop.set_params(message.params, by=message.changed_by, source=message.source,
                            request_id=message.request_id)  # fmt: skip
        elif isinstance(message, Pause):
            self._require_session(message.session_id)
            loop.pause(request_id=message.request_id, by=message.by)
        elif isinstance(message, Resume):
            self._require_session(message.session_id)
            loop.resume(request_id=message.request_id, by=message.by)
        elif isinstance(message, Stop):
            self._require_session(message.session_id)
            loop.stop(request_id=message.request_id, by=message.by)
        elif isinstance(message, Reverse):
            self._require_session(message.session_id)
            loop.reverse(request_id=message.request_id, by=message.by)
        elif isinstance(message, Reset):
            loop.reset(by=message.by, request_id=message.request_id)
        else:  # Ack and Error are handled before; the union has nothing else
            raise ValueError(f"unexpected message {message.type}")

    def storage_refusal(self, period_s: float) -> str | None:
        """Why a session must not start for want of a journal (one line), or None."""
        failure = self.journal.failure
        if failure is not None:
            return (f"the journal cannot be written ({failure.message}); free or repair "
                    f"{self.journal.directory} and restart the controller")  # fmt: skip
        need = reserve_bytes(self.journal_reserve_s, period_s)
        return check_room(self.journal.directory, need, self.journal_reserve_s)

    def _journal_failed(self, failure: JournalFailure) -> None:
        """The journal stopped writing: the loop stops the session under control and holds;
        what is not on disk goes to the backend from memory."""
        self.loop.report(Kind.JOURNAL_FAILED, self.journal.describe_failure(),
                         value=float(failure.errno or 0))  # fmt: skip
        self._wake.set()

    def _journal_unreadable(self, entries: list[Entry]) -> None:
        """Journaled items that cannot be read back to be resent: lost, and said so."""
        chunks = sorted(e.seq for e in entries if e.stream == "telemetry")
        what = (f"{len(chunks)} telemetry chunk(s) (seq {chunks[0]}–{chunks[-1]})" if chunks
                else f"{len(entries)} item(s)")  # fmt: skip
        sessions = ", ".join(sorted({e.session_id for e in entries}))
        self.loop.report(Kind.JOURNAL_FAILED, f"journal read-back failed: LOST: {what} of "
                         f"session {sessions}, journaled but unreadable from the disk")  # fmt: skip

    def _require_session(self, session_id: str | None) -> None:
        current = self.loop.session_id or self.loop.pending_session_id
        if session_id is not None and current is not None and session_id != current:
            raise ValueError(f"session {session_id} is not the one this robot runs ({current})")
        if session_id is not None and current is None:
            raise ValueError(f"session {session_id} is not running on this robot")

    def _on_ack(self, ack: Ack) -> None:
        acked = self.journal.ack(ack.session_id, ack.stream, ack.seq)
        mine = [e.sent_pos for e in acked if e.sent_on == self._connection]
        if not mine:
            return
        top = max(mine)
        order = self._sent_order
        while order and order[0].sent_pos <= top:
            entry = order.popleft()
            if entry.acked:
                continue
            # The backend answered a later frame of this connection: this one was processed
            # but not acknowledged (e.g. a chunk after a gap, as acks are cumulative).
            entry.passed += 1
            if entry.passed >= MAX_PASSED:
                self.stats.given_up += 1
                logger.warning("session %s: %s %s was never acknowledged on %d connections; "
                               "given up", entry.session_id, entry.stream, entry.seq,
                               entry.passed)  # fmt: skip
                self.journal.settle(entry)

    # --- for the runner ---------------------------------------------------------------------

    async def settle(self, timeout_s: float) -> bool:
        """Wait (pumping) until the loop has no session and the journal nothing unsent or
        unacknowledged while connected; returns whether it got there within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.pump_once()
            idle = self.loop.session_id is None and self.loop.pending_session_id is None
            if idle and (not self.connected or not self.journal.sessions):
                await self.journal.flush()
                return True
            await asyncio.sleep(self.pump_s)
        return False
