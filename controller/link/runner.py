"""``ControllerApp``: one robot's controller, wired from its device file to the backend.

device file → ``make_robot`` (the simulator with a virtual patient, or the fieldbus driver) →
``RealClock`` → ``ControlLoop`` (with its watchdog thread) → journal → ``LinkClient`` → the
optional viser view in its own process (``ViewProcess``). With ``loop_process`` (the
``helrr controller`` default) the first four run in a real-time process of their own
(``controller.loop_process``) and this process is its companion: journal, link, view feed and
status, seeing the loop through ``RemoteLoop`` and the shared-memory rings of
``controller.channels`` (docs/realtime.md). Without it, all of it runs on one asyncio event
loop (``LocalParts``). Either way the control loop's ticks never wait for anything but the
robot: the link, the journal's disk writes (a thread) and the view (a process) sit behind
bounded queues.

GUI requests from the view take the same command path as the web UI's, applied here rather
than relayed through the backend: the view has no authentication and no network reach of its
own (it binds 127.0.0.1; browsers get to it only through the backend's authenticated proxy),
so a request coming out of it is as trusted as the proxy that let the user in. It goes to the
same ``ControlLoop`` methods a link command goes to, validated the same way, applied at a tick
boundary, and its effect is reported the same way: a parameter change as a ``parameter_change``
event with source ``"viser"``, a pause or stop as state events — journaled and sent like any
other, so they land among the session's parameter changes and status history beside those made
through the API. Mode and direction are part of a planned session and change only between
sessions (they then set what the view shows); reset is not offered by the view (DESIGN.md §2).

In simulation (device driver ``"sim"``) the app also plays the patient's part: it puts the
pedal on the default circle at start, has the virtual patient pedal while a session runs and
rest while it is paused or over, and applies the view's patient strength and manual force.

On start the journal is recovered: a session an earlier run left without a summary (the
process died) is closed as interrupted (``Journal.close_interrupted``) and everything not
acknowledged is sent after the first ``hello``. On SIGINT/SIGTERM a running session is stopped
under control and given a few seconds to reach the backend before the process exits.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from controller import core, defaults
from controller.calibration import load_for_controller
from controller.channels import LoopChannels
from controller.clock import DEFAULT_SPIN_S, RealClock
from controller.device import DeviceConfig, load_device
from controller.fpvc import DEFAULT_PARAMS, Direction
from controller.kinematics import KinematicsError, Vec3, inverse
from controller.link.client import Backoff, LinkClient, LoopHandle, link_url
from controller.link.journal import Journal
from controller.loop import ControlLoop, LoopEvent, StateChanged
from controller.loop_process import LoopProcessConfig
from controller.realtime import TickGc, keep_off_cpu, prepare_realtime
from controller.remote_loop import LoopProcess, RemoteLoop
from controller.robot.assembly import build_robot, connect_robot, route_reports
from controller.robot.base import Robot
from controller.robot.coach import PatientCoach
from controller.robot.fault_socket import FaultSocket
from controller.robot.patient import VirtualPatient
from controller.robot.sim import SimRobot
from controller.safety import Kind
from controller.session import DEFAULT_SAFETY, Mode, SafetyConfig, SessionSpec
from controller.states import State
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE, Circle, Line
from controller.view.process import DEFAULT_RATE_HZ, ViewProcess
from controller.view.snapshot import (
    EStop,
    Pause,
    Resume,
    SetDirection,
    SetMode,
    SetParams,
    SimManualForce,
    SimPatientStrength,
    Stop,
    ViewRequest,
    ViewSetup,
    ViewSnapshot,
)

__all__ = ["ControllerApp", "ControllerOptions"]

logger = logging.getLogger(__name__)

SOFTWARE_VERSION: Final = "0.1.0"
SHUTDOWN_SETTLE_S: Final = 5.0
"""How long a stopped session is given at exit to be journaled and reach the backend, s."""
WATCH_S: Final = 0.005
"""How often the companion moves the rings into the link's queues and beats its heartbeat, s."""
SWITCH_INTERVAL_S: Final = 0.001
"""The GIL hand-over interval: the journal's writer thread can hold the loop's thread back by
at most this much (Python's default, 5 ms, is over two periods at 500 Hz)."""


@dataclass(frozen=True, slots=True)
class ControllerOptions:
    """How ``helrr controller`` was asked to run.

    ``view_port`` None runs no view; 0 lets viser pick a free port. ``period_s`` is the control
    period until a session asks for its own; ``watchdog_s`` the loop watchdog's timeout;
    ``link_hold_s`` how long a session is held without the backend before it is stopped;
    ``idle_safety`` the supervisor's thresholds between sessions; ``realtime`` asks for
    SCHED_FIFO for the loop's thread once the view process and the journal's writer run (they
    keep normal priority; ``helrr controller`` asks unless ``--no-realtime``), and with it
    ``mlockall`` and the garbage collector frozen after start-up and run between ticks only
    (``controller.realtime``); ``spin_s`` is the clock's spin window before each deadline;
    ``cpu`` pins the loop's thread to one CPU (None: any).
    """

    device_path: Path
    backend_url: str
    token: str
    data_dir: Path
    view_port: int | None = defaults.VIEW_PORT
    period_s: float = defaults.PERIOD_S
    seed: int = 0
    watchdog_s: float = defaults.WATCHDOG_S
    link_hold_s: float | None = defaults.LINK_HOLD_S
    status_hz: float = 5.0
    realtime: bool = False
    spin_s: float = DEFAULT_SPIN_S
    cpu: int | None = None
    backoff: Backoff = dataclasses.field(default_factory=Backoff)
    idle_safety: SafetyConfig = DEFAULT_SAFETY
    """The supervisor's thresholds outside sessions (each session brings its own)."""
    sim_fault_socket: Path | None = None
    """Debug only, simulator only: the Unix socket of ``controller.robot.fault_socket``."""

    arm_after_ticks: int = defaults.ARM_AFTER_TICKS
    """Consecutive on-time ticks before the robot is armed (``controller.arming``)."""
    journal_reserve_s: float = defaults.JOURNAL_RESERVE_S
    """A session starts only with this many seconds of journal free in the data directory."""
    uncalibrated: bool = False
    """Run a hardware driver without its calibration file (``controller.calibration``)."""
    loop_process: bool = False
    """Run the control loop in a real-time process of its own (``controller.loop_process``),
    this process being its companion; ``helrr controller`` does unless ``--one-process``."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and 0.0 < self.period_s <= 0.1):
            raise ValueError(f"--period must be within (0, 0.1] s, got {self.period_s}")
        if not (math.isfinite(self.watchdog_s) and self.watchdog_s >= 2 * self.period_s):
            raise ValueError(f"--watchdog must be at least two periods, got {self.watchdog_s}")
        if not (math.isfinite(self.spin_s) and 0.0 <= self.spin_s < self.period_s):
            raise ValueError(f"--spin must be within [0, --period) s, got {self.spin_s}")
        # The machine's CPUs, not this process's mask: a companion already kept off the loop's
        # CPU (``keep_off_cpu``) still starts a loop that pins itself there.
        count = os.cpu_count() or 1
        if self.cpu is not None and not 0 <= self.cpu < count:
            raise ValueError(
                f"--cpu must be one of this machine's CPUs 0–{count - 1}, got {self.cpu}"
            )

        if self.arm_after_ticks < 1:
            raise ValueError(f"--arm-after-ticks must be ≥ 1, got {self.arm_after_ticks}")
        if not (math.isfinite(self.journal_reserve_s) and self.journal_reserve_s >= 0.0):
            raise ValueError(f"--journal-reserve must be ≥ 0 s, got {self.journal_reserve_s}")
        if self.view_port is not None and not 0 <= self.view_port <= 65535:
            raise ValueError(f"--view-port must be within 0–65535, got {self.view_port}")
        link_url(self.backend_url)  # raises ValueError naming --backend


class LocalParts:
    """The loop and what it drives when they run in this process (``loop_process`` off)."""

    def __init__(self, options: ControllerOptions, device: DeviceConfig,
                 spec_of: Callable[[str | None], SessionSpec | None]) -> None:  # fmt: skip
        self.tick_gc = TickGc() if options.realtime else None
        self.clock = RealClock(spin_s=options.spin_s, between_ticks=self.tick_gc)
        simulated = device.driver == "sim"
        self.patient = VirtualPatient(seed=options.seed) if simulated else None
        self.robot = build_robot(device, options.device_path, self.clock.now,
                                 patient=self.patient, seed=options.seed,
                                 period_s=options.period_s,
                                 uncalibrated=options.uncalibrated)  # fmt: skip
        self.fault_socket: FaultSocket | None = None
        if options.sim_fault_socket is not None:
            if not isinstance(self.robot, SimRobot):
                raise ValueError(
                    f"--sim-fault-socket is for the simulator only; {options.device_path} "
                    f"drives a real robot ({device.driver})"
                )
            self.fault_socket = FaultSocket(self.robot, options.sim_fault_socket)
        self.loop = ControlLoop(self.robot, device, self.clock, period_s=options.period_s,
                                safety=options.idle_safety,
                                watchdog_timeout_s=options.watchdog_s,
                                arm_after_ticks=options.arm_after_ticks)  # fmt: skip
        route_reports(self.robot, self.loop.report)
        loop = self.loop
        self.coach = (
            None if self.patient is None
            else PatientCoach(self.patient, lambda: loop.state, spec_of)
        )  # fmt: skip

    async def close(self) -> None:
        if self.fault_socket is not None:
            await self.fault_socket.close()
        close = getattr(self.robot, "close", None)
        if close is not None:
            with contextlib.suppress(Exception):
                await close()
        self.clock.close()
        if self.tick_gc is not None:
            self.tick_gc.stop()


class ControllerApp:
    """The controller process of one robot (see the module text).

    Raises (from the constructor) ``DeviceError`` for a bad device file and ``ValueError`` for
    bad options; ``run`` raises ``JournalError`` when the data directory is unusable and
    ``ViewProcessError`` when the view cannot start.
    """

    def __init__(self, options: ControllerOptions) -> None:
        self.options = options
        self.device: DeviceConfig = load_device(options.device_path)
        self.view: ViewProcess | None = None
        self.client: LinkClient | None = None
        self.view_mode: Mode = "motomed"
        self.view_direction: Direction = "ccw"
        self._view_requests = 0
        self._last_pedal: tuple[float, Vec3] | None = None
        self._stop = asyncio.Event()
        self._stop_reason = "stop requested"
        self.journal = Journal(options.data_dir / "journal")
        self.loop: LoopHandle
        self.local: LocalParts | None = None
        self.channels: LoopChannels | None = None
        self.loop_process: LoopProcess | None = None
        if options.loop_process:
            if options.sim_fault_socket is not None and self.device.driver != "sim":
                raise ValueError(
                    f"--sim-fault-socket is for the simulator only; {options.device_path} "
                    f"drives a real robot ({self.device.driver})"
                )
            # Checked here too, so that a missing calibration is refused before any process
            # starts; the loop process loads it again for the robot it builds.
            load_for_controller(self.device, options.device_path,
                                uncalibrated=options.uncalibrated)  # fmt: skip
            self.channels = LoopChannels.create()
            self.remote = RemoteLoop(self.channels, self.device, options.period_s)
            self.loop = self.remote
            self.loop_process = LoopProcess(self._loop_process_config(), self.channels)
        else:
            self.local = LocalParts(options, self.device, self._spec_of)
            self.loop = self.local.loop
        self._exit_sent = False

    def _spec_of(self, session_id: str | None) -> SessionSpec | None:
        return None if self.client is None else self.client.specs.get(session_id or "")

    def _loop_process_config(self) -> LoopProcessConfig:
        options = self.options
        return LoopProcessConfig(
            device_path=options.device_path, period_s=options.period_s, seed=options.seed,
            watchdog_s=options.watchdog_s, idle_safety=options.idle_safety,
            realtime=options.realtime, spin_s=options.spin_s, cpu=options.cpu,
            arm_after_ticks=options.arm_after_ticks, sim_fault_socket=options.sim_fault_socket,
            uncalibrated=options.uncalibrated,
            log_level=logging.getLogger().getEffectiveLevel(),
        )  # fmt: skip

    # Parts that exist only when the loop runs in this process (tests reach them directly).

    @property
    def patient(self) -> VirtualPatient | None:
        return None if self.local is None else self.local.patient

    @property
    def robot(self) -> Robot | None:
        return None if self.local is None else self.local.robot

    @property
    def clock(self) -> RealClock | None:
        return None if self.local is None else self.local.clock

    @property
    def tick_gc(self) -> TickGc | None:
        return None if self.local is None else self.local.tick_gc

    # --- lifecycle ----------------------------------------------------------------------------

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask ``run`` to shut down (safe from a signal handler on the event loop)."""
        self._stop_reason = reason
        self._stop.set()

    async def run(self) -> int:
        """Run until ``request_stop`` (or SIGINT/SIGTERM); returns the exit status."""
        try:
            return await self._run()
        finally:
            if self.loop_process is not None:
                if self.loop_process.alive and not self._exit_sent:
                    self._exit_sent = True
                    self.loop.request_exit()  # e.g. the view failed to start
                await self.loop_process.stop(2.0)
            if self.channels is not None:
                self.channels.close()

    async def _run(self) -> int:
        options = self.options
        self._install_signals()
        recovered = self.journal.recover()
        if self.loop_process is not None:
            # Started before the journal's writer thread and the view: a spawned process
            # inherits neither, and its start-up (imports) overlaps theirs.
            pid = self.loop_process.start()
            logger.info("control loop in process %d (real-time set-up there)", pid)
            if options.cpu is not None:
                # After the start: the loop process pins itself to that CPU from the mask it
                # inherited; the journal's writer, the view and the link stay off it.
                keep_off_cpu(options.cpu)
        else:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.journal.start()
        for session_id in recovered:
            if not self.journal.sessions[session_id].has_summary:
                self.journal.close_interrupted(
                    session_id,
                    "the controller process ended during the session and was restarted; the "
                    "robot stopped with it",
                )
        view_port = None
        if options.view_port is not None:
            self.view = self._make_view(options.view_port)
            view_port = self.view.start()
        local = self.local
        if local is not None:
            # Only now: the view process and the journal's writer thread were started at
            # normal priority on any CPU and keep it (a SCHED_FIFO policy and an affinity are
            # inherited by threads and processes started after it; a view or writer at the
            # loop's priority could starve it).
            prepare_realtime(fifo=options.realtime, lock=options.realtime, cpu=options.cpu,
                             tick_gc=local.tick_gc)  # fmt: skip
        self.client = LinkClient(
            self.loop, self.journal, self.device, url=link_url(options.backend_url),
            token=options.token, software_version=SOFTWARE_VERSION, view_port=view_port,
            status_hz=options.status_hz, backoff=options.backoff,
            link_hold_s=options.link_hold_s, seed=options.seed,
            journal_reserve_s=options.journal_reserve_s,
        )  # fmt: skip
        refusal = self.client.storage_refusal(options.period_s)
        if refusal is not None:
            logger.error("sessions will be refused until this is fixed: %s", refusal)
        self.client.observers.append(self._observe)
        logger.info("controller for %r (%s driver) at %.0f Hz, backend %s, view %s",
                    self.device.name, self.device.driver, 1.0 / options.period_s,
                    self.client.url, f"port {view_port}" if view_port else "off")  # fmt: skip
        if local is not None:
            logger.info("per-tick pure core: %s", core.describe())
            if local.fault_socket is not None:
                await local.fault_socket.start()
            await connect_robot(local.robot)
            loop_task = asyncio.create_task(local.loop.run(), name="helrr-control-loop")
        else:
            assert self.loop_process is not None
            loop_task = asyncio.create_task(self._watch_loop_process(self.loop_process),
                                            name="helrr-loop-watch")  # fmt: skip
        tasks = [loop_task, asyncio.create_task(self.client.run(), name="helrr-link")]
        if self.view is not None:
            tasks.append(asyncio.create_task(self._view_loop(self.view), name="helrr-view"))
        stop = asyncio.create_task(self._stop.wait())
        status = 0
        try:
            done, _ = await asyncio.wait([*tasks, stop], return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                if task is not stop and task.exception() is not None:
                    logger.error("%s failed", task.get_name(), exc_info=task.exception())
                    status = 1
            if loop_task in done and self.loop_process is not None and not self._exit_sent:
                await self._report_loop_death(self.loop_process)
                status = 1
            else:
                await self._shutdown(tasks)
        finally:
            stop.cancel()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, stop, return_exceptions=True)
            await self.journal.close()
            if self.view is not None:
                self.view.stop()
            if local is not None:
                await local.close()
        return status

    async def _shutdown(self, tasks: list[asyncio.Task[None]]) -> None:
        loop_task = tasks[0]
        if loop_task.done():
            return
        if self.loop.session_id is not None:
            # Recorded as what it is: a shutdown (a safety event, a safe stop, the summary's
            # reason "safe stop: shutdown"), never as a therapist's "stopped by request".
            self.loop.report(Kind.SHUTDOWN, f"the controller process was asked to exit "
                             f"({self._stop_reason}) during the session")  # fmt: skip
            logger.info("stopping session %s before exit", self.loop.session_id)
            if self.client is not None and not await self.client.settle(SHUTDOWN_SETTLE_S):
                logger.warning("the session's last items did not all reach the backend; the "
                               "journal keeps them for the next start")  # fmt: skip
        self._exit_sent = True
        self.loop.request_exit()
        with contextlib.suppress(asyncio.CancelledError, TimeoutError):
            await asyncio.wait_for(loop_task, 2.0)
        if self.client is not None:
            self.client.pump_once()

    async def _watch_loop_process(self, process: LoopProcess) -> None:
        """Carry the rings into the link's queues and beat the heartbeat; returns when the
        loop process has ended (asked to, or not)."""
        remote = self.remote
        while True:
            remote.poll()
            process.beat()
            if not process.alive:
                remote.poll()
                return
            await asyncio.sleep(WATCH_S)

    async def _report_loop_death(self, process: LoopProcess) -> None:
        """The loop process ended unasked: say so in the log and to the backend (a fault
        status and a ``loop_stall`` safety event; an open session is closed as interrupted,
        with what the journal holds), then give it a few seconds to get there."""
        how = process.describe_exit()
        remote = self.remote
        session_id = remote.session_id or remote.pending_session_id
        reason = f"the control loop process (pid {process.pid}) died ({how})"
        logger.error("%s; the robot's drives are no longer commanded by this controller", reason)
        remote.mark_ended(reason)
        client = self.client
        if client is None:
            return
        client.pump_once()
        journal = self.journal
        if session_id is not None:
            log = journal.sessions.get(session_id)
            if log is not None and not log.has_summary:
                journal.close_interrupted(session_id, f"{reason} during the session")
        client.pump_once()
        deadline = time.monotonic() + SHUTDOWN_SETTLE_S
        while time.monotonic() < deadline and client.connected and journal.sessions:
            client.pump_once()
            await asyncio.sleep(0.05)
        await asyncio.sleep(2.0 / self.options.status_hz)  # the fault status goes out
        client.pump_once()

    def _install_signals(self) -> None:
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(signum, self.request_stop, signal.Signals(signum).name)

    # --- simulation ---------------------------------------------------------------------------

    def _observe(self, event: LoopEvent) -> None:
        """Loop events (from the link's pump, off the tick): the view names the session's mode
        and direction; in one process, the virtual patient's task (``PatientCoach``; with a
        loop process the coach runs there, beside the patient)."""
        if isinstance(event, StateChanged) and event.to_state is State.RUNNING:
            spec = None if self.client is None else self.client.specs.get(event.session_id or "")
            if spec is not None:
                # Between sessions the view names the last session's mode, not a default the
                # therapist never chose (until the view's own Mode control changes it).
                self.view_mode, self.view_direction = spec.mode, spec.direction
        if self.local is not None and self.local.coach is not None:
            self.local.coach.observe(event)

    # --- the view -----------------------------------------------------------------------------

    def _make_view(self, port: int) -> ViewProcess:
        patient = self.patient
        if patient is None and self.local is None and self.device.driver == "sim":
            # The patient lives in the loop process; the same seed gives the same profile.
            patient = VirtualPatient(seed=self.options.seed)
        setup = ViewSetup.from_device(
            self.device,
            hip_mm=None if patient is None else patient.profile.hip_mm,
            patient_strength_n=None if patient is None else patient.profile.strength_n,
        )
        return ViewProcess(setup, port=port)

    async def _view_loop(self, view: ViewProcess) -> None:
        period_s = 1.0 / DEFAULT_RATE_HZ
        while True:
            for request in view.poll_requests():
                self.apply_view_request(request)
            if view.due():
                snapshot = self.snapshot()
                if snapshot is not None:
                    view.publish(snapshot)
            await asyncio.sleep(period_s)

    def _session_spec(self) -> SessionSpec | None:
        session_id = self.loop.session_id
        if session_id is None or self.client is None:
            return None
        return self.client.specs.get(session_id)

    def snapshot(self) -> ViewSnapshot | None:
        """The loop's state for the view (None before the first reading)."""
        status = self.loop.status()
        pedal = status.pedal_mm
        spec = self._session_spec()
        sample = self.loop.telemetry.last_sample() if status.session_id is not None else None
        if sample is not None:
            lengths: Vec3 = (float(sample["len1_mm"]), float(sample["len2_mm"]),
                             float(sample["len3_mm"]))  # fmt: skip
        else:
            try:
                lengths = inverse(pedal, self.device.geometry)
            except KinematicsError:
                return None  # no reading yet (the pedal is still at the origin)
        now = time.monotonic()
        speed = 0.0
        if self._last_pedal is not None and now > self._last_pedal[0]:
            before = self._last_pedal[1]
            speed = math.dist(pedal, before) / (now - self._last_pedal[0])
        self._last_pedal = (now, pedal)
        mode: Mode = self.view_mode if spec is None else spec.mode
        trajectory: Circle | Line
        if spec is not None:
            built = spec.trajectory.build()
            assert isinstance(built, Circle | Line)
            trajectory = built
        else:
            trajectory = DEFAULT_CIRCLE if mode == "motomed" else DEFAULT_LINE
        return ViewSnapshot(
            tick=status.tick,
            t_s=status.time_s,
            state=status.state.value,
            phase="" if status.phase is None else status.phase.name.lower(),
            mode=mode,
            direction=self.view_direction if spec is None else spec.direction,
            lengths_mm=lengths,
            pedal_mm=pedal,
            mcf_raw_n=status.mcf_n,
            mcf_filtered_n=status.mcf_filtered_n,
            error_mm=status.error_mm,
            speed_mm_s=speed,
            v_t_mm_s=0.0 if sample is None else float(sample["v_t_mm_s"]),
            path_phase=0.0 if sample is None else float(sample["path_phase"]),
            cycles=status.cycles,
            flags=0 if sample is None else int(sample["flags"]),
            trajectory=trajectory,
            params=DEFAULT_PARAMS if status.params is None else status.params,
        )

    def apply_view_request(self, request: ViewRequest) -> None:
        """Carry out a GUI request through the loop's own command methods (see the module
        text); a refusal is logged, never raised."""
        loop = self.loop
        self._view_requests += 1
        request_id = f"viser-{self._view_requests}"
        who = request.by or "anonymous (not through the backend's proxy)"
        try:
            if isinstance(request, SetParams):
                # ``by`` reaches the record: the backend stores the change as made by that user.
                loop.set_params(request.params, source="viser", by=request.by,
                                request_id=request_id)  # fmt: skip
            elif isinstance(request, Pause):
                loop.pause(request_id=request_id, by=request.by)
            elif isinstance(request, Resume):
                loop.resume(request_id=request_id, by=request.by)
            elif isinstance(request, Stop):
                loop.stop(request_id=request_id, by=request.by)
            elif isinstance(request, EStop):
                loop.estop(request_id=request_id, by=request.by)
            elif isinstance(request, SetMode | SetDirection):
                if loop.session_id is not None:
                    raise ValueError("mode and direction belong to the planned session; they "
                                     "change between sessions")  # fmt: skip
                if isinstance(request, SetMode):
                    self.view_mode = request.mode
                else:
                    self.view_direction = request.direction
            elif isinstance(request, SimPatientStrength) and self.local is None:
                self.remote.set_patient_strength(request.strength_n)
            elif isinstance(request, SimManualForce) and self.local is None:
                self.remote.set_manual_force(request.force_n)
            elif isinstance(request, SimPatientStrength):
                if self.patient is None:
                    raise ValueError("no virtual patient: this robot is not simulated")
                self.patient.profile = dataclasses.replace(
                    self.patient.profile, strength_n=request.strength_n
                )
            elif isinstance(request, SimManualForce):
                if not isinstance(self.robot, SimRobot):
                    raise ValueError("a manual force needs the simulated robot")
                self.robot.external_force_n = request.force_n
        except ValueError as exc:
            logger.warning("view request %s by %s refused: %s", request.kind, who, exc)
        else:
            logger.info("view request %s by %s applied (%s)", request.kind, who, request_id)
