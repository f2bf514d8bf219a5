"""The real-time process: the control loop and the robot, and nothing that may block.

``helrr controller`` starts this process (``start_method="spawn"``) from its companion
(``controller.remote_loop``), which keeps the backend link, the journal, the view feed and
the status messages. Everything between the two crosses the rings of ``controller.channels``.

``LoopBridge`` is the loop's end of them. It runs between ticks, from the clock's
``between_ticks`` hook, after tick k − 1 and before tick k:

1. publish what the ticks that ran produced: the record queue's telemetry chunks, then the
   events (a chunk always goes before the events that follow it, so a summary never overtakes
   its session's last chunk); a push the ring refuses is kept and tried again at the next
   boundary (counted by the ring, reported in the status), never waited for; a backlog beyond
   the loop's own bounded queues is what a summary reports as dropped;
2. acknowledge the commands the last tick applied (``CommandAck`` with that tick);
3. take the e-stop count and the queued commands and hand them to the ``ControlLoop`` methods,
   which validate them at once (a refusal goes back as ``CommandRefused``) and queue them for
   tick k, where they are applied;
4. every ``status_every_ticks`` ticks, and at every boundary that published events or
   acknowledgements, a ``LoopReport``;
5. watch the companion: once it has begun, its heartbeat must move within
   ``companion_timeout_s``, and this process's parent must still be the companion. When it
   died (or hangs), a running session is brought to a controlled stop (a ``shutdown`` safety
   trigger: the limiter's deceleration ramp, then the summary) and the loop then exits: no
   orphan is left driving a robot nobody watches.

The process dies with its parent too (``PR_SET_PDEATHSIG``: SIGTERM, which here only makes the
bridge check its parent at once) and ignores SIGINT (Ctrl-C reaches the whole process group;
the companion stops the session and then asks this process to exit).
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import math
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from controller import core
from controller.channels import (
    COMPANION_BEAT,
    ESTOP_REQUESTS,
    ESTOPS_DONE,
    LOOP_BEAT,
    LOOP_PID,
    STATUS_EVERY_TICKS,
    ChannelNames,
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
from controller.clock import DEFAULT_SPIN_S, RealClock
from controller.device import load_device
from controller.loop import ControlLoop, LoopEvent
from controller.realtime import TickGc, prepare_realtime
from controller.robot.assembly import build_robot, connect_robot, route_reports
from controller.robot.coach import PatientCoach
from controller.robot.fault_socket import FaultSocket
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimRobot
from controller.safety import Kind
from controller.session import DEFAULT_SAFETY, SafetyConfig, SessionSpec
from controller.telemetry import TelemetryChunk

logger = logging.getLogger(__name__)

DEFAULT_COMPANION_TIMEOUT_S: Final = 3.0
"""The companion's heartbeat (every 5 ms) must move within this long once it has begun, s
(generous: a companion descheduled for a moment on a loaded machine is not a hung one; its
death is seen at once through its pid)."""
EXIT_GRACE_S: Final = 5.0
"""After the companion died, exit at the latest this long later even if a session is open, s."""
MAX_COMMANDS_PER_BOUNDARY: Final = 32
MAX_PENDING_EVENTS: Final = 10_000
_WATCH_EVERY_TICKS: Final = 16
_PR_SET_PDEATHSIG: Final = 1


@dataclass(frozen=True, slots=True)
class SimControls:
    """The simulator's own inputs, set through commands from the view."""

    robot: SimRobot
    patient: VirtualPatient | None


class LoopBridge:
    """The loop's end of the channels (see the module text); call ``step`` between ticks.

    Args:
        loop: the control loop.
        channels: the rings and counters shared with the companion.
        now: the clock's time, s (the companion's heartbeat is timed with it).
        parent_pid: the companion's pid (None: not checked, as in a test in one process).
        observers: called with every loop event before it is published (the patient coach).
        sim: the simulator's controls (None: a real robot refuses the simulator's commands).
        after: called after each step with the deadline (``TickGc``: collect in the slack).
    """

    def __init__(
        self,
        loop: ControlLoop,
        channels: LoopChannels,
        *,
        now: Callable[[], float],
        companion_timeout_s: float = DEFAULT_COMPANION_TIMEOUT_S,
        parent_pid: int | None = None,
        status_every_ticks: int = STATUS_EVERY_TICKS,
        observers: Iterable[Callable[[LoopEvent], None]] = (),
        sim: SimControls | None = None,
        after: Callable[[float], object] | None = None,
    ) -> None:
        self.loop = loop
        self.channels = channels
        self._now = now
        self.companion_timeout_s = companion_timeout_s
        self.parent_pid = parent_pid
        self.status_every_ticks = max(1, status_every_ticks)
        self.observers = list(observers)
        self.sim = sim
        self.after = after
        self.specs: dict[str, SessionSpec] = {}
        """Sessions started through the commands, by id (the patient coach reads them)."""
        self._counters = channels.counters.words
        self._chunk_carry: bytes | None = None
        self._events: deque[bytes] = deque()
        self.events_dropped = 0
        self._acks: list[tuple[str | None, CommandKind, int]] = []
        self._estops_seen = int(self._counters[ESTOP_REQUESTS])
        self._estop_tick: tuple[int, int] | None = None
        self._beat_seen = int(self._counters[COMPANION_BEAT])
        self._beat_at: float | None = None
        """When the heartbeat last moved; None until its first beat (the companion may block
        while it starts the view), when only its pid is watched."""
        self._next_status = 0
        self._next_watch = 0
        self._check_now = False
        self.companion_lost: str | None = None
        """Why the companion is taken for dead (None while it lives)."""
        self._exit_at: float | None = None

    def __call__(self, deadline_s: float) -> None:
        self.step()
        if self.after is not None:
            self.after(deadline_s)

    def step(self) -> None:
        """One boundary: publish, acknowledge, take commands, report, watch (module text)."""
        k = self.loop.tick
        events = len(self._events) + len(self.loop.events) + len(self._acks)
        self._publish()
        self._acknowledge(k)
        self._take_commands(k)
        if k >= self._next_status or events:
            # A status goes with every event and acknowledgement, so the companion never
            # sees a state change or an ack before the state it leads to.
            self._next_status = k + self.status_every_ticks
            self.publish_status()
        self._counters[LOOP_BEAT] = k
        if k >= self._next_watch or self._check_now:
            self._next_watch = k + _WATCH_EVERY_TICKS
            self._check_now = False
            self._watch_companion()

    def flush(self) -> None:
        """Publish what is left and a last status (after the loop stopped)."""
        self._publish()
        self._acknowledge(self.loop.tick)
        self.publish_status()

    def check_companion_now(self) -> None:
        """Check the companion at the next boundary (SIGTERM: perhaps the parent died)."""
        self._check_now = True

    # --- loop → companion -------------------------------------------------------------------

    def _publish(self) -> None:
        loop = self.loop
        telemetry = self.channels.telemetry
        chunk_pending = False
        while True:
            data = self._chunk_carry
            if data is None:
                chunk: TelemetryChunk | None = loop.telemetry.record.get_nowait()
                if chunk is None:
                    break
                data = encode(chunk)
            if not telemetry.push(data):
                self._chunk_carry = data
                chunk_pending = True
                break
            self._chunk_carry = None
        if len(loop.events):
            for event in loop.events.drain():
                for observer in self.observers:
                    try:
                        observer(event)
                    except Exception:
                        logger.exception("a loop observer failed on %s", type(event).__name__)
                self._queue_event(encode(event))
        if chunk_pending:
            return  # the events wait for the chunk before them
        self._flush_events()

    def _queue_event(self, data: bytes) -> None:
        if len(self._events) >= MAX_PENDING_EVENTS:
            self._events.popleft()
            self.events_dropped += 1
            logger.error("the events ring has been full for %d events: the oldest is lost",
                         MAX_PENDING_EVENTS)  # fmt: skip
        self._events.append(data)

    def _flush_events(self) -> None:
        ring = self.channels.events
        events = self._events
        while events and ring.push(events[0]):
            events.popleft()

    def _acknowledge(self, k: int) -> None:
        if self._acks:
            done = [ack for ack in self._acks if ack[2] < k]
            if done:
                self._acks = [ack for ack in self._acks if ack[2] >= k]
                for request_id, kind, tick in done:
                    self._queue_event(encode(CommandAck(request_id, kind, tick)))
                if self._chunk_carry is None:
                    self._flush_events()
        estop = self._estop_tick
        if estop is not None and estop[1] < k:
            self._counters[ESTOPS_DONE] = estop[0]
            self._estop_tick = None

    def publish_status(self) -> None:
        """Push a ``LoopReport`` now (the ring keeps none back: a full one is counted)."""
        loop = self.loop
        channels = self.channels
        status = loop.status()
        report = LoopReport(
            status=status,
            ran_tick=loop.tick - 1,
            period_s=loop.period_s,
            pending_session_id=loop.pending_session_id,
            last_sample=loop.telemetry.last_sample() if status.session_id is not None else None,
            rings=RingCounts(
                channels.telemetry.full_count,
                channels.events.full_count,
                channels.status.full_count,
            ),
            comm_errors=loop.comm_errors,
        )
        channels.status.push(encode(report))

    # --- companion → loop -------------------------------------------------------------------

    def _take_commands(self, k: int) -> None:
        estops = int(self._counters[ESTOP_REQUESTS])
        if estops != self._estops_seen:
            self._estops_seen = estops
            self.loop.estop(request_id="companion")
            self._estop_tick = (estops, k)
        ring = self.channels.commands
        for _ in range(MAX_COMMANDS_PER_BOUNDARY):
            data = ring.pop()
            if data is None:
                break
            command = decode(data)
            if not isinstance(command, LoopCommand):
                logger.error("not a command on the command ring: %s", type(command).__name__)
                continue
            try:
                self._apply(command)
            except ValueError as exc:  # TransitionError, SessionLimitError, a bad sim input
                self._queue_event(encode(CommandRefused(command.request_id, command.kind,
                                                        str(exc), k)))  # fmt: skip
            else:
                self._acks.append((command.request_id, command.kind, k))

    def _apply(self, command: LoopCommand) -> None:
        loop = self.loop
        kind = command.kind
        request_id = command.request_id
        if kind in {"start", "start_when_ready"}:
            spec = command.spec
            if spec is None:
                raise ValueError(f"{kind} without a session spec")
            if kind == "start":
                loop.start(spec, request_id=request_id)
            else:
                loop.start_when_ready(spec)
            self.specs[spec.session_id] = spec
        elif kind == "pause":
            loop.pause(request_id=request_id, by=command.by)
        elif kind == "resume":
            loop.resume(request_id=request_id, by=command.by)
        elif kind == "stop":
            loop.stop(request_id=request_id, by=command.by)
        elif kind == "reverse":
            loop.reverse(request_id=request_id, by=command.by)
        elif kind == "reset":
            loop.reset(by=command.by or "controller", request_id=request_id)
        elif kind == "set_params":
            if command.params is None:
                raise ValueError("set_params without parameters")
            loop.set_params(command.params, by=command.by, source=command.source,
                            request_id=request_id)  # fmt: skip
        elif kind == "report":
            if command.report_kind is None:
                raise ValueError("report without a kind")
            loop.report(command.report_kind, command.message, value=command.value,
                        threshold=command.threshold)  # fmt: skip
        elif kind == "link_lost":
            loop.link_lost()
        elif kind == "link_restored":
            loop.link_restored()
        elif kind == "exit":
            loop.request_exit()
        elif kind in ("patient_strength", "manual_force"):
            self._apply_sim(command)
        else:
            raise ValueError(f"unknown command {kind!r}")

    def _apply_sim(self, command: LoopCommand) -> None:
        sim = self.sim
        if sim is None:
            raise ValueError(f"{command.kind} needs the simulated robot")
        value = command.value
        if not math.isfinite(value):
            raise ValueError(f"{command.kind}: {value!r} is not a finite number")
        if command.kind == "manual_force":
            sim.robot.external_force_n = value
            return
        if sim.patient is None:
            raise ValueError("no virtual patient: this robot is not simulated")
        import dataclasses  # noqa: PLC0415 - rare

        sim.patient.profile = dataclasses.replace(sim.patient.profile, strength_n=value)

    # --- the companion's life ---------------------------------------------------------------

    def _watch_companion(self) -> None:
        now = self._now()
        if self.companion_lost is None:
            beat = int(self._counters[COMPANION_BEAT])
            if beat != self._beat_seen:
                self._beat_seen = beat
                self._beat_at = now
            reason = None
            beat_at = self._beat_at
            if self.parent_pid is not None and os.getppid() != self.parent_pid:
                reason = f"the companion process (pid {self.parent_pid}) has ended"
            elif beat_at is not None and now - beat_at > self.companion_timeout_s:
                reason = (f"the companion process sent no heartbeat for "
                          f"{now - beat_at:.1f} s")  # fmt: skip
            if reason is not None:
                self._lose_companion(reason, now)
        if self._exit_at is not None:
            loop = self.loop
            idle = loop.session_id is None and loop.pending_session_id is None
            if idle or now >= self._exit_at:
                loop.request_exit()

    def _lose_companion(self, reason: str, now: float) -> None:
        self.companion_lost = reason
        self._exit_at = now + EXIT_GRACE_S
        loop = self.loop
        logger.error("%s: the backend link, the journal and the view are gone", reason)
        loop.link_lost()
        if loop.session_id is not None:
            logger.error("stopping session %s under control; the loop then exits "
                         "(its last telemetry is not journaled)", loop.session_id)  # fmt: skip
            loop.report(Kind.SHUTDOWN, f"{reason} during the session (backend link, journal "
                        "and view gone): controlled stop")  # fmt: skip


# --- the process -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LoopProcessConfig:
    """What the loop process is built from (picklable: it crosses the spawn)."""

    device_path: Path
    period_s: float
    seed: int = 0
    watchdog_s: float = 0.1
    idle_safety: SafetyConfig = DEFAULT_SAFETY
    realtime: bool = False
    spin_s: float = DEFAULT_SPIN_S
    cpu: int | None = None
    arm_after_ticks: int = 1
    sim_fault_socket: Path | None = None
    uncalibrated: bool = False
    companion_timeout_s: float = DEFAULT_COMPANION_TIMEOUT_S
    log_level: int = logging.INFO


def die_with_parent() -> None:
    """Ask the kernel for SIGTERM when the parent ends (Linux; elsewhere the heartbeat)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def run_loop_process(config: LoopProcessConfig, names: ChannelNames, parent_pid: int) -> None:
    """The ``multiprocessing`` target: ``loop_process_main``'s status is the exit status."""
    sys.exit(loop_process_main(config, names, parent_pid))


def loop_process_main(config: LoopProcessConfig, names: ChannelNames, parent_pid: int) -> int:
    """The loop process's body; returns the exit status (3: the companion died)."""
    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(
        level=config.log_level, format="%(asctime)s %(levelname)s [loop] %(name)s: %(message)s"
    )
    if os.getppid() != parent_pid:
        return 1  # the companion ended before the death signal was asked for
    channels = LoopChannels.attach(names)
    try:
        return asyncio.run(_run(config, channels, parent_pid))
    finally:
        channels.close()


async def _run(config: LoopProcessConfig, channels: LoopChannels, parent_pid: int) -> int:
    device = load_device(config.device_path)
    tick_gc = TickGc() if config.realtime else None
    clock = RealClock(spin_s=config.spin_s)
    simulated = device.driver == "sim"
    patient = VirtualPatient(seed=config.seed) if simulated else None
    robot = build_robot(device, config.device_path, clock.now, patient=patient,
                        seed=config.seed, period_s=config.period_s,
                        uncalibrated=config.uncalibrated)  # fmt: skip
    sim = None
    fault_socket = None
    if isinstance(robot, SimRobot):
        sim = SimControls(robot, patient)
        if config.sim_fault_socket is not None:
            fault_socket = FaultSocket(robot, config.sim_fault_socket)
    loop = ControlLoop(robot, device, clock, period_s=config.period_s,
                       safety=config.idle_safety, watchdog_timeout_s=config.watchdog_s,
                       arm_after_ticks=config.arm_after_ticks,
                       lateness=channels.lateness.add)  # fmt: skip
    route_reports(robot, loop.report)
    bridge = LoopBridge(loop, channels, now=clock.now,
                        companion_timeout_s=config.companion_timeout_s,
                        parent_pid=parent_pid, sim=sim, after=tick_gc)  # fmt: skip
    if patient is not None:
        coach = PatientCoach(patient, lambda: loop.state, lambda sid: bridge.specs.get(sid or ""))
        bridge.observers.append(coach.observe)
    clock.between_ticks = bridge
    channels.counters.words[LOOP_PID] = os.getpid()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, bridge.check_companion_now)
    report = prepare_realtime(fifo=config.realtime, lock=config.realtime, cpu=config.cpu,
                              tick_gc=tick_gc)  # fmt: skip
    logger.info("loop process %d: %s driver at %.0f Hz, %s, real-time %s", os.getpid(),
                device.driver, 1.0 / config.period_s, clock.mode, report)  # fmt: skip
    logger.info("per-tick pure core: %s", core.describe())
    if fault_socket is not None:
        await fault_socket.start()
    await connect_robot(robot)
    started = time.monotonic()
    try:
        bridge.publish_status()
        await loop.run()
    finally:
        bridge.flush()  # what the last ticks produced, and the final status
        if fault_socket is not None:
            await fault_socket.close()
        close = getattr(robot, "close", None)
        if close is not None:
            with contextlib.suppress(Exception):
                await close()
        clock.close()
        if tick_gc is not None:
            tick_gc.stop()
        logger.info("loop process ends after %.1f s", time.monotonic() - started)
    return 0 if bridge.companion_lost is None else 3


__all__ = [
    "DEFAULT_COMPANION_TIMEOUT_S",
    "LoopBridge",
    "LoopProcessConfig",
    "SimControls",
    "die_with_parent",
    "loop_process_main",
    "run_loop_process",
]
