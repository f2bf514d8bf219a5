"""The companion's side of the two processes: the loop process it starts, and ``RemoteLoop``,
the control loop as seen from across the rings.

``RemoteLoop`` has the ``ControlLoop`` methods and properties the link client, the view feed and
the runner use (``controller.link.client.LoopHandle``), so they run unchanged in the companion:

- a command (``start``, ``pause``, ``set_params``, …) is checked here as far as the device file
  allows (a session beyond the hard caps is refused at once, naming the field, as before) and
  queued on the bounded command ring; the loop takes it between two ticks, its own method
  validates it against the loop's state of that moment and it is applied at the next tick:
  ``CommandAck`` comes back with that tick. A refusal at the loop (``CommandRefused``) or at
  the tick (``RequestRejected``) arrives as a ``RequestRejected`` event, which the link answers
  with an ``error`` for its request id, as for a refusal in one process. A full command ring
  refuses the command at once (``ValueError``);
- an e-stop is a counter in shared memory, never queued behind anything; ``tick`` holds still
  until the loop reports it carried out, so the link's ``executed`` list stays truthful;
- ``poll()`` (every few milliseconds) moves the rings into the same bounded queues a
  ``ControlLoop`` has (``telemetry.record``, ``events``) and keeps the newest status. It reads
  the events ring's counter first, then all the telemetry, then the events up to that counter:
  an event never overtakes a chunk the loop published before it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import multiprocessing
import os
import signal
import time
from collections import deque
from multiprocessing.process import BaseProcess
from typing import Final

from controller.channels import (
    COMPANION_BEAT,
    ESTOP_REQUESTS,
    ESTOPS_DONE,
    LOOP_BEAT,
    CommandAck,
    CommandKind,
    CommandRefused,
    LoopChannels,
    LoopCommand,
    LoopReport,
    RingCounts,
    decode,
    encode,
)
from controller.device import DeviceConfig
from controller.fpvc import FPVCParams
from controller.loop import DEFAULT_EVENTS_MAXLEN
from controller.loop_events import LoopEvent, LoopStatus, RequestRejected, Source, StateChanged
from controller.loop_process import LoopProcessConfig, run_loop_process
from controller.safety import Action, Kind, SafetyEvent
from controller.session import SessionLimitError, SessionSpec
from controller.states import SESSION_STATES, State, TransitionError, Trigger
from controller.telemetry import BoundedQueue, TelemetryChunk

logger = logging.getLogger(__name__)

_ACKS_KEPT: Final = 256


class RemoteTelemetry:
    """The loop's telemetry as the companion sees it: the record queue and the last sample."""

    def __init__(self, record_chunks: int = 3000) -> None:
        self.record: BoundedQueue[TelemetryChunk] = BoundedQueue(record_chunks)
        self.sample: dict[str, float | int] | None = None
        self.dropped_samples = 0

    def last_sample(self) -> dict[str, float | int] | None:
        """The newest sample the loop reported (None between sessions)."""
        return self.sample


class RemoteLoop:
    """The control loop in the loop process, driven from the companion (module text)."""

    def __init__(self, channels: LoopChannels, device: DeviceConfig, period_s: float) -> None:
        self.channels = channels
        self.device = device
        self._period_s = period_s
        self._counters = channels.counters.words
        self.events: BoundedQueue[LoopEvent] = BoundedQueue(DEFAULT_EVENTS_MAXLEN)
        self.telemetry = RemoteTelemetry()
        self.acks: deque[CommandAck] = deque(maxlen=_ACKS_KEPT)
        """The newest acknowledgements (request id, kind, the loop tick that applied it)."""
        self.report_received: LoopReport | None = None
        self.rings_reported = RingCounts()
        self.loop_ended: str | None = None
        """Why the loop process is gone (None while it runs)."""
        self._estops_sent = int(self._counters[ESTOP_REQUESTS])
        self._tick_at_estop = 0
        self._estop_by: str | None = None
        # Who asked for the e-stop not yet carried out (a counter carries no name), and who
        # asked for the one the loop has just carried out (named on its state change).
        self._estop_named: str | None = None
        self._starts: dict[str | None, str] = {}
        self._link_ok = True

    # --- what the loop reported -------------------------------------------------------------

    def poll(self) -> bool:
        """Move what the loop published into the queues; True if anything came."""
        channels = self.channels
        moved = False
        events_mark = channels.events.head_now()
        for data in channels.telemetry.drain():
            chunk = decode(data)
            if isinstance(chunk, TelemetryChunk):
                self.telemetry.record.put(chunk)
                moved = True
        for data in channels.events.drain_until(events_mark):
            self._on_event(decode(data))
            moved = True
        reports = channels.status.drain()
        if reports:
            report = decode(reports[-1])
            if isinstance(report, LoopReport):
                if report.rings != self.rings_reported:
                    # Counted by the loop, said here: a full ring delays, the queues behind it
                    # keep everything until their own bound (the summary's dropped samples).
                    logger.warning("rings found full by the loop so far: telemetry %d, events "
                                   "%d, status %d", report.rings.telemetry_full,
                                   report.rings.events_full, report.rings.status_full)  # fmt: skip
                    self.rings_reported = report.rings
                self.report_received = report
                self._period_s = report.period_s
                self.telemetry.sample = report.last_sample
                self.telemetry.dropped_samples = report.status.dropped_samples
        return moved

    def _on_event(self, message: object) -> None:
        if isinstance(message, CommandAck):
            self.acks.append(message)
            self._starts.pop(message.request_id, None)
        elif isinstance(message, CommandRefused):
            self._starts.pop(message.request_id, None)
            status = self.status()
            self.events.put(
                RequestRejected(
                    status.tick,
                    status.time_s,
                    status.session_id,
                    message.kind,
                    message.reason,
                    message.request_id,
                )
            )
        elif isinstance(message, SafetyEvent) and message.kind == Kind.ESTOP_REQUEST:
            # The request's safety event comes first on the ring, then the tick's state change.
            self._estop_named, self._estop_by = self._estop_by, None
            self.events.put(message)
        elif isinstance(message, StateChanged):
            if message.trigger is Trigger.ESTOP and message.by is None:
                message = dataclasses.replace(message, by=self._estop_named)
            self._estop_named = None
            self.events.put(message)
        elif isinstance(message, LoopEvent):
            self.events.put(message)
        else:
            logger.error("unexpected message on the events ring: %s", type(message).__name__)

    def status(self) -> LoopStatus:
        """The newest status the loop reported (idle and empty before the first)."""
        report = self.report_received
        if report is not None:
            return report.status
        return LoopStatus(
            state=State.IDLE, phase=None, session_id=None, tick=0, time_s=0.0,
            pedal_mm=(0.0, 0.0, 0.0), error_mm=0.0, speed_mm_s=0.0, mcf_n=0.0,
            mcf_filtered_n=0.0, cycles=0, overruns=0, missed_deadline_streak=0,
            dropped_samples=0, link_ok=self._link_ok, pause_cause=None, params=None,
        )  # fmt: skip

    @property
    def state(self) -> State:
        return self.status().state

    @property
    def session_id(self) -> str | None:
        return self.status().session_id

    @property
    def pending_session_id(self) -> str | None:
        for session_id in self._starts.values():
            return session_id
        report = self.report_received
        return None if report is None else report.pending_session_id

    @property
    def period_s(self) -> float:
        return self._period_s

    @property
    def tick(self) -> int:
        """The loop tick about to run; held while an e-stop is not yet carried out."""
        if self._counters[ESTOPS_DONE] < self._estops_sent:
            return self._tick_at_estop
        return int(self._counters[LOOP_BEAT])

    @property
    def link_ok(self) -> bool:
        return self._link_ok

    def mark_ended(self, reason: str) -> None:
        """The loop process is gone: commands are refused and the status says fault."""
        self.loop_ended = reason
        self._starts.clear()
        report = self.report_received
        status = dataclasses.replace(self.status(), state=State.FAULT, session_id=None,
                                     phase=None)  # fmt: skip
        if report is None:
            report = LoopReport(status, 0, self._period_s, None, None, RingCounts(), 0)
        self.report_received = dataclasses.replace(
            report, status=status, pending_session_id=None, last_sample=None
        )
        self.events.put(
            SafetyEvent(
                kind=Kind.LOOP_STALL,
                value=1.0,
                threshold=0.0,
                tick=status.tick,
                time_s=status.time_s,
                message=reason,
                action=Action.FAULT,
            )
        )

    # --- commands ---------------------------------------------------------------------------

    def _send(self, command: LoopCommand) -> None:
        if self.loop_ended is not None:
            raise TransitionError(f"the control loop process has ended ({self.loop_ended})")
        ring = self.channels.commands
        if not ring.push(encode(command)):
            raise TransitionError(f"the loop's command queue is full ({ring.capacity} bytes); "
                                  "try again in a moment")  # fmt: skip

    def start(self, spec: SessionSpec, *, request_id: str | None = None) -> None:
        """Queue a session start (refused at once beyond the device's hard caps)."""
        spec.validate_for(self.device)
        if self._starts:
            raise TransitionError("a session start is already pending")
        self._send(LoopCommand("start", request_id, spec=spec))
        self._starts[request_id] = spec.session_id

    def start_when_ready(self, spec: SessionSpec) -> None:
        spec.validate_for(self.device)
        self._send(LoopCommand("start_when_ready", spec=spec))

    def pause(self, *, request_id: str | None = None, by: str | None = None) -> None:
        self._send(LoopCommand("pause", request_id, by=by))

    def resume(self, *, request_id: str | None = None, by: str | None = None) -> None:
        if not self._link_ok:
            raise TransitionError("cannot resume while the backend link is lost")
        self._send(LoopCommand("resume", request_id, by=by))

    def stop(self, *, request_id: str | None = None, by: str | None = None) -> None:
        self._send(LoopCommand("stop", request_id, by=by))

    def reverse(self, *, request_id: str | None = None, by: str | None = None) -> None:
        """Queue a reversal; the loop refuses one it cannot make (CPM, not running, the
        approach) with an ``error`` for ``request_id``, as in one process."""
        self._send(LoopCommand("reverse", request_id, by=by))

    def reset(self, *, by: str = "controller", request_id: str | None = None) -> None:
        self._send(LoopCommand("reset", request_id, by=by))

    def estop(self, *, request_id: str | None = None, by: str | None = None) -> None:
        """Emergency stop: a shared counter the loop reads before every tick (a counter
        carries no name: the requester is kept here and named on the e-stop's state change)."""
        self._estop_by = by
        if self._counters[ESTOPS_DONE] >= self._estops_sent:
            self._tick_at_estop = int(self._counters[LOOP_BEAT])
        self._estops_sent += 1
        self._counters[ESTOP_REQUESTS] = self._estops_sent
        logger.warning("emergency stop requested%s", f" ({request_id})" if request_id else "")

    def set_params(
        self,
        params: FPVCParams,
        *,
        by: str | None = None,
        source: Source = "controller",
        request_id: str | None = None,
    ) -> None:
        """Queue a parameter change (refused at once beyond the pedal speed cap)."""
        cap = self.device.limits.max_pedal_speed_mm_s
        if params.v_max_mm_s > cap:
            raise SessionLimitError(
                "params.v_max_mm_s",
                f"{params.v_max_mm_s:g} exceeds the device's hard cap max_pedal_speed_mm_s = "
                f"{cap:g}",
            )
        if self.session_id is None and self.pending_session_id is None:
            raise TransitionError("set_params needs a running or paused session")
        if self.session_id is not None and self.state not in SESSION_STATES:
            raise TransitionError("set_params needs a running or paused session")
        self._send(LoopCommand("set_params", request_id, params=params, source=source, by=by))

    def report(self, kind: Kind, message: str, *, value: float = 1.0,
               threshold: float = 0.0) -> None:  # fmt: skip
        self._send(LoopCommand("report", report_kind=kind, message=message, value=value,
                               threshold=threshold))  # fmt: skip

    def link_lost(self) -> None:
        self._link_ok = False
        self._send_quietly(LoopCommand("link_lost"))

    def link_restored(self) -> None:
        self._link_ok = True
        self._send_quietly(LoopCommand("link_restored"))

    def request_exit(self) -> None:
        self._send_quietly(LoopCommand("exit"))

    def set_patient_strength(self, strength_n: float) -> None:
        self._send(LoopCommand("patient_strength", value=strength_n))

    def set_manual_force(self, force_n: float) -> None:
        self._send(LoopCommand("manual_force", value=force_n))

    def _send_quietly(self, command: LoopCommand) -> None:
        try:
            self._send(command)
        except TransitionError as exc:
            logger.warning("%s not passed to the loop: %s", command.kind, exc)


class LoopProcess:
    """The loop process (``controller.loop_process``), started and watched by the companion."""

    def __init__(self, config: LoopProcessConfig, channels: LoopChannels) -> None:
        self.config = config
        self.channels = channels
        self._process: BaseProcess | None = None

    def start(self) -> int:
        """Spawn the process; returns its pid."""
        context = multiprocessing.get_context("spawn")
        process = context.Process(
            target=run_loop_process, args=(self.config, self.channels.names(), os.getpid()),
            name="helrr-loop", daemon=False,
        )  # fmt: skip
        process.start()
        self._process = process
        assert process.pid is not None
        return process.pid

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def beat(self) -> None:
        """The companion's heartbeat (the runner beats with every poll, every 5 ms)."""
        self.channels.counters.words[COMPANION_BEAT] += 1

    def describe_exit(self) -> str:
        """How the process ended, in words."""
        process = self._process
        code = None if process is None else process.exitcode
        if code is None:
            return "still running"
        if code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exit status {code}"

    async def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the process to end; True if it did."""
        deadline = time.monotonic() + timeout_s
        while self.alive and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        return not self.alive

    async def stop(self, timeout_s: float) -> None:
        """End the process: it should have exited on its own (after ``exit``); else SIGKILL."""
        process = self._process
        if process is None:
            return
        if not await self.wait(timeout_s):
            logger.warning("the loop process did not exit; terminating it")
            process.kill()
            await self.wait(2.0)
        process.join(0.1)


__all__ = ["CommandKind", "LoopProcess", "RemoteLoop", "RemoteTelemetry"]
