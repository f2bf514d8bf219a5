"""Test support for the robot link: real link messages and a fake controller on a TestClient
WebSocket that answers commands the way ``helrr controller`` does (state events and status)."""

from __future__ import annotations

import base64
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Literal

from fastapi.testclient import TestClient
from pydantic import BaseModel

from controller.device import load_default_device
from controller.fpvc import DEFAULT_PARAMS, FPVCParams
from controller.link.messages import (
    PROTOCOL_VERSION,
    BackendMessage,
    DeviceReport,
    DirectionReport,
    Error,
    Event,
    Hello,
    ParameterChange,
    Reverse,
    SafetyEventReport,
    SegmentReport,
    SetParams,
    Start,
    Status,
    Summary,
    SummaryReport,
    Telemetry,
    encode,
    parse_backend_message,
)
from tests.backend.telemetry_data import make_chunk

LINK_URL = "/api/v1/robot/link"


def device_report() -> DeviceReport:
    """The shipped simulator device file as a controller reports it in ``hello``."""
    data = load_default_device().to_dict()
    return DeviceReport(
        name=str(data["name"]),
        version=str(data["version"]),
        driver="sim",
        geometry=dict(data["geometry"]),  # type: ignore[call-overload]
        limits=dict(data["limits"]),  # type: ignore[call-overload]
        seat=dict(data["seat"]),  # type: ignore[call-overload]
    )


def hello(**overrides: Any) -> Hello:
    values: dict[str, Any] = {
        "protocol_version": PROTOCOL_VERSION,
        "software_version": "0.1.0-test",
        "device": device_report(),
        "state": "ready",
    }
    values.update(overrides)
    return Hello(**values)


def telemetry(
    session_id: int | str, seq: int, first_tick: int, n_samples: int = 50, *, seed: int = 0
) -> Telemetry:
    """A telemetry message of ``n_samples`` consecutive ticks from ``first_tick``."""
    chunk = make_chunk(seq, first_tick, n_samples, seed=seed)
    return Telemetry(
        session_id=str(session_id),
        seq=seq,
        first_tick=first_tick,
        n_samples=n_samples,
        columns={
            name: base64.b64encode(data).decode("ascii") for name, data in chunk.columns.items()
        },
    )


def direction_event(
    session_id: int | str | None,
    seq: int,
    tick: int,
    direction: Literal["ccw", "cw"],
    *,
    cause: Literal["therapist", "spasm"] = "therapist",
    by: str | None = None,
    request_id: str | None = None,
) -> Event:
    return Event(
        session_id=None if session_id is None else str(session_id), seq=seq, tick=tick,
        time_s=tick * 0.002, kind="direction", by=by,
        direction=DirectionReport(direction=direction, cause=cause, request_id=request_id),
    )  # fmt: skip


def segment_event(
    session_id: int | str, seq: int, tick: int, index: int, training: str, *, label: str = ""
) -> Event:
    return Event(
        session_id=str(session_id), seq=seq, tick=tick, time_s=tick * 0.002, kind="segment",
        segment=SegmentReport(index=index, training=training, direction="ccw",  # type: ignore[arg-type]
                              label=label),
    )  # fmt: skip


def state_event(
    session_id: int | str | None,
    seq: int,
    tick: int,
    state: str,
    previous: str,
    *,
    by: str | None = None,
) -> Event:
    return Event(
        session_id=None if session_id is None else str(session_id),
        seq=seq,
        tick=tick,
        time_s=tick * 0.002,
        kind="state",
        state=state,
        previous_state=previous,
        by=by,
    )


def safety_event(session_id: int | str, seq: int, tick: int, kind: str = "spasm") -> Event:
    return Event(
        session_id=str(session_id),
        seq=seq,
        tick=tick,
        time_s=tick * 0.002,
        kind="safety",
        safety=SafetyEventReport(kind=kind, value=130.0, threshold=120.0, message="test spasm"),
    )


def parameter_event(
    session_id: int | str,
    seq: int,
    tick: int,
    after: FPVCParams,
    *,
    source: Literal["web", "viser", "api", "controller"] = "web",
    changed_by: str | None = None,
    request_id: str | None = None,
    before: FPVCParams = DEFAULT_PARAMS,
) -> Event:
    return Event(
        session_id=str(session_id),
        seq=seq,
        tick=tick,
        time_s=tick * 0.002,
        kind="parameter_change",
        parameter_change=ParameterChange(
            before=before, after=after, source=source, changed_by=changed_by,
            request_id=request_id,
        ),
    )  # fmt: skip


def summary(
    session_id: int | str,
    *,
    first_tick: int,
    last_tick: int,
    n_samples: int,
    chunks: int,
    events: int = 0,
    final_state: str = "stopped",
) -> Summary:
    return Summary(
        session_id=str(session_id),
        summary=SummaryReport(
            final_state=final_state, reason="test", duration_s=n_samples * 0.002, cycles=1,
            distance_mm=600.0, mean_speed_mm_s=80.0, rms_error_mm=1.5, mav_n=20.0, rms_n=25.0,
            var_n2=600.0, var_mean_removed_n2=300.0, zc=2, n_samples=n_samples,
            first_tick=first_tick, last_tick=last_tick, telemetry_chunks=chunks, events=events,
            dropped_samples=0,
        ),
    )  # fmt: skip


def status(state: str, session_id: int | str | None = None, tick: int = 0) -> Status:
    return Status(
        state=state, phase=None, session_id=None if session_id is None else str(session_id),
        tick=tick, time_s=tick * 0.002, pedal_mm=(0.0, -670.0, 570.0), error_mm=0.5,
        speed_mm_s=80.0, mcf_n=12.0, cycles=0, overruns=0, dropped_samples=0,
    )  # fmt: skip


Behaviour = Literal["obey", "refuse", "silent"]


class FakeController:
    """A controller on a TestClient WebSocket: sends link messages, reads backend messages.

    ``serve()`` answers commands in a background thread like the real controller does: a state
    event for the new state (and a status), an applied parameter change for ``set_params`` —
    or, with ``behaviour="refuse"``, an ``error`` naming the request; ``"silent"`` answers
    nothing. Everything received is kept in ``received``.
    """

    def __init__(self, websocket: Any) -> None:
        self.ws = websocket
        self.received: list[BackendMessage] = []
        self.behaviour: Behaviour = "obey"
        self.state = "ready"
        self.session_id: str | None = None
        self.event_seq = 0
        self.tick = 0
        self.params = DEFAULT_PARAMS
        self.direction: Literal["ccw", "cw"] = "ccw"
        self._thread: threading.Thread | None = None
        self.on_command: Callable[[BackendMessage], None] | None = None

    def send(self, message: BaseModel) -> None:
        self.ws.send_text(encode(message))

    def receive(self) -> BackendMessage:
        message = parse_backend_message(self.ws.receive_text())
        self.received.append(message)
        return message

    def sync(self) -> None:
        """Wait until the backend has handled everything sent so far: frames are handled in
        order, and an empty object is answered with an error."""
        self.ws.send_text("{}")
        while True:
            message = self.receive()
            if isinstance(message, Error) and "malformed" in message.reason:
                self.received.remove(message)
                return

    def serve(self) -> None:
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                message = self.receive()
            except Exception:  # the socket closed: the test is over
                return
            if message.type in ("ack", "error"):
                continue
            if self.on_command is not None:
                self.on_command(message)
            if self.behaviour == "silent":
                continue
            request_id = getattr(message, "request_id", None)
            if self.behaviour == "refuse":
                self.send(Error(request_id=request_id, reason=f"{message.type} refused by test"))
                continue
            self._obey(message)

    def _event(self, event: Event) -> None:
        self.send(event)
        self.event_seq += 1

    def _obey(self, message: BackendMessage) -> None:
        self.tick += 100
        if isinstance(message, Reverse):
            self.direction = "cw" if self.direction == "ccw" else "ccw"
            self._event(direction_event(message.session_id, self.event_seq, self.tick,
                                        self.direction, by=message.by,
                                        request_id=message.request_id))  # fmt: skip
            return
        if isinstance(message, SetParams):
            before, self.params = self.params, message.params
            self._event(parameter_event(
                message.session_id, self.event_seq, self.tick, message.params, before=before,
                source=message.source, changed_by=message.changed_by,
                request_id=message.request_id,
            ))  # fmt: skip
            return
        targets = {"start": "running", "pause": "paused", "resume": "running", "stop": "stopped",
                   "estop": "estop", "reset": "idle"}  # fmt: skip
        target = targets[message.type]
        if isinstance(message, Start):
            self.session_id = message.spec.session_id
            self.event_seq = 0
        previous, self.state = self.state, target
        session = self.session_id if target != "idle" else None
        self._event(state_event(session, self.event_seq, self.tick, target, previous))
        self.send(status(target, session, self.tick))


@contextmanager
def linked_robot(
    client: TestClient, token: str, *, serve: bool = False, **hello_overrides: Any
) -> Iterator[FakeController]:
    """A fake controller connected with ``token`` that has sent its hello (and, with
    ``serve``, answers commands in a background thread)."""
    with client.websocket_connect(
        LINK_URL, headers={"Authorization": f"Bearer {token}"}
    ) as websocket:
        controller = FakeController(websocket)
        controller.send(hello(**hello_overrides))
        controller.state = str(hello_overrides.get("state", "ready"))
        controller.send(status(controller.state))
        controller.sync()
        if serve:
            controller.serve()
        yield controller
